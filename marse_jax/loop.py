"""The closed loop: plant + controller + reference, rolled out with one ``lax.scan``.

Two ways to close the loop (docs/paper.md, "Two ways to close the loop": a literal explicit discretisation of the paper's law at
its gains diverges within a few steps, because the newest GL weight puts ~h^-mu on the newest
error):

* ``mode="continuous"`` -- the paper's idealised continuous-time analysis. The part of the law
  that is affine in the new error (every GL term's newest weight, the P and D terms) is treated
  implicitly, together with the plant's acceleration, in one linearly-implicit Euler step:
      (M/h + h K_e + K_ed) v_{k+1} = M v_k / h + u_bar + K_e (r_{k+1} - q_k) + K_ed rd_{k+1}
                                     - C v_k - G - F(v_k) - E_k,       q_{k+1} = q_k + h v_{k+1}
  The affine part is evaluated at t_{k+1}: the GL sums D^mu e, D^-mu e, D^{mu+1} e over the samples
  e_{k+1}, e_k, ... (the history holds e_0 .. e_k, the newest weight multiplies the unknown e_{k+1}),
  with the reference at t_{k+1}. Everything evaluated explicitly is taken at the one instant t_k:
  the sliding variable s(t_k) = de/dt_k + alpha D^mu e(t_k) + lambda int_0^{t_k} e^2 sign(e)
  (its own GL sum over e_k, e_{k-1}, ..., computed when e_k was solved for and carried to this
  step), the switching K_s sign(s(t_k)), lambda e_k^2 sign(e_k), the nominal model M, C, G, F at
  (q_k, v_k), and the plant's M, C, G, F and the disturbance. The logged s is s(t_{k+1}) at the
  logged time; the logged u is the torque of the step (its affine part at t_{k+1}). Lagging the
  explicit terms by one step keeps the scheme first-order accurate in h (observed order at the
  paper's gains: results/paper/README.md), like the GL sums and the integral's rectangle rule.
  One 7x7 solve per step, as for forward dynamics. No saturation or backlash (not smooth; use the
  sampled mode).
* ``mode="sampled"`` -- what a real exoskeleton runs: the controller samples the measured state
  (the encoder behind the backlash play operator) at ``control_rate``, its torque is saturated and
  held, and the plant is integrated with RK4 at ``control_rate * substeps``.

A step whose state is not finite, or that leaves physical motion -- a tracking error beyond
``LoopConfig.e_bound`` (pi rad: the arm is on the wrong side of the reference), a joint speed beyond
``qd_bound`` (100 rad/s, about 5700 deg/s: far beyond any arm motion) or an angle beyond
``q_bound`` (100 rad) -- marks the rollout as diverged (time and joint recorded); the plant state is
then frozen, so outputs stay finite. Every statistic, report and plot counts such a run as diverged.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import backends, draws, dynamics, plant
from .gradients import Pieces, Whole, Windows, layout
from .controllers import ControlOptions, Controller, Gains, LawContext, validate_gains
from .params import ArmParams, n_joints

MODES = ("continuous", "sampled")


class Trajectory(NamedTuple):
    """One closed-loop run; time on the first axis of every (steps, n) array (n joints)."""

    t: jax.Array  # (steps,) s
    q: jax.Array  # (steps, n) joint angles (the link side), rad
    qd: jax.Array  # (steps, n) joint velocities, rad/s
    q_des: jax.Array  # (steps, n) reference theta_d
    e: jax.Array  # (steps, n) tracking error theta_d - theta (of the link side)
    u: jax.Array  # (steps, n) torque applied to the plant (after saturation), N m
    s: jax.Array  # (steps, n) sliding variable (zeros for laws without one)
    diverged: jax.Array  # () bool
    diverged_time: jax.Array  # () s, inf if it did not diverge
    diverged_joint: jax.Array  # () int, joint index from 0 (-1 if it did not diverge)


class LoopConfig(NamedTuple):
    """Static settings of a rollout (hashable: every field a Python value)."""

    mode: str = "continuous"
    h: float = 1e-3  # continuous: the step; sampled: the controller period 1/control_rate
    substeps: int = 10  # sampled: plant RK4 steps per controller period
    disturbance_sigma: float = 0.0  # E(t) = sigma * randn (eq 38 has 0.5)
    disturbance_shared: bool = True  # eq 38's randn(1,1): one draw for all joints (False: per joint)
    q_bound: float = 100.0  # divergence: |q| beyond this (rad) ...
    qd_bound: float = 100.0  # ... or |qd| beyond this (rad/s) ...
    e_bound: float = math.pi  # ... or a tracking error |theta_d - theta| beyond this (rad)
    friction_smooth: float = 0.0  # > 0: tanh(qd/width) for the plant's Coulomb sign
    integrator: str = "rk4"  # sampled mode's plant integrator: "rk4" or "euler" (semi-implicit)
    unroll: int = 1  # steps per iteration of the compiled loop over steps (lax.scan's unroll; same results)
    gradient: Whole | Windows = Whole()  # how reverse mode runs (marse_jax.gradients): whole, checkpointed, truncated windows

    def validate(self) -> "LoopConfig":
        if self.mode not in MODES:
            raise ValueError(f"mode = {self.mode!r}; use one of {MODES}")
        if not self.h > 0:
            raise ValueError(f"h = {self.h}; the step must be > 0 s")
        if int(self.substeps) < 1:
            raise ValueError(f"substeps = {self.substeps}; need >= 1")
        if int(self.unroll) < 1:
            raise ValueError(f"unroll = {self.unroll}; need >= 1 (steps per loop iteration)")
        for name in ("q_bound", "qd_bound", "e_bound"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)}; the divergence bounds must be > 0")
        if self.disturbance_sigma < 0:
            raise ValueError(f"disturbance_sigma = {self.disturbance_sigma}; must be >= 0")
        if not isinstance(self.gradient, (Whole, Windows)):
            raise ValueError(f"gradient = {self.gradient!r}; use marse_jax.gradients.Whole(...) or Windows(...)")
        self.gradient.validate()
        return self


def _check_continuous_plant(plant_params: ArmParams):
    import numpy as np

    try:
        lim = np.asarray(plant_params.torque_limit)
        bl = np.asarray(plant_params.backlash)
    except jax.errors.TracerArrayConversionError:
        return
    if np.isfinite(lim).any() or (bl > 0).any():
        raise ValueError(
            "mode='continuous' has no saturation or backlash (they are not smooth, the implicit step "
            "would ignore them); use mode='sampled', or give the plant torque_limit=inf and backlash=0 "
            "(marse_jax.params.ideal does both)"
        )


def _noise_table(key, n: int, cfg: LoopConfig, dtype, joints: int):
    """The unit normal draws of E(t) for steps 0..n-1, drawn at once (one vectorised draw instead
    of one per step inside the scan: 1 us of a 12 us control step on one CPU core); step k's draw
    is that of ``fold_in(key, k)``, as a per-step draw would be. None without a disturbance.
    Drawn in the widest float enabled and rounded to the rollout's dtype: a float32 rollout sees
    the float64 one's disturbance (a float32 draw is another sample, not a rounding of it)."""
    if cfg.disturbance_sigma == 0 or key is None:
        return None
    shape = () if cfg.disturbance_shared else (joints,)
    wide = jax.dtypes.canonicalize_dtype(jnp.float64)
    return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(key, k), shape, wide))(jnp.arange(n)).astype(dtype)


