"""The plant: eq (2) with its non-idealities, as small composable pure functions, and one step.

    M(q) qdd + C(q, qd) qd + G(q) + F(q, qd) + E(t) = sat(tau)                      (eq 2)

* :func:`joint_friction` -- F = viscous . qd + coulomb . sign(qd) (or a smooth tanh sign);
* :func:`saturate` -- input saturation |tau| <= torque_limit (hard clip, or smooth tanh);
* :func:`backlash` -- the play operator between link and encoder (see its docstring);
* :func:`disturbance` -- E(t) = sigma . randn of eq (38), from a JAX key;
* :func:`step` -- one integration step (semi-implicit Euler or RK4) with the torque held.

A plant whose parameters differ from the controller's nominal model is simply another
:class:`~marse_jax.params.ArmParams` (see :func:`marse_jax.params.scale_params`,
:func:`marse_jax.params.add_human_arm`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .dynamics import forward_dynamics
from .params import ArmParams

METHODS = ("euler", "rk4")


def smooth_sign(x, width):
    """sign(x) when ``width`` == 0, else tanh(x / width) (differentiable at 0)."""
    if isinstance(width, (int, float)) and width == 0:
        return jnp.sign(x)
    return jnp.tanh(x / width)


def joint_friction(params: ArmParams, qd, smooth=0.0):
    """F(qd) = viscous . qd + coulomb . sign(qd); ``smooth`` > 0 uses tanh(qd / smooth) for sign."""
    return params.friction_viscous * qd + params.friction_coulomb * smooth_sign(qd, smooth)


def saturate(tau, limit, smooth=False):
    """Input saturation: clip(tau, -limit, limit), or limit . tanh(tau / limit) when ``smooth``.

    ``limit = inf`` passes tau through unchanged in both forms.
    """
    if not smooth:
        return jnp.clip(tau, -limit, limit)
    finite = jnp.isfinite(limit)
    safe = jnp.where(finite, limit, 1.0)
    return jnp.where(finite, safe * jnp.tanh(tau / safe), tau)


def backlash(y_prev, x, width):
    """Play (backlash) operator: the encoder reading y follows the joint angle x with dead band.

    Model: the controller measures the motor side of a geared joint; the link side x may move by
    up to ``width`` (total play) before it drags the motor side along. So y stays put while
    |x - y| <= width / 2 and otherwise trails x by exactly width / 2:

        y_k = clip(y_{k-1}, x_k - width/2, x_k + width/2).

    ``width = 0`` gives y = x. Stateful: carry y in the loop.
    """
    half = 0.5 * width
    # width = 0 is taken apart: clip(y, x, x) ties both bounds, and JAX splits a tie's derivative
    # between the arguments (d y_k / d x_k = 0.75 instead of 1), which the FD test of the tuning
    # gradient caught.
    return jnp.where(width > 0, jnp.clip(y_prev, x - half, x + half), x)


def disturbance(key, shape=(7,), sigma=0.5, dtype=jnp.float64):  # shape: (n,) for n joints
    """External disturbance E(t) = sigma . randn, eq (38) (sigma = 0.5 is the equation's value)."""
    return sigma * jax.random.normal(key, shape, dtype=dtype)


def acceleration(params: ArmParams, q, qd, tau, external=0.0, friction_smooth=0.0):
    """qdd of eq (2)/(3): M^-1 (tau - C qd - G - F(qd) - E). ``tau`` is the torque at the joint."""
    return forward_dynamics(params, q, qd, tau - joint_friction(params, qd, friction_smooth) - external)


def step(params: ArmParams, q, qd, tau, h, method="rk4", external=0.0, friction_smooth=0.0):
    """Advance (q, qd) by ``h`` with ``tau`` and ``external`` held constant over the step.

    ``method``: "euler" (semi-implicit: qd' = qd + h qdd(q, qd), q' = q + h qd') or "rk4"
    (classical fourth order on the state (q, qd)). RK4's four stages run as a ``lax.scan`` so the
    dynamics are traced once, not four times: measured on one core, the same 13 us per step as
    the unrolled form, and 3.4 s instead of 8.7 s to compile a 2000-step scan. Returns (q', qd').
    """
    f = lambda q_, qd_: acceleration(params, q_, qd_, tau, external, friction_smooth)
    if method == "euler":
        qd_new = qd + h * f(q, qd)
        return q + h * qd_new, qd_new
    if method == "rk4":
        dt = jnp.result_type(q)
        c = jnp.array([0.0, 0.5, 0.5, 1.0], dt)  # stage offsets
        b = jnp.array([1.0, 2.0, 2.0, 1.0], dt) / 6.0  # stage weights

        def stage(carry, cb):
            kq, kv, aq, av = carry
            ci, bi = cb
            nq, nv = qd + ci * h * kv, f(q + ci * h * kq, qd + ci * h * kv)
            return (nq, nv, aq + bi * nq, av + bi * nv), None

        z = jnp.zeros_like(qd)
        (_, _, aq, av), _ = jax.lax.scan(stage, (z, z, z, z), (c, b))
        return q + h * aq, qd + h * av
    raise ValueError(f"step: method={method!r} is not one of {METHODS}")
