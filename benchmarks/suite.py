"""Closed-loop arm-steps/s against batch size, side by side in one process.

    python benchmarks/suite.py [--batches 1 16 256 ...] [--steps 256] [--dtype float32] [--json FILE]

One arm-step = one 1 kHz control period of the 7-DOF arm with one plant step (RK4, or semi-implicit
Euler with --integrator euler: MuJoCo's default; every column then uses it).
  * ours: marse_jax.rollout, NCFPIDSMC, sampled-data loop, GL memory L = 1000 samples (1 s),
    GL sums in blocks of --gl-block steps (default 64; 0: one ring-buffer sum per step),
    vmapped over the batch (noise seeds), on the default JAX device;
  * ours-mjx: the same rollout with backend="mjx" (the plant stepped by mjx.step);
  * ours-ffi: the same rollout with backend="ffi" (the plant stepped by the C++ step of
    marse_jax.ffi_plant; CPU only, left out on a GPU);
  * ours-pallas: the same rollout with backend="pallas" (the plant step and the model's inverse
    dynamics as single Pallas kernels, marse_jax.pallas_plant; GPU only, left out on a CPU);
  * mjx-pd: the same arm (to_mjcf) under MJX, a plain joint PD, mjx.step (RK4) in a lax.scan, vmapped;
  * mujoco-c: the same arm with MuJoCo position actuators (the same PD in C), mujoco.rollout on all
    CPU threads, open-loop reference as ctrl;
  * numpy: a plain Python loop over mj_step with the PD in NumPy (batch run one after another).
Compile time is reported apart (first call minus a warm call). Roofline: FLOPs per arm-step from
XLA's cost analysis of our compiled rollout (see ours()), bytes per arm-step = the GL history read
(7 x L x itemsize, 28 KB at L = 1000 in float32), against the device's peak numbers given with
--peak-flops / --peak-bw (defaults when a GPU is found: FP32 67 TFLOP/s, and 3.35 TB/s on an H100
or 4.8 TB/s otherwise (H200); none on a CPU).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def _bench(fn, *args, reps=3):
    import jax

    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return first - best, best


def _pd_gains():
    """A plain joint PD, stable at 1 ms on every link: per joint, omega = 30 rad/s and critical
    damping on the joint's own inertia M_jj at q = 0 (from 0.0015 to 1.4 kg m^2 here; one gain
    for all joints is unstable on the light ones at this step)."""
    import mujoco
    import numpy as np

    import marse_jax as mj

    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(mj.add_human_arm(mj.etsmarse_params(), 75.0)))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(m, d, M)
    w = 30.0
    return (np.diag(M) * w**2).tolist(), (np.diag(M) * 2 * w).tolist()


KP = KD = None  # set in main() (after the XLA flags): _pd_gains()
MJ_INTEGRATOR = "RK4"  # MuJoCo's name for --integrator (set in main)


def ours_fn(B, steps, dtype, backend="native", integrator="rk4", gl_block=0, unroll=1):
    """The jitted batch rollout that ours() times, its keys, and its options."""
    import jax
    import jax.numpy as jnp

    import marse_jax as mj
    from marse_jax import references as RF

    p = jax.tree.map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x,
                     mj.add_human_arm(mj.etsmarse_params(), 75.0))
    g = mj.make_gains(dtype=dtype, kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
    cfg = mj.LoopConfig(mode="sampled", h=1e-3, substeps=1, disturbance_sigma=0.5, integrator=integrator, unroll=unroll)
    opts = mj.ControlOptions(memory_s=1.0, gl_block=gl_block)
    ref = RF.hand_to_mouth()
    ctrl = mj.get_controller("NCFPIDSMC")

    def run(keys):
        one = lambda k: mj.rollout(p, p, ctrl, g, ref, steps * 1e-3, k, cfg=cfg, options=opts, backend=backend)
        if B == 1:  # one rollout is run as one, not as a batch of one (vmap's batch axis of 1 costs ~15 % on a CPU)
            tr = one(keys[0])
            return tr.q[None, -1], tr.diverged[None]
        tr = jax.vmap(one)(keys)
        return tr.q[:, -1], tr.diverged

    return jax.jit(run), jax.random.split(jax.random.PRNGKey(0), B), cfg, opts


def ours(B, steps, dtype, reps, backend="native", integrator="rk4", gl_block=0, unroll=1):
    import jax.numpy as jnp

    import marse_jax as mj

    f, keys, cfg, opts = ours_fn(B, steps, dtype, backend, integrator, gl_block, unroll)
    comp, t = _bench(f, keys, reps=reps)
    cost = None
    try:
        ca = f.lower(keys).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        # XLA's cost analysis counts a scan body once (checked: a 100- and a 1000-step scan report the
        # same FLOPs), so flops / B is one closed-loop step of one rollout (the RK4 stage scan inside
        # it is counted once too: the plant part is undercounted 4x, the GL part is exact).
        # Bytes: the history every step must read (the weight tables are shared by the batch):
        # 7 joints x L samples per step; with GL blocks of b, the block's samples (7 b) and far
        # parts (7 x 4) per step, and per block the delay line's P spectra of b + 1 complex numbers
        # read (7 x P x (b+1) x 2; a ring buffer: one spectrum written, 7 x (b+1) x 2) and the far
        # parts written (7 x 4 x b).
        # XLA's "bytes accessed" counts every operand of every op, caches ignored. With blocks its
        # FLOP count includes one flush per step (the outer scan body is counted once, like the
        # inner): an upper bound on the FLOPs per step.
        L = int(round(opts.memory_s / cfg.h))
        if gl_block:
            b, P = gl_block, mj.fractional.gl_block_partitions(L, gl_block)
            words = 7 * b + 28 + (7 * P * (b + 1) * 2 + 7 * (b + 1) * 2 + 28 * b) / b
        else:
            words = 7 * L
        cost = {"flops": float(ca.get("flops", 0)) / B, "bytes": words * jnp.dtype(dtype).itemsize,
                "xla_bytes_accessed": float(ca.get("bytes accessed", 0)) / B}
    except Exception:  # noqa: BLE001
        pass
    return comp, B * steps / t, cost


def _model_xml(actuators: bool):
    import marse_jax as mj

    xml = mj.to_mjcf(mj.add_human_arm(mj.etsmarse_params(), 75.0), timestep=1e-3, integrator=MJ_INTEGRATOR)
    if actuators:
        # The MJCF's motors (ctrl 0..6, left at zero) plus position servos with damping (ctrl 7..13).
        acts = "".join(f'<position joint="j{i + 1}" kp="{KP[i]}" kv="{KD[i]}"/>' for i in range(7))
        xml = xml.replace("</actuator>", f"{acts}</actuator>")
    return xml


def mjx_pd(B, steps, dtype, reps, unroll=1):
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from marse_jax import references as RF

    m = mjx.put_model(mujoco.MjModel.from_xml_string(_model_xml(False)))
    ref = RF.hand_to_mouth()

    def one(k):
        d0 = mjx.make_data(m)
        d0 = d0.replace(qpos=d0.qpos + 0.01 * jax.random.normal(k, d0.qpos.shape, d0.qpos.dtype))

        def body(d, i):
            r, rd, _ = ref(i * 1e-3)
            tau = jnp.asarray(KP) * (r - d.qpos) + jnp.asarray(KD) * (rd - d.qvel)
            return mjx.step(m, d.replace(qfrc_applied=tau)), None

        d, _ = jax.lax.scan(body, d0, jnp.arange(steps, dtype=d0.qpos.dtype), unroll=unroll)
        return d.qpos

    f = jax.jit(jax.vmap(one))
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    comp, t = _bench(f, keys, reps=reps)
    return comp, B * steps / t


def mujoco_c(B, steps):
    import mujoco
    import numpy as np
    from mujoco import rollout

    from marse_jax import references as RF

    m = mujoco.MjModel.from_xml_string(_model_xml(True))
    nthread = os.cpu_count()
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    import jax

    r = np.asarray(jax.vmap(RF.hand_to_mouth())(np.arange(steps) * 1e-3)[0])  # (steps, 7)
    ctrl = np.concatenate([np.zeros((B, steps, 7)), np.broadcast_to(r, (B, steps, 7))], axis=-1)
    state0 = np.zeros((B, mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    with rollout.Rollout(nthread=nthread) as ro:
        ro.rollout([m] * B, datas, state0, ctrl)  # warm
        t = time.perf_counter()
        ro.rollout([m] * B, datas, state0, ctrl)
        dt = time.perf_counter() - t
    return B * steps / dt, nthread


def numpy_loop(steps):
    import mujoco
    import numpy as np

    from marse_jax import references as RF

    m = mujoco.MjModel.from_xml_string(_model_xml(False))
    d = mujoco.MjData(m)
    ref = RF.hand_to_mouth()
    import jax

    rs = [np.asarray(x) for x in jax.vmap(ref)(np.arange(steps) * 1e-3)[:2]]
    t = time.perf_counter()
    for i in range(steps):
        d.qfrc_applied[:] = np.asarray(KP) * (rs[0][i] - d.qpos) + np.asarray(KD) * (rs[1][i] - d.qvel)
        mujoco.mj_step(m, d)
    return steps / (time.perf_counter() - t)


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()  # see marse_jax/sharding.py: XLA:CPU codegen setting, set by the command
    global KP, KD, MJ_INTEGRATOR
    KP, KD = _pd_gains()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 1024])
    ap.add_argument("--steps", type=int, default=256, help="arm-steps per rollout (a multiple of --gl-block: the loop pads to whole blocks)")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--skip", nargs="*", default=[], help="any of ours ours-mjx ours-ffi ours-pallas mjx mujoco numpy")
    ap.add_argument("--integrator", default="rk4", choices=["rk4", "euler"], help="plant step of ours (and of MuJoCo, MJX)")
    ap.add_argument("--gl-block", type=int, default=64, help="ControlOptions.gl_block of ours (0: one ring-buffer GL sum per step)")
    ap.add_argument("--unroll", type=int, default=1, help="steps per compiled loop iteration, of ours (LoopConfig.unroll) and of the MJX loop alike")
    ap.add_argument("--peak-flops", type=float)
    ap.add_argument("--peak-bw", type=float)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    MJ_INTEGRATOR = {"rk4": "RK4", "euler": "Euler"}[args.integrator]
    import jax
    import jax.numpy as jnp

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    dev = jax.devices()[0]
    gpu = dev.platform == "gpu"
    # Datasheet peaks (SXM): FP32 67 TFLOP/s on both; HBM 3.35 TB/s on an H100, 4.8 TB/s on an H200.
    peak_flops = args.peak_flops or (67e12 if gpu else None)
    peak_bw = args.peak_bw or ((3.35e12 if "H100" in dev.device_kind else 4.8e12) if gpu else None)
    print(f"device {dev.device_kind} ({dev.platform}), {args.dtype}, {args.steps} arm-steps per rollout, {os.cpu_count()} CPU threads, "
          f"{args.integrator}, gl_block {args.gl_block}")
    if gpu and "ours-ffi" not in args.skip:
        args.skip.append("ours-ffi")  # the ffi plant is a CPU kernel
    for name in ("ours-pallas",):
        if not gpu and name not in args.skip:
            args.skip.append(name)  # off a GPU Pallas runs in its interpreter: correct, not a benchmark
    # (printed name, --skip name, key of its rate in a row, has a compile time)
    columns = [(n, k, c) for n, sk, k, c in (("ours", "ours", "ours", True), ("ours-mjx", "ours-mjx", "ours_mjx", True),
                                             ("ours-ffi", "ours-ffi", "ours_ffi", True), ("ours-pallas", "ours-pallas", "ours_pallas", True),
                                             ("mjx-pd", "mjx", "mjx_pd", True), ("mujoco-c", "mujoco", "mujoco_c", False))
               if sk not in args.skip]
    ratios = [(a, b) for a in ("ours", "ours_ffi", "ours_pallas") for b in ("mjx_pd", "mujoco_c")
              if any(k == a for _, k, _ in columns) and any(k == b for _, k, _ in columns)]
    short = {"ours": "ours", "ours_ffi": "ffi", "ours_pallas": "pallas", "mjx_pd": "mjx", "mujoco_c": "C"}
    print(" | ".join([f"{'batch':>7}"] + [f"{n:>10}" + (f" {'(compile)':>9}" if c else "") for n, _, c in columns]
                     + ([" ".join(f"{short[a] + '/' + short[b]:>9}" for a, b in ratios)] if ratios else []) + ["roofline"]))
    rows = []
    np_rate = None if "numpy" in args.skip else numpy_loop(min(args.steps, 2000))

    def write(rows):
        out = {"device": f"{dev.device_kind} ({dev.platform})", "dtype": args.dtype, "steps": args.steps, "cpu_threads": os.cpu_count(),
               "integrator": args.integrator, "gl_block": args.gl_block, "batches_asked": args.batches,
               "unroll": args.unroll, "numpy_loop_steps_per_s": np_rate, "peak_flops": peak_flops, "peak_bw": peak_bw, "rows": rows}
        if args.json:
            atomic_write(args.json, json.dumps(out, indent=1))
    for B in args.batches:
        row = {"batch": B}
        if "ours" not in args.skip:
            c, r, cost = ours(B, args.steps, dtype, args.reps, integrator=args.integrator, gl_block=args.gl_block, unroll=args.unroll)
            row.update(ours_steps_per_s=r, ours_compile_s=c, ours_cost_per_step=cost)
            if cost and peak_flops and peak_bw:
                bound = min(peak_flops / max(cost["flops"], 1e-30), peak_bw / max(cost["bytes"], 1e-30))
                row["roofline_steps_per_s"] = bound
                row["roofline_fraction"] = r / bound
        for name, backend in (("ours-mjx", "mjx"), ("ours-ffi", "ffi"), ("ours-pallas", "pallas")):
            if name not in args.skip:
                c, r, _ = ours(B, args.steps, dtype, args.reps, backend=backend, integrator=args.integrator, gl_block=args.gl_block,
                               unroll=args.unroll)
                row.update({f"ours_{backend}_steps_per_s": r, f"ours_{backend}_compile_s": c})
        for k in ("pallas",):
            if "roofline_steps_per_s" in row and row.get(f"ours_{k}_steps_per_s"):
                # the same arithmetic asked of the device, in fewer kernels: the same bound
                row[f"{k}_roofline_fraction"] = row[f"ours_{k}_steps_per_s"] / row["roofline_steps_per_s"]
        if "mjx" not in args.skip:
            c, r = mjx_pd(B, args.steps, dtype, args.reps, args.unroll)
            row.update(mjx_pd_steps_per_s=r, mjx_pd_compile_s=c)
        if "mujoco" not in args.skip:
            r, nt = mujoco_c(B, args.steps)
            row.update(mujoco_c_steps_per_s=r, mujoco_c_threads=nt)
        rows.append(row)
        g = lambda k: row.get(k)
        fmt = lambda v: f"{v:10.3g}" if v else f"{'-':>10}"
        roof = (f"{100 * row['roofline_fraction']:.1f} % of {row['roofline_steps_per_s']:.3g}"
                + "".join(f" ({k} {100 * row[f'{k}_roofline_fraction']:.1f} %)" for k in ("pallas",) if f"{k}_roofline_fraction" in row)) if "roofline_fraction" in row else (
            f"{cost['flops']:.3g} FLOP, {cost['bytes']:.3g} B per step" if g("ours_cost_per_step") else "")
        cells = [f"{B:7d}"] + [fmt(g(f"{k}_steps_per_s")) + (f" {g(f'{k}_compile_s') or 0:9.1f}" if c else "") for _, k, c in columns]
        rat = lambda a, b: f"{a / b:9.2f}" if a and b else f"{'-':>9}"
        cells += ([" ".join(rat(g(f"{a}_steps_per_s"), g(f"{b}_steps_per_s")) for a, b in ratios)] if ratios else []) + [roof]
        print(" | ".join(cells), flush=True)
        write(rows)  # after every row: a run cut off by a time limit keeps the batches it finished
    if np_rate:
        print(f"numpy loop over mj_step (one arm, Python): {np_rate:.3g} arm-steps/s")


if __name__ == "__main__":
    main()