def _disturbance(noise, k, cfg: LoopConfig, dtype, joints: int, scale=1.0):
    """E(t_k) of eq 38: sigma * randn, one draw for all joints (shared) or one per joint."""
    if noise is None:
        return jnp.zeros(joints, dtype)
    return jnp.broadcast_to(cfg.disturbance_sigma * scale * noise[k], (joints,)).astype(dtype)


def _bad(q, qd, e, cfg: LoopConfig):
    """(bad?, joint): a non-finite state, or one outside physical motion (the bounds of LoopConfig)."""
    ok = jnp.isfinite(q) & jnp.isfinite(qd) & jnp.isfinite(e)
    badness = jnp.maximum(jnp.maximum(jnp.abs(q) / cfg.q_bound, jnp.abs(qd) / cfg.qd_bound), jnp.abs(e) / cfg.e_bound)
    badness = jnp.where(ok, badness, jnp.inf)
    return jnp.any(badness > 1.0), jnp.argmax(badness)


class LoopState(NamedTuple):
    """What the loop carries from one step (control period) to the next."""

    q: jax.Array  # (7,) joint angles
    v: jax.Array  # (7,) joint velocities
    y: jax.Array  # (7,) sampled: the encoder reading behind the backlash; continuous: unused (q)
    s: jax.Array  # (7,) continuous: the sliding variable at the current instant t_k; sampled: unused
    ctrl: list  # the controller state's leaves that change every step
    diverged: jax.Array  # () bool
    diverged_time: jax.Array  # () s
    diverged_joint: jax.Array  # () int


