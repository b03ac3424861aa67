"""marse-study's statistics and the paper's claims: per-draw metrics reduced to summary rows, spreads
over tuning seeds, and each claim's verdict (a difference smaller than the spread over tuning seeds is
a tie).
"""
from __future__ import annotations

import numpy as np


def scalar_metrics(res) -> dict:
    """Per-draw scalars of marse-mc's per-joint metrics (the draws that did not diverge): RMSE
    averaged over the joints, the largest peak torque, the RMS torque over joints and time, the
    chattering (total variation of u per second) summed over the joints."""
    ok = ~res["diverged"].astype(bool)
    return {"rmse": res["rmse"][ok].mean(1), "peak_torque": res["peak_torque"][ok].max(1),
            "rms_torque": np.sqrt((res["rms_torque"][ok] ** 2).mean(1)), "chattering": res["chattering"][ok].sum(1)}


def row(res) -> dict:
    """One (controller, seed, set) entry of summary.json from marse-mc's per-draw metrics."""
    div = res["diverged"].astype(bool)
    out = {"n": int(div.size), "diverged": int(div.sum())}
    if div.any():
        out["divergence"] = {"first_time_s": float(res["diverged_time"][div].min()),
                             "joint_counts": {str(int(j) + 1): int((res["diverged_joint"][div] == j).sum()) for j in np.unique(res["diverged_joint"][div])}}
    if div.all():
        return out
    m = scalar_metrics(res)
    r = m["rmse"]
    out["rmse"] = {"mean": float(r.mean()), "p50": float(np.percentile(r, 50)), "p95": float(np.percentile(r, 95)), "max": float(r.max()),
                   "sem": float(r.std(ddof=1) / np.sqrt(r.size)) if r.size > 1 else None}  # None: JSON null, never NaN
    out["rmse_per_joint"] = res["rmse"][~div].mean(0).tolist()
    for k in ("peak_torque", "rms_torque", "chattering"):
        out[k] = {"mean": float(m[k].mean()), "max": float(m[k].max())}
    return out


def spread(entry: dict, set_name: str, metric: str = "rmse") -> float:
    """The range over tuning seeds of a controller's mean ``metric`` on a set (seeds whose draws all
    diverged left out)."""
    vals = [r[set_name][metric]["mean"] for r in entry["seeds"].values() if metric in r[set_name]]
    return float(max(vals) - min(vals)) if vals else float("nan")


def ratio(entry: dict, set_name: str) -> tuple:
    """(best seed's, spread over seeds of) mean RMSE on ``set_name`` / mean RMSE on the nominal set
    (inf where every draw of a set diverged; the spread over the seeds with a finite ratio)."""
    def one(r):
        return r[set_name]["rmse"]["mean"] / r["nominal"]["rmse"]["mean"] if "rmse" in r[set_name] and "rmse" in r["nominal"] else float("inf")

    vals = [v for v in (one(r) for r in entry["seeds"].values()) if np.isfinite(v)]
    return one(best_rows(entry)), float(max(vals) - min(vals)) if vals else float("nan")


def versus(a: float, sa: float, b: float, sb: float, da: int = 0, db: int = 0) -> str:
    """"lower", "higher" or "tie": a against b. A law with fewer diverged draws (da, db) is lower
    whatever its mean (a mean is over the draws that did not diverge); else a tie when the
    difference is within the larger spread over tuning seeds (a nan spread counts as 0)."""
    if da != db:
        return "lower" if da < db else "higher"
    if not (np.isfinite(a) and np.isfinite(b)):
        return "lower" if np.isfinite(a) else "higher" if np.isfinite(b) else "tie"
    tol = max([x for x in (sa, sb) if np.isfinite(x)], default=0.0)
    if abs(a - b) <= tol:
        return "tie"
    return "lower" if a < b else "higher"


def _diverged(entry, set_name):
    return best_rows(entry)[set_name]["diverged"]


def best_rows(entry: dict) -> dict:
    """{set: row} of a controller's selected gains (a tuning seed's, or the initial ones)."""
    b = str(entry["best_seed"])
    return entry["initial"] if b == "initial" else entry["seeds"][b]


def _value(entry, set_name, metric="rmse"):
    r = best_rows(entry)[set_name]
    return r[metric]["mean"] if metric in r else float("inf")


def _pair(C, set_name, a, b, metric="rmse"):
    va, vb = _value(C[a], set_name, metric), _value(C[b], set_name, metric)
    return versus(va, spread(C[a], set_name, metric), vb, spread(C[b], set_name, metric), _diverged(C[a], set_name), _diverged(C[b], set_name)), va, vb


