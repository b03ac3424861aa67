"""Reference trajectories theta_d(t) with their first two derivatives, and a workspace check.

A reference is a pure function ``t -> (r, rd, rdd)``, each (n,) for an n-joint arm, usable inside
``lax.scan``. Motions of a robot's own (waypoints in its robot file) are :mod:`marse_jax.robots`'.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .params import ArmParams

Reference = Callable


def sine(amplitude=1.0, omega=1.0, offset=0.0, n_joints=7) -> Reference:
    """The paper's theta_d = sin(t) on every joint (defaults; the ETS-MARSE's 7), generalised to
    A sin(w t) + c on each of ``n_joints``."""

    def ref(t):
        a, w, c = (jnp.broadcast_to(jnp.asarray(x, jnp.result_type(t, float)), (n_joints,)) for x in (amplitude, omega, offset))
        return c + a * jnp.sin(w * t), a * w * jnp.cos(w * t), -a * w**2 * jnp.sin(w * t)

    return ref


def _min_jerk_profile(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4, 60 * s - 180 * s**2 + 120 * s**3


def waypoints(times, points) -> Reference:
    """Minimum-jerk segments through joint-space ``points`` (k, n) at ``times`` (k,), at rest at each.

    Before the first time the reference holds the first point, after the last the last point.
    """
    T = jnp.asarray(times, float)
    P = jnp.asarray(points, float)
    if P.ndim != 2 or P.shape[1] < 1 or P.shape[0] != T.shape[0] or P.shape[0] < 2:
        raise ValueError(f"waypoints: need k >= 2 times and a (k, n) array of points (one row per time, one column per "
                         f"joint), got {T.shape}, {P.shape}")
    if not bool(jnp.all(jnp.diff(T) > 0)):
        raise ValueError("waypoints: times must increase strictly")

    def ref(t):
        # compare_all: one vectorised comparison (the default method is a while loop, run inside
        # every step of a rollout: on a GPU a loop of its own kernels per step)
        i = jnp.clip(jnp.searchsorted(T, t, side="right", method="compare_all") - 1, 0, T.shape[0] - 2)
        dur = T[i + 1] - T[i]
        s = jnp.clip((t - T[i]) / dur, 0.0, 1.0)
        b, bd, bdd = _min_jerk_profile(s)
        d = P[i + 1] - P[i]
        inside = ((t >= T[0]) & (t <= T[-1])).astype(d.dtype)
        return P[i] + b * d, inside * bd / dur * d, inside * bdd / dur**2 * d

    return ref


def min_jerk(q_start, q_goal, duration, t_start=0.0) -> Reference:
    """Minimum-jerk point-to-point reach from ``q_start`` to ``q_goal`` over ``duration`` s."""
    return waypoints([t_start, t_start + duration], jnp.stack([jnp.asarray(q_start, float), jnp.asarray(q_goal, float)]))


# Hand to mouth and back, an activity of daily living, inside Table 1's workspace (degrees):
# rest (arm slightly forward, elbow bent), hand at the mouth, back to rest; 2 s each way, 1 s hold.
HAND_TO_MOUTH_DEG = (
    (20.0, 20.0, 0.0, 30.0, 0.0, 0.0, 0.0),
    (40.0, 45.0, 20.0, 110.0, -30.0, -10.0, 20.0),
    (40.0, 45.0, 20.0, 110.0, -30.0, -10.0, 20.0),
    (20.0, 20.0, 0.0, 30.0, 0.0, 0.0, 0.0),
)
HAND_TO_MOUTH_TIMES = (0.0, 2.0, 3.0, 5.0)


def hand_to_mouth(time_scale=1.0) -> Reference:
    """Hand-to-mouth and back (5 s at ``time_scale`` 1), every joint inside Table 1's ranges."""
    return waypoints(np.array(HAND_TO_MOUTH_TIMES) * time_scale, np.radians(np.array(HAND_TO_MOUTH_DEG)))


def workspace_violations(reference: Reference, params: ArmParams, duration, h=1e-2):
    """Where ``reference`` leaves the arm's joint ranges (Table 1 for the ETS-MARSE): a list of dicts, one per joint that does
    (joint number from 1, first time, the extreme value in degrees, the range in degrees)."""
    t = np.arange(0.0, duration + 1e-12, h)
    r = np.asarray(jax.vmap(lambda tt: reference(tt)[0])(jnp.asarray(t)))
    lo, hi = np.asarray(params.q_min), np.asarray(params.q_max)
    out = []
    for j in range(r.shape[1]):
        bad = (r[:, j] < lo[j] - 1e-9) | (r[:, j] > hi[j] + 1e-9)
        if bad.any():
            k = int(np.argmax(bad))
            ext = r[:, j].min() if r[bad, j].min() < lo[j] else r[:, j].max()
            out.append({"joint": j + 1, "first_time_s": float(t[k]), "extreme_deg": float(np.degrees(ext)),
                        "range_deg": [float(np.degrees(lo[j])), float(np.degrees(hi[j]))]})
    return out

