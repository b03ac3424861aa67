"""marse-study: the pipeline on a tiny setting (not its conclusions), its comparisons by their
definitions, and bad input refused before any work."""
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from tuning import study as S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

QUICK = f"""
[study]
tuning = "{os.path.join(ROOT, 'configs', 'default.toml')}"
controllers = ["PID", "SMC"]
tuning_seeds = [0, 1]
validation_draws = 4
test_draws = 6
test_draws_gpu = 6
stress_draws = 6
stress_draws_gpu = 6
seed = 3
chunk = 3

[init]
PID = "tune_init_pid.toml"
SMC = "tune_init_smc.toml"

[stress.model_error]
model_error = 0.3
"""
QUICK_SETTINGS = ["train.steps=2", "train.seeds=2", "scenario.duration=0.3"]


def _env():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1"
    return dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")


def _cli(module, *args):
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)


def test_the_study_pipeline_on_a_tiny_setting(tmp_path):
    """One run of the quick setting (~1.5 min; one test, so that parallel workers do not each run
    it), then every check of its outputs."""
    (tmp_path / "study.toml").write_text(QUICK)
    out = tmp_path / "out"
    p = _cli("marse_jax.cli.study", "--config", str(tmp_path / "study.toml"), "--out", str(out), "--quiet", "--set", *QUICK_SETTINGS)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    _check_outputs_and_the_best_validation_seed(out, summary)
    _check_marse_mc_reproduces_its_rows(out, summary, tmp_path)
    _check_report_is_regenerated_from_the_summary(out, tmp_path)
    _check_an_existing_output_folder_is_not_replaced_without_force(tmp_path, out)


def _check_outputs_and_the_best_validation_seed(out, summary):
    for f in ("README.md", "scenario.toml", "gains/PID.toml", "gains/SMC.toml", "tuning/PID.toml", "tuning/SMC.toml",
              "rmse_per_joint.png", "pareto.png", "worst.png"):
        assert (out / f).is_file(), f
    from marse_jax.config import load_gain_file

    readme = (out / "README.md").read_text()
    for name, e in summary["controllers"].items():
        costs = {s: e["validation"][s]["cost_mean"] for s in ("0", "1", "initial")}
        assert str(e["best_seed"]) == min(costs, key=costs.get)
        ctrl, table = load_gain_file(str(out / "gains" / f"{name}.toml"))
        assert ctrl == name
        for k in ("kp", "ki", "kd", "lam", "ks"):
            np.testing.assert_allclose(np.broadcast_to(table[k], 7), e["gains"][str(e["best_seed"])][k], rtol=1e-15)
        assert e["n"] == 6 and set(e["stress"]) == {"model_error"} and e["stress"]["model_error"]["n"] == 6
        assert f"| {name} | {e['diverged']} / 6 | {e['rmse']['mean']:.3g} |" in readme
        # the spread is the range of the seeds' means
        means = [e["seeds"][s]["nominal"]["rmse"]["mean"] for s in ("0", "1")]
        assert S.spread(e, "nominal") == pytest.approx(max(means) - min(means))
    # PID has no model: the nominal model's mass error cannot change its rollouts
    pid = summary["controllers"]["PID"]
    assert pid["stress"]["model_error"]["rmse"]["mean"] == pytest.approx(pid["rmse"]["mean"], rel=1e-12)


