"""One whole control period of the sampled-data loop as a single Pallas kernel (``backend="fused"``).

:func:`control_period` returns what ``loop._control_period`` returns -- the encoder reading behind
the backlash (play operator), the fractional law at the measured error (the GL sums of eqs 35-37
from the block form of :class:`marse_jax.fractional.GLBlocks`, the surface of eq 6, FPID of eq 23,
u_eq of eq 10 with the nominal model's inverse dynamics, the reaching term of eqs 22/34), the
saturation, the controller's update (the error into the block, the integral of eq 6) and
``substeps`` plant steps (eq 2/3, Euler or RK4) with the torque held -- from ONE kernel launch per
control period for the whole batch. Only the block's far parts are left to XLA: once per block of
b steps, the controller's flush (the FFT of the partitioned convolution) runs between kernels.

Why: with the plant alone in kernels (``backend="pallas"``) the rest of the step is still ~40
XLA kernels per control period on a GPU (the near-part products of the GL sums, the surface, the
law, the saturation, the updates, the layout changes in and out of the plant kernels), each a
round trip of its operands through device memory. Here each program takes a block of arms (one arm
per lane), reads its arms' block samples (7 x b numbers), far parts and state once, and writes the
new state and the one new error sample (the block buffer is updated in place: input/output aliased).

For the fractional controllers (NCFPIDSMC, NFSMC, FPID) with GL sums in blocks
(``ControlOptions.gl_block`` > 0) and the Riemann-Liouville (zero-history) GL form; every other
choice of :class:`~marse_jax.controllers.ControlOptions` is supported (the three switching
functions, eq 8's two readings, shared or separate surface order, nominal friction on or off).
Parameters of the plant and of the nominal model are compiled in when concrete, kernel operands
(one set per arm, or shared) when traced; a :class:`marse_jax.draws.Drawn` (tuning's and
Monte-Carlo's draws) has its family compiled in and only its k coefficients per arm as operands, as
in :mod:`marse_jax.pallas_plant`; gains are always operands (shared by the batch, or one
set per arm). Reverse mode: a ``custom_vjp`` whose backward pass is the VJP of the XLA control
period with the Pallas plant's kernels for the plant and the model term (whose own reverse mode is
their adjoint kernels): gradients of the native loop, only the forward pass fused. Off a GPU the
kernel runs in Pallas' interpreter (correct and slow: for tests).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as D
from .controllers import ControlOptions, Controller
from .draws import Drawn
from .fractional import GLBlocks
from .pallas_plant import DYNAMIC, KINEMATIC, _Arm, _compiled_in, _friction, _integrate, _interpret, _links, _operands, _sign, _unkey
from .params import N_JOINTS

BLOCK = 128  # arms per program
NUM_WARPS = 4  # Triton warps per program (benchmarks/fused_sweep.py tries others)
# How the kernel forms the block's direct GL products: "tile" -- per joint one (arms, b) tile of the
# block's samples and four reductions (the form timed on an H100); "loop" -- a loop over the block's
# filled slots with 28 running sums (fewer registers per thread; not timed yet)
NEAR = "tile"
COL = 8  # a 7-vector of a packed operand takes 8 columns
# Which parts of the law each controller has: (FPID, NFSMC) -- controllers._fractional_controller.
FUSABLE = {"NCFPIDSMC": (True, True), "NFSMC": (False, True), "FPID": (True, False)}
COEFS = ("K", "ki", "kd", "alpha", "head3", "lam", "c", "chead2", "ks", "phi")  # the gain rows of the kernel's coef operand
# (phi: the boundary layer, an operand so that tuning can anneal it without compiling again)
PLANT_FIELDS = KINEMATIC + DYNAMIC + ("backlash", "torque_limit")
NOMINAL_FIELDS = KINEMATIC + DYNAMIC


def check(controller: Controller, cfg, options: ControlOptions, mjx_model=None) -> None:
    """Raise ValueError, naming the setting and the fix, unless one kernel can run this loop."""
    if controller.name not in FUSABLE:
        raise ValueError(f"backend='fused' runs the fractional controllers {sorted(FUSABLE)}; {controller.name} is not one: "
                         "use backend='pallas' (the plant in kernels) or 'native'")
    if cfg.mode != "sampled":
        raise ValueError("backend='fused' runs the sampled-data loop; use mode='sampled', or backend='native' for the continuous mode")
    if not options.gl_block:
        raise ValueError("backend='fused' reads the GL sums in blocks: give ControlOptions.gl_block = b > 0 (e.g. 64)")
    if options.fractional != "gl":
        raise ValueError(f"backend='fused' has the GL (zero-history) form only; ControlOptions.fractional = "
                         f"{options.fractional!r}: use fractional='gl', or backend='pallas'")
    if mjx_model is not None:
        raise ValueError("backend='fused' steps its own plant; mjx_model is for backend='mjx'")


# ---- the kernel ---------------------------------------------------------------------------------------


def _period(x, plant: _Arm, nom: _Arm, consts, opt):
    """The control period on lists of 7 (block,) vectors (x: the kernel's per-joint inputs; ``opt``:
    the static settings). Returns (q', v', y, integral', u, s) and the new error sample."""
    J = range(N_JOINTS)
    q, v, yp, integ, E, r, rd, rdd, co = (x[k] for k in ("q", "v", "y", "integral", "E", "r", "rd", "rdd", "coef"))
    past = x["past"]
    bl, lim = consts
    y = [_play(yp[j], q[j], bl[j]) for j in J]  # the encoder reading
    e = [r[j] - y[j] for j in J]
    ed = [rd[j] - v[j] for j in J]
    e2s = [e[j] * e[j] * _sign(e[j], 0.0) for j in J]  # e^2 sign(e), eq 6 and eq 10
    c = {k: co[i] for i, k in enumerate(COEFS)}
    # the surface, eq 6 (controllers._surface): de/dt + alpha (D^mu_s e) + lambda int e^2 sign(e)
    s = [ed[j] + c["alpha"][j] * (past[j][3] + c["head3"][j] * e[j]) + c["lam"][j] * integ[j] for j in J]
    u = [jnp.zeros_like(q[0])] * N_JOINTS
    if opt["fpid"]:  # eq 23: u_bar = K_i D^-mu e + K_d D^mu e (history part), K e (newest sample and K_p)
        u = [c["ki"][j] * past[j][1] + c["kd"][j] * past[j][0] for j in J]
    if opt["nfsmc"]:  # eqs 10, 22: + F + K_s sign(s) + M a + C qd + G
        sw = opt["switch"]
        if sw == "exact":
            z = [_sign(s[j], 0.0) for j in J]
        elif sw == "tanh":
            z = [jnp.tanh(s[j] / c["phi"][j]) for j in J]
        else:
            z = [jnp.clip(s[j] / c["phi"][j], -1.0, 1.0) for j in J]
        F = _friction(nom, v, opt["smooth"]) if opt["model_friction"] else None
        u = [(u[j] + F[j] if F else u[j]) + c["ks"][j] * z[j] for j in J]
    if opt["fpid"]:
        u = [u[j] + c["K"][j] * e[j] for j in J]
    if opt["nfsmc"]:
        a = [rdd[j] + c["c"][j] * past[j][2] + c["lam"][j] * e2s[j] + c["chead2"][j] * e[j] for j in J]
        tau = D._newton_euler(_links(nom, y), v, a, nom.g)
        u = [u[j] + tau[j] for j in J]
    if lim is not None:
        u = [jnp.clip(u[j], -lim[j], lim[j]) for j in J]
    integ1 = [integ[j] + opt["T"] * e2s[j] for j in J]
    f = [u[j] - E[j] for j in J]
    hp, n = opt["T"] / opt["substeps"], opt["substeps"]
    step = lambda qv: _integrate(plant, qv[0], qv[1], f, hp, opt["method"], opt["smooth"])
    q1, v1 = step((q, v)) if n == 1 else jax.lax.fori_loop(0, n, lambda _, qv: step(qv), (q, v))
    return (q1, v1, y, integ1, u, s), e


def _play(y, x, width):
    """plant.backlash for (block,) vectors; ``width`` a float (compiled in: 0 gives x) or a vector."""
    if isinstance(width, float):
        return x if width == 0 else jnp.clip(y, x - 0.5 * width, x + 0.5 * width)
    return jnp.where(width > 0, jnp.clip(y, x - 0.5 * width, x + 0.5 * width), x)


# the kernel's operands, in order, with their widths per arm (b: the GL block); the first seven are
# always one per arm, the rest may be shared by the batch (one row)
def _layout(b, plant_rows, nominal_rows):
    names = [("q", N_JOINTS), ("v", N_JOINTS), ("y", N_JOINTS), ("integral", N_JOINTS), ("E", N_JOINTS),
             ("rbuf", N_JOINTS * b), ("far", N_JOINTS * 4 * b), ("coef", len(COEFS) * COL), ("near", N_JOINTS * 4 * 2 * b),
             ("ref", 3 * COL), ("pos", 1)]
    if plant_rows:  # traced: pallas_plant._operands' 22 rows, the backlash, the torque limit; a Drawn: its k z rows
        names.append(("plant", plant_rows * COL))
    if nominal_rows:
        names.append(("nominal", nominal_rows * COL))
    return names


def _rows(key, family, n):
    """How many 7-wide operand rows parameters take: none compiled in, a draws.Family's k, else n."""
    return 0 if key is not None else family.k if family is not None else n


def _source(params, fields):
    """(key, family) of the plant's or the nominal model's parameters: (the key of the concrete
    values, None) -- compiled in --, (None, the family) for a draws.Drawn -- its family compiled in,
    its z the operands --, or (None, None): every parameter an operand."""
    if isinstance(params, Drawn):
        return None, params.family
    return _compiled_in(params, fields), None


PER_ARM = 7  # the first PER_ARM operands of _layout are always batched
OUTS = ("q", "v", "y", "integral", "u", "s")


def _kernel_fn(statics, plant_key, nominal_key, b, names, plant_family=None, nominal_family=None):
    from jax.experimental import pallas as pl

    P = _unkey(plant_key) if plant_key is not None else None
    N = _unkey(nominal_key) if nominal_key is not None else None
    n_in = len(names)
    idx = {k: i for i, (k, _) in enumerate(names)}

    def kernel(*refs):
        ins, outs = refs[:n_in], refs[n_in:]
        col = lambda name, m, j: ins[idx[name]][:, m * COL + j]
        vec = lambda name: [ins[idx[name]][:, j] for j in range(N_JOINTS)]
        i = ins[idx["pos"]][0, 0]  # the position in the block (the same for every arm)
        x = {k: vec(k) for k in ("q", "v", "y", "integral", "E")}
        for m, k in enumerate(("r", "rd", "rdd")):
            x[k] = [col("ref", m, j) for j in range(N_JOINTS)]
        x["coef"] = [[col("coef", m, j) for j in range(N_JOINTS)] for m in range(len(COEFS))]
        rb, far, near = ins[idx["rbuf"]], ins[idx["far"]], ins[idx["near"]]
        # fractional.gl_block_past: far[j, i, o] + sum_m near[j, o, i + m] rbuf[j, m]
        if statics["near"] == "tile":  # per joint one (block, b) tile of the block's samples, 4 reductions
            past = []
            for j in range(N_JOINTS):
                tile = rb[:, j * b:(j + 1) * b]  # (block, b): this block's samples of joint j
                row = []
                for o in range(4):
                    w = near[:, pl.ds((j * 4 + o) * 2 * b + i, b)]  # (1 or block, b)
                    row.append(far[:, (j * b + i) * 4 + o] + jnp.sum(tile * w, axis=1))
                past.append(row)
        else:  # "loop": over the block's filled slots m = b - i .. b - 1 (lags >= 1), 28 accumulators
            def acc(m, sums):
                out = []
                for j in range(N_JOINTS):
                    xm = rb[:, j * b + m]
                    out += [sums[j * 4 + o] + near[:, (j * 4 + o) * 2 * b + i + m] * xm for o in range(4)]
                return out

            flat = jax.lax.fori_loop(b - i, b, acc, [far[:, (j * b + i) * 4 + o] for j in range(N_JOINTS) for o in range(4)])
            past = [flat[4 * j:4 * j + 4] for j in range(N_JOINTS)]
        x["past"] = past
        consts = lambda P: ([float(w) for w in P["backlash"]],
                            None if np.all(np.isinf(P["torque_limit"])) else [float(w) for w in P["torque_limit"]])
        rows = lambda name, n: [[col(name, m, j) for j in range(N_JOINTS)] for m in range(n)]
        if P is not None:
            plant = _Arm.from_constants(P)
            bl, lim = consts(P)
        elif plant_family is not None:  # the family's base holds the backlash and the limits (draws.Family: no z moves them)
            plant = _Arm.from_family(plant_family, rows("plant", plant_family.k))
            bl, lim = consts({k: np.asarray(getattr(plant_family.base, k), np.float64) for k in ("backlash", "torque_limit")})
        else:
            r = rows("plant", 24)
            plant = _Arm.from_operands(r[:22])
            bl, lim = r[22], r[23]
        if N is not None:
            nom = _Arm.from_constants(N)
        elif nominal_family is not None:
            nom = _Arm.from_family(nominal_family, rows("nominal", nominal_family.k))
        else:
            nom = _Arm.from_operands(rows("nominal", 22))
        res, e = _period(x, plant, nom, (bl, lim), statics)
        for ref, vals in zip(outs[:len(OUTS)], res):
            for j in range(N_JOINTS):
                ref[:, j] = vals[j].astype(ref.dtype)
        rbo = outs[len(OUTS)]  # aliased to the input block buffer: only the new sample is written
        for j in range(N_JOINTS):
            rbo[:, j * b + (b - 1 - i)] = e[j].astype(rbo.dtype)

    return kernel, n_in


@functools.lru_cache(maxsize=32)
def _op(statics_items, plant_key, nominal_key, b: int, block: int, interpret: bool, num_warps: int, plant_family=None,
        nominal_family=None):
    """The kernel as a function of the flat operands of :func:`_layout` (each with its own leading
    batch shape, () when shared), batching under ``vmap`` into the same single launch."""
    from jax.experimental import pallas as pl

    statics = dict(statics_items)
    names = _layout(b, _rows(plant_key, plant_family, 24), _rows(nominal_key, nominal_family, 22))
    kernel, n_in = _kernel_fn(statics, plant_key, nominal_key, b, names, plant_family, nominal_family)
    widths = [w for _, w in names]

    def launch(*xs):
        leads = [x.shape[:-1] for x in xs]
        lead = jnp.broadcast_shapes(*leads)
        B = int(np.prod(lead, dtype=np.int64)) if lead else 1
        Bp = -(-B // block) * block
        ops, specs = [], []
        for k, (x, w) in enumerate(zip(xs, widths)):
            if k < PER_ARM or x.shape[:-1] != ():
                x = jnp.broadcast_to(x, lead + (w,)).reshape(B, w)
                ops.append(x if Bp == B else jnp.pad(x, ((0, Bp - B), (0, 0))))
                specs.append(pl.BlockSpec((block, w), lambda p: (p, 0)))
            else:
                ops.append(x.reshape(1, w))
                specs.append(pl.BlockSpec((1, w), lambda p: (0, 0)))
        dt = xs[0].dtype
        out_shape = tuple(jax.ShapeDtypeStruct((Bp, N_JOINTS), dt) for _ in OUTS) + (jax.ShapeDtypeStruct((Bp, widths[5]), dt),)
        out_specs = tuple(pl.BlockSpec((block, N_JOINTS), lambda p: (p, 0)) for _ in OUTS) + (specs[5],)
        params = None
        if not interpret:
            from jax.experimental.pallas import triton as plt

            params = plt.CompilerParams(num_warps=num_warps, num_stages=1)
        outs = pl.pallas_call(kernel, out_shape=out_shape, grid=(Bp // block,), in_specs=specs, out_specs=out_specs,
                              input_output_aliases={5: len(OUTS)}, interpret=interpret, compiler_params=params)(*ops)
        return tuple(o[:B].reshape(lead + o.shape[-1:]) for o in outs)

    @jax.custom_batching.custom_vmap
    def op(*xs):
        return launch(*xs)

    @op.def_vmap
    def _rule(axis_size, in_batched, *xs):
        # The new axis goes in front of the batched operands' leading axes, after inserting the
        # axes they lack: an operand batched by this vmap but shared by an inner one (a plant
        # draw per rollout, under a vmap over the windows of each rollout) has fewer leading axes
        # than the others, and broadcasting from the right would pair its new axis with theirs.
        # Shared operands stay shared. op again, so any nesting of vmaps ends in one launch.
        inner = [x.shape[1:-1] if bt else x.shape[:-1] for x, bt in zip(xs, in_batched)]
        full = jnp.broadcast_shapes(*inner)

        def lift(x, bt, lead):
            if not bt:
                return x
            x = x.reshape(x.shape[:1] + (1,) * (len(full) - len(lead)) + x.shape[1:])
            return jnp.broadcast_to(x, (axis_size,) + full + x.shape[-1:])

        return op(*(lift(x, bt, ld) for x, bt, ld in zip(xs, in_batched, inner))), (True,) * (len(OUTS) + 1)

    return op


# ---- the control period ----------------------------------------------------------------------------------


def _coefs(gains, st, options):
    """The per-joint gain rows the kernel reads (COEFS), from the gains and the state's weights."""
    head = st.head
    mus = gains.mu if options.share_mu else gains.mu_s
    c = gains.alpha * (mus if options.eq8 == "paper" else 1.0)
    K = gains.kp + gains.ki * head[..., 1] + gains.kd * head[..., 0]
    rows = dict(K=K, ki=gains.ki, kd=gains.kd, alpha=gains.alpha, head3=head[..., 3], lam=gains.lam, c=c,
                chead2=c * head[..., 2], ks=gains.ks, phi=jnp.asarray(options.phi, K.dtype))
    return _pack([rows[k] for k in COEFS])


def _pack(rows):
    """(..., 7) rows -> (..., len(rows) * 8): row m in columns 8m .. 8m + 6."""
    x = jnp.stack(jnp.broadcast_arrays(*rows), -2)
    x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, COL - N_JOINTS)])
    return x.reshape(x.shape[:-2] + (x.shape[-2] * COL,))


