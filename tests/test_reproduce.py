"""`marse-reproduce`: its output schema, its claims against its own metrics, and the committed results."""
import json
import math
import os

import pytest

from marse_jax import reproduce

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "results", "paper")


def _finite(x):
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return x is None or isinstance(x, (bool, str)) or math.isfinite(x)


def test_short_run_writes_schema_without_nan(tmp_path):
    out = tmp_path / "paper"
    reproduce.main(["--out", str(out), "--duration", "0.05", "--mode", "continuous"])
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["mode"] == "continuous"
    assert set(doc["controllers"]) == {f"{c}/{k}" for c in reproduce.CONTROLLER_NAMES for k, _ in reproduce.CASES}
    for entry in doc["controllers"].values():
        for key in ("rmse", "max_abs_error", "itae", "settling_time", "peak_torque", "chattering"):
            assert len(entry[key]) == 7 and _finite(entry[key]), key
        assert isinstance(entry["diverged"], bool)
    for fig in ("fig3_positions.png", "fig4_errors.png", "fig5_velocities.png", "fig6_torques.png", "fig7_noise.png"):
        assert (out / fig).stat().st_size > 1000
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".reproduce-")], "temporary folder left behind"


def test_bad_duration_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        reproduce.main(["--out", str(tmp_path / "x"), "--duration", "-1"])
    assert not (tmp_path / "x").exists()


@pytest.mark.skipif(not os.path.exists(os.path.join(PAPER, "README.md")), reason="results/paper not generated")
def test_committed_readme_matches_committed_metrics():
    docs = {}
    for mode in ("continuous", "sampled"):
        with open(os.path.join(PAPER, mode, "metrics.json")) as f:
            docs[mode] = json.load(f)
    duration = docs["continuous"]["scenario"]["duration_s"]
    with open(os.path.join(PAPER, "README.md")) as f:
        assert f.read() == reproduce.claims_readme(docs, duration), "results/paper/README.md is stale: run `make paper`"
