"""Controllers of the paper (eqs 6-24, 34) and the baselines a reader compares them with.

Every controller is a pair of pure functions over its own state pytree:

* ``init(nominal, gains, h, options, e0, ed0) -> state``
* ``law(state, gains, ctx, options, h) -> (AffineLaw, Surface)``: the torque as an affine function of
  the error at the instant the law is evaluated,
      u = u_bar + K_e e + K_ed de/dt + M(theta) a + C(theta, theta_dot) theta_dot + G(theta),
      a = a_bar + A_e * e + A_ed * de/dt   (elementwise; the model part, absent for model-free laws),
  where u_bar and a_bar hold everything else (the GL history before this instant, nonlinear
  switching terms, the reference), and the sliding variable as an affine function of the error at
  that same instant, s = s_bar + S_e e + S_ed de/dt (:class:`Surface`; zeros for laws without one).
  The switching term reads ``ctx.s`` when the caller gives it (the continuous-time loop, whose
  history is aligned one sample ahead of ``ctx.e``; :mod:`marse_jax.loop`), else the surface at
  (``ctx.e``, ``ctx.ed``).
  The model part is kept as an acceleration so that the sampled-data loop evaluates it with one
  Newton-Euler pass (M a + b = ID(theta, theta_dot, a)) and never forms M. Writing the law this way lets the same controller run in the two loop
  modes of :mod:`marse_jax.loop`: sampled-data evaluates it at the measured error, the
  continuous-time mode treats the affine part implicitly.
* ``update(state, gains, e, h, options) -> state``: push the error sample into the histories.

The GL operators read one shared error history (:mod:`marse_jax.fractional`): D^mu, D^-mu and
D^{mu+1} are three weight rows over the same ring buffer.

Paper laws (error e = theta_d - theta, eq 7):
  s = de/dt + alpha D^mu e + lambda int e^2 sign(e) dt                                   (eq 6)
  u_eq = M (theta_dd_d + alpha mu D^{mu+1} e + lambda e^2 sign(e)) + C theta_d + G + F    (eq 10)
  u_s = K_s sign(s)                                                                 (eqs 22, 34)
  NFSMC = u_eq + u_s (eq 13);  FPID = K_p e + K_i D^-mu e + K_d D^mu e (eq 23);
  NCFPIDSMC = FPID + NFSMC (eq 24).
"""
from __future__ import annotations

import math
from types import MappingProxyType
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import fractional as fr
from .params import ETSMARSE_JOINTS

# ---- gains and options ---------------------------------------------------------------------------


class Gains(NamedTuple):
    """Controller gains; each an (n,) array, one value per joint. Controllers read the fields they use."""

    kp: jax.Array  # proportional K_p (eq 23)
    ki: jax.Array  # integral K_i (eq 23)
    kd: jax.Array  # derivative K_d (eq 23)
    mu: jax.Array  # fractional order mu of FPID (eq 23) and, when shared, of the surface (eq 6)
    alpha: jax.Array  # surface gain alpha (eq 6)
    lam: jax.Array  # surface gain lambda (eq 6)
    ks: jax.Array  # reaching gain K_s (eqs 22, 34)
    mu_s: jax.Array  # surface order when ControlOptions.share_mu is False (ambiguity (b))


GAIN_FIELDS = Gains._fields