def control_period(plant_params, nominal, controller, gains, st, q, v, y, r, rd, rdd, E, cfg, options, mjx_model=None,
                   backend="fused", *, block=None, interpret=None, num_warps=None):
    """``loop._control_period`` (same arguments, same results to rounding) as one Pallas kernel;
    ``block`` arms per program (default BLOCK), ``num_warps`` (default NUM_WARPS)."""
    check(controller, cfg, options, mjx_model)
    if not isinstance(st.gl, GLBlocks):
        raise ValueError("backend='fused': the controller state has no GL blocks (ControlOptions.gl_block = 0)")
    fpid, nfsmc = FUSABLE[controller.name]
    b = int(options.gl_block)
    statics = dict(near=NEAR, fpid=fpid, nfsmc=nfsmc, switch=options.sign, model_friction=bool(options.model_friction),
                   T=float(cfg.h), substeps=int(cfg.substeps), method=cfg.integrator, smooth=float(cfg.friction_smooth))
    pk, pf = _source(plant_params, PLANT_FIELDS)
    nk, nf = _source(nominal, NOMINAL_FIELDS)
    op = _op(tuple(sorted(statics.items())), pk, nk, b, int(block or BLOCK), _interpret(interpret), int(num_warps or NUM_WARPS), pf, nf)
    z_rows = lambda d, dt: _pack([jnp.broadcast_to(jnp.asarray(d.z, dt)[..., k, None], d.z.shape[:-1] + (N_JOINTS,))
                                  for k in range(d.family.k)])  # z_k repeated over the joints

    # phi (the boundary layer) is an argument, not read from the closure: tuning anneals it, and a
    # traced value closed over by a custom_vjp would leak out of the backward passes that re-run it
    @jax.custom_vjp
    def fused(plant_params, nominal, gains, st, q, v, y, r, rd, rdd, E, phi):
        dt = q.dtype
        gl = st.gl
        near = jnp.pad(jnp.asarray(gl.near, dt), [(0, 0)] * (gl.near.ndim - 1) + [(0, 1)])  # (.., 7, 4, 2b)
        xs = [q, v, y, st.integral, E, gl.rbuf.reshape(gl.rbuf.shape[:-2] + (-1,)), gl.far.reshape(gl.far.shape[:-3] + (-1,)),
              _coefs(gains, st, options._replace(phi=phi)).astype(dt), jnp.broadcast_to(near, near.shape[:-3] + (N_JOINTS, 4, 2 * b)).reshape(near.shape[:-3] + (-1,)),
              _pack([r, rd, rdd]).astype(dt), (gl.count % b).astype(jnp.int32).reshape(gl.count.shape + (1,))]
        if pf is not None:
            xs.append(z_rows(plant_params, dt))
        elif pk is None:
            pp = plant_params
            xs.append(_pack(_operands(pp, dt) + [jnp.asarray(pp.backlash, dt), jnp.asarray(pp.torque_limit, dt)]).astype(dt))
        if nf is not None:
            xs.append(z_rows(nominal, dt))
        elif nk is None:
            xs.append(_pack(_operands(nominal, dt)).astype(dt))
        q1, v1, y1, integ1, u, s, rbuf1 = op(*xs)
        gl1 = gl._replace(rbuf=rbuf1.reshape(gl.rbuf.shape), count=gl.count + 1)
        return q1, v1, y1, st._replace(gl=gl1, integral=integ1), u, s

    def period(*a):  # the backward pass: the control period in XLA with the plant and model terms as the
        # Pallas plant's kernels, whose reverse mode is their adjoint kernels (pallas_plant.ADJOINT)
        from .loop import _control_period

        return _control_period(*a[:2], controller, *a[2:-1], cfg, options._replace(phi=a[-1]), None, "pallas")

    def fwd(*a):
        return fused(*a), a

    def bwd(res, g):
        return jax.vjp(period, *res)[1](g)

    fused.defvjp(fwd, bwd)
    return fused(plant_params, nominal, gains, st, q, v, y, r, rd, rdd, E, jnp.asarray(options.phi))
