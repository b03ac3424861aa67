"""MuJoCo MJX as an alternative plant: the arm of ``to_mjcf(params)`` stepped by ``mjx.step``.

The MJCF holds the rigid-body model only (kinematics, inertias, gravity); joint friction, torque
saturation, backlash and the disturbance are applied by :mod:`marse_jax.loop` exactly as for the
native plant, the friction and disturbance entering MJX as ``qfrc_applied``. One difference is
structural: MJX holds ``qfrc_applied`` fixed over a step, so with RK4 the friction is that of the
velocity at the start of the substep, where the native RK4 evaluates it at every stage (with the
semi-implicit Euler integrator the two schemes are the same).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .mjcf import to_mjcf
from .params import ArmParams

_INTEGRATORS = {"rk4": "RK4", "euler": "Euler"}


def mjx_model(params: ArmParams, timestep: float = 1e-3, integrator: str = "rk4"):
    """The MJX model of ``params`` (concrete values; one XML compile)."""
    import mujoco
    from mujoco import mjx

    try:
        np.asarray(params.mass)
    except jax.errors.TracerArrayConversionError:
        raise ValueError("backend='mjx' builds its model from concrete plant parameters; pass backend=backends.mjx(model) "
                         "(e.g. a model of mjx_models(batch) under vmap) to vmap over plant draws") from None
    if integrator not in _INTEGRATORS:
        raise ValueError(f"integrator={integrator!r}; MJX backend supports {list(_INTEGRATORS)}")
    m = mujoco.MjModel.from_xml_string(to_mjcf(params, timestep=timestep, integrator=_INTEGRATORS[integrator]))
    return mjx.put_model(m)


def mjx_models(params_batch: ArmParams, timestep: float = 1e-3, integrator: str = "rk4"):
    """One MJX model per plant draw (leading axis of every field of ``params_batch``), stacked so
    that it can be vmapped with the draws. Costs one XML compile per draw."""
    n = np.shape(params_batch.mass)[0]
    ms = [mjx_model(jax.tree.map(lambda x: np.asarray(x)[i], params_batch), timestep, integrator) for i in range(n)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *ms)


def terms(model, q, qd):
    """(M(q), C(q, qd) qd + G(q)) from ``mjx.forward``."""
    from mujoco import mjx

    d = mjx.make_data(model)
    d = mjx.forward(model, d.replace(qpos=q, qvel=qd))
    return mjx.full_m(model, d), d.qfrc_bias


def step(model, q, qd, generalized_force):
    """One ``mjx.step`` of the model's integrator and timestep with ``generalized_force`` (torque
    minus friction minus disturbance) as qfrc_applied. Returns (q', qd')."""
    from mujoco import mjx

    d = mjx.make_data(model)
    d = mjx.step(model, d.replace(qpos=q, qvel=qd, qfrc_applied=generalized_force))
    return d.qpos, d.qvel