class GainSpec(NamedTuple):
    """What a gain may be, declared once: its valid values and the map the tuner optimises it in.

    ``transform`` "log": a gain >= 0, tuned as log(v); "logit": a gain inside the open interval
    ``valid``, tuned as the log-odds of v on ``tune_range`` (a closed sub-interval the map covers
    without reaching ``valid``'s ends). A new gain is a field of :class:`Gains` and an entry of
    :data:`GAIN_SPECS`, both here; the config checks, the gain files and the tuner read them."""

    transform: str = "log"
    valid: tuple = (0.0, math.inf)  # "log": v >= valid[0]; "logit": valid[0] < v < valid[1]
    tune_range: tuple | None = None  # "logit": the interval the log-odds map covers
    why: str = "gains must be >= 0"
    default: object = None  # a gain file may leave it out: None (it must not), a number, or the name of the gain it follows

    def check(self, v) -> str | None:
        """None, or what is wrong with the values ``v`` (an array)."""
        try:  # NumPy: a config check must not start JAX's backend (the commands set its devices first)
            v, xp = np.asarray(v, np.float64), np
        except jax.errors.TracerArrayConversionError:  # a tracer of a concrete value (jvp's)
            v, xp = jnp.asarray(v), jnp
        lo, hi = self.valid
        if self.transform == "logit" and bool(xp.any((v <= lo) | (v >= hi))):
            return f"outside ({lo:g}, {hi:g}): {self.why}"
        if self.transform == "log" and bool(xp.any(v < lo)):
            return f"has a negative value: {self.why}"
        return None

    def tunable(self, v) -> bool:
        """Whether the tuner's map can represent ``v`` (logit: inside tune_range; log: > 0 or 0 as ~1e-12)."""
        if self.transform != "logit":
            return True
        lo, hi = self.tune_range
        return bool(np.all((np.asarray(v, np.float64) > lo) & (np.asarray(v, np.float64) < hi)))

    def to_unconstrained(self, v):
        """The tuner's parameter of gain values ``v`` (jnp)."""
        if self.transform == "logit":
            lo, hi = self.tune_range
            x = (v - lo) / (hi - lo)
            return jnp.log(x) - jnp.log1p(-x)
        return jnp.log(jnp.maximum(v, 1e-12))

    def from_unconstrained(self, z):
        """The gain values of the tuner's parameter ``z`` (jnp): the inverse of :meth:`to_unconstrained`."""
        if self.transform == "logit":
            lo, hi = self.tune_range
            return lo + (hi - lo) * jax.nn.sigmoid(z)
        return jnp.exp(z)


MU_RANGE = (0.0, 2.0)  # open: D^{mu+1} then has an order in (1, 3) and D^-mu is an integral
MU_TUNE_RANGE = (0.05, 1.95)  # the tuner's log-odds map covers this open interval of mu
_ORDER = GainSpec("logit", MU_RANGE, MU_TUNE_RANGE, "D^{mu+1} must stay an order in (1, 3) and D^-mu an integral; choose 0 < mu < 2")
GAIN_SPECS = {"kp": GainSpec(), "ki": GainSpec(), "kd": GainSpec(), "mu": _ORDER, "alpha": GainSpec(), "lam": GainSpec(),
              "ks": GainSpec(), "mu_s": _ORDER._replace(default="mu")}  # mu_s follows mu unless given (ambiguity (b))
assert tuple(GAIN_SPECS) == GAIN_FIELDS
GAIN_KEYS = tuple(k for k in GAIN_FIELDS if not isinstance(GAIN_SPECS[k].default, str))  # a gain file's [gains], the tunable gains
FOLLOWERS = {k: s.default for k, s in GAIN_SPECS.items() if isinstance(s.default, str)}  # {gain: the gain it follows}


def paper_gains(dtype=jnp.float64, n_joints: int = ETSMARSE_JOINTS) -> Gains:
    """The paper's simulation gains (section 'Simulation results'), the same on each joint."""
    v = dict(kp=150.0, ki=30.0, kd=80.0, mu=1.5, alpha=30.0, lam=15.0, ks=25.0)
    return make_gains(dtype, n_joints, **v)


def make_gains(dtype=jnp.float64, n_joints: int = ETSMARSE_JOINTS, **values) -> Gains:
    """Gains of an ``n_joints``-joint arm (default the ETS-MARSE's 7) from keyword values (scalars or
    n-vectors); a gain left out takes its GainSpec default (``mu_s`` follows ``mu``)."""
    unknown = sorted(set(values) - set(GAIN_FIELDS))
    if unknown:
        raise ValueError(f"make_gains: unknown gain(s) {unknown}; the gains are {list(GAIN_FIELDS)}")
    for k, spec in GAIN_SPECS.items():
        if k not in values and spec.default is not None and (not isinstance(spec.default, str) or spec.default in values):
            values[k] = values[spec.default] if isinstance(spec.default, str) else spec.default
    missing = [k for k in GAIN_FIELDS if k not in values]
    if missing:
        raise ValueError(f"make_gains: missing gain(s) {missing}; give every one of {list(GAIN_FIELDS)}")
    out = {}
    for k in GAIN_FIELDS:
        a = jnp.asarray(values[k], dtype)
        if a.shape not in ((), (n_joints,)):
            raise ValueError(f"gain {k!r} has shape {a.shape}; give a scalar or {n_joints} values (one per joint "
                             f"of the {n_joints}-joint arm)")
        out[k] = jnp.broadcast_to(a, (n_joints,))
    return Gains(**out)


