"""Parameter checks, the anthropometric arm, and the plant's non-idealities against their definitions."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax.params import SEGMENT_MASS_FRACTION


def test_defaults_follow_tables():
    p = mj.etsmarse_params()
    np.testing.assert_allclose(p.mass, [3.475, 3.737, 0, 2.066, 0, 0.779, 0.496])
    np.testing.assert_allclose(np.linalg.norm(p.com, axis=1), [0.0984, 0.1959, 0, 0.163, 0, 0.121, 0.0622])
    np.testing.assert_allclose(p.d, [0.145, 0, 0.25, 0, 0.267, 0, 0])
    np.testing.assert_allclose(np.degrees(p.q_max), [140, 140, 75, 120, 85, 20, 60])


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("mass", np.array([3.475, -1.0, 0, 2.066, 0, 0.779, 0.496]), "mass[1]"),
        ("inertia", np.tile(np.diag([1.0, 1.0, -0.1]), (7, 1, 1)), "inertia[0]"),
        ("inertia", np.tile(np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), (7, 1, 1)), "symmetric"),
        ("com", np.zeros((7, 2)), "ArmParams.com has shape"),
        ("d", np.zeros(6), "ArmParams.d has shape"),
        ("gravity", np.array([0.0, np.nan, -9.81]), "ArmParams.gravity"),
        ("friction_viscous", -np.ones(7), "friction_viscous"),
    ],
)
def test_bad_params_name_the_field(field, value, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        mj.etsmarse_params(**{field: value})


def test_unknown_override_is_refused():
    with pytest.raises(ValueError, match="unknown field"):
        mj.etsmarse_params(masses=np.ones(7))


def test_human_arm_adds_winter_masses_and_keeps_moments():
    p = mj.etsmarse_params()
    bm = 80.0
    ph = mj.add_human_arm(p, bm)
    added = float(jnp.sum(ph.mass - p.mass))
    assert added == pytest.approx(bm * sum(SEGMENT_MASS_FRACTION.values()))
    # First moments (m c) add up: link 2 carries the upper arm, 0.436 d_e from the shoulder.
    mc = ph.mass[1] * ph.com[1]
    expected = p.mass[1] * p.com[1] + bm * 0.028 * 0.436 * 0.25 * np.array([0, -1.0, 0])
    np.testing.assert_allclose(mc, expected, atol=1e-12)
    mj.validate_params(ph)
    # Differentiable in body mass: d(total mass)/d(body mass) = 0.05.
    g = jax.grad(lambda b: jnp.sum(mj.add_human_arm(p, b).mass))(bm)
    assert g == pytest.approx(0.05)


def test_combined_inertia_equals_point_masses_parallel_axis():
    # Two point masses (zero own inertia): inertia about their common COM is m1 m2 / (m1+m2) r^2.
    from marse_jax.params import combine_bodies

    z = jnp.zeros((3, 3))
    m, c, I = combine_bodies(2.0, jnp.array([0.0, 0, 0]), z, 3.0, jnp.array([1.0, 0, 0]), z)
    assert m == 5.0
    np.testing.assert_allclose(c, [0.6, 0, 0])
    np.testing.assert_allclose(np.diag(I), [0, 1.2, 1.2], atol=1e-14)


def test_friction_saturation_definitions():
    p = mj.etsmarse_params()
    qd = jnp.array([-2.0, -0.1, 0.0, 0.1, 2.0, 1.0, -1.0])
    F = mj.joint_friction(p, qd)
    np.testing.assert_allclose(F, p.friction_viscous * qd + p.friction_coulomb * np.sign(qd))
    Fs = mj.joint_friction(p, qd, smooth=1e-3)
    np.testing.assert_allclose(np.asarray(Fs)[[0, 4]], np.asarray(F)[[0, 4]], rtol=1e-12)  # far from 0, tanh == sign
    tau = jnp.array([100.0, -100.0, 5.0, -5.0, 0.0, 20.0, -20.0])
    np.testing.assert_allclose(mj.saturate(tau, p.torque_limit), np.clip(tau, -p.torque_limit, p.torque_limit))
    smooth = mj.saturate(tau, p.torque_limit, smooth=True)
    assert np.all(np.abs(smooth) < p.torque_limit)
    np.testing.assert_allclose(mj.saturate(tau, jnp.inf, smooth=True), tau)


def test_backlash_play_operator():
    w = 0.1
    x = jnp.concatenate([jnp.linspace(0, 1, 50), jnp.linspace(1, 0.5, 50)])
    y, ys = jnp.array(0.0), []
    for xi in x:
        y = mj.backlash(y, xi, w)
        ys.append(float(y))
    ys = np.array(ys)
    assert np.all(np.abs(np.asarray(x) - ys) <= w / 2 + 1e-15)
    # On the way up it trails by w/2; after reversal it stays put until x has come back by w.
    assert ys[49] == pytest.approx(1 - w / 2)
    back = np.asarray(x[50:])
    still = back > 1 - w
    np.testing.assert_allclose(ys[50:][still], 1 - w / 2)
    assert mj.backlash(0.3, 0.7, 0.0) == pytest.approx(0.7)


def test_disturbance_statistics():
    E = mj.disturbance(jax.random.PRNGKey(0), (200_000,), sigma=0.5)
    # Standard error of the std estimate is sigma / sqrt(2n) ~ 8e-4.
    assert float(jnp.std(E)) == pytest.approx(0.5, abs=5e-3)
    assert abs(float(jnp.mean(E))) < 5e-3


def test_step_rejects_unknown_method():
    p = mj.etsmarse_params()
    with pytest.raises(ValueError, match="method"):
        mj.step(p, jnp.zeros(7), jnp.zeros(7), jnp.zeros(7), 1e-3, method="rk45")