def _check_marse_mc_reproduces_its_rows(out, summary, tmp_path):
    """The README's reproduction: marse-mc with scenario.toml and a gain file gives the study's row
    on the study's draws (exactly: the same rollouts), and on other draws a mean within 3 standard
    errors of the difference."""
    for name, seed, exact in (("SMC", 3, True), ("PID", 4, False)):
        row = summary["controllers"][name]
        p = _cli("marse_jax.cli.mc", "--config", str(out / "scenario.toml"), "--gains", str(out / "gains" / f"{name}.toml"),
                 "--seeds", "6", "--seed", str(seed), "--chunk", "3", "--no-plots", "--quiet", "--out", str(tmp_path / name))
        assert p.returncode == 0, p.stderr[-3000:]
        m = S.scalar_metrics(dict(np.load(tmp_path / name / "draws.npz")))
        if exact:
            np.testing.assert_allclose(m["rmse"].mean(), row["rmse"]["mean"], rtol=1e-9)
            np.testing.assert_allclose(m["chattering"].mean(), row["chattering"]["mean"], rtol=1e-9)
        else:
            sem = m["rmse"].std(ddof=1) / np.sqrt(m["rmse"].size)
            assert abs(m["rmse"].mean() - row["rmse"]["mean"]) <= 3 * np.hypot(sem, row["rmse"]["sem"])


def _check_report_is_regenerated_from_the_summary(out, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "summary.json").write_text((out / "summary.json").read_text())
    p = _cli("marse_jax.cli.study", "--report", str(copy))
    assert p.returncode == 0, p.stderr[-2000:]
    assert (copy / "README.md").read_text() == (out / "README.md").read_text()


def _entry(best, seeds_rmse, nominal=None, chattering=1.0):
    """A controller's summary entry: mean RMSE per seed on each set (dict set -> list over seeds 0..)."""
    seeds = {}
    for i in range(len(next(iter(seeds_rmse.values())))):
        seeds[str(i)] = {s: {"rmse": {"mean": v[i]}, "chattering": {"mean": chattering}, "diverged": 0} for s, v in seeds_rmse.items()}
    return {"best_seed": best, "seeds": seeds}


def test_versus_is_a_tie_within_the_spread_over_seeds():
    assert S.versus(1.0, 0.1, 1.05, 0.0) == "tie"
    assert S.versus(1.0, 0.01, 1.05, 0.02) == "lower"
    assert S.versus(1.2, 0.01, 1.05, 0.02) == "higher"
    assert S.versus(float("inf"), 0.0, 1.0, 0.0) == "higher"  # every draw diverged: worse than any finite error
    assert S.versus(0.5, 0.0, 1.0, 0.0, da=3, db=0) == "higher"  # fewer diverged draws wins whatever the mean
    assert S.versus(1.0, float("nan"), 1.05, 0.01) == "lower"  # a nan spread counts as 0, in either order
    assert S.versus(1.05, 0.01, 1.0, float("nan")) == "higher"
    assert S.versus(1.0, float("nan"), 1.005, 0.01) == S.versus(1.005, 0.01, 1.0, float("nan")) == "tie"


