"""marse-study's protocol: the study config, each law's start, its tuning runs and their selection, and
the evaluation of every candidate on the same draws of each evaluation set (the module docstring of
marse_jax/cli/study.py says what the study does; docs/study.md why).
"""
from __future__ import annotations

import os
import time

import jax
import numpy as np

from marse_jax import evaluation as E
from marse_jax import montecarlo as MC
from marse_jax import config as C
from marse_jax.config import ConfigError, apply_overrides, find_config, load_gain_file, load_toml, validate_tuning
from marse_jax.controllers import CONTROLLERS, GAIN_SPECS, get_controller, make_gains
from marse_jax.scenario import make_scenario
from tuning.loss import DIVERGED_COST
from tuning.objective import as_table, make_objective
from tuning.study.stats import row
from tuning.tuner import Tuner

TUNING_SECTIONS = ("scenario", "loss", "train")
STUDY_DEFAULTS = {"tuning": "default.toml", "controllers": list(CONTROLLERS), "tuning_seeds": [0, 1, 2], "validation_draws": 256,
                  "test_draws": 1000, "test_draws_gpu": 10000, "stress_draws": 500, "stress_draws_gpu": 5000, "seed": 100, "chunk": 64}
STRESS_KEYS = ("body_mass", "friction_scale", "disturbance_sigma", "model_error", "nominal_body_mass", "control_rate")  # scenario keys


def _fail(key, msg, fix):
    raise ConfigError(f"config key '{key}': {msg}; {fix}")


def _int(key, v, lo):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        _fail(key, f"{v!r}", f"give a whole number >= {lo}")
    return v


def _check_stress(name, table, cfg):
    """A stress set's validated config: the scenario's with the set's keys over it (the one schema,
    errors naming ``stress.NAME.KEY``)."""
    if name == "nominal" or not name.replace("_", "").isalnum():
        _fail(f"stress.{name}", "not a usable set name", "use letters, digits and _ (not 'nominal': the scenario's own set)")
    if not isinstance(table, dict) or not table:
        _fail(f"stress.{name}", f"expected a table of settings, got {table!r}", f"give one or more of {list(STRESS_KEYS)}")
    for k in table:
        if k not in STRESS_KEYS:
            _fail(f"stress.{name}.{k}", "unknown key", f"a stress set overrides the scenario keys {list(STRESS_KEYS)}")
    try:
        return validate_tuning({"scenario": {**cfg["scenario"], **table}, "loss": cfg["loss"]})
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("config key 'scenario.", f"config key 'stress.{name}.", 1)) from None


