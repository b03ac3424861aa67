"""The compiled plant step (marse_jax.ffi_plant, C++ through XLA's FFI) against MuJoCo, the XLA
step it replaces, and finite differences. Its mass matrix is a composite-rigid-body algorithm that
the XLA code does not have, so MuJoCo's M and bias forces are the reference for it. Its Euler and RK4 against
MuJoCo's integrators: tests/test_dynamics.py."""
import jax
import jax.extend
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import marse_jax as mj
from fd import assert_grad_matches_fd
from marse_jax import ffi_plant, plant
from marse_jax.references import hand_to_mouth


def _params():
    p = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    return p._replace(friction_viscous=p.friction_viscous + 0.3, friction_coulomb=p.friction_coulomb + 0.2)


def test_equation_of_motion_matches_mujoco_at_random_states():
    """One Euler step gives qdd = (qd' - qd) / h; M(q) qdd + bias(q, qd) from MuJoCo must give back
    the torque minus friction and disturbance, at 100 random states (positions over the whole
    circle, speeds up to 3 rad/s)."""
    p = _params()
    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(p))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    n, h = 100, 1e-3
    qs, vs = rng.uniform(-np.pi, np.pi, (n, 7)), rng.uniform(-3, 3, (n, 7))
    taus, ext = rng.normal(0, 5, (n, 7)), rng.normal(0, 0.5, (n, 7))
    _, v1 = jax.jit(jax.vmap(lambda q, v, t, e: ffi_plant.step(p, q, v, t, h, "euler", e)))(qs, vs, taus, ext)
    qdd = (np.asarray(v1) - vs) / h
    worst = 0.0
    for k in range(n):
        d.qpos[:], d.qvel[:] = qs[k], vs[k]
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        F = np.asarray(plant.joint_friction(p, vs[k]))
        resid = M @ qdd[k] + d.qfrc_bias - (taus[k] - F - ext[k])
        worst = max(worst, np.max(np.abs(resid)) / (1 + np.max(np.abs(taus[k]))))
    # qdd is recovered from a difference of velocities rounded at ~1e-16 * |v|, divided by h = 1e-3
    assert worst < 1e-9, f"M qdd + bias - tau: largest residual {worst:.2e}"


@pytest.mark.parametrize("method", ["euler", "rk4"])
@pytest.mark.parametrize("smooth", [0.0, 0.05])
def test_equals_the_xla_step_batched(method, smooth):
    """Batched over states and over plant parameters (different masses per arm, nested vmap with
    one axis each), with Coulomb friction exact or smoothed and a disturbance."""
    p = _params()
    rng = np.random.default_rng(0)
    q, v, t = (jnp.asarray(rng.normal(size=(6, 7))) for _ in range(3))
    ps = jax.vmap(lambda s: p._replace(mass=p.mass * s))(jnp.linspace(0.8, 1.2, 4))
    run = lambda f: jax.jit(jax.vmap(jax.vmap(lambda pp, a, b, c: f(pp, a, b, c, 1e-3, method, 0.1 * c, smooth),
                                              (None, 0, 0, 0)), (0, None, None, None)))(ps, q, v, t)
    (qa, va), (qb, vb) = run(plant.step), run(ffi_plant.step)
    assert qb.shape == (4, 6, 7)
    np.testing.assert_allclose(qb, qa, rtol=0, atol=1e-13)
    np.testing.assert_allclose(vb, va, rtol=0, atol=1e-11)
    assert float(jnp.max(jnp.abs(vb - v[None]))) > 1e-4  # the step moved the arm


def test_float32_is_close_to_float64():
    p = _params()
    p32 = jax.tree.map(lambda x: x.astype(jnp.float32), p)
    rng = np.random.default_rng(1)
    q, v, t = (rng.normal(size=(8, 7)) for _ in range(3))
    ref = jax.vmap(lambda a, b, c: plant.step(p, a, b, c, 1e-3))(q, v, t)
    out = jax.vmap(lambda a, b, c: ffi_plant.step(p32, a, b, c, 1e-3))(*(x.astype(np.float32) for x in (q, v, t)))
    assert out[0].dtype == jnp.float32
    np.testing.assert_allclose(out[1], ref[1], atol=2e-4 * (1 + float(jnp.max(jnp.abs(ref[1])))))


