"""Monte-Carlo robustness of a gain set: a scenario's indexed draws, rolled out in chunks over every device.

    sc = make_scenario(cfg)                                   # marse_jax.scenario
    res, d, timing = run(sc, gains, n=256, seed=0, chunk_per_device=64)
    summary = summarize(res, d, sc)

Draw i comes from ``fold_in(PRNGKey(seed), i)`` (:func:`marse_jax.draws.sample_indexed`: the
Monte-Carlo stream of :mod:`marse_jax.streams`), so a draw does not depend on chunking or sharding;
the rollouts and scores are :mod:`marse_jax.evaluation`'s. ``marse-mc`` (marse_jax/cli/mc.py) is
the command.
"""
from __future__ import annotations

import os
import sys
import time

import jax
import numpy as np

from . import draws as D
from . import evaluation as E
from . import streams


def draws_of(sc, seed: int, index) -> D.Draws:
    """The Monte-Carlo draws ``index`` of ``seed``."""
    return D.sample_indexed(streams.monte_carlo_key(seed), np.asarray(index), sc)


def run(sc, gains, n: int, seed: int, chunk_per_device: int, progress=True, fn=None):
    """Per-draw scores of n draws of ``gains`` as NumPy arrays, the draws, and timing. Chunks of
    chunk_per_device x devices; ``fn``: :func:`marse_jax.evaluation.make_batch` of ``sc`` (compiled
    once for several gain sets; default: made here)."""
    n_dev = jax.device_count()
    C = max(1, chunk_per_device) * n_dev
    C = min(C, -(-n // n_dev) * n_dev)
    fn = fn or E.make_batch(sc)
    results, t_compile, t0 = [], None, time.perf_counter()
    n_chunks = -(-n // C)
    for c in range(n_chunks):
        idx = np.arange(c * C, (c + 1) * C) % n  # the last chunk wraps around; the extra rows are dropped
        tc = time.perf_counter()
        out = E.evaluate(sc, gains, draws_of(sc, seed, idx), fn)
        if t_compile is None:
            t_compile = t_first = time.perf_counter() - tc  # compile + first chunk
        keep = (c + 1) * C <= n and C or n - c * C
        results.append(jax.tree.map(lambda x: x[:keep], out))
        if progress:
            done = min(n, (c + 1) * C)
            el = time.perf_counter() - t0
            per = (el - t_first) / max(1, c) if c else el
            left = per * (n_chunks - c - 1)
            bar = "#" * int(30 * done / n)
            print(f"\r[{bar:<30}] {done}/{n} draws  {el:6.1f} s  ~{left:.0f} s left", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    wall = time.perf_counter() - t0
    res = jax.tree.map(lambda *xs: np.concatenate(xs), *results)
    d = jax.tree.map(np.asarray, draws_of(sc, seed, np.arange(n)))
    timing = {"wall_s": wall, "first_chunk_s (includes compile)": t_compile, "chunks": n_chunks, "chunk": C, "devices": n_dev,
              "draws_per_s_after_first_chunk": (n - C) / (wall - t_compile) if n_chunks > 1 else None}
    return res, d, timing


def _stats(x):
    if x.shape[0] == 0:
        return None
    return {"mean": x.mean(0).tolist(), "p50": np.percentile(x, 50, axis=0).tolist(),
            "p95": np.percentile(x, 95, axis=0).tolist(), "max": x.max(0).tolist()}


def summarize(res, d: D.Draws, sc, n_bins=8, n_worst=5):
    """Statistics over the draws that did not diverge, the divergences (when, which joint), the
    divergence rate against the disturbance level, and the worst draws."""
    div = res["diverged"].astype(bool)
    ok = ~div
    summary = {"n": int(div.size), "diverged": int(div.sum())}
    for k in E.METRICS + ("cost",):
        summary[k] = _stats(res[k][ok])
    if div.any():
        t = res["diverged_time"][div]
        j = res["diverged_joint"][div]
        summary["divergence"] = {"first_time_s": {"min": float(t.min()), "p50": float(np.median(t))},
                                 "joint_counts": {str(int(q) + 1): int((j == q).sum()) for q in np.unique(j)}}
    lo, hi = sc.disturbance_sigma
    edges = np.linspace(lo, hi, n_bins + 1)
    b = np.clip(np.digitize(d.disturbance_sigma, edges) - 1, 0, n_bins - 1)
    summary["divergence_by_disturbance_sigma"] = [{"disturbance_sigma": [float(edges[i]), float(edges[i + 1])], "n": int((b == i).sum()),
                                                   "diverged": int(div[b == i].sum())} for i in range(n_bins)]
    score = np.where(div, np.inf, res["rmse"].mean(1))
    worst = np.argsort(-score)[:n_worst]
    summary["worst"] = [{"draw": int(i), "diverged": bool(div[i]), "mean_rmse": None if div[i] else float(score[i]),
                         "body_mass": float(d.body_mass[i]), "friction_scale": float(d.friction_scale[i]),
                         "disturbance_sigma": float(d.disturbance_sigma[i]), "model_error": float(d.model_error[i]),
                         **({"diverged_time_s": float(res["diverged_time"][i]), "diverged_joint": int(res["diverged_joint"][i]) + 1} if div[i] else {})}
                        for i in worst]
    return summary


def trajectories(sc, gains, seed: int, indices):
    """(draws, trajectories) of the draws ``indices`` of a run, re-run for their whole trajectories
    (the same rollouts as :func:`run`'s), stacked."""
    d = draws_of(sc, seed, indices)
    plant, nominal = D.plants(sc, d, E.drawn_plants(sc))
    models = E.mjx_models(sc, D.plants(sc, d, drawn=False)[0]) if sc.backend == "mjx" else None

    def one(dd, p, nm, mm):
        return E.rollout(sc, gains, p, nm, dd.key, dd.disturbance_sigma, mjx_model=mm)

    axes = (0, 0, 0 if sc.model_error else None, None if models is None else 0)
    return d, jax.jit(jax.vmap(one, in_axes=axes))(d, plant, nominal, models)


def chunk_memory(chunk: int, duration: float, control_rate: float, memory_s: float, dtype: str, n_joints: int = 7) -> tuple:
    """(bytes a chunk of rollouts needs, bytes this machine has): the chunk's trajectories (t, q, qd,
    q_des, e, u, s: 1 + 6 n numbers a step for n joints) and its GL history (8 n numbers per sample)."""
    width = 8 if dtype == "float64" else 4
    need = chunk * (duration * control_rate * (1 + 6 * n_joints) + n_joints * 8 * memory_s * control_rate) * width
    return need, os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
