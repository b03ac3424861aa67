"""The Pallas plant (marse_jax.pallas_plant: the plant step and the model's inverse dynamics as single
kernels) against MuJoCo, the XLA step and finite differences. Off a GPU the kernels run in Pallas'
interpreter (the same kernel program, evaluated by XLA:CPU); that the kernels lower for CUDA
(Triton) is checked without a GPU. Timings: benchmarks/pallas_plant.py and suite.py on a GPU."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import marse_jax as mj
from fd import assert_grad_matches_fd
from marse_jax import pallas_plant, plant
from marse_jax.references import hand_to_mouth


def _params():
    p = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    return p._replace(friction_viscous=p.friction_viscous + 0.3, friction_coulomb=p.friction_coulomb + 0.2)


def _mujoco_terms(p, qs, vs):
    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(p))
    d = mujoco.MjData(m)
    for q, v in zip(qs, vs):
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        yield M, d.qfrc_bias.copy()


def test_equation_of_motion_and_inverse_dynamics_match_mujoco():
    """At 40 random states (angles over the whole circle, speeds to 3 rad/s): one Euler step gives
    qdd = (qd' - qd) / h, and MuJoCo's M qdd + bias must give back the torque minus friction and
    disturbance; the inverse dynamics kernel must equal MuJoCo's M qdd + bias."""
    p = _params()
    rng = np.random.default_rng(3)
    n, h = 40, 1e-3
    qs, vs = rng.uniform(-np.pi, np.pi, (n, 7)), rng.uniform(-3, 3, (n, 7))
    taus, ext, acc = rng.normal(0, 5, (n, 7)), rng.normal(0, 0.5, (n, 7)), rng.normal(0, 5, (n, 7))
    _, v1 = jax.jit(jax.vmap(lambda q, v, t, e: pallas_plant.step(p, q, v, t, h, "euler", e)))(qs, vs, taus, ext)
    tau_id = np.asarray(jax.jit(jax.vmap(lambda *x: pallas_plant.inverse_dynamics(p, *x)))(qs, vs, acc))
    qdd = (np.asarray(v1) - vs) / h
    for k, (M, bias) in enumerate(_mujoco_terms(p, qs, vs)):
        F = np.asarray(plant.joint_friction(p, vs[k]))
        resid = M @ qdd[k] + bias - (taus[k] - F - ext[k])
        assert np.max(np.abs(resid)) < 1e-9 * (1 + np.max(np.abs(taus[k]))), f"state {k}: residual {np.max(np.abs(resid)):.2e}"
        np.testing.assert_allclose(tau_id[k], M @ acc[k] + bias, rtol=0, atol=1e-10, err_msg=f"state {k}")


# slow (euler ~40-55 s, rk4 ~25 s on a 2-core CPU): in the default suite the kernels are held to the XLA
# step and its gradient by tests/test_draws.py (family form) and to the compiled plant by test_control's
# parallel-windows test on the Pallas kernels
@pytest.mark.slow
@pytest.mark.parametrize("method,smooth", [("euler", 0.05), ("rk4", 0.0)])
def test_equals_the_xla_step(method, smooth, monkeypatch):
    """Batches that are no multiple of the kernel's block (70 arms in blocks of 32), nested vmaps
    (one axis each, the torque shared by one of them), one arm unbatched."""
    p = _params()
    rng = np.random.default_rng(0)
    q, v, t, e = (jnp.asarray(rng.normal(size=(70, 7))) for _ in range(4))
    run = lambda f, **kw: jax.jit(jax.vmap(lambda a, b, c, d: f(p, a, b, c, 1e-3, method, d, smooth, **kw)))(q, v, t, e)
    (qa, va), (qb, vb) = run(plant.step), run(pallas_plant.step, block=32)
    np.testing.assert_allclose(qb, qa, rtol=0, atol=1e-13)
    np.testing.assert_allclose(vb, va, rtol=0, atol=1e-11)
    assert float(jnp.max(jnp.abs(vb - v))) > 1e-4  # the step moved the arms
    nested = lambda f: jax.vmap(jax.vmap(lambda a, b, c: f(p, a, b, c, 1e-3, method), (0, 0, None)), (0, 0, 0))(
        q[:60].reshape(6, 10, 7), v[:60].reshape(6, 10, 7), t[:6])
    for x, y in zip(nested(pallas_plant.step), nested(plant.step)):
        assert x.shape == (6, 10, 7)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-11)
    for x, y in zip(pallas_plant.step(p, q[0], v[0], t[0], 1e-3, method), plant.step(p, q[0], v[0], t[0], 1e-3, method)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-11)
    if method != "euler":
        return  # the operand form below is the same code for both integrators; one is enough (compile time)
    # traced parameters (a draw per arm: body mass, friction; the kinematics batched too) go to the kernel as operands
    ps = jax.vmap(lambda m, s: mj.add_human_arm(mj.etsmarse_params(), m)._replace(friction_viscous=0.3 * s * jnp.ones(7),
                                                                               friction_coulomb=0.2 * s * jnp.ones(7)))(
        jnp.linspace(50.0, 110.0, 70), jnp.linspace(0.5, 1.5, 70))
    drawn = lambda f: jax.jit(jax.vmap(lambda pp, a, b, c, d: f(pp, a, b, c, 1e-3, method, d, smooth)))(ps, q, v, t, e)
    for x, y in zip(drawn(pallas_plant.step), drawn(plant.step)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-11)
    # the same draws made inside the vmapped function (as tuning.loss does): the kinematics stay
    # concrete and are compiled in, masses, inertias and friction are the operands
    seen = []
    keys = pallas_plant._keys
    monkeypatch.setattr(pallas_plant, "_keys", lambda *a: seen.append(keys(*a)) or seen[-1])
    ms, ss, robot = jnp.linspace(50.0, 110.0, 70), jnp.linspace(0.5, 1.5, 70), mj.etsmarse_params()
    inner = lambda f: jax.jit(jax.vmap(lambda m, s, a, b, c, d: f(
        mj.add_human_arm(robot, m)._replace(friction_viscous=0.3 * s * jnp.ones(7), friction_coulomb=0.2 * s * jnp.ones(7)),
        a, b, c, 1e-3, method, d, smooth)))(ms, ss, q, v, t, e)
    for x, y in zip(inner(pallas_plant.step), drawn(plant.step)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-11)
    assert seen and seen[-1][0] is None and seen[-1][1] is not None, "expected the kinematics compiled in"