def _context(nominal: ArmParams, q, qd, r, rd, rdd, friction_smooth=0.0):
    """The law's inputs at the state (q, qd); the nominal friction's Coulomb sign is smoothed as the
    plant's is (``LoopConfig.friction_smooth``), so a smoothed training loss is smooth throughout."""
    F = plant.joint_friction(nominal, qd, friction_smooth)
    return LawContext(r=r, rd=rd, rdd=rdd, e=r - q, ed=rd - qd, F=F)


def rollout(
    plant_params: ArmParams,
    nominal: ArmParams,
    controller: Controller,
    gains: Gains,
    reference,
    duration: float,
    key=None,
    *,
    cfg: LoopConfig = LoopConfig(),
    options: ControlOptions = ControlOptions(),
    q0=None,
    qd0=None,
    backend: str | backends.Plant = "native",
    disturbance_scale=1.0,
) -> Trajectory:
    """Roll the closed loop out for ``duration`` s. Pure and jit-able with ``controller``,
    ``reference``, ``duration``, ``cfg``, ``options`` and ``backend`` static; differentiable in the rest.

    ``backend``: a :class:`marse_jax.backends.Plant` or its name -- how the plant is stepped and
    the controller's model evaluated, chosen here, once:

    ``"mjx"`` / ``backends.mjx(model)``: the plant's rigid-body dynamics come from MuJoCo MJX instead
    of our Newton-Euler code (mjx.step per substep in the sampled mode, M and the bias forces from
    mjx.forward in the continuous mode; see :mod:`marse_jax.mjx_plant`). By name, the model of
    ``to_mjcf(plant_params)`` at the substep and integrator of ``cfg``; friction, saturation,
    backlash and disturbance still come from ``plant_params``.

    ``"ffi"`` (CPU, sampled mode): the plant substeps and the controller's model term
    (inverse dynamics of ``nominal``) run in the compiled C++ of :mod:`marse_jax.ffi_plant` -- the
    same model as the native one (equal to rounding), ~4x faster per RK4 step on one core, with
    compiled reverse mode too.

    ``"pallas"`` / ``backends.pallas(block=...)`` (GPU; sampled mode): the same two as single Pallas kernels
    (:mod:`marse_jax.pallas_plant`: one launch per substep for the whole batch instead of ~150 XLA
    kernels); concrete parameters are compiled in, traced ones (parameter draws) are kernel operands.
    With GL blocks of 2^k samples the blocks' flush sums its spectra in a Pallas kernel too
    (``ControlOptions.gl_flush``, :mod:`marse_jax.pallas_gl`).
    Off a GPU it runs in Pallas' interpreter (for tests only: slow).

    ``disturbance_scale`` (traced, default 1) multiplies ``cfg.disturbance_sigma``: a per-rollout
    disturbance level for Monte-Carlo draws."""
    with jax.default_matmul_precision("highest"):  # float32 products in float32, not TF32, on a GPU (fractional._einsum)
        return _rollout(plant_params, nominal, controller, gains, reference, duration, key, cfg, options, q0, qd0,
                        backend, disturbance_scale)


