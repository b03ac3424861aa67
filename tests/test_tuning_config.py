"""marse-tune's config checks: bad input is refused with the key named, and nothing is written."""
import os
import re

import jax
import pytest

from marse_jax import config as C
from marse_jax.cli import tune

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


GOOD_GAINS = 'controller = "NCFPIDSMC"\n[gains]\nkp = 1.0\nki = 1.0\nkd = 1.0\nmu = 0.5\nalpha = 1.0\nlam = 1.0\nks = 1.0\n'


@pytest.mark.parametrize(
    "gains_text, key",
    [
        (GOOD_GAINS.replace("kp = 1.0", "kp = -1.0"), "gains.kp"),
        (GOOD_GAINS.replace("mu = 0.5", "mu = 2.5"), "gains.mu"),
        (GOOD_GAINS.replace("ki = 1.0", "ki = nan"), "gains.ki"),
        (GOOD_GAINS.replace("kd = 1.0", "kd = [1.0, 2.0]"), "gains.kd"),
        (GOOD_GAINS.replace("ks = 1.0\n", ""), "gains.ks"),
        (GOOD_GAINS + "kx = 3.0\n", "gains.kx"),
        (GOOD_GAINS.replace("mu = 0.5", "mu = 0.02"), "train.init"),  # valid for a rollout, not for the tuner
        (GOOD_GAINS.replace("mu = 0.5", "mu = 1.99"), "train.init"),
    ],
)
def test_bad_gain_file_is_refused_and_nothing_written(tmp_path, capsys, gains_text, key):
    init = _write(tmp_path, "init.toml", gains_text)
    cfg = _write(tmp_path, "cfg.toml", f'[train]\ninit = "{init}"\nsteps = 1\n')
    out = tmp_path / "out" / "g.toml"
    with pytest.raises(SystemExit) as exc:
        tune.main(["--config", cfg, "--out", str(out)])
    assert exc.value.code == 2
    assert f"'{key}'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "cfg_text, key",
    [
        ("[train]\nsteps = -3\n", "train.steps"),
        ("[scenario]\nmode = \"fast\"\n", "scenario.mode"),
        ("[scenario]\nduration = 0\n", "scenario.duration"),
        ("[loss]\nrisk_fraction = 1.5\n", "loss.risk_fraction"),
        ("[train]\nlearning_rate = nan\n", "train.learning_rate"),
        ("[train]\ntune = [\"kp\", \"gain\"]\n", "train.tune"),
        ("[trian]\nsteps = 3\n", "trian"),
        ("[scenario]\nbody_mass = [110.0, 50.0]\n", "scenario.body_mass"),
        ("[scenario]\nbackend = \"cuda\"\n", "scenario.backend"),
        ("[scenario]\nbackend = \"pallas\"\nmode = \"continuous\"\n", "scenario.backend"),
        ("[scenario]\nbackend = \"fused\"\n", "scenario.backend"),
        ("[scenario]\nintegrator = \"midpoint\"\n", "scenario.integrator"),
        ("[scenario]\nintegrator = \"euler\"\nmode = \"continuous\"\n", "scenario.integrator"),
        ("[scenario]\ngl_block = -1\n", "scenario.gl_block"),
        ("[scenario]\ngl_block = 2.5\n", "scenario.gl_block"),
        ("[scenario]\nunroll = 0\n", "scenario.unroll"),
        ("[scenario]\ndtype = \"float16\"\n", "scenario.dtype"),
        ("[train]\ngrad_window_s = -1.0\n", "train.grad_window_s"),
        ("[train]\ngrad_window_s = 0.0001\n", "train.grad_window_s"),  # under one control period
        ("[train]\nparallel_windows = 1\n", "train.parallel_windows"),
        ("[train]\nwindow_sample = 3\n", "train.window_sample"),  # without parallel windows
        ("[train]\nwindow_sample = -1\ngrad_window_s = 1.0\nparallel_windows = true\n", "train.window_sample"),
        ("[train]\nfriction_smooth = -0.01\n", "train.friction_smooth"),
        ("[train]\nfriction_smooth = nan\n", "train.friction_smooth"),
        ("[train]\ntime_budget_s = -5\n", "train.time_budget_s"),
        ("[train]\ntime_budget_s = inf\n", "train.time_budget_s"),
        ("[train]\nvalidation_draws = 2.5\n", "train.validation_draws"),
        ("[train]\nvalidate_every = 0\n", "train.validate_every"),
        ("[loss]\ntracking_scale = [0.01, 0.02]\n", "loss.tracking_scale"),
        ("[loss]\ntracking_scale = [0.01, 0.02, 0.0, 0.01, 0.01, 0.01, 0.01]\n", "loss.tracking_scale[2]"),
        ("[loss]\ntracking_weight = -1.0\n", "loss.tracking_weight"),
        ("[loss]\nise_weight = 1.0\n", "loss.ise_weight"),  # the old key: named, with what replaced it
    ],
)
def test_bad_tuning_config_names_the_key(cfg_text, key):
    with pytest.raises(C.ConfigError, match=re.escape(key)):
        C.validate_tuning(C.tomllib.loads(cfg_text))


