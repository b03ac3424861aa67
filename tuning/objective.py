"""The tuning objective as a value for any optimiser: the one that ``marse-tune`` and every baseline
of ``benchmarks/tuner_vs_baselines.py`` minimise.

    obj = make_objective("configs/default.toml")
    obj.loss(obj.theta0, jax.random.PRNGKey(0))          # one training batch's loss
    jax.grad(obj.loss)(obj.theta0, key)                  # its gradient, (49,)
    obj.evaluate(theta, obj.heldout_key, 64)             # held-out per-rollout costs
    obj.scores(mj.paper_gains(), obj.heldout_key, 64)    # held-out per-draw costs, terms, metrics of any gains
    obj.gains(theta)                                     # {"kp": (n,), ...}: a gain file's [gains]

``theta`` is a 1-D vector in the optimiser's space (tuning/loss.py): the log of every tuned positive
gain and the log-odds of mu on its tuning range (controllers.GAIN_SPECS), per joint or one per gain (``train.per_joint``), in
the order of ``train.tune``. Untuned gains are the initial gain file's.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import marse_jax as mj
from marse_jax import config as C
from marse_jax import draws as D
from marse_jax import evaluation as E
from marse_jax import streams
from marse_jax.controllers import GAIN_KEYS, Controller
from marse_jax.scenario import Scenario, make_scenario
from marse_jax.sharding import vmap_sharded
from tuning import loss as L

class Objective(NamedTuple):
    """A tuning problem in a flat parameter space (module docstring)."""

    theta0: jax.Array  # (P,) the initial gains' parameters
    loss: Callable  # (theta, key, phi=None) -> scalar: one training batch (train.seeds draws), tanh(s / phi); phi None: train.phi_end
    loss_and_aux: Callable  # (theta, key, phi) -> (loss, (per-rollout costs, number diverged))
    evaluate: Callable  # (theta, key, n) -> (n,) float64 per-rollout costs, exact sign, exact plant; diverged: DIVERGED_COST
    population: Callable  # (thetas (m, P), key, n) -> (m, n): every candidate on the same n draws (common random numbers), as evaluate
    scores: Callable  # (gains, key, n) -> {name: (n, ...)} per-draw scores (marse_jax.evaluation.scores) of any Gains, as evaluate
    gains: Callable  # theta -> {name: (n,) array} for every gain (a gain file's [gains] table; n joints)
    theta: Callable  # {name: number or (n,)} -> theta (untuned names must equal the initial ones' or are ignored)
    heldout_key: jax.Array  # the key of the held-out draws (disjoint from the training keys: marse_jax.streams)
    scenario: Scenario  # the training rollouts' scenario
    base: mj.Gains  # the initial gains


def _layout(tune, per_joint, n_joints):
    size = n_joints if per_joint else 1
    return [(k, size) for k in tune]


def check_trainable(cfg: dict) -> None:
    """Refuse a scenario the tuner cannot train on, naming the key (ConfigError)."""
    s = cfg["scenario"]
    if s["backend"] == "mjx":
        raise C.ConfigError("config key 'scenario.backend': 'mjx' needs a MuJoCo model per plant draw, which marse-mc and "
                            "marse-study build for evaluation only; tune with 'auto', 'native', 'ffi' or 'pallas'")
    if isinstance(s["disturbance_sigma"], list) and s["disturbance_sigma"][0] != s["disturbance_sigma"][1]:
        raise C.ConfigError("config key 'scenario.disturbance_sigma': the tuner trains at one disturbance level; give one "
                            "number (marse-mc and marse-study's stress sets evaluate ranges of levels)")
    if s["model_error"]:
        raise C.ConfigError("config key 'scenario.model_error': the tuner trains with the scenario's nominal model; set it to 0 "
                            "(marse-mc and marse-study's stress sets evaluate model errors)")


def make_objective(config, init: dict | None = None, controller: Controller | None = None) -> Objective:
    """The objective of a tuning config: a path, or a dict (validated here; a validated one passes
    unchanged). ``init``: the initial gains' table (default: the config's ``train.init`` file).
    ``controller``: a controller value to tune instead of the one ``scenario.controller`` names
    (a variant of it, e.g. ``NCFPIDSMC._replace(...)``, with the same gains); the training, the
    validation and the held-out evaluation all roll it out."""
    if isinstance(config, (str, bytes)) or hasattr(config, "__fspath__"):
        path = C.find_config(str(config))
        cfg = C.validate_tuning(C.load_toml(path))
        if init is None:
            init = C.load_gain_file(C.find_config(cfg["train"]["init"], beside=path), C.scenario_robot(cfg["scenario"]).n_joints)[1]
    else:
        cfg = C.validate_tuning(config)
        if init is None:
            init = C.load_gain_file(cfg["train"]["init"], C.scenario_robot(cfg["scenario"]).n_joints)[1]
    check_trainable(cfg)
    t = cfg["train"]
    sc = make_scenario(cfg, controller=controller)
    nj = sc.n_joints
    base = mj.make_gains(dtype=jnp.dtype(cfg["scenario"]["dtype"]), n_joints=nj, **init)
    mj.validate_gains(base, n_joints=nj)
    layout = _layout(t["tune"], t["per_joint"], nj)

    def unflatten(v):
        out, i = {}, 0
        for k, n in layout:
            out[k] = v[i] if n == 1 else v[i:i + n]
            i += n
        return out

    def flatten(d):
        return jnp.concatenate([jnp.ravel(d[k]) for k, _ in layout])

    theta0 = flatten(L.to_theta(base, t["tune"], t["per_joint"]))
    phi_end = t["phi_end"]

    def loss_and_aux(theta, key, phi):
        plants, keys, _ = L.draw(key, t["seeds"], sc)
        return L.batch_loss(unflatten(theta), base, plants, keys, phi, sc)

    def loss(theta, key, phi=None):
        return loss_and_aux(theta, key, jnp.asarray(phi_end if phi is None else phi))[0]

    sc64 = make_scenario(cfg, dtype="float64", controller=sc.controller)  # evaluations in float64 whatever the training dtype
    base64 = mj.make_gains(dtype=jnp.float64, n_joints=nj, **init)

    def score(gains, d, plants):
        nominal = sc64.nominal
        return vmap_sharded(lambda g, dd, p: E.score_draw(sc64, g, dd, p, nominal), d, plants, consts=gains)

    score_operands = jax.jit(score)

    def scores(gains, key, n):
        # the draws made first and handed over as operands (the validation below makes them inside
        # its compiled program: the same numbers, compiled apart, so equal to rounding)
        d = D.sample(key, n, sc64)
        plants, _ = D.plants(sc64, d)
        return score_operands(jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), gains), *jax.device_put((d, plants)))

    @jax.jit(static_argnums=2)
    def evaluate(theta, key, n):
        gains = L.from_theta(unflatten(jnp.asarray(theta, jnp.float64)), base64)
        d = D.sample(key, n, sc64)
        return score(gains, d, D.plants(sc64, d)[0])["cost"]

    @jax.jit(static_argnums=2)
    def population(thetas, key, n):
        m = thetas.shape[0]
        d = D.sample(key, n, sc64)
        plants, nominal = D.plants(sc64, d)
        rep = lambda x: jnp.broadcast_to(x[None], (m,) + x.shape).reshape((m * n,) + x.shape[1:])
        d, plants = jax.tree.map(rep, (d, plants))
        th = jnp.repeat(jnp.asarray(thetas, jnp.float64), n, axis=0)

        def one(_, t, dd, p):
            return E.score_draw(sc64, L.from_theta(unflatten(t), base64), dd, p, nominal)["cost"]

        return vmap_sharded(one, th, d, plants).reshape(m, n)

    def gains(theta):
        g = L.from_theta(unflatten(theta), base)
        return {k: getattr(g, k) for k in GAIN_KEYS}

    def to_theta(table):
        g = mj.make_gains(dtype=base.kp.dtype, n_joints=nj, **{**{k: getattr(base, k) for k in GAIN_KEYS}, **table})
        return flatten(L.to_theta(g, t["tune"], t["per_joint"]))

    return Objective(theta0=theta0, loss=loss, loss_and_aux=loss_and_aux, evaluate=evaluate, population=population, scores=scores,
                     gains=gains, theta=to_theta, heldout_key=streams.key("held-out", t["seed"]), scenario=sc, base=base)


def as_table(gains: dict) -> dict:
    """A gains dict (of :attr:`Objective.gains`) as plain lists, for a gain file."""
    return {k: np.asarray(v, np.float64).tolist() for k, v in gains.items()}


def make_evaluator(objective, n_seeds):
    """gains -> held-out metrics (:func:`marse_jax.evaluation.summary`) of ``objective``'s held-out
    draws (never used in training), exact sign, float64: every candidate's gains through the same
    compiled rollouts (:attr:`tuning.objective.Objective.scores`)."""

    def evaluate(gains):
        res = jax.tree.map(np.asarray, objective.scores(gains, objective.heldout_key, n_seeds))
        return {"mode": objective.scenario.loop.mode, **E.summary(res)}

    return evaluate
