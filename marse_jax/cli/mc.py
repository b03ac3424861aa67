"""`marse-mc`: Monte-Carlo robustness of a gain set over draws of the person, the plant and the noise.

    marse-mc --gains FILE.toml [--config SCENARIO.toml] [--controller NAME] [--seeds N] [--seed S] [--chunk C]
             [--duration S] [--mode sampled|continuous] [--backend native|mjx|ffi|pallas] [--dtype float64|float32]
             [--disturbance-sigma LO HI] [--model-error E] [--body-mass LO HI] ... [--out DIR]

The scenario is the ``[scenario]`` (and ``[loss]``) of ``--config`` -- a tuning config, read as
marse-tune reads it, so that a gain set is evaluated on exactly the scenario it was tuned for --
or, without ``--config``, of the shipped ``configs/montecarlo.toml`` (2 s, RK4 x 2, the
disturbance level drawn in [0, 2] N m and the model's mass error in +-20 %). A flag overrides the
file's key of the same name (``--memory-s`` sets ``memory_s``; a range flag takes two numbers, one
level ``--disturbance-sigma 0.5 0.5``).

Each draw i (from ``fold_in(PRNGKey(seed), i)``, so a draw does not depend on chunking or sharding):
  * body mass of the person, uniform in body_mass (anthropometric arm on the links, Winter);
  * friction scale of the plant, uniform in friction_scale;
  * disturbance level: sigma of eq (38)'s E(t), uniform in disturbance_sigma;
  * nominal-model error: the controller's model carries a nominal_body_mass person, with every mass
    and inertia scaled by (1 + err), err uniform in [-model_error, model_error];
  * the noise seed of E(t).
Every rollout starts at rest on the reference's first pose.
The draws run as vmapped rollouts, C per device per chunk, sharded over every local device (the
CPU's cores, forced as host devices, or every GPU of the host), with a progress line. Outputs in
DIR: summary.json (statistics over the draws that did not diverge -- the metrics and the tuning
cost -- the divergence count, rate against disturbance level, the worst draws), draws.npz (every
draw and its scores), and plots: rmse.png (distribution per joint), worst.png (trajectories of the
worst draws), divergence.png (divergence rate against disturbance level).

Multi-host: start every host with ``jax.distributed.initialize()`` (coordinator address,
process count and id from the environment or arguments, see JAX's docs) before the run; the mesh
of :mod:`marse_jax.sharding` then spans ``jax.devices()`` of all hosts and each host feeds its
addressable shard. This is documented, not tested here (no multi-host machine).
"""
from __future__ import annotations

import argparse
import io
import json
import os
import sys

import jax  # (no device is touched before main sets the XLA flags)
import numpy as np

from marse_jax import montecarlo as MC
from marse_jax.config import ConfigError, find_config, load_gain_file, load_toml, scenario_robot, shipped_config, validate_tuning
from marse_jax.controllers import get_controller, make_gains
from marse_jax.evaluation import METRICS
from marse_jax.montecarlo import chunk_memory
from marse_jax.scenario import make_scenario
from marse_jax.outputs import OutputError, check_folder, staged_folder, write_file
from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores

# the scenario keys a flag overrides: (flag, key, number of values)
SCENARIO_FLAGS = (("duration", float, None), ("mode", str, None), ("backend", str, None), ("reference", str, None),
                  ("control_rate", float, None), ("substeps", int, None), ("integrator", str, None), ("memory_s", float, None),
                  ("gl_block", int, None), ("unroll", int, None), ("body_mass", float, 2), ("friction_scale", float, 2),
                  ("disturbance_sigma", float, 2), ("model_error", float, None), ("nominal_body_mass", float, None),
                  ("dtype", str, None))
HELP = {"duration": "s per rollout", "mode": "sampled or continuous", "reference": "sine, or a motion of the robot file (hand_to_mouth for the ETS-MARSE)",
        "backend": "plant dynamics: native (our jnp code), mjx (MuJoCo MJX), ffi (our model in C++, CPU, sampled mode), "
                   "pallas (our model as single Pallas kernels, GPU, sampled mode)",
        "control_rate": "Hz", "substeps": "plant steps per control period", "integrator": "rk4 or euler: the sampled mode's plant step",
        "memory_s": "GL memory, s", "gl_block": "GL sums in blocks of this many steps (0: one ring-buffer sum per step)",
        "unroll": "control periods per scan iteration", "body_mass": "range of the person's body mass, kg",
        "friction_scale": "range of the plant's friction scale", "disturbance_sigma": "range of the disturbance level, N m",
        "model_error": "relative nominal mass error, uniform in +-this", "nominal_body_mass": "kg, the person in the controller's model",
        "dtype": "float64 or float32"}