def gradient_windows(cfg: LoopConfig, options: ControlOptions, controller: Controller, duration: float) -> int:
    """The number of truncated-backpropagation windows of a rollout of ``duration`` s (0: no windows):
    ``Windows.steps`` rounded up to whole checkpoint (or GL) blocks, so that, e.g., windows of 64
    steps with ``checkpoint_every = 128`` are windows of 128 steps. ``Windows.sample`` picks among these."""
    b = int(options.gl_block) if controller.flush is not None else 0
    head, _, W, n_run = layout(cfg.gradient, int(round(duration / cfg.h)), b, cfg.mode == "continuous")
    return (n_run - head) // W if W else 0


def _rollout(plant_params, nominal, controller, gains, reference, duration, key, cfg, options, q0, qd0, backend,
             disturbance_scale) -> Trajectory:
    cfg.validate()
    backend = backends.get(backend, draws.params_of(plant_params), cfg.h / cfg.substeps if cfg.mode == "sampled" else cfg.h,
                           cfg.integrator)
    if not backend.drawn:  # a draws.Drawn reaches the Pallas kernels as such (its family compiled in), else as its ArmParams
        plant_params = draws.params_of(plant_params)
    if backend.terms is None and cfg.mode != "sampled":
        raise ValueError(f"backend {backend.name!r} steps the plant of the sampled-data loop; the continuous mode's implicit "
                         "step needs M and the bias forces: use backend='native' there")
    options = options.validate().resolved(backend.gl_flush)
    try:  # concrete gains are checked here; traced ones (tuning) by whoever made them
        validate_gains(gains)
    except (jax.errors.TracerBoolConversionError, jax.errors.ConcretizationTypeError):
        pass
    dt = plant_params.mass.dtype
    h = cfg.h
    n = int(round(duration / h))
    if n < 1:
        raise ValueError(f"duration = {duration} s is shorter than one step of {h} s")
    nj = n_joints(plant_params)
    if n_joints(nominal) != nj:
        raise ValueError(f"rollout: the plant has {nj} joints and the controller's model (nominal) {n_joints(nominal)}; "
                         "build both from one robot")
    if jnp.shape(gains.kp) != (nj,):
        raise ValueError(f"rollout: the gains have shape {jnp.shape(gains.kp)} and the arm {nj} joints; make them with "
                         f"make_gains(..., n_joints={nj})")
    q = jnp.zeros(nj, dt) if q0 is None else jnp.asarray(q0, dt)
    v = jnp.zeros(nj, dt) if qd0 is None else jnp.asarray(qd0, dt)
    reference = _in_dtype(reference, dt)
    r0, rd0, rdd0 = reference(jnp.asarray(0.0, dt))
    e0, ed0 = r0 - q, rd0 - v
    st = controller.init(nominal, gains, h, options, e0, ed0)
    s0 = jnp.zeros(nj, dt)
    if cfg.mode == "continuous":
        _check_continuous_plant(plant_params)
        # s(t_0) from the empty history, then e_0 enters the history
        s0 = controller.law(st, gains, _context(nominal, q, v, r0, rd0, rdd0, cfg.friction_smooth),
                            options, h)[1].at(e0, ed0)
        st = controller.update(st, gains, e0, h, options)
        step = _continuous_step
    else:
        step = _sampled_step
    # GL sums in blocks (ControlOptions.gl_block = b > 0): the controller's flush runs after every
    # b samples pushed into its history; the scans below are nested so that it does.
    b = int(options.gl_block) if controller.flush is not None else 0
    # The controller state's constant leaves (those its update and flush return unchanged: weight
    # tables, orders) are closed over by the scan body instead of carried: reverse mode then treats
    # them as loop invariants (not saved per step) and vmap does not copy them per rollout.
    # With blocks, the leaves that only the flush changes (the far parts, the delay line) are
    # constant within a block: the outer scan carries them and the inner scan closes over them.
    leaves, treedef = jax.tree.flatten(st)
    same = lambda s: [x is y for x, y in zip(leaves, jax.tree.leaves(s))]
    by_update = same(controller.update(st, gains, e0, h, options))
    by_flush = same(controller.flush(st, gains, h, options)) if b else [True] * len(leaves)
    kind = ["const" if u and f else "block" if u else "dyn" for u, f in zip(by_update, by_flush)]
    pick = lambda s, k: [a for a, c in zip(jax.tree.leaves(s), kind) if c == k]
    consts = pick(st, "const")
    split = lambda s: pick(s, "dyn")

    def merge(dyn, blockvals=(), consts=consts):
        its = {"const": iter(consts), "dyn": iter(dyn), "block": iter(blockvals)}
        return jax.tree.unflatten(treedef, [next(its[c]) for c in kind])

    carry0 = LoopState(q, v, q, s0, split(st), jnp.array(False), jnp.array(jnp.inf, dt), jnp.array(-1))
    # The steps run: with blocks, a first (shorter) block in the continuous mode -- it pushed e_0
    # before the loop and blocks are counted in samples pushed; then whole blocks (of b steps, or
    # of checkpoint_every rounded up to b), the last one padded past the end.
    head, B, W, n_run = layout(cfg.gradient, n, b, cfg.mode == "continuous")
    noise = _noise_table(key, n_run, cfg, dt, nj)

    def machinery(plant_params, nominal, gains, consts, noise, disturbance_scale, phi=options.phi):
        """The loop's pieces (step body, flush, runs of steps) over these inputs: built once for
        the rollout, and again inside the parallel windows' forward and backward rules (over
        their explicit arguments; ``phi``, the boundary layer, is one: tuning anneals it, traced)."""
        opts = options._replace(phi=phi)
        lp = Loop(plant_params, nominal, controller, gains, reference, noise, disturbance_scale, cfg, opts, backend)

        def body(carry: LoopState, k, blockvals=()):
            q, v, y, s = carry.q, carry.v, carry.y, carry.s
            (q1, v1, y1, s1, st1), out = step(lp, k, carry, merge(carry.ctrl, blockvals, consts))
            bad, joint = _bad(q1, v1, out.e, cfg)
            new_div = bad & ~carry.diverged
            t_now = out.t
            t_div = jnp.where(new_div, t_now, carry.diverged_time)
            j_div = jnp.where(new_div, joint, carry.diverged_joint)
            div = carry.diverged | bad
            keep = lambda new, old: jax.tree.map(lambda x, x_old: jnp.where(div, x_old, x), new, old)
            # Only the plant state is frozen, not the controller's: a select over it would touch every
            # leaf every step and, under vmap, give the batch axis to whatever it selects. Its history
            # may take in the diverging step's error; nothing read after the divergence depends on it.
            q1, v1, y1, s1 = keep((q1, v1, y1, s1), (q, v, y, s))
            # Once diverged, report the frozen last finite state (no torque, no surface).
            r = out.q_des
            frozen = Sample(t_now, q, v, r, r - q, jnp.zeros_like(q), jnp.zeros_like(q))
            out = keep(out, frozen)
            return LoopState(q1, v1, y1, s1, split(st1), div, t_div, j_div), out

        def flush(carry, blockvals):
            st = controller.flush(merge(carry.ctrl, blockvals, consts), gains, h, opts)
            return carry._replace(ctrl=split(st)), pick(st, "block")

        def run(carry, ks):
            """The steps ``ks`` (a multiple of b of them when b > 0), flushing after every b; with
            blocks the carry is (loop carry, block-constant leaves)."""
            if not b:  # (outputs as a plain tuple, as every other path gives them: the windows' rules rely on it)
                c, o = jax.lax.scan(body, carry, ks, unroll=int(cfg.unroll))
                return c, tuple(o)

            def blk(c, kb):
                inner, blockvals = c
                inner, o = jax.lax.scan(lambda c_, k: body(c_, k, blockvals), inner, kb, unroll=int(cfg.unroll))
                return flush(inner, blockvals), o

            c, o = jax.lax.scan(blk, carry, ks.reshape(-1, b))
            return c, _flat(o)

        @functools.partial(jax.checkpoint, prevent_cse=False)
        def block(c, kb):
            return run(c, kb)

        def segment(c, ks):
            """The steps ``ks``: with B, an outer scan over blocks of B steps that stores only the carry
            at each block boundary (gradient checkpointing: a block's inner scan is recomputed in the
            backward pass)."""
            if not B:
                return run(c, ks)
            c, o = jax.lax.scan(block, c, ks.reshape(-1, B))
            return c, _flat(o)

        return body, flush, run, segment

    body, flush, run, segment = machinery(plant_params, nominal, gains, consts, noise, disturbance_scale)
    carry = (carry0, pick(st, "block")) if b else carry0
    parts = []
    if head:
        inner, blockvals = carry
        inner, o = jax.lax.scan(lambda c_, k: body(c_, k, blockvals), inner, jnp.arange(head))
        parts.append(o)
        carry = flush(inner, blockvals) if head == b - 1 else (inner, blockvals)
    elif b == 1 and cfg.mode == "continuous":  # e_0, pushed before the loop, fills a block of one sample
        carry = flush(*carry)

    if n_run > head:  # the rest as the gradient strategy runs it (marse_jax.gradients)
        diff = (plant_params, nominal, gains, consts, noise, jnp.asarray(disturbance_scale, dt), jnp.asarray(options.phi, dt))
        carry, o = cfg.gradient.run(Pieces(segment, machinery, diff, key), carry, head, n_run, B, W)
        parts.append(o)
    outs = tuple(jnp.concatenate(xs)[:n] if len(xs) > 1 else xs[0][:n] for xs in zip(*parts))
    final = carry[0] if b else carry
    div, t_div, j_div = final.diverged, final.diverged_time, final.diverged_joint
    if n_run != n:  # padded steps ran past the end: the flags without them
        div, t_div, j_div = _flags_until(outs, n, cfg, t_div, j_div, div)
    t, qs, vs, rs, es, us, ss = outs
    return Trajectory(t, qs, vs, rs, es, us, ss, div, t_div, j_div)


