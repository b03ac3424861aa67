"""The default tuner against gradient-free search at the same total wall-clock, compile included, on the
objective every method shares (tuning.objective.make_objective).

    python benchmarks/tuner_vs_baselines.py --budget 60 [--config configs/default.toml] [--seeds 0 1 ... 9]
        [--methods gradient cmaes_d8_p16 ...] [--heldout 64] [--selection 64]
        [--out results/tuning/budget_60/vs_baselines.json] [--into EARLIER.json] [--force]

Every run -- one method on one training seed -- is a process of its own, started after the previous
one ended (nothing else of this script shares the cores), and gets ``--budget`` seconds counted from
the process's start (its imports included): the compile is in the budget, as a user waits for it.
Per training seed s (``train.seed = s``: other training draws, search seeds and held-out draws):

* ``gradient``: marse-tune's default tuner (``tuning.tuner.Tuner.run`` with ``train.time_budget_s``
  = the budget): it stops when its next step would pass the budget and returns the best of the start
  and its validated iterates;
* ``cmaes_d{D}_p{P}[_lr]``: CMA-ES (the ``cmaes`` library) from the initial gains, sigma 0.3 in the
  tuner's parameter space, population P (``pdef``: the library's default, 4 + 3 ln 49 = 15), every
  candidate of a generation scored on the same D training draws (common random numbers, exact sign,
  float64), ``_lr``: learning-rate adaptation on (``CMA(lr_adapt=True)``); it stops when its next
  generation would pass the budget. It gets the tuner's safeguard: the start, the mean every
  VALIDATE_EVERY generations and the last mean are scored on the tuner's validation draws (their
  cost in its budget), and the best is returned. Sigma is fixed at 0.3, not tuned.

Each run's parameters at a third, two thirds and the end of its wall time (what it would return if
stopped there) are scored, after the run and untimed, on the same ``--heldout`` held-out draws
(fold 10**6 of the seed's key, exact sign, float64, the whole motion) and its final ones also on
``--selection`` selection draws (fold 3 * 10**6 + 1: neither training nor the validation draws that
the methods return their best by; what ``best_gradient_free`` is chosen by). A diverged rollout costs DIVERGED_COST (1e3) in a mean.

Writes OUT (``{"seeds", "budget_s", "methods": {NAME: {"heldout", "selection", "diverged",
"wall_s", "compile_s", "curve", "theta", ...}}, "best_gradient_free", "summary"}``) and OUT with .png
(held-out cost against wall time). ``--into EARLIER.json`` adds these methods' runs to an earlier
output of the same budget, seeds and config.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time

T_START = time.perf_counter()  # a run's budget counts from here (--run mode: the process's first line)

FRACTIONS = (1 / 3, 2 / 3, 1.0)
SIGMA = 0.3
VALIDATE_EVERY = 3  # generations between CMA-ES's validations (~6 s at 8 draws x 16: the tuner's every 10 steps)
METHOD = re.compile(r"^(gradient|cmaes_d(\d+)_p(\d+|def)(_lr)?)$")


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, required=True, help="seconds of wall-clock per run, compile included")
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--methods", nargs="+", default=["gradient", "cmaes_d8_p16"],
                    help="gradient and/or cmaes_d{draws}_p{population|def}[_lr] (module docstring)")
    ap.add_argument("--heldout", type=int, default=64, help="held-out rollouts scoring each result")
    ap.add_argument("--selection", type=int, default=64, help="selection rollouts scoring each final result (best_gradient_free is chosen on them)")
    ap.add_argument("--set", nargs="+", default=[], metavar="SECTION.KEY=VALUE", help="override config keys (TOML values)")
    ap.add_argument("--out", help="default: results/tuning/budget_<budget>/vs_baselines.json")
    ap.add_argument("--into", metavar="JSON", help="add these methods' runs to an earlier output (same budget, seeds, config)")
    ap.add_argument("--force", action="store_true", help="replace OUT and its .png")
    ap.add_argument("--run", nargs=2, metavar=("METHOD", "SEED"), help=argparse.SUPPRESS)  # one run, in a process of its own
    ap.add_argument("--run-out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = args.into or os.path.join("results", "tuning", f"budget_{args.budget:g}", "vs_baselines.json")
    return args


def _config(args, seed):
    from marse_jax.config import apply_overrides, find_config, load_toml, validate_tuning

    base = apply_overrides(load_toml(args.config), args.set)
    init = find_config(validate_tuning(base)["train"]["init"], beside=find_config(args.config))
    return validate_tuning({**base, "train": {**base.get("train", {}), "seed": seed, "init": init, "time_budget_s": args.budget}})


# ---- one run (a process of its own) ------------------------------------------------------------------


def run_one(args):
    from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores

    use_all_cpu_cores()
    cpu_codegen_flags()
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from tuning.objective import make_objective

    method, seed = args.run[0], int(args.run[1])
    cfg = _config(args, seed)
    elapsed = lambda: time.perf_counter() - T_START
    obj = make_objective(cfg)
    snaps = []  # (wall, theta) at the fractions of the budget
    marks = [f * args.budget for f in FRACTIONS[:-1]]
    if method == "gradient":
        from tuning.tuner import Tuner

        tuner = Tuner(cfg, obj)
        state = tuner.init_state()
        tuner.compile(state)
        compile_s = elapsed()

        def on_step(st, rec):
            while marks and elapsed() >= marks[0]:
                snaps.append((elapsed(), np.asarray(tuner.result(st)).tolist()))
                marks.pop(0)

        state = tuner.run(state, t_start=T_START, on_step=on_step)
        theta = np.asarray(tuner.result(state))
        extra = {"steps": state["step"], "returned_step": state["best"]["step"] if state["best"] else None,
                 "validations": state.get("validations", [])}
    else:
        from cmaes import CMA

        m = METHOD.match(method)
        draws, pop, lr_adapt = int(m.group(2)), None if m.group(3) == "def" else int(m.group(3)), bool(m.group(4))
        import jax.numpy as jnp

        from marse_jax import streams

        es = CMA(mean=np.asarray(obj.theta0, np.float64), sigma=SIGMA, population_size=pop, lr_adapt=lr_adapt, seed=seed)
        P = es.population_size
        root = jax.random.PRNGKey(seed)  # the gradient's stream of training keys (folds 0, 1, ...): other folds per generation
        population = obj.population.lower(np.zeros((P, obj.theta0.size)), root, draws).compile()
        # the tuner's safeguard, given to CMA-ES too: the start and the mean every VALIDATE_EVERY generations
        # and at the end scored on the tuner's validation draws, the best returned (its cost in the budget)
        n_val, vkey = cfg["train"]["validation_draws"], streams.key("validation", seed)
        validate = jax.jit(lambda th: jnp.mean(obj.evaluate(th, vkey, n_val))).lower(np.zeros(obj.theta0.size)).compile()
        compile_s = elapsed()
        best = (float(validate(np.asarray(obj.theta0, np.float64))), 0, np.asarray(obj.theta0, np.float64))
        validations = [{"generation": 0, "cost": best[0]}]
        g, dt, dt_val = 0, 0.0, 0.0
        while elapsed() + dt + dt_val * (1 + ((g + 1) % VALIDATE_EVERY == 0)) <= args.budget:
            t0 = time.perf_counter()
            X = np.stack([es.ask() for _ in range(P)])
            c = np.asarray(population(X, jax.random.fold_in(root, g))).mean(axis=1)
            es.tell(list(zip(X, np.where(np.isfinite(c), c, 1e3))))
            g += 1
            dt = time.perf_counter() - t0
            if g % VALIDATE_EVERY == 0:
                t0 = time.perf_counter()
                v = float(validate(np.array(es.mean)))
                validations.append({"generation": g, "cost": v})
                if v < best[0]:
                    best = (v, g, np.array(es.mean))  # a copy: CMA updates its mean in place
                dt_val = time.perf_counter() - t0
            while marks and elapsed() >= marks[0]:
                snaps.append((elapsed(), best[2].tolist()))
                marks.pop(0)
        if validations[-1]["generation"] != g:
            v = float(validate(np.array(es.mean)))
            validations.append({"generation": g, "cost": v})
            if v < best[0]:
                best = (v, g, np.array(es.mean))
        theta = best[2]
        extra = {"generations": g, "population": P, "draws_per_candidate": draws, "lr_adapt": lr_adapt,
                 "returned_generation": best[1], "validations": validations}
    wall = elapsed()
    while marks:  # a run shorter than a third of its budget
        snaps.append((wall, theta.tolist()))
        marks.pop(0)
    snaps.append((wall, theta.tolist()))
    json.dump({"method": method, "seed": seed, "wall_s": wall, "compile_s": compile_s, "snapshots": snaps, **extra},
              open(args.run_out, "w"))


# ---- the comparison ---------------------------------------------------------------------------------


def score(args, runs):
    """Every run's snapshots on the held-out draws, its final theta on the selection draws."""
    from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores

    use_all_cpu_cores()
    cpu_codegen_flags()
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from marse_jax import streams
    from tuning.loss import DIVERGED_COST
    from tuning.objective import make_objective
    out, initial = {}, {}
    for seed in args.seeds:
        obj = make_objective(_config(args, seed))
        vkey = streams.key("selection", seed)
        c0 = np.asarray(obj.evaluate(obj.theta0, obj.heldout_key, args.heldout))
        initial[seed] = {"heldout": float(c0.mean()), "selection": float(np.mean(obj.evaluate(obj.theta0, vkey, args.selection)))}
        for method in args.methods:
            r = runs[method, seed]
            curve = []
            for w, th in r["snapshots"]:
                c = np.asarray(obj.evaluate(np.asarray(th), obj.heldout_key, args.heldout))
                curve.append({"wall_s": w, "heldout": float(c.mean()), "heldout_median": float(np.median(c)),
                              "diverged": int(np.sum(c >= DIVERGED_COST))})
            val = float(np.mean(obj.evaluate(np.asarray(r["snapshots"][-1][1]), vkey, args.selection)))
            out[method, seed] = {**{k: v for k, v in r.items() if k not in ("snapshots", "method", "seed")},
                                 "curve": curve, "selection": val, "theta": r["snapshots"][-1][1]}
            print(f"seed {seed} {method}: held-out {curve[-1]['heldout']:.4f} ({curve[-1]['diverged']} diverged), "
                  f"selection draws {val:.4f}, initial {initial[seed]['heldout']:.4f}, {r['wall_s']:.0f} s", flush=True)
    return out, initial