def load_study(path: str, settings=()) -> dict:
    """The validated study: ``{"study", "init", "stress", "configs": {NAME: tuning config},
    "tables": {NAME: initial gains}, "tuning_path"}``; ConfigError naming the key otherwise."""
    doc = load_toml(path)
    unknown = set(doc) - {"study", "init", "stress"}
    if unknown:
        _fail(sorted(unknown)[0], "unknown section", "a study config has [study], [init] and [stress.NAME] tables")
    tuning_settings = [s for s in settings if s.partition(".")[0].strip() in TUNING_SECTIONS]
    doc = apply_overrides(doc, [s for s in settings if s not in tuning_settings])
    st = {**STUDY_DEFAULTS, **doc.get("study", {})}
    bad = set(st) - set(STUDY_DEFAULTS)
    if bad:
        _fail(f"study.{sorted(bad)[0]}", "unknown key", f"valid keys of [study] are {sorted(STUDY_DEFAULTS)}")
    names = st["controllers"]
    if not (isinstance(names, list) and names and all(n in CONTROLLERS for n in names) and len(set(names)) == len(names)):
        _fail("study.controllers", f"{names!r}", f"give a list of distinct names from {list(CONTROLLERS)}")
    seeds = st["tuning_seeds"]
    if not (isinstance(seeds, list) and seeds and len(set(map(str, seeds))) == len(seeds)):
        _fail("study.tuning_seeds", f"{seeds!r}", "give a list of distinct whole numbers >= 0")
    for i, s in enumerate(seeds):
        _int(f"study.tuning_seeds[{i}]", s, 0)
    for k in ("validation_draws", "test_draws", "test_draws_gpu", "stress_draws", "stress_draws_gpu", "chunk"):
        _int(f"study.{k}", st[k], 1)
    _int("study.seed", st["seed"], 0)
    for k in ("train.seed", "train.tune", "train.init", "scenario.controller"):
        if any(x.partition("=")[0].strip() == k for x in settings):
            _fail(k, "set per controller by the study", "use study.tuning_seeds, the controllers' gains (Controller.uses), "
                  "[init] and study.controllers instead")
    if not isinstance(st["tuning"], str):
        _fail("study.tuning", f"{st['tuning']!r}", "give the path of a tuning config")
    tuning_path = find_config(st["tuning"], beside=find_config(path))
    raw = apply_overrides(load_toml(tuning_path), tuning_settings)
    init = doc.get("init", {})
    if not isinstance(init, dict):
        _fail("init", f"expected a table, got {init!r}", "write [init] with one gain file per controller")
    configs, tables, starts = {}, {}, {}
    n_joints = C.scenario_robot(validate_tuning(raw)["scenario"]).n_joints
    for name in names:
        given = init.get(name)
        files = given if isinstance(given, list) else [given]
        if not files or not all(isinstance(f, str) for f in files):
            _fail(f"init.{name}", "missing" if given is None else f"{given!r}",
                  f"give {name}'s initial gain file (configs/tune_init_{name.lower()}.toml), or a list of them (the study "
                  "starts from the one with the lowest validation cost)")
        starts[name] = []
        for f in files:
            file = find_config(f, beside=find_config(path))
            if not os.path.exists(file):
                _fail(f"init.{name}", f"{f!r} does not exist", "give an existing gain file")
            ctrl, table = load_gain_file(file, n_joints)
            if ctrl != name:
                _fail(f"init.{name}", f"{f} holds gains of {ctrl}", f"give a gain file of {name}")
            for k in CONTROLLERS[name].uses:
                if not GAIN_SPECS[k].tunable(table[k]):
                    lo, hi = GAIN_SPECS[k].tune_range
                    _fail(f"init.{name}", f"{f}: gains.{k} = {table[k]} is outside ({lo:g}, {hi:g}), the range the tuner can represent",
                          f"start from {lo:g} < {k} < {hi:g}")
            starts[name].append((f, table))
        cfg = {**raw, "scenario": {**raw.get("scenario", {}), "controller": name},
               "train": {**raw.get("train", {}), "init": files[0], "tune": list(CONTROLLERS[name].uses), "seed": seeds[0]}}
        configs[name] = validate_tuning(cfg)
        tables[name] = starts[name][0][1]
    stress = doc.get("stress", {})
    if not isinstance(stress, dict):
        _fail("stress", f"expected tables [stress.NAME], got {stress!r}", "write [stress.NAME] tables of settings")
    any_cfg = configs[names[0]]
    sets = {"nominal": validate_tuning({"scenario": any_cfg["scenario"], "loss": any_cfg["loss"]})}
    for name, table in stress.items():
        sets[name] = _check_stress(name, table, any_cfg)
    for name, cfg in sets.items():  # marse-mc's memory preflight, per evaluation set
        sc = cfg["scenario"]
        need, have = MC.chunk_memory(st["chunk"], sc["duration"], sc["control_rate"], sc["memory_s"], sc["dtype"],
                                    C.scenario_robot(sc).n_joints)
        if need > 0.5 * have:
            _fail("study.chunk", f"{st['chunk']} draws per chunk of the set {name!r} need ~{need / 2**30:.1f} GiB, more than half of "
                  f"this machine's {have / 2**30:.0f} GiB", "lower study.chunk or the set's control_rate")
    return {"study": st, "init": {n: starts[n][0][0] for n in names}, "starts": starts, "stress": stress, "configs": configs,
            "tables": tables, "tuning_path": tuning_path, "path": path, "sets": sets}


def choose_start(study: dict, name: str, n_val: int, val_key, say) -> dict:
    """Of a controller's initial gain files (``[init]``: one, or a list), the one with the lowest
    validation cost; sets ``study["init"]``, ``["tables"]`` and the tuning config's ``train.init``
    to it and returns {file: validation cost} (empty for one file)."""
    options = study["starts"][name]
    if len(options) == 1:
        return {}
    costs = {}
    for f, t in options:
        obj = make_objective(study["configs"][name], init=t)
        costs[f] = float(np.mean(obj.evaluate(obj.theta0, val_key, n_val)))
    f, table = min(options, key=lambda o: costs[o[0]])
    say(f"  {name}: starts from {f} (validation cost " + ", ".join(f"{k} {v:.4g}" for k, v in costs.items()) + ")")
    study["init"][name], study["tables"][name] = f, table
    study["configs"][name] = {**study["configs"][name], "train": {**study["configs"][name]["train"], "init": f}}
    return costs