class ControlOptions(NamedTuple):
    """Static choices; every ambiguity of the paper (docs/paper.md, "Assumptions") with the paper's reading as default."""

    eq8: str = "paper"  # (a) "paper": alpha*mu*D^{mu+1} e in eq 8/10; "derivative": alpha*D^{mu+1} e
    share_mu: bool = True  # (b) the surface uses FPID's mu (True) or Gains.mu_s (False)
    sign: str = "exact"  # "exact" sign(s), or a boundary layer "tanh" (tanh(s/phi)) / "sat"
    phi: float = 0.05  # boundary-layer width for sign != "exact"
    fractional: str = "gl"  # "gl" (Riemann-Liouville, zero history) or "caputo" (eq 35 on e - Taylor)
    memory_s: float = 1.0  # GL short memory, seconds (L = memory_s / h samples)
    model_friction: bool = True  # (d) u_eq includes the nominal friction F (eq 10's X F term)
    gl_block: int = 0  # GL sums: 0 = one ring-buffer sum per step; b > 0 = in blocks of b steps (FFT far part)
    # the blocks' flush: "xla", "pallas" (its multiply-and-sum as one Pallas kernel: marse_jax.pallas_gl;
    # b a power of 2 on a GPU), or "auto": "pallas" in rollouts on the Pallas backend when b is one
    gl_flush: str = "auto"

    def validate(self) -> "ControlOptions":
        if self.eq8 not in ("paper", "derivative"):
            raise ValueError(f"ControlOptions.eq8 = {self.eq8!r}; use 'paper' or 'derivative'")
        if self.sign not in ("exact", "tanh", "sat"):
            raise ValueError(f"ControlOptions.sign = {self.sign!r}; use 'exact', 'tanh' or 'sat'")
        if self.sign != "exact" and isinstance(self.phi, (int, float)) and not self.phi > 0:
            raise ValueError(f"ControlOptions.phi = {self.phi}; a boundary layer needs phi > 0")
        if self.fractional not in ("gl", "caputo"):
            raise ValueError(f"ControlOptions.fractional = {self.fractional!r}; use 'gl' or 'caputo'")
        if not self.memory_s > 0:
            raise ValueError(f"ControlOptions.memory_s = {self.memory_s}; give a memory > 0 s")
        if not isinstance(self.gl_block, int) or isinstance(self.gl_block, bool) or self.gl_block < 0:
            raise ValueError(f"ControlOptions.gl_block = {self.gl_block!r}; give 0 (per-step sums) or a block of b >= 1 steps")
        if self.gl_flush not in ("auto", "xla", "pallas"):
            raise ValueError(f"ControlOptions.gl_flush = {self.gl_flush!r}; use 'auto', 'xla' or 'pallas'")
        return self

    def resolved(self, preferred: str) -> "ControlOptions":
        """These options with ``gl_flush="auto"`` made definite for a rollout whose backend prefers
        the flush ``preferred`` (``backends.Plant.gl_flush``; "pallas" needs b a power of 2)."""
        if self.gl_flush != "auto":
            return self
        b = self.gl_block
        return self._replace(gl_flush="pallas" if preferred == "pallas" and b > 0 and b & (b - 1) == 0 else "xla")


def switch(s, options: ControlOptions):
    """sign(s), or its boundary-layer replacement."""
    if options.sign == "exact":
        return jnp.sign(s)
    if options.sign == "tanh":
        return jnp.tanh(s / options.phi)
    return jnp.clip(s / options.phi, -1.0, 1.0)


# ---- what a law sees ------------------------------------------------------------------------------


class LawContext(NamedTuple):
    """Inputs of a law at the instant it is evaluated."""

    r: jax.Array  # (n,) theta_d
    rd: jax.Array  # (n,) d theta_d / dt
    rdd: jax.Array  # (n,) d^2 theta_d / dt^2
    e: jax.Array  # (n,) the error used for nonlinear terms (current sample)
    ed: jax.Array  # (n,) its derivative
    F: jax.Array  # (n,) nominal friction F(theta_dot) of the controller's model
    s: jax.Array | None = None  # (n,) the sliding variable at the instant of e, ed when the caller has it
    # (the continuous loop: computed when e was solved for); None: the surface at (e, ed) from the history


