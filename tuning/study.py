"""`marse-study`: every controller tuned alike on one scenario, then compared on the same held-out draws.

    marse-study [--config configs/study.toml] [--out results/study] [--force] [--set KEY=VALUE ...] [--quiet]

For each controller of ``study.controllers`` (PID, computed-torque PD, classical SMC, FPID, NFSMC,
NCFPIDSMC):
1. **tune** with marse-tune's default tuner (Adam on the pathwise gradient, tanh boundary layer
   annealed, the best of the start and the validated iterates returned; tuning/tune.py) on the
   scenario and loss of ``study.tuning``, with its budget (train.steps x train.seeds rollouts of the
   whole motion), from the controller's initial gain file (``[init]``; a list: the one with the
   lowest cost on the validation draws), every gain the law reads (``Controller.uses``), once per
   ``study.tuning_seeds`` (other training draws; one compiled step per controller);
2. **select** the law's gains: of its tuned seeds and its initial gains, the lowest mean tuning cost
   (exact sign, float64) on ``study.validation_draws`` draws shared by every controller and
   disjoint from every training draw (the initial gains compete so that a law the tuner made worse
   is compared at its start);
3. **evaluate** every seed's gains (and the initial ones on the nominal set, and wherever selected)
   with marse-mc's rollouts on the same draws of each evaluation set: "nominal", ``test_draws``
   draws (``test_draws_gpu`` where a GPU is present) of the scenario's own ranges (``marse-mc
   --config OUT/scenario.toml --seed study.seed`` reproduces it), and each ``[stress.NAME]`` table
   (marse-mc settings over the scenario's, outside its ranges), ``stress_draws`` draws.

Outputs in OUT (built beside it and moved into place in one rename; checked before any work):
summary.json, gains/NAME.toml (the selected gains), scenario.toml (the evaluation scenario, for
``marse-mc --config``), tuning/NAME.toml (each controller's tuning config, for ``marse-tune
--config ... --seed S``), README.md (generated from summary.json: a table per evaluation set, the
paper's claims with verdicts; a difference smaller than the spread over tuning seeds is a tie), and
plots: rmse_per_joint.png, pareto.png, worst.png.

``--set`` overrides a key of the study config (``study.test_draws=100``, ``stress.rate_500hz.control_rate=250.0``)
or of its tuning config (``train.steps=10``), values in TOML syntax.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
import tomllib

import jax
import numpy as np

from marse_jax import evaluation as E
from marse_jax import montecarlo as MC
from marse_jax import streams
from marse_jax.config import ConfigError, apply_overrides, find_config, gain_file_text, load_gain_file, load_toml, toml_value, validate_tuning
from marse_jax.controllers import CONTROLLERS, GAIN_SPECS, get_controller, make_gains
from marse_jax.scenario import make_scenario
from marse_jax.outputs import OutputError, check_folder, staged_folder, write_file
from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores
from tuning.loss import DIVERGED_COST
from tuning.objective import as_table, make_objective
from tuning.tune import Tuner

TUNING_SECTIONS = ("scenario", "loss", "train")
STUDY_DEFAULTS = {"tuning": "default.toml", "controllers": list(CONTROLLERS), "tuning_seeds": [0, 1, 2], "validation_draws": 256,
                  "test_draws": 1000, "test_draws_gpu": 10000, "stress_draws": 500, "stress_draws_gpu": 5000, "seed": 100, "chunk": 64}
STRESS_KEYS = ("body_mass", "friction_scale", "disturbance_sigma", "model_error", "nominal_body_mass", "control_rate")  # scenario keys


# ---- configuration --------------------------------------------------------------------------------


def _fail(key, msg, fix):
    raise ConfigError(f"config key '{key}': {msg}; {fix}")


def _int(key, v, lo):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        _fail(key, f"{v!r}", f"give a whole number >= {lo}")
    return v


def _set(doc: dict, item: str) -> None:
    key, eq, value = item.partition("=")
    path = [p.strip() for p in key.split(".")]
    if not eq or len(path) < 2 or not all(path):
        raise ConfigError(f"setting {item!r}: expected SECTION.KEY=VALUE, for example study.test_draws=100")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        raise ConfigError(f"setting {item!r}: the value {value.strip()!r} is not a TOML value; quote strings") from None
    node = doc
    for p in path[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"setting {item!r}: {p!r} is not a table of the config")
    node[path[-1]] = parsed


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
    for s in settings:
        if s not in tuning_settings:
            _set(doc, s)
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
    if st["seed"] in seeds:
        # marse-mc's draw i is fold_in(PRNGKey(seed), i), as training step i's draws of train.seed = seed
        _fail("study.seed", f"{st['seed']} is one of study.tuning_seeds: its evaluation draws would repeat that tuning "
              "run's training plants", "choose a seed that is not a tuning seed")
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
            ctrl, table = load_gain_file(file)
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
        need, have = MC.chunk_memory(st["chunk"], sc["duration"], sc["control_rate"], sc["memory_s"], sc["dtype"])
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


# ---- tuning and evaluation ----------------------------------------------------------------------------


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


def scalar_metrics(res) -> dict:
    """Per-draw scalars of marse-mc's per-joint metrics (the draws that did not diverge): RMSE
    averaged over the joints, the largest peak torque, the RMS torque over joints and time, the
    chattering (total variation of u per second) summed over the joints."""
    ok = ~res["diverged"].astype(bool)
    return {"rmse": res["rmse"][ok].mean(1), "peak_torque": res["peak_torque"][ok].max(1),
            "rms_torque": np.sqrt((res["rms_torque"][ok] ** 2).mean(1)), "chattering": res["chattering"][ok].sum(1)}


def row(res) -> dict:
    """One (controller, seed, set) entry of summary.json from marse-mc's per-draw metrics."""
    div = res["diverged"].astype(bool)
    out = {"n": int(div.size), "diverged": int(div.sum())}
    if div.any():
        out["divergence"] = {"first_time_s": float(res["diverged_time"][div].min()),
                             "joint_counts": {str(int(j) + 1): int((res["diverged_joint"][div] == j).sum()) for j in np.unique(res["diverged_joint"][div])}}
    if div.all():
        return out
    m = scalar_metrics(res)
    r = m["rmse"]
    out["rmse"] = {"mean": float(r.mean()), "p50": float(np.percentile(r, 50)), "p95": float(np.percentile(r, 95)), "max": float(r.max()),
                   "sem": float(r.std(ddof=1) / np.sqrt(r.size)) if r.size > 1 else None}  # None: JSON null, never NaN
    out["rmse_per_joint"] = res["rmse"][~div].mean(0).tolist()
    for k in ("peak_torque", "rms_torque", "chattering"):
        out[k] = {"mean": float(m[k].mean()), "max": float(m[k].max())}
    return out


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
                res, _, _ = MC.run(sc, make_gains(dtype=sc.dtype, **runs[seed]["gains"]), n, st["seed"], st["chunk"], progress=False, fn=fn)
                per_seed[seed] = (row(res), res)
            out[set_name][name] = per_seed
            b = per_seed[tuned[name]["best_seed"]][0]
            say(f"  {set_name:22s} {name:9s} diverged {b['diverged']}/{n}"
                + (f", mean RMSE {b['rmse']['mean']:.4g} rad" if "rmse" in b else "") + f"  ({time.perf_counter() - t0:.0f} s)")
            jax.clear_caches()
    return out