def summarise(doc):
    import numpy as np

    methods = doc["methods"]
    summary = {}
    for name, r in methods.items():
        h = np.array(r["heldout"])
        summary[name] = {"median": float(np.median(h)), "mean": float(np.mean(h)), "worst": float(np.max(h)),
                         "median_selection": float(np.median(r["selection"])),
                         "seeds_with_a_diverged_draw": int(sum(d > 0 for d in r["diverged"])),
                         "seeds_worse_than_initial": int(np.sum(h > np.array(doc["initial"]["heldout"])))}
    free = [m for m in methods if m != "gradient"]
    best = min(free, key=lambda m: summary[m]["median_selection"]) if free else None
    if best and "gradient" in methods:
        g, c = np.array(methods["gradient"]["heldout"]), np.array(methods[best]["heldout"])
        summary["gradient_vs_best_gradient_free"] = {"lower_on": int(np.sum(g < c)), "of": len(g),
                                                     "median_reduction": float(1 - np.median(g) / np.median(c))}
    return best, summary


def main(argv=None):
    args = _parse(argv)
    if args.run:
        return run_one(args)
    from marse_jax.config import ConfigError
    from marse_jax.outputs import OutputError, check_file, write_file

    png = args.out[: -len(".json")] + ".png" if args.out.endswith(".json") else None
    prev = None
    try:
        if png is None:
            raise OutputError(f"--out {args.out!r}: the file must end in .json")
        if not args.budget > 0:
            raise ConfigError(f"--budget {args.budget}: give the seconds of wall-clock per run, > 0")
        if args.heldout < 1 or args.selection < 1 or any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
            raise ConfigError("--heldout and --selection must be >= 1 and --seeds distinct whole numbers >= 0")
        bad = [m for m in args.methods if not METHOD.match(m)]
        if bad:
            raise ConfigError(f"--methods {bad[0]!r}: use gradient or cmaes_d<draws>_p<population or def>[_lr], e.g. cmaes_d8_p16_lr")
        if args.into:
            try:
                prev = json.load(open(args.into))
            except (OSError, ValueError) as exc:
                raise ConfigError(f"--into {args.into!r}: not an output of this script ({exc})") from None
            if (prev.get("seeds"), prev.get("budget_s"), prev.get("config"), prev.get("settings"), prev.get("heldout_rollouts"),
                    prev.get("selection_rollouts")) != (args.seeds, args.budget, args.config, args.set, args.heldout, args.selection):
                raise ConfigError(f"--into {args.into!r} holds seeds {prev.get('seeds')}, budget {prev.get('budget_s')} s, "
                                  f"{prev.get('config')}, settings {prev.get('settings')}: give the same --seeds, --budget, "
                                  "--config, --set, --heldout and --selection")
            args.out, args.force = args.into, True
            png = args.out[: -len(".json")] + ".png"
        for p, arg in ((args.out, "--out"), (png, "--out (its .png)")):
            check_file(p, arg, args.force)
        _config(args, 0)
    except (ConfigError, OutputError) as exc:
        print(f"tuner_vs_baselines: {exc}", file=sys.stderr)
        raise SystemExit(2)

    import tempfile

    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            for method in args.methods:
                path = os.path.join(tmp, f"{method}_{seed}.json")
                cmd = [sys.executable, os.path.abspath(__file__), "--run", method, str(seed), "--run-out", path,
                       "--budget", str(args.budget), "--config", args.config, "--seeds", *map(str, args.seeds)]
                if args.set:
                    cmd += ["--set", *args.set]
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                runs[method, seed] = json.load(open(path))
                print(f"seed {seed} {method}: ran {runs[method, seed]['wall_s']:.0f} s", flush=True)
    scored, initial = score(args, runs)
    methods = {}
    for method in args.methods:
        rs = [scored[method, s] for s in args.seeds]
        methods[method] = {"heldout": [r["curve"][-1]["heldout"] for r in rs], "diverged": [r["curve"][-1]["diverged"] for r in rs],
                           **{k: [r.get(k) for r in rs] for k in rs[0] if k not in ("curve",)}, "curve": [r["curve"] for r in rs]}
    doc = {"config": args.config, "settings": args.set, "seeds": args.seeds, "budget_s": args.budget,
           "heldout_rollouts": args.heldout, "selection_rollouts": args.selection, "sigma": SIGMA,
           "initial": {"heldout": [initial[s]["heldout"] for s in args.seeds], "selection": [initial[s]["selection"] for s in args.seeds]},
           "methods": {**(prev["methods"] if prev else {}), **methods},
           "machine": {"cpus": os.cpu_count()}}
    doc["best_gradient_free"], doc["summary"] = summarise(doc)
    write_file(png, _plot(doc), mode="wb")
    write_file(args.out, json.dumps(doc, indent=1))
    print(json.dumps({"best_gradient_free": doc["best_gradient_free"], "summary": doc["summary"]}, indent=1))


def _plot(doc):
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (name, r) in enumerate(doc["methods"].items()):
        for j, curve in enumerate(r["curve"]):
            ax.plot([p["wall_s"] for p in curve], [p["heldout"] for p in curve], "o-", color=f"C{i % 10}", alpha=0.5, ms=3,
                    label=name if j == 0 else None)
    ax.axhline(float(sorted(doc["initial"]["heldout"])[len(doc["initial"]["heldout"]) // 2]), color="k", lw=0.8, ls=":", label="initial (median)")
    ax.set_xlabel(f"wall time, compile included [s] (budget {doc['budget_s']:g} s)")
    ax.set_ylabel(f"held-out mean cost ({doc['heldout_rollouts']} draws)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


if __name__ == "__main__":
    main()