class Surface(NamedTuple):
    """The sliding variable as an affine function of the error at the instant whose GL history the law
    read: s = s_bar + S_e e + S_ed de/dt (eq 6: s_bar = alpha (GL sum of the earlier samples) +
    lambda int e^2 sign(e), S_e = alpha h^-mu w_0, S_ed = 1). All zeros for laws without a surface."""

    s_bar: jax.Array  # (n,)
    S_e: jax.Array  # (n,)
    S_ed: jax.Array  # (n,)

    def at(self, e, ed):
        return self.s_bar + self.S_e * e + self.S_ed * ed


def _no_surface(e):
    z = jnp.zeros_like(e)
    return Surface(z, z, z)


def _switched(surface: Surface, ctx: LawContext):
    """The s the switching term reads: ``ctx.s`` when given, else the surface at (ctx.e, ctx.ed)."""
    return surface.at(ctx.e, ctx.ed) if ctx.s is None else ctx.s


class AffineLaw(NamedTuple):
    """u = u_bar + K_e e + K_ed de/dt + [M a + b with a = a_bar + A_e * e + A_ed * de/dt].

    The bracket (the nominal-model part) is present when ``a_bar`` is not None; M and b are the
    controller's model at the measured state (see :meth:`at` and :meth:`resolve`). K_e and K_ed are
    (7,) when diagonal (every law here: each joint's gains act on its own error; applied as a
    product, not as a matrix product -- on a GPU each 7 x 7 product was a GEMM kernel of its own per
    step, one of them with a zero matrix) or (7, 7) (after :meth:`resolve`)."""

    u_bar: jax.Array  # (7,)
    K_e: jax.Array  # (7,) diagonal or (7, 7)
    K_ed: jax.Array  # (7,) diagonal or (7, 7)
    a_bar: jax.Array | None = None  # (7,) acceleration part of the model term
    A_e: jax.Array | None = None  # (7,) its gain on e (diagonal)
    A_ed: jax.Array | None = None  # (7,) its gain on de/dt (diagonal)

    def accel(self, e, ed):
        return self.a_bar + self.A_e * e + self.A_ed * ed

    def at(self, e, ed, model=None):
        """The torque at (e, ed); ``model(a)`` returns M a + b of the nominal model (needed when
        the law has a model part), e.g. ``lambda a: dynamics.inverse_dynamics(nominal, q, qd, a)``."""
        u = self.u_bar + _apply(self.K_e, e) + _apply(self.K_ed, ed)
        if self.a_bar is None:
            return u
        if model is None:
            raise ValueError("this law has a nominal-model part: pass model(a) = M a + b, or resolve(M, b) first")
        return u + model(self.accel(e, ed))

    def resolve(self, M, b) -> "AffineLaw":
        """The same law with the model part multiplied out (u = u_bar + K_e e + K_ed de/dt)."""
        if self.a_bar is None:
            return self._replace(K_e=_matrix(self.K_e), K_ed=_matrix(self.K_ed))
        return AffineLaw(self.u_bar + M @ self.a_bar + b, _matrix(self.K_e) + M * self.A_e[None, :], _matrix(self.K_ed) + M * self.A_ed[None, :])


def _apply(K, x):
    """K x for a gain given as its diagonal (7,) or as a matrix (7, 7)."""
    return K * x if K.ndim == 1 else K @ x


def _matrix(K):
    return jnp.diag(K) if K.ndim == 1 else K


class Controller(NamedTuple):
    name: str
    init: Callable
    law: Callable
    update: Callable
    # flush(state, gains, h, options) -> state: called by the loop after every
    # ControlOptions.gl_block steps when > 0 (None: the controller keeps no blocked history)
    flush: Callable | None = None
    # law_state(state, updated) -> the state to give law when update(state, ..., e) has already run
    # with the same sample e: state with updated's history buffer (the slot just written weighs 0
    # in the law's sums: the same values), so that the law's read of the buffer follows its write
    # and the buffer is updated in place (loop._sampled_step). None: law reads state.
    law_state: Callable | None = None
    # the gains the law reads (a gain file carries every gain; tuning one the law ignores is a no-op)
    uses: tuple = GAIN_KEYS