# ---- comparisons ----------------------------------------------------------------------------------


def spread(entry: dict, set_name: str, metric: str = "rmse") -> float:
    """The range over tuning seeds of a controller's mean ``metric`` on a set (seeds whose draws all
    diverged left out)."""
    vals = [r[set_name][metric]["mean"] for r in entry["seeds"].values() if metric in r[set_name]]
    return float(max(vals) - min(vals)) if vals else float("nan")


def ratio(entry: dict, set_name: str) -> tuple:
    """(best seed's, spread over seeds of) mean RMSE on ``set_name`` / mean RMSE on the nominal set
    (inf where every draw of a set diverged; the spread over the seeds with a finite ratio)."""
    def one(r):
        return r[set_name]["rmse"]["mean"] / r["nominal"]["rmse"]["mean"] if "rmse" in r[set_name] and "rmse" in r["nominal"] else float("inf")

    vals = [v for v in (one(r) for r in entry["seeds"].values()) if np.isfinite(v)]
    return one(best_rows(entry)), float(max(vals) - min(vals)) if vals else float("nan")


def versus(a: float, sa: float, b: float, sb: float, da: int = 0, db: int = 0) -> str:
    """"lower", "higher" or "tie": a against b. A law with fewer diverged draws (da, db) is lower
    whatever its mean (a mean is over the draws that did not diverge); else a tie when the
    difference is within the larger spread over tuning seeds (a nan spread counts as 0)."""
    if da != db:
        return "lower" if da < db else "higher"
    if not (np.isfinite(a) and np.isfinite(b)):
        return "lower" if np.isfinite(a) else "higher" if np.isfinite(b) else "tie"
    tol = max([x for x in (sa, sb) if np.isfinite(x)], default=0.0)
    if abs(a - b) <= tol:
        return "tie"
    return "lower" if a < b else "higher"


