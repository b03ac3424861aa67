"""Why gradient tuning does or does not win, by measurement: the per-draw gradients of the default
objective at a parameter point.

    python benchmarks/gradient_noise.py [--config configs/default.toml] [--draws 32] [--theta FILE.toml]
        [--json results/tuning/gradient_noise.json] [--force]

At theta (the initial gains, or a gain file's), for ``--draws`` training draws (each a plant draw and
noise seed) it computes every draw's gradient of the training cost:
* for the boundary layer phi = phi_start and phi = phi_end, with 1 s gradient windows (the default)
  and with the whole 10 s gradient (train.grad_window_s = 0);
* noise: the mean gradient's norm against the draws' spread, ``b_star = tr(Cov) / |mean|^2`` -- the
  batch size at which the mean of b draws' gradients has a signal-to-noise ratio of 1;
* bias of truncation and smoothing: the cosine between the mean gradients of the variants;
* conditioning: each coordinate's root-mean-square gradient over the draws (the scale Adam divides
  by), by gain, and the eigenvalues of the empirical Fisher matrix G^T G / draws;
* does it point downhill on what is evaluated (exact sign, exact plant, 64 held-out draws, common
  random numbers)? The held-out cost's central difference along each variant's mean direction, with
  steps of 0.05 in theta, against that direction's predicted slope.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from marse_jax.config import ConfigError, load_gain_file, load_toml, validate_tuning  # noqa: E402
from marse_jax.outputs import OutputError, check_file, write_file  # noqa: E402
from tuning.objective import make_objective  # noqa: E402


def per_draw_gradients(cfg, theta, draws, phi, key):
    obj = make_objective({**cfg, "train": {**cfg["train"], "seeds": 1}})
    vg = jax.jit(jax.value_and_grad(obj.loss))
    out = [vg(theta, jax.random.fold_in(key, i), phi) for i in range(draws)]
    return np.array([float(v) for v, _ in out]), np.stack([np.asarray(g) for _, g in out])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--draws", type=int, default=32)
    ap.add_argument("--heldout", type=int, default=64)
    ap.add_argument("--theta", help="a gain file: measure at its gains (default: the config's initial gains)")
    ap.add_argument("--json", default="results/tuning/gradient_noise.json")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.draws < 2 or args.heldout < 1:
            raise ConfigError("--draws must be >= 2 and --heldout >= 1")
        check_file(args.json, "--json", args.force, suffix=".json")
        cfg = validate_tuning(load_toml(args.config))
        table = load_gain_file(args.theta)[1] if args.theta else None
    except (ConfigError, OutputError) as exc:
        print(f"gradient_noise: {exc}", file=sys.stderr)
        raise SystemExit(2)
    obj = make_objective(cfg)
    theta = obj.theta(table) if table else obj.theta0
    key = jax.random.PRNGKey(7)  # training-like draws, not the held-out ones
    variants = {}
    t0 = time.perf_counter()
    for name, window, phi in (("window1_phi_start", cfg["train"]["grad_window_s"], cfg["train"]["phi_start"]),
                              ("window1_phi_end", cfg["train"]["grad_window_s"], cfg["train"]["phi_end"]),
                              ("whole_phi_end", 0.0, cfg["train"]["phi_end"])):
        c = {**cfg, "train": {**cfg["train"], "grad_window_s": window}}
        costs, G = per_draw_gradients(c, theta, args.draws, phi, key)
        mean = G.mean(0)
        trace_cov = float(np.sum(G.var(0, ddof=1)))
        variants[name] = {"grad_window_s": window, "phi": phi, "mean_norm": float(np.linalg.norm(mean)),
                          "per_draw_norm_median": float(np.median(np.linalg.norm(G, axis=1))),
                          "per_draw_norm_max": float(np.max(np.linalg.norm(G, axis=1))),
                          "b_star": trace_cov / float(mean @ mean), "train_cost_mean": float(costs.mean()), "_mean": mean,
                          # conditioning, diagonal: each coordinate's root-mean-square gradient over the draws (what
                          # Adam divides by), per gain group and its spread; the empirical Fisher's eigenvalues
                          "coordinate_rms_by_gain": {k: np.sqrt(np.mean(G[:, i * 7:(i + 1) * 7] ** 2, 0)).tolist()
                                                     for i, k in enumerate(cfg["train"]["tune"])} if cfg["train"]["per_joint"] else None,
                          "coordinate_rms_max_over_min": float(np.sqrt(np.mean(G ** 2, 0)).max() / np.sqrt(np.mean(G ** 2, 0)).min()),
                          "fisher_eigenvalues": np.linalg.eigvalsh(G.T @ G / len(G))[::-1][:len(G)].tolist()}
        print(f"{name}: |mean grad| {np.linalg.norm(mean):.3g}, per-draw median {variants[name]['per_draw_norm_median']:.3g}, "
              f"b* {variants[name]['b_star']:.3g}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    names = list(variants)
    cos = {f"{a}|{b}": float(variants[a]["_mean"] @ variants[b]["_mean"] /
                             (np.linalg.norm(variants[a]["_mean"]) * np.linalg.norm(variants[b]["_mean"])))
           for i, a in enumerate(names) for b in names[i + 1:]}
    print("cosines:", cos, flush=True)
    eps = 0.05
    base = float(np.mean(np.asarray(obj.evaluate(theta, obj.heldout_key, args.heldout))))
    for name, v in variants.items():
        d = -v["_mean"] / np.linalg.norm(v["_mean"])
        up = np.asarray(obj.evaluate(theta + eps * d, obj.heldout_key, args.heldout))
        down = np.asarray(obj.evaluate(theta - eps * d, obj.heldout_key, args.heldout))
        v["heldout_slope_along_minus_mean"] = float((up.mean() - down.mean()) / (2 * eps))
        v["heldout_change_at_step"] = float(up.mean() - base)
        v["predicted_slope"] = float(-np.linalg.norm(v["_mean"]))
        print(f"{name}: held-out cost {base:.4g} -> {up.mean():.4g} after a step of {eps} along -mean "
              f"(slope {v['heldout_slope_along_minus_mean']:.3g}, training gradient says {v['predicted_slope']:.3g})", flush=True)
    doc = {"config": args.config, "theta": args.theta or "initial", "draws": args.draws, "heldout": args.heldout,
           "heldout_cost": base, "cosines": cos, "step": eps,
           "variants": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in variants.items()}}
    write_file(args.json, json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
