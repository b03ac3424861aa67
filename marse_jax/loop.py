"""The closed loop: plant + controller + reference, rolled out with one ``lax.scan``.

Two ways to close the loop (NOTES §4: a literal explicit discretisation of the paper's law at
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

from . import draws, dynamics, plant
from .controllers import ControlOptions, Controller, Gains, LawContext, validate_gains
from .params import N_JOINTS, ArmParams

MODES = ("continuous", "sampled")
BACKENDS = ("native", "mjx", "ffi", "pallas")


class Trajectory(NamedTuple):
    """One closed-loop run; time on the first axis of every (n, 7) array."""

    t: jax.Array  # (n,) s
    q: jax.Array  # (n, 7) joint angles (the link side), rad
    qd: jax.Array  # (n, 7) joint velocities, rad/s
    q_des: jax.Array  # (n, 7) reference theta_d
    e: jax.Array  # (n, 7) tracking error theta_d - theta (of the link side)
    u: jax.Array  # (n, 7) torque applied to the plant (after saturation), N m
    s: jax.Array  # (n, 7) sliding variable (zeros for laws without one)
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
    checkpoint_every: int = 0  # > 0: rematerialise blocks of this many steps in reverse mode
    integrator: str = "rk4"  # sampled mode's plant integrator: "rk4" or "euler" (semi-implicit)
    unroll: int = 1  # steps per iteration of the compiled loop over steps (lax.scan's unroll; same results)
    grad_window: int = 0  # > 0: truncated backpropagation -- the state's derivative is cut every this many steps
    parallel_windows: bool = False  # with grad_window: the windows' backward passes side by side (same values and gradient)
    window_sample: int = 0  # > 0, with parallel_windows: differentiate only this many of the windows, drawn per
    # rollout from its key, their gradients scaled by (windows / this): an unbiased estimate of the truncated gradient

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
        if int(self.grad_window) < 0:
            raise ValueError(f"grad_window = {self.grad_window}; need >= 0 (0: no truncation)")
        if int(self.window_sample) < 0 or (int(self.window_sample) > 0 and not (self.parallel_windows and int(self.grad_window) > 0)):
            raise ValueError(f"window_sample = {self.window_sample}; need >= 0, and > 0 only with grad_window > 0 and "
                             "parallel_windows = True (it picks which of the parallel windows are differentiated)")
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


def _noise_table(key, n: int, cfg: LoopConfig, dtype):
    """The unit normal draws of E(t) for steps 0..n-1, drawn at once (one vectorised draw instead
    of one per step inside the scan: 1 us of a 12 us control step on one CPU core); step k's draw
    is that of ``fold_in(key, k)``, as a per-step draw would be. None without a disturbance.
    Drawn in the widest float enabled and rounded to the rollout's dtype: a float32 rollout sees
    the float64 one's disturbance (a float32 draw is another sample, not a rounding of it)."""
    if cfg.disturbance_sigma == 0 or key is None:
        return None
    shape = () if cfg.disturbance_shared else (N_JOINTS,)
    wide = jax.dtypes.canonicalize_dtype(jnp.float64)
    return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(key, k), shape, wide))(jnp.arange(n)).astype(dtype)