def _diverged(entry, set_name):
    return best_rows(entry)[set_name]["diverged"]


def best_rows(entry: dict) -> dict:
    """{set: row} of a controller's selected gains (a tuning seed's, or the initial ones)."""
    b = str(entry["best_seed"])
    return entry["initial"] if b == "initial" else entry["seeds"][b]


def _value(entry, set_name, metric="rmse"):
    r = best_rows(entry)[set_name]
    return r[metric]["mean"] if metric in r else float("inf")


def _pair(C, set_name, a, b, metric="rmse"):
    va, vb = _value(C[a], set_name, metric), _value(C[b], set_name, metric)
    return versus(va, spread(C[a], set_name, metric), vb, spread(C[b], set_name, metric), _diverged(C[a], set_name), _diverged(C[b], set_name)), va, vb


def _verdict(outcomes, want):
    """supported: every outcome is ``want`` ("not higher": lower or tie); refuted: every outcome
    is the opposite ("higher"); else tie (all ties) or mixed."""
    if want == "not higher":
        return "refuted" if all(o == "higher" for o in outcomes) else "mixed" if "higher" in outcomes else "supported"
    opposite = {"lower": "higher", "higher": "lower"}[want]
    if all(o == want for o in outcomes):
        return "supported"
    if all(o == opposite for o in outcomes):
        return "refuted"
    if all(o == "tie" for o in outcomes):
        return "tie"
    return "mixed"


def claims(summary: dict) -> list:
    """The paper's claims, each checked on the study's numbers: {"claim", "source", "verdict", "evidence"}."""
    C = summary["controllers"]
    sets = list(summary["sets"])
    stress = [s for s in sets if s != "nominal"]
    out = []

    def fmt(v):
        return f"{v:.3g}" if np.isfinite(v) else "all diverged"

    def div(name, s):
        d = _diverged(C[name], s)
        return f" ({d} diverged)" if d else ""

    def pair_claim(claim, source, a, b, want, set_names, metric="rmse", unit="mean RMSE"):
        if a not in C or b not in C:
            return
        res = [_pair(C, s, a, b, metric) for s in set_names]
        ev = "; ".join(f"{s}: {a} {fmt(va)}{div(a, s)} vs {b} {fmt(vb)}{div(b, s)} ({o if o == 'tie' else a + ' ' + o})"
                       for s, (o, va, vb) in zip(set_names, res))
        out.append({"claim": claim, "source": source, "verdict": _verdict([r[0] for r in res], want), "evidence": f"{unit}: {ev}"})

    def robust_claim(claim, source, a, b):
        if a not in C or b not in C or not stress:
            return
        res, parts = [], []
        for s in stress:
            (ra, sa), (rb, sb) = ratio(C[a], s), ratio(C[b], s)
            o = versus(ra, sa, rb, sb, _diverged(C[a], s), _diverged(C[b], s))
            res.append(o)
            parts.append(f"{s}: {a} x{fmt(ra)}{div(a, s)} vs {b} x{fmt(rb)}{div(b, s)} ({o if o == 'tie' else a + ' ' + o})")
        out.append({"claim": claim, "source": source, "verdict": _verdict(res, "lower"),
                    "evidence": "mean RMSE on the stress set / on the nominal set (a law with fewer diverged draws counts as lower): " + "; ".join(parts)})

    pair_claim("NCFPIDSMC tracks better than NFSMC", "Fig 3, abstract", "NCFPIDSMC", "NFSMC", "lower", sets)
    pair_claim("NCFPIDSMC keeps the high tracking of FPID (not worse)", "abstract", "NCFPIDSMC", "FPID", "not higher", sets)
    robust_claim("NCFPIDSMC is robust where FPID is not (smaller growth of the error outside the tuning ranges)", "abstract", "NCFPIDSMC", "FPID")
    robust_claim("NFSMC is robust against disturbances and model uncertainty (more than FPID)", "abstract", "NFSMC", "FPID")
    pair_claim("Adding FPID to NFSMC reduces chattering", "Robustness testing", "NCFPIDSMC", "NFSMC", "lower", sets, "chattering",
               "chattering (N m/s, summed over joints)")
    pair_claim("FPID tracks better than the conventional PID", "Novel compound fractional PID sliding mode control", "FPID", "PID", "lower", sets)
    robust_claim("Fractional SMC is more robust than conventional SMC", "Introduction", "NFSMC", "SMC")
    if "NCFPIDSMC" in C and len(C) > 1:
        for s in sets:
            others = [n for n in C if n != "NCFPIDSMC"]
            res = [_pair(C, s, "NCFPIDSMC", n)[0] for n in others]
            order = sorted(C, key=lambda n: (_diverged(C[n], s), _value(C[n], s)))  # fewer diverged draws first
            verdict = "supported" if all(r == "lower" for r in res) else "tie" if all(r in ("lower", "tie") for r in res) else "refuted"
            ev = ", ".join(f"{n} {fmt(_value(C[n], s))}{div(n, s)}" for n in order)
            out.append({"claim": f"Once every law is tuned alike, NCFPIDSMC tracks best ({s})", "source": "the study's question",
                        "verdict": verdict, "evidence": f"mean RMSE, best first: {ev}; best: {order[0]}"})
    return out