# ---- the fractional state shared by the paper's controllers -----------------------------------------


class FractionalState(NamedTuple):
    gl: fr.GLStream | fr.GLBlocks  # history of e, (7, L) ring buffer, or in blocks (ControlOptions.gl_block > 0)
    orders: jax.Array  # (7, 4): per joint, D^mu (FPID), D^-mu (FPID), D^{mu_s + 1}, D^{mu_s} (the surface)
    table: jax.Array | None  # (7, 4, 2L): their stream weights, lag-0 weight zeroed (fractional.gl_past_tables); None in blocks
    dtable: jax.Array | None  # (7, 4, 2L): d table / d order (reverse mode of fractional.gl_past); None in blocks
    head: jax.Array  # (7, 4): h^-nu_j w_0 -- the weight of the newest sample in each operator
    integral: jax.Array  # (7,) int_0^t e^2 sign(e) dt (eq 6)
    taylor: jax.Array  # (7, 2) e(0), de/dt(0) for the Caputo form (zeros when unused)
    cum: jax.Array  # (7, 4, L, 2) cumulative sums of w and r w per operator (Caputo correction)


def _surface_mu(gains: Gains, options: ControlOptions):
    return gains.mu if options.share_mu else gains.mu_s


def memory_samples(h, options: ControlOptions) -> int:
    return max(2, int(round(options.memory_s / h)))


def fractional_init(gains: Gains, h, options: ControlOptions, e0, ed0) -> FractionalState:
    dt = e0.dtype
    L = memory_samples(h, options)
    mu = gains.mu
    mus = _surface_mu(gains, options)
    orders = jnp.stack([mu, -mu, mus + 1.0, mus], axis=-1)  # (n, 4)
    if options.gl_block:
        gl = fr.gl_block_init(e0.shape, orders, h, L, options.gl_block, dt, packed=options.gl_flush == "pallas")
        tables = dtables = None
    else:
        gl = fr.gl_stream_init(e0.shape, L, dt)
        tables, dtables = fr.gl_past_tables(orders, h, L, dtype=dt)  # (7, 4, 2L) each
    heads = jnp.asarray(h, dt) ** (-orders)
    w = jax.vmap(lambda o: fr.gl_weights(o, L, dtype=dt))(orders) * heads[..., None]  # (7, 4, L)
    r = jnp.arange(L, dtype=dt)
    cum = jnp.stack([jnp.cumsum(w, -1), jnp.cumsum(r * w, -1)], -1)
    return FractionalState(
        gl=gl,
        orders=orders,
        table=tables,
        dtable=dtables,
        head=heads,
        integral=jnp.zeros_like(e0),
        taylor=jnp.stack([e0, ed0], -1),
        cum=cum,
    )


def _history_parts(st: FractionalState, h, options: ControlOptions):
    """GL sums of the history before the newest sample: (7, 3) for [D^mu, D^-mu, D^{mu_s+1}]
    and (7,) for D^{mu_s}; the newest sample enters as head * e."""
    if isinstance(st.gl, fr.GLBlocks):
        past = fr.gl_block_past(st.gl)  # (7, 4)
    else:
        past = fr.gl_past(st.gl.history, st.gl.count, st.orders, st.table, st.dtable)  # (7, 4): one read for all four
    hist_main, hist_surf = past[:, :3], past[:, 3:]
    if options.fractional == "caputo":
        # Caputo form: GL applied to e - p, p(t) = e(0) + de/dt(0) t (first-order Taylor part; for
        # D^{mu+1} the e_dd(0) t^2/2 term is not removed, e_dd(0) being unknown). The GL sum of p
        # over lags 0..m is (e0 + e1 t_k) sum_r hw_r - e1 h sum_r r hw_r, from cumulative tables;
        # derivative orders only (an integral has no Caputo form).
        k = st.gl.count
        L = st.cum.shape[2]
        m = jnp.minimum(k, L - 1)
        tk = k.astype(hist_main.dtype) * h
        S0 = st.cum[:, :, m, 0]  # (7, 4)
        S1 = st.cum[:, :, m, 1]
        corr = (st.taylor[:, :1] + st.taylor[:, 1:] * tk) * S0 - st.taylor[:, 1:] * h * S1
        hist_main = hist_main - corr[:, :3] * jnp.array([1.0, 0.0, 1.0], hist_main.dtype)
        hist_surf = hist_surf - corr[:, 3:]
    return hist_main, hist_surf[:, 0]