def test_claims_follow_their_definitions():
    # NCFPIDSMC clearly better than NFSMC on both sets, tied with FPID on the nominal set (within
    # FPID's spread), and its error grows less on the stress set than FPID's
    C = {
        "NCFPIDSMC": _entry(0, {"nominal": [1.0, 1.1], "hard": [1.2, 1.3]}, chattering=5.0),
        "NFSMC": _entry(1, {"nominal": [3.0, 2.5], "hard": [2.6, 2.5]}, chattering=2.0),
        "FPID": _entry(0, {"nominal": [1.05, 1.5], "hard": [3.0, 4.0]}),
    }
    summary = {"controllers": C, "sets": {"nominal": {}, "hard": {}}}
    got = {c["claim"]: c["verdict"] for c in S.claims(summary)}
    assert got["NCFPIDSMC tracks better than NFSMC"] == "supported"
    assert got["NCFPIDSMC keeps the high tracking of FPID (not worse)"] == "supported"  # nominal: tie; hard: lower
    assert got["Adding FPID to NFSMC reduces chattering"] == "refuted"  # 5 against 2 on both sets
    assert got["NCFPIDSMC is robust where FPID is not (smaller growth of the error outside the tuning ranges)"] == "supported"
    # NFSMC's error grows by 2.5 / 2.5 = 1.0 against FPID's 3.0 / 1.05 = 2.86, spreads 0.13 and 0.19
    assert got["NFSMC is robust against disturbances and model uncertainty (more than FPID)"] == "supported"
    assert got["Once every law is tuned alike, NCFPIDSMC tracks best (nominal)"] == "tie"  # tied with FPID
    assert got["Once every law is tuned alike, NCFPIDSMC tracks best (hard)"] == "supported"
    # FPID's selected gains its initial ones (not a tuning seed): they, not the seeds, are compared
    C["FPID"]["best_seed"] = "initial"
    C["FPID"]["initial"] = {"nominal": {"rmse": {"mean": 0.5}, "chattering": {"mean": 1.0}, "diverged": 0},
                            "hard": {"rmse": {"mean": 0.5}, "chattering": {"mean": 1.0}, "diverged": 0}}
    got = {c["claim"]: c["verdict"] for c in S.claims(summary)}
    # nominal: 1.0 against 0.5, beyond FPID's spread 0.45: higher; hard: 1.2 against 0.5, within its spread 1.0: a tie
    assert got["NCFPIDSMC keeps the high tracking of FPID (not worse)"] == "mixed"
    assert got["Once every law is tuned alike, NCFPIDSMC tracks best (nominal)"] == "refuted"
    # a planted reversal: NFSMC now the better tracker on the stress set
    C["NFSMC"] = _entry(1, {"nominal": [3.0, 2.5], "hard": [0.5, 0.4]})
    got = {c["claim"]: c["verdict"] for c in S.claims(summary)}
    assert got["NCFPIDSMC tracks better than NFSMC"] == "mixed"


@pytest.mark.parametrize("setting, key", [
    ('study.controllers=["PID", "XYZ"]', "study.controllers"),
    ("study.test_draws=0", "study.test_draws"),
    ("study.tuning_seeds=[0, 0]", "study.tuning_seeds"),
    ('init.PID="tune_init_smc.toml"', "init.PID"),
    ("stress.model_error.model_error=1.5", "stress.model_error.model_error"),
    ("stress.model_error.wind=3.0", "stress.model_error.wind"),
    ("stress.nominal.disturbance_sigma=[1.0, 2.0]", "stress.nominal"),
    ("stress.model_error.disturbance_sigma=[2.0, 1.0]", "stress.model_error.disturbance_sigma"),
    ("train.steps=-1", "train.steps"),
    ("study.color=1", "study.color"),
    ("train.seed=5", "train.seed"),  # set per tuning run by study.tuning_seeds
    ("study.chunk=100000000", "study.chunk"),  # more memory than the machine has
])
def test_bad_study_settings_are_refused_naming_the_key(tmp_path, setting, key):
    (tmp_path / "study.toml").write_text(QUICK)
    with pytest.raises(S.ConfigError, match=re.escape(key)):
        S.load_study(str(tmp_path / "study.toml"), [setting])


def test_bad_input_exits_before_any_work_and_writes_nothing(tmp_path):
    (tmp_path / "study.toml").write_text(QUICK)
    out = tmp_path / "never"
    p = _cli("marse_jax.cli.study", "--config", str(tmp_path / "study.toml"), "--out", str(out), "--set", "study.test_draws=0")
    assert p.returncode == 2 and "study.test_draws" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


def _check_an_existing_output_folder_is_not_replaced_without_force(tmp, out):
    before = (out / "summary.json").read_text()
    p = _cli("marse_jax.cli.study", "--config", str(tmp / "study.toml"), "--out", str(out))
    assert p.returncode == 2 and "--force" in p.stderr
    assert (out / "summary.json").read_text() == before


