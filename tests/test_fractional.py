"""Grünwald–Letnikov operators against closed forms, finite differences and each other."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from marse_jax import fractional as fr


def closed_form(mu, p, t):
    """D^mu t^p = Gamma(p+1) / Gamma(p+1-mu) t^(p-mu) (Riemann-Liouville, zero history)."""
    return math.gamma(p + 1) / math.gamma(p + 1 - mu) * t ** (p - mu)


def gl_at_one(mu, p, h):
    n = round(1.0 / h) + 1
    t = jnp.arange(n) * h
    return float(fr.gl_derivative(t**p, mu, h)[-1])


@pytest.mark.parametrize("mu", [-1.5, -0.5, 0.5, 1.0, 1.5, 2.5])
@pytest.mark.parametrize("p", [1, 2, 3])
def test_closed_form_and_first_order_convergence(mu, p):
    hs = np.array([4e-3, 2e-3, 1e-3, 5e-4])
    exact = closed_form(mu, p, 1.0)
    errs = np.array([abs(gl_at_one(mu, p, h) - exact) for h in hs])
    assert errs[-1] < 0.01 * max(1.0, abs(exact)), f"error {errs[-1]:.2e} vs exact {exact:.4f}"
    if mu == 1.0 and p == 1:  # backward difference of a line is exact: nothing to fit
        assert errs.max() < 1e-9
        return
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert 0.85 < order < 1.2, f"empirical order {order:.3f} for mu={mu}, p={p} (errors {errs})"


def test_integer_orders_are_finite_differences_and_sums():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=200))
    h = 0.01
    xp = np.concatenate([[0.0, 0.0], np.asarray(x)])  # zero history before t = 0
    np.testing.assert_allclose(fr.gl_derivative(x, 0.0, h), x, atol=1e-12)
    np.testing.assert_allclose(fr.gl_derivative(x, 1.0, h), (xp[2:] - xp[1:-1]) / h, atol=1e-9)
    np.testing.assert_allclose(fr.gl_derivative(x, 2.0, h), (xp[2:] - 2 * xp[1:-1] + xp[:-2]) / h**2, atol=1e-7)
    np.testing.assert_allclose(fr.gl_derivative(x, -1.0, h), h * np.cumsum(np.asarray(x)), atol=1e-12)


def test_weights_match_binomial_definition():
    # w_r = (-1)^r Gamma(mu+1) / (Gamma(r+1) Gamma(mu-r+1)), eq (36), for non-integer mu.
    mu = 1.3
    w = np.asarray(fr.gl_weights(mu, 12))
    ref = [(-1) ** r * math.gamma(mu + 1) / (math.gamma(r + 1) * math.gamma(mu - r + 1)) for r in range(12)]
    np.testing.assert_allclose(w, ref, rtol=1e-12)


def test_fft_equals_toeplitz_and_short_memory():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(3, 300)))
    for mu in (-0.7, 0.5, 2.2):
        for memory in (None, 50):
            a = fr.gl_derivative(x, mu, 1e-2, memory=memory, method="fft")
            b = fr.gl_derivative(x, mu, 1e-2, memory=memory, method="toeplitz")
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * float(jnp.abs(b).max()))


def test_streaming_equals_offline():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(400, 7)))  # time first, 7 joints
    mus, h, L = jnp.array([1.5, -1.5, 2.5]), 1e-3, 128
    table = fr.gl_stream_table(mus, h, L)

    def body(s, xk):
        return fr.gl_stream_step(s, xk, table)

    _, out = jax.lax.scan(body, fr.gl_stream_init((7,), L), x)  # (400, 7, 3)
    for j, mu in enumerate(mus):
        ref = fr.gl_derivative(x.T, mu, h, memory=L, method="toeplitz").T
        np.testing.assert_allclose(out[..., j], ref, rtol=1e-10, atol=1e-12 * float(jnp.abs(ref).max()))


def test_past_sum_plus_newest_equals_offline():
    # gl_stream_past (lags 1..L-1, ring buffer read in place, per-joint tables) + h^-mu x_k is D^mu x
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(300, 7)))
    h, L = 1e-3, 64
    mus = jnp.asarray(rng.uniform(-1.9, 2.9, size=(7, 2)))  # two orders per joint, all different
    table = jax.vmap(lambda m: fr.gl_stream_table(m, h, L, newest=False))(mus)  # (7, 2, 2L)

    def body(s, xk):
        y = fr.gl_stream_past(s, table) + h ** (-mus) * xk[:, None]
        return fr.GLStream(fr.gl_stream_push(s.history, s.count, xk), s.count + 1), y

    _, out = jax.lax.scan(body, fr.gl_stream_init((7,), L), x)  # (300, 7, 2)
    for j in range(7):
        for n in range(2):
            ref = fr.gl_derivative(x[:, j], mus[j, n], h, memory=L, method="toeplitz")
            np.testing.assert_allclose(out[:, j, n], ref, rtol=1e-10, atol=1e-12 * float(jnp.abs(ref).max()))


@pytest.mark.parametrize("packed", [False, True])
@pytest.mark.parametrize("b", [1, 7, 16, 64, 150])
def test_gl_blocks_equal_offline(b, packed):
    # GLBlocks (FFT far part once per block + direct near part), flushed every b pushes, against
    # the explicit Toeplitz product of eq 35 at every step: block sizes that divide the signal or
    # not, b = 1 (all far), b > L (all near at first, far reaching past the memory). Packed: the
    # spectra as real arrays, the flush's multiply-and-sum by the Pallas kernel (interpreted here).
    rng = np.random.default_rng(5)
    n, h, L = 333, 1e-3, 100
    x = jnp.asarray(rng.normal(size=(n, 7)))
    mus = jnp.asarray(rng.uniform(-1.9, 2.9, size=(7, 3)))
    st = fr.gl_block_init((7,), mus, h, L, b, packed=packed)
    push = jax.jit(fr.gl_block_push)
    flush = jax.jit(fr.gl_block_flush)
    past = jax.jit(fr.gl_block_past)
    out = []
    for k in range(n):
        out.append(past(st) + h ** (-mus) * x[k][:, None])
        st = push(st, x[k])
        if (k + 1) % b == 0:
            st = flush(st)
    out = jnp.stack(out)  # (n, 7, 3)
    for j in range(7):
        for m in range(3):
            ref = fr.gl_derivative(x[:, j], mus[j, m], h, memory=L, method="toeplitz")
            np.testing.assert_allclose(out[:, j, m], ref, rtol=1e-10, atol=1e-11 * float(jnp.abs(ref).max()))


def test_gl_blocks_refuse_empty_block():
    with pytest.raises(ValueError, match="block"):
        fr.gl_block_init((7,), jnp.zeros((7, 1)), 1e-3, 100, 0)


def test_gl_past_reverse_rule_equals_autodiff():
    # gl_past's custom VJP (order derivative through dtable, history cotangent through the table)
    # against plain autodiff of gl_stream_past with the table built from the orders, over a scan
    # whose pushed samples depend on the outputs (so history cotangents chain across steps).
    rng = np.random.default_rng(4)
    h, L, n = 1e-3, 40, 90
    x = jnp.asarray(rng.normal(size=(n, 7)))
    orders0 = jnp.asarray(rng.uniform(-1.5, 2.5, size=(7, 3)))

    def run(orders, custom):
        table, dtable = fr.gl_past_tables(orders, h, L)
        if not custom:
            table = jax.vmap(jax.vmap(lambda o: fr.gl_stream_table(o, h, L, newest=False)[0]))(orders)

        def body(s, xk):
            y = fr.gl_past(s.history, s.count, orders, table, dtable) if custom else fr.gl_stream_past(s, table)
            e = xk + 1e-4 * jnp.tanh(y).sum(-1)
            return fr.GLStream(fr.gl_stream_push(s.history, s.count, e), s.count + 1), y

        _, ys = jax.lax.scan(body, fr.gl_stream_init((7,), L), x)
        return jnp.sum(jnp.sin(1e-3 * ys))

    np.testing.assert_allclose(run(orders0, True), run(orders0, False), rtol=1e-12)
    g_custom = jax.grad(run)(orders0, True)
    g_auto = jax.grad(run)(orders0, False)
    np.testing.assert_allclose(g_custom, g_auto, rtol=1e-9, atol=1e-12 * float(jnp.abs(g_auto).max()))



def test_gl_blocks_reverse_mode_equals_ring_buffer_autodiff(b=16):
    # GLBlocks' near part has a custom VJP (order derivative through dnear, no table cotangent);
    # value and gradient in the orders and in the input of a closed-loop scan (the pushed samples
    # depend on the outputs, so cotangents chain across steps and blocks) against plain autodiff of
    # the ring-buffer sum (gl_stream_past, its table built from the orders): another algorithm.
    # Under vmap over inputs with the orders shared, as the loop runs it (their cotangent summed);
    # blocks of 16 with memory 100: the far part reaches 7 blocks back, 12 flushes in 200 steps.
    rng = np.random.default_rng(6)
    h, L, n = 1e-3, 100, 200
    x = jnp.asarray(rng.normal(size=(3, n, 7)))
    orders0 = jnp.asarray(rng.uniform(-1.5, 2.5, size=(7, 4)))

    def run(orders, scale, blocks):
        def one(xr):
            if blocks:
                s0 = fr.gl_block_init((7,), orders, h, L, b)
            else:
                table = jax.vmap(jax.vmap(lambda o: fr.gl_stream_table(o, h, L, newest=False)[0]))(orders)
                s0 = fr.gl_stream_init((7,), L)

            def body(s, xk):
                y = fr.gl_block_past(s) if blocks else fr.gl_stream_past(s, table)
                e = scale * xk + 1e-4 * jnp.tanh(y).sum(-1)
                if not blocks:
                    return fr.GLStream(fr.gl_stream_push(s.history, s.count, e), s.count + 1), y
                s = fr.gl_block_push(s, e)
                s = jax.lax.cond(s.count % b == 0, fr.gl_block_flush, lambda t: t, s)
                return s, y

            _, ys = jax.lax.scan(body, s0, xr)
            return jnp.sum(jnp.sin(1e-3 * ys))

        return jnp.sum(jax.vmap(one)(x))

    np.testing.assert_allclose(run(orders0, 1.0, True), run(orders0, 1.0, False), rtol=1e-10)
    g_blocks = jax.grad(run, (0, 1))(orders0, 1.0, True)
    g_ring = jax.grad(run, (0, 1))(orders0, 1.0, False)
    for a, r in zip(g_blocks, g_ring):
        np.testing.assert_allclose(a, r, rtol=1e-8, atol=1e-10 * float(jnp.abs(r).max()))


@pytest.mark.parametrize("block", [8, 50, 200])
def test_blocked_equals_direct(block):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2, 800)))
    for mu in (1.5, -1.5):
        ref = fr.gl_derivative(x, mu, 1e-3, memory=100, method="toeplitz")
        got = fr.gl_blocked(x, mu, 1e-3, memory=100, block=block)
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12 * float(jnp.abs(ref).max()))


def test_derivative_in_mu_matches_central_differences():
    t = jnp.linspace(0, 1, 201)
    x = jnp.sin(3 * t) + t**2
    f = lambda mu: jnp.sum(fr.gl_derivative(x, mu, 5e-3, memory=150) ** 2) * 1e-6
    for mu in (-1.2, 0.4, 1.5, 2.3):
        g = jax.grad(f)(mu)
        eps = 1e-5
        fd = (f(mu + eps) - f(mu - eps)) / (2 * eps)
        np.testing.assert_allclose(g, fd, rtol=1e-6)
    # and through the streaming table
    fs = lambda mu: jnp.sum(fr.gl_stream_table(jnp.array([mu]), 1e-3, 64) ** 2)
    g = jax.grad(fs)(1.3)
    fd = (fs(1.3 + 1e-6) - fs(1.3 - 1e-6)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_float32_streaming_close_to_float64():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(300, 7))
    out = {}
    for dt in (jnp.float32, jnp.float64):
        table = fr.gl_stream_table(jnp.array([0.5, -0.5]), 1e-2, 100, dtype=dt)
        body = lambda s, xk: fr.gl_stream_step(s, xk, table)
        out[dt] = jax.lax.scan(body, fr.gl_stream_init((7,), 100, dt), jnp.asarray(x, dt))[1]
    assert out[jnp.float32].dtype == jnp.float32
    scale = float(jnp.abs(out[jnp.float64]).max())
    np.testing.assert_allclose(out[jnp.float32], out[jnp.float64], atol=1e-5 * scale)


def test_short_memory_error_decreases_with_L():
    """Short-memory error against full memory for D^0.5 and D^-0.5 of sin on [0, 10] at h = 1 ms."""
    h, n = 1e-3, 10_001
    x = jnp.sin(jnp.arange(n) * h)
    report = {}
    for mu in (0.5, -0.5):
        full = fr.gl_derivative(x, mu, h)
        errs = []
        for L in (100, 1000, 10_000):
            short = fr.gl_derivative(x, mu, h, memory=L)
            errs.append(float(jnp.abs(short - full).max()))
        report[mu] = errs
        assert errs[0] > errs[1] > errs[2], errs
    print("short-memory max error vs full memory, L = 100, 1000, 10000:", report)


def test_order_range_check():
    with pytest.raises(ValueError, match="outside"):
        fr.check_order("mu", 3.5)
    with pytest.raises(ValueError, match="outside"):
        fr.check_order("mu", float("nan"))
    fr.check_order("mu", 1.5)


def test_float32_closed_loop_asks_for_full_precision_products():
    """Every dot product of a float32 closed loop (GL sums per step and in blocks, controller) is
    lowered with precision HIGHEST: on a GPU the default lets float32 products run in TF32, and the
    GL sums (weights 1 .. 3e4, cancelling) then took a float32 loop 0.55 rad away from float64 within
    1 s (one H100, benchmarks/pallas_plant.py --closed-loop; 0.047 rad -- the exact sign's switching --
    with HIGHEST). A CPU has no TF32, so this checks what is asked of the compiler."""
    import marse_jax as mj
    from marse_jax.references import hand_to_mouth

    with jax.enable_x64(False):
        p = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), mj.add_human_arm(mj.etsmarse_params(), 75.0))
        g = mj.make_gains(dtype=jnp.float32, kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
        ref, ctrl = hand_to_mouth(), mj.get_controller("NCFPIDSMC")
        cfg = mj.LoopConfig(mode="sampled", substeps=1, disturbance_sigma=0.5)
        for block in (0, 16):
            opts = mj.ControlOptions(memory_s=0.1, gl_block=block)
            text = jax.jit(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.032, k, cfg=cfg, options=opts).q).lower(jax.random.key(0)).as_text()
            dots = [line for line in text.splitlines() if "dot_general" in line]
            assert dots, "expected the GL sums as dot products"
            assert all("precision = [HIGHEST, HIGHEST]" in line for line in dots), [d[:160] for d in dots if "HIGHEST" not in d]
