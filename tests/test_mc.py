"""marse-mc: the sharded run equals the unsharded one; the summary is what the draws say; each draw's
scores are the loop's rollout of that draw and the cost's definition evaluated offline on it."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(out, devices, chunk, extra=()):
    flags = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"  # and conftest's codegen flags
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "marse_jax.cli.mc", "--seeds", "8", "--duration", "0.1", "--chunk", str(chunk),
           "--disturbance-sigma", "0", "3", "--out", str(out), "--no-plots", "--quiet", *extra]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((out / "summary.json").read_text()), np.load(out / "draws.npz")


@pytest.mark.slow  # ~60 s; sharding itself is held to one device in the default suite by test_tuning's sharded loss
def test_sharded_over_4_host_devices_equals_one_device(tmp_path):
    one, d1 = _run(tmp_path / "one", 1, 3)  # 3 chunks of 3, the last wrapping round
    four, d4 = _run(tmp_path / "four", 4, 1)  # 2 chunks of 4, one draw per device
    assert one["timing"]["devices"] == 1 and four["timing"]["devices"] == 4
    # Same draws (they depend on the draw index only) ...
    for k in ("draw_body_mass", "draw_disturbance_sigma", "draw_model_error", "draw_key"):
        np.testing.assert_array_equal(d1[k], d4[k])
    # ... and the same per-draw results. Not bitwise: XLA may vectorise a batch of 3 and a batch
    # of 1 differently (fused multiply-adds), so rounding differs; 1e-9 relative is far below any
    # difference a wrong pairing of draws and results would make (the draws differ by O(1)).
    for k in ("rmse", "peak_torque", "max_abs_error"):
        np.testing.assert_allclose(d4[k], d1[k], rtol=1e-9, atol=1e-12)
    assert one["n"] == four["n"] == 8 and one["diverged"] == four["diverged"]
    for k in ("rmse", "peak_torque"):
        for stat in ("mean", "p50", "p95", "max"):
            np.testing.assert_allclose(four[k][stat], one[k][stat], rtol=1e-9)
    # The compiled plant (backend ffi, its custom call partitioned over the 4 devices by XLA) gives
    # the same per-draw results (measured 9e-14 apart: 0.1 s is too short for the exact sign(s) to
    # flip on the plants' rounding-level differences, which it does over longer runs).
    # The Pallas plant (its kernels in the interpreter here; the draws' parameters are kernel operands) likewise.
    for backend in ("ffi", "pallas"):
        _, df = _run(tmp_path / backend, 4, 1, ["--backend", backend])
        for k in ("rmse", "peak_torque", "max_abs_error"):
            np.testing.assert_allclose(df[k], d1[k], rtol=1e-9, atol=1e-12, err_msg=backend)
    # The summary is the draws' statistics (recomputed here from draws.npz).
    ok = ~d1["diverged"].astype(bool)
    np.testing.assert_allclose(one["rmse"]["p95"], np.percentile(d1["rmse"][ok], 95, axis=0), rtol=1e-12)
    assert one["diverged"] == int((~ok).sum())


@pytest.mark.parametrize("args, key", [
    (["--seeds", "0"], "--seeds"),
    (["--body-mass", "80", "50"], "--body-mass"),
    (["--model-error", "1.5"], "--model-error"),
    (["--gl-block", "-1"], "--gl-block"),
    (["--backend", "ffi", "--mode", "continuous"], "--backend"),
    (["--backend", "pallas", "--mode", "continuous"], "--backend"),
    (["--backend", "fused"], "--backend"),
    (["--gains", "/nonexistent.toml"], "does not exist"),
    (["--nominal-body-mass", "-5"], "--nominal-body-mass"),
    (["--control-rate", "0"], "--control-rate"),
    (["--substeps", "0"], "--substeps"),
    (["--memory-s", "0"], "--memory-s"),
    (["--disturbance-sigma", "2", "1"], "--disturbance-sigma"),
    (["--duration", "1e9"], "--duration"),
    (["--duration", "60", "--chunk", "100000"], "GiB"),
    (["--out", "/proc/marse/mc"], "cannot be created"),
])
def test_bad_arguments_are_refused_and_nothing_written(tmp_path, capsys, args, key):
    from marse_jax.cli import mc

    out = tmp_path / "mc"
    if "/proc/marse/mc" in args and not os.path.isdir("/proc/self"):
        pytest.skip("no /proc here")
    with pytest.raises(SystemExit) as exc:
        mc.main(["--out", str(out), *args])
    assert exc.value.code == 2
    assert key in capsys.readouterr().err
    assert not out.exists()


def test_an_existing_output_folder_is_kept_unless_forced(tmp_path, capsys):
    from marse_jax.cli import mc

    out = tmp_path / "mine"
    out.mkdir()
    (out / "summary.json").write_text("my summary")
    with pytest.raises(SystemExit) as exc:
        mc.main(["--out", str(out), "--seeds", "2"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "--force" in err[0]
    assert os.listdir(out) == ["summary.json"] and (out / "summary.json").read_text() == "my summary"


def test_float32_and_float64_runs_draw_the_same_plants(tmp_path):
    """The same seed gives the same people, frictions, disturbance levels and model errors in either
    precision, to float32 rounding, from the command (float32 runs with 64-bit floats off, where the
    widest float JAX would draw in is float32), and the tuner's draws likewise."""
    import jax

    from marse_jax import config as TC
    from tuning import loss as L

    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags.strip())
    env.pop("JAX_ENABLE_X64", None)
    cmd = [sys.executable, "-m", "marse_jax.cli.mc", "--gains", "configs/tune_init.toml", "--seeds", "4", "--duration", "0.05",
           "--dtype", "float32", "--out", str(tmp_path / "f32"), "--no-plots", "--quiet"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    got = np.load(tmp_path / "f32" / "draws.npz")
    # every host device used: reading the gain file must not start JAX before the devices are set
    assert json.loads((tmp_path / "f32" / "summary.json").read_text())["timing"]["devices"] == 2
    assert got["draw_body_mass"].dtype == np.float32
    from marse_jax import montecarlo as MC
    from marse_jax.scenario import make_scenario

    jax.config.update("jax_enable_x64", True)
    d64 = MC.draws_of(make_scenario(TC.validate_tuning(TC.load_toml("configs/montecarlo.toml"))), 0, np.arange(4))  # float64's draws
    for k in ("body_mass", "friction_scale", "disturbance_sigma", "model_error"):
        np.testing.assert_allclose(got[f"draw_{k}"].astype(np.float64), np.asarray(getattr(d64, k)), rtol=1e-6, err_msg=k)
    np.testing.assert_array_equal(got["draw_key"], np.asarray(d64.key))
    cfg = TC.validate_tuning({})
    d32 = L.draw(jax.random.PRNGKey(5), 8, L.make_scenario(cfg, dtype="float32"))[2]
    d64 = L.draw(jax.random.PRNGKey(5), 8, L.make_scenario(cfg, dtype="float64"))[2]
    for k in d64:
        np.testing.assert_allclose(np.asarray(d32[k], np.float64), np.asarray(d64[k]), rtol=1e-6, err_msg=k)


def test_config_evaluates_the_scenario_it_names(tmp_path):
    """marse-mc --config configs/default.toml: each draw's scores are, from first principles, those
    of that draw: the loop rolled out here (marse_jax.loop.rollout, the tuning scenario's loop,
    integrator, GL options, disturbance level) on the plant of the draw's body mass and friction
    scale (params.add_human_arm, scale_params) with the draw's noise key, and the cost of the
    docs' definition evaluated in NumPy on that trajectory: tracking (1/7) sum_j mean_t e_j^2 / s_j^2,
    chattering w sum |du| / T, workspace w mean_t sum_j excursion^2. A flag given with --config
    overrides the file's key of the same name (--substeps 2)."""
    import jax
    import jax.numpy as jnp

    import marse_jax as mj
    from marse_jax import config as C
    from marse_jax.cli import mc

    jax.config.update("jax_enable_x64", True)
    out = tmp_path / "mc"
    gains = os.path.join(ROOT, "configs", "tune_init.toml")
    mc.main(["--config", "configs/default.toml", "--gains", gains, "--seeds", "3", "--duration", "0.3",
             "--out", str(out), "--no-plots", "--quiet"])
    summary, d = json.loads((out / "summary.json").read_text()), np.load(out / "draws.npz")
    st = summary["setup"]["scenario"]
    assert (st["integrator"], st["substeps"], st["gl_block"], st["memory_s"], st["unroll"]) == ("euler", 1, 64, 0.25, 4), st
    np.testing.assert_array_equal(d["draw_disturbance_sigma"], 0.5)
    np.testing.assert_array_equal(d["draw_model_error"], 0.0)

    loss = C.DEFAULTS["loss"]
    robot = mj.etsmarse_params()
    nominal = mj.add_human_arm(robot, 75.0)
    g = mj.make_gains(**C.load_gain_file(gains)[1])
    ref = mj.references.hand_to_mouth()
    loop = mj.LoopConfig(mode="sampled", h=1e-3, substeps=1, disturbance_sigma=0.5, integrator="euler", unroll=4)

    def one(b, f, key):
        plant = mj.scale_params(mj.add_human_arm(robot, b), 1.0, f)
        return mj.rollout(plant, nominal, mj.get_controller("NCFPIDSMC"), g, ref, 0.3, key, cfg=loop,
                          options=mj.ControlOptions(memory_s=0.25, gl_block=64), q0=ref(jnp.asarray(0.0))[0], backend="native")

    tr = jax.jit(jax.vmap(one))(jnp.asarray(d["draw_body_mass"]), jnp.asarray(d["draw_friction_scale"]), jnp.asarray(d["draw_key"]))
    m = jax.vmap(mj.compute_metrics)(tr)
    np.testing.assert_allclose(d["rmse"], m["rmse"], rtol=1e-9)
    np.testing.assert_allclose(d["peak_torque"], m["peak_torque"], rtol=1e-9)
    e, u, q = (np.asarray(x) for x in (tr.e, tr.u, tr.q))
    s = np.asarray(loss["tracking_scale"])
    tracking = loss["tracking_weight"] * np.mean(np.mean(e**2, axis=1) / s**2, axis=1)
    chatter = loss["chattering_weight"] * np.abs(np.diff(u, axis=1)).sum(axis=(1, 2)) / 0.3
    over = np.maximum(q - np.asarray(robot.q_max), 0) ** 2 + np.maximum(np.asarray(robot.q_min) - q, 0) ** 2
    workspace = loss["workspace_weight"] * over.sum(axis=2).mean(axis=1)
    np.testing.assert_allclose(d["terms"][:, 0], tracking, rtol=1e-9)
    np.testing.assert_allclose(d["terms"][:, 2], chatter, rtol=1e-9)
    np.testing.assert_allclose(d["cost"], tracking + chatter + workspace, rtol=1e-9)

    cfg, _, _ = mc.settle(mc._parse(["--config", "configs/default.toml", "--substeps", "2"]))
    assert (cfg["scenario"]["substeps"], cfg["scenario"]["integrator"], cfg["scenario"]["unroll"]) == (2, "euler", 4)


def test_config_errors_name_the_key(tmp_path, capsys):
    """A bad --config value is refused naming the config key, and a gain file of another controller
    than the scenario's is refused; nothing is written."""
    from marse_jax.cli import mc

    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nintegrator = "rk5"\n')
    pid = tmp_path / "pid.toml"
    pid.write_text(open(os.path.join(ROOT, "configs", "tune_init.toml")).read().replace('controller = "NCFPIDSMC"', 'controller = "PID"'))
    out = tmp_path / "out"
    for cfg, gains, extra, key in ((bad, "configs/tune_init.toml", [], "scenario.integrator"),
                                   ("configs/default.toml", str(pid), [], "holds gains of"),
                                   ("configs/default.toml", "configs/tune_init.toml", ["--mode", "continuous", "--integrator", "euler"],
                                    "--integrator")):
        with pytest.raises(SystemExit) as exc:
            mc.main(["--config", str(cfg), "--gains", gains, "--out", str(out), "--seeds", "1", *extra])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and key in err, err
        assert not out.exists()
    # the config's mode overridden: its integrator gives way to the continuous step, and "auto" waits
    # for the final mode (resolved when the scenario is built, after the XLA flags are set)
    cfg, _, _ = mc.settle(mc._parse(["--config", "configs/default.toml", "--mode", "continuous"]))
    assert (cfg["scenario"]["mode"], cfg["scenario"]["integrator"], cfg["scenario"]["backend"]) == ("continuous", "rk4", "auto")


def test_drawn_levels_and_model_errors_roll_out_as_their_definition():
    """marse-mc's default scenario draws the disturbance level and the model's mass error: each draw's
    scores are the loop's rollout with that level as the loop's sigma and, as the controller's model,
    the nominal person's arm with masses and inertias times (1 + error) (params functions), with the
    draw's noise key (1e-9)."""
    import jax
    import jax.numpy as jnp

    import marse_jax as mj
    from marse_jax import config as C
    from marse_jax import montecarlo as MC
    from marse_jax.scenario import make_scenario

    jax.config.update("jax_enable_x64", True)
    cfg = C.validate_tuning({"scenario": {**C.load_toml("configs/montecarlo.toml")["scenario"], "duration": 0.1}})
    sc = make_scenario(cfg, controller=mj.get_controller("NCFPIDSMC"))
    g = mj.make_gains(**C.load_gain_file(os.path.join(ROOT, "configs", "tune_init.toml"))[1])
    res, d, _ = MC.run(sc, g, 3, 5, 3, progress=False)
    assert len(set(np.round(d.disturbance_sigma, 6))) == 3 and np.all(d.model_error != 0)
    robot, ref = mj.etsmarse_params(), mj.references.hand_to_mouth()
    for i in range(3):
        plant = mj.scale_params(mj.add_human_arm(robot, d.body_mass[i]), 1.0, d.friction_scale[i])
        model = mj.scale_params(mj.add_human_arm(robot, 75.0), 1.0 + d.model_error[i], 1.0)
        loop = mj.LoopConfig(mode="sampled", h=1e-3, substeps=2, disturbance_sigma=float(d.disturbance_sigma[i]), integrator="rk4")
        tr = mj.rollout(plant, model, mj.get_controller("NCFPIDSMC"), g, ref, 0.1, jnp.asarray(d.key[i]), cfg=loop,
                        options=mj.ControlOptions(memory_s=0.25, gl_block=64), q0=ref(jnp.asarray(0.0))[0])
        np.testing.assert_allclose(res["rmse"][i], mj.compute_metrics(tr)["rmse"], rtol=1e-9)
        np.testing.assert_allclose(res["peak_torque"][i], mj.compute_metrics(tr)["peak_torque"], rtol=1e-9)