def fractional_update(st: FractionalState, e, h) -> FractionalState:
    if isinstance(st.gl, fr.GLBlocks):
        gl = fr.gl_block_push(st.gl, e)
    else:
        gl = fr.GLStream(jax.vmap(lambda hist, x: fr.gl_stream_push(hist, st.gl.count, x))(st.gl.history, e), st.gl.count + 1)
    return st._replace(gl=gl, integral=st.integral + h * e**2 * jnp.sign(e))


# ---- the laws -----------------------------------------------------------------------------------------


def _fpid_affine(st, gains, hist):
    """FPID, eq (23): K_p e + K_i D^-mu e + K_d D^mu e, as u_bar + diag(K) e."""
    u_bar = gains.ki * hist[:, 1] + gains.kd * hist[:, 0]
    k = gains.kp + gains.ki * st.head[:, 1] + gains.kd * st.head[:, 0]
    return u_bar, k


def _surface(st, gains, hist_surf):
    """s of eq (6), de/dt + alpha D^mu e + lambda int e^2 sign(e), at the instant of the sample the
    history's sums are aligned with (the next one pushed): D^mu e = hist_surf + h^-mu w_0 e there, and
    the integral is the rectangle rule over the samples before it."""
    return Surface(gains.alpha * hist_surf + gains.lam * st.integral, gains.alpha * st.head[:, 3], jnp.ones_like(hist_surf))


def _nfsmc_accel(st, gains, ctx, options, hist):
    """NFSMC's u_eq, eq (10): M a + b (+ F) with a = r_dd + c alpha D^{mu+1} e + lambda e^2 sign e.

    c = mu ("paper", eq 8 as printed) or 1 ("derivative"). The D^{mu+1} e term is affine in e
    (its newest-sample weight is A_e); the rest is evaluated at the context's error.
    Returns (a_bar, A_e, friction part of u_bar).
    """
    mus = _surface_mu(gains, options)
    c = gains.alpha * (mus if options.eq8 == "paper" else 1.0)
    a_bar = ctx.rdd + c * hist[:, 2] + gains.lam * ctx.e**2 * jnp.sign(ctx.e)
    return a_bar, c * st.head[:, 2], (ctx.F if options.model_friction else jnp.zeros_like(ctx.F))


def _fractional_controller(name, use_fpid, use_nfsmc):
    def init(nominal, gains, h, options, e0, ed0):
        return fractional_init(gains, h, options, e0, ed0)

    def law(st, gains, ctx, options, h):
        hist, hist_surf = _history_parts(st, h, options)
        dt = ctx.e.dtype
        u_bar = jnp.zeros_like(ctx.e)
        K_e = jnp.zeros_like(ctx.e)  # diagonal
        if use_fpid:
            ub, ke = _fpid_affine(st, gains, hist)
            u_bar, K_e = u_bar + ub, K_e + ke
        surface = _surface(st, gains, hist_surf)
        if not use_nfsmc:
            return AffineLaw(u_bar, K_e, jnp.zeros_like(K_e)), surface
        a_bar, A_e, F = _nfsmc_accel(st, gains, ctx, options, hist)
        u_bar = u_bar + F + gains.ks * switch(_switched(surface, ctx), options)  # eq (22)
        return AffineLaw(u_bar, K_e, jnp.zeros_like(K_e), a_bar, A_e, jnp.zeros_like(A_e)), surface

    def update(st, gains, e, h, options):
        return fractional_update(st, e, h)

    def flush(st, gains, h, options):
        return st._replace(gl=fr.gl_block_flush(st.gl)) if isinstance(st.gl, fr.GLBlocks) else st

    def law_state(st, st1):
        # the newest sample's slot: lag 0 in both forms, whose weight is zeroed (near tables, gl_past_tables)
        gl = st.gl._replace(rbuf=st1.gl.rbuf) if isinstance(st.gl, fr.GLBlocks) else st.gl._replace(history=st1.gl.history)
        return st._replace(gl=gl)

    used = {"mu"} | ({"kp", "ki", "kd"} if use_fpid else set()) | ({"alpha", "lam", "ks"} if use_nfsmc else set())
    return Controller(name, init, law, update, flush, law_state, tuple(k for k in GAIN_KEYS if k in used))


