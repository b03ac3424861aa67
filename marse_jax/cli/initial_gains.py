"""The study's initial gain files (configs/tune_init_*.toml), a step of the pipeline: for every
controller, a small grid of scalar gains (the same value on every joint), each point scored by the
tuning objective of configs/default.toml on 16 rollouts of the whole motion from the "initial-gain
grid" stream of marse_jax.streams (which no tuning run, validation or evaluation draws from), exact
sign. The start is the point with the lowest mean cost among those that diverged on none of the 16.

    python -m marse_jax.cli.initial_gains [--draws 16] [--controllers PID CTPD ...]    (make initial-gains)

Prints every grid point's mean and worst cost and the number diverged, then each controller's pick
beside the gains of its initial file in configs/ ("matches" or "differs"). A grid does not tune:
it only puts every controller at a stable, sensible start on the same footing (~3 min on 2 cores).
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys

import jax  # (no device is touched before main sets the XLA flags)
import numpy as np

import marse_jax as mj
from marse_jax import config as C
from marse_jax import streams
from marse_jax.cost import DIVERGED_COST
from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores
from tuning.objective import make_objective

MU = [0.5]  # mu < 1 keeps the newest GL weights small at 1 kHz (configs/tune_init.toml)
GRIDS = {  # units: PID, FPID, NCFPIDSMC kp, ki, kd in N m per rad (s); CTPD kp, kd in 1/s^2, 1/s (acceleration)
    "PID": {"kp": [50, 200, 800], "ki": [2, 20, 200], "kd": [1, 2, 5]},
    "CTPD": {"kp": [25, 100, 400, 1600], "kd": [10, 20, 40, 80]},
    "SMC": {"lam": [5, 10, 20, 40], "ks": [0.1, 0.5, 2, 8]},
    "FPID": {"kp": [50, 200, 800], "ki": [2, 20, 200], "kd": [1, 2, 5], "mu": MU},
    "NFSMC": {"mu": MU, "alpha": [5, 20], "lam": [1, 10], "ks": [0.5, 2, 5, 10]},
    "NCFPIDSMC": {"kp": [20, 200], "ki": [2, 20], "kd": [1, 2], "mu": MU, "alpha": [5, 20], "lam": [1], "ks": [0.05, 0.5]},
}


def init_file(name: str) -> str:
    """The study's initial gain file of a controller (configs/study.toml's [init] table)."""
    return C.shipped_config(f"tune_init_{name.lower()}.toml") or f"configs/tune_init_{name.lower()}.toml"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=16)
    ap.add_argument("--controllers", nargs="+", default=list(GRIDS), choices=list(GRIDS))
    args = ap.parse_args(argv)
    use_all_cpu_cores()
    cpu_codegen_flags()
    jax.config.update("jax_enable_x64", True)
    _, base = C.load_gain_file(C.shipped_config("tune_init.toml"))  # gains a law does not read
    key = streams.key("initial-gain grid", 0)
    picks = {}
    for name in args.controllers:
        ctrl = mj.get_controller(name)
        cfg = C.validate_tuning({**C.load_toml(C.shipped_config("default.toml")),
                                 "train": {**C.load_toml(C.shipped_config("default.toml"))["train"], "tune": list(ctrl.uses)}})
        obj = make_objective(cfg, init=base, controller=ctrl)
        grid = GRIDS[name]
        best = None
        for vals in itertools.product(*grid.values()):
            point = dict(zip(grid, map(float, vals)))
            c = np.asarray(obj.evaluate(obj.theta({**base, **point}), key, args.draws))
            div = int(np.sum(c >= DIVERGED_COST))
            print(f"{name:9s} {point}  mean {c.mean():.4g}  max {c.max():.4g}  diverged {div}/{args.draws}", flush=True)
            if div == 0 and (best is None or c.mean() < best[1]):
                best = (point, float(c.mean()))
        picks[name] = best
    print()
    for name, best in picks.items():
        if best is None:
            print(f"{name:9s} no grid point is stable on every draw")
            continue
        path = init_file(name)
        have = C.load_gain_file(path)[1] if os.path.exists(path) else None
        same = have is not None and all(np.allclose(have[k], v) for k, v in best[0].items())
        print(f"{name:9s} pick {best[0]} (mean cost {best[1]:.4g}); {path} "
              f"{'matches' if same else 'differs' if have else 'is missing'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
