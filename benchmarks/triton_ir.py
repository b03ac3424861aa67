"""The Pallas (Triton) kernels of the tuning gradient as a GPU would compile them, on any machine:
the tuning loss's value_and_grad (a config's scenario, 8 rollouts, a short horizon) lowered for
CUDA, each Triton call's serialized IR size -- a proxy for its Triton/ptxas compile time, which
only a GPU can measure (``benchmarks/grad.py --compile-only`` there).

    python benchmarks/triton_ir.py [--config configs/gpu.toml] [--duration 1] [--json FILE]

On an H100, configs/gpu.toml's value_and_grad with a 570 kB plant-step adjoint did not finish
compiling in 300 s; see pallas_plant's module docstring.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402
from marse_jax.hlo import launch_counts  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/gpu.toml")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import marse_jax as mj
    from marse_jax import pallas_plant
    from marse_jax import config as C
    from tuning import loss as L

    pallas_plant._interpret = lambda interpret: False  # the Triton kernels, as on a GPU
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    cfg = C.load_toml(args.config)
    cfg.setdefault("scenario", {}).update(duration=args.duration, backend="pallas")
    cfg = C.validate_tuning(cfg)
    _, table = C.load_gain_file(os.path.join(root, "configs", "tune_init.toml"))
    dt = jnp.dtype(cfg["scenario"]["dtype"])
    base = mj.make_gains(dtype=dt, **table)
    sc = L.make_scenario(cfg)
    theta = L.to_theta(base, cfg["train"]["tune"], cfg["train"]["per_joint"])
    plants, keys, _ = L.draw(jax.random.PRNGKey(0), 8, sc)
    f = lambda th: L.batch_loss(th, base, plants, keys, jnp.asarray(0.1, dt), sc)[0]
    t = time.perf_counter()
    text = jax.jit(jax.value_and_grad(f)).trace(theta).lower(lowering_platforms=("cuda",)).as_text()
    calls = [line for line in text.splitlines() if "xla.gpu.triton" in line]
    launches = launch_counts(text)

    def label(c):  # operands -> results: e.g. the plant step's adjoint with drawn parameters is 27 -> 3
        m = re.search(r"%[\w#]+(?::(\d+))? = stablehlo.custom_call @__gpu\$xla.gpu.triton\(([^)]*)\)", c)
        return f"{len(m.group(2).split(','))} operands -> {m.group(1) or 1} results" if m else "?"

    names = [label(c) for c in calls]
    sizes = [len(c) for c in calls]
    print(f"{args.config}: {len(calls)} Triton call sites in value_and_grad, {sum(launches)} launches per evaluation "
          f"(a jitted kernel launch is one function called from each place; lowered in {time.perf_counter() - t:.0f} s); "
          "IR kB per call site, launches:")
    for n, s, k in sorted(zip(names, sizes, launches), key=lambda x: x[1]):
        print(f"  {s / 1e3:8.0f}  {n}  x{k}")
    if args.json:
        atomic_write(args.json, json.dumps({"config": args.config, "calls": [{"name": n, "bytes": s, "launches": k}
                                                                            for n, s, k in zip(names, sizes, launches)]}, indent=1))


if __name__ == "__main__":
    main()