@pytest.mark.slow  # ~4 min on 2 cores: 6 laws x 4 draws of 10 s in a NumPy loop
def test_an_independent_loop_ranks_the_study_gains_as_the_study_does(tmp_path):
    """results/study's gain files on the study's first 4 nominal draws, by marse-mc's rollouts and
    by tests/independent_study.py (NumPy + C MuJoCo, written from the loop's text specification
    without this code): the same ranking by mean RMSE; CTPD and SMC, whose loops do not amplify
    rounding, equal per draw and joint to 1e-7. (The other laws' runs split on rounding through
    sign(v), the backlash and sign(s): measured 1e-2 to 3e-1 per draw and joint, mean RMSEs within
    0.4 %, the same spread as rounding changes inside the independent code itself.)"""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from marse_jax import draws as D
    from marse_jax import mjcf
    from marse_jax import montecarlo as MC
    from marse_jax.config import load_gain_file, validate_tuning
    from marse_jax.controllers import get_controller, make_gains
    from marse_jax.loop import LoopConfig, _noise_table
    from marse_jax.scenario import make_scenario

    sys.path.insert(0, os.path.dirname(__file__))
    import independent_study as ind

    K, study_dir = 4, os.path.join(ROOT, "results", "study")
    summary = json.load(open(os.path.join(study_dir, "summary.json")))
    scenario = {**summary["setup"]["scenario"], "backend": "native"}
    scenario.pop("controller", None)
    cfg = validate_tuning({"scenario": scenario})
    settings = cfg["scenario"]
    gain_files = sorted(os.path.join(study_dir, "gains", f) for f in os.listdir(os.path.join(study_dir, "gains")))
    sc = make_scenario(cfg)
    draws = MC.draws_of(sc, summary["setup"]["study"]["seed"], np.arange(K))
    plant, nominal = D.plants(sc, draws, drawn=False)
    nominal = jax.tree.map(lambda x: x[None], nominal)  # one model for every draw (no model error)
    h, N = 1.0 / settings["control_rate"], int(round(settings["duration"] * settings["control_rate"]))
    R = jax.vmap(sc.reference)(jnp.arange(N) * h)
    ref = tuple(np.asarray(x) for x in R)
    take = lambda tree, i: jax.tree.map(lambda x: np.asarray(x[i]), tree)
    meta = {"h": h, "steps": N, "sigma": settings["disturbance_sigma"], "memory_s": settings["memory_s"],
            "nominal_friction_viscous": take(nominal, 0).friction_viscous, "nominal_friction_coulomb": take(nominal, 0).friction_coulomb}
    (tmp_path / "nominal.xml").write_text(mjcf.to_mjcf(take(nominal, 0)))
    nom = ind.Dyn(str(tmp_path / "nominal.xml"))
    plants, infos, noise = [], [], []
    for i in range(K):
        p = take(plant, i)
        (tmp_path / f"plant_{i}.xml").write_text(mjcf.to_mjcf(p))
        plants.append(ind.Dyn(str(tmp_path / f"plant_{i}.xml")))
        infos.append({k: getattr(p, k) for k in ("friction_viscous", "friction_coulomb", "torque_limit", "backlash")})
        noise.append(np.asarray(_noise_table(draws.key[i], N, LoopConfig(disturbance_sigma=1.0), jnp.float64)))
    ours, theirs = {}, {}
    for path in gain_files:
        name, table = load_gain_file(path)
        s = make_scenario(cfg, controller=get_controller(name))
        ours[name] = MC.run(s, make_gains(**table), K, summary["setup"]["study"]["seed"], K, progress=False)[0]["rmse"]
        _, g = ind.load_gains(path)
        theirs[name] = np.array([ind.simulate(name, g, plants[i], nom, infos[i], ref, noise[i], meta)["rmse"] for i in range(K)])
    for name in ("CTPD", "SMC"):
        np.testing.assert_allclose(theirs[name], ours[name], rtol=1e-7, err_msg=name)
    rank = lambda d: sorted(d, key=lambda n: float(np.mean(d[n])))
    assert rank(theirs) == rank(ours), (rank(theirs), rank(ours))
