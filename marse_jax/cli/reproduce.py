"""`marse-reproduce`: the paper's simulation (section 'Simulation results'), in one or both loop modes.

Scenario: paper gains (K_p 150, K_i 30, K_d 80, mu 1.5, alpha 30, lambda 15, K_s 25 on every joint),
theta_d = sin(t) on every joint, zero initial state, with and without the disturbance
E(t) = 0.5 randn of eq (38), for NFSMC, FPID and NCFPIDSMC. Plant: Table 3's arm with the documented
friction, no saturation, no backlash (the paper gives neither); the controller's model is the same
arm (eq 10 with the nominal F). Writes, per mode, figures in the manner of the paper's Figs 3-7 and
`metrics.json`; with `--mode both` (default) a README.md that checks the paper's claims one by one.

    marse-reproduce --out results/paper [--force] [--duration 10] [--mode both|continuous|sampled]

The output folder is built beside ``--out`` and moved into place in one rename; an existing,
non-empty ``--out`` is replaced only with ``--force``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

CONTROLLER_NAMES = ("NCFPIDSMC", "NFSMC", "FPID")
CASES = (("no_disturbance", 0.0), ("disturbance", 0.5))
CONTROL_RATE_HZ = 1000.0
PLANT_SUBSTEPS = 10
SEED = 0


def _scenario_params():
    import numpy as np

    import marse_jax as mj

    plant = mj.etsmarse_params(torque_limit=np.full(7, np.inf), backlash=np.zeros(7))
    return plant, plant


def run_mode(mode: str, duration: float, log=print, backend="native"):
    """Run the six rollouts of one mode; return (trajectories, metrics dict) as numpy.
    ``backend="mjx"``: the plant's rigid-body dynamics from MuJoCo MJX (marse_jax.mjx_plant)."""
    import jax
    import numpy as np

    import marse_jax as mj
    from marse_jax import references as RF

    plant, nominal = _scenario_params()
    gains = mj.paper_gains()
    ref = RF.sine()
    trajs, entries = {}, {}

    # One compiled rollout per controller for both cases: the disturbance level is a traced scale
    # of E(t) = sigma * randn (eq 38), 0 for the undisturbed case (E = 0 exactly: the same numbers
    # as a loop compiled without the disturbance).
    sigma_max = max(s for _, s in CASES)
    cfg = mj.LoopConfig(mode=mode, h=1e-3 if mode == "continuous" else 1.0 / CONTROL_RATE_HZ,
                        substeps=PLANT_SUBSTEPS, disturbance_sigma=sigma_max)
    # the backend chosen once (by name, MJX's model is built from the concrete plant here, outside the jit)
    be = mj.backends.get(backend, plant, cfg.h / cfg.substeps if cfg.mode == "sampled" else cfg.h, cfg.integrator)
    for name in CONTROLLER_NAMES:
        ctrl = mj.get_controller(name)
        f = jax.jit(lambda pl, nom, g, key, scale: mj.rollout(pl, nom, ctrl, g, ref, duration, key, cfg=cfg, backend=be,
                                                             disturbance_scale=scale))
        for case, sigma in CASES:
            t0 = time.perf_counter()
            tr = jax.tree.map(np.asarray, f(plant, nominal, gains, jax.random.PRNGKey(SEED), np.float64(sigma / sigma_max)))
            key = f"{name}/{case}"
            trajs[key] = tr
            entries[key] = _entry(tr)
            status = (f"DIVERGED at t = {tr.diverged_time:.4f} s (joint {int(tr.diverged_joint) + 1})"
                      if tr.diverged else f"RMSE {np.array2string(entries[key]['rmse'], precision=3)}")
            log(f"[{mode}] {key:28s} {status}  ({time.perf_counter() - t0:.1f} s)")
    return trajs, entries


STEP_STUDY_H_S = (2e-3, 1e-3, 5e-4, 2.5e-4)