# ---- outputs -----------------------------------------------------------------------------------------


def build_summary(study, tuned, results, sizes, timing) -> dict:
    st = study["study"]
    sets = eval_sets(study)
    controllers = {}
    for name in st["controllers"]:
        t = tuned[name]
        best = t["best_seed"]
        rows = {str(c): {set_name: results[set_name][name][c][0] for set_name in sets if c in results[set_name][name]} for c in candidates(st)}
        top = rows[str(best)]
        steps = [t["runs"][s]["steps_s"] for s in st["tuning_seeds"]]
        controllers[name] = {
            **top["nominal"], "stress": {k: v for k, v in top.items() if k != "nominal"},
            "best_seed": best, "init": study["init"][name], "start_validation": t.get("start_validation", {}),
            "returned_step": {str(s): t["runs"][s].get("returned_step") for s in st["tuning_seeds"]},
            "tuned_gains": list(CONTROLLERS[name].uses),
            "tuning_wall_s": float(t["compile_s"] + np.mean(steps)), "tuning_compile_s": t["compile_s"], "tuning_steps_s": steps,
            "validation": {str(c): t["runs"][c]["validation"] for c in candidates(st)},
            "rejected_steps": {str(s): t["runs"][s]["rejected_steps"] for s in st["tuning_seeds"]},
            "gains": {str(c): t["runs"][c]["gains"] for c in candidates(st)},
            "loss_history": {str(s): [r["loss"] for r in t["runs"][s]["history"]] for s in st["tuning_seeds"]},
            "seeds": {k: v for k, v in rows.items() if k != "initial"}, "initial": rows["initial"],
        }
    any_cfg = study["configs"][st["controllers"][0]]
    summary = {
        "controllers": controllers,
        "sets": {k: {kk: v["scenario"][kk] for kk in STRESS_KEYS} for k, v in sets.items()},
        "setup": {"study": st, "config": study["path"], "out": study["out"], "tuning_config": study["tuning_path"], "scenario": any_cfg["scenario"], "loss": any_cfg["loss"],
                  "budget": {"steps": any_cfg["train"]["steps"], "rollouts_per_step": any_cfg["train"]["seeds"],
                             "duration_s": any_cfg["scenario"]["duration"]},
                  "train": {k: v for k, v in any_cfg["train"].items() if k not in ("init", "tune", "seed")},
                  "draws": sizes, "test_draws": sizes["nominal"], "device": f"{jax.device_count()} x {jax.devices()[0].device_kind}", "jax": jax.__version__},
        "timing": timing,
    }
    summary["claims"] = claims(summary)
    return summary