FPID = _fractional_controller("FPID", True, False)
NFSMC = _fractional_controller("NFSMC", False, True)
NCFPIDSMC = _fractional_controller("NCFPIDSMC", True, True)


# ---- baselines ------------------------------------------------------------------------------------------


class IntegralState(NamedTuple):
    integral: jax.Array  # (n,) int e dt


def _pid():
    """Integer-order PID: K_p e + K_i int e dt + K_d de/dt (the FPID of eq 23 at mu = 1)."""

    def init(nominal, gains, h, options, e0, ed0):
        return IntegralState(jnp.zeros_like(e0))

    def law(st, gains, ctx, options, h):
        u_bar = gains.ki * st.integral
        K_e = gains.kp + gains.ki * h  # (diagonal) the rectangle rule includes the newest sample
        return AffineLaw(u_bar, K_e, gains.kd), _no_surface(ctx.e)

    def update(st, gains, e, h, options):
        return IntegralState(st.integral + h * e)

    return Controller("PID", init, law, update, uses=("kp", "ki", "kd"))


def _computed_torque():
    """Computed-torque PD: M (r_dd + K_d de/dt + K_p e) + C theta_d + G (+ F)."""

    def init(nominal, gains, h, options, e0, ed0):
        return IntegralState(jnp.zeros_like(e0))

    def law(st, gains, ctx, options, h):
        u_bar = ctx.F if options.model_friction else jnp.zeros_like(ctx.F)
        Z = jnp.zeros_like(ctx.e)
        return AffineLaw(u_bar, Z, Z, ctx.rdd, gains.kp, gains.kd), _no_surface(ctx.e)

    def update(st, gains, e, h, options):
        return st

    return Controller("CTPD", init, law, update, uses=("kp", "kd"))


def _classical_smc():
    """Classical SMC: s = de/dt + lambda e, u = M (r_dd + lambda de/dt) + C theta_d + G (+ F) + K_s sign(s)."""

    def init(nominal, gains, h, options, e0, ed0):
        return IntegralState(jnp.zeros_like(e0))

    def law(st, gains, ctx, options, h):
        Z = jnp.zeros_like(ctx.e)
        surface = Surface(Z, gains.lam + Z, jnp.ones_like(Z))  # s = de/dt + lambda e
        u_bar = (ctx.F if options.model_friction else jnp.zeros_like(ctx.F)) + gains.ks * switch(_switched(surface, ctx), options)
        return AffineLaw(u_bar, Z, Z, ctx.rdd, jnp.zeros_like(ctx.e), gains.lam), surface

    def update(st, gains, e, h, options):
        return st

    return Controller("SMC", init, law, update, uses=("lam", "ks"))


PID = _pid()
CTPD = _computed_torque()
SMC = _classical_smc()

# The registry, read-only: a variant is a value of its own (``NCFPIDSMC._replace(...)``, passed where a
# controller is taken), never an entry changed in place.
CONTROLLERS = MappingProxyType({c.name: c for c in (NCFPIDSMC, NFSMC, FPID, PID, CTPD, SMC)})


def get_controller(name: str) -> Controller:
    try:
        return CONTROLLERS[name.upper()]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {list(CONTROLLERS)}") from None


def validate_gains(gains: Gains, controller: Controller | None = None, n_joints: int | None = None) -> Gains:
    """Concrete checks: one value per joint (the same n for every gain; ``n_joints``: that n),
    finite, non-negative gains; fractional orders inside their valid range."""
    n = jnp.shape(gains.kp)[0] if n_joints is None and jnp.ndim(gains.kp) == 1 else n_joints
    for k in GAIN_FIELDS:
        v = jnp.asarray(getattr(gains, k))
        if v.shape != (n,):
            raise ValueError(f"gain {k!r} has shape {v.shape}; expected ({n},), one value per joint of the {n}-joint arm")
        if not bool(jnp.all(jnp.isfinite(v))):
            raise ValueError(f"gain {k!r} = {v} contains NaN or inf; give finite values")
        wrong = GAIN_SPECS[k].check(v)
        if wrong:
            raise ValueError(f"gain {k!r} = {v} {wrong}")
    return gains

