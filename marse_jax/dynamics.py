"""Rigid-body kinematics and dynamics of an n-joint serial arm (eqs 1-3), modified DH.

All functions are pure, ``jit``/``vmap``/``grad``-able, and follow the dtype of ``params``.
Bias forces use the recursive Newton-Euler algorithm in Craig's modified-DH form (outward velocity
and acceleration pass, inward force pass); the mass matrix is the same map from unit joint
accelerations to torques, one column per joint, the form the Pallas kernels share (the C++ step,
csrc/plant_step.cc, uses the composite-rigid-body algorithm); forward dynamics is an unrolled
Cholesky solve of the two.

Eq (2):  M(q) qdd + C(q, qd) qd + G(q) + F(q, qd) + E(t) = tau, M including the rotors' armature
(``ArmParams.armature``, on its diagonal; zero for the ETS-MARSE).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .params import ArmParams, n_joints


def twist(alpha):
    """(cos alpha, sin alpha) of the DH twists (Table 2), a value within 8 eps of an integer snapped
    to it: cos(pi/2) is 0, not float64's 6e-17 (float32's -4e-8), so that a kernel with the
    kinematics compiled in drops the products by it at trace time (pallas_plant) and every form of
    the model (XLA, Pallas, C++, the MJCF's body positions) has the same exact zeros. NumPy in,
    NumPy out."""
    xp = np if isinstance(alpha, (float, np.floating, np.ndarray)) else jnp
    tol = 8 * np.finfo(xp.result_type(alpha)).eps

    def snap(x):
        r = xp.floor(x + 0.5)  # (round has no Triton lowering)
        return xp.where(xp.abs(x - r) < tol, r, x)

    return snap(xp.cos(alpha)), snap(xp.sin(alpha))


def link_transforms(params: ArmParams, q):
    """Per-joint rotation R_{i-1,i} (n, 3, 3) and origin p_{i-1,i} (n, 3) of frame i in frame i-1.

    Table 2: frame i = frame i-1 . RotX(alpha_{i-1}) . TransX(a_{i-1}) . RotZ(theta_i) . TransZ(d_i).
    """
    check_arm(params, q=q)
    th = q + params.theta_offset
    ca, sa = twist(params.alpha)
    ct, st = jnp.cos(th), jnp.sin(th)
    zero, one = jnp.zeros_like(th), jnp.ones_like(th)
    # RotX(alpha) @ RotZ(theta)
    R = jnp.stack(
        [
            jnp.stack([ct, -st, zero], -1),
            jnp.stack([ca * st, ca * ct, -sa], -1),
            jnp.stack([sa * st, sa * ct, ca * one], -1),
        ],
        -2,
    )
    p = jnp.stack([params.a * one, -sa * params.d, ca * params.d], -1)
    return R, p


def forward_kinematics(params: ArmParams, q):
    """World (base-frame) 4x4 poses of link frames 1..n, shape (n, 4, 4)."""
    R, p = link_transforms(params, q)
    Rw, pw = jnp.eye(3, dtype=R.dtype), jnp.zeros(3, dtype=R.dtype)
    poses = []
    for i in range(n_joints(params)):
        pw = pw + Rw @ p[i]
        Rw = Rw @ R[i]
        top = jnp.concatenate([Rw, pw[:, None]], axis=1)
        bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=R.dtype)
        poses.append(jnp.concatenate([top, bottom], axis=0))
    return jnp.stack(poses)


def jacobian(params: ArmParams, q):
    """Geometric Jacobian (6, n) of frame n's origin in the base frame: rows [linear; angular]."""
    T = forward_kinematics(params, q)
    z = T[:, :3, 2]  # joint axes in the base frame
    o = T[:, :3, 3]  # joint origins (the joint rotates frame i about its own z at its origin)
    lin = jnp.cross(z, o[-1] - o)
    return jnp.concatenate([lin.T, z.T], axis=0)


def ik_velocity(params: ArmParams, q, xdot, damping=0.0):
    """Joint velocity for a Cartesian twist ``xdot`` (6,) [v; w], eq (1): J^T (J J^T)^-1 xdot.

    ``damping`` > 0 gives the damped least-squares form J^T (J J^T + damping^2 I)^-1, which stays
    bounded near singularities (``damping=0`` is the paper's pseudo-inverse).
    """
    J = jacobian(params, q)
    A = J @ J.T + damping**2 * jnp.eye(6, dtype=J.dtype)
    return J.T @ jnp.linalg.solve(A, xdot)


# ---- Newton-Euler on scalars -------------------------------------------------------------------
# The recursions below hold every 3-vector as a tuple of 3 scalar arrays and every rotation as a
# tuple of 9: the whole computation is then elementwise arithmetic, which XLA fuses into a few
# kernels (per-op dispatch, not FLOPs, is what a 7-link arm costs on a CPU), and which ``vmap``
# turns into SIMD over the batch. ``benchmarks/plant.py`` measures the effect.


def _is0(x):
    return isinstance(x, float) and x == 0.0


def _same(a, b):
    """Both arrays of one dtype and shape: then lax's op is the operator's, bound directly (the
    operator goes through jnp's promotion and a jit wrapper: ~2.5x the trace time per op, and the
    scalar recursions here are thousands of ops)."""
    return isinstance(a, jax.Array) and isinstance(b, jax.Array) and a.dtype == b.dtype and a.shape == b.shape


def _mul(a, b):  # product that drops structural (Python-float) zeros and ones at trace time
    if _is0(a) or _is0(b):
        return 0.0
    if isinstance(a, float) and a == 1.0:
        return b
    if isinstance(b, float) and b == 1.0:
        return a
    return jax.lax.mul(a, b) if _same(a, b) else a * b


def _sum(terms):
    terms = [t for t in terms if not _is0(t)]
    if not terms:
        return 0.0
    out = terms[0]
    for t in terms[1:]:
        out = jax.lax.add(out, t) if _same(out, t) else out + t
    return out


def _neg(x):
    return 0.0 if _is0(x) else -x


def _cross(a, b):
    return tuple(
        _sum([_mul(a[j], b[k]), _neg(_mul(a[k], b[j]))]) for j, k in ((1, 2), (2, 0), (0, 1))
    )


def _add(*vs):
    return tuple(_sum(c) for c in zip(*vs))


def _mv(R, v):  # R v, R as row-major 9-tuple
    return tuple(_sum([_mul(R[3 * r + k], v[k]) for k in range(3)]) for r in range(3))


def _mtv(R, v):  # R^T v
    return tuple(_sum([_mul(R[3 * k + c], v[k]) for k in range(3)]) for c in range(3))


def _scal(s, v):
    return tuple(_mul(s, c) for c in v)


def check_arm(params: ArmParams, **vectors) -> None:
    """At trace time (free under jit): ``params`` is an n-joint arm (n = len(params.mass)) and every
    named vector has shape (n,); else ``ValueError`` naming the argument. Indexing a short vector
    would not fail (JAX clamps indices): a 6-vector would silently give a 7-joint answer."""
    n = jnp.shape(params.mass)[0] if jnp.ndim(params.mass) == 1 else 0
    if n < 1:
        raise ValueError(f"params.mass has shape {jnp.shape(params.mass)}; give one mass per joint, shape (n,) "
                         "(for many arms, jax.vmap the function)")
    for field, want in (("com", (n, 3)), ("inertia", (n, 3, 3)), ("alpha", (n,)), ("a", (n,)), ("d", (n,)), ("theta_offset", (n,))):
        got = jnp.shape(getattr(params, field))
        if got != want:
            raise ValueError(f"params.{field} has shape {got}; params.mass makes this a {n}-joint arm ({want}); "
                             f"give every per-joint field {n} entries (marse_jax.robots.load builds them from a robot file)")
    for name, v in vectors.items():
        if jnp.shape(v) != (n,):
            raise ValueError(f"{name} has shape {jnp.shape(v)}; give one value per joint of the {n}-joint arm, shape ({n},) "
                             "(for many states, jax.vmap the function)")


def _links(params: ArmParams, q):
    """Per link: R_{i-1,i} (9-tuple), p_{i-1,i}, com, inertia (9-tuple), mass, as scalars."""
    check_arm(params, q=q)
    th = q + params.theta_offset
    ct, st = jnp.cos(th), jnp.sin(th)
    ca, sa = twist(params.alpha)
    out = []
    for i in range(n_joints(params)):
        R = (ct[i], -st[i], 0.0, ca[i] * st[i], ca[i] * ct[i], -sa[i], sa[i] * st[i], sa[i] * ct[i], ca[i])
        p = (params.a[i], -sa[i] * params.d[i], ca[i] * params.d[i])
        c = tuple(params.com[i, k] for k in range(3))
        I = tuple(params.inertia[i, r, k] for r in range(3) for k in range(3))
        out.append((R, p, c, I, params.mass[i]))
    # Materialise the per-link scalars: without this barrier XLA fused them into every consumer
    # and recomputed them there (measured with an earlier jaxlib: the mass matrix 15x slower). With
    # jaxlib 0.10.2 on a CPU it no longer matters (one core, float64, traced parameters, 2000-step
    # scans: mass matrix 0.49 vs 0.43 us without it, forward dynamics 4.29 vs 4.38 us; an RK4 plant
    # step 12.8 vs 12.1 us). Kept until a GPU run shows that removing it costs nothing there.
    return jax.lax.optimization_barrier(out)


def _newton_euler(links, qd, qdd, g, first=0):
    """Craig's modified-DH Newton-Euler (eqs 6.45-6.53): joint torques for (qd, qdd) under
    base acceleration -g. ``qd``/``qdd`` are sequences of scalars (None: zero). Links before
    ``first`` are at rest (used for the mass-matrix columns)."""
    zero = 0.0
    w = wd = (zero, zero, zero)
    vd = tuple(x if _is0(x) else -x for x in g)
    n_links = len(links)
    FN = [None] * n_links
    for i in range(first, n_links):
        R, p, c, I, m = links[i]
        vd = _mtv(R, _add(_cross(wd, p), _cross(w, _cross(w, p)), vd))
        w_in = _mtv(R, w)
        wz = (zero, zero, zero if qd is None else qd[i])
        w = _add(w_in, wz)
        wd = _add(_mtv(R, wd), _cross(w_in, wz), (zero, zero, zero if qdd is None else qdd[i]))
        vdc = _add(_cross(wd, c), _cross(w, _cross(w, c)), vd)
        F = _scal(m, vdc)
        N = _add(_mv(I, wd), _cross(w, _mv(I, w)))
        FN[i] = (F, N)
    tau = [None] * n_links
    f = n = None
    for i in reversed(range(n_links)):
        R, p, c, I, m = links[i]
        F, N = FN[i] if i >= first else ((zero,) * 3, (zero,) * 3)
        n_i = _add(N, _cross(c, F))
        f_i = F
        if f is not None:
            Rc, pc = links[i + 1][0], links[i + 1][1]
            f_child = _mv(Rc, f)
            n_i = _add(n_i, _mv(Rc, n), _cross(pc, f_child))
            f_i = _add(f_i, f_child)
        f, n = f_i, n_i
        tau[i] = n[2]
    return tau


def _mass_matrix_entries(links):
    """M as an n x n nested list of scalars: column j is the Newton-Euler torque of qdd = e_j with
    zero velocity and gravity (links before j stay at rest, so their outward pass is skipped).

    The mass matrix of the XLA form (mass_matrix, dynamics_terms, forward_dynamics) and of the
    Pallas kernels. (The C++ step, csrc/plant_step.cc, uses the composite-rigid-body algorithm.)"""
    n = len(links)
    cols = []
    for j in range(n):
        e = [0.0] * n
        e[j] = 1.0
        cols.append(_newton_euler(links, None, e, (0.0, 0.0, 0.0), first=j))
    return [[cols[min(i, j)][max(i, j)] for j in range(n)] for i in range(n)]


def _cholesky_solve(M, b):
    """Solve M x = b for SPD M (nested lists of scalars) by an unrolled Cholesky factorisation."""
    return _cholesky_solve_factored(_cholesky_factor(M), b)


def _cholesky_factor(M):
    """L with M = L L^T (nested lists, None above the diagonal), unrolled."""
    n = len(M)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = M[j][j] - _sum([L[j][k] * L[j][k] for k in range(j)])
        L[j][j] = jnp.sqrt(s)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            L[i][j] = (M[i][j] - _sum([L[i][k] * L[j][k] for k in range(j)])) * inv
    return L


def _cholesky_solve_factored(L, b):
    """Solve L L^T x = b by the two triangular solves."""
    n = len(b)
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - _sum([L[i][k] * y[k] for k in range(i)])) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - _sum([L[k][i] * x[k] for k in range(i + 1, n)])) / L[i][i]
    return x


