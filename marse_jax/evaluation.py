"""Rollouts and scores of a scenario's draws: the one path from draws to per-draw costs and metrics.

    d = draws.sample_indexed(key, range(n), sc)          # or draws.sample(key, n, sc)
    out = evaluate(sc, gains, d)                          # {"cost", "terms", "diverged", "rmse", ...}, each (n, ...)

Every consumer goes through :func:`rollout` (one draw's closed loop) and :func:`scores` (its cost,
the cost's terms and marse_jax.metrics' per-joint metrics): the tuner's training loss (tanh
boundary layer, tuning/loss.py), its validation and held-out evaluation and the report
(tuning/objective.py), ``marse-mc`` and ``marse-study``. A training rollout may smooth the
plant's Coulomb sign (``scenario.loop.friction_smooth``) and differentiates through
``scenario.loop.gradient``; an evaluation (``sign="exact"``) runs the exact plant and sign,
forward only.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import backends
from . import draws as D
from .cost import DIVERGED_COST, TERMS, cost_terms
from .gradients import Whole
from .loop import rollout as loop_rollout
from .metrics import compute_metrics
from .sharding import map_sharded, shard_batch

METRICS = ("rmse", "max_abs_error", "peak_torque", "rms_torque", "chattering")  # the per-joint metrics a score holds
FIXED = ("alpha", "a", "d", "theta_offset", "gravity")  # the kinematics: no plant draw changes them
# (The armature is not among them, though no draw changes it either: compiled in as a constant, it
# changed the rounding of the ETS-MARSE's tuning steps at 1e-12 (a 120-step CTPD run then ended
# elsewhere); from the draw, every result is the one before the field, bit for bit.)


def rollout(sc, gains, plant, nominal, key, disturbance_sigma=None, *, sign="exact", phi=None, training=None, mjx_model=None):
    """One draw's closed loop. ``plant``/``nominal``: the draw's plant and the controller's model
    (:func:`marse_jax.draws.plants`); ``key``: its noise key; ``disturbance_sigma``: its level where
    the scenario draws one (None: the scenario's fixed level). ``sign``: the controller's "exact"
    sign or "tanh" (boundary layer ``phi``). ``training`` (default: a tanh rollout is one): the
    scenario's loop as it is -- its gradient options and the training plant's smoothed friction;
    else an evaluation, the exact plant forward only. ``mjx_model``: the draw's MuJoCo model where
    the scenario's backend is "mjx".

    The kinematic fields of the plant (FIXED) are taken from ``sc.robot``, constants of the
    compiled program, so that the Pallas kernels compile them in (a vmapped draw would hand them
    over as per-arm operands); a plant of other kinematics is refused where it is concrete."""
    plant = _fixed_kinematics(plant, sc.robot)
    opts = sc.options._replace(sign="exact") if sign == "exact" else sc.options._replace(sign=sign, phi=phi)
    training = sign != "exact" if training is None else training
    loop = sc.loop if training else sc.loop._replace(friction_smooth=0.0, gradient=Whole())
    backend = backends.mjx(mjx_model) if mjx_model is not None else sc.backend
    q0 = sc.reference(jnp.asarray(0.0, plant.mass.dtype))[0] if sc.q0 is None else sc.q0
    scale = 1.0 if disturbance_sigma is None or not sc.sigma_drawn else disturbance_sigma / sc.loop.disturbance_sigma
    return loop_rollout(plant, nominal, sc.controller, gains, sc.reference, sc.duration, key, cfg=loop, options=opts, q0=q0,
                        backend=backend, disturbance_scale=scale)


def scores(sc, tr, plant) -> dict:
    """A rollout's cost (DIVERGED_COST where it diverged), the cost's terms (TERMS order), the
    per-joint METRICS and where it diverged."""
    terms = cost_terms(tr, plant, sc.cost, sc.duration)
    m = compute_metrics(tr)
    return {"cost": jnp.where(tr.diverged, DIVERGED_COST, sum(terms)), "terms": jnp.stack(terms),
            "diverged": tr.diverged, "diverged_time": tr.diverged_time, "diverged_joint": tr.diverged_joint,
            **{k: m[k] for k in METRICS}}


def score_draw(sc, gains, d: D.Draws, plant, nominal, mjx_model=None) -> dict:
    """:func:`scores` of the exact-sign rollout of one draw."""
    tr = rollout(sc, gains, plant, nominal, d.key, d.disturbance_sigma, mjx_model=mjx_model)
    return scores(sc, tr, plant)


def mjx_models(sc, plant_batch):
    """One MuJoCo MJX model per plant draw (marse_jax.mjx_plant), at the scenario's plant step."""
    from .mjx_plant import mjx_models as build

    h = sc.loop.h / sc.loop.substeps if sc.loop.mode == "sampled" else sc.loop.h
    return build(plant_batch, h, sc.loop.integrator)


def drawn_plants(sc) -> bool:
    """Whether the scenario's backend takes its plants as a Family (the Pallas kernels)."""
    return sc.backend != "mjx" and sc.backend.drawn


def make_batch(sc):
    """A jitted function (draws, gains, mjx models or None) -> {name: (n, ...)} of :func:`score_draw`
    over a batch of draws, each device its slice of the batch. The gains are an argument: every
    gain set of one scenario runs the same compiled program. With the "mjx" backend the models are
    :func:`mjx_models` of the draws' plants (non-drawn)."""
    def local(gains, d):
        plant, nominal = D.plants(sc, d, drawn_plants(sc))
        axes = (0, 0, 0 if sc.model_error else None)
        return jax.vmap(lambda dd, p, n: score_draw(sc, gains, dd, p, n), in_axes=axes)(d, plant, nominal)

    def batch(d, gains, models=None):
        if models is None:
            return map_sharded(local, d, consts=gains)
        d = shard_batch(d)
        plant, nominal = D.plants(sc, d, drawn=False)
        axes = (0, 0, 0 if sc.model_error else None, 0)
        return jax.vmap(lambda dd, p, n, m: score_draw(sc, gains, dd, p, n, m), in_axes=axes)(d, plant, nominal, shard_batch(models))

    return jax.jit(batch)


def evaluate(sc, gains, d: D.Draws, fn=None) -> dict:
    """Per-draw scores of ``gains`` on the draws ``d`` as NumPy arrays (``fn``: a :func:`make_batch`
    of ``sc``, to share its compile)."""
    fn = fn or make_batch(sc)
    models = mjx_models(sc, D.plants(sc, d, drawn=False)[0]) if sc.backend == "mjx" else None
    return jax.tree.map(np.asarray, fn(d, gains, models))


def summary(res: dict) -> dict:
    """The report's summary of per-draw scores (:func:`evaluate`): counts, the first divergence,
    and over the draws that did not diverge the mean cost, its terms and the mean metrics."""
    div = np.asarray(res["diverged"]).astype(bool)
    ok = ~div
    out = {"n": int(div.size), "diverged": int(div.sum()), "costs": np.asarray(res["cost"]).tolist()}
    if div.any():
        first = int(np.argmin(np.asarray(res["diverged_time"])))
        out["first_divergence"] = {"time_s": float(res["diverged_time"][first]), "joint": int(res["diverged_joint"][first]) + 1}
    if ok.any():
        out["cost_mean"] = float(np.asarray(res["cost"])[ok].mean())
        out["terms"] = dict(zip(TERMS, np.asarray(res["terms"])[ok].mean(axis=0).tolist()))
        for name in ("rmse", "max_abs_error", "peak_torque", "chattering"):
            out[name] = np.asarray(res[name])[ok].mean(axis=0).tolist()
        out["rmse_mean_over_joints"] = float(np.mean(out["rmse"]))
    return out


def _fixed_kinematics(plant, robot):
    """``plant`` with FIXED taken from ``robot`` (see :func:`rollout`)."""
    if isinstance(plant, D.Drawn):
        _check_fixed(plant.family.base, robot)
        return D.Drawn(plant.params._replace(**{k: getattr(robot, k) for k in FIXED}), plant.z, plant.family)
    _check_fixed(plant, robot)
    return plant._replace(**{k: getattr(robot, k) for k in FIXED})


def _check_fixed(plant, robot):
    for k in FIXED:
        try:
            v = np.asarray(getattr(plant, k))
        except jax.errors.TracerArrayConversionError:
            continue
        if not np.array_equal(np.broadcast_to(v, np.shape(getattr(robot, k))), np.asarray(getattr(robot, k))):
            raise ValueError(f"rollout: the plant's {k!r} differs from the scenario robot's; plant draws vary masses, "
                             "inertias and friction only -- build the scenario from that robot (make_scenario, Scenario.robot)")
