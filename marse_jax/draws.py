"""Plant parameter draws as an affine family of a few scalars (for kernels that compile the rest in).

A tuning or Monte-Carlo draw of the plant varies a few scalars -- the person's body mass, a
friction scale -- and everything else follows: ``make(z)`` (e.g.
``scale_params(add_human_arm(robot, z[0]), 1, z[1])``). Each link's inertial parameters about its
own frame's origin -- mass m, first moment h = m c, inertia I_o = I_c + m (|c|^2 E - c c^T) -- are
affine in the segment masses a person adds (the parallel-axis theorem), and friction is linear in
its scale; so the whole draw is

    (m, h, I_o, F_v, F_c)(z) = P_0 + sum_k z_k P_k                                       (affine)

with the P_k concrete. :class:`Family` finds P_0 and the P_k by evaluating ``make`` at 0 and
along each coordinate (at the draws' scale), and checks the form at other points (``make`` not affine: refused). ``family(z)``
is a :class:`Drawn`: the parameters ``make(z)`` (the same arithmetic as before, for every XLA
path) with ``z`` and the family beside them. :func:`marse_jax.pallas_plant.step` given a Drawn
compiles P_0 and the P_k into the kernel and takes only z per arm: the links no draw changes
become constants and the others a few multiply-adds, instead of 15 (..., 7) parameter rows per
arm (in the tuning draw 66 of the 91 inertial entries are zero in every draw).

A Drawn reads as the ArmParams it holds (``drawn.mass``, ``drawn.torque_limit``...), so the loop,
the costs and the XLA plant take it unchanged; it is a pytree of (params, z) with the family as
static data, so it vmaps and stacks as ArmParams does. Its two halves must agree: build it by
calling the family, never by editing one half.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .params import ArmParams, scale_params

VARYING = ("mass", "com", "inertia", "friction_viscous", "friction_coulomb")


def inertial(P) -> dict:
    """{'m', 'h', 'I_o', 'fv', 'fc'} of NumPy parameters: the entries affine in a draw."""
    m, c, I = (np.asarray(getattr(P, k), np.float64) for k in ("mass", "com", "inertia"))
    cc = np.einsum("...i,...i->...", c, c)[..., None, None] * np.eye(3) - np.einsum("...i,...j->...ij", c, c)
    return {"m": m, "h": m[..., None] * c, "I_o": I + m[..., None, None] * cc,
            "fv": np.asarray(P.friction_viscous, np.float64), "fc": np.asarray(P.friction_coulomb, np.float64)}


class Family:
    """The draws ``make(z)``, z in R^k, of parameters affine in z (module docstring). ``make``
    takes a (k,) array (NumPy here, traced when called on a Drawn's z) and returns ArmParams.
    ``probe``: points at which the affine form is checked (default two fixed points); the
    kinematic, limit and backlash fields must not depend on z. ``scale``: the coefficients' typical
    size (k,): P_k is measured from make(scale_k e_k), so that rounding in ``make`` is not
    magnified by extrapolation (default ones)."""

    def __init__(self, make, k: int, probe=None, scale=None):
        with jax.ensure_compile_time_eval():  # (built inside a jit too: make's values are constants, not tracers)
            self._build(make, k, probe, scale)

    def _build(self, make, k, probe, scale):
        self.make, self.k = make, int(k)
        wide = lambda P: jax.tree.map(lambda x: np.asarray(x, np.float64), P)
        ev = lambda z: wide(make(np.asarray(z, np.float64)))
        raw = make(np.zeros(self.k))
        tol = 256 * np.finfo(np.asarray(raw.mass).dtype).eps  # make's own rounding (float32 parameters: 3e-5)
        P0 = wide(raw)
        A0 = inertial(P0)
        scale = np.ones(self.k) if scale is None else np.asarray(scale, np.float64).reshape(self.k)
        self.coef = [{n: (inertial(ev(e * sk))[n] - A0[n]) / sk for n in A0} for e, sk in zip(np.eye(self.k), scale)]
        self.base, self.p0 = P0, A0
        default = [scale * np.linspace(0.5, 1.5, self.k), scale * np.linspace(1.5, 0.5, self.k)]  # (positive: masses stay masses)
        probe = np.asarray(default if probe is None else probe, np.float64).reshape(-1, self.k)
        for z in probe:
            P = ev(z)
            for f in ArmParams._fields:
                if f not in VARYING and not np.array_equal(getattr(P, f), getattr(P0, f)):
                    raise ValueError(f"Family: {f!r} depends on z (at z = {z.tolist()}); a draw may vary "
                                     f"only {VARYING}")
            got, want = inertial(P), self.affine(z)
            for n in got:
                size = max(np.max(np.abs(got[n])), 1e-300)
                if np.max(np.abs(got[n] - want[n])) > tol * size:
                    raise ValueError(f"Family: make(z) is not affine in z (its {n!r} at z = {z.tolist()} is off the "
                                     "affine form measured at z = 0 and along each coordinate)")
        blob = b"".join(np.ascontiguousarray(v).tobytes() for d in [A0, *self.coef] for v in d.values())
        blob += b"".join(np.ascontiguousarray(getattr(P0, f)).tobytes() for f in ArmParams._fields if f not in VARYING)
        self.key = (self.k, blob)

    def affine(self, z) -> dict:
        """The affine form at a concrete z (NumPy)."""
        return {n: self.p0[n] + sum(zk * c[n] for zk, c in zip(z, self.coef)) for n in self.p0}

    def __call__(self, z) -> "Drawn":
        z = jnp.asarray(z)
        if z.shape[-1:] != (self.k,):
            raise ValueError(f"Family: z must end in {self.k}; got shape {z.shape}")
        if z.ndim > 1:
            return jax.vmap(self)(z)
        return Drawn(self.make(z), z, self)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, Family) and self.key == other.key


@jax.tree_util.register_pytree_node_class
class Drawn:
    """One draw of a :class:`Family` (or a stack of them): ``params`` = make(z), ``z``, ``family``.
    Reads as its ArmParams: every field of ``params`` is an attribute."""

    def __init__(self, params: ArmParams, z, family: Family):
        self.params, self.z, self.family = params, z, family

    def __getattr__(self, name):
        if name in ArmParams._fields:
            return getattr(self.params, name)
        raise AttributeError(name)

    def tree_flatten(self):
        return (self.params, self.z), self.family

    @classmethod
    def tree_unflatten(cls, family, children):
        return cls(*children, family)

    def __repr__(self):
        return f"Drawn(z={self.z!r}, k={self.family.k})"


def params_of(p) -> ArmParams:
    """The ArmParams of ``p`` (a Drawn's, or ``p`` itself)."""
    return p.params if isinstance(p, Drawn) else p


# ---- the draws of a scenario ---------------------------------------------------------------------


class Draws(NamedTuple):
    """Draws of a scenario's person, plant, disturbance and model (stacked: each field (n,) or (n, 2))."""

    body_mass: object  # kg: the person wearing the exoskeleton (anthropometric arm on the links, Winter)
    friction_scale: object  # the plant's friction, viscous and Coulomb, times this
    disturbance_sigma: object  # N m: the level of eq 38's E(t)
    model_error: object  # the controller's model: masses and inertias times (1 + model_error)
    key: object  # (2,) the noise key of E(t)


def _uniform(keys, lo_hi, dtype):
    """One uniform number per key on [lo, hi], drawn in float64 and rounded to ``dtype``: every dtype
    gets the same numbers, to rounding. With 64-bit floats off, eager calls (marse-mc's) draw under
    ``jax.enable_x64``; a traced call with them off draws in float32 (the tuner enables them)."""
    lo, hi = lo_hi
    one = lambda wide: jax.vmap(lambda k: jax.random.uniform(k, (), wide, lo, hi))(keys)
    if jax.config.jax_enable_x64:
        return one(jnp.float64).astype(dtype)
    if isinstance(keys, jax.core.Tracer):
        return one(jnp.float32).astype(dtype)
    with jax.enable_x64(True):
        wide = np.asarray(one(jnp.float64))
    return jnp.asarray(wide.astype(np.dtype(dtype)))


def _fill(sc, bm, fs, sig_keys, err_keys, keys, dt):
    sigma = (_uniform(sig_keys, sc.disturbance_sigma, dt) if sc.sigma_drawn
             else jnp.full(bm.shape, sc.disturbance_sigma[0], dt))
    err = (_uniform(err_keys, (-sc.model_error, sc.model_error), dt) if sc.model_error
           else jnp.zeros(bm.shape, dt))
    return Draws(bm, fs, sigma, err, keys)


def sample(key, n: int, sc) -> Draws:
    """n draws of the scenario ``sc`` from one key (the tuner's streams: training batches,
    validation, held-out): body masses and friction scales from split(key, 3)'s first two keys,
    noise keys split from the third; disturbance levels and model errors, where the scenario draws
    them, from keys folded out of the third."""
    kb, kf, kn = jax.random.split(key, 3)
    dt = sc.dtype
    bm = _batch_uniform(kb, n, sc.body_mass, dt)
    fs = _batch_uniform(kf, n, sc.friction_scale, dt)
    ks, km = jax.random.split(jax.random.fold_in(kn, 1))
    return _fill(sc, bm, fs, jax.random.split(ks, n), jax.random.split(km, n), jax.random.split(kn, n), dt)


def _batch_uniform(key, n, lo_hi, dtype):
    """(n,) uniform numbers from one key (the tuner's layout), in float64 rounded to ``dtype``."""
    if jax.config.jax_enable_x64:
        return jax.random.uniform(key, (n,), jnp.float64, lo_hi[0], lo_hi[1]).astype(dtype)
    if isinstance(key, jax.core.Tracer):
        return jax.random.uniform(key, (n,), jnp.float32, lo_hi[0], lo_hi[1]).astype(dtype)
    with jax.enable_x64(True):
        wide = np.asarray(jax.random.uniform(key, (n,), jnp.float64, lo_hi[0], lo_hi[1]))
    return jnp.asarray(wide.astype(np.dtype(dtype)))


def sample_indexed(key, index, sc) -> Draws:
    """The draws ``index`` (integers) of the scenario ``sc``, draw i from fold_in(key, i) (the
    Monte-Carlo streams: a draw does not depend on how the draws are chunked or sharded): split into
    body mass, friction scale, disturbance level, model error and noise keys."""
    ks = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(key, i), 5))(jnp.asarray(index))
    dt = sc.dtype
    bm, fs = _uniform(ks[:, 0], sc.body_mass, dt), _uniform(ks[:, 1], sc.friction_scale, dt)
    sigma = _uniform(ks[:, 2], sc.disturbance_sigma, dt)
    err = _uniform(ks[:, 3], (-sc.model_error, sc.model_error), dt)
    return Draws(bm, fs, sigma, err, ks[:, 4])


