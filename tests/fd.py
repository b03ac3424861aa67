"""Central finite differences, the independent reference for reverse-mode tests."""
import jax
import jax.numpy as jnp
import numpy as np


def assert_grad_matches_fd(loss, args, argnums, eps=1e-6, tol=1e-6):
    """jax.grad of ``loss`` w.r.t. each of ``argnums`` (1-D arrays) against central differences
    (loss(x + eps e_j) - loss(x - eps e_j)) / 2 eps, component by component: |g - fd| <= tol (1 + |fd|).
    The shifted points are built on the host: an eager ``x.at[j].add`` compiles once per j.
    Returns the gradients."""
    grads = jax.grad(loss, argnums=tuple(argnums))(*args)
    for arg, g in zip(argnums, grads):
        x, g = np.asarray(args[arg]), np.asarray(g)
        for j in range(x.shape[0]):
            e = np.zeros_like(x)
            e[j] = eps
            hi, lo = list(args), list(args)
            hi[arg], lo[arg] = jnp.asarray(x + e), jnp.asarray(x - e)
            fd = float(loss(*hi) - loss(*lo)) / (2 * eps)
            assert abs(float(g[j]) - fd) <= tol * (1 + abs(fd)), f"argument {arg}, component {j}: {g[j]} vs {fd}"
    return grads
