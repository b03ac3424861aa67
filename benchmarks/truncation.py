"""How the tuning gradient behaves with the horizon, whole and truncated (``train.grad_window_s``).

    python benchmarks/truncation.py [--config configs/gpu.toml] [--horizons 1 3 10] [--windows 0 1]
                                    [--seeds 8] [--backend ffi] [--json FILE]

For each horizon and gradient window (s; 0: the whole pathwise gradient): value_and_grad of the
config's batch loss (its scenario -- by default configs/gpu.toml's, with the plant from the
``--backend``, CPU by default -- at the initial gains, phi = ``--phi``) on two independent batches of
``--seeds`` draws: the gradient's norm on each, the cosine between the two (a gradient that points
the same way on two batches carries signal; one near 0 is noise), and the norm of their mean.
configs/gpu.toml on an H100 (results/bench/gpu14_h100_tune_f64.log): at 10 s the whole gradient's
norm ran 1e3 .. 2.6e7 from step to step and the loss rose from 0.155 to 0.30 over 100 steps.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/gpu.toml")
    ap.add_argument("--horizons", type=float, nargs="+", default=[1.0, 3.0, 10.0])
    ap.add_argument("--windows", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--phi", type=float, default=0.1)
    ap.add_argument("--backend", default="ffi")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import marse_jax as mj
    from marse_jax import config as C
    from tuning import loss as L

    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    _, table = C.load_gain_file(os.path.join(root, "configs", "tune_init.toml"))
    rows = []
    print(f"{args.config}, backend {args.backend}, {args.seeds} draws per batch, phi {args.phi}")
    print(f"{'T [s]':>6} {'window':>7} {'loss':>9} {'|g| A':>10} {'|g| B':>10} {'cos(A,B)':>9} {'|mean|':>10} {'s':>6}")
    for T in args.horizons:
        for w in args.windows:
            cfg = C.load_toml(args.config)
            cfg.setdefault("scenario", {}).update(duration=T, backend=args.backend)
            cfg.setdefault("train", {}).update(grad_window_s=w, window_sample=0)  # the truncated gradient itself, every window
            cfg = C.validate_tuning(cfg)
            sc = L.make_scenario(cfg)
            dt = jnp.dtype(cfg["scenario"]["dtype"])
            base = mj.make_gains(dtype=dt, **table)
            theta = L.to_theta(base, cfg["train"]["tune"], cfg["train"]["per_joint"])
            vg = jax.jit(lambda th, p, k: jax.value_and_grad(L.batch_loss, has_aux=True)(th, base, p, k, jnp.asarray(args.phi, dt), sc))
            t0 = time.perf_counter()
            out = []
            for key in (1, 2):
                plants, keys, _ = L.draw(jax.random.PRNGKey(key), args.seeds, sc)
                (loss, _), g = vg(theta, plants, keys)
                out.append((float(loss), np.concatenate([np.asarray(g[k], np.float64).ravel() for k in sorted(g)])))
            (la, a), (lb, b) = out
            r = {"horizon_s": T, "window_s": w, "loss": 0.5 * (la + lb), "norm_a": float(np.linalg.norm(a)),
                 "norm_b": float(np.linalg.norm(b)), "cos_ab": float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))),
                 "norm_mean": float(np.linalg.norm(0.5 * (a + b))), "seconds": time.perf_counter() - t0}
            print(f"{T:6.2f} {w:7.3f} {r['loss']:9.4g} {r['norm_a']:10.3g} {r['norm_b']:10.3g} {r['cos_ab']:9.3f} "
                  f"{r['norm_mean']:10.3g} {r['seconds']:6.0f}", flush=True)
            rows.append(r)
            if args.json:
                atomic_write(args.json, json.dumps({"config": args.config, "backend": args.backend, "seeds": args.seeds,
                                                    "phi": args.phi, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