def _flat(o):
    """Outputs of a scan over blocks of steps, (blocks, steps, ...) -> (blocks * steps, ...)."""
    return tuple(x.reshape((-1,) + x.shape[2:]) for x in o)


def _in_dtype(reference, dt):
    """The reference with its outputs in the rollout's dtype (a reference built from float64 tables
    would otherwise promote a float32 loop to float64 when x64 is enabled)."""

    def ref(t):
        return tuple(jnp.asarray(x, dt) for x in reference(t))

    return ref


def _flags_until(outs, n, cfg, t_div, j_div, div):
    t = outs[0]
    keep = t_div <= t[n - 1]
    return div & keep, jnp.where(keep, t_div, jnp.inf), jnp.where(keep, j_div, -1)


class Loop(NamedTuple):
    """What every step of a rollout reads (fixed over the rollout; the step functions' first argument)."""

    plant_params: ArmParams  # the plant (an ArmParams, or a draws.Drawn for a backend that takes one)
    nominal: ArmParams  # the controller's model
    controller: Controller
    gains: Gains
    reference: object  # t -> (theta_d, its first and second derivatives)
    noise: jax.Array | None  # the unit normal draws of E(t_k), (steps,) or (steps, 7); None: no disturbance
    disturbance_scale: jax.Array  # multiplies cfg.disturbance_sigma
    cfg: LoopConfig
    options: ControlOptions
    backend: backends.Plant


