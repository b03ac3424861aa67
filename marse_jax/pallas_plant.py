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

Layout: the arms on the lanes -- (8, B) arrays, joints on rows (one padded row) -- so every load is
contiguous across arms. Batching: :func:`step` is written for one arm; under ``vmap`` (any operand
batched, nested vmaps too) a ``custom_vmap`` rule hands the whole batch to one kernel launch.
Reverse mode: a ``custom_vjp`` whose backward pass is the VJP of the XLA form (the forward pass is
recomputed there), so gradients are those of :mod:`marse_jax.plant` and only the forward pass is
faster.

Limits: the plant parameters are compiled into the kernel as constants, so they must be concrete
(closed over, not traced: no ``vmap`` over parameter draws, no gradient in them); such a use is
refused with a message naming ``backend='native'``. Off a GPU the kernel runs in Pallas'
interpreter (correct, slow: for tests).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from . import plant
from .params import N_JOINTS, ArmParams

ROWS = 8  # joints padded to a power of two (Triton block shapes)
BLOCK = 128  # arms per program


def constants(params: ArmParams) -> dict:
    """The parameters as float64 NumPy arrays (they become literals of the kernel); ValueError if traced."""
    try:
        return {k: np.asarray(getattr(params, k), np.float64) for k in ArmParams._fields}
    except jax.errors.TracerArrayConversionError as e:
        raise ValueError("backend='pallas' compiles the plant parameters into its kernel, so they must be concrete "
                         "(closed over, not traced by jit/vmap/grad: no parameter draws, no gradient in them); "
                         "use backend='native' for that") from e


def _key(P: dict) -> tuple:
    return tuple((k, P[k].shape, P[k].tobytes()) for k in sorted(P))


def _links(P, q):
    """dynamics._links for a list of 7 (block,) joint-angle vectors, with constant parameters."""
    out = []
    for i in range(N_JOINTS):
        th = q[i] + float(P["theta_offset"][i])
        ct, st = jnp.cos(th), jnp.sin(th)
        ca, sa = float(np.cos(P["alpha"][i])), float(np.sin(P["alpha"][i]))
        R = (ct, -st, 0.0, ca * st, ca * ct, -sa, sa * st, sa * ct, ca)
        p = (float(P["a"][i]), -sa * float(P["d"][i]), ca * float(P["d"][i]))
        c = tuple(float(P["com"][i, k]) for k in range(3))
        I = tuple(float(P["inertia"][i, r, k]) for r in range(3) for k in range(3))
        out.append((R, p, c, I, float(P["mass"][i])))
    return out


def _gravity(P):
    return tuple(float(x) for x in P["gravity"])


def _sign(x, smooth):
    if smooth > 0:
        return jnp.tanh(x / smooth)
    return jnp.where(x > 0, 1.0, jnp.where(x < 0, -1.0, 0.0)).astype(x.dtype)


def _acceleration(P, q, v, f, smooth):
    """qdd = M^-1 (f - F(v) - C v - G) (eq 3) for lists of (block,) vectors; f = tau - E."""
    links = _links(P, q)
    b = D._newton_euler(links, v, None, _gravity(P))
    fr = [float(P["friction_viscous"][j]) * v[j] + float(P["friction_coulomb"][j]) * _sign(v[j], smooth) for j in range(N_JOINTS)]
    rhs = [(f[j] - fr[j]) - b[j] for j in range(N_JOINTS)]
    return D._cholesky_solve(D._mass_matrix_entries(links), rhs)


def _integrate(P, q, v, f, h, method, smooth):
    """plant.step's arithmetic on lists of vectors: semi-implicit Euler, or RK4 with its four
    stages as a loop inside the kernel (one copy of the dynamics: a quarter of the code for
    Triton to compile)."""
    n = range(N_JOINTS)
    if method == "euler":
        a = _acceleration(P, q, v, f, smooth)
        v1 = [v[j] + h * a[j] for j in n]
        return [q[j] + h * v1[j] for j in n], v1
    z = [jnp.zeros_like(q[0])] * N_JOINTS

    def stage(i, c):
        kq, kv, aq, av = c
        # c_i = 0, 1/2, 1/2, 1 and b_i = 1/6, 2/6, 2/6, 1/6 as arithmetic on the stage index (Triton's
        # lowering of a select on the scalar loop index breaks at broadcasting)
        fi = jnp.asarray(i, q[0].dtype)
        lo, hi = jnp.minimum(fi, 1.0), jnp.maximum(fi - 2.0, 0.0)
        ci, bi = 0.5 * (lo + hi), (1.0 + lo - hi) / 6.0
        nq = [v[j] + ci * h * kv[j] for j in n]
        nv = _acceleration(P, [q[j] + ci * h * kq[j] for j in n], nq, f, smooth)
        return nq, nv, [aq[j] + bi * nq[j] for j in n], [av[j] + bi * nv[j] for j in n]

    _, _, aq, av = jax.lax.fori_loop(0, 4, stage, (z, z, z, z))
    return [q[j] + h * aq[j] for j in n], [v[j] + h * av[j] for j in n]


