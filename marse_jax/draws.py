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

import jax
import jax.numpy as jnp
import numpy as np

from .params import ArmParams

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
