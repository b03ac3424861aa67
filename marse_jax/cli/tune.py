"""`marse-tune`: gradient-based gain tuning of the closed loop (the README's main job).

    marse-tune [--config configs/default.toml] [--out results/tuned/default.toml] [--force] [--steps N]
               [--seeds N] [--seed S] [--duration S] [--dtype float32] [--grad-window S] [--friction-smooth W]
               [--time-budget SECONDS] [--resume]

Adam (optax, with global-norm clipping and a cosine schedule) on log-gains; the gradient of the
batch loss (tuning/loss.py) by reverse mode through the rollout's scan, with block
rematerialisation, truncated to windows of train.grad_window_s if > 0 (the whole pathwise gradient
of a long closed loop explodes: README, Tuning). The boundary layer tanh(s/phi) is annealed from phi_start to phi_end; the
start and every train.validate_every-th iterate are scored on train.validation_draws draws (exact
sign, draws disjoint from training and held-out ones) and the best is returned; with
train.time_budget_s (--time-budget) the run stops before the step that would pass the budget,
compile included (docs/tuning.md). The final gains are evaluated with the exact sign. A step whose loss or gradient is not finite, or in
which a training rollout diverged, is rejected (not applied) and the learning rate for later steps
is halved. Progress is printed every step; the optimiser state is checkpointed to OUT.ckpt.npz (every
5 s, when the tuning ends, and when the run is interrupted) so that --resume continues to the same result; it is removed after a successful run. Outputs (each
written atomically, only at the end, the gain file last): OUT (the gains, schema of
configs/paper.toml; default results/tuned/<config name>.toml), OUT minus .toml plus .report.md /
.report.json / .loss.png (loss curve and held-out metrics of the tuned gains against the initial
and the paper's gains, in the config's loop mode). Output paths are checked before any work; files that
exist are replaced only with --force.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time

import jax
import numpy as np

import marse_jax as mj
from marse_jax.config import ConfigError, atomic_write, find_config, gain_file_text, load_gain_file, load_toml, scenario_robot, validate_tuning
from marse_jax.controllers import GAIN_SPECS
from marse_jax.cost import TERMS
from marse_jax.loop import gradient_windows
from marse_jax.outputs import OutputError, check_file
from marse_jax.scenario import make_scenario
from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores
from tuning.objective import as_table, check_trainable, make_evaluator, make_objective
from tuning.tuner import Tuner, load_checkpoint, save_checkpoint


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.toml", help="tuning config (TOML)")
    ap.add_argument("--out", help="gain file to write (default: results/tuned/<config name>.toml)")
    ap.add_argument("--force", action="store_true", help="replace OUT and its report files if they exist")
    ap.add_argument("--steps", type=int, help="override train.steps")
    ap.add_argument("--seeds", type=int, help="override train.seeds")
    ap.add_argument("--seed", type=int, help="override train.seed (training draws, CMA-ES and held-out keys)")
    ap.add_argument("--duration", type=float, help="override scenario.duration (s)")
    ap.add_argument("--dtype", choices=["float64", "float32"], help="override scenario.dtype (training rollouts; evaluation is float64)")
    ap.add_argument("--grad-window", type=float, metavar="S",
                    help="override train.grad_window_s (truncated backpropagation: windows of S s; 0: the whole gradient)")
    ap.add_argument("--friction-smooth", type=float, metavar="W",
                    help="override train.friction_smooth (training rollouts: the plant's Coulomb sign as tanh(qd / W); 0: exact)")
    ap.add_argument("--window-sample", type=int, metavar="M",
                    help="override train.window_sample (parallel windows: differentiate M of them per rollout, scaled; 0: all)")
    ap.add_argument("--time-budget", type=float, metavar="SECONDS",
                    help="override train.time_budget_s: stop when the tuning (compile included) would pass SECONDS and "
                         "return the best result so far; 0: no budget")
    ap.add_argument("--resume", action="store_true", help="continue from OUT.ckpt.npz")
    ap.add_argument("--no-report", action="store_true", help="skip the held-out evaluation (tests)")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = os.path.join("results", "tuned", os.path.splitext(os.path.basename(args.config))[0] + ".toml")
    return args


def output_paths(out: str) -> list:
    """The files a run writes: the gain file and its report files beside it."""
    stem = out[: -len(".toml")]
    return [out, stem + ".report.json", stem + ".report.md", stem + ".loss.png"]


def load_config(args):
    cfg = load_toml(args.config)
    for sec, key, val in (("train", "steps", args.steps), ("train", "seeds", args.seeds), ("scenario", "duration", args.duration),
                          ("scenario", "dtype", args.dtype), ("train", "grad_window_s", args.grad_window),
                          ("train", "friction_smooth", args.friction_smooth), ("train", "window_sample", args.window_sample),
                          ("train", "seed", args.seed), ("train", "time_budget_s", args.time_budget)):
        if val is not None:
            cfg.setdefault(sec, {})[key] = val
    cfg = validate_tuning(cfg)
    init = find_config(cfg["train"]["init"], beside=find_config(args.config))
    name, table = load_gain_file(init, scenario_robot(cfg["scenario"]).n_joints)


    check_trainable(cfg)
    for k in cfg["train"]["tune"]:
        spec = GAIN_SPECS[k]
        if not spec.tunable(table[k]):
            lo, hi = spec.tune_range
            raise ConfigError(f"config key 'train.init': {init} has gains.{k} = {table[k]}, outside ({lo:g}, {hi:g}), the "
                              f"range the tuner can represent; start from {lo:g} < {k} < {hi:g}, or leave {k} out of train.tune")
    if name != cfg["scenario"]["controller"]:
        raise ConfigError(f"config key 'train.init': {init} holds gains of {name}, the scenario tunes "
                          f"{cfg['scenario']['controller']}; give a gain file of that controller")

    try:
        for i, path in enumerate(output_paths(args.out)):
            check_file(path, "--out" if i == 0 else f"--out (its report file {os.path.basename(path)})", args.force,
                       suffix=".toml" if i == 0 else None)
    except OutputError as exc:
        raise ConfigError(str(exc)) from None
    return cfg, table



def write_outputs(args, cfg, tuner, state, evals, timing):
    stem = args.out[: -len(".toml")]
    table = as_table(tuner.gains(state))
    hist = state["history"]
    text = gain_file_text(cfg["scenario"]["controller"], table,
                          meta={"config": args.config, "steps": state["step"], "final_loss": hist[-1]["loss"] if hist else float("nan")},
                          comment=f"Written by marse-tune from {args.config}; see {os.path.basename(stem)}.report.md")
    best = state["best"]
    selection = None if best is None else {"step": best["step"], "validation": best["validation"],
                                           "start_validation": state["validations"][0]["cost"], "draws": tuner.n_val}
    report = {"config": cfg, "history": hist, "timing": timing, "wall_time_s": timing["wall_s"], "evaluation": evals,
              "tuned_gains": table, "joints_worse": joints_worse(evals), "returned": selection,
              "validations": state.get("validations", [])}
    md = report_markdown(cfg, hist, evals, timing, args, selection)
    png = loss_png(hist)
    atomic_write(stem + ".report.json", json.dumps(report, indent=1, default=float))
    atomic_write(stem + ".report.md", md)
    if png is not None:
        atomic_write(stem + ".loss.png", png, mode="wb")
    atomic_write(args.out, text)  # last: a gain file stands beside its own report


def joints_worse(evals) -> list:
    """The joints (from 1) whose held-out RMSE is higher with the tuned gains than with the initial ones."""
    t, i = evals.get("tuned", {}), evals.get("initial", {})
    if "rmse" not in t or "rmse" not in i:
        return []
    return [j + 1 for j, (a, b) in enumerate(zip(t["rmse"], i["rmse"])) if a > b]


def loss_png(hist):
    if not hist:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    steps = [r["step"] for r in hist]
    ax.semilogy(steps, [r["loss"] for r in hist], "-o", ms=3, label="training loss (tanh boundary layer)")
    rej = [r for r in hist if not r["accepted"]]
    if rej:
        ax.semilogy([r["step"] for r in rej], [r["loss"] for r in rej], "rx", label="rejected step")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def window_count(cfg):
    """The number of gradient windows of a training rollout (what train.window_sample picks among):
    windows are rounded up to whole checkpoint blocks, so a short horizon may have fewer than the
    config implies."""

    sc = make_scenario(cfg)
    return gradient_windows(sc.loop, sc.options, sc.controller, sc.duration)


def report_markdown(cfg, hist, evals, timing, args, selection=None):
    """The report's text. ``selection``: {"step", "validation", "start_validation", "draws"} of the
    returned iterate (None: no validation, the last iterate was returned)."""
    def fmt(v):
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"

    wall = timing["wall_s"]
    t, sc = cfg["train"], cfg["scenario"]
    budget = timing.get("budget_s") or 0
    lines = [f"# marse-tune report: {args.out}", "", f"Config `{args.config}`: {sc['controller']} on "
             f"`{sc['reference']}`, {sc['duration']:g} s rollouts, {sc['mode']} mode, {t['seeds']} rollouts per step "
             f"(plant draw + noise seed each), {len(hist)} Adam steps of at most {t['steps']} "
             f"({sum(not r['accepted'] for r in hist)} rejected). "
             + (f"Time budget {budget:g} s (compile included): the tuning took {timing.get('tuning_s', wall):.0f} s. " if budget else
                f"No time budget (train.time_budget_s = 0): the tuning took {timing.get('tuning_s', wall):.0f} s. ")
             + f"Wall time {wall:.0f} s in all, the held-out evaluation included"
             + (f" (compile {timing['compile_s']:.0f} s)" if timing.get("compile_s") else "") + ".", ""]
    if hist:
        lines += [f"Training loss (tanh boundary layer, training draws): {hist[0]['loss']:.4g} at step 0, "
                  f"{hist[-1]['loss']:.4g} at step {hist[-1]['step']}.", ""]
    if selection is not None:
        which = "the start (no iterate beat it)" if selection["step"] == 0 else f"the iterate after step {selection['step']}"
        lines += [f"Returned: **{which}**, the lowest cost on {selection['draws']} validation draws (exact sign, draws "
                  f"disjoint from the training and held-out ones): {selection['validation']:.4g}, against the start's "
                  f"{selection['start_validation']:.4g}.", ""]
    else:
        lines += ["Returned: the last iterate (train.validation_draws = 0: no validation).", ""]
    if evals:
        n = next(iter(evals.values()))["n"]
        lines += [f"Held-out evaluation: {n} rollouts of the whole {sc['duration']:g} s motion, plant draws and noise seeds "
                  "never used in training, the controller's exact sign and the exact plant:", "",
                  "| gains | diverged / n | mean cost | median cost | RMSE per joint [rad] | peak torque [N m] |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for name, r in evals.items():
            if "rmse" in r:
                lines.append(f"| {name} | {r['diverged']} / {r['n']} | {r['cost_mean']:.4g} | {np.median(r['costs']):.4g} | "
                             f"{fmt(r['rmse'])} | {fmt(r['peak_torque'])} |")
            else:
                first = r.get("first_divergence", {})
                lines.append(f"| {name} | {r['diverged']} / {r['n']} | all diverged (first at {first.get('time_s', float('nan')):.3g} s, "
                             f"joint {first.get('joint', '?')}) | | | |")
        if "rmse" in evals.get("tuned", {}) and "rmse" in evals.get("initial", {}):
            tu, ini = np.array(evals["tuned"]["rmse"]), np.array(evals["initial"]["rmse"])
            worse = joints_worse(evals)
            better = int(np.sum(np.array(evals["tuned"]["costs"]) < np.array(evals["initial"]["costs"])))
            lines += ["", "Tuned against initial, joint by joint (RMSE ratio; above 1: worse):", "",
                      "| joint | " + " | ".join(str(j + 1) for j in range(len(tu))) + " |", "| --- |" + " --- |" * len(tu),
                      "| tuned / initial | " + " | ".join(f"{a / b:.3g}" + (" **worse**" if a > b else "") for a, b in zip(tu, ini)) + " |", "",
                      (f"**Joints {', '.join(map(str, worse))} track worse with the tuned gains.** " if worse else
                       "Every joint tracks at least as well with the tuned gains. ")
                      + f"The tuned gains cost less than the initial ones on {better} of the {n} held-out draws (the same draws for both)."]
        with_terms = [(name, r) for name, r in evals.items() if "terms" in r]
        if with_terms:
            lines += ["", "The cost's terms, mean over the held-out draws that did not diverge (share of the cost in brackets; "
                      "loss.* weights of the config):", "",
                      "| gains | " + " | ".join(TERMS) + " | cost | mean RMSE over joints [rad] |",
                      "| --- |" + " --- |" * (len(TERMS) + 2)]
            for name, r in with_terms:
                total = sum(r["terms"].values())
                lines.append(f"| {name} | " + " | ".join(f"{r['terms'][k]:.4g} ({100 * r['terms'][k] / total if total else 0:.0f} %)"
                                                         for k in TERMS) + f" | {total:.4g} | {r['rmse_mean_over_joints']:.4g} |")
        if evals.get("paper", {}).get("diverged") == n:
            lines += ["", "The paper's gains (its Table 3) were chosen for the continuous-time loop without saturation; in the "
                      "sampled-data loop with torque limits they drive the torques to their limits within the first samples."]
    lines += ["", f"Sampled mode: controller at {sc['control_rate']:g} Hz, torque saturated and held, backlash, the plant by "
              f"{'RK4' if sc['integrator'] == 'rk4' else 'semi-implicit Euler'} x {sc['substeps']} per period."]
    if t["grad_window_s"] > 0:
        lines += ["", f"Training gradients: truncated backpropagation through windows of {t['grad_window_s']:g} s (train.grad_window_s)."]
    if t["window_sample"] > 0:
        nw = window_count(cfg)
        lines += ["", f"Training gradients differentiated {t['window_sample']} of the {nw} parallel gradient windows per rollout, "
                  "drawn from its key and scaled (train.window_sample): an unbiased estimate of the truncated gradient."
                  if t["window_sample"] < nw else
                  f"Training gradients differentiated every one of the {nw} parallel gradient windows: train.window_sample "
                  f"= {t['window_sample']} is not below their number (windows are rounded up to whole checkpoint blocks)."]
    if t["friction_smooth"] > 0:
        lines += ["", f"Training rollouts smoothed the plant's Coulomb sign as tanh(qd / {t['friction_smooth']:g} rad/s) "
                  "(train.friction_smooth); the held-out evaluation ran the exact plant."]
    lines += [""]
    return "\n".join(lines) + "\n"


CHECKPOINT_S = 5.0  # the longest stretch of steps an interruption that Python cannot catch (SIGKILL) loses


def _progress_line(tuner, timing):
    """The per-step progress line of the CLI (the first step apart: it waits for nothing compiled)."""
    last = {"t": time.perf_counter(), "validations": 0}

    def on_step(state, rec):
        now = time.perf_counter()
        dt, last["t"] = now - last["t"], now
        timing["steps_s"] += dt
        if timing.get("first_step_s") is None:
            timing["first_step_s"] = dt
        val = state.get("validations", [])
        note = ""
        if len(val) > last["validations"] and val[-1]["step"] == state["step"]:
            last["validations"] = len(val)
            note = f"  validation {val[-1]['cost']:.4g}" + (" (best)" if state["best"]["step"] == val[-1]["step"] else "")
        print(f"step {rec['step']:4d}/{tuner.steps}  loss {rec['loss']:.5g}  |grad| {rec['grad_norm']:.3g}  phi {rec['phi']:.3g}"
              f"{'' if rec['accepted'] else '  REJECTED (' + str(rec['diverged']) + ' diverged)'}  {dt:.1f} s{note}"
              + (f"  {state['elapsed_s']:.0f} of {tuner.budget_s:.0f} s" if tuner.budget_s else ""), flush=True)

    return on_step


def main(argv=None):
    args = _parse(argv)

    use_all_cpu_cores()  # before JAX starts: one host device per core, the batch is split over them
    cpu_codegen_flags()

    try:
        cfg, init_table = load_config(args)
    except ConfigError as exc:
        print(f"marse-tune: {exc}", file=sys.stderr)
        raise SystemExit(2)

    jax.config.update("jax_enable_x64", True)


    # a checkpoint belongs to this config and these initial gains (their content, not their file name)
    fingerprint = json.dumps({"config": cfg, "init": {k: np.asarray(v).tolist() for k, v in init_table.items()}},
                             sort_keys=True, default=str)
    ckpt = args.out + ".ckpt.npz"
    t_start = time.perf_counter()

    tuner = Tuner(cfg, make_objective(cfg, init=init_table))
    try:
        state = load_checkpoint(ckpt, tuner, fingerprint) if args.resume else tuner.init_state()
    except ConfigError as exc:
        print(f"marse-tune: {exc}", file=sys.stderr)
        raise SystemExit(2)
    t = cfg["train"]
    print(f"marse-tune: {cfg['scenario']['controller']} on {cfg['scenario']['reference']}, {cfg['scenario']['mode']} mode, "
          f"{cfg['scenario']['duration']:g} s rollouts, {t['seeds']} seeds/step, up to {tuner.steps} steps"
          + (f" or {tuner.budget_s:g} s (compile included)" if tuner.budget_s else "")
          + (f", the best of the start and every {t['validate_every']}th iterate on {t['validation_draws']} validation draws"
             if t["validation_draws"] else "")
          + (f", resuming at step {state['step']}" if args.resume else ""), flush=True)
    m = t["window_sample"]
    if m and m >= (nw := window_count(cfg)):
        print(f"marse-tune: train.window_sample = {m} is not below the {nw} gradient windows of this scenario "
              "(windows are rounded up to whole checkpoint blocks): every window is differentiated", flush=True)
    done_at_start = state["step"]
    timing = {"steps_s": 0.0, "budget_s": tuner.budget_s}
    if state["step"] < tuner.steps:
        t0 = time.perf_counter()
        need = tuner.compile(state)  # the first step's compile, ahead of time, with XLA's memory estimate
        timing["compile_s"] = time.perf_counter() - t0
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        if need > 0.8 * have:
            n = t["seeds"]
            fit = max(0, int(n * 0.8 * have / need))
            print(f"marse-tune: train.seeds = {n} rollouts of {cfg['scenario']['duration']:g} s need ~{need / 2**30:.1f} GiB per "
                  f"gradient step (XLA's estimate), more than 80 % of this machine's {have / 2**30:.0f} GiB; about {fit} rollouts "
                  "per step fit: lower --seeds, shorten --duration, or set train.checkpoint_every / train.grad_window_s",
                  file=sys.stderr)
            raise SystemExit(2)
    saved = {"at": time.perf_counter()}

    def save(state):
        # checkpoint at most every CHECKPOINT_S (an interrupt saves the last finished step below, and
        # the end of the tuning is saved before the evaluation): np.savez and the history's JSON take
        # 2-6 ms, ~1 % of a GPU's step
        if time.perf_counter() - saved["at"] >= CHECKPOINT_S:
            save_checkpoint(ckpt, tuner, state, fingerprint)
            saved["at"] = time.perf_counter()

    live = {"state": state}

    def on_step(state, rec, line=_progress_line(tuner, timing)):
        live["state"] = state
        line(state, rec)

    try:
        if state["step"] == 0 and tuner.n_val:
            state = tuner.validate(state, 0)
            print(f"validation cost of the start: {state['validations'][0]['cost']:.4g} ({tuner.n_val} draws)", flush=True)
        state = tuner.run(state, t_start=t_start - state["elapsed_s"], on_step=on_step, save=save)
    except BaseException as exc:
        state = live["state"]
        if state["step"] > done_at_start:
            save_checkpoint(ckpt, tuner, state, fingerprint)  # the steps done so far, for --resume
        if isinstance(exc, KeyboardInterrupt):
            import shlex

            again = " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv) if a != "--resume")
            saved = (f"the {state['step']} steps done are in {ckpt}; continue with:\n  marse-tune {again} --resume"
                     if os.path.exists(ckpt) else "no step had finished: nothing to resume")
            print(f"\nmarse-tune: interrupted at step {state['step']} of {tuner.steps}; {saved}", file=sys.stderr)
            raise SystemExit(130) from None
        raise
    if state["step"] > done_at_start:
        save_checkpoint(ckpt, tuner, state, fingerprint)  # the tuning is done: an interrupted evaluation resumes after it
    timing["tuning_s"] = state["elapsed_s"]
    best = state["best"]
    if best is not None:
        print(f"marse-tune: {len(state['history'])} steps in {state['elapsed_s']:.0f} s; returning "
              + ("the start" if best["step"] == 0 else f"the iterate after step {best['step']}")
              + f" (validation cost {best['validation']:.4g}; the start's {state['validations'][0]['cost']:.4g})", flush=True)
    gains = tuner.gains(state)
    if not all(np.isfinite(np.asarray(v)).all() for v in gains.values()):
        print("marse-tune: the tuned gains are not finite; nothing written", file=sys.stderr)
        raise SystemExit(1)
    evals = {}
    if not args.no_report:
        n_eval = cfg["train"]["eval_seeds"]
        initial = tuner.objective.gains(tuner.theta0)
        nj = tuner.objective.scenario.n_joints
        cands = {"tuned": gains, "initial": initial, "paper": mj.paper_gains(n_joints=nj)._asdict()}
        evaluate = make_evaluator(tuner.objective, n_eval)
        for name, g in cands.items():
            evals[name] = r = evaluate(mj.make_gains(n_joints=nj, **{k: np.asarray(v, np.float64) for k, v in g.items()}))
            print(f"held-out {name:8s}: diverged {r['diverged']}/{r['n']}"
                  + (f", mean cost {r['cost_mean']:.4g}, RMSE {np.array2string(np.array(r['rmse']), precision=4)}" if "rmse" in r else ""), flush=True)
    wall = time.perf_counter() - t_start
    timing["wall_s"] = wall
    write_outputs(args, cfg, tuner, state, evals, timing)
    if os.path.exists(ckpt):
        os.remove(ckpt)  # the run is complete: nothing to resume
    print(f"marse-tune: wrote {args.out} ({wall:.0f} s)", flush=True)


if __name__ == "__main__":
    main()