def _arm_kernel(fn, n_in: int, n_out: int, block: int, interpret: bool, num_warps: int = 4):
    """A function of ``n_in`` arrays of shape (..., 7) (equal leading shapes) returning ``n_out``
    such arrays, that runs ``fn`` (lists of 7 (block,) vectors in, lists out) as one Pallas kernel
    over all the arms, and batches under ``vmap`` into the same single launch."""
    from jax.experimental import pallas as pl

    def kernel(*refs):
        ins = [[r[j, :] for j in range(N_JOINTS)] for r in refs[:n_in]]
        outs = fn(*ins)
        for r, o in zip(refs[n_in:], outs):
            for j in range(N_JOINTS):
                r[j, :] = o[j]
            r[N_JOINTS, :] = jnp.zeros_like(o[0])

    def launch(*xs):
        lead = xs[0].shape[:-1]
        B = int(np.prod(lead, dtype=np.int64))
        Bp = -(-B // block) * block
        lay = lambda x: jnp.pad(x.reshape(B, N_JOINTS).T, ((0, ROWS - N_JOINTS), (0, Bp - B)))
        spec = pl.BlockSpec((ROWS, block), lambda i: (0, i))
        shape = jax.ShapeDtypeStruct((ROWS, Bp), xs[0].dtype)
        params = None
        if not interpret:
            from jax.experimental.pallas import triton as plt  # the Triton lowering (Mosaic GPU's lacks sqrt here)

            params = plt.CompilerParams(num_warps=num_warps, num_stages=1)
        outs = pl.pallas_call(kernel, out_shape=(shape,) * n_out, grid=(Bp // block,), in_specs=[spec] * n_in,
                              out_specs=(spec,) * n_out, interpret=interpret, compiler_params=params)(*(lay(x) for x in xs))
        return tuple(o[:N_JOINTS, :B].T.reshape(lead + (N_JOINTS,)) for o in outs)

    @jax.custom_batching.custom_vmap
    def op(*xs):
        return launch(*xs)

    @op.def_vmap
    def _rule(axis_size, in_batched, *xs):
        # The batch axis becomes one more leading axis of every operand; op again (an outer vmap
        # calls this rule once more), so any nesting of vmaps ends in one launch over all arms.
        xs = [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape) for x, b in zip(xs, in_batched)]
        lead = jnp.broadcast_shapes(*(x.shape[:-1] for x in xs))
        return op(*(jnp.broadcast_to(x, lead + (N_JOINTS,)) for x in xs)), (True,) * n_out

    return op


def _interpret(interpret):
    return jax.default_backend() != "gpu" if interpret is None else bool(interpret)


@functools.lru_cache(maxsize=64)
def _step_op(key, h: float, method: str, smooth: float, block: int, interpret: bool):
    P = {k: np.frombuffer(b, np.float64).reshape(s) for k, s, b in key}
    params = ArmParams(**P)  # NumPy arrays: a jnp array made here would be a tracer of the first caller's trace
    fused = _arm_kernel(lambda q, v, f: _integrate(P, q, v, f, h, method, smooth), 3, 2, block, interpret)

    @jax.custom_vjp
    def op(q, v, f):
        return fused(q, v, f)

    def fwd(q, v, f):
        return op(q, v, f), (q, v, f)

    def bwd(res, g):
        xla = lambda q, v, f: plant.step(jax.tree.map(lambda x: x.astype(q.dtype), params), q, v, f, h, method, 0.0, smooth)
        return jax.vjp(xla, *res)[1](g)

    op.defvjp(fwd, bwd)
    return op


@functools.lru_cache(maxsize=64)
def _id_op(key, block: int, interpret: bool):
    P = {k: np.frombuffer(b, np.float64).reshape(s) for k, s, b in key}
    params = ArmParams(**P)  # NumPy arrays: a jnp array made here would be a tracer of the first caller's trace
    fused = _arm_kernel(lambda q, v, a: (D._newton_euler(_links(P, q), v, a, _gravity(P)),), 3, 1, block, interpret)

    @jax.custom_vjp
    def op(q, v, a):
        return fused(q, v, a)[0]

    def fwd(q, v, a):
        return op(q, v, a), (q, v, a)

    def bwd(res, g):
        xla = lambda q, v, a: D.inverse_dynamics(jax.tree.map(lambda x: x.astype(q.dtype), params), q, v, a)
        return jax.vjp(xla, *res)[1](g)

    op.defvjp(fwd, bwd)
    return op


def _prepare(*xs):
    dt = jnp.result_type(*xs)
    xs = [jnp.asarray(x, dt) for x in xs]
    lead = jnp.broadcast_shapes(*(x.shape for x in xs))
    if lead[-1:] != (N_JOINTS,):
        raise ValueError(f"pallas_plant: joint vectors must end in {N_JOINTS}; got shapes {[x.shape for x in xs]}")
    return [jnp.broadcast_to(x, lead) for x in xs]


def step(params: ArmParams, q, qd, tau, h, method="rk4", external=0.0, friction_smooth=0.0, *, block=BLOCK, interpret=None):
    """:func:`marse_jax.plant.step` (same arguments, same result to rounding) as one Pallas kernel.
    ``h``, ``method`` and ``friction_smooth`` must be Python numbers (compiled in), as must the
    parameters (see the module docstring)."""
    if method not in plant.METHODS:
        raise ValueError(f"step: method={method!r} is not one of {plant.METHODS}")
    q, qd, tau, external = _prepare(q, qd, tau, external)
    op = _step_op(_key(constants(params)), float(h), method, float(friction_smooth), int(block), _interpret(interpret))
    return op(q, qd, tau - external)


def inverse_dynamics(params: ArmParams, q, qd, qdd, *, block=BLOCK, interpret=None):
    """:func:`marse_jax.dynamics.inverse_dynamics` (tau = M qdd + C qd + G, eq 2) as one Pallas kernel."""
    q, qd, qdd = _prepare(q, qd, qdd)
    return _id_op(_key(constants(params)), int(block), _interpret(interpret))(q, qd, qdd)
