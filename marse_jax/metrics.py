"""Per-joint performance metrics of a :class:`~marse_jax.loop.Trajectory` (pure JAX, jit-able).

Definitions (each returns a (7,) array; e = theta_d - theta, time from the trajectory):
* rmse = sqrt(mean e^2); iae = int |e| dt; itae = int t |e| dt; ise = int e^2 dt;
* max_abs_error = max |e|;
* overshoot = the largest |e| after the error first changes sign (0 if it never does): how far
  the joint goes past the reference once it has reached it;
* settling_time = the last time |e| is above the band max(band_frac * peak-to-peak(theta_d), band_min)
  (0 if never above it; the duration if still above it at the end);
* rms_torque = sqrt(mean u^2); peak_torque = max |u|;
* chattering = total variation of u per second, sum |u_{k+1} - u_k| / duration.
"""
from __future__ import annotations

import jax.numpy as jnp

METRIC_NAMES = (
    "rmse", "iae", "itae", "ise", "max_abs_error", "overshoot", "settling_time", "rms_torque", "peak_torque", "chattering",
)


def compute_metrics(traj, band_frac=0.02, band_min=1e-3):
    """A dict of (7,) arrays, one per name in :data:`METRIC_NAMES`."""
    t, e, u = traj.t, traj.e, traj.u
    h = t[1] - t[0] if t.shape[0] > 1 else jnp.asarray(1.0, e.dtype)
    duration = h * t.shape[0]
    ae = jnp.abs(e)
    s = jnp.sign(e)
    crossed = jnp.cumsum((s[1:] * s[:-1] < 0).astype(jnp.int32), axis=0) > 0
    crossed = jnp.concatenate([jnp.zeros_like(crossed[:1]), crossed], axis=0)
    overshoot = jnp.max(jnp.where(crossed, ae, 0.0), axis=0)
    band = jnp.maximum(band_frac * (jnp.max(traj.q_des, 0) - jnp.min(traj.q_des, 0)), band_min)
    outside = ae > band[None, :]
    idx = jnp.arange(t.shape[0])[:, None]
    last = jnp.max(jnp.where(outside, idx, -1), axis=0)
    settling = jnp.where(last < 0, 0.0, jnp.where(last == t.shape[0] - 1, duration, t[jnp.clip(last + 1, 0, t.shape[0] - 1)]))
    return {
        "rmse": jnp.sqrt(jnp.mean(e**2, axis=0)),
        "iae": jnp.sum(ae, axis=0) * h,
        "itae": jnp.sum(t[:, None] * ae, axis=0) * h,
        "ise": jnp.sum(e**2, axis=0) * h,
        "max_abs_error": jnp.max(ae, axis=0),
        "overshoot": overshoot,
        "settling_time": settling,
        "rms_torque": jnp.sqrt(jnp.mean(u**2, axis=0)),
        "peak_torque": jnp.max(jnp.abs(u), axis=0),
        "chattering": jnp.sum(jnp.abs(jnp.diff(u, axis=0)), axis=0) / duration,
    }
