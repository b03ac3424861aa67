"""Gradient tuning against the CMA-ES baseline over several training seeds: one `marse-tune --seed S`
run per seed, each with its CMA-ES baseline at the same rollout budget
and its held-out evaluation. Paired: within a seed both methods start from the same gains and are
scored on the same held-out draws (the held-out key derives from train.seed too), so the per-seed
difference is the comparison, and its spread over seeds says whether one run decides it.

    python benchmarks/baseline_seeds.py [--config configs/default.toml] [--seeds 0 1 2 3 4] [--json FILE]

Each run is a subprocess (`python -m tuning.tune --config CONFIG --seed S --out TMP`); nothing is written
under configs/. Prints per seed and in summary the held-out mean cost of the tuned, CMA-ES and
initial gains in both loop modes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from marse_jax.config import atomic_write  # noqa: E402

NAMES = ("tuned", "cma-es", "initial")
MODES = ("sampled", "continuous")


def summarize(rows):
    """Per loop mode: each method's mean, sd, median and worst held-out cost over the seeds, and the
    paired difference tuned - cma-es (mean, sd, in how many seeds tuned is lower). Printed; returned."""
    import numpy as np

    summary = {}
    for m in MODES:
        c = {n: np.array([r["cost"][n][m] for r in rows], dtype=float) for n in NAMES}
        d = c["tuned"] - c["cma-es"]
        sd = lambda x: float(x.std(ddof=1)) if len(x) > 1 else 0.0
        summary[m] = {**{f"{n}_{k}": float(f(c[n])) for n in NAMES
                         for k, f in (("mean", np.mean), ("median", np.median), ("worst", np.max))},
                      **{f"{n}_std": sd(c[n]) for n in NAMES},
                      "tuned_minus_cma_mean": float(d.mean()), "tuned_minus_cma_std": sd(d),
                      "tuned_better_in": int((d < 0).sum()), "n": len(rows)}
        sm = summary[m]
        print(f"{m:10s}: " + "; ".join(f"{n} mean {sm[n + '_mean']:.4g} sd {sm[n + '_std']:.2g} median "
                                       f"{sm[n + '_median']:.4g} worst {sm[n + '_worst']:.4g}" for n in NAMES)
              + f"; tuned - cma-es {sm['tuned_minus_cma_mean']:+.3g} (sd {sm['tuned_minus_cma_std']:.2g}), "
              f"tuned lower in {sm['tuned_better_in']} of {len(rows)}")
    return summary


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--json", help="write the per-seed results and the summary here")
    ap.add_argument("--summarize", metavar="FILE", help="print the summary of a saved --json file (no runs)")
    args = ap.parse_args(argv)
    if args.summarize:
        summarize(json.load(open(args.summarize))["seeds"])
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in args.seeds:
            out = os.path.join(tmp, f"gains{s}.toml")
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "tuning.tune", "--config", os.path.abspath(args.config), "--seed", str(s), "--out", out], cwd=ROOT,
                               capture_output=True, text=True)
            if r.returncode != 0:
                print(r.stdout[-2000:], r.stderr[-4000:], file=sys.stderr)
                raise SystemExit(f"baseline_seeds: marse-tune failed for seed {s} (rc {r.returncode})")
            rep = json.load(open(out[:-5] + ".report.json"))
            ev = rep["evaluation"]
            row = {"seed": s, "wall_s": time.perf_counter() - t0,
                   "cost": {n: {m: ev[n][m].get("cost_mean") for m in MODES} for n in NAMES},
                   "diverged": {n: {m: ev[n][m]["diverged"] for m in MODES} for n in NAMES}}
            rows.append(row)
            print(f"seed {s}: " + "  ".join(f"{n} {row['cost'][n]['sampled']:.4g} / {row['cost'][n]['continuous']:.4g}"
                                            for n in NAMES) + f"  (sampled / continuous; {row['wall_s']:.0f} s)", flush=True)
    summary = summarize(rows)
    if args.json:
        atomic_write(args.json, json.dumps({"config": args.config, "seeds": rows, "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
