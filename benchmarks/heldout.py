"""Held-out cost of gain files under a tuning config (the evaluation `marse-tune` writes into its report).

    python benchmarks/heldout.py --config configs/gpu.toml A.toml B.toml [--seeds N] [--json FILE]

Each gain file goes through the same compiled rollout: the config's scenario in sampled mode, float64,
exact sign, `eval_seeds` draws (or --seeds) from the key the tuner holds out (`make_evaluator`). Used to
compare tuning runs that differ in how their gradient was estimated (e.g. --window-sample) on one GPU.
"""
import argparse
import json
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--seeds", type=int, help="default: the config's train.eval_seeds")
    ap.add_argument("--mode", default="sampled", choices=["sampled", "continuous"])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("gains", nargs="+", help="gain files (schema of configs/paper.toml)")
    args = ap.parse_args(argv)
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    import jax

    jax.config.update("jax_enable_x64", True)
    import marse_jax as mj
    from marse_jax.config import load_gain_file
    from tuning.objective import make_objective
    from marse_jax.cli.tune import _parse, load_config
    from tuning.objective import make_evaluator

    ns = _parse(["--config", args.config])  # marse-tune's own defaults for everything else
    cfg, init = load_config(ns)
    if args.mode != cfg["scenario"]["mode"]:  # the same config evaluated in the other loop mode
        cfg = {**cfg, "scenario": {**cfg["scenario"], "mode": args.mode, "integrator": "rk4", "backend": "auto"}}
    n = args.seeds or cfg["train"]["eval_seeds"]
    t0 = time.perf_counter()
    evaluate = make_evaluator(make_objective(cfg, init=init), n)
    out = {"config": args.config, "mode": args.mode, "seeds": n, "results": {}}
    for i, path in enumerate(args.gains):
        _, table = load_gain_file(path)
        t = time.perf_counter()
        r = evaluate(mj.make_gains(**table))
        r["wall_s"] = time.perf_counter() - t  # the first one includes the compile
        out["results"][path] = r
        print(f"{path}: diverged {r['diverged']}/{r['n']}"
              + (f", mean cost {r['cost_mean']:.6g}, RMSE {[round(x, 6) for x in r['rmse']]}" if "cost_mean" in r else "")
              + f"  ({r['wall_s']:.1f} s{', includes compile' if i == 0 else ''})", flush=True)
    out["wall_s"] = time.perf_counter() - t0
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