def step_study(duration: float, log=print):
    """Continuous mode, paper gains, no disturbance: NCFPIDSMC, NFSMC and FPID at each step of
    STEP_STUDY_H_S. Per run: RMSE and max |e| over the last second per joint; per pair of
    successive steps, the largest difference of the joint angles on the coarsest step's grid; and
    the observed order log2(d(h, h/2) / d(h/2, h/4)) from each three successive steps."""
    import jax
    import numpy as np

    import marse_jax as mj
    from marse_jax import references as RF

    plant, nominal = _scenario_params()
    coarse = STEP_STUDY_H_S[0]
    out = {}
    for name in CONTROLLER_NAMES:
        ctrl = mj.get_controller(name)
        runs, grids = [], []
        for h in STEP_STUDY_H_S:
            cfg = mj.LoopConfig(mode="continuous", h=h)
            t0 = time.perf_counter()
            tr = jax.tree.map(np.asarray, jax.jit(lambda pl, nom, g: mj.rollout(pl, nom, ctrl, g, RF.sine(), duration, cfg=cfg))(
                plant, nominal, mj.paper_gains()))
            entry = _entry(tr)
            runs.append({"h_s": h, "diverged": entry["diverged"], "diverged_time": entry["diverged_time"],
                         "diverged_joint": entry["diverged_joint"], "rmse": entry["rmse"],
                         "max_abs_error_last_1s": entry["max_abs_error_last_1s"], "peak_torque": entry["peak_torque"]})
            every = int(round(coarse / h))  # the log holds t_1 .. t_n: t = coarse * m at index every * m - 1
            grids.append(None if tr.diverged else tr.q[every - 1 :: every])
            log(f"[step study] {name:10s} h = {h * 1e3:g} ms: " + (f"diverged at t = {tr.diverged_time:.4f} s" if tr.diverged else
                f"max |e| last 1 s {np.array2string(entry['max_abs_error_last_1s'], precision=2)}") + f"  ({time.perf_counter() - t0:.1f} s)")
        diffs = [None if a is None or b is None else float(np.abs(a - b).max()) for a, b in zip(grids, grids[1:])]
        orders = [None if d1 is None or d2 is None or d2 == 0 else float(np.log2(d1 / d2)) for d1, d2 in zip(diffs, diffs[1:])]
        out[name] = {"runs": runs, "max_q_difference": [{"h_s": STEP_STUDY_H_S[i], "h2_s": STEP_STUDY_H_S[i + 1], "rad": d}
                                                          for i, d in enumerate(diffs)],
                     "observed_order": orders}
    return {"duration_s": duration, "h_s": list(STEP_STUDY_H_S), "disturbance": None, "controllers": out}


SWEEP_RATES_HZ = (1e3, 1e4, 1e5)
SWEEP_DURATION_S = 0.02


def rate_sweep(log=print):
    """Sampled mode, paper gains, NCFPIDSMC: does the loop diverge at each controller rate?

    Short runs (SWEEP_DURATION_S) with the GL memory cut to the run's length, so the history part
    of the law is the same at every rate; the instability comes from the newest-sample weights."""
    import jax
    import numpy as np

    import marse_jax as mj
    from marse_jax import references as RF

    plant, nominal = _scenario_params()
    out = []
    for rate in SWEEP_RATES_HZ:
        cfg = mj.LoopConfig(mode="sampled", h=1.0 / rate, substeps=PLANT_SUBSTEPS)
        opts = mj.ControlOptions(memory_s=SWEEP_DURATION_S)
        f = jax.jit(lambda pl, g: mj.rollout(pl, pl, mj.get_controller("NCFPIDSMC"), g, RF.sine(), SWEEP_DURATION_S, cfg=cfg, options=opts))
        tr = jax.tree.map(np.asarray, f(plant, mj.paper_gains()))
        row = {"rate_hz": rate, "diverged": bool(tr.diverged),
               "diverged_time_s": float(tr.diverged_time) if tr.diverged else None,
               "diverged_after_samples": int(round(float(tr.diverged_time) * rate)) if tr.diverged else None,
               "diverged_joint": int(tr.diverged_joint) + 1 if tr.diverged else None}
        log(f"[rate sweep] NCFPIDSMC at {rate:8.0f} Hz: " + (f"diverged after {row['diverged_after_samples']} samples (joint {row['diverged_joint']})" if tr.diverged else "stable for 0.02 s"))
        out.append(row)
    return out


