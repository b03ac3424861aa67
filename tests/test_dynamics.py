"""The arm model against independent references: MuJoCo, Lagrangian identities, finite differences."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import marse_jax as mj

N_STATES = 100
TOL_MUJOCO = 1e-10


def _params(with_person: bool):
    p = mj.etsmarse_params()
    return mj.add_human_arm(p, 75.0) if with_person else p


def _mujoco(p):
    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(p))
    return m, mujoco.MjData(m)


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (n, 7)), rng.uniform(-3.0, 3.0, (n, 7))


@pytest.mark.parametrize("with_person", [False, True])
def test_mass_matrix_and_bias_match_mujoco(with_person):
    p = _params(with_person)
    m, d = _mujoco(p)
    qs, qds = _states(N_STATES)
    M_ours = jax.jit(jax.vmap(mj.mass_matrix, (None, 0)))(p, qs)
    b_ours = jax.jit(jax.vmap(mj.bias_forces, (None, 0, 0)))(p, qs, qds)
    err_M = err_b = 0.0
    for k in range(N_STATES):
        d.qpos[:], d.qvel[:] = qs[k], qds[k]
        mujoco.mj_forward(m, d)
        M_ref = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M_ref)
        err_M = max(err_M, np.abs(M_ref - M_ours[k]).max())
        err_b = max(err_b, np.abs(d.qfrc_bias - b_ours[k]).max())
    assert err_M <= TOL_MUJOCO, f"mass_matrix differs from MuJoCo mj_fullM by {err_M:.3e}"
    assert err_b <= TOL_MUJOCO, f"bias_forces differs from MuJoCo qfrc_bias by {err_b:.3e}"


def test_forward_kinematics_and_dynamics_match_mujoco():
    p = _params(True)
    m, d = _mujoco(p)
    qs, qds = _states(20, seed=1)
    taus = np.random.default_rng(2).normal(0, 5, (20, 7))
    for q, qd, tau in zip(qs, qds, taus):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, qd, tau
        mujoco.mj_forward(m, d)
        T = np.asarray(mj.forward_kinematics(p, q))
        np.testing.assert_allclose(T[:, :3, 3], d.xpos[1:], atol=1e-12, err_msg="link origins")
        np.testing.assert_allclose(T[:, :3, :3].reshape(7, 9), d.xmat[1:], atol=1e-12, err_msg="link rotations")
        qdd = np.asarray(mj.forward_dynamics(p, q, qd, tau))
        np.testing.assert_allclose(qdd, d.qacc, rtol=1e-8, atol=1e-8, err_msg="forward_dynamics vs qacc")
        np.testing.assert_allclose(mj.inverse_dynamics(p, q, qd, qdd), tau, atol=1e-9, err_msg="ID(FD(tau))")


@pytest.mark.parametrize("with_person", [False, True])
def test_mass_matrix_symmetric_positive_definite(with_person):
    p = _params(with_person)
    qs, _ = _states(500, seed=3)
    M = np.asarray(jax.vmap(mj.mass_matrix, (None, 0))(p, qs))
    assert np.abs(M - np.swapaxes(M, 1, 2)).max() < 1e-14
    eig_min = np.linalg.eigvalsh(M).min()
    assert eig_min > 1e-6, f"M(q) not positive definite: smallest eigenvalue {eig_min:.3e}"


def _mass_matrix_derivatives(p, qs, h=1e-3):
    """dM[n, i, j, k] = dM_ij / dq_k at each qs[n], by the fourth-order central difference (error
    ~h^4 |M^(5)| + eps / h, ~1e-12 here): one vmapped program of M, not its compiled derivative
    (jacfwd of the unrolled M took ~20 s to compile on a 2-core CPU)."""
    n = len(qs)
    e = np.eye(7)
    steps = np.array([2, 1, -1, -2])
    pts = qs[:, None, None, :] + h * steps[None, :, None, None] * e[None, None, :, :]  # (n, 4, 7, 7)
    M = np.asarray(jax.jit(jax.vmap(mj.mass_matrix, (None, 0)))(p, jnp.asarray(pts.reshape(-1, 7))))
    M = M.reshape(n, 4, 7, 7, 7)  # (n, step, k, i, j)
    dM = (-M[:, 0] + 8 * M[:, 1] - 8 * M[:, 2] + M[:, 3]) / (12 * h)  # (n, k, i, j)
    return np.transpose(dM, (0, 2, 3, 1))


def test_coriolis_from_christoffel_and_skew_symmetry():
    """C(q, qd) from the Christoffel symbols of M (Lagrangian mechanics, independent of the
    Newton-Euler recursion): C qd equals bias - gravity, and Mdot - 2C is skew (which, C being from
    M's derivatives, makes it a check of M's symmetry along the motion)."""
    p = _params(True)
    qs, qds = _states(20, seed=4)
    dM = _mass_matrix_derivatives(p, qs)
    gamma = 0.5 * (dM + np.transpose(dM, (0, 1, 3, 2)) - np.transpose(dM, (0, 3, 1, 2)))
    C = np.einsum("nijk,nk->nij", gamma, qds)
    Mdot = np.einsum("nijk,nk->nij", dM, qds)
    bias = jax.jit(jax.vmap(lambda q, qd: mj.bias_forces(p, q, qd) - mj.gravity_torques(p, q)))
    Cqd_rnea = np.asarray(bias(jnp.asarray(qs), jnp.asarray(qds)))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", C, qds), Cqd_rnea, atol=1e-10,
                               err_msg="C(q,qd) qd vs Newton-Euler")
    S = Mdot - 2 * C
    assert np.abs(S + np.swapaxes(S, 1, 2)).max() < 1e-10, "Mdot - 2C is not skew-symmetric"


def test_gravity_is_gradient_of_potential():
    p = _params(True)
    qs, _ = _states(20, seed=5)
    for q in qs:
        dU = jax.grad(mj.potential_energy, argnums=1)(p, jnp.asarray(q))
        np.testing.assert_allclose(mj.gravity_torques(p, q), dU, atol=1e-12)


def test_passive_arm_conserves_energy_rk4():
    """Frictionless, unforced: T + U is constant up to RK4's truncation error, which must shrink
    like h^4 (a modelling error such as a non-conservative term would not shrink with h).
    Over 1 s: the passive 7-link arm is chaotic, and over 10 s the trajectories at 1 and 2 ms (or
    one under other XLA flags, or a model changed by 1e-16) part, so the ratio of their drifts is
    luck (measured 36, 20, 4.8); over 1 s it is 16.0 (and 15.7 between 0.5 and 1 ms)."""
    p = mj.ideal(_params(True))
    q0 = jnp.array([0.5, 0.8, -0.3, 1.0, 0.2, -0.1, 0.3])
    qd0 = jnp.array([0.5, -0.5, 1.0, 0.0, 0.5, 1.0, -1.0])
    energy = lambda q, qd: mj.kinetic_energy(p, q, qd) + mj.potential_energy(p, q)
    zero = jnp.zeros(7)
    E0 = float(energy(q0, qd0))

    def drift(h):
        def body(carry, _):
            q, qd = mj.step(p, *carry, zero, h, method="rk4")
            return (q, qd), energy(q, qd)

        _, E = jax.jit(lambda c: jax.lax.scan(body, c, None, length=round(1.0 / h)))((q0, qd0))
        assert np.isfinite(np.asarray(E)).all()
        return float(np.abs(np.asarray(E) - E0).max())

    d1, d2 = drift(1e-3), drift(2e-3)
    scale = abs(E0) + abs(float(mj.potential_energy(p, q0)))
    print(f"RK4 passive energy drift over 1 s: {d1:.3e} J at 1 ms, {d2:.3e} J at 2 ms (E0 = {E0:.3f} J)")
    assert d1 < 1e-6 * scale, f"energy drift {d1:.3e} J over 1 s at 1 ms"
    assert 12.0 < d2 / d1 < 20.0, f"drift does not shrink like a 4th-order error (x16): {d2:.3e} -> {d1:.3e}"


@pytest.mark.parametrize("impl", ["xla", "ffi"])
def test_semi_implicit_euler_and_rk4_match_mujoco_integrators(impl):
    """500 steps against MuJoCo's own Euler and RK4; "ffi" is the compiled step (ffi_plant)."""
    from marse_jax import ffi_plant

    step = mj.step if impl == "xla" else ffi_plant.step
    p = mj.ideal(_params(True))
    tau = jnp.array([1.0, -2.0, 0.5, 1.0, 0.1, -0.2, 0.05])
    q0, qd0 = np.array([0.3, 0.6, 0.1, 0.9, 0.0, 0.1, 0.2]), np.zeros(7)
    for ours, theirs in (("euler", "Euler"), ("rk4", "RK4")):
        m = mujoco.MjModel.from_xml_string(mj.to_mjcf(p, integrator=theirs))
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q0, qd0, tau
        q, qd = jnp.asarray(q0), jnp.asarray(qd0)
        stepper = jax.jit(lambda q, qd: step(p, q, qd, tau, 1e-3, method=ours))
        for _ in range(500):
            mujoco.mj_step(m, d)
            q, qd = stepper(q, qd)
        np.testing.assert_allclose(q, d.qpos, atol=1e-9, err_msg=f"{ours} positions vs MuJoCo {theirs}")
        np.testing.assert_allclose(qd, d.qvel, atol=1e-8, err_msg=f"{ours} velocities vs MuJoCo {theirs}")