def _g(v):
    return f"{v:.3g}" if np.isfinite(v) else "-"


def readme(summary: dict) -> str:
    st, su = summary["setup"]["study"], summary["setup"]
    C = summary["controllers"]
    b = su["budget"]
    n = su["test_draws"]
    lines = [
        "# Every controller tuned alike, then compared",
        "",
        "Generated by `marse-study` (`make study`) from `summary.json` beside this file; every number below is read from it.",
        "",
        f"**Task.** The scenario of `{os.path.basename(su['tuning_config'])}` (`scenario.toml` here): the {b['duration_s']:g} s "
        f"hand-to-mouth motion, {su['scenario']['mode']} mode at {su['scenario']['control_rate']:g} Hz, person {su['scenario']['body_mass'][0]:g}-"
        f"{su['scenario']['body_mass'][1]:g} kg, friction x{su['scenario']['friction_scale'][0]:g}-{su['scenario']['friction_scale'][1]:g}, "
        f"disturbance sigma {su['scenario']['disturbance_sigma']:g} N m, the controller's model a {su['scenario']['nominal_body_mass']:g} kg person.",
        "",
        f"**Tuning, the same for every law.** marse-tune's optimiser on the same loss, {b['steps']} Adam steps x {b['rollouts_per_step']} rollouts "
        f"of the whole motion, every gain the law reads, per joint, from the law's initial gain file (`configs/tune_init_*.toml`: "
        f"the best stable point of a small grid, `benchmarks/initial_gains.py`); {len(st['tuning_seeds'])} tuning seeds "
        f"({', '.join(map(str, st['tuning_seeds']))}). Each law's gains in the tables: of its tuned seeds and its initial gains, those with "
        f"the lowest mean tuning cost on {st['validation_draws']} validation draws, disjoint from the training and test draws "
        "(the initial gains are a candidate so that a law the tuner made worse is compared at its start; marked *initial*).",
        "",
        f"**Evaluation.** Every seed's gains on the same draws of each set ({n} of the scenario's"
        + (f", {max(v for k, v in su['draws'].items() if k != 'nominal')} of each stress set" if len(su["draws"]) > 1 else "")
        + f"; marse-mc's rollouts, exact sign, seed {st['seed']}); the initial gains on the scenario's draws (and where selected). "
        "The tables give the selected gains; *spread* is the range of the mean RMSE over the tuning seeds, and a difference "
        "smaller than the larger spread of two laws is called a tie. RMSE: per draw, the mean over the 7 joints; peak torque: "
        "the largest over joints; RMS torque: over joints and time; chattering: total variation of u per second, summed over joints.",
        "",
        f"Run time: {summary['timing']['total_s'] / 60:.0f} min on {su['device']} (tuning {summary['timing']['tuning_s'] / 60:.0f} min, "
        f"evaluation {summary['timing']['evaluation_s'] / 60:.0f} min).",
        "",
    ]
    for set_name, ranges in summary["sets"].items():
        title = "nominal: the scenario's own ranges" if set_name == "nominal" else (
            f"{set_name}: " + ", ".join(f"{k} {v}" for k, v in ranges.items() if v != summary["sets"]["nominal"][k]))
        nom = set_name == "nominal"
        lines += [f"## {title}", "",
                  "| controller | diverged / n | mean RMSE [rad] | p50 | p95 | max | spread over seeds | peak torque [N m] | RMS torque [N m] | chattering [N m/s] |"
                  + (" tuning time [s] |" if nom else ""), "| --- " * (10 + nom) + "|"]
        order = sorted(C, key=lambda k: _value(C[k], set_name))
        for name in order:
            r = C[name] if set_name == "nominal" else C[name]["stress"][set_name]
            div = f"{r['diverged']} / {r['n']}" + (f" (first at {r['divergence']['first_time_s']:.2f} s, joints {', '.join(r['divergence']['joint_counts'])})"
                                                  if r["diverged"] else "")
            t = f" {C[name]['tuning_wall_s']:.0f} |" if nom else ""
            if "rmse" not in r:
                lines.append(f"| {name} | {div} | all diverged | | | | | | | |" + t)
                continue
            q = r["rmse"]
            label = name + (" (initial)" if str(C[name]["best_seed"]) == "initial" else "")
            lines.append(f"| {label} | {div} | {_g(q['mean'])} | {_g(q['p50'])} | {_g(q['p95'])} | {_g(q['max'])} | {_g(spread(C[name], set_name))} | "
                         f"{_g(r['peak_torque']['max'])} | {_g(r['rms_torque']['mean'])} | {_g(r['chattering']['mean'])} |" + t)
        lines.append("")
    lines += ["## The paper's claims", "", "| claim | source | verdict | evidence |", "| --- | --- | --- | --- |"]
    for c in summary["claims"]:
        lines.append(f"| {c['claim']} | {c['source']} | **{c['verdict']}** | {c['evidence']} |")
    reseed = next(x for x in itertools.count(st["seed"] + 1) if x not in st["tuning_seeds"])
    nominal = summary["sets"]["nominal"]
    flag = lambda k: "--" + k.replace("_", "-")  # marse-mc's flag of a scenario key
    level = lambda k, v: [v, v] if k == "disturbance_sigma" and not isinstance(v, list) else v  # (a range flag: two numbers)
    flags = {name: " ".join(f"{flag(k)} {' '.join(f'{x:g}' for x in level(k, v)) if isinstance(level(k, v), list) else f'{v:g}'}"
                            for k, v in r.items() if v != nominal[k]) for name, r in summary["sets"].items() if name != "nominal"}
    lines += ["", "## Tuning", "", "Mean tuning cost on the validation draws (the tuner's loss: tracking, effort, chattering, workspace; "
              "exact sign); *rejected steps*: steps the tuner refused (a non-finite gradient or a diverged training rollout).", "",
              "| controller | initial gains | tuned, per seed | selected | rejected steps |",
              "| --- | --- | --- | --- | --- |"]
    for name, e in C.items():
        v = e["validation"]
        per = ", ".join(f"{s}: {_g(v[str(s)]['cost_mean'])}" + (f" ({v[str(s)]['diverged']} diverged)" if v[str(s)]["diverged"] else "")
                        for s in st["tuning_seeds"])
        lines.append(f"| {name} | {_g(v['initial']['cost_mean'])} | {per} | {e['best_seed']} | "
                     f"{', '.join(str(e['rejected_steps'][str(s)]) for s in st['tuning_seeds'])} |")
    lines += ["", "## Plots", "", "- `rmse_per_joint.png`: per-joint RMSE over the nominal draws, the laws side by side (whiskers 5-95 %).",
              "- `pareto.png`: mean RMSE against RMS torque and against chattering on the nominal draws (filled: the selected gains; open: other seeds; x: initial gains).",
              "- `worst.png`: each law's worst nominal draw (a diverged one, else the highest RMSE), its worst joint.", "",
              "## Reproduce", "", "```", f"marse-study --config {su['config']} --out {su['out']}   # the whole study",
              f"marse-mc --config {su['out']}/scenario.toml --gains {su['out']}/gains/{list(C)[-1]}.toml --seeds {n} --seed {reseed}",
              "```", "",
              f"The second command evaluates one law's gains on {n} other draws of the nominal set (the study's are marse-mc's seed "
              f"{st['seed']}; seed {reseed} is neither that nor a tuning seed); its mean RMSE should agree with the row's within about "
              "3 standard errors of the difference (`sem` in summary.json)."
              + (" A stress row: add that set's marse-mc flags (" + "; ".join(f"{k}: `{v}`" for k, v in flags.items()) + ")." if flags else "")]
    return "\n".join(lines) + "\n"