# RK4 slow: the kernel form's interpreter takes 90 s; the XLA form (35 s) adds little, the forward
# kernel being held to the XLA step (test_equals_the_xla_step) whose VJP is autodiff of plant.step
@pytest.mark.parametrize("method, adjoint", [("euler", "kernel"), pytest.param("rk4", "xla", marks=pytest.mark.slow),
                                             pytest.param("rk4", "kernel", marks=pytest.mark.slow)])
def test_gradient_matches_finite_differences(method, adjoint):
    """Reverse mode -- the adjoint kernel (adjoint="kernel": the VJP of the kernel's
    code as one kernel) or the XLA form's VJP -- against central differences of the kernel itself,
    with respect to q, qd, tau, the disturbance and (traced: kernel operands) the masses and viscous
    friction; and the inverse dynamics kernel's, w.r.t. q, qd, qdd, masses."""
    p = _params()
    rng = np.random.default_rng(2)
    q, v, t, e = (jnp.asarray(rng.normal(size=7)) for _ in range(4))
    w = jnp.asarray(rng.normal(size=(2, 7)))
    loss = jax.jit(lambda *a: sum(jnp.dot(w[i], x) for i, x in enumerate(
        pallas_plant.step(p._replace(mass=a[4], friction_viscous=a[5]), a[0], a[1], a[2], 1e-2, method, a[3], 0.05, adjoint=adjoint))))
    args = (q, v, t, e, p.mass, p.friction_viscous)
    full = assert_grad_matches_fd(loss, args, (0, 1, 2, 3, 4, 5))
    # traced parameters that carry no derivative (tuning's plant draws): the adjoint kernel then
    # computes the state's cotangents only (symbolic zeros); the same numbers as above
    part = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    for a, b in zip(part, full):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    if method == "euler" or adjoint == "xla":
        tau = jax.jit(lambda a, b, c, m: jnp.dot(w[0], pallas_plant.inverse_dynamics(p._replace(mass=m), a, b, c, adjoint=adjoint)))
        assert_grad_matches_fd(tau, (q, v, t, p.mass), (0, 1, 2, 3))


