"""The plant step and the model's inverse dynamics as single Pallas kernels, for GPUs (``backend="pallas"``).

:func:`step` takes the same arguments and returns the same (q', qd') as :func:`marse_jax.plant.step`
(eq 2/3 with viscous + Coulomb friction, exact or tanh sign; semi-implicit Euler or RK4; tau and E
held over the step), and :func:`inverse_dynamics` the same tau = M(q) qdd + C qd + G (eq 2) as
:func:`marse_jax.dynamics.inverse_dynamics`; each is one Pallas kernel (Triton lowering) per call.

Why: XLA compiles one forward-dynamics evaluation of our scalar Newton-Euler code into ~36
fusions, so on a GPU an RK4 step is ~150 kernels, each a round trip of its operands through device
memory (``benchmarks/kernels.py``). At a batch of 262 144 arms that traffic, not the GL history,
bounds the closed loop (H100, float32: 7.4e7 arm-steps/s with RK4 against 1.16e8 with Euler). Here
each program of the kernel takes a block of arms, every scalar of the same code
(``dynamics._newton_euler``, ``_mass_matrix_entries``, ``_cholesky_solve``) becomes a (block,)
vector held in registers, and only q, qd and the torque cross device memory.

Layout: the arms on the lanes -- (rows, B) arrays, the n joints on rows and one zero row, padded to a
multiple of 8 (8 rows for the ETS-MARSE's 7 joints) -- so every load is
contiguous across arms. Batching: :func:`step` is written for one arm; under ``vmap`` (any operand
batched, nested vmaps too) a ``custom_vmap`` rule hands the whole batch to one kernel launch.
Reverse mode: a ``custom_vjp`` whose backward pass is one *adjoint kernel* per call: ``jax.vjp`` of
the kernel's own code traced on the (block,) vectors inside a second kernel (the forward pass
recomputed in registers, then transposed; RK4's stages written out, since a loop's VJP inside a
kernel would stack its residuals; each acceleration's adjoint by the implicit function theorem,
:func:`_acceleration_rev`, instead of the transposed mass matrix and Cholesky factorisation; only
the cotangents of inputs that carry a derivative, by symbolic zeros) -- or, with ``adjoint="xla"``,
the VJP of the XLA form (on a GPU hundreds of XLA kernels per step). Both give the gradients of
:mod:`marse_jax.plant` (tested against finite differences). Compile time on an H100 grows much
faster than the kernel (``benchmarks/kernel_compile.py``, results/bench/kernel_compile_h100.json):
the step's adjoint with masses, inertias and friction as 15 operand rows (238 kB of Triton IR)
166 s in float64, with a draws.Family compiled in (134 kB) 24 s.

Parameters: when every field the step reads is concrete (closed over), they are compiled into
the kernel as constants (the form ``benchmarks/suite.py`` times); a :class:`marse_jax.draws.Drawn`
(what ``tuning.loss.draw`` hands over) has its family compiled in and only its k coefficients z
(body mass, friction scale) as operands -- the links no draw changes are constants, the others a
few multiply-adds (configs/gpu.toml's value_and_grad, ``benchmarks/triton_ir.py``: step 78 kB
of Triton IR, adjoint 134 kB, against 152 / 238 in the next form); when only the kinematic fields (KINEMATIC) of an ArmParams are
concrete -- draws made inside the vmapped function -- those are compiled in and masses, inertias
and friction go to the kernel as 15 more (..., n) operands; when a kinematic one is traced too
(``vmap`` over stacked draws, a gradient in them) all 22 do. Operand parameters get their cotangents from the adjoint kernel too (these
forms are not timed on a GPU yet; ``benchmarks/kernel_compile.py`` compiles each kernel alone). Off a GPU the kernels run in Pallas' interpreter
(correct, slow: for tests).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from . import dynamics as D
from . import plant
from .draws import Drawn
from .params import ArmParams

def rows_for(n: int) -> int:
    """The kernel arrays' rows for n joints: n and one zero row, padded to a multiple of 8 (Triton
    block shapes; 8 for the ETS-MARSE's 7)."""
    return -(-(n + 1) // 8) * 8
BLOCK = 128  # arms per program (the default of backends.pallas)


KINEMATIC = ("alpha", "a", "d", "theta_offset", "gravity")
DYNAMIC = ("mass", "com", "inertia", "friction_viscous", "friction_coulomb")


def _compiled_in(params: ArmParams, fields):
    """The key (hashable, for the kernel caches) of ``fields`` of the parameters as float64 when
    all are concrete -- they are then compiled in -- else None (they go to the kernel as operands)."""
    try:
        P = {k: np.asarray(getattr(params, k), np.float64) for k in fields}
    except jax.errors.TracerArrayConversionError:
        return None
    return tuple((k, P[k].shape, P[k].tobytes()) for k in sorted(P))


def _unkey(key) -> dict:
    return {k: np.frombuffer(b, np.float64).reshape(s) for k, s, b in key}


N_OPERANDS = 22  # traced parameters as kernel operands: 4 kinematic, 3 gravity, mass, 3 COM, 9 inertia, 2 friction
N_OPERANDS_ID = 20  # without friction
N_KINEMATIC = 7  # the first 7 of them; with the kinematics compiled in, the other 15 (13) are operands


def _operands(params: ArmParams, dtype, friction=True, kinematic=True):
    """The parameters as kernel operands, each (..., n): alpha, a, d, theta_offset, the gravity's
    x, y, z (each repeated over the joints) -- unless ``kinematic`` is False --, mass, the COM's x,
    y, z, the 9 inertia entries (row-major), and (``friction``) the viscous and Coulomb coefficients."""
    f = lambda x: jnp.asarray(x, dtype)
    c, I = f(params.com), f(params.inertia)
    out = []
    if kinematic:
        g = f(params.gravity)
        out += [f(params.alpha), f(params.a), f(params.d), f(params.theta_offset)]
        n = params.mass.shape[-1]
        out += [jnp.broadcast_to(g[..., k, None], g.shape[:-1] + (n,)) for k in range(3)]
    out += [f(params.mass)] + [c[..., k] for k in range(3)] + [I[..., r, k] for r in range(3) for k in range(3)]
    if friction:
        out += [f(params.friction_viscous), f(params.friction_coulomb)]
    return out


class _Arm:
    """The parameters the kernel code reads, per joint: Python floats (compiled in) or (block,)
    vectors (kernel operands). ``ca``/``sa``: cos/sin of the twist."""

    def __init__(self, alpha, a, d, offset, g, links, fv=None, fc=None, constant=False):
        # dynamics.twist: cos(pi/2) is 0; compiled in, D._mul then drops the products by it
        tw = [D.twist(np.float64(x) if constant else x) for x in alpha]
        self.ca, self.sa = [float(c) if constant else c for c, _ in tw], [float(s) if constant else s for _, s in tw]
        self.a, self.d, self.offset, self.g, self.links, self.fv, self.fc = a, d, offset, g, links, fv, fc

    @classmethod
    def from_constants(cls, P):
        fl = lambda x: [float(v) for v in x]
        links = [(float(P["mass"][i]), tuple(float(P["com"][i, k]) for k in range(3)),
                  tuple(float(P["inertia"][i, r, k]) for r in range(3) for k in range(3))) for i in range(len(P["mass"]))]
        fv, fc = (fl(P["friction_viscous"]), fl(P["friction_coulomb"])) if "friction_viscous" in P else (None, None)
        return cls(fl(P["alpha"]), fl(P["a"]), fl(P["d"]), fl(P["theta_offset"]), tuple(fl(P["gravity"])), links, fv, fc, constant=True)

    @classmethod
    def from_operands(cls, rows):
        """From the kernel's operand rows (lists of n vectors each), in the order of :func:`_operands`."""
        links, fv, fc = cls._dynamic(rows[N_KINEMATIC:])
        return cls(rows[0], rows[1], rows[2], rows[3], tuple(rows[4 + k][0] for k in range(3)), links, fv, fc)

    @classmethod
    def from_kinematics(cls, K, rows):
        """The kinematic parameters compiled in (``K``: NumPy arrays), the others operand rows in the
        order of ``_operands(..., kinematic=False)``."""
        fl = lambda x: [float(v) for v in x]
        links, fv, fc = cls._dynamic(rows)
        return cls(fl(K["alpha"]), fl(K["a"]), fl(K["d"]), fl(K["theta_offset"]), tuple(fl(K["gravity"])), links, fv, fc, constant=True)

    @classmethod
    def from_family(cls, F, rows, friction=True):
        """A draws.Family's arm at the per-arm coefficients z (``rows[k][0]`` is z_k): the
        kinematics and every inertial entry no coefficient moves compiled in, the others affine in
        z, then mass, COM = h / m and the inertia about the COM = I_o - m (|c|^2 E - c c^T) (draws'
        module docstring) -- for the links a draw changes; the others exactly the constants."""
        z = [r[0] for r in rows]
        P = F.base
        aff = lambda name, idx: _affine(F.p0[name][idx], [(zk, c[name][idx]) for zk, c in zip(z, F.coef)])
        links = []
        n = len(P.mass)
        for i in range(n):
            if all(not np.any(c[n][i]) for c in F.coef for n in ("m", "h", "I_o")):
                links.append((float(P.mass[i]), tuple(float(P.com[i, k]) for k in range(3)),
                              tuple(float(P.inertia[i, r, k]) for r in range(3) for k in range(3))))
                continue
            m = aff("m", i)
            c = tuple(0.0 if D._is0(h) else h / m for h in (aff("h", (i, k)) for k in range(3)))
            cc = D._sum([D._mul(ck, ck) for ck in c])
            I = tuple(D._sum([aff("I_o", (i, r, k)), D._neg(D._mul(m, D._sum([cc if r == k else 0.0, D._neg(D._mul(c[r], c[k]))])))])
                      for r in range(3) for k in range(3))
            links.append((m, c, I))
        fv = [aff("fv", j) for j in range(n)] if friction else None
        fc = [aff("fc", j) for j in range(n)] if friction else None
        fl = lambda x: [float(v) for v in np.asarray(x)]
        return cls(fl(P.alpha), fl(P.a), fl(P.d), fl(P.theta_offset), tuple(fl(P.gravity)), links, fv, fc, constant=True)

    @staticmethod
    def _dynamic(rows):
        links = [(rows[0][i], tuple(rows[1 + k][i] for k in range(3)), tuple(rows[4 + k][i] for k in range(9))) for i in range(len(rows[0]))]
        return (links,) + ((rows[13], rows[14]) if len(rows) > 13 else (None, None))


def _affine(c0, terms):
    """c0 + sum z c (c0, c Python floats; z (block,) vectors): a Python float where no c is nonzero."""
    out = float(c0)
    for zk, ck in terms:
        if ck != 0.0:
            out = D._sum([out, zk * float(ck)])
    return out


def _links(arm: _Arm, q):
    """dynamics._links for a list of n (block,) joint-angle vectors."""
    out = []
    for i in range(len(q)):
        th = q[i] + arm.offset[i]
        ct, st = jnp.cos(th), jnp.sin(th)
        ca, sa = arm.ca[i], arm.sa[i]
        R = (ct, -st, 0.0, D._mul(ca, st), D._mul(ca, ct), D._neg(sa), D._mul(sa, st), D._mul(sa, ct), ca)
        p = (arm.a[i], D._neg(D._mul(sa, arm.d[i])), D._mul(ca, arm.d[i]))
        m, c, I = arm.links[i]
        out.append((R, p, c, I, m))
    return out


def _sign(x, smooth):
    if smooth > 0:
        return jnp.tanh(x / smooth)
    return jnp.where(x > 0, 1.0, jnp.where(x < 0, -1.0, 0.0)).astype(x.dtype)


def _friction(arm: _Arm, v, smooth):
    """plant.joint_friction for a list of n (block,) joint-velocity vectors."""
    return [arm.fv[j] * v[j] + arm.fc[j] * _sign(v[j], smooth) for j in range(len(v))]


def _acceleration(arm: _Arm, q, v, f, smooth):
    """qdd = M^-1 (f - F(v) - C v - G) (eq 3) for lists of (block,) vectors; f = tau - E."""
    return _acceleration_factored(arm, q, v, f, smooth)[0]


def _acceleration_factored(arm: _Arm, q, v, f, smooth):
    """(qdd, L): :func:`_acceleration` and the Cholesky factor of M(q) it solved with."""
    links = _links(arm, q)
    b = D._newton_euler(links, v, None, arm.g)
    fr = _friction(arm, v, smooth)
    rhs = [(f[j] - fr[j]) - b[j] for j in range(len(f))]
    L = D._cholesky_factor(D._mass_matrix_entries(links))  # M by Newton-Euler columns
    return D._cholesky_solve_factored(L, rhs), L


def _acceleration_rev(make_arm, smooth):
    """:func:`_acceleration` as a function of (rows, q, v, f) -- ``make_arm(rows)`` the parameters --
    whose reverse mode is the implicit-function adjoint instead of the transpose of its code: with
    M(q) a + b(q, v) + F(v) = f (eq 3), lambda = M^-1 a_bar (one more Cholesky solve), f_bar = lambda
    and (rows, q, v)_bar = -(d/d(rows, q, v) [M a + b + F])^T lambda at the computed a, i.e. the
    VJP of one Newton-Euler pass with the acceleration held (what dynamics.forward_dynamics's
    custom VJP does in XLA), the forward pass's Cholesky factor reused. Inside an adjoint kernel
    this replaces the transposes of the mass matrix and of the factorisation."""

    @jax.custom_vjp
    def acc(rows, q, v, f):
        return _acceleration(make_arm(rows), q, v, f, smooth)

    def fwd(rows, q, v, f):
        # (symbolic zeros: the parameters' cotangent is computed only when they carry a derivative)
        val = lambda t: jax.tree.map(lambda x: x.value, t)
        rows_perturbed = any(x.perturbed for x in jax.tree.leaves(rows))
        rows, q, v, f = val(rows), val(q), val(v), val(f)
        # the plain code, not acc (its primitive has no Triton lowering); the factor kept for bwd
        a, L = _acceleration_factored(make_arm(rows), q, v, f, smooth)
        return a, (rows, q, v, a, L, () if rows_perturbed else None)

    def bwd(res, a_bar):
        rows, q, v, a, L, flag = res
        a_bar = [jnp.zeros(z.shape, z.dtype) if isinstance(z, SymbolicZero) else z for z in a_bar]
        lam = D._cholesky_solve_factored(L, a_bar)

        def residual(q, v, rows=rows):
            arm = make_arm(rows)
            tau, fr = D._newton_euler(_links(arm, q), v, a, arm.g), _friction(arm, v, smooth)
            return [tau[j] + fr[j] for j in range(len(tau))]

        neg = lambda t: jax.tree.map(jnp.negative, t)
        if flag is None:
            qb, vb = jax.vjp(residual, q, v)[1](lam)
            return None, neg(qb), neg(vb), lam
        qb, vb, rb = jax.vjp(residual, q, v, rows)[1](lam)
        return neg(rb), neg(qb), neg(vb), lam

    acc.defvjp(fwd, bwd, symbolic_zeros=True)
    return acc


def _integrate(arm: _Arm, q, v, f, h, method, smooth, unrolled=False, accel=None):
    """plant.step's arithmetic on lists of vectors: semi-implicit Euler, or RK4 with its four
    stages as a loop inside the kernel (one copy of the dynamics: a quarter of the code for
    Triton to compile), or written out four times (``unrolled``: straight-line code, which reverse
    mode can go through inside a kernel; a loop's VJP would stack its residuals). ``accel(q, v)``:
    the acceleration at the held f (default :func:`_acceleration`; the adjoint kernel's
    :func:`_acceleration_rev`)."""
    n = range(len(q))
    accel = accel or (lambda q, v: _acceleration(arm, q, v, f, smooth))
    if method == "euler":
        a = accel(q, v)
        v1 = [v[j] + h * a[j] for j in n]
        return [q[j] + h * v1[j] for j in n], v1
    z = [jnp.zeros_like(q[0])] * len(q)
    if unrolled:
        kq, kv, aq, av = z, z, z, z
        for ci, bi in ((0.0, 1 / 6), (0.5, 2 / 6), (0.5, 2 / 6), (1.0, 1 / 6)):
            kq, kv = [v[j] + ci * h * kv[j] for j in n], accel([q[j] + ci * h * kq[j] for j in n], [v[j] + ci * h * kv[j] for j in n])
            aq, av = [aq[j] + bi * kq[j] for j in n], [av[j] + bi * kv[j] for j in n]
        return [q[j] + h * aq[j] for j in n], [v[j] + h * av[j] for j in n]

    def stage(i, c):
        kq, kv, aq, av = c
        # c_i = 0, 1/2, 1/2, 1 and b_i = 1/6, 2/6, 2/6, 1/6 as arithmetic on the stage index (Triton's
        # lowering of a select on the scalar loop index breaks at broadcasting)
        fi = jnp.asarray(i, q[0].dtype)
        lo, hi = jnp.minimum(fi, 1.0), jnp.maximum(fi - 2.0, 0.0)
        ci, bi = 0.5 * (lo + hi), (1.0 + lo - hi) / 6.0
        nq = [v[j] + ci * h * kv[j] for j in n]
        nv = accel([q[j] + ci * h * kq[j] for j in n], nq)
        return nq, nv, [aq[j] + bi * nq[j] for j in n], [av[j] + bi * nv[j] for j in n]

    _, _, aq, av = jax.lax.fori_loop(0, 4, stage, (z, z, z, z))
    return [q[j] + h * aq[j] for j in n], [v[j] + h * av[j] for j in n]


def _arm_kernel(fn, n_in: int, n_out: int, block: int, interpret: bool, num_warps: int = 4):
    """A function of ``n_in`` arrays of shape (..., n) (equal leading shapes) returning ``n_out``
    such arrays, that runs ``fn`` (lists of n (block,) vectors in, lists out) as one Pallas kernel
    over all the arms, and batches under ``vmap`` into the same single launch."""
    from jax.experimental import pallas as pl

    def launch(*xs):
        lead, n = xs[0].shape[:-1], xs[0].shape[-1]
        rows = rows_for(n)

        def kernel(*refs):
            ins = [[r[j, :] for j in range(n)] for r in refs[:n_in]]
            outs = fn(*ins)
            for r, o in zip(refs[n_in:], outs):
                for j in range(n):
                    r[j, :] = o[j]
                r[n, :] = jnp.zeros_like(o[0])

        B = int(np.prod(lead, dtype=np.int64))
        Bp = -(-B // block) * block
        lay = lambda x: jnp.pad(x.reshape(B, n).T, ((0, rows - n), (0, Bp - B)))
        spec = pl.BlockSpec((rows, block), lambda i: (0, i))
        shape = jax.ShapeDtypeStruct((rows, Bp), xs[0].dtype)
        params = None
        if not interpret:
            from jax.experimental.pallas import triton as plt  # the Triton lowering (Mosaic GPU's lacks sqrt here)

            params = plt.CompilerParams(num_warps=num_warps, num_stages=1)
        outs = pl.pallas_call(kernel, out_shape=(shape,) * n_out, grid=(Bp // block,), in_specs=[spec] * n_in,
                              out_specs=(spec,) * n_out, interpret=interpret, compiler_params=params)(*(lay(x) for x in xs))
        return tuple(o[:n, :B].T.reshape(lead + (n,)) for o in outs)

    # jitted: the kernel is traced once per operand shape, not at every call (a tuning gradient
    # launches the same kernels ~26 times: the sequential pass, the windows, their rematerialisation)
    launch = jax.jit(launch)

    @jax.custom_batching.custom_vmap
    def op(*xs):
        return launch(*xs)

    @op.def_vmap
    def _rule(axis_size, in_batched, *xs):
        # The batch axis becomes one more leading axis of every operand; op again (an outer vmap
        # calls this rule once more), so any nesting of vmaps ends in one launch over all arms.
        xs = [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, b in zip(xs, in_batched)]
        lead = jnp.broadcast_shapes(*(x.shape[:-1] for x in xs))
        return op(*(jnp.broadcast_to(x, lead + x.shape[-1:]) for x in xs)), (True,) * n_out

    return op


def _interpret(interpret):
    return jax.default_backend() != "gpu" if interpret is None else bool(interpret)


def _params_from(rows, dtype, friction=True):
    """An ArmParams from the operands of :func:`_operands` (the XLA reference of the backward
    pass; the fields the step does not read are zeros)."""
    z = jnp.zeros(rows[0].shape, dtype)
    lead = rows[0].shape[:-1]
    return ArmParams(alpha=rows[0], a=rows[1], d=rows[2], theta_offset=rows[3], gravity=jnp.stack([r[..., 0] for r in rows[4:7]], -1),
                     mass=rows[7], com=jnp.stack(rows[8:11], -1), inertia=jnp.stack(rows[11:20], -1).reshape(rows[0].shape + (3, 3)),
                     friction_viscous=rows[20] if friction else z, friction_coulomb=rows[21] if friction else z,
                     backlash=z, torque_limit=z, q_min=z, q_max=z, armature=z)


def _kinematic_rows(K, like):
    """The compiled-in kinematic parameters as the first N_KINEMATIC operand rows, shaped ``like``."""
    g = np.asarray(K["gravity"])
    rows = [K["alpha"], K["a"], K["d"], K["theta_offset"]] + [np.full(len(K["alpha"]), g[k]) for k in range(3)]
    return [jnp.broadcast_to(jnp.asarray(r, like.dtype), like.shape) for r in rows]


def _parameter_source(P, K, friction, F=None):
    """(arm, params, n): the kernel code's parameters from its operand rows (an _Arm), the XLA
    form's (an ArmParams) and the number of operand rows, for parameters all compiled in (``P``),
    the kinematic ones compiled in (``K``), a draws.Family's draw (``F``: its k coefficients the
    rows) or none."""
    if F is not None:
        def params(rows, dt):
            z = jnp.stack([r[..., 0] for r in rows], -1)
            return jax.tree.map(lambda x: jnp.asarray(x, dt), F.make(z))

        return (lambda rows: _Arm.from_family(F, rows, friction)), params, F.k
    if P is not None:
        return (lambda rows: _Arm.from_constants(P)), (lambda rows, dt: _constant_params(P, dt)), 0
    n = N_OPERANDS if friction else N_OPERANDS_ID
    if K is not None:
        return ((lambda rows: _Arm.from_kinematics(K, rows)),
                (lambda rows, dt: _params_from(_kinematic_rows(K, rows[0]) + list(rows), dt, friction)), n - N_KINEMATIC)
    return (lambda rows: _Arm.from_operands(rows)), (lambda rows, dt: _params_from(rows, dt, friction)), n


def _constant_params(P, dtype):
    z = np.zeros(len(P["mass"]) if "mass" in P else len(P["alpha"]))
    return ArmParams(**{k: np.asarray(P.get(k, z)).astype(dtype) for k in ArmParams._fields})


def _adjoint(fn, n_in: int, mask=None):
    """(inputs, the outputs' cotangents) -> the cotangents of the inputs that ``mask`` marks (default
    all), for ``fn`` on lists of vectors: the others are held constant, so no code computes theirs."""
    idx = [i for i in range(n_in) if mask is None or mask[i]]

    def adj(*xs):
        ins = list(xs[:n_in])

        def part(*p):
            full = list(ins)
            for i, x in zip(idx, p):
                full[i] = x
            return fn(*full)

        return jax.vjp(part, *(ins[i] for i in idx))[1](tuple(xs[n_in:]))

    return adj


def _kernel_op(fn, back, xla, n_in: int, n_out: int, block: int, interpret: bool, adjoint: str):
    """``fn`` as one kernel with a custom_vjp: the backward pass one adjoint kernel of ``back``
    (``fn``'s arithmetic in a form reverse mode can go through inside a kernel) or the VJP of
    ``xla`` (the same function in XLA); both return tuples of (..., n) arrays."""
    if adjoint not in ("kernel", "xla"):
        raise ValueError(f"pallas_plant: adjoint = {adjoint!r}; use 'kernel' or 'xla'")
    fused = _arm_kernel(fn, n_in, n_out, block, interpret)
    kernels = {}  # one adjoint kernel per set of perturbed inputs

    def adjoint_kernel(mask):
        if mask not in kernels:
            kernels[mask] = _arm_kernel(_adjoint(back, n_in, mask), n_in + n_out, sum(mask), block, interpret)
        return kernels[mask]

    @jax.custom_vjp
    def op(*xs):
        return fused(*xs)

    def fwd(*xs):
        # symbolic zeros: which inputs carry a derivative (in tuning the drawn plant parameters do
        # not; their cotangents -- 22 of the step's 25 inputs -- are then never computed)
        vals = tuple(x.value for x in xs)
        return op(*vals), (vals, tuple(() if x.perturbed else None for x in xs))

    def bwd(res, g):
        vals, flags = res
        mask = tuple(f is not None for f in flags)
        g = tuple(jnp.zeros(z.shape, z.dtype) if isinstance(z, SymbolicZero) else z for z in g)
        if adjoint == "xla":
            return jax.vjp(xla, *vals)[1](g)
        if not any(mask):
            return (None,) * n_in
        it = iter(adjoint_kernel(mask)(*vals, *g))
        return tuple(next(it) if m else None for m in mask)

    op.defvjp(fwd, bwd, symbolic_zeros=True)
    return op


@functools.lru_cache(maxsize=64)
def _step_op(key, kin, fam, h: float, method: str, smooth: float, block: int, interpret: bool, adjoint: str):
    """The step as a custom_vjp op of (q, v, f[, the parameter operands]); ``key``: the compiled-in
    parameters, or None when they come as operands -- all N_OPERANDS, or with ``kin`` (the
    compiled-in kinematic parameters) the N_OPERANDS - N_KINEMATIC others, or with ``fam`` (a
    draws.Family) its k coefficients."""
    unkey = lambda k: _unkey(k) if k is not None else None  # NumPy arrays: a jnp array made here would be a tracer of the first caller's trace
    arm, params, n = _parameter_source(unkey(key), unkey(kin), friction=True, F=fam)
    fn = lambda q, v, f, *rows: _integrate(arm(rows), q, v, f, h, method, smooth)
    # the adjoint runs RK4's stages written out (a loop's VJP inside a kernel would stack its
    # residuals) and the accelerations' implicit-function adjoint
    acc = _acceleration_rev(lambda rows: arm(list(rows)), smooth)

    def back(q, v, f, *rows):
        return _integrate(arm(rows), q, v, f, h, method, smooth, unrolled=True, accel=lambda q, v: acc(list(rows), q, v, f))

    def xla(q, v, f, *rows):
        return plant.step(params(rows, q.dtype), q, v, f, h, method, 0.0, smooth)

    return _kernel_op(fn, back, xla, 3 + n, 2, block, interpret, adjoint)


@functools.lru_cache(maxsize=64)
def _id_op(key, kin, fam, block: int, interpret: bool, adjoint: str):
    unkey = lambda k: _unkey(k) if k is not None else None
    arm, params, n = _parameter_source(unkey(key), unkey(kin), friction=False, F=fam)
    fn = lambda q, v, a, *rows: (_id(arm(rows), q, v, a),)

    def xla(q, v, a, *rows):
        return (D.inverse_dynamics(params(rows, q.dtype), q, v, a),)

    op = _kernel_op(fn, fn, xla, 3 + n, 1, block, interpret, adjoint)
    return lambda *xs: op(*xs)[0]


def _id(arm: _Arm, q, v, a):
    return D._newton_euler(_links(arm, q), v, a, arm.g)


def _joints(params) -> int:
    """The joint count of the parameters (an ArmParams or a draws.Drawn)."""
    return int(np.shape((params.family.base if isinstance(params, Drawn) else params).mass)[-1])


def _prepare(n, *xs):
    """The operands broadcast to one shape (..., n), ``n`` the arm's joint count; else ValueError."""
    if any(np.ndim(x) and np.shape(x)[-1] != n for x in xs):
        raise ValueError(f"pallas_plant: the joint vectors have shapes {[np.shape(x) for x in xs]} and the arm {n} joints; "
                         f"give (..., {n}) arrays")
    dt = jnp.result_type(*xs)
    xs = [jnp.asarray(x, dt) for x in xs]
    lead = jnp.broadcast_shapes(*(x.shape for x in xs))
    if len(lead) < 1 or lead[-1] < 1 or len({x.shape[-1] for x in xs if x.ndim}) > 1:
        raise ValueError(f"pallas_plant: the joint vectors have shapes {[x.shape for x in xs]}; give (..., n) arrays of one n, "
                         "the arm's joint count")
    return [jnp.broadcast_to(x, lead) for x in xs]


def step(params: ArmParams, q, qd, tau, h, method="rk4", external=0.0, friction_smooth=0.0, *, block=BLOCK, interpret=None,
         adjoint="kernel"):
    """:func:`marse_jax.plant.step` (same arguments, same result to rounding) as one Pallas kernel.
    ``h``, ``method`` and ``friction_smooth`` must be Python numbers (compiled in), as must the
    kinematic parameters; masses, inertias and friction may be traced (see the module docstring).
    ``adjoint``: how reverse mode runs -- "kernel": the VJP of the kernel's own code, traced on the
    (block,) vectors inside one adjoint kernel per call (the forward pass recomputed in registers,
    then transposed); "xla": the VJP of the XLA form (marse_jax.plant / dynamics), on a GPU hundreds
    of XLA kernels per step."""
    if method not in plant.METHODS:
        raise ValueError(f"step: method={method!r} is not one of {plant.METHODS}")
    key, kin, fam, rows = _sources(params, DYNAMIC, jnp.result_type(q, qd, tau), friction=True)
    q, qd, tau, external, *rows = _prepare(_joints(params), q, qd, tau, external, *rows)
    op = _step_op(key, kin, fam, float(h), method, float(friction_smooth), int(block), _interpret(interpret), adjoint)
    return op(q, qd, tau - external, *rows)


def inverse_dynamics(params: ArmParams, q, qd, qdd, *, block=BLOCK, interpret=None, adjoint="kernel"):
    """:func:`marse_jax.dynamics.inverse_dynamics` (tau = M qdd + C qd + G, eq 2) as one Pallas kernel."""
    key, kin, fam, rows = _sources(params, ("mass", "com", "inertia"), jnp.result_type(q, qd, qdd), friction=False)
    q, qd, qdd, *rows = _prepare(_joints(params), q, qd, qdd, *rows)
    return _id_op(key, kin, fam, int(block), _interpret(interpret), adjoint)(q, qd, qdd, *rows)


def _sources(params, dynamic, dt, friction):
    """(key, kin, family, operand rows) of the parameters (ArmParams or a draws.Drawn): see _keys;
    a Drawn's family is compiled in and its z are the rows (z_k repeated over the joints). The kernels
    have no rotor armature: a concrete nonzero one is refused (a traced one is not read)."""
    arm = (params.family.base if isinstance(params, Drawn) else params).armature
    try:
        nonzero = bool(np.any(np.asarray(arm) != 0))
    except jax.errors.TracerArrayConversionError:
        nonzero = False
    if nonzero:
        raise ValueError("pallas_plant: the kernels model no rotor armature and this arm has one; use backend 'native' or 'ffi'")
    if isinstance(params, Drawn):
        z = jnp.asarray(params.z, dt)
        return None, None, params.family, [jnp.broadcast_to(z[..., k, None], z.shape[:-1] + (len(params.family.base.mass),))
                                                for k in range(z.shape[-1])]
    key, kin = _keys(params, dynamic)
    return key, kin, None, (_operands(params, dt, friction=friction, kinematic=kin is None) if key is None else [])


def _keys(params: ArmParams, dynamic):
    """(key of all the parameters read, None) when all are concrete; (None, key of the kinematic
    ones) when only those are (parameter draws in tuning vary masses and friction); (None, None)."""
    key = _compiled_in(params, KINEMATIC + tuple(dynamic))
    return (key, None) if key is not None else (None, _compiled_in(params, KINEMATIC))
