"""The comparison of tuner_vs_baselines.py on other draws: every method's final gains of an output
re-evaluated on fresh held-out draws, so that a ranking is not an accident of the 64 it used.

    python benchmarks/heldout_recheck.py results/tuning/budget_60/vs_baselines.json [--draws 256]
        [--json results/tuning/budget_60/vs_baselines.recheck.json] [--force]

For each seed of OUT and each method in it: the final theta, evaluated (exact sign, float64, the
whole motion) on ``--draws`` rollouts from the "recheck" stream of marse_jax.streams -- disjoint from
the training keys (folds 0 .. steps - 1), the gradient-free searches' keys (the same folds) and the
first held-out draws (fold 10**6); the initial gains too, on the same draws. Prints per seed the methods' costs and, per pair of methods, on
how many seeds the first is lower and the ratio of their medians; writes them to ``--json``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys

from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores

use_all_cpu_cores()
cpu_codegen_flags()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from marse_jax import streams  # noqa: E402
from marse_jax.config import ConfigError, apply_overrides, find_config, load_toml, validate_tuning  # noqa: E402
from marse_jax.outputs import OutputError, check_file, write_file  # noqa: E402
from tuning.loss import DIVERGED_COST  # noqa: E402
from tuning.objective import make_objective  # noqa: E402



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("output", help="an output of benchmarks/tuner_vs_baselines.py")
    ap.add_argument("--draws", type=int, default=256)
    ap.add_argument("--json", help="default: OUTPUT with .recheck.json")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    out = args.json or args.output[: -len(".json")] + ".recheck.json"
    try:
        if args.draws < 1:
            raise ConfigError("--draws must be >= 1")
        try:
            doc = json.load(open(args.output))
            methods = {m: r["theta"] for m, r in doc["methods"].items()}
        except (OSError, ValueError, KeyError) as exc:
            raise ConfigError(f"{args.output!r}: not an output of tuner_vs_baselines.py ({exc})") from None
        check_file(out, "--json", args.force, suffix=".json")
        base = apply_overrides(load_toml(doc["config"]), doc.get("settings", []))
        init = find_config(validate_tuning(base)["train"]["init"], beside=find_config(doc["config"]))
    except (ConfigError, OutputError) as exc:
        print(f"heldout_recheck: {exc}", file=sys.stderr)
        raise SystemExit(2)
    costs = {m: [] for m in [*methods, "initial"]}
    for i, seed in enumerate(doc["seeds"]):
        cfg = validate_tuning({**base, "train": {**base.get("train", {}), "seed": seed, "init": init}})
        obj = make_objective(cfg)
        key = streams.key("recheck", seed)
        line = [f"seed {seed}"]
        for m in costs:
            theta = obj.theta0 if m == "initial" else np.asarray(methods[m][i])
            c = np.asarray(obj.evaluate(theta, key, args.draws))
            costs[m].append({"mean": float(c.mean()), "diverged": int(np.sum(c >= DIVERGED_COST))})
            line.append(f"{m} {c.mean():.4f}" + (f" ({costs[m][-1]['diverged']} diverged)" if costs[m][-1]["diverged"] else ""))
        print(",  ".join(line), flush=True)
    pairs = {}
    for a, b in itertools.permutations(costs, 2):
        ca, cb = (np.array([x["mean"] for x in costs[m]]) for m in (a, b))
        pairs[f"{a}|{b}"] = {"first_lower_on": int(np.sum(ca < cb)), "median_ratio": float(np.median(ca) / np.median(cb))}
    start = np.array([x["mean"] for x in costs["initial"]])
    summary = {m: {"median": float(np.median([x["mean"] for x in v])), "seeds_with_a_diverged_draw": sum(x["diverged"] > 0 for x in v),
                   "seeds_worse_than_initial": int(np.sum(np.array([x["mean"] for x in v]) > start))}
               for m, v in costs.items()}
    print(json.dumps({"summary": summary, "pairs": pairs}, indent=1))
    write_file(out, json.dumps({"output": args.output, "draws": args.draws, "fold": streams.FOLDS["recheck"], "seeds": doc["seeds"],
                                "costs": costs, "summary": summary, "pairs": pairs}, indent=1))


if __name__ == "__main__":
    main()