def plots(out_dir, study, tuned, results, summary):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = study["study"]["controllers"]
    colors = {n: plt.cm.tab10(i) for i, n in enumerate(names)}
    best = {n: tuned[n]["best_seed"] for n in names}
    nominal = results["nominal"]
    # per-joint RMSE distributions side by side
    fig, ax = plt.subplots(figsize=(10, 4))
    w = 0.8 / len(names)
    for i, n in enumerate(names):
        res = nominal[n][best[n]][1]
        ok = ~res["diverged"].astype(bool)
        if not ok.any():
            continue
        pos = np.arange(7) + (i - (len(names) - 1) / 2) * w
        bp = ax.boxplot([res["rmse"][ok][:, j] for j in range(7)], positions=pos, widths=w * 0.9, whis=(5, 95), showfliers=False,
                        patch_artist=True)
        for patch in bp["boxes"]:
            patch.set_facecolor(colors[n])
        ax.plot([], [], "s", color=colors[n], label=n)
    ax.set_yscale("log")
    ax.set_xticks(range(7), [f"J{j + 1}" for j in range(7)])
    ax.set_ylabel("RMSE [rad]")
    ax.set_title(f"Per-joint RMSE, nominal set ({summary['setup']['test_draws']} draws, best seeds; whiskers 5-95 %)", fontsize=9)
    ax.legend(fontsize=7, ncol=len(names))
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "rmse_per_joint.png"), dpi=90)
    plt.close(fig)
    # Pareto view: tracking against effort and chattering
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, metric, label in ((axes[0], "rms_torque", "RMS torque [N m]"), (axes[1], "chattering", "chattering [N m/s]")):
        for n in names:
            for s, (r, _) in nominal[n].items():
                if "rmse" not in r:
                    continue
                ax.plot(r[metric]["mean"], r["rmse"]["mean"], "x" if s == "initial" else "o", color=colors[n],
                        mfc=colors[n] if s == best[n] else "none", label=n if s == best[n] else None)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("mean RMSE [rad]")
    axes[0].legend(fontsize=7)
    fig.suptitle("Tracking error against effort and chattering, nominal set (filled: selected gains; open: other seeds; x: initial gains)", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "pareto.png"), dpi=90)
    plt.close(fig)
    # each law's worst draw, re-run for its trajectory
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 2.0 * len(names)), squeeze=False)
    for i, n in enumerate(names):
        res = nominal[n][best[n]][1]
        score = np.where(res["diverged"].astype(bool), np.inf, res["rmse"].mean(1))
        worst = int(np.argmax(score))
        sc = make_scenario(eval_sets(study)["nominal"], controller=get_controller(n))
        d, tr = MC.trajectories(sc, make_gains(dtype=sc.dtype, **tuned[n]["runs"][best[n]]["gains"]), study["study"]["seed"], [worst])
        e = np.asarray(tr.e[0])
        j = int(np.argmax(np.sqrt((e ** 2).mean(0))))
        t = np.asarray(tr.t[0])
        axes[i, 0].plot(t, np.asarray(tr.q_des[0][:, j]), "k--", lw=1, label="reference")
        axes[i, 0].plot(t, np.asarray(tr.q[0][:, j]), color=colors[n], lw=1, label="joint")
        axes[i, 1].plot(t, np.asarray(tr.u[0][:, j]), color=colors[n], lw=0.6)
        if bool(tr.diverged[0]):
            for ax in axes[i]:
                ax.axvline(float(tr.diverged_time[0]), color="r", lw=0.8)
        axes[i, 0].set_ylabel(f"{n}\nJ{j + 1} [rad]", fontsize=8)
        axes[i, 1].set_ylabel(f"u{j + 1} [N m]", fontsize=8)
        axes[i, 0].set_title(f"{n}: draw {worst}, body {float(d.body_mass[0]):.0f} kg, friction x{float(d.friction_scale[0]):.2f}"
                             + (", diverged" if bool(tr.diverged[0]) else f", mean RMSE {score[worst]:.3g} rad"), fontsize=8)
        axes[i, 0].legend(fontsize=6, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "worst.png"), dpi=80)
    plt.close(fig)