def _disturbance(noise, k, cfg: LoopConfig, dtype, scale=1.0):
    """E(t_k) of eq 38: sigma * randn, one draw for all joints (shared) or one per joint."""
    if noise is None:
        return jnp.zeros(N_JOINTS, dtype)
    return jnp.broadcast_to(cfg.disturbance_sigma * scale * noise[k], (N_JOINTS,)).astype(dtype)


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
    backend: str = "native",
    mjx_model=None,
    disturbance_scale=1.0,
) -> Trajectory:
    """Roll the closed loop out for ``duration`` s. Pure and jit-able with ``controller``,
    ``reference``, ``duration``, ``cfg``, ``options`` and ``backend`` static; differentiable in the rest.

    ``backend="mjx"``: the plant's rigid-body dynamics come from MuJoCo MJX instead of our
    Newton-Euler code (mjx.step per substep in the sampled mode, M and the bias forces from
    mjx.forward in the continuous mode; see :mod:`marse_jax.mjx_plant`). ``mjx_model`` defaults to
    the model of ``to_mjcf(plant_params)`` at the substep and integrator of ``cfg``; friction,
    saturation, backlash and disturbance still come from ``plant_params``.

    ``backend="ffi"`` (CPU, sampled mode): the plant substeps and the controller's model term
    (inverse dynamics of ``nominal``) run in the compiled C++ of :mod:`marse_jax.ffi_plant` -- the
    same model as the native one (equal to rounding), ~4x faster per RK4 step on one core, with
    compiled reverse mode too.

    ``backend="pallas"`` (GPU; sampled mode): the same two as single Pallas kernels
    (:mod:`marse_jax.pallas_plant`: one launch per substep for the whole batch instead of ~150 XLA
    kernels); concrete parameters are compiled in, traced ones (parameter draws) are kernel operands.
    With GL blocks of 2^k samples the blocks' flush sums its spectra in a Pallas kernel too
    (``ControlOptions.gl_flush``, :mod:`marse_jax.pallas_gl`).
    Off a GPU it runs in Pallas' interpreter (for tests only: slow).

    ``disturbance_scale`` (traced, default 1) multiplies ``cfg.disturbance_sigma``: a per-rollout
    disturbance level for Monte-Carlo draws."""
    with jax.default_matmul_precision("highest"):  # float32 products in float32, not TF32, on a GPU (fractional._einsum)
        return _rollout(plant_params, nominal, controller, gains, reference, duration, key, cfg, options, q0, qd0,
                        backend, mjx_model, disturbance_scale)