def plant_family(sc) -> Family:
    """The scenario's plants as a Family of z = (body mass, friction scale):
    ``scale_params(sc.wear(sc.robot, z[0]), 1, z[1])`` (the person's arm of the scenario's robot)."""
    mid = lambda r: 0.5 * (r[0] + r[1])
    return Family(lambda z: scale_params(sc.wear(sc.robot, z[0]), 1.0, z[1]), 2,
                  scale=(mid(sc.body_mass), mid(sc.friction_scale)))


def model_family(sc) -> Family:
    """The controller's models as a Family of z = (mass error,): the nominal person's arm with every
    mass and inertia times (1 + z[0])."""
    return Family(lambda z: scale_params(sc.wear(sc.robot, sc.nominal_body_mass), 1.0 + z[0], 1.0), 1,
                  scale=(max(sc.model_error, 0.1),))


def plants(sc, d: Draws, drawn: bool = True):
    """(plants, models) of the draws ``d`` (stacked). A scenario without model error has one model,
    ``sc.nominal`` (not stacked). ``drawn``: the plants (and models) as :class:`Drawn` of the
    scenario's families -- what the Pallas kernels take (they compile the family in and take z per
    arm); every other backend reads the same numbers from them."""
    z = jnp.stack([d.body_mass, d.friction_scale], -1)
    fp = plant_family(sc)
    plant = fp(z) if drawn else jax.vmap(fp.make)(z)
    if not sc.model_error:
        return plant, sc.nominal
    fm = model_family(sc)
    e = d.model_error[:, None]
    return plant, (fm(e) if drawn else jax.vmap(fm.make)(e))