@pytest.mark.parametrize("method", ["euler", "rk4"])
@pytest.mark.parametrize("smooth", [0.0, 0.05])
def test_gradient_matches_finite_differences(method, smooth):
    """Reverse mode (the compiled adjoint for q, qd, tau, external; the XLA step's VJP for the
    parameters, here the masses) against central differences of the compiled step itself."""
    p = _params()
    rng = np.random.default_rng(2)
    q, v, t, e = (jnp.asarray(rng.normal(size=7)) for _ in range(4))
    w = jnp.asarray(rng.normal(size=(2, 7)))
    loss = jax.jit(lambda q_, v_, t_, e_, m_: sum(jnp.dot(w[i], x) for i, x in
                                                  enumerate(ffi_plant.step(p._replace(mass=m_), q_, v_, t_, 1e-2, method, e_, smooth))))
    args = (q, v, t, e, p.mass)
    argnums = (0, 1, 2, 3, 4) if method == "euler" else (0, 1, 2, 3)  # masses: the XLA VJP, compiled once
    assert_grad_matches_fd(loss, args, argnums)


def test_adjoint_equals_the_xla_vjp_batched():
    """The compiled adjoint against autodiff of the XLA step, vmapped over 16 random states (Euler:
    the XLA step's RK4 VJP takes half a minute to compile; RK4's adjoint has its FD test above)."""
    p = _params()
    rng = np.random.default_rng(5)
    q, v, t, e, gq, gv = (jnp.asarray(rng.normal(size=(16, 7))) for _ in range(6))
    for method in ("euler",):
        def vjp(f):
            return jax.jit(jax.vmap(lambda *a: jax.vjp(lambda q_, v_, t_, e_: f(p, q_, v_, t_, 1e-2, method, e_), *a[:4])[1]((a[4], a[5]))))
        ref, out = vjp(plant.step)(q, v, t, e, gq, gv), vjp(ffi_plant.step)(q, v, t, e, gq, gv)
        for r, o, name in zip(ref, out, ("q", "qd", "tau", "external")):
            np.testing.assert_allclose(o, r, rtol=1e-10, atol=1e-12, err_msg=f"{method}: cotangent of {name}")


def test_rollout_with_ffi_backend_equals_native():
    """Half a second of the closed loop. With the exact sign(s) and sign(qd) the loop is
    discontinuous, and the steps' 1e-15 differences flip a switching decision now and then
    (measured: 2.7e-6 apart after 250 steps), so the loop here uses the boundary layer and the
    smooth friction: then it is Lipschitz and the rollouts must agree to rounding."""
    p = _params()
    ctrl = mj.get_controller("NCFPIDSMC")
    g = mj.paper_gains()
    ref = hand_to_mouth()
    cfg = mj.LoopConfig(mode="sampled", substeps=2, disturbance_sigma=0.5, friction_smooth=0.01)
    opts = mj.ControlOptions(sign="tanh")
    key = jax.random.key(0)
    a = mj.rollout(p, p, ctrl, g, ref, 0.5, key, cfg=cfg, options=opts)
    b = mj.rollout(p, p, ctrl, g, ref, 0.5, key, cfg=cfg, options=opts, backend="ffi")
    # the loop (the paper's gains) amplifies the steps' rounding differences to 0.7e-9 rad over 500
    # steps (1.7e-9 before cos(pi/2) was snapped to 0); the viscous friction scaled by 0.999 in one
    # form moves q by 2.3 rad
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-8)
    assert float(jnp.max(jnp.abs(a.q))) > 1e-2
    with pytest.raises(ValueError, match="continuous"):
        mj.rollout(p, p, ctrl, g, ref, 0.1, key, cfg=mj.LoopConfig(mode="continuous"), backend="ffi")