def _stack_matrix(rows):
    flat = [x for row in rows for x in row]
    return jnp.stack(jnp.broadcast_arrays(*flat)).reshape(len(rows), len(rows[0]), *jnp.shape(flat[0]))


def _armature(params: ArmParams):
    """The per-joint armature as scalars, a concrete zero as the structural 0.0 (no operation: an
    arm without rotors -- the ETS-MARSE -- compiles to the same program as before the field)."""
    a = params.armature
    n = n_joints(params)
    try:
        v = np.asarray(a)
    except jax.errors.TracerArrayConversionError:
        return [a[i] for i in range(n)]
    return [0.0 if v[i] == 0 else a[i] for i in range(n)]


def _rotor(a, qdd):
    """The rotor's torque a qdd; a traced armature that is zero gives exactly 0 (not 0 * inf = nan
    when a diverging rollout's acceleration overflows: the ETS-MARSE's rollouts flag divergence as
    they did before the field)."""
    if _is0(a):
        return 0.0
    return jnp.where(a == 0, jnp.zeros_like(qdd), a * qdd)


def _with_armature(M, arm):
    """M (nested lists) + diag(armature), eq 2's M of an arm with geared motors."""
    return [[_sum([x, arm[i]]) if i == j else x for j, x in enumerate(row)] for i, row in enumerate(M)]