def eval_sets(study: dict) -> dict:
    """{set name: validated config}: "nominal" (the scenario's own draws) and each stress set (the
    scenario with the set's keys over it)."""
    return study["sets"]


def tune_controller(name, cfg, table, seeds, n_val, val_key, say):
    """Every seed's tuned gains, history and timing, and their validation costs (module docstring)."""
    obj = make_objective(cfg, init=table)
    tuner = Tuner(cfg, obj)
    t0 = time.perf_counter()
    tuner.compile(tuner.init_state())
    compile_s = time.perf_counter() - t0
    runs = {}
    for seed in seeds:
        tz = tuner.reseeded(seed)
        t0 = time.perf_counter()
        state = tz.run(tz.init_state())
        steps_s = time.perf_counter() - t0
        gains = as_table(tz.gains(state))
        if not all(np.isfinite(np.asarray(v)).all() for v in gains.values()):
            raise RuntimeError(f"marse-study: {name} seed {seed}: the tuned gains are not finite")
        costs = np.asarray(obj.evaluate(tz.result(state), val_key, n_val))
        hist = state["history"]
        best = state["best"]
        runs[seed] = {"gains": gains, "steps_s": steps_s, "history": [{k: r[k] for k in ("step", "loss", "accepted")} for r in hist],
                      "returned_step": None if best is None else best["step"], "tuner_validations": state.get("validations", []),
                      "rejected_steps": sum(not r["accepted"] for r in hist),
                      "validation": {"cost_mean": float(costs.mean()), "diverged": int(np.sum(costs >= DIVERGED_COST))}}
        say(f"  {name} seed {seed}: loss {hist[0]['loss']:.4g} -> {hist[-1]['loss']:.4g} in {steps_s:.0f} s, "
            f"validation cost {costs.mean():.4g} ({runs[seed]['validation']['diverged']} of {n_val} diverged)")
    init_costs = np.asarray(obj.evaluate(obj.theta0, val_key, n_val))
    runs["initial"] = {"gains": as_table(obj.gains(obj.theta0)),
                       "validation": {"cost_mean": float(init_costs.mean()), "diverged": int(np.sum(init_costs >= DIVERGED_COST))}}
    # the initial gains are a candidate too: a law whose tuning made it worse is compared at its start
    best = min(list(seeds) + ["initial"], key=lambda s: runs[s]["validation"]["cost_mean"])
    say(f"  {name}: initial validation cost {init_costs.mean():.4g}; best: " + (f"seed {best}" if best != "initial" else
        "the initial gains (no tuned seed beat them)"))
    jax.clear_caches()  # this controller's compiled programs are done with
    return {"runs": runs, "compile_s": compile_s, "best_seed": best}


def candidates(st: dict) -> list:
    """Each controller's evaluated gain sets: every tuning seed's and the initial gains ("initial")."""
    return list(st["tuning_seeds"]) + ["initial"]


def evaluate(study, tuned, sizes, say):
    """{set: {controller: {candidate: (row, per-draw metrics)}}} on the same ``sizes[set]`` draws per
    set: every tuning seed's gains; the initial gains on the nominal set, and on the stress sets
    where they are the law's selected gains."""
    st = study["study"]
    out = {}
    for set_name, cfg in eval_sets(study).items():
        n = sizes[set_name]
        out[set_name] = {}
        for name in st["controllers"]:
            t0 = time.perf_counter()
            runs = tuned[name]["runs"]
            sc = make_scenario(cfg, controller=get_controller(name))
            fn = E.make_batch(sc)
            per_seed = {}
            for seed in candidates(st):
                if seed == "initial" and set_name != "nominal" and tuned[name]["best_seed"] != "initial":
                    continue
                res, _, _ = MC.run(sc, make_gains(dtype=sc.dtype, n_joints=sc.n_joints, **runs[seed]["gains"]), n, st["seed"], st["chunk"], progress=False, fn=fn)
                per_seed[seed] = (row(res), res)
            out[set_name][name] = per_seed
            b = per_seed[tuned[name]["best_seed"]][0]
            say(f"  {set_name:22s} {name:9s} diverged {b['diverged']}/{n}"
                + (f", mean RMSE {b['rmse']['mean']:.4g} rad" if "rmse" in b else "") + f"  ({time.perf_counter() - t0:.0f} s)")
            jax.clear_caches()
    return out