def _entry(tr):
    import jax.numpy as jnp
    import numpy as np

    from marse_jax.metrics import compute_metrics

    n = len(tr.t)
    if tr.diverged:  # metrics of the part before the divergence
        n = max(int(np.searchsorted(tr.t, tr.diverged_time)), 2)
    part = type(tr)(*[x[:n] if np.ndim(x) and np.shape(x)[0] == len(tr.t) else x for x in tr])
    m = {k: np.asarray(v) for k, v in compute_metrics(type(part)(*[jnp.asarray(x) for x in part])).items()}
    out = {k: m[k] for k in ("rmse", "max_abs_error", "itae", "settling_time", "peak_torque", "chattering", "iae", "overshoot", "rms_torque")}
    last = tr.t >= tr.t[-1] - 1.0 + 1e-9
    out["max_abs_error_last_1s"] = np.abs(tr.e[last]).max(axis=0)
    out["diverged"] = bool(tr.diverged)
    out["diverged_time"] = float(tr.diverged_time) if tr.diverged else None
    out["diverged_joint"] = int(tr.diverged_joint) + 1 if tr.diverged else None
    out["metrics_window_s"] = float(tr.t[n - 1])
    return out


def _jsonable(d):
    import numpy as np

    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        v = d.tolist()
        return [None if (isinstance(x, float) and not np.isfinite(x)) else x for x in v] if d.ndim == 1 else v
    if isinstance(d, (np.floating, float)):
        return float(d) if np.isfinite(d) else None
    return d