def test_a_key_left_out_has_the_default_scenarios_value():
    assert C.validate_tuning(C.load_toml(os.path.join(ROOT, "configs", "default.toml"))) == C.validate_tuning({})


def test_shipped_configs_are_valid():
    for name in ("default.toml", "gpu.toml"):
        C.validate_tuning(C.load_toml(os.path.join(ROOT, "configs", name)))
    for name in ("paper.toml", "tune_init.toml"):
        ctrl, table = C.load_gain_file(os.path.join(ROOT, "configs", name))
        assert ctrl == "NCFPIDSMC" and set(table) >= set(C.GAIN_KEYS)


def test_gain_file_round_trip(tmp_path):
    table = {"kp": [1.0, 2, 3, 4, 5, 6, 7], "ki": 0.5, "kd": 2.0, "mu": 0.7, "alpha": 3.0, "lam": 1.0, "ks": 0.1}
    path = tmp_path / "g.toml"
    C.atomic_write(str(path), C.gain_file_text("NCFPIDSMC", table, meta={"steps": 3}))
    ctrl, back = C.load_gain_file(str(path))
    assert ctrl == "NCFPIDSMC"
    assert back["kp"] == [1.0, 2, 3, 4, 5, 6, 7] and back["mu"] == 0.7
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []


def test_scenario_keys_reach_the_rollout():
    """scenario.integrator, gl_block and unroll set the loop and the controller's options (the
    report's continuous-mode evaluation keeps its own implicit step)."""
    from marse_jax import gradients as G
    from tuning import loss as L

    cfg = C.validate_tuning({"scenario": {"integrator": "rk4", "gl_block": 16, "unroll": 2}})
    sc = L.make_scenario(cfg)
    assert (sc.loop.integrator, sc.loop.unroll, sc.options.gl_block) == ("rk4", 2, 16)
    sc = L.make_scenario(C.validate_tuning({}), mode="continuous")
    assert (sc.loop.mode, sc.loop.integrator, sc.options.gl_block) == ("continuous", "rk4", 64)
    sc = L.make_scenario(C.validate_tuning({}))
    assert (sc.loop.integrator, sc.loop.unroll, sc.options.gl_block) == ("euler", 4, 64)
    assert sc.robot.mass.dtype == sc.nominal.mass.dtype == "float64"
    cfg = C.validate_tuning({"scenario": {"dtype": "float32"}})
    sc = L.make_scenario(cfg)
    assert sc.robot.mass.dtype == sc.nominal.mass.dtype == "float32"
    assert L.draw(jax.random.PRNGKey(0), 2, sc)[0].mass.dtype == "float32"
    assert L.make_scenario(cfg, mode="continuous", dtype="float64").robot.mass.dtype == "float64"  # the held-out evaluation
    grad = lambda train: L.make_scenario(C.validate_tuning({"train": train})).loop.gradient
    assert grad({"grad_window_s": 0.5}) == G.Windows(500, 128)  # steps at 1 kHz, checkpoint_every's default
    assert grad({}) == G.Windows(1000, 128)
    assert grad({"grad_window_s": 0, "checkpoint_every": 0}) == G.Whole()
    assert grad({"parallel_windows": True, "window_sample": 3}) == G.Windows(1000, 128, True, 3)


