"""MJX as the plant: the same closed loops on both backends, and gradients through MJX."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import controllers as C
from marse_jax import loop as R
from marse_jax import references as RF

PLANT = mj.add_human_arm(mj.ideal(mj.etsmarse_params()), 75.0)
CT_GAINS = C.make_gains(kp=100.0, ki=0.0, kd=20.0, mu=1.0, alpha=0.0, lam=0.0, ks=0.0)

# Tolerance. The two backends' rigid-body terms differ by the massless-link stand-in of the MJCF
# (1e-14 kg, 1e-14 kg m^2; test_dynamics: M within 2.4e-14, bias within 2.0e-13 of MuJoCo), i.e. a
# relative model error ~1e-13 per step. A stable loop carries that through 1000 steps as a drift
# of the same order; 1e-8 rad leaves five orders of margin for rounding in two different
# recursions, and is still 10^4 below the change a 1 % heavier forearm makes (asserted below, so
# that the comparison can fail).
TOL = 1e-8


def _pair(name, gains, cfg, ref, duration=1.0, plant=PLANT, qd0=None):
    ctrl = C.get_controller(name)
    f = lambda backend: jax.jit(lambda g: R.rollout(plant, PLANT, ctrl, g, ref, duration, cfg=cfg, qd0=qd0, backend=backend))(gains)
    return f("native"), f("mjx")


@pytest.mark.parametrize("name, gains, ref", [
    pytest.param("CTPD", CT_GAINS, RF.hand_to_mouth(), marks=pytest.mark.slow),  # (~20-45 s; the plant agreement is the NCFPIDSMC case's too)
    ("NCFPIDSMC", C.paper_gains(), RF.sine()),
])
def test_continuous_loop_agrees_on_both_backends(name, gains, ref):
    cfg = R.LoopConfig(mode="continuous", h=1e-3)
    a, b = _pair(name, gains, cfg, ref)
    assert not bool(a.diverged) and not bool(b.diverged)
    assert np.abs(np.asarray(a.e)).max() > 1e-3  # the loop is doing something
    np.testing.assert_allclose(b.q, a.q, atol=TOL, rtol=0)
    np.testing.assert_allclose(b.qd, a.qd, atol=100 * TOL, rtol=0)
    # Sensitivity: a 1 % heavier link 4 (the forearm) moves the trajectory far beyond TOL.
    heavier = PLANT._replace(mass=PLANT.mass.at[3].multiply(1.01))
    ctrl = C.get_controller(name)
    c = jax.jit(lambda g: R.rollout(heavier, PLANT, ctrl, g, ref, 1.0, cfg=cfg))(gains)
    assert np.abs(np.asarray(c.q) - np.asarray(a.q)).max() > 1e4 * TOL


def test_sampled_loop_agrees_on_both_backends_with_euler_substeps():
    """Sampled-data NCFPIDSMC at 1 kHz with saturation, backlash and friction on: with the
    semi-implicit Euler substep both backends hold friction over the substep the same way.

    The arm starts moving (0.05 rad/s per joint). From rest at the reference's first pose, joint
    7's first torque is ~1e-14 N m, so its velocity after a substep is rounding noise, and the
    Coulomb term sign(qd) takes that noise's sign: a 0.1 N m swing that the loop then carries. The
    two backends' programs agree on that sign at XLA's default optimisation level and not at LLVM
    -O0 (measured: joint 7's velocity after the first period 0.00873 vs -0.00304 rad/s)."""
    plant = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    cfg = R.LoopConfig(mode="sampled", h=1e-3, substeps=2, integrator="euler")
    gains = C.make_gains(kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
    a, b = _pair("NCFPIDSMC", gains, cfg, RF.hand_to_mouth(), plant=plant, qd0=jnp.full(7, 0.05))
    assert not bool(a.diverged)
    np.testing.assert_allclose(b.q, a.q, atol=TOL, rtol=0)
    np.testing.assert_allclose(b.u, a.u, atol=1e-6, rtol=0)


@pytest.mark.slow  # ~170 s on 2 cores, nearly all of it compiling the reverse pass through mjx.step
def test_gradient_through_mjx_matches_native():
    """d(tracking cost)/d(gains) through mjx.step (reverse mode) against the native plant's, 100
    sampled steps, RK4 substeps (MJX holds friction over the substep, so the plant here has no
    friction: then the two RK4s are the same scheme)."""
    plant = PLANT._replace(friction_viscous=jnp.zeros(7), friction_coulomb=jnp.zeros(7))
    cfg = R.LoopConfig(mode="sampled", h=1e-3, substeps=2)
    ctrl = C.get_controller("NCFPIDSMC")
    gains = C.make_gains(kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
    opts = C.ControlOptions(sign="tanh", phi=0.1, memory_s=0.05)
    ref = RF.hand_to_mouth()

    def cost(g, backend):
        tr = R.rollout(plant, plant, ctrl, g, ref, 0.1, cfg=cfg, options=opts, backend=backend)
        return jnp.mean(jnp.sum(tr.e**2, axis=1))

    ga = jax.jit(jax.grad(lambda g: cost(g, "native")))(gains)
    gb = jax.jit(jax.grad(lambda g: cost(g, "mjx")))(gains)
    for k in ("kp", "ki", "kd", "mu", "alpha", "lam", "ks"):
        a, b = np.asarray(getattr(ga, k)), np.asarray(getattr(gb, k))
        assert np.linalg.norm(a) > 0, k
        assert np.linalg.norm(a - b) <= 1e-6 * np.linalg.norm(a), (k, a, b)