def _split(v, n, name="qd"):
    if jnp.shape(v) != (n,):
        raise ValueError(f"{name} has shape {jnp.shape(v)}; give one value per joint of the {n}-joint arm, shape ({n},)")
    return [v[i] for i in range(n)]


def _g(params):
    return tuple(params.gravity[k] for k in range(3))


def _inverse_dynamics(params: ArmParams, q, qd, qdd):
    n = n_joints(params)
    qdd_ = _split(qdd, n, "qdd")
    tau = _newton_euler(_links(params, q), _split(qd, n), qdd_, _g(params))
    return jnp.stack([_sum([t, _rotor(a, x)]) for t, a, x in zip(tau, _armature(params), qdd_)])


@jax.custom_vjp
def inverse_dynamics(params: ArmParams, q, qd, qdd):
    """tau = M(q) qdd + C(q, qd) qd + G(q) of eq (2), without friction or disturbance.

    Reverse mode saves only the inputs and takes the VJP of the recursion in the backward pass
    (see _id_bwd)."""
    return _id_primal(params, q, qd, qdd)


def _id_primal(params, q, qd, qdd):
    # One Newton-Euler pass -- except on a CPU whose XLA still uses its fusion emitters (the
    # commands turn them off: sharding.cpu_codegen_flags): with qdd depending on q, as in every
    # control law, those compiled the pass 5x slower than the bias pass (15.4 vs 3.1 us per step,
    # float32, one core), and M qdd + b from dynamics_terms is the faster there. With the emitters
    # off the single pass is the faster: the 10 s CTPD rollout 96 -> 67 ms on one core.
    from .sharding import cpu_fusion_emitters_on

    if cpu_fusion_emitters_on():
        M, b = dynamics_terms(params, q, qd)
        return M @ qdd + b
    return _inverse_dynamics(params, q, qd, qdd)


