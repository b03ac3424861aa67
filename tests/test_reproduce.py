"""`marse-reproduce`: its output schema, its claims against its own metrics, and the committed results."""
import json
import math
import os

import pytest

from marse_jax.cli import reproduce

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "results", "paper")


def _finite(x):
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return x is None or isinstance(x, (bool, str)) or math.isfinite(x)


def test_short_run_writes_schema_without_nan(tmp_path):
    out = tmp_path / "paper"
    reproduce.main(["--out", str(out), "--duration", "0.05", "--mode", "continuous", "--no-step-study"])
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["mode"] == "continuous"
    assert set(doc["controllers"]) == {f"{c}/{k}" for c in reproduce.CONTROLLER_NAMES for k, _ in reproduce.CASES}
    for entry in doc["controllers"].values():
        for key in ("rmse", "max_abs_error", "itae", "settling_time", "peak_torque", "chattering"):
            assert len(entry[key]) == 7 and _finite(entry[key]), key
        assert isinstance(entry["diverged"], bool)
    for fig in ("fig3_positions.png", "fig4_errors.png", "fig5_velocities.png", "fig6_torques.png", "fig7_noise.png"):
        assert (out / fig).stat().st_size > 1000
    assert not [p for p in os.listdir(tmp_path) if ".staging-" in p], "temporary folder left behind"


def test_an_existing_folder_is_kept_unless_forced_and_bad_paths_are_refused_before_the_work(tmp_path, capsys):
    mine = tmp_path / "mine"
    (mine / "sampled").mkdir(parents=True)
    (mine / "README.md").write_text("my notes")
    (mine / "sampled" / "keep.txt").write_text("my data")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for out in (mine, a_file, a_file / "sub"):
        with pytest.raises(SystemExit) as exc:
            reproduce.main(["--out", str(out), "--duration", "0.01", "--mode", "continuous", "--no-step-study"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0], err
    assert (mine / "README.md").read_text() == "my notes" and (mine / "sampled" / "keep.txt").read_text() == "my data"
    assert a_file.read_text() == "x"
    assert sorted(os.listdir(tmp_path)) == ["a_file", "mine"]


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


@pytest.mark.slow  # (~40 s: 10 s of simulation in NumPy and in marse_jax)
def test_continuous_paper_run_agrees_with_an_independent_implementation():
    """The verdict of the reproduction rests on the continuous mode at the paper's gains; an
    implementation written without this code (tests/independent_paper.py: NumPy + C MuJoCo, its own
    GL sums, trapezoid integral, theta_dd_d at t_k) gives the same NCFPIDSMC tracking, and NFSMC
    bounded with errors of the same size. The two schemes differ at O(h), hence the tolerances."""
    import jax
    import numpy as np

    import marse_jax as mj
    from marse_jax import references as RF

    from independent_paper import simulate

    jax.config.update("jax_enable_x64", True)
    plant, nominal = reproduce._scenario_params()
    xml = mj.to_mjcf(plant)
    for name in ("NCFPIDSMC", "NFSMC"):
        ref, _, _ = simulate(name, 1e-3, xml)
        tr = mj.rollout(plant, nominal, mj.get_controller(name), mj.paper_gains(), RF.sine(), 10.0,
                        cfg=mj.LoopConfig(mode="continuous", h=1e-3))
        assert ref["bounded"] and not bool(tr.diverged), name
        rmse = np.sqrt(np.mean(np.asarray(tr.e) ** 2, axis=0))
        if name == "NCFPIDSMC":  # converged: per joint within 5 %
            np.testing.assert_allclose(rmse, ref["rmse"], rtol=0.05, err_msg=name)
        else:  # not converged in h (its error shrinks like h): the same size on average
            assert abs(np.mean(rmse) / np.mean(ref["rmse"]) - 1) < 0.3, (rmse, ref["rmse"])