def test_a_plant_with_other_kinematics_is_refused():
    """rollout_cost takes the kinematics from the scenario's robot (compile-time constants); a
    concrete plant with other kinematics is refused naming the field, not silently replaced."""
    import jax.numpy as jnp

    import marse_jax as mj
    from tuning import loss as L

    sc = L.make_scenario(C.validate_tuning({"scenario": {"duration": 0.01}}))
    plant = sc.robot._replace(d=sc.robot.d * 1.1)
    with pytest.raises(ValueError, match="'d'"):
        L.rollout_cost(mj.paper_gains(), plant, jax.random.PRNGKey(0), sc, phi=jnp.asarray(0.1))


def test_friction_smooth_smooths_the_training_plant_only():
    """train.friction_smooth: training rollouts (tanh sign) see the plant's Coulomb sign as
    tanh(qd / W); the exact-sign rollouts (held-out evaluation, CMA-ES) the exact plant -- the same
    cost as a scenario without the smoothing, and a different one from the smoothed training run."""
    import marse_jax as mj
    from tuning import loss as L

    cfg = lambda w: C.validate_tuning({"scenario": {"duration": 0.2}, "train": {"friction_smooth": w}})
    sm, ex = L.make_scenario(cfg(0.5)), L.make_scenario(cfg(0.0))
    assert sm.loop.friction_smooth == 0.5 and ex.loop.friction_smooth == 0.0
    plants, keys, _ = L.draw(jax.random.PRNGKey(0), 1, ex)
    one = jax.tree.map(lambda x: x[0], plants)
    g = mj.make_gains(kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
    cost = lambda sc, exact: float(L.rollout_cost(g, one, keys[0], sc, 0.1, exact_sign=exact)[0])
    assert cost(sm, True) == cost(ex, True)
    assert abs(cost(sm, False) - cost(ex, False)) > 1e-6 * cost(ex, False)


@pytest.mark.parametrize("duration, window_s, every, windows", [
    (10.0, 1.0, 128, 10),   # configs/gpu.toml: 1000-step windows -> 1024 (8 blocks of 128); 10 000 steps -> 10
    (2.0, 1.0, 128, 2),     # 2000 steps in windows of 1024: 2
    (0.256, 0.064, 128, 2),  # 64-step windows rounded up to one 128-step block: 256 / 128
    (0.256, 0.064, 32, 4),  # 64 = 2 blocks of 32: 256 / 64
    (0.256, 0.0, 32, 0),    # no windows
])
def test_window_sample_counts_the_windows_after_rounding_to_checkpoint_blocks(duration, window_s, every, windows):
    """train.window_sample picks among the rollout's gradient windows, which are grad_window_s
    rounded up to whole checkpoint blocks (GL blocks of 64 divide them here); the counts are worked
    out by hand. A sample not below the count differentiates every window, and the report says so."""
    cfg = C.load_toml(os.path.join(ROOT, "configs", "gpu.toml"))
    cfg["scenario"]["duration"] = duration
    cfg["train"].update(grad_window_s=window_s, checkpoint_every=every, window_sample=3 if window_s else 0)
    cfg = C.validate_tuning(cfg)
    assert tune.window_count(cfg) == windows
    if windows:
        hist = [{"step": 0, "loss": 1.0, "grad_norm": 1.0, "diverged": 0, "accepted": True, "phi": 0.5}]
        args = tune._parse(["--config", "configs/gpu.toml"])
        text = tune.report_markdown(cfg, hist, {}, {"wall_s": 1.0, "first_step_s": 1.0, "steps_s": 0.0}, args)
        assert (f"3 of the {windows} parallel" in text) if windows > 3 else (f"every one of the {windows} parallel" in text)


def test_output_paths_are_checked_before_the_work_and_nothing_is_replaced_unless_forced(tmp_path, capsys, monkeypatch):
    init = _write(tmp_path, "init.toml", GOOD_GAINS)
    cfg = _write(tmp_path, "my_scenario.toml", f'[train]\ninit = "{init}"\nsteps = 1\n')
    mine = _write(tmp_path, "mine.toml", "my gains")
    (tmp_path / "d.toml").mkdir()
    _write(tmp_path, "r.report.md", "my report")
    for out in (mine, str(tmp_path / "d.toml"), str(tmp_path / "init.toml" / "g.toml"), str(tmp_path / "g.txt"),
                str(tmp_path / "r.toml")):
        with pytest.raises(SystemExit) as exc:
            tune.main(["--config", cfg, "--out", out])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0], err
    assert open(mine).read() == "my gains" and (tmp_path / "r.report.md").read_text() == "my report"
    # the default output is named after the config, under results/tuned/ of the working folder: never configs/
    monkeypatch.chdir(tmp_path)
    assert tune._parse(["--config", cfg]).out == os.path.join("results", "tuned", "my_scenario.toml")


