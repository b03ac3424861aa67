"""The tuning loss: the cost of :mod:`marse_jax.cost` over a batch of training rollouts, and the
gains' unconstrained parametrisation.

A training rollout is :func:`marse_jax.evaluation.rollout` with the boundary layer tanh(s / phi)
(and the scenario's gradient options); the batch loss aggregates the per-rollout costs
(:func:`marse_jax.cost.aggregate`). A diverged rollout costs DIVERGED_COST (and no gradient).

Gains are optimised in an unconstrained space: each gain's own map (``controllers.GAIN_SPECS``:
log of a positive gain, the log-odds of mu on its tuning range).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from marse_jax import draws as D
from marse_jax import evaluation as E
from marse_jax.controllers import FOLLOWERS, GAIN_FIELDS, GAIN_SPECS, Gains
from marse_jax.cost import DIVERGED_COST, TERMS, aggregate, cost_terms  # noqa: F401  (the loss's names)
from marse_jax.gradients import Whole
from marse_jax.scenario import Scenario, make_scenario  # noqa: F401
from marse_jax.sharding import vmap_sharded  # each device its slice of the batch


# ---- parametrisation ------------------------------------------------------------------------------


def to_theta(gains: Gains, tune, per_joint: bool):
    """Unconstrained parameters of the tuned gains: {name: (n,) or ()} (each gain's GainSpec map)."""
    out = {}
    for k in tune:
        v = jnp.asarray(getattr(gains, k))
        out[k] = GAIN_SPECS[k].to_unconstrained(v if per_joint else v.mean())
    return out


def from_theta(theta, base: Gains) -> Gains:
    """Gains with the tuned fields replaced by the map of ``theta``; the rest from ``base``, all in
    ``base``'s dtype."""
    vals = base._asdict()
    for k, z in theta.items():
        vals[k] = jnp.broadcast_to(GAIN_SPECS[k].from_unconstrained(z), jnp.shape(vals[k])).astype(vals[k].dtype)
    for k, leader in FOLLOWERS.items():  # mu_s follows mu where it is not tuned itself
        if leader in theta and k not in theta:
            vals[k] = vals[leader]
    return Gains(**vals)


# ---- draws and cost --------------------------------------------------------------------------------


def draw(key, n: int, sc: Scenario):
    """n training draws of the scenario (:func:`marse_jax.draws.sample`): (plants, noise keys,
    {"body_mass", "friction_scale"}). The plants are :func:`marse_jax.draws.plant_family`'s draws
    (marse_jax.draws.Drawn: they read as ArmParams; the Pallas kernels compile the family in and
    take only z per arm). The tuner trains on the scenario's fixed disturbance level and its
    nominal model (make_objective refuses drawn levels and model errors)."""
    d = D.sample(key, n, sc)
    plants, _ = D.plants(sc, d)
    return plants, d.key, {"body_mass": d.body_mass, "friction_scale": d.friction_scale}


def rollout_cost(gains: Gains, plant, key, sc: Scenario, phi=None, exact_sign=False):
    """(cost, diverged, trajectory) of one rollout of ``plant`` (one of :func:`draw`'s) with the
    noise ``key``. ``phi``: boundary-layer width (tanh sign); ``exact_sign``: the controller's exact
    sign and the exact plant, forward only (:func:`marse_jax.evaluation.rollout`)."""
    tr = E.rollout(sc, gains, plant, sc.nominal, key, sign="exact" if exact_sign else "tanh", phi=phi)
    terms = cost_terms(tr, plant, sc.cost, sc.duration)
    if sc.cost.switching_chattering and not exact_sign and "ks" in sc.controller.uses:
        terms = terms[:2] + (terms[2] + switching_chattering(gains, plant, key, sc),) + terms[3:]
    return jnp.where(tr.diverged, DIVERGED_COST, sum(terms)), tr.diverged, tr


def switching_chattering(gains: Gains, plant, key, sc: Scenario):
    """The chattering that the boundary layer tanh(s / phi) hides from a training rollout:
    w_tv sum_j K_s,j TV(sign(s_j)) / T, with the sign's total variation (2 per flip) counted on the
    rollout of the same draw and noise under the exact sign (forward only: no derivative but the
    one in K_s). Within the boundary layer the smoothed switching torque K_s tanh(s / phi) barely
    varies, while the exact one flips by 2 K_s at every change of sign -- up to every sample in a
    sampled-data sliding mode -- so the exact law's total variation grows with K_s where the
    training rollout's does not (train.switching_chattering)."""
    fixed = jax.lax.stop_gradient
    forward = sc._replace(loop=sc.loop._replace(gradient=Whole()))  # the training plant, forward only
    tr = E.rollout(forward, fixed(gains), fixed(plant), sc.nominal, key, sign="exact", training=True)
    flips = jnp.sum(jnp.abs(jnp.diff(jnp.sign(tr.s), axis=0)), axis=0) / sc.duration
    return sc.cost.weights[2] * jnp.sum(gains.ks * fixed(flips))


def batch_loss(theta, base: Gains, plants, keys, phi, sc: Scenario):
    """(loss, (costs, n_diverged)) over a batch of plant draws and noise keys."""
    gains = from_theta(theta, base)
    costs, div, _ = vmap_sharded(lambda c, p, k: rollout_cost(c[0], p, k, sc, c[1]), plants, keys, consts=(gains, phi))
    return aggregate(costs, sc.cost.risk_fraction), (costs, jnp.sum(div))


def gains_to_table(gains: Gains) -> dict:
    return {k: np.asarray(getattr(gains, k)).tolist() for k in GAIN_FIELDS}