class Sample(NamedTuple):
    """One step's logged values (a Trajectory's time series at one instant)."""

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    q_des: jax.Array
    e: jax.Array
    u: jax.Array
    s: jax.Array


def _continuous_step(lp: Loop, k, c: LoopState, st):
    """One implicit step t_k -> t_{k+1} (the module's docstring); ``c.s`` is s(t_k), ``st`` holds
    e_0 .. e_k. Returns ((q, qd, encoder, s, controller state) at t_{k+1}, the Sample of t_{k+1})."""
    cfg, q, v = lp.cfg, c.q, c.v
    h = cfg.h
    dt = q.dtype
    t1 = (k + 1).astype(dt) * h
    r1, rd1, rdd1 = lp.reference(t1)
    r0, rd0, rdd0 = lp.reference(k.astype(dt) * h)
    # the explicit terms at t_k: e_k, de/dt_k, F(v_k) and the carried s(t_k); the reference at t_{k+1}
    ctx = _context(lp.nominal, q, v, r1, rd1, rdd1, cfg.friction_smooth)._replace(e=r0 - q, ed=rd0 - v, s=c.s)
    law, surface = lp.controller.law(st, lp.gains, ctx, lp.options, h)  # the history's sums aligned with e_{k+1}
    # the model part multiplied out, K_e and K_ed as matrices (the implicit step needs them so)
    model = dynamics.dynamics_terms(lp.nominal, q, v) if law.a_bar is not None else (None, None)
    law = law.resolve(*model)
    Mp, bp = lp.backend.terms(lp.plant_params, q, v)  # eq 2's M(q) and C(q, qd) qd + G(q) of the plant
    Fp = plant.joint_friction(lp.plant_params, v, cfg.friction_smooth)
    E = _disturbance(lp.noise, k, cfg, dt, q.shape[-1], lp.disturbance_scale)
    A = Mp / h + h * law.K_e + law.K_ed
    rhs = Mp @ v / h + law.u_bar + law.K_e @ (r1 - q) + law.K_ed @ rd1 - bp - Fp - E
    v1 = jnp.linalg.solve(A, rhs)
    q1 = q + h * v1
    e1, ed1 = r1 - q1, rd1 - v1
    u = law.at(e1, ed1)
    s1 = surface.at(e1, ed1)  # s(t_{k+1}): the GL sum over e_{k+1}, e_k, ..., the integral up to t_{k+1}
    st1 = lp.controller.update(st, lp.gains, e1, h, lp.options)
    return (q1, v1, q1, s1, st1), Sample(t1, q1, v1, r1, e1, u, s1)