def _skew_to_vec(S):
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2


def test_jacobian_matches_finite_differences():
    p = _params(False)
    qs, _ = _states(10, seed=6)
    eps = 1e-6
    for q in qs:
        J = np.asarray(mj.jacobian(p, q))
        T0 = np.asarray(mj.forward_kinematics(p, q))[-1]
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = eps
            Tp = np.asarray(mj.forward_kinematics(p, q + dq))[-1]
            Tm = np.asarray(mj.forward_kinematics(p, q - dq))[-1]
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
            w = _skew_to_vec((Tp[:3, :3] - Tm[:3, :3]) / (2 * eps) @ T0[:3, :3].T)
            np.testing.assert_allclose(J[:3, j], v, atol=1e-8, err_msg=f"linear column {j}")
            np.testing.assert_allclose(J[3:, j], w, atol=1e-8, err_msg=f"angular column {j}")


def test_ik_velocity_reproduces_cartesian_velocity():
    p = _params(False)
    q = jnp.radians(jnp.array([60.0, 50.0, 10.0, 70.0, 20.0, -10.0, 15.0]))
    xdot = jnp.array([0.05, -0.02, 0.03, 0.1, -0.2, 0.05])
    qd = mj.ik_velocity(p, q, xdot)
    J = mj.jacobian(p, q)
    np.testing.assert_allclose(J @ qd, xdot, atol=1e-10)
    # Minimum norm: qd lies in the row space of J (orthogonal to J's null space).
    null = np.linalg.svd(np.asarray(J))[2][-1]
    assert abs(null @ np.asarray(qd)) < 1e-10
    # And moving along it for a short time moves the wrist at the commanded linear velocity.
    dt = 1e-6
    dx = (mj.forward_kinematics(p, q + dt * qd)[-1, :3, 3] - mj.forward_kinematics(p, q)[-1, :3, 3]) / dt
    np.testing.assert_allclose(dx, xdot[:3], atol=1e-5)