def test_a_kernel_is_traced_once_per_operand_shape():
    """A rollout's gradient launches the same kernel many times (the forward pass, the windows,
    their rematerialisation): its body must be traced once per operand shape, not per launch
    (traced 26 times, gpu.toml's value_and_grad trace took 16 s on a CPU; session 18's note).
    Checked by counting the body's traces over four launches at two shapes (plain and under vmap),
    then once more from a new trace of the caller."""
    calls = []

    def body(x):
        calls.append(1)
        return ([2.0 * xj for xj in x],)

    op = pallas_plant._arm_kernel(body, 1, 1, 8, interpret=True)
    x = jnp.linspace(0.0, 1.0, 7)

    def f(x):
        y = op(op(x)[0])[0] + jax.vmap(lambda r: op(r)[0])(jnp.stack([x, 2 * x]))[1]
        return jnp.sum(op(y)[0] ** 2)

    assert float(f(x)) == pytest.approx(float(jnp.sum((8 * x + 8 * x) ** 2)), rel=1e-12)
    assert len(calls) == 2, f"{len(calls)} traces of the kernel body for 2 operand shapes"
    jax.jit(f)(x)  # a new trace of the caller reuses the kernel's
    assert len(calls) == 2


@pytest.mark.slow  # ~35 s; the Pallas loop is held to the compiled plant by test_control's parallel-windows test
def test_rollout_with_pallas_backend_equals_native():
    """A batch of closed loops (boundary-layer sign, smooth friction: Lipschitz, so the two forms must
    agree to rounding; see tests/test_ffi_plant.py for why not the exact sign), with the plant's and
    the model's parameters compiled in and, as for Monte-Carlo draws, traced (one plant per rollout);
    the continuous mode is refused naming the fix."""
    p = _params()
    ctrl = mj.get_controller("NCFPIDSMC")
    g = mj.paper_gains()
    ref = hand_to_mouth()
    cfg = mj.LoopConfig(mode="sampled", substeps=2, disturbance_sigma=0.5, friction_smooth=0.01)
    opts = mj.ControlOptions(sign="tanh", gl_block=16)
    keys = jax.random.split(jax.random.key(0), 3)
    run = lambda be: jax.jit(jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.3, k, cfg=cfg, options=opts, backend=be)))(keys)
    a, b = run("native"), run("pallas")
    np.testing.assert_allclose(b.q, a.q, atol=1e-10)
    np.testing.assert_allclose(b.u, a.u, atol=1e-8)
    assert float(jnp.max(jnp.abs(a.q))) > 1e-2
    with pytest.raises(ValueError, match="continuous"):
        mj.rollout(p, p, ctrl, g, ref, 0.1, keys[0], cfg=mj.LoopConfig(mode="continuous"), backend="pallas")
    plants = jax.vmap(lambda m: mj.add_human_arm(mj.etsmarse_params(), m))(jnp.array([55.0, 80.0, 105.0]))
    drawn = lambda be: jax.jit(jax.vmap(lambda pp, k: mj.rollout(pp, p, ctrl, g, ref, 0.3, k, cfg=cfg, options=opts, backend=be)))(plants, keys)
    c, d = drawn("native"), drawn("pallas")
    np.testing.assert_allclose(d.q, c.q, atol=1e-10)
    assert float(jnp.max(jnp.abs(c.q - a.q))) > 1e-4  # the draws changed the plant
    with pytest.raises(ValueError, match="the arm 7 joints"):
        pallas_plant.step(p, jnp.zeros(6), jnp.zeros(6), jnp.zeros(6), 1e-3)