DEFAULT_SCENARIO = "montecarlo.toml"


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gains", default="results/tuned/default.toml", help="gain file (schema of configs/paper.toml)")
    ap.add_argument("--config", help=f"config whose [scenario] and [loss] are evaluated (default: the shipped {DEFAULT_SCENARIO})")
    ap.add_argument("--controller", help="default: the config's, else the gain file's")
    ap.add_argument("--seeds", type=int, default=256, help="number of draws")
    ap.add_argument("--chunk", type=int, default=64, help="draws per device per chunk")
    ap.add_argument("--seed", type=int, default=0)
    for key, kind, nargs in SCENARIO_FLAGS:
        ap.add_argument("--" + key.replace("_", "-"), type=kind, nargs=nargs, help=f"scenario.{key}: {HELP[key]}",
                        metavar="LO HI".split() if nargs == 2 else None)
    ap.add_argument("--out", default="results/mc/run", help="output folder: built beside it, moved into place in one rename")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists and is not empty")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def settle(args) -> tuple:
    """(validated config, the controller the gains must be of or None): the file's [scenario] with
    the flags given over it, validated once by the tuning schema; an error names the flag."""
    path = find_config(args.config) if args.config else shipped_config(DEFAULT_SCENARIO)
    raw = load_toml(path)
    scen = dict(raw.get("scenario", {})) if isinstance(raw.get("scenario"), dict) else raw.get("scenario")
    named = isinstance(scen, dict) and "controller" in scen
    given = {}
    for key, _, nargs in SCENARIO_FLAGS:
        v = getattr(args, key)
        if v is not None:
            given[key] = list(v) if nargs else v
    if isinstance(scen, dict):
        if given.get("mode") == "continuous" and "integrator" not in given and scen.get("integrator", "euler") != "rk4":
            scen["integrator"] = "rk4"  # (a sampled scenario's plant step, evaluated in the continuous mode)
        scen.update(given)
    doc = {k: v for k, v in raw.items() if k in ("scenario", "loss")}
    doc["scenario"] = scen if scen is not None else given
    try:
        cfg = validate_tuning(doc)
    except ConfigError as exc:
        msg = str(exc)
        for key in given:
            if msg.startswith(f"config key 'scenario.{key}"):
                msg = f"--{key.replace('_', '-')} (scenario.{key}):" + msg.split(":", 1)[1]
        raise ConfigError(msg) from None
    return cfg, (cfg["scenario"]["controller"] if named else None), path


def check(args, cfg) -> None:
    def bad(key, msg, fix):
        raise ConfigError(f"--{key}: {msg}; {fix}")

    s = cfg["scenario"]
    if args.seeds < 1:
        bad("seeds", f"{args.seeds}", "give at least 1 draw")
    if args.chunk < 1:
        bad("chunk", f"{args.chunk}", "give at least 1 draw per device")
    need, have = chunk_memory(args.chunk, s["duration"], s["control_rate"], s["memory_s"], s["dtype"], scenario_robot(s).n_joints)
    if need > 0.5 * have:
        bad("duration", f"{s['duration']:g} s x {args.chunk} draws per chunk needs ~{need / 2**30:.1f} GiB, more than half of "
            f"this machine's {have / 2**30:.0f} GiB", "shorten --duration or lower --chunk")
    try:
        check_folder(args.out, "--out", args.force)
    except OutputError as exc:
        raise ConfigError(str(exc)) from None


