"""Gradient tuning against gradient-free search at equal wall-clock, on the objective every method
shares (tuning.objective.make_objective).

    python benchmarks/tuner_vs_baselines.py [--config configs/default.toml] [--seeds 0 1 ... 9]
        [--heldout 64] [--out results/tuning/vs_baselines.json] [--force]

Per training seed s (train.seed = s: other training draws, other search seeds, other held-out draws):
* gradient: marse-tune's Tuner (Adam on the loss's pathwise gradient) for train.steps steps; its
  wall time W (compile excluded, timed apart) is every other method's budget on this seed;
* cmaes: CMA-ES (the ``cmaes`` library) from the initial gains, sigma 0.3 in the log-gain space,
  population 16, every candidate of a generation on the same training draw (common random numbers),
  exact sign; its result is the distribution mean; runs until W is spent;
* random: elitist random search, a (1+16)-ES: 16 Gaussian steps (sigma 0.3, times 0.85 after a
  generation without improvement) around the incumbent, evaluated with it on the same draw;
* ``--draws-per-candidate k`` scores each gradient-free candidate on k draws (the same k for the
  whole generation) instead of one (its results named ``cmaes_8draws`` and the like); ``--methods
  cmaes random --into EARLIER.json`` takes the budgets from an earlier output's gradient wall times,
  seed by seed, and writes these methods' results into it;
* every method's parameters at a third, two thirds and all of its wall time are evaluated on the
  same held-out draws (``--heldout`` rollouts of the whole motion, exact sign, float64; this
  evaluation is not counted in the wall time).

A rollout that diverges on a held-out draw costs DIVERGED_COST (1e3) in the mean; the curve also
gives the median and the number diverged. Writes OUT (``{"seeds", "initial", "methods": {name:
{"heldout", "wall_s", "compile_s", "curve", "theta"}}, "summary"}``)
and OUT with .png (held-out cost against wall time, every method and seed).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores

use_all_cpu_cores()
cpu_codegen_flags()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from marse_jax.config import ConfigError, apply_overrides, find_config, load_toml, validate_tuning  # noqa: E402
from marse_jax.outputs import OutputError, check_file, write_file  # noqa: E402
from tuning.loss import DIVERGED_COST  # noqa: E402
from tuning.objective import make_objective  # noqa: E402
from tuning.tune import Tuner  # noqa: E402

POP = 16
SIGMA = 0.3
FRACTIONS = (1 / 3, 2 / 3, 1.0)


def run_gradient(cfg, obj):
    tuner = Tuner(cfg, obj)
    state = tuner.init_state()
    t0 = time.perf_counter()
    tuner.compile(state)
    compile_s = time.perf_counter() - t0
    snaps, wall = [], 0.0
    marks = [max(1, round(f * tuner.steps)) for f in FRACTIONS]
    while state["step"] < tuner.steps:
        t0 = time.perf_counter()
        state, _ = tuner.step(state)
        wall += time.perf_counter() - t0
        if state["step"] in marks:
            snaps.append((wall, np.asarray(state["theta"])))
    return snaps, wall, compile_s


def _compile_population(obj, key, draws):
    t0 = time.perf_counter()
    jax.block_until_ready(obj.population(jnp.stack([obj.theta0] * POP), key, draws))
    return time.perf_counter() - t0


def run_cmaes(cfg, obj, budget_s, seed, draws=1):
    from cmaes import CMA

    root = jax.random.PRNGKey(cfg["train"]["seed"])  # the gradient run's stream of training keys (folds 0, 1, ...)
    compile_s = _compile_population(obj, root, draws)
    opt = CMA(mean=np.asarray(obj.theta0, np.float64), sigma=SIGMA, population_size=POP, seed=seed)
    snaps, wall, g = [], 0.0, 0
    marks = list(FRACTIONS)
    while marks:
        t0 = time.perf_counter()
        X = np.stack([opt.ask() for _ in range(POP)])
        c = np.asarray(obj.population(jnp.asarray(X), jax.random.fold_in(root, g), draws)).mean(axis=1)
        opt.tell(list(zip(X, np.where(np.isfinite(c), c, 1e3))))
        wall += time.perf_counter() - t0
        g += 1
        while marks and wall >= marks[0] * budget_s:
            snaps.append((wall, np.array(opt.mean)))  # a copy: CMA updates its mean in place
            marks.pop(0)
    return snaps, wall, compile_s, g


def run_random(cfg, obj, budget_s, seed, draws=1):
    root = jax.random.PRNGKey(cfg["train"]["seed"])
    compile_s = _compile_population(obj, root, draws)
    rng = np.random.default_rng(seed)
    best = np.asarray(obj.theta0, np.float64)
    sigma, snaps, wall, g = SIGMA, [], 0.0, 0
    marks = list(FRACTIONS)
    while marks:
        t0 = time.perf_counter()
        X = np.concatenate([best[None], best[None] + sigma * rng.standard_normal((POP - 1, best.size))])
        c = np.asarray(obj.population(jnp.asarray(X), jax.random.fold_in(root, g), draws)).mean(axis=1)
        c = np.where(np.isfinite(c), c, 1e3)
        i = int(np.argmin(c))
        if i == 0:
            sigma *= 0.85
        best = X[i]
        wall += time.perf_counter() - t0
        g += 1
        while marks and wall >= marks[0] * budget_s:
            snaps.append((wall, best.copy()))
            marks.pop(0)
    return snaps, wall, compile_s, g


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--heldout", type=int, default=64, help="held-out rollouts per evaluation")
    ap.add_argument("--steps", type=int, help="override train.steps (the gradient run, hence every budget)")
    ap.add_argument("--set", nargs="+", default=[], metavar="SECTION.KEY=VALUE",
                    help="override config keys, for example train.learning_rate=0.1 train.seeds=16 (TOML values)")
    ap.add_argument("--methods", nargs="+", default=["gradient", "cmaes", "random"], choices=["gradient", "cmaes", "random"])
    ap.add_argument("--draws-per-candidate", type=int, default=1,
                    help="training draws each gradient-free candidate is scored on (common to a generation; default 1)")
    ap.add_argument("--into", metavar="JSON",
                    help="without the gradient method: each seed's budget from this earlier output's gradient wall times, "
                         "and these methods' results written into it (its other methods kept)")
    ap.add_argument("--out", default="results/tuning/vs_baselines.json")
    ap.add_argument("--force", action="store_true", help="replace OUT and its .png")
    args = ap.parse_args(argv)
    png = args.out[: -len(".json")] + ".png" if args.out.endswith(".json") else None
    try:
        if png is None:
            raise OutputError(f"--out {args.out!r}: the file must end in .json")
        if args.heldout < 1 or any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
            raise ConfigError("--heldout must be >= 1 and --seeds distinct whole numbers >= 0")
        if args.draws_per_candidate < 1:
            raise ConfigError("--draws-per-candidate must be >= 1")
        budgets, prev = {}, None
        if ("gradient" in args.methods) == bool(args.into):
            raise ConfigError("give the gradient method (a new output), or --into an earlier output without it")
        if args.into:
            try:
                prev = json.load(open(args.into))
                budgets = dict(zip(prev["seeds"], prev["methods"]["gradient"]["wall_s"]))
            except (OSError, ValueError, KeyError) as exc:
                raise ConfigError(f"--into {args.into!r}: not an output of this script ({exc})")
            if sorted(args.seeds) != sorted(prev["seeds"]) or args.heldout != prev["heldout_rollouts"] or args.config != prev["config"] \
                    or args.set != prev.get("settings", []):
                raise ConfigError(f"--into {args.into!r} holds seeds {prev['seeds']}, {prev['heldout_rollouts']} held-out rollouts, "
                                  f"{prev['config']} and settings {prev.get('settings', [])}; give the same --seeds, --heldout, --config and --set")
            args.out, args.force = args.into, True
            png = args.out[: -len(".json")] + ".png"
        for p, arg in ((args.out, "--out"), (png, "--out (its .png)")):
            check_file(p, arg, args.force)
        base_cfg = load_toml(args.config)
        if args.steps is not None:
            base_cfg.setdefault("train", {})["steps"] = args.steps
        base_cfg = apply_overrides(base_cfg, args.set)
        validate_tuning(base_cfg)
    except (ConfigError, OutputError) as exc:
        print(f"tuner_vs_baselines: {exc}", file=sys.stderr)
        raise SystemExit(2)

    key = lambda m: m if m == "gradient" or args.draws_per_candidate == 1 else f"{m}_{args.draws_per_candidate}draws"
    methods = {key(m): {"heldout": [], "wall_s": [], "compile_s": [], "curve": [], "draws_per_candidate": 1 if m == "gradient" else args.draws_per_candidate}
               for m in args.methods}
    initial = []
    for seed in args.seeds:
        cfg = validate_tuning({**base_cfg, "train": {**base_cfg.get("train", {}), "seed": seed,
                                                     "init": find_config(validate_tuning(base_cfg)["train"]["init"], beside=find_config(args.config))}})
        obj = make_objective(cfg)
        initial.append(float(np.mean(np.asarray(obj.evaluate(obj.theta0, obj.heldout_key, args.heldout)))))
        runs = {}
        if "gradient" in args.methods:
            runs["gradient"] = run_gradient(cfg, obj)
        budget = runs["gradient"][1] if "gradient" in runs else budgets[seed]
        if "cmaes" in args.methods:
            runs["cmaes"] = run_cmaes(cfg, obj, budget, seed, args.draws_per_candidate)
        if "random" in args.methods:
            runs["random"] = run_random(cfg, obj, budget, seed, args.draws_per_candidate)
        line = [f"seed {seed}: budget {budget:.0f} s, initial {initial[-1]:.4f}"]
        for name, (snaps, wall, compile_s, *rest) in runs.items():
            curve = []
            for w, th in snaps:
                costs = np.asarray(obj.evaluate(jnp.asarray(th), obj.heldout_key, args.heldout))
                curve.append({"wall_s": w, "heldout": float(np.mean(costs)), "heldout_median": float(np.median(costs)),
                              "diverged": int(np.sum(costs >= DIVERGED_COST))})
            r = methods[key(name)]
            r["heldout"].append(curve[-1]["heldout"])
            r["wall_s"].append(wall)
            r["compile_s"].append(compile_s)
            r["curve"].append(curve)
            r.setdefault("theta", []).append(np.asarray(snaps[-1][1]).tolist())
            if rest:
                r.setdefault("generations", []).append(rest[0])
            line.append(f"{key(name)} {curve[-1]['heldout']:.4f}" + (f" ({curve[-1]['diverged']} diverged)" if curve[-1]["diverged"] else ""))
        print(",  ".join(line), flush=True)
    if prev is not None:
        methods = {**prev["methods"], **methods}
    summary = {name: {"median": float(np.median(r["heldout"])), "mean": float(np.mean(r["heldout"])),
                      "worst": float(np.max(r["heldout"])), "seeds_with_a_diverged_draw": sum(c[-1]["diverged"] > 0 for c in r["curve"])}
               for name, r in methods.items()}
    summary["initial"] = {"median": float(np.median(initial))}
    for name, r in methods.items():  # the seeds on which a method's gains track every held-out draw, and its median there
        ok = [h for h, c in zip(r["heldout"], r["curve"]) if c[-1]["diverged"] == 0]
        summary[name]["median_where_none_diverged"] = float(np.median(ok)) if ok else None
    if "gradient" in methods and "cmaes" in methods:
        g, c = np.array(methods["gradient"]["heldout"]), np.array(methods["cmaes"]["heldout"])
        summary["gradient_lower_than_cmaes"] = int(np.sum(g < c))
        summary["median_reduction_vs_cmaes"] = float(1 - np.median(g) / np.median(c))
    doc = {"config": args.config, "settings": args.set, "seeds": args.seeds, "heldout_rollouts": args.heldout, "population": POP, "sigma": SIGMA,
           "initial": initial, "methods": methods, "summary": summary,
           "machine": {"cpus": os.cpu_count(), "devices": jax.device_count(), "backend": jax.default_backend()}}
    write_file(png, _plot(methods), mode="wb")
    write_file(args.out, json.dumps(doc, indent=1))
    print(json.dumps(summary, indent=1))


def _plot(methods):
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for (name, r), color in zip(methods.items(), ("C0", "C1", "C2", "C3", "C4", "C5")):
        for i, curve in enumerate(r["curve"]):
            ax.plot([0] + [p["wall_s"] for p in curve], [np.nan] + [p["heldout"] for p in curve], "o-", color=color,
                    alpha=0.5, ms=3, label=name if i == 0 else None)
    ax.set_xlabel("wall time, compile excluded [s]")
    ax.set_ylabel("held-out mean cost")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


if __name__ == "__main__":
    main()
