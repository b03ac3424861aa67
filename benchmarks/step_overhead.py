"""The host's share of a tuning step: Tuner.step against its gradient alone, with a trivial gradient.

    python benchmarks/step_overhead.py [--config configs/gpu.toml] [--steps 200] [--json FILE]

With a gradient that costs nothing (sum of squares of the parameters), what a step costs beyond one
call of the compiled gradient is the host's work around it: placing theta, the optimiser's update,
the acceptance test, reading the record back. On a GPU that time is added to every step (the device
waits). Also times one checkpoint write (np.savez and the history's JSON, 100 steps of history).
Compile time is reported apart (the first calls).
"""
import argparse
import json
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/gpu.toml")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from marse_jax.cli.tune import _parse, load_config
    from tuning.tuner import Tuner, save_checkpoint

    cfg, table = load_config(_parse(["--config", a.config, "--out", "/tmp/step_overhead.toml"]))

    import types

    from tuning.objective import make_objective

    obj = make_objective(cfg, init=table)

    def loss_and_aux(theta, key, phi):  # a trivial objective of the same parameters: the step's overhead alone
        loss = jnp.sum(theta**2)
        return loss, (jnp.zeros(4), jnp.asarray(0))

    tuner = Tuner(cfg, types.SimpleNamespace(theta0=obj.theta0, loss_and_aux=loss_and_aux, gains=obj.gains))
    st = tuner.init_state()
    t0 = time.perf_counter()
    st, _ = tuner.step(st)
    compile_step = time.perf_counter() - t0
    theta, key, phi = st["theta"], jax.random.PRNGKey(0), jnp.asarray(0.1)
    t0 = time.perf_counter()
    jax.block_until_ready(tuner._vg(theta, key, phi))
    compile_vg = time.perf_counter() - t0
    for _ in range(3):
        st, _ = tuner.step(st)
    t0 = time.perf_counter()
    for _ in range(a.steps):
        st, _ = tuner.step(st)
    step = (time.perf_counter() - t0) / a.steps
    t0 = time.perf_counter()
    for _ in range(a.steps):
        out = tuner._vg(theta, key, phi)
        float(out[0][0])
    grad = (time.perf_counter() - t0) / a.steps
    st["history"] = st["history"][-100:]
    t0 = time.perf_counter()
    for _ in range(20):
        save_checkpoint("/tmp/step_overhead.ckpt.npz", tuner, st, json.dumps(cfg, default=str))
    ckpt = (time.perf_counter() - t0) / 20
    row = {"device": jax.devices()[0].device_kind, "config": a.config, "step_ms": 1e3 * step, "gradient_alone_ms": 1e3 * grad,
           "host_overhead_ms": 1e3 * (step - grad), "step_over_gradient": step / grad, "checkpoint_ms": 1e3 * ckpt,
           "compile_step_s": compile_step, "compile_gradient_s": compile_vg}
    print(json.dumps(row, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(row, f, indent=1)


if __name__ == "__main__":
    sys.exit(main())