def plot(out_dir, sc, gains, res, d, summary, seed):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = {}
    ok = ~res["diverged"].astype(bool)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if ok.any():
        nj = res["rmse"].shape[1]
        ax.boxplot([res["rmse"][ok][:, j] for j in range(nj)], whis=(5, 95), showfliers=True)
    nj = res["rmse"].shape[1]
    ax.set_xticks(range(1, nj + 1), [f"J{j + 1}" for j in range(nj)])
    ax.set_ylabel("RMSE [rad]")
    ax.set_title(f"RMSE per joint over {int(ok.sum())} draws (whiskers 5-95 %), {summary['diverged']} diverged", fontsize=9)
    fig.tight_layout()
    files["rmse.png"] = fig
    # The worst draws, re-run one at a time for their trajectories.
    worst = [w["draw"] for w in summary["worst"][:3]]
    fig, axes = plt.subplots(len(worst), 1, figsize=(7, 2.2 * max(1, len(worst))), squeeze=False)
    d_all, trs = MC.trajectories(sc, gains, seed, worst)
    for r, i in enumerate(worst):
        take = lambda t: jax.tree.map(lambda x: x[r], t)
        dd, tr = take(d_all), take(trs)
        e = np.asarray(tr.e)
        j = int(np.argmax(np.sqrt((e**2).mean(0))))
        ax = axes[r, 0]
        ax.plot(tr.t, tr.q_des[:, j], "k--", lw=1, label="reference")
        ax.plot(tr.t, tr.q[:, j], lw=1, label="joint")
        if bool(tr.diverged):
            ax.axvline(float(tr.diverged_time), color="r", lw=0.8, label="diverged")
        ax.set_ylabel(f"J{j + 1} [rad]")
        ax.set_title(f"draw {i}: body {float(dd.body_mass):.0f} kg, friction x{float(dd.friction_scale):.2f}, "
                     f"sigma {float(dd.disturbance_sigma):.2f}, model error {float(dd.model_error):+.2f}", fontsize=8)
        ax.legend(fontsize=6, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    files["worst.png"] = fig
    fig, ax = plt.subplots(figsize=(6, 3))
    bins = summary["divergence_by_disturbance_sigma"]
    mid = [(b["disturbance_sigma"][0] + b["disturbance_sigma"][1]) / 2 for b in bins]
    rate = [b["diverged"] / b["n"] if b["n"] else np.nan for b in bins]
    ax.plot(mid, rate, "o-")
    ax.set_xlabel("disturbance sigma [N m]")
    ax.set_ylabel("divergence rate")
    ax.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    files["divergence.png"] = fig
    for name, fig in files.items():
        fig.savefig(os.path.join(out_dir, name), dpi=90)
        plt.close(fig)
    return list(files)


def main(argv=None):
    args = _parse(argv)
    use_all_cpu_cores()  # before anything starts JAX's backend: one host device per core
    cpu_codegen_flags()
    try:
        cfg, config_controller, path = settle(args)
        check(args, cfg)
        if not os.path.exists(find_config(args.gains)):
            raise ConfigError(f"--gains {args.gains!r} does not exist; run marse-tune first (it writes "
                              "results/tuned/default.toml), or give --gains FILE (configs/paper.toml: the paper's gains)")
        name, table = load_gain_file(args.gains, scenario_robot(cfg["scenario"]).n_joints)
        if config_controller and not args.controller and name != config_controller:
            raise ConfigError(f"--gains {args.gains!r} holds gains of {name}, --config {args.config!r} tunes "
                              f"{config_controller}; give a gain file of that controller, or --controller NAME")
        controller = args.controller or config_controller or name
    except ConfigError as exc:
        print(f"marse-mc: {exc}", file=sys.stderr)
        raise SystemExit(2)

    s = cfg["scenario"]
    if s["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    sc = make_scenario(cfg, controller=get_controller(controller))  # "auto" resolved after the XLA flags (it asks JAX for the device)
    gains = make_gains(dtype=sc.dtype, n_joints=sc.n_joints, **table)
    backend = sc.backend if sc.backend == "mjx" else sc.backend.name
    if not args.quiet:
        print(f"marse-mc: {sc.controller.name} ({args.gains}), {args.seeds} draws x {s['duration']:g} s, {s['mode']} mode, "
              f"{backend} backend, {s['dtype']}, {jax.device_count()} x {jax.devices()[0].device_kind}", flush=True)
    res, d, timing = MC.run(sc, gains, args.seeds, args.seed, args.chunk, progress=not args.quiet)
    summary = MC.summarize(res, d, sc)
    steps = int(round(s["duration"] * s["control_rate"]))
    if timing["draws_per_s_after_first_chunk"]:
        timing["closed_loop_steps_per_s"] = timing["draws_per_s_after_first_chunk"] * steps
    summary["timing"] = timing
    summary["setup"] = {"gains_file": args.gains, "config": args.config, "scenario_file": os.path.basename(path),
                        "controller": sc.controller.name, "scenario": {**s, "backend": backend, "integrator": sc.loop.integrator},
                        "loss": cfg["loss"], "seed": args.seed,
                        "device": f"{jax.device_count()} x {jax.devices()[0].device_kind}", "jax": jax.__version__}
    for k in METRICS + ("cost",):  # a non-finite statistic would be a bug of ours: refuse to write it
        if summary[k] is not None and not np.all(np.isfinite(np.asarray(summary[k]["max"]))):
            print(f"marse-mc: non-finite {k} among non-diverged draws; nothing written", file=sys.stderr)
            raise SystemExit(1)

    with staged_folder(args.out) as tmp:  # draws, plots and summary together, or the old ones
        buf = io.BytesIO()
        np.savez(buf, **{f"draw_{k}": np.asarray(v) for k, v in d._asdict().items()}, **{k: np.asarray(v) for k, v in res.items()})
        write_file(os.path.join(tmp, "draws.npz"), buf.getvalue(), mode="wb")
        if not args.no_plots:
            plot(tmp, sc, gains, res, d, summary, args.seed)
        write_file(os.path.join(tmp, "summary.json"), json.dumps(summary, indent=1))
    if not args.quiet:
        r = summary["rmse"]
        print(f"diverged {summary['diverged']}/{summary['n']}"
              + (f"; RMSE mean {np.array2string(np.array(r['mean']), precision=4)} p95 {np.array2string(np.array(r['p95']), precision=4)}" if r else ""))
        print(f"wrote {args.out}/summary.json ({timing['wall_s']:.1f} s)")


if __name__ == "__main__":
    main()