def scenario_text(cfg: dict, source: str) -> str:
    lines = [f"# The scenario every controller of the study was tuned and evaluated on (from {os.path.basename(source)}).",
             "# No controller is named: marse-mc takes the gain file's.",
             "#   marse-mc --config results/study/scenario.toml --gains results/study/gains/NAME.toml", "", "[scenario]"]
    lines += [f"{k} = {toml_value(v)}" for k, v in cfg["scenario"].items() if k != "controller"]
    lines += ["", "[loss]"] + [f"{k} = {toml_value(v)}" for k, v in cfg["loss"].items()]
    return "\n".join(lines) + "\n"


def tuning_text(cfg: dict, name: str) -> str:
    lines = [f"# {name}'s tuning config in the study: marse-tune --config results/study/tuning/{name}.toml --seed S", ""]
    for sec in TUNING_SECTIONS:
        lines += [f"[{sec}]"] + [f"{k} = {toml_value(v)}" for k, v in cfg[sec].items()] + [""]
    return "\n".join(lines)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/study.toml", help="study config (TOML)")
    ap.add_argument("--out", default="results/study", help="output folder")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists and is not empty")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="override a key of the study or its tuning config")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--report", metavar="DIR", help="only rewrite DIR/README.md and the claims of DIR/summary.json from its summary (no run)")
    return ap.parse_args(argv)