def _verdict(outcomes, want):
    """supported: every outcome is ``want`` ("not higher": lower or tie); refuted: every outcome
    is the opposite ("higher"); else tie (all ties) or mixed."""
    if want == "not higher":
        return "refuted" if all(o == "higher" for o in outcomes) else "mixed" if "higher" in outcomes else "supported"
    opposite = {"lower": "higher", "higher": "lower"}[want]
    if all(o == want for o in outcomes):
        return "supported"
    if all(o == opposite for o in outcomes):
        return "refuted"
    if all(o == "tie" for o in outcomes):
        return "tie"
    return "mixed"


def claims(summary: dict) -> list:
    """The paper's claims, each checked on the study's numbers: {"claim", "source", "verdict", "evidence"}."""
    C = summary["controllers"]
    sets = list(summary["sets"])
    stress = [s for s in sets if s != "nominal"]
    out = []

    def fmt(v):
        return f"{v:.3g}" if np.isfinite(v) else "all diverged"

    def div(name, s):
        d = _diverged(C[name], s)
        return f" ({d} diverged)" if d else ""

    def pair_claim(claim, source, a, b, want, set_names, metric="rmse", unit="mean RMSE"):
        if a not in C or b not in C:
            return
        res = [_pair(C, s, a, b, metric) for s in set_names]
        ev = "; ".join(f"{s}: {a} {fmt(va)}{div(a, s)} vs {b} {fmt(vb)}{div(b, s)} ({o if o == 'tie' else a + ' ' + o})"
                       for s, (o, va, vb) in zip(set_names, res))
        out.append({"claim": claim, "source": source, "verdict": _verdict([r[0] for r in res], want), "evidence": f"{unit}: {ev}"})

    def robust_claim(claim, source, a, b):
        if a not in C or b not in C or not stress:
            return
        res, parts = [], []
        for s in stress:
            (ra, sa), (rb, sb) = ratio(C[a], s), ratio(C[b], s)
            o = versus(ra, sa, rb, sb, _diverged(C[a], s), _diverged(C[b], s))
            res.append(o)
            parts.append(f"{s}: {a} x{fmt(ra)}{div(a, s)} vs {b} x{fmt(rb)}{div(b, s)} ({o if o == 'tie' else a + ' ' + o})")
        out.append({"claim": claim, "source": source, "verdict": _verdict(res, "lower"),
                    "evidence": "mean RMSE on the stress set / on the nominal set (a law with fewer diverged draws counts as lower): " + "; ".join(parts)})

    pair_claim("NCFPIDSMC tracks better than NFSMC", "Fig 3, abstract", "NCFPIDSMC", "NFSMC", "lower", sets)
    pair_claim("NCFPIDSMC keeps the high tracking of FPID (not worse)", "abstract", "NCFPIDSMC", "FPID", "not higher", sets)
    robust_claim("NCFPIDSMC is robust where FPID is not (smaller growth of the error outside the tuning ranges)", "abstract", "NCFPIDSMC", "FPID")
    robust_claim("NFSMC is robust against disturbances and model uncertainty (more than FPID)", "abstract", "NFSMC", "FPID")
    pair_claim("Adding FPID to NFSMC reduces chattering", "Robustness testing", "NCFPIDSMC", "NFSMC", "lower", sets, "chattering",
               "chattering (N m/s, summed over joints)")
    pair_claim("FPID tracks better than the conventional PID", "Novel compound fractional PID sliding mode control", "FPID", "PID", "lower", sets)
    robust_claim("Fractional SMC is more robust than conventional SMC", "Introduction", "NFSMC", "SMC")
    if "NCFPIDSMC" in C and len(C) > 1:
        for s in sets:
            others = [n for n in C if n != "NCFPIDSMC"]
            res = [_pair(C, s, "NCFPIDSMC", n)[0] for n in others]
            order = sorted(C, key=lambda n: (_diverged(C[n], s), _value(C[n], s)))  # fewer diverged draws first
            verdict = "supported" if all(r == "lower" for r in res) else "tie" if all(r in ("lower", "tie") for r in res) else "refuted"
            ev = ", ".join(f"{n} {fmt(_value(C[n], s))}{div(n, s)}" for n in order)
            out.append({"claim": f"Once every law is tuned alike, NCFPIDSMC tracks best ({s})", "source": "the study's question",
                        "verdict": verdict, "evidence": f"mean RMSE, best first: {ev}; best: {order[0]}"})
    return out