def test_configs_are_found_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no configs/ here: the shipped copies are read
    assert C.find_config("configs/default.toml") == C.shipped_config("default.toml")
    assert C.load_toml("configs/default.toml")["scenario"]["controller"] == "NCFPIDSMC"
    assert C.load_gain_file("paper.toml")[0] == "NCFPIDSMC"
    (tmp_path / "configs").mkdir()  # a user's own file of the same name wins
    (tmp_path / "configs" / "paper.toml").write_text('controller = "FPID"\n[gains]\nkp = 1\nki = 0\nkd = 1\nmu = 0.5\nalpha = 0\nlam = 0\nks = 0\n')
    assert C.load_gain_file("configs/paper.toml")[0] == "FPID"
    beside = tmp_path / "mine" / "scenario.toml"  # train.init relative to its config's folder
    beside.parent.mkdir()
    beside.write_text("")
    (beside.parent / "init.toml").write_text("")
    assert C.find_config("init.toml", beside=str(beside)) == str(beside.parent / "init.toml")
    assert C.find_config("elsewhere/none.toml") == "elsewhere/none.toml"  # missing and not a config name: reported by the reader
    with pytest.raises(C.ConfigError, match="does not exist"):
        C.load_toml("elsewhere/none.toml")


def test_a_missing_compiler_is_one_line_of_warning(tmp_path):
    import subprocess
    import sys

    code = "from marse_jax.scenario import resolve_backend as r; print(r('auto', 'sampled').name, r('auto', 'sampled').name)"
    env = {**os.environ, "CXX": "no-such-compiler", "MARSE_JAX_CACHE": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["native", "native"]
    lines = [x for x in out.stderr.splitlines() if "marse" in x]
    assert len(lines) == 1 and "slower" in lines[0] and "CXX" in lines[0] and 'backend = "native"' in lines[0], out.stderr
    env.pop("CXX")  # with the compiler: no word
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["ffi", "ffi"] and "marse" not in out.stderr, out.stderr


def test_settings_override_config_keys_and_bad_ones_are_named():
    """apply_overrides (benchmarks' --set SECTION.KEY=VALUE): TOML values land in their table (a
    copy: the config given is unchanged) and are then validated like the file's; a malformed
    setting names itself and the expected form."""
    cfg = C.load_toml("configs/default.toml")
    out = C.apply_overrides(cfg, ["train.seeds=4", "scenario.body_mass=[60.0, 90.0]", 'scenario.integrator="rk4"'])
    v = C.validate_tuning(out)
    assert (v["train"]["seeds"], v["scenario"]["body_mass"], v["scenario"]["integrator"]) == (4, [60.0, 90.0], "rk4")
    assert cfg["train"]["seeds"] == 8 and cfg["scenario"]["integrator"] == "euler"
    for bad, words in (("train.seeds", "SECTION.KEY=VALUE"), ("seeds=4", "SECTION.KEY=VALUE"),
                       ("scenario.integrator=rk4", "quote strings")):
        with pytest.raises(C.ConfigError, match=words):
            C.apply_overrides(cfg, [bad])
    with pytest.raises(C.ConfigError, match="train.bogus"):
        C.validate_tuning(C.apply_overrides(cfg, ["train.bogus=1"]))


def test_a_bad_time_budget_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "out" / "g.toml"
    with pytest.raises(SystemExit) as exc:
        tune.main(["--time-budget", "-1", "--out", str(out)])
    assert exc.value.code == 2 and "'train.time_budget_s'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