def rewrite_report(folder: str) -> None:
    """README.md and the claims of a study's summary.json made anew from that summary."""
    path = os.path.join(folder, "summary.json")
    try:
        summary = json.load(open(path))
        summary["claims"] = claims(summary)
        text = readme(summary)
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"--report {folder!r}: not an output of marse-study ({type(exc).__name__}: {exc})") from None
    write_file(path, json.dumps(summary, indent=1))
    write_file(os.path.join(folder, "README.md"), text)


def main(argv=None):
    args = _parse(argv)
    try:
        if args.report:
            rewrite_report(args.report)
            return
        study = load_study(args.config, args.set)
        check_folder(args.out, "--out", args.force)
        study["out"] = args.out
    except (ConfigError, OutputError) as exc:
        print(f"marse-study: {exc}", file=sys.stderr)
        raise SystemExit(2)
    say = (lambda *a: None) if args.quiet else (lambda m: print(m, flush=True))
    use_all_cpu_cores()
    cpu_codegen_flags()
    jax.config.update("jax_enable_x64", True)
    st = study["study"]
    gpu = jax.default_backend() == "gpu"
    sizes = {s: st["test_draws_gpu" if gpu else "test_draws"] if s == "nominal" else st["stress_draws_gpu" if gpu else "stress_draws"]
             for s in eval_sets(study)}
    t_start = time.perf_counter()
    say(f"marse-study: {len(st['controllers'])} controllers x {len(st['tuning_seeds'])} tuning seeds, then {sizes['nominal']} draws of "
        f"the scenario and {st['stress_draws_gpu' if gpu else 'stress_draws']} of each of {len(study['stress'])} stress sets "
        f"({jax.device_count()} x {jax.devices()[0].device_kind})")
    val_key = streams.key("study validation", st["seed"])
    tuned = {}
    for name in st["controllers"]:
        start_costs = choose_start(study, name, st["validation_draws"], val_key, say)
        tuned[name] = tune_controller(name, study["configs"][name], study["tables"][name], st["tuning_seeds"], st["validation_draws"], val_key, say)
        tuned[name]["start_validation"] = start_costs
    t_tuned = time.perf_counter()
    say("marse-study: evaluation")
    results = evaluate(study, tuned, sizes, say)
    t_eval = time.perf_counter()
    timing = {"tuning_s": t_tuned - t_start, "evaluation_s": t_eval - t_tuned}
    summary = build_summary(study, tuned, results, sizes, timing)
    with staged_folder(args.out) as tmp:
        os.makedirs(os.path.join(tmp, "gains"))
        os.makedirs(os.path.join(tmp, "tuning"))
        for name in st["controllers"]:
            best = tuned[name]["best_seed"]
            write_file(os.path.join(tmp, "gains", f"{name}.toml"), gain_file_text(
                name, tuned[name]["runs"][best]["gains"], meta={"tuning_seed": best, "study": args.config},
                comment=(f"{name}'s best tuned gains of marse-study (seed {best} of {st['tuning_seeds']})" if best != "initial" else
                         f"{name}'s initial gains ({study['init'][name]}): no tuning seed of marse-study beat them on the validation draws")
                + "; see README.md beside gains/"))
            write_file(os.path.join(tmp, "tuning", f"{name}.toml"), tuning_text(study["configs"][name], name))
        write_file(os.path.join(tmp, "scenario.toml"), scenario_text(study["configs"][st["controllers"][0]], study["tuning_path"]))
        plots(tmp, study, tuned, results, summary)
        summary["timing"]["total_s"] = time.perf_counter() - t_start
        write_file(os.path.join(tmp, "summary.json"), json.dumps(summary, indent=1))
        write_file(os.path.join(tmp, "README.md"), readme(summary))
    say(f"marse-study: wrote {args.out} ({summary['timing']['total_s'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