def test_float32_runs_and_agrees_with_float64():
    p64 = _params(True)
    p32 = jax.tree.map(lambda x: x.astype(jnp.float32), p64)
    q, qd = _states(1, seed=7)
    tau = np.ones(7)
    f32 = jax.jit(mj.forward_dynamics)(p32, jnp.float32(q[0]), jnp.float32(qd[0]), jnp.float32(tau))
    f64 = mj.forward_dynamics(p64, q[0], qd[0], tau)
    assert f32.dtype == jnp.float32
    np.testing.assert_allclose(f32, f64, rtol=1e-3, atol=1e-3 * np.abs(f64).max())


def test_grad_through_dynamics_matches_finite_difference():
    p = _params(True)
    q, qd = _states(1, seed=8)
    q, qd = jnp.asarray(q[0]), jnp.asarray(qd[0])
    f = jax.jit(lambda mass: jnp.sum(mj.forward_dynamics(p._replace(mass=mass), q, qd, jnp.ones(7)) ** 2))
    g = jax.jit(jax.grad(f))(p.mass)
    # eps = 1e-4: the central difference's error is 1e-8..2e-8 relative for all three masses; at
    # 1e-6 rounding in f (~1e-6 relative there) decides whether it passes
    eps = 1e-4
    for i in (1, 3, 6):
        e = jnp.zeros(7).at[i].set(eps)
        fd = (f(p.mass + e) - f(p.mass - e)) / (2 * eps)
        np.testing.assert_allclose(g[i], fd, rtol=1e-6)


