"""Central finite differences, the independent reference for reverse-mode tests."""
import jax


def assert_grad_matches_fd(loss, args, argnums, eps=1e-6, tol=1e-6):
    """jax.grad of ``loss`` w.r.t. each of ``argnums`` (1-D arrays) against central differences
    (loss(x + eps e_j) - loss(x - eps e_j)) / 2 eps, component by component: |g - fd| <= tol (1 + |fd|)."""
    grads = jax.grad(loss, argnums=tuple(argnums))(*args)
    for arg, g in zip(argnums, grads):
        for j in range(args[arg].shape[0]):
            hi, lo = list(args), list(args)
            hi[arg], lo[arg] = args[arg].at[j].add(eps), args[arg].at[j].add(-eps)
            fd = (loss(*hi) - loss(*lo)) / (2 * eps)
            assert abs(float(g[j]) - float(fd)) <= tol * (1 + abs(float(fd))), f"argument {arg}, component {j}: {g[j]} vs {fd}"
