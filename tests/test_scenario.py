"""The one scenario stack: a scenario's draws by their documented derivation, its plants by the
parameter functions, its random streams disjoint, each gain's map by its closed form."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import config as C
from marse_jax import draws as D
from marse_jax import streams
from marse_jax.controllers import GAIN_SPECS
from marse_jax.scenario import make_scenario

jax.config.update("jax_enable_x64", True)


def _scenario(**scenario):
    return make_scenario(C.validate_tuning({"scenario": {"duration": 0.05, **scenario}}))


def test_indexed_draws_follow_their_definition_and_do_not_depend_on_chunking():
    """Draw i: k = fold_in(PRNGKey(seed), i), split into 5; body mass, friction scale, disturbance
    level and model error uniform on their ranges from the first four, the noise key the fifth
    (docs/montecarlo.md). Any subset of indices gives the same draws."""
    sc = _scenario(disturbance_sigma=[0.0, 2.0], model_error=0.2)
    d = D.sample_indexed(jax.random.PRNGKey(7), np.arange(6), sc)
    for i in range(6):
        ks = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(7), i), 5)
        u = lambda k, lo, hi: float(jax.random.uniform(k, (), jnp.float64, lo, hi))
        assert float(d.body_mass[i]) == u(ks[0], 50.0, 110.0)
        assert float(d.friction_scale[i]) == u(ks[1], 0.5, 1.5)
        assert float(d.disturbance_sigma[i]) == u(ks[2], 0.0, 2.0)
        assert float(d.model_error[i]) == u(ks[3], -0.2, 0.2)
        np.testing.assert_array_equal(d.key[i], ks[4])
    part = D.sample_indexed(jax.random.PRNGKey(7), np.array([4, 1]), sc)
    np.testing.assert_array_equal(part.body_mass, d.body_mass[np.array([4, 1])])


def test_batch_draws_of_a_fixed_level_scenario():
    """The tuner's layout: body masses and friction scales from split(key, 3)'s first two keys as
    one uniform vector each, the noise keys split from the third; the scenario's fixed level and no
    model error for every draw."""
    sc = _scenario()
    d = D.sample(jax.random.PRNGKey(3), 5, sc)
    kb, kf, kn = jax.random.split(jax.random.PRNGKey(3), 3)
    np.testing.assert_array_equal(d.body_mass, jax.random.uniform(kb, (5,), jnp.float64, 50.0, 110.0))
    np.testing.assert_array_equal(d.friction_scale, jax.random.uniform(kf, (5,), jnp.float64, 0.5, 1.5))
    np.testing.assert_array_equal(d.key, jax.random.split(kn, 5))
    np.testing.assert_array_equal(d.disturbance_sigma, 0.5)
    np.testing.assert_array_equal(d.model_error, 0.0)


def test_plants_and_models_of_draws_are_the_parameter_functions_of_the_draw():
    """A draw's plant is the robot with the person's arm (params.add_human_arm) and its friction
    scaled (scale_params); its model, the nominal person's arm with masses and inertias times
    (1 + error). Drawn (the Pallas form) and plain give the same numbers."""
    sc = _scenario(disturbance_sigma=[0.0, 2.0], model_error=0.3)
    d = D.sample_indexed(jax.random.PRNGKey(1), np.arange(3), sc)
    robot = mj.etsmarse_params()
    for drawn in (False, True):
        plant, model = D.plants(sc, d, drawn)
        for i in range(3):
            want = mj.scale_params(mj.add_human_arm(robot, d.body_mass[i]), 1.0, d.friction_scale[i])
            want_model = mj.scale_params(mj.add_human_arm(robot, 75.0), 1.0 + d.model_error[i], 1.0)
            for f in ("mass", "com", "inertia", "friction_viscous", "friction_coulomb"):
                np.testing.assert_allclose(getattr(plant, f)[i], getattr(want, f), rtol=1e-12, atol=1e-15, err_msg=f)
                np.testing.assert_allclose(getattr(model, f)[i], getattr(want_model, f), rtol=1e-12, atol=1e-15, err_msg=f)
    _, one_model = D.plants(_scenario(), D.sample(jax.random.PRNGKey(0), 2, _scenario()))
    np.testing.assert_array_equal(one_model.mass, mj.add_human_arm(robot, 75.0).mass)  # no model error: the nominal model


def test_the_named_streams_are_disjoint_from_each_other_and_from_training_steps():
    """No key of one stream is a key of another, for several seeds: the held-out, validation and other
    named streams, the training steps and the Monte-Carlo draws (whose first draws once were the
    training steps' keys of the same seed: a Monte-Carlo run with marse-tune's seed drew its plants)."""
    seeds = (0, 1, 100)
    keys = {}
    for s in seeds:
        for name in streams.FOLDS:
            keys[(s, name)] = tuple(np.asarray(jax.random.key_data(streams.key(name, s))).ravel())
        for k in range(64):
            keys[(s, "training", k)] = tuple(np.asarray(jax.random.key_data(streams.training_key(s, k))).ravel())
            keys[(s, "monte carlo", k)] = tuple(np.asarray(jax.random.key_data(
                jax.random.fold_in(streams.monte_carlo_key(s), k))).ravel())
    assert len(set(keys.values())) == len(keys)
    assert min(streams.FOLDS.values()) >= streams.TRAINING_STEPS
    with pytest.raises(ValueError, match="unknown random stream"):
        streams.key("heldout", 0)


@pytest.mark.parametrize("name", list(GAIN_SPECS))
def test_each_gain_map_is_its_closed_form_and_inverts(name):
    """log for a gain >= 0 (exp back), the log-odds of (v - lo) / (hi - lo) for an order on its
    tuning range (lo + (hi - lo) sigmoid back); values outside the valid range are named."""
    spec = GAIN_SPECS[name]
    if spec.transform == "logit":
        lo, hi = spec.tune_range
        v = jnp.array([lo + 0.01, 0.5, 1.0, hi - 0.01])
        x = (v - lo) / (hi - lo)
        np.testing.assert_allclose(spec.to_unconstrained(v), np.log(x / (1 - x)), rtol=1e-12)
        assert spec.check(jnp.array([0.0, 1.0])) and spec.check(jnp.array([2.0])) and spec.check(v) is None
        assert not spec.tunable(jnp.array([lo])) and spec.tunable(v)
    else:
        v = jnp.array([1e-3, 1.0, 30.0, 800.0])
        np.testing.assert_allclose(spec.to_unconstrained(v), np.log(v), rtol=1e-12)
        assert spec.check(jnp.array([-1.0])) and spec.check(v) is None
    np.testing.assert_allclose(spec.from_unconstrained(spec.to_unconstrained(v)), v, rtol=1e-12)


def test_a_gain_file_may_leave_out_a_gain_that_follows_another():
    """mu_s follows mu (its GainSpec default): left out of a gain file it takes mu's values."""
    table = C.validate_gains_table({"kp": 1.0, "ki": 1.0, "kd": 1.0, "mu": 0.7, "alpha": 1.0, "lam": 1.0, "ks": 1.0})
    g = mj.make_gains(**table)
    np.testing.assert_array_equal(g.mu_s, g.mu)
    with pytest.raises(C.ConfigError, match="gains.ks"):
        C.validate_gains_table({"kp": 1.0, "ki": 1.0, "kd": 1.0, "mu": 0.7, "alpha": 1.0, "lam": 1.0})