def test_forward_dynamics_vjp_matches_finite_differences_in_state_and_torque():
    """forward_dynamics has a custom reverse rule (implicit function); check it against central FD."""
    p = _params(True)
    qs, qds = _states(2, seed=9)
    tau0 = jnp.asarray(np.random.default_rng(10).normal(0, 3, 7))
    w = jnp.asarray(np.random.default_rng(11).normal(size=7))
    f = lambda q, qd, tau: jnp.dot(w, mj.forward_dynamics(p, q, qd, tau))
    grad = jax.jit(jax.grad(f, argnums=(0, 1, 2)))
    fv = jax.jit(jax.vmap(f))  # every shifted point of one state in one call (eager: ~4 000 ops dispatched per point)
    eps = 1e-6
    E = np.zeros((3, 7, 3, 7))  # [argument, component] -> a shift of (q, qd, tau)
    for arg in range(3):
        E[arg, np.arange(7), arg, np.arange(7)] = eps
    for q, qd in zip(qs, qds):
        x = np.stack([q, qd, np.asarray(tau0)])
        grads = grad(*x)
        pts = lambda sign: [jnp.asarray((x + sign * E).reshape(21, 3, 7)[:, a]) for a in range(3)]
        fd = (np.asarray(fv(*pts(1))) - np.asarray(fv(*pts(-1)))).reshape(3, 7) / (2 * eps)
        for arg, g in enumerate(grads):
            for i in range(7):
                np.testing.assert_allclose(g[i], fd[arg, i], rtol=1e-5, atol=1e-6 * max(1.0, abs(float(fd[arg, i]))))


def test_twist_has_the_exact_zeros_and_nothing_else_moves():
    """dynamics.twist: cos/sin of the DH twists with cos(+-pi/2) = 0 and sin = +-1 exactly, in
    float64 and float32, NumPy and JAX; other angles as np.cos / np.sin give them."""
    from marse_jax.dynamics import twist

    half = np.array([np.pi / 2, -np.pi / 2, 0.0, np.pi])
    for x in (half, jnp.asarray(half), jnp.asarray(half, jnp.float32)):
        c, s = twist(x)
        np.testing.assert_array_equal(np.asarray(c), [0.0, 0.0, 1.0, -1.0])
        np.testing.assert_array_equal(np.asarray(s), [1.0, -1.0, 0.0, 0.0])
    other = np.array([0.3, -1.2, 1.5707, 3.0])
    c, s = twist(jnp.asarray(other))
    np.testing.assert_allclose(np.asarray(c), np.cos(other), rtol=1e-15, atol=0)
    np.testing.assert_allclose(np.asarray(s), np.sin(other), rtol=1e-15, atol=0)


def test_public_functions_refuse_wrong_sizes_naming_the_argument():
    """A 6-vector for a 7-joint arm, a 7-vector for a 6-joint arm or parameters of mixed lengths
    would be indexed silently (JAX clamps indices); batched q would be read as one state. Each is
    refused at trace time, naming what is wrong."""
    import marse_jax as mj

    p = mj.etsmarse_params()
    z7, z6 = jnp.zeros(7), jnp.zeros(6)
    six = p._replace(**{f: getattr(p, f)[:6] for f in ("mass", "com", "inertia", "alpha", "a", "d", "theta_offset")})
    cases = [
        (lambda: mj.forward_dynamics(p, z7, z6, z7), "qd"), (lambda: mj.forward_dynamics(p, z7, z7, z6), "tau"),
        (lambda: mj.bias_forces(p, z7, z6), "qd"), (lambda: mj.mass_matrix(p, jnp.zeros((2, 7))), "q has shape"),
        (lambda: mj.mass_matrix(six, z7), "6-joint arm"), (lambda: mj.gravity_torques(six, z7), "6-joint arm"),
        (lambda: mj.forward_kinematics(six, z7), "6-joint arm"), (lambda: mj.inverse_dynamics(p, z7, z7, z6), "qdd"),
        (lambda: mj.mass_matrix(p._replace(mass=p.mass[:6]), z7), r"params.com has shape \(7, 3\); params.mass makes this a 6-joint"),
        (lambda: jax.jit(mj.forward_dynamics)(p, z7, z6, z7), "qd"),
    ]
    for f, words in cases:
        with pytest.raises(ValueError, match=words):
            f()
