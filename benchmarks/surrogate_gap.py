"""What the training rollouts see against what is evaluated: a gain set's cost terms with the
controller's exact sign and with the boundary layer tanh(s / phi) of the training rollouts, on the
same held-out draws, and where the difference comes from (each joint's total variation of the torque
and the sign changes of s per second).

    python benchmarks/surrogate_gap.py GAINS [GAINS ...] [--config configs/default.toml] [--phi 0.02 0.1]
        [--draws 64] [--json OUT.json] [--force]

GAINS: a gain file (TOML), ``initial`` (the config's start), or ``FILE.json:METHOD:SEED`` (a final
theta of benchmarks/tuner_vs_baselines.py). The draws are the config's held-out draws (train.seed's
fold 10**6); every rollout in float64 with the exact plant.
"""
from __future__ import annotations

import argparse
import json
import sys

from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores

use_all_cpu_cores()
cpu_codegen_flags()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import marse_jax as mj  # noqa: E402
from marse_jax.config import ConfigError, load_gain_file, load_toml, validate_tuning  # noqa: E402
from marse_jax.gradients import Whole  # noqa: E402
from marse_jax.outputs import OutputError, check_file, write_file  # noqa: E402
from marse_jax.sharding import vmap_sharded  # noqa: E402
from tuning import loss as L  # noqa: E402
from tuning.objective import make_objective  # noqa: E402


def _theta(obj, spec):
    if spec == "initial":
        return np.asarray(obj.theta0)
    if ".json:" in spec:
        path, method, seed = spec.rsplit(":", 2)
        doc = json.load(open(path))
        return np.asarray(doc["methods"][method]["theta"][doc["seeds"].index(int(seed))])
    name, table = load_gain_file(spec)
    return np.asarray(obj.theta(table))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("gains", nargs="+")
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--phi", type=float, nargs="+", default=[0.02, 0.1])
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--json")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.draws < 1 or any(not p > 0 for p in args.phi):
            raise ConfigError("--draws must be >= 1 and every --phi > 0")
        if args.json:
            check_file(args.json, "--json", args.force, suffix=".json")
        cfg = validate_tuning(load_toml(args.config))
        obj = make_objective(args.config)
        thetas = {g: _theta(obj, g) for g in args.gains}
    except (ConfigError, OutputError, OSError, KeyError, ValueError) as exc:
        print(f"surrogate_gap: {exc}", file=sys.stderr)
        raise SystemExit(2)
    sc = L.make_scenario(cfg, dtype="float64")
    sc = sc._replace(loop=sc.loop._replace(gradient=Whole()))
    plants, keys, _ = L.draw(obj.heldout_key, args.draws, sc)
    base = mj.make_gains(**{k: np.asarray(v, np.float64) for k, v in obj.gains(obj.theta0).items()})

    @jax.jit
    def run(theta, phi):
        gains = base._replace(**{k: jnp.asarray(v, jnp.float64) for k, v in obj.gains(theta).items()})

        def one(g, p, k):
            out = {}
            for name, kw in (("exact", {"exact_sign": True}), ("tanh", {"phi": phi})):
                cost, div, tr = L.rollout_cost(g, p, k, sc, **kw)
                out[name] = {"cost": cost, "terms": jnp.stack(L.cost_terms(tr, p, sc.cost, sc.duration)), "rmse": mj.compute_metrics(tr)["rmse"],
                             "tv": jnp.sum(jnp.abs(jnp.diff(tr.u, axis=0)), axis=0) / sc.duration,
                             "sign_changes": jnp.sum(jnp.diff(jnp.sign(tr.s), axis=0) != 0, axis=0) / sc.duration, "diverged": div}
            return out

        return vmap_sharded(one, plants, keys, consts=gains)

    report = {"config": args.config, "draws": args.draws, "terms": list(L.TERMS), "gains": {}}
    for spec, theta in thetas.items():
        report["gains"][spec] = {"ks": np.asarray(obj.gains(theta)["ks"]).tolist()}
        for phi in args.phi:
            r = jax.tree.map(np.asarray, run(jnp.asarray(theta), jnp.asarray(phi)))
            for name in ("exact", "tanh"):
                ok = ~r[name]["diverged"]
                row = {"cost": float(r[name]["cost"].mean()), "diverged": int((~ok).sum()),
                       **{k: r[name][k][ok].mean(axis=0).tolist() for k in ("terms", "rmse", "tv", "sign_changes")}}
                label = "exact" if name == "exact" else f"tanh(s/{phi:g})"
                report["gains"][spec][label] = row
                print(f"{spec} {label:12s} cost {row['cost']:.4g}  terms " + " ".join(f"{t} {v:.4g}" for t, v in zip(L.TERMS, row["terms"]))
                      + f"\n    TV(u) per joint [N m/s] {np.round(row['tv'], 1)}  sign changes of s per s {np.round(row['sign_changes'], 1)}",
                      flush=True)
    if args.json:
        write_file(args.json, json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