def _id_fwd(params, q, qd, qdd):
    return _id_primal(params, q, qd, qdd), (params, q, qd, qdd)


def _id_bwd(res, g):
    # The VJP taken here, as one unit, is what keeps reverse mode fast: left to autodiff inside a
    # rollout's scan (plain or under jax.checkpoint) the same recursion cost 5-8 ms per control step
    # on CPU instead of ~0.2 ms (measured); the slow part was the cotangent of qd.
    _, vjp = jax.vjp(_inverse_dynamics, *res)
    return vjp(g)


inverse_dynamics.defvjp(_id_fwd, _id_bwd)
# jitted: traced once per argument shape, and a vmapped rollout batches the cached jaxpr instead of
# re-tracing the recursion (the default scenario's native value_and_grad trace 54 -> 43 s on a CPU; the
# compiled program has the same instructions). forward_dynamics is not: jitted, its trace was 1.5x
# shorter, but the compiled value_and_grad had 1.7 % more instructions and ran 4.5 % slower.
inverse_dynamics = jax.jit(inverse_dynamics)


def bias_forces(params: ArmParams, q, qd):
    """C(q, qd) qd + G(q) (eq 2, no friction)."""
    return jnp.stack(_newton_euler(_links(params, q), _split(qd, n_joints(params)), None, _g(params)))