def _sampled_step(lp: Loop, k, c: LoopState, st):
    """One control period of the sampled-data loop at t_k: the encoder reading behind the backlash,
    the law at the measured error, saturation, the controller's update, and ``cfg.substeps`` plant
    steps with the torque held. Returns ((q, qd, encoder, s, controller state) at the period's end,
    the Sample of t_k)."""
    cfg, pp, q, v = lp.cfg, lp.plant_params, c.q, c.v
    T = cfg.h
    dt = q.dtype
    tk = k.astype(dt) * T
    r, rd, rdd = lp.reference(tk)
    E = _disturbance(lp.noise, k, cfg, dt, q.shape[-1], lp.disturbance_scale)
    y = plant.backlash(c.y, q, pp.backlash)  # the encoder reading
    ctx = _context(lp.nominal, y, v, r, rd, rdd, cfg.friction_smooth)
    # The update first, and the law read from the updated history where the controller can
    # (Controller.law_state: the same values, the new sample's slot weighing 0 in the law's sums).
    # The law's read of the history then depends on the write, so XLA updates the buffer in place;
    # read from the old state, the read and the write were unordered and XLA copied the whole
    # buffer (rollouts x 7 x GL block) every period to keep the old one (tests/test_hlo.py).
    ctrl = lp.controller
    st1 = ctrl.update(st, lp.gains, ctx.e, T, lp.options)
    law, surface = ctrl.law(st if ctrl.law_state is None else ctrl.law_state(st, st1), lp.gains, ctx, lp.options, T)
    s_k = surface.at(ctx.e, ctx.ed)
    # The model part M a + b in one Newton-Euler pass of the nominal model at the measured state.
    u = plant.saturate(law.at(ctx.e, ctx.ed, lambda a: lp.backend.inverse_dynamics(lp.nominal, y, v, a)), pp.torque_limit)
    hp = T / cfg.substeps

    def sub(x, _):
        return lp.backend.step(pp, *x, u, hp, cfg.integrator, E, cfg.friction_smooth), None

    (q1, v1), _ = jax.lax.scan(sub, (q, v), None, length=cfg.substeps)
    return (q1, v1, y, c.s, st1), Sample(tk, q, v, r, r - q, u, s_k)
