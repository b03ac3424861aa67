"""tuning.make_objective: its held-out costs against the cost's definition evaluated offline on
logged trajectories, its population evaluator against single evaluations, its gradient against a
central difference, the parameter map's round trip, and the tuner's memory preflight."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import config as C
from tuning import loss as L
from marse_jax.cli import tune as T
from tuning.objective import make_objective

SHORT = {"scenario": {"duration": 0.05}, "train": {"seeds": 2}}


def test_evaluate_is_the_cost_definition_on_logged_trajectories():
    # the effort term is off in the default cost; weighted here so that its definition is checked too
    short = {**SHORT, "loss": {"effort_weight": 1e-4}}
    obj = make_objective(short)
    theta = obj.theta0 + 0.2 * jnp.sin(jnp.arange(obj.theta0.size))  # away from the initial gains
    costs = np.asarray(obj.evaluate(theta, obj.heldout_key, 3))
    # the same draws, the rollouts logged, and the module docstring's cost computed here in NumPy
    cfg = C.validate_tuning(short)
    sc = L.make_scenario(cfg, dtype="float64")
    plants, keys, _ = L.draw(obj.heldout_key, 3, sc)
    gains = mj.make_gains(**{k: np.asarray(v, np.float64) for k, v in obj.gains(theta).items()})
    w_tr, w_u, w_tv, w_ws = (cfg["loss"][k] for k in ("tracking_weight", "effort_weight", "chattering_weight", "workspace_weight"))
    scale = np.asarray(cfg["loss"]["tracking_scale"])
    run = jax.jit(lambda p, k: mj.rollout(p, sc.nominal, sc.controller, gains, sc.reference, sc.duration, k, cfg=sc.loop,
                                          options=sc.options._replace(sign="exact"), q0=sc.reference(jnp.asarray(0.0))[0], backend="native"))
    for i in range(3):
        p = jax.tree.map(lambda x: x[i], plants)
        tr = run(p.params, keys[i])  # compiled once, run per draw
        e, u, q = (np.asarray(x) for x in (tr.e, tr.u, tr.q))
        qmax, qmin = np.asarray(p.params.q_max), np.asarray(p.params.q_min)
        # tracking: each joint's mean squared error over its scale squared, averaged over the 7 joints
        want = (w_tr * np.mean([np.mean(e[:, j] ** 2) / scale[j] ** 2 for j in range(7)]) + w_u * np.mean(np.sum(u**2, 1))
                + w_tv * np.sum(np.abs(np.diff(u, axis=0))) / sc.duration
                + w_ws * np.mean(np.sum(np.maximum(q - qmax, 0) ** 2 + np.maximum(qmin - q, 0) ** 2, 1)))
        assert not bool(tr.diverged)
        np.testing.assert_allclose(costs[i], want, rtol=1e-9)


def test_population_is_every_candidate_on_the_same_draws():
    obj = make_objective(SHORT)
    thetas = jnp.stack([obj.theta0, obj.theta0 + 0.1, obj.theta0 - 0.3])
    P = np.asarray(obj.population(thetas, jax.random.PRNGKey(5), 2))
    for j in range(3):
        np.testing.assert_allclose(P[j], np.asarray(obj.evaluate(thetas[j], jax.random.PRNGKey(5), 2)), rtol=1e-9)


def test_loss_gradient_against_a_central_difference_and_the_gain_map():
    obj = make_objective({**SHORT, "train": {"seeds": 2, "phi_end": 0.2}})
    key = jax.random.PRNGKey(1)
    g = jax.jit(jax.grad(obj.loss))(obj.theta0, key)
    d = jax.random.normal(jax.random.PRNGKey(2), obj.theta0.shape)
    f = jax.jit(lambda t: obj.loss(t, key))
    h = 1e-4
    fd = (f(obj.theta0 + h * d) - f(obj.theta0 - h * d)) / (2 * h)
    np.testing.assert_allclose(float(g @ d), float(fd), rtol=1e-4)
    assert obj.theta0.shape == (49,)
    np.testing.assert_allclose(np.asarray(obj.theta(obj.gains(obj.theta0))), np.asarray(obj.theta0), rtol=1e-12)
    table = {k: np.asarray(v) for k, v in obj.gains(obj.theta0 + 0.5).items()}
    assert table["kp"].shape == (7,) and set(table) == set(C.GAIN_KEYS)
    np.testing.assert_allclose(table["kp"], np.asarray(obj.base.kp) * np.exp(0.5), rtol=1e-12)


def test_a_config_path_and_its_init_are_read(tmp_path):
    init = tmp_path / "init.toml"
    init.write_text(open(C.shipped_config("tune_init.toml")).read())
    cfg = tmp_path / "c.toml"
    cfg.write_text('[scenario]\nduration = 0.05\n[train]\ninit = "init.toml"\ntune = ["kp"]\nper_joint = false\n')
    obj = make_objective(str(cfg))
    assert obj.theta0.shape == (1,)
    with pytest.raises(C.ConfigError, match="scenario.duration"):
        make_objective({"scenario": {"duration": -1.0}})


def test_the_tuner_refuses_a_batch_that_cannot_fit_before_any_rollout(tmp_path, capsys):
    out = tmp_path / "g.toml"
    with pytest.raises(SystemExit) as exc:
        T.main(["--seeds", "100000", "--steps", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "train.seeds = 100000" in err and "rollouts per step fit" in err, err
    assert not os.listdir(tmp_path)


def test_the_report_flags_the_joints_that_got_worse():
    ev = {"tuned": {"n": 2, "diverged": 0, "costs": [1.0, 3.0], "cost_mean": 2.0, "rmse": [1, 2, 3, 4, 5, 6, 7.5],
                    "peak_torque": [1] * 7},
          "initial": {"n": 2, "diverged": 0, "costs": [2.0, 2.0], "cost_mean": 2.0, "rmse": [2, 2, 2, 4, 6, 6, 7],
                      "peak_torque": [1] * 7}}
    assert T.joints_worse(ev) == [3, 7]
    cfg = C.validate_tuning({})
    md = T.report_markdown(cfg, [], ev, {"wall_s": 1.0}, type("A", (), {"out": "x.toml", "config": "c.toml"}))
    assert "**Joints 3, 7 track worse" in md and md.count("**worse**") == 2 and "on 1 of the 2 held-out draws" in md


def test_the_report_states_every_term_its_share_the_budget_and_what_was_returned():
    terms_t = {"tracking": 0.3, "effort": 0.0, "chattering": 0.1, "workspace": 0.0}
    terms_i = {"tracking": 1.0, "effort": 0.0, "chattering": 0.25, "workspace": 0.0}
    ev = {"tuned": {"n": 2, "diverged": 0, "costs": [0.4, 0.4], "cost_mean": 0.4, "rmse": [1] * 7, "peak_torque": [1] * 7,
                    "terms": terms_t, "rmse_mean_over_joints": 1.0},
          "initial": {"n": 2, "diverged": 0, "costs": [1.25, 1.25], "cost_mean": 1.25, "rmse": [2] * 7, "peak_torque": [1] * 7,
                      "terms": terms_i, "rmse_mean_over_joints": 2.0}}
    cfg = C.validate_tuning({"train": {"time_budget_s": 60.0}})
    args = type("A", (), {"out": "x.toml", "config": "c.toml"})
    md = T.report_markdown(cfg, [], ev, {"wall_s": 70.0, "tuning_s": 59.0, "budget_s": 60.0}, args,
                           {"step": 0, "validation": 1.2, "start_validation": 1.2, "draws": 32})
    assert "| tuned | 0.3 (75 %) | 0 (0 %) | 0.1 (25 %) | 0 (0 %) | 0.4 | 1 |" in md, md
    assert "| initial | 1 (80 %) | 0 (0 %) | 0.25 (20 %) | 0 (0 %) | 1.25 | 2 |" in md, md
    assert "Time budget 60 s" in md and "took 59 s" in md
    assert "Returned: **the start (no iterate beat it)**" in md and "32 validation draws" in md
    md = T.report_markdown(cfg, [], ev, {"wall_s": 70.0}, args, {"step": 40, "validation": 0.4, "start_validation": 1.2, "draws": 32})
    assert "Returned: **the iterate after step 40**" in md