def gravity_torques(params: ArmParams, q):
    """G(q) of eq (2)."""
    return jnp.stack(_newton_euler(_links(params, q), None, None, _g(params)))


def mass_matrix(params: ArmParams, q):
    """Joint-space inertia M(q) (n, n) of eq (2), symmetric positive definite."""
    return _stack_matrix(_with_armature(_mass_matrix_entries(_links(params, q)), _armature(params)))


@jax.checkpoint  # see inverse_dynamics
def dynamics_terms(params: ArmParams, q, qd):
    """(M(q), C(q, qd) qd + G(q)) in one pass over the links."""
    links = _links(params, q)
    M = _with_armature(_mass_matrix_entries(links), _armature(params))
    b = _newton_euler(links, _split(qd, len(links)), None, _g(params))
    return _stack_matrix(M), jnp.stack(b)


def _forward_dynamics(params: ArmParams, q, qd, tau):
    links = _links(params, q)
    n = len(links)
    b = _newton_euler(links, _split(qd, n), None, _g(params))
    _split(tau, n, "tau")
    rhs = [tau[i] - b[i] for i in range(n)]
    M = _with_armature(_mass_matrix_entries(links), _armature(params))
    return jnp.stack(_cholesky_solve(M, rhs)), M


@jax.custom_vjp
def forward_dynamics(params: ArmParams, q, qd, tau):
    """qdd = M(q)^-1 (tau - C qd - G), eq (3), by an unrolled Cholesky solve.

    Reverse mode uses the implicit-function form rather than differentiating the solve: with
    ID(p, q, qd, qdd) = M qdd + C qd + G and lambda = M^-1 g (g the cotangent of qdd),
    tau_bar = lambda and (p, q, qd)_bar = -(dID/d(p, q, qd))^T lambda: one Cholesky solve and the
    vector-Jacobian product of one Newton-Euler pass, instead of the transpose of the whole
    mass-matrix + factorisation graph (which XLA compiles very slowly).
    """
    return _forward_dynamics(params, q, qd, tau)[0]


def _fd_fwd(params, q, qd, tau):
    qdd, M = _forward_dynamics(params, q, qd, tau)
    return qdd, (params, q, qd, qdd, M)


def _fd_bwd(res, g):
    params, q, qd, qdd, M = res
    lam = jnp.stack(_cholesky_solve(M, [g[i] for i in range(len(M))]))
    _, vjp = jax.vjp(lambda p_, q_, v_: _inverse_dynamics(p_, q_, v_, qdd), params, q, qd)
    p_bar, q_bar, qd_bar = vjp(-lam)
    return p_bar, q_bar, qd_bar, lam


forward_dynamics.defvjp(_fd_fwd, _fd_bwd)


def kinetic_energy(params: ArmParams, q, qd):
    """0.5 qd^T M(q) qd."""
    return 0.5 * qd @ mass_matrix(params, q) @ qd


def potential_energy(params: ArmParams, q):
    """-sum_i m_i g . p_ci(q): potential of gravity, zero at the base origin."""
    T = forward_kinematics(params, q)
    pc = T[:, :3, 3] + jnp.einsum("iab,ib->ia", T[:, :3, :3], params.com)
    return -jnp.sum(params.mass * (pc @ params.gravity))