def test_bad_inputs_are_refused():
    p = _params()
    z = jnp.zeros(7)
    with pytest.raises(ValueError, match="q has shape"):
        ffi_plant.step(p, jnp.zeros((2, 7)), z, z, 1e-3)
    with pytest.raises(ValueError, match="method"):
        ffi_plant.step(p, z, z, z, 1e-3, method="rk45")
    with pytest.raises(TypeError, match="h must be a Python number"):
        jax.jit(lambda h: ffi_plant.step(p, z, z, z, h))(1e-3)
    with pytest.raises(TypeError, match="float32 or float64"):
        ffi_plant.step(p, jnp.zeros(7, jnp.int32), z, z, 1e-3)


def test_missing_compiler_is_reported(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", "no-such-compiler-xyz")
    monkeypatch.setenv("MARSE_JAX_CACHE", str(tmp_path))
    with pytest.raises(RuntimeError, match="no-such-compiler-xyz.*backend='native'"):
        ffi_plant.library_path()
    assert list(tmp_path.iterdir()) == []  # nothing half-built left behind


def test_inverse_dynamics_matches_mujoco_and_its_gradient_finite_differences():
    """tau = M qdd + bias against MuJoCo's mj_fullM and qfrc_bias at 50 random states; its compiled
    reverse mode (q, qd, qdd) against central differences."""
    p = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(p))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    qs, vs, acc = rng.uniform(-np.pi, np.pi, (50, 7)), rng.uniform(-3, 3, (50, 7)), rng.normal(0, 5, (50, 7))
    tau = np.asarray(jax.jit(jax.vmap(lambda *x: ffi_plant.inverse_dynamics(p, *x)))(qs, vs, acc))
    for k in range(50):
        d.qpos[:], d.qvel[:] = qs[k], vs[k]
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(tau[k], M @ acc[k] + d.qfrc_bias, rtol=0, atol=1e-10)
    w = jnp.asarray(rng.normal(size=7))
    loss = jax.jit(lambda a, b, c, m_: jnp.dot(w, ffi_plant.inverse_dynamics(p._replace(mass=m_), a, b, c)))
    args = (*(jnp.asarray(x[0]) for x in (qs, vs, acc)), p.mass)
    assert_grad_matches_fd(loss, args, (0, 1, 2, 3))  # the masses: the XLA VJP


def test_backward_pass_traces_no_xla_dynamics_when_the_parameters_are_not_differentiated():
    """The parameters' cotangent comes from the XLA step's VJP. With the parameters held (a plant
    draw in tuning), that VJP is not traced at all: the gradient's jaxpr in (q, qd, tau) is a small
    fraction of the XLA step's own. (Traced, it cost ~12 s of every tuning gradient's trace.)"""
    p = _params()
    q = jnp.linspace(-1, 1, 7)

    def size(jaxpr):
        sub = [v for e in jaxpr.eqns for v in e.params.values()]
        sub = [j.jaxpr if isinstance(j, jax.extend.core.ClosedJaxpr) else j for j in sub]
        return len(jaxpr.eqns) + sum(size(j) for j in sub if isinstance(j, jax.extend.core.Jaxpr))

    held = size(jax.make_jaxpr(jax.grad(lambda a, b, c: jnp.sum(ffi_plant.step(p, a, b, c, 1e-3, "rk4")[1]), (0, 1, 2)))(q, q, q).jaxpr)
    moved = jax.make_jaxpr(jax.grad(lambda m_: jnp.sum(ffi_plant.step(p._replace(mass=m_), q, q, q, 1e-3, "rk4")[1])))(p.mass).jaxpr
    xla_step = size(jax.make_jaxpr(lambda a: plant.step(p, a, a, a, 1e-3, "rk4"))(q).jaxpr)
    assert size(moved) > xla_step  # differentiated parameters: the XLA VJP is there
    assert held < xla_step / 20, (held, xla_step)