def test_kernels_lower_for_a_gpu(monkeypatch):
    """Every op of the kernels has a Triton lowering: lowering the float32 closed loop (both
    integrators, exact and smooth friction) for CUDA succeeds without a GPU, with x64 off as on
    the GPU (x64 on hid a Triton lowering failure of a select on the loop index, once)."""
    with jax.enable_x64(False):
        p = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _params())
        g = mj.make_gains(dtype=jnp.float32, kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
        ctrl, ref = mj.get_controller("NCFPIDSMC"), hand_to_mouth()
        keys = jax.random.split(jax.random.key(0), 256)
        for integ, smooth in (("rk4", 0.0), ("euler", 0.01)):
            cfg = mj.LoopConfig(mode="sampled", substeps=1, disturbance_sigma=0.5, integrator=integ, friction_smooth=smooth)
            opts = mj.ControlOptions(memory_s=0.1, gl_block=16)
            step = lambda k: mj.rollout(p, p, ctrl, g, ref, 0.032, k, cfg=cfg, options=opts, backend="pallas").q[-1]
            monkeypatch.setattr(pallas_plant, "_interpret", lambda interpret: False)  # the Triton kernels, as on a GPU
            text = jax.jit(jax.vmap(step)).trace(keys).lower(lowering_platforms=("cuda",)).as_text()
            assert text.count("triton") >= 2, f"{integ}: expected the step and inverse dynamics kernels"
            drawn = jax.vmap(lambda pp, k: mj.rollout(pp, p, ctrl, g, ref, 0.032, k, cfg=cfg, options=opts, backend="pallas").q[-1])
            plants = jax.vmap(lambda s: p._replace(mass=p.mass * s))(jnp.linspace(0.8, 1.2, 256, dtype=jnp.float32))
            text = jax.jit(drawn).trace(plants, keys).lower(lowering_platforms=("cuda",)).as_text()
            assert text.count("triton") >= 2, f"{integ}, traced parameters: expected the two kernels"
        # reverse mode: the adjoint kernels (adjoint="kernel") lower too -- per step the
        # step's and the inverse dynamics' forward and adjoint kernels, per block the flush's sum
        loss = lambda g: jnp.mean(jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.032, k, cfg=cfg, options=opts, backend="pallas").e ** 2)(keys))
        text = jax.jit(jax.grad(loss)).trace(g).lower(lowering_platforms=("cuda",)).as_text()
        calls = [line for line in text.splitlines() if "xla.gpu.triton" in line]
        assert len(calls) == 5, f"expected 5 kernels (step, inverse dynamics, their adjoints, the flush), found {len(calls)}"


@pytest.mark.slow
def test_closed_loop_gradient_equals_native(backend="pallas"):
    """The gradient of a tracking cost through a batch of closed loops with the Pallas plant equals
    the native one (~45 s to compile: marked slow)."""
    p = _params()
    ctrl, ref = mj.get_controller("NCFPIDSMC"), hand_to_mouth()
    cfg = mj.LoopConfig(mode="sampled", disturbance_sigma=0.5, friction_smooth=0.01, integrator="euler", substeps=1)
    opts = mj.ControlOptions(sign="tanh", gl_block=16)
    keys = jax.random.split(jax.random.key(0), 2)

    def loss(kp, backend):
        g = mj.make_gains(kp=kp, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
        tr = jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.064, k, cfg=cfg, options=opts, backend=backend))(keys)
        return jnp.mean(tr.e ** 2)

    kp = jnp.full(7, 20.0)
    (va, ga), (vb, gb) = (jax.jit(jax.value_and_grad(lambda k, be=be: loss(k, be)))(kp) for be in ("native", backend))
    np.testing.assert_allclose(vb, va, rtol=1e-12)
    np.testing.assert_allclose(gb, ga, rtol=1e-8, atol=1e-14)
    assert float(jnp.max(jnp.abs(ga))) > 1e-5  # the gains move the cost (no saturation flattening it)