def _layout(n: int, b: int, cfg: LoopConfig):
    """How a rollout of ``n`` steps runs, with GL blocks of ``b`` (0: none): ``(head, B, W, n_run)``
    -- a first shorter block of ``head`` steps, checkpoint blocks of ``B`` steps (0: none), gradient
    windows of ``W`` steps (0: none) and ``n_run >= n`` steps run in all (the last block padded)."""
    unit = max(b, 1)
    head = min((b - (1 if cfg.mode == "continuous" else 0) % b) % b, n) if b else 0
    rest = n - head
    B = int(cfg.checkpoint_every)
    B = -(-B // unit) * unit if B > 0 and rest > B else 0
    # Truncated backpropagation (cfg.grad_window = W > 0): the steps run in windows of W (rounded
    # up to whole checkpoint or GL blocks) and the carried state -- plant, encoder, controller and
    # its GL history -- enters every window after the first with its derivative cut
    # (stop_gradient): the gradient is then the sum over windows of each window's cost's gradient
    # with the window's initial state held, which does not grow with the horizon as the full
    # pathwise gradient of a long closed loop does (README, Tuning). The values are unchanged.
    W = int(cfg.grad_window)
    W = -(-W // max(B, unit)) * max(B, unit) if 0 < W < rest else 0
    n_run = head + (-(-rest // W) * W if W else -(-rest // B) * B if B else -(-rest // unit) * unit)
    return head, B, W, n_run


def gradient_windows(cfg: LoopConfig, options: ControlOptions, controller: Controller, duration: float) -> int:
    """The number of truncated-backpropagation windows of a rollout of ``duration`` s (0: no windows):
    ``cfg.grad_window`` rounded up to whole checkpoint (or GL) blocks, so that, e.g., windows of 64
    steps with ``checkpoint_every = 128`` are windows of 128 steps. ``window_sample`` picks among these."""
    b = int(options.gl_block) if controller.flush is not None else 0
    head, _, W, n_run = _layout(int(round(duration / cfg.h)), b, cfg)
    return (n_run - head) // W if W else 0


def _rollout(plant_params, nominal, controller, gains, reference, duration, key, cfg, options, q0, qd0, backend,
             mjx_model, disturbance_scale) -> Trajectory:
    cfg.validate()
    if backend != "pallas":  # a draws.Drawn reaches the Pallas kernels as such (its family compiled in), else as its ArmParams
        plant_params = draws.params_of(plant_params)
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r}; use one of {BACKENDS}")
    if backend in ("ffi", "pallas") and cfg.mode != "sampled":
        raise ValueError(f"backend={backend!r} steps the plant of the sampled-data loop; the continuous mode's implicit "
                         "step needs M and the bias forces: use backend='native' there")
    if backend == "ffi":
        from .ffi_plant import available

        ok, why = available()
        if not ok:
            raise RuntimeError(why)
    if backend == "mjx" and mjx_model is None:
        from .mjx_plant import mjx_model as _build

        mjx_model = _build(plant_params, cfg.h / cfg.substeps if cfg.mode == "sampled" else cfg.h, cfg.integrator)
    options = options.validate().resolved(backend)
    try:  # concrete gains are checked here; traced ones (tuning) by whoever made them
        validate_gains(gains)
    except (jax.errors.TracerBoolConversionError, jax.errors.ConcretizationTypeError):
        pass
    dt = plant_params.mass.dtype
    h = cfg.h
    n = int(round(duration / h))
    if n < 1:
        raise ValueError(f"duration = {duration} s is shorter than one step of {h} s")
    q = jnp.zeros(N_JOINTS, dt) if q0 is None else jnp.asarray(q0, dt)
    v = jnp.zeros(N_JOINTS, dt) if qd0 is None else jnp.asarray(qd0, dt)
    reference = _in_dtype(reference, dt)
    r0, rd0, rdd0 = reference(jnp.asarray(0.0, dt))
    e0, ed0 = r0 - q, rd0 - v
    st = controller.init(nominal, gains, h, options, e0, ed0)
    s0 = jnp.zeros(N_JOINTS, dt)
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
    head, B, W, n_run = _layout(n, b, cfg)
    noise = _noise_table(key, n_run, cfg, dt)

    def machinery(plant_params, nominal, gains, consts, noise, disturbance_scale, mjx_model=mjx_model, phi=options.phi):
        """The loop's pieces (step body, flush, runs of steps) over these inputs: built once for
        the rollout, and again inside the parallel windows' forward and backward rules (over
        their explicit arguments; ``phi``, the boundary layer, is one: tuning anneals it, traced)."""
        opts = options._replace(phi=phi)

        def body(carry, k, blockvals=()):
            q, v, y, s, dyn, div, t_div, j_div = carry
            st = merge(dyn, blockvals, consts)
            (q1, v1, y1, s1, st1), out = step(plant_params, nominal, controller, gains, reference, noise, cfg, opts, k, q, v, y, s, st,
                                              mjx_model, disturbance_scale, backend)
            bad, joint = _bad(q1, v1, out[4], cfg)
            new_div = bad & ~div
            t_now = out[0]
            t_div = jnp.where(new_div, t_now, t_div)
            j_div = jnp.where(new_div, joint, j_div)
            div = div | bad
            keep = lambda new, old: jax.tree.map(lambda x, x_old: jnp.where(div, x_old, x), new, old)
            # Only the plant state is frozen, not the controller's: a select over it would touch every
            # leaf every step and, under vmap, give the batch axis to whatever it selects. Its history
            # may take in the diverging step's error; nothing read after the divergence depends on it.
            q1, v1, y1, s1 = keep((q1, v1, y1, s1), (q, v, y, s))
            # Once diverged, report the frozen last finite state (no torque, no surface).
            r = out[3]
            frozen = (t_now, q, v, r, r - q, jnp.zeros_like(q), jnp.zeros_like(q))
            out = keep(out, frozen)
            return LoopState(q1, v1, y1, s1, split(st1), div, t_div, j_div), out

        def flush(carry, blockvals):
            st = controller.flush(merge(carry.ctrl, blockvals, consts), gains, h, opts)
            return carry._replace(ctrl=split(st)), pick(st, "block")

        def run(carry, ks):
            """The steps ``ks`` (a multiple of b of them when b > 0), flushing after every b; with
            blocks the carry is (loop carry, block-constant leaves)."""
            if not b:
                return jax.lax.scan(body, carry, ks, unroll=int(cfg.unroll))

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

    if W and cfg.parallel_windows:
        # The windows side by side (cfg.parallel_windows): a forward pass over the whole horizon
        # keeps the state at every checkpoint block's start (what rematerialisation keeps), and
        # the backward pass runs all windows at once as one batch, each window's blocks in
        # reverse (recomputed from their kept states, then differentiated), its cotangent cut at
        # the window's start: the same values and the same truncated gradient as one window after
        # the other, with ~W steps of sequential work in the backward pass instead of n (a GPU
        # at a small batch runs ten times the rollouts in about the time of one).
        diff = (plant_params, nominal, gains, consts, noise, jnp.asarray(disturbance_scale, dt), mjx_model, jnp.asarray(options.phi, dt))
        nw = (n_run - head) // W
        chosen = None
        if 0 < int(cfg.window_sample) < nw:  # which windows this rollout differentiates: from its own key, apart from the noise
            if key is None:
                raise ValueError("LoopConfig.window_sample draws the windows to differentiate from the rollout's key; give a key")
            chosen = jax.random.permutation(jax.random.fold_in(key, WINDOW_SALT), nw)[:int(cfg.window_sample)]
        o, carry = _parallel_windows(machinery, diff, carry, head, nw, W, B or W, chosen)
        parts.append(o)
    elif W:
        def window(c, x):
            i, ks = x
            c = jax.tree.map(lambda a: jnp.where(i > 0, jax.lax.stop_gradient(a), a), c)
            return segment(c, ks)

        nw = (n_run - head) // W
        carry, o = jax.lax.scan(window, carry, (jnp.arange(nw), head + jnp.arange(nw * W).reshape(nw, W)))
        parts.append(_flat(o))
    elif n_run > head:
        carry, o = segment(carry, head + jnp.arange(n_run - head))
        parts.append(o)
    outs = tuple(jnp.concatenate(xs)[:n] if len(xs) > 1 else xs[0][:n] for xs in zip(*parts))
    final = carry[0] if b else carry
    div, t_div, j_div = final.diverged, final.diverged_time, final.diverged_joint
    if n_run != n:  # padded steps ran past the end: the flags without them
        div, t_div, j_div = _flags_until(outs, n, cfg, t_div, j_div, div)
    t, qs, vs, rs, es, us, ss = outs
    return Trajectory(t, qs, vs, rs, es, us, ss, div, t_div, j_div)


WINDOW_SALT = 0x57A1  # folded into a rollout's key to draw its windows for LoopConfig.window_sample


def _parallel_windows(machinery, diff, carry, head, nw, W, Bk, pick=None):
    """(outputs, final carry) of ``nw`` windows of ``W`` steps from step ``head``, run in blocks of
    ``Bk`` steps by ``machinery(*diff)``'s ``run``; reverse mode as described in ``_rollout``.
    ``pick`` (m window indices, or None: all): the backward pass differentiates only these windows
    and scales their sum by nw / m (LoopConfig.window_sample)."""
    nb = W // Bk
    # the step indices, made where they are used: an array made here would be a value of the
    # enclosing trace closed over by the rules below, which JAX may trace again later (under a
    # kernel's custom_vjp it then escapes its trace: UnexpectedTracerError)
    steps = lambda: head + jnp.arange(nw * W).reshape(nw, nb, Bk)
    inexact = lambda x: jnp.issubdtype(jnp.result_type(x), jnp.inexact)
    from jax.custom_derivatives import SymbolicZero

    def forward(diff, carry, keep):
        run = machinery(*diff)[2]

        def blk(c, kb):
            c1, o = run(c, kb)
            return c1, (c if keep else None, o)

        c, (starts, o) = jax.lax.scan(blk, carry, steps().reshape(nw * nb, Bk))
        o = tuple(x.reshape((nw * W,) + x.shape[2:]) for x in o)
        return (o, c), starts

    @jax.custom_vjp
    def windows(diff, carry, pick):
        return forward(diff, carry, False)[0]

    def fwd(diff, carry, pick):
        # symbolic zeros: only the inputs that carry a derivative get a cotangent (in tuning the
        # plant's parameters do not; asking for theirs would run the plant kernels' heaviest
        # adjoint). Which ones travels to bwd in the residuals' structure: () or None per leaf.
        flags = tuple(() if r.perturbed else None for r in jax.tree.leaves(diff))
        value = lambda t: jax.tree.map(lambda r: r.value, t)
        out, starts = forward(value(diff), value(carry), True)
        return out, (value(diff), starts, flags, value(pick))

    def bwd(res, ct):
        diff, starts, flags, pick = res
        mask = [f is not None for f in flags]
        d_leaves, d_tdef = jax.tree.flatten(diff)
        pert = [x for x, m in zip(d_leaves, mask) if m]

        def rebuild(p):
            it = iter(p)
            return jax.tree.unflatten(d_tdef, [next(it) if m else x for x, m in zip(d_leaves, mask)])

        dense = lambda z: jnp.zeros(z.shape, z.dtype) if isinstance(z, SymbolicZero) else z
        ct_o, ct_end = ct
        ct_o = tuple(dense(x).reshape((nw, nb, Bk) + x.shape[1:]) for x in ct_o)
        starts = jax.tree.map(lambda x: x.reshape((nw, nb) + x.shape[1:]), starts)
        # the carry's float leaves carry derivatives; its counters and flags are re-run from the kept states
        s_leaves, tdef = jax.tree.flatten(starts)
        fl = [inexact(x) for x in s_leaves]
        part = lambda c: [x for x, f in zip(jax.tree.leaves(c), fl) if f]
        ints = lambda c: [x for x, f in zip(jax.tree.leaves(c), fl) if not f]

        def whole(cf, c_int):
            it_f, it_i = iter(cf), iter(c_int)
            return jax.tree.unflatten(tdef, [next(it_f) if f else next(it_i) for f in fl])

        def window(starts_w, ks_w, ct_o_w, ct_c):
            def back(acc, x):
                ct_c, ct_p = acc
                c_j, k_j, ct_o_j = x
                run = lambda p, cf: machinery(*rebuild(p))[2](whole(cf, ints(c_j)), k_j)
                f = lambda p, cf: (lambda r: (part(r[0]), r[1]))(run(p, cf))
                _, vjp = jax.vjp(f, pert, part(c_j))
                p_j, ct_cj = vjp((ct_c, ct_o_j))
                return (ct_cj, [a + b for a, b in zip(ct_p, p_j)]), None

            zero_p = [jnp.zeros_like(x) for x in pert]
            (ct_start, ct_p), _ = jax.lax.scan(back, (ct_c, zero_p), (starts_w, ks_w, ct_o_w), reverse=True)
            return ct_start, ct_p

        # each window's end receives no cotangent (cut), except the last one's: the final carry's
        last = [dense(x) for x, f in zip(jax.tree.leaves(ct_end, is_leaf=lambda v: isinstance(v, SymbolicZero)), fl) if f]
        ct_ends = [jnp.zeros((nw,) + x.shape, x.dtype).at[-1].set(x) for x in last]
        xs = (starts, steps(), ct_o, ct_ends)
        if pick is None:
            ct_start, ct_p = jax.vmap(window)(*xs)
            it = iter([jnp.sum(x, 0) for x in ct_p])
            first = [x[0] for x in ct_start]  # window 0 starts at the rollout's own initial state
        else:  # the picked windows only, each standing for nw / m of them
            ct_start, ct_p = jax.vmap(window)(*jax.tree.map(lambda x: x[pick], xs))
            scale = nw / pick.shape[0]
            it = iter([scale * jnp.sum(x, 0) for x in ct_p])
            is0 = pick == 0
            first = [scale * jnp.sum(jnp.where(is0.reshape(is0.shape + (1,) * (x.ndim - 1)), x, 0), 0) for x in ct_start]
        ct_d = jax.tree.unflatten(d_tdef, [next(it) if m else None for m in mask])
        it = iter(first)
        ct_carry = jax.tree.unflatten(tdef, [next(it) if f else None for f in fl])
        return ct_d, ct_carry, None

    windows.defvjp(fwd, bwd, symbolic_zeros=True)
    return windows(diff, carry, pick)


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


def _continuous_step(plant_params, nominal, controller, gains, reference, noise, cfg, options, k, q, v, y, s, st, mjx_model=None, dscale=1.0, backend="native"):
    """One implicit step t_k -> t_{k+1} (the module's docstring); ``s`` is s(t_k), ``st`` holds e_0 .. e_k."""
    h = cfg.h
    dt = q.dtype
    t1 = (k + 1).astype(dt) * h
    r1, rd1, rdd1 = reference(t1)
    r0, rd0, rdd0 = reference(k.astype(dt) * h)
    # the explicit terms at t_k: e_k, de/dt_k, F(v_k) and the carried s(t_k); the reference at t_{k+1}
    ctx = _context(nominal, q, v, r1, rd1, rdd1, cfg.friction_smooth)._replace(e=r0 - q, ed=rd0 - v, s=s)
    law, surface = controller.law(st, gains, ctx, options, h)  # the history's sums aligned with e_{k+1}
    # the model part multiplied out, K_e and K_ed as matrices (the implicit step needs them so)
    model = dynamics.dynamics_terms(nominal, q, v) if law.a_bar is not None else (None, None)
    law = law.resolve(*model)
    if mjx_model is None:
        Mp, bp = dynamics.dynamics_terms(plant_params, q, v)
    else:
        from . import mjx_plant

        Mp, bp = mjx_plant.terms(mjx_model, q, v)
    Fp = plant.joint_friction(plant_params, v, cfg.friction_smooth)
    E = _disturbance(noise, k, cfg, dt, dscale)
    A = Mp / h + h * law.K_e + law.K_ed
    rhs = Mp @ v / h + law.u_bar + law.K_e @ (r1 - q) + law.K_ed @ rd1 - bp - Fp - E
    v1 = jnp.linalg.solve(A, rhs)
    q1 = q + h * v1
    e1, ed1 = r1 - q1, rd1 - v1
    u = law.at(e1, ed1)
    s1 = surface.at(e1, ed1)  # s(t_{k+1}): the GL sum over e_{k+1}, e_k, ..., the integral up to t_{k+1}
    st1 = controller.update(st, gains, e1, h, options)
    return (q1, v1, q1, s1, st1), (t1, q1, v1, r1, e1, u, s1)


def _sampled_step(plant_params, nominal, controller, gains, reference, noise, cfg, options, k, q, v, y, s, st, mjx_model=None, dscale=1.0, backend="native"):
    T = cfg.h
    dt = q.dtype
    tk = k.astype(dt) * T
    r, rd, rdd = reference(tk)
    E = _disturbance(noise, k, cfg, dt, dscale)
    q1, v1, y, st1, u, s_k = _control_period(plant_params, nominal, controller, gains, st, q, v, y, r, rd, rdd, E, cfg, options, mjx_model, backend)
    return (q1, v1, y, s, st1), (tk, q, v, r, r - q, u, s_k)


def _control_period(plant_params, nominal, controller, gains, st, q, v, y, r, rd, rdd, E, cfg, options, mjx_model=None, backend="native"):
    """One control period of the sampled-data loop: the encoder reading behind the backlash, the law
    at the measured error, saturation, the controller's update, and ``cfg.substeps`` plant steps with
    the torque held. Returns (q', qd', the encoder reading, the controller state, u, s)."""
    T = cfg.h
    y = plant.backlash(y, q, plant_params.backlash)  # the encoder reading
    ctx = _context(nominal, y, v, r, rd, rdd, cfg.friction_smooth)
    # The update first, and the law read from the updated history where the controller can
    # (Controller.law_state: the same values, the new sample's slot weighing 0 in the law's sums).
    # The law's read of the history then depends on the write, so XLA updates the buffer in place;
    # read from the old state, the read and the write were unordered and XLA copied the whole
    # buffer (rollouts x 7 x GL block) every period to keep the old one (benchmarks/hlo_copies.py).
    st1 = controller.update(st, gains, ctx.e, T, options)
    law, surface = controller.law(st if controller.law_state is None else controller.law_state(st, st1), gains, ctx, options, T)
    s = surface.at(ctx.e, ctx.ed)
    # The model part M a + b in one Newton-Euler pass of the nominal model at the measured state.
    if backend == "ffi":
        from .ffi_plant import inverse_dynamics as model_id
    elif backend == "pallas":
        from .pallas_plant import inverse_dynamics as model_id
    else:
        model_id = dynamics.inverse_dynamics
    u = plant.saturate(law.at(ctx.e, ctx.ed, lambda a: model_id(nominal, y, v, a)), plant_params.torque_limit)
    hp = T / cfg.substeps

    def sub(c, _):
        if mjx_model is not None:
            from . import mjx_plant

            q_, v_ = c
            return mjx_plant.step(mjx_model, q_, v_, u - plant.joint_friction(plant_params, v_, cfg.friction_smooth) - E), None
        if backend == "ffi":
            from .ffi_plant import step as plant_step
        elif backend == "pallas":
            from .pallas_plant import step as plant_step
        else:
            plant_step = plant.step
        return plant_step(plant_params, *c, u, hp, method=cfg.integrator, external=E, friction_smooth=cfg.friction_smooth), None

    (q1, v1), _ = jax.lax.scan(sub, (q, v), None, length=cfg.substeps)
    return q1, v1, y, st1, u, s
