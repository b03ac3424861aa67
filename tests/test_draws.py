"""marse_jax.draws (plant draws as an affine family of a few scalars) against closed forms, the XLA
plant and finite differences; the Pallas kernels' family form against the XLA step."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from fd import assert_grad_matches_fd
from marse_jax import draws, pallas_plant, plant
from marse_jax.params import SEGMENT_MASS_FRACTION

ROBOT = mj.etsmarse_params()


def _family(robot=ROBOT):
    return draws.Family(lambda z: mj.scale_params(mj.add_human_arm(robot, z[0]), 1.0, z[1]), 2, scale=(80.0, 1.0))


def test_the_tuning_draw_is_affine_with_winters_fractions():
    """d(link mass)/d(body mass) is Winter's segment fraction on the links that carry a segment (2,
    4, 7) and zero elsewhere; friction is linear in its scale with the robot's coefficients; the
    first moment and the inertia about the link origin are the segments' (a cylinder on its axis)
    -- closed forms, not the family's own arithmetic."""
    F = _family()
    dm = F.coef[0]["m"]
    want = np.zeros(7)
    want[[1, 3, 6]] = [SEGMENT_MASS_FRACTION[s] for s in ("upper_arm", "forearm", "hand")]
    np.testing.assert_allclose(dm, want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(F.coef[1]["fv"], np.asarray(ROBOT.friction_viscous), rtol=1e-12)
    np.testing.assert_allclose(F.coef[1]["fc"], np.asarray(ROBOT.friction_coulomb), rtol=1e-12)
    np.testing.assert_array_equal(F.coef[1]["m"], 0.0)
    # the hand on link 7: mass 0.006 b at 0.506 x 0.19 m along x; about the origin, a cylinder's
    # inertia shifted along its axis: I_xx = m r^2 / 2, I_yy = I_zz = m (3 r^2 + L^2) / 12 + m x^2
    m, x, r, L = 0.006, 0.506 * 0.19, 0.045, 0.19
    np.testing.assert_allclose(F.coef[0]["h"][6], [m * x, 0, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.diag(F.coef[0]["I_o"][6]), [m * r**2 / 2] + [m * (3 * r**2 + L**2) / 12 + m * x**2] * 2,
                               rtol=1e-12)
    # and the family reproduces make(z) far from where it was measured
    z = np.array([130.0, 2.5])
    got = draws.inertial(jax.tree.map(np.asarray, F.make(z)))
    for n, v in F.affine(z).items():
        np.testing.assert_allclose(v, got[n], rtol=1e-12, atol=1e-14, err_msg=n)


def test_bad_families_are_refused_naming_the_problem():
    with pytest.raises(ValueError, match="not affine.*'m'"):  # a mass quadratic in z
        draws.Family(lambda z: ROBOT._replace(mass=ROBOT.mass * (1 + z[0] ** 2)), 1)
    with pytest.raises(ValueError, match="'d' depends on z"):  # a draw may not move the kinematics
        draws.Family(lambda z: ROBOT._replace(d=ROBOT.d * (1 + z[0])), 1)
    with pytest.raises(ValueError, match="must end in 2"):
        _family()(jnp.ones(3))


def test_a_drawn_plant_reads_and_batches_as_its_params():
    F = _family()
    d = F(jnp.array([[60.0, 0.7], [95.0, 1.3]]))
    want = jax.vmap(lambda b, f: mj.scale_params(mj.add_human_arm(ROBOT, b), 1.0, f))(jnp.array([60.0, 95.0]), jnp.array([0.7, 1.3]))
    for k in mj.ArmParams._fields:
        np.testing.assert_array_equal(getattr(d, k), getattr(want, k), err_msg=k)
    one = jax.tree.map(lambda x: x[1], d)
    assert isinstance(one, draws.Drawn) and one.family == F and one.mass.shape == (7,)
    np.testing.assert_array_equal(one.z, [95.0, 1.3])
    assert draws.params_of(one) is one.params and draws.params_of(ROBOT) is ROBOT


def test_the_kernels_family_form_equals_the_xla_step(monkeypatch):
    """pallas_plant.step given Drawn plants (the family compiled in, z the only operands) against
    plant.step on their ArmParams (add_human_arm's own arithmetic)."""
    _family_form(monkeypatch, grad=False)


@pytest.mark.slow  # ~35 s; the adjoint kernel against FD in the default suite: test_pallas_plant
def test_the_kernels_family_form_gradient_equals_finite_differences_and_the_xla_gradient(monkeypatch):
    """d/dz and d/dq through the family form's adjoint kernel against central differences of the
    kernel, and d/dz against the XLA step's gradient."""
    _family_form(monkeypatch, grad=True)


def _family_form(monkeypatch, grad):
    F = _family()
    seen = []
    sources = pallas_plant._sources
    monkeypatch.setattr(pallas_plant, "_sources", lambda *a, **k: seen.append(sources(*a, **k)) or seen[-1])
    rng = np.random.default_rng(4)
    z = jnp.array([[50.0, 0.5], [80.0, 1.0], [110.0, 1.5]])
    q, v, t = (jnp.asarray(rng.normal(size=(3, 7))) for _ in range(3))
    run = lambda f, pp: jax.jit(jax.vmap(lambda p, a, b, c: f(p, a, b, c, 1e-3, "euler", friction_smooth=0.05)))(pp, q, v, t)
    for x, y in zip(run(pallas_plant.step, F(z)), run(plant.step, F(z).params)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)
    assert seen and seen[-1][2] == F and len(seen[-1][3]) == 2, "expected the family form (two operand rows)"
    if not grad:
        return
    w = jnp.asarray(rng.normal(size=7))
    loss = jax.jit(lambda zz, qq: jnp.dot(w, pallas_plant.step(F(zz), qq, v[0], t[0], 1e-2, "euler", friction_smooth=0.05)[1]))
    assert_grad_matches_fd(loss, (z[1], q[0]), (0, 1))
    xla = lambda zz: jnp.dot(w, plant.step(F(zz).params, q[0], v[0], t[0], 1e-2, "euler", friction_smooth=0.05)[1])
    np.testing.assert_allclose(jax.grad(lambda zz: loss(zz, q[0]))(z[1]), jax.grad(xla)(z[1]), rtol=1e-9)


def test_rollout_cost_refuses_a_family_of_other_kinematics():
    from marse_jax import config as C
    from tuning import loss as L

    sc = L.make_scenario(C.validate_tuning({"scenario": {"duration": 0.01}}))
    other = _family(ROBOT._replace(d=ROBOT.d * 1.01))
    with pytest.raises(ValueError, match="'d' differs"):
        L.rollout_cost(mj.paper_gains(), other(jnp.array([75.0, 1.0])), jax.random.PRNGKey(0), sc, 0.1)