def plot_mode(trajs, mode, outdir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    styles = {"NFSMC": ("tab:blue", "-"), "NCFPIDSMC": ("tab:red", "-"), "FPID": ("tab:green", "--")}

    def figure(field, ylabel, fname, keys, title, ref=False):
        fig, axes = plt.subplots(7, 1, figsize=(7.5, 11), sharex=True)
        for key in keys:
            tr = trajs[key]
            name = key.split("/")[0]
            n = len(tr.t)
            if tr.diverged:
                n = max(int(np.searchsorted(tr.t, tr.diverged_time)), 1)
            color, ls = styles[name]
            label = key.replace("/", ", ") + (f" (diverged at {tr.diverged_time:.3f} s, joint {int(tr.diverged_joint) + 1})" if tr.diverged else "")
            for j, ax in enumerate(axes):
                ax.plot(tr.t[:n], getattr(tr, field)[:n, j], color=color, ls=ls, lw=0.9, label=label if j == 0 else None)
                if tr.diverged:
                    ax.axvline(tr.diverged_time, color=color, ls=":", lw=0.8)
        if ref:
            tr = trajs[keys[0]]
            for j, ax in enumerate(axes):
                ax.plot(tr.t, tr.q_des[:, j], "k:", lw=0.9, label="reference sin(t)" if j == 0 else None)
        for j, ax in enumerate(axes):
            ax.set_ylabel(f"{ylabel}{j + 1}", fontsize=8)
            ax.tick_params(labelsize=7)
        axes[0].legend(fontsize=6, loc="upper right")
        axes[0].set_title(f"{title} [{mode} mode]", fontsize=9)
        axes[-1].set_xlabel("t [s]")
        fig.tight_layout()
        fig.savefig(os.path.join(outdir, fname), dpi=80)
        plt.close(fig)

    pair = ["NFSMC/no_disturbance", "NCFPIDSMC/no_disturbance"]
    figure("q", "θ", "fig3_positions.png", pair, "Fig 3: position tracking, NFSMC and NCFPIDSMC", ref=True)
    figure("e", "e", "fig4_errors.png", pair, "Fig 4: tracking error")
    figure("qd", "θ̇", "fig5_velocities.png", pair, "Fig 5: joint velocities")
    figure("u", "u", "fig6_torques.png", pair, "Fig 6: control torque")
    figure("e", "e", "fig7_noise.png", ["NCFPIDSMC/no_disturbance", "NCFPIDSMC/disturbance"],
           "Fig 7: NCFPIDSMC error without and with E(t) = 0.5 randn")
    figure("e", "e", "fpid_errors.png", ["FPID/no_disturbance", "FPID/disturbance"], "FPID error without and with E(t)")


def scenario_dict(mode, duration):
    import marse_jax as mj
    from marse_jax import references as RF

    plant, _ = _scenario_params()
    return {
        "reference": "sin(t) on every joint", "initial_state": "q = 0, qd = 0", "duration_s": duration,
        "gains": "paper (K_p 150, K_i 30, K_d 80, mu 1.5, alpha 30, lambda 15, K_s 25)",
        "options": mj.ControlOptions()._asdict(),
        "mode": mode,
        "step_s": 1e-3 if mode == "continuous" else 1.0 / CONTROL_RATE_HZ,
        "plant": "Table 3 arm + documented friction; no saturation, no backlash",
        "plant_integrator": "linearly implicit Euler (continuous)" if mode == "continuous" else f"RK4, {PLANT_SUBSTEPS} substeps per control period",
        "controller_rate_hz": None if mode == "continuous" else CONTROL_RATE_HZ,
        "disturbance": {"sigma": 0.5, "shared_across_joints": True, "seed": SEED, "held_per": "step / control period"},
        "workspace_violations": RF.workspace_violations(RF.sine(), plant, duration),
    }


def write_mode(outdir, mode, duration, trajs, entries, sweep=None, study=None):
    os.makedirs(outdir, exist_ok=True)
    plot_mode(trajs, mode, outdir)
    doc = {"scenario": scenario_dict(mode, duration), "mode": mode, "controllers": _jsonable(entries)}
    if study is not None:
        doc["step_study"] = _jsonable(study)
    if sweep is not None:
        doc["rate_sweep"] = {"controller": "NCFPIDSMC", "duration_s": SWEEP_DURATION_S, "memory_s": SWEEP_DURATION_S, "runs": sweep}
    with open(os.path.join(outdir, "metrics.json"), "w") as f:
        json.dump(doc, f, indent=1)
    return doc


def claims_readme(docs, duration) -> str:
    """The paper's statements, one by one, checked against the metrics of each mode."""
    import numpy as np

    def fmt(v):
        return "[" + ", ".join(f"{x:.3g}" if x is not None else "n/a" for x in v) + "]"

    lines = [
        "# The paper's simulation, reproduced in two loop modes",
        "",
        "Generated by `marse-reproduce --out results/paper` (`make paper`); every number below is read",
        "from `continuous/metrics.json` and `sampled/metrics.json` beside this file. Scenario: paper",
        f"gains, theta_d = sin(t), zero initial state, {duration:g} s, Table 3 arm with the documented friction",
        "(no saturation, no backlash), controller model = plant, disturbance E(t) = 0.5 randn (eq 38,",
        "one draw for all joints, as randn(1,1) reads) or none. Continuous mode: the law's part affine in",
        "the new error implicit, h = 1 ms. Sampled mode: 1 kHz controller, torque held, plant RK4 at 0.1 ms.",
        "",
        "Note: sin(t) leaves Table 1's workspace (joints 1, 2, 4 go negative, joint 6 above 20 deg); the",
        "paper ignores that and so does this reproduction (the arm has no joint limits here).",
        "",
        "The continuous mode's step (marse_jax/loop.py): the law's part affine in the new error (the K_p",
        "term and every Grünwald-Letnikov sum, with the reference) at t_{k+1}, implicit; everything",
        "evaluated explicitly at t_k: the sliding variable s(t_k) with its own GL sum over e_k, e_{k-1}, ...,",
        "K_s sign(s), lambda e^2 sign(e), the model M, C, G, F. First-order accurate; the step-size study",
        "below measures it. From the paper's initial state (e(0) = 0 but de/dt(0) = 1 rad/s) the D^{mu+1} e",
        "term of u_eq is an impulse at t = 0 (GL = Riemann-Liouville with zero history: D^2.5 of a ramp",
        "behaves like t^-1.5), so the first torque, and with it every peak-torque figure, grows like 1/h.",
        "",
        "Correction: this reproduction once reported that NCFPIDSMC does not converge and NFSMC diverges in",
        "the continuous mode. That was a bug in this code, not the paper: the surface's GL sum was aligned",
        "for the next, unknown sample, so the s in K_s sign(s) was s at no instant (offline, s_code - s(t_k)",
        "= -alpha h^(1-mu) de/dt: positive velocity feedback). The numbers below are from the corrected code;",
        "tests/test_loop_oracle.py holds the logged s and u to eqs 6 and 22-24 at every step, and an",
        "independent NumPy/MuJoCo implementation of the same scenario gives the same NCFPIDSMC errors",
        "(RMSE per joint within 2 % at h = 1 ms).",
        "",
    ]
    for mode, doc in docs.items():
        c = doc["controllers"]
        g = lambda k, f: c[k][f]
        lines += [f"## {mode} mode", "", "| run | diverged | RMSE per joint [rad] | max abs e, last 1 s [rad] | peak torque [N m] |",
                  "| --- | --- | --- | --- | --- |"]
        for k, v in c.items():
            div = f"yes, t = {v['diverged_time']:.4f} s, joint {v['diverged_joint']}" if v["diverged"] else "no"
            lines.append(f"| {k} | {div} | {fmt(v['rmse'])} | {fmt(v['max_abs_error_last_1s']) if not v['diverged'] else 'n/a'} | {fmt(v['peak_torque'])} |")
        lines.append("")
        nc, nf, fp = "NCFPIDSMC/no_disturbance", "NFSMC/no_disturbance", "FPID/no_disturbance"
        ncd, fpd = "NCFPIDSMC/disturbance", "FPID/disturbance"
        any_div = lambda ks: any(c[k]["diverged"] for k in ks)

        def verdict(cond):
            return "**holds**" if cond else "**does not hold**"

        claims = []
        if any_div([nc, nf]):
            claims.append(("NCFPIDSMC tracks better than NFSMC (Fig 3)", "cannot be judged: " + ", ".join(k for k in (nc, nf) if c[k]["diverged"]) + " diverged"))
        else:
            better = np.mean(g(nc, "rmse")) < np.mean(g(nf, "rmse"))
            claims.append(("NCFPIDSMC tracks better than NFSMC (Fig 3)", f"{verdict(better)}: mean RMSE {np.mean(g(nc, 'rmse')):.3g} vs {np.mean(g(nf, 'rmse')):.3g} rad"))
        study = doc.get("step_study")
        for k, nm in ((nc, "NCFPIDSMC"), (nf, "NFSMC")):
            if c[k]["diverged"]:
                claims.append((f"{nm}: tracking error converges to zero (Fig 4)", f"**does not hold**: diverged at t = {c[k]['diverged_time']:.4f} s (joint {c[k]['diverged_joint']})"))
            else:
                m = max(g(k, "max_abs_error_last_1s"))
                text = f"{verdict(m < 1e-2)}: max |e| over the last second {m:.3g} rad (criterion < 0.01 rad)"
                if study:
                    runs = study["controllers"][nm]["runs"]
                    text += ("; at h = " + ", ".join(f"{r['h_s'] * 1e3:g}" for r in runs) + " ms: " +
                             ", ".join("diverged" if r["diverged"] else f"{max(r['max_abs_error_last_1s']):.2g}" for r in runs) + " rad")
                claims.append((f"{nm}: tracking error converges to zero (Fig 4)", text))
        if not c[nc]["diverged"]:
            ov = max(g(nc, "overshoot"))
            if ov == 0 and max(g(nc, "max_abs_error_last_1s")) > 1e-2:
                claims.append(("NCFPIDSMC: overshoot close to zero (Fig 4)", "**not meaningful**: the error never changes sign because the joints never reach the reference"))
            else:
                claims.append(("NCFPIDSMC: overshoot close to zero (Fig 4)", f"{verdict(ov < 1e-2)}: largest |e| after the error first changes sign {ov:.3g} rad"))
            pk = g(nc, "peak_torque")
            claims.append(("NCFPIDSMC: control input bounded (Fig 6)", f"peak torque per joint {fmt(pk)} N m: bounded in this run, but far beyond any exoskeleton motor where it exceeds ~100 N m" if max(pk) > 100 else f"**holds**: peak torque {fmt(pk)} N m"))
        if not any_div([nc, ncd]):
            ratio = np.mean(g(ncd, "rmse")) / np.mean(g(nc, "rmse"))
            claims.append(("NCFPIDSMC suppresses the random noise (Fig 7)", f"{verdict(ratio < 1.1)}: mean RMSE with E(t) / without = {ratio:.3g}"))
        else:
            claims.append(("NCFPIDSMC suppresses the random noise (Fig 7)", "**does not hold**: a NCFPIDSMC run diverged"))
        if not any_div([fp, fpd, nc, ncd]):
            rf = np.mean(g(fpd, "rmse")) / np.mean(g(fp, "rmse"))
            rn = np.mean(g(ncd, "rmse")) / np.mean(g(nc, "rmse"))
            claims.append(("FPID is not robust against disturbances; NCFPIDSMC is (abstract)", f"{verdict(rf > rn)}: RMSE ratio with/without E(t): FPID {rf:.3g}, NCFPIDSMC {rn:.3g}"))
        lines += ["| the paper says | here |", "| --- | --- |"] + [f"| {a} | {b} |" for a, b in claims] + [""]
        if study:
            lines += [f"Step-size study (continuous mode, no disturbance, {study['duration_s']:g} s; `step_study` in "
                      "`continuous/metrics.json`):", "",
                      "| controller | h [ms] | RMSE per joint [rad] | max abs e, last 1 s [rad] | peak torque, max over joints [N m] |",
                      "| --- | --- | --- | --- | --- |"]
            for nm, st in study["controllers"].items():
                for r in st["runs"]:
                    if r["diverged"]:
                        lines.append(f"| {nm} | {r['h_s'] * 1e3:g} | diverged at t = {r['diverged_time']:.4f} s (joint {r['diverged_joint']}) | | |")
                    else:
                        lines.append(f"| {nm} | {r['h_s'] * 1e3:g} | {fmt(r['rmse'])} | {fmt(r['max_abs_error_last_1s'])} | {max(r['peak_torque']):.3g} |")
            lines += ["", "Convergence in h: the largest difference of the joint angles between successive steps (on the "
                      "2 ms grid) and the observed order log2(d(h, h/2) / d(h/2, h/4)):", "",
                      "| controller | " + " | ".join(f"d({d['h_s'] * 1e3:g}, {d['h2_s'] * 1e3:g} ms) [rad]" for d in next(iter(study["controllers"].values()))["max_q_difference"])
                      + " | observed orders |", "| --- |" + " --- |" * (len(study["h_s"]))]
            for nm, st in study["controllers"].items():
                ds = " | ".join("n/a" if d["rad"] is None else f"{d['rad']:.2g}" for d in st["max_q_difference"])
                os_ = ", ".join("n/a" if o is None else f"{o:.2f}" for o in st["observed_order"])
                lines.append(f"| {nm} | {ds} | {os_} |")
            lines.append("")
            for nm, st in study["controllers"].items():
                runs = [r for r in st["runs"] if not r["diverged"]]
                if len(runs) < len(st["runs"]):
                    lines.append(f"- {nm}: diverged at some step (table above).")
                    continue
                worst = max(max(r["max_abs_error_last_1s"]) for r in runs)
                orders = [o for o in st["observed_order"] if o is not None]
                if orders and min(orders) > 0.5:
                    lines.append(f"- {nm}: converges in h (observed order {min(orders):.2f}-{max(orders):.2f}); "
                                 f"max |e| over the last second at most {worst:.2g} rad at any step.")
                else:
                    ds = [d["rad"] for d in st["max_q_difference"]]
                    lines.append(f"- {nm}: the joint angles at successive steps differ by {min(ds):.2g}-{max(ds):.2g} rad, "
                                 f"not shrinking with h (the sliding motion's fine structure depends on the step); "
                                 f"max |e| over the last second at most {worst:.2g} rad at any step.")
            lines.append("")
        if "rate_sweep" in doc:
            rs = doc["rate_sweep"]["runs"]
            lines += [f"Controller-rate sweep (NCFPIDSMC, paper gains, {SWEEP_DURATION_S} s runs, GL memory {SWEEP_DURATION_S} s):", "",
                      "| rate [Hz] | diverged | after samples | joint |", "| --- | --- | --- | --- |"]
            lines += [f"| {r['rate_hz']:.0f} | {'yes' if r['diverged'] else 'no'} | {r['diverged_after_samples']} | {r['diverged_joint']} |" for r in rs]
            lines += ["", "Why no rate helps: the newest sample enters the law with weight alpha mu T^-(mu+1) M (u_eq) and",
                      "K_d T^-mu (FPID); a held torque over one period moves the joint by T^2 M^-1 times it, so the",
                      "loop gain of the u_eq term alone is alpha mu T^(1-mu) = 45 T^-0.5, > 2 at every T < 500 s, and it",
                      "grows as the rate grows. The paper's law can only be run as the continuous-time idealisation.", ""]
    return "\n".join(lines) + "\n"


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/paper", help="output folder (default results/paper)")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists and is not empty")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds (default 10; the paper gives none)")
    ap.add_argument("--mode", choices=["both", "continuous", "sampled"], default="both")
    ap.add_argument("--no-step-study", action="store_true",
                    help="skip the continuous mode's step-size study (h = 2, 1, 0.5, 0.25 ms; ~5 min on 2 CPU cores)")
    ap.add_argument("--backend", choices=["native", "mjx"], default="native",
                    help="plant dynamics: our Newton-Euler (default) or MuJoCo MJX on the same MJCF")
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.duration <= 600):
        ap.error(f"--duration must be in (0, 600] s, got {args.duration}")
    from marse_jax.outputs import OutputError, check_folder, staged_folder

    try:
        check_folder(args.out, "--out", args.force)
    except OutputError as exc:
        print(f"marse-reproduce: {exc}", file=sys.stderr)
        raise SystemExit(2)
    import jax

    jax.config.update("jax_enable_x64", True)
    modes = ["continuous", "sampled"] if args.mode == "both" else [args.mode]
    results = {m: run_mode(m, args.duration, backend=args.backend) for m in modes}
    sweep = rate_sweep() if "sampled" in modes else None
    study = step_study(args.duration) if "continuous" in modes and not args.no_step_study else None
    with staged_folder(args.out) as tmp:  # built beside --out, moved into place in one rename
        docs = {}
        for m in modes:
            sub = os.path.join(tmp, m) if args.mode == "both" else tmp
            docs[m] = write_mode(sub, m, args.duration, *results[m], sweep=sweep if m == "sampled" else None,
                                 study=study if m == "continuous" else None)
        if args.mode == "both":
            with open(os.path.join(tmp, "README.md"), "w") as f:
                f.write(claims_readme(docs, args.duration))
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
