"""The fused control period (marse_jax.pallas_loop: backlash, GL block sums, law, nominal inverse
dynamics, saturation, update and plant substeps as one Pallas kernel) against the native loop,
whose dynamics are held to MuJoCo and whose GL sums to closed forms elsewhere. Off a GPU the kernel
runs in Pallas' interpreter; that it lowers for CUDA (Triton) is checked without a GPU. Timings:
benchmarks/suite.py (ours-fused) and fused_sweep.py on a GPU."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import pallas_loop, pallas_plant
from marse_jax.references import hand_to_mouth


def _plant():
    p = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    return p._replace(friction_viscous=p.friction_viscous + 0.3, friction_coulomb=p.friction_coulomb + 0.2,
                      backlash=jnp.full(7, 0.002), torque_limit=jnp.full(7, 12.0))


GAINS = dict(kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
# every branch of the kernel: the three controllers, both integrators, one and two substeps, the three
# switching functions (sat: in the traced-parameter test), eq 8's two readings, a separate surface order, nominal friction off, a shared
# and a per-joint disturbance, exact and smooth plant friction
CASES = [
    ("NCFPIDSMC", dict(integrator="rk4", substeps=2), dict(sign="exact")),
    # slow (~30 s): the NFSMC law's branches of the kernel; NCFPIDSMC (the default scenario's and the
    # GPU config's controller) holds the kernel in the default suite
    pytest.param("NFSMC", dict(integrator="euler", substeps=1, disturbance_shared=False, friction_smooth=0.01),
                 dict(sign="tanh", eq8="derivative", share_mu=False, model_friction=False), marks=pytest.mark.slow),
    pytest.param("FPID", dict(integrator="rk4", substeps=1), {}, marks=pytest.mark.slow),  # (the smallest branch: slow)
]


@pytest.mark.parametrize("name,loop,opt", CASES, ids=["NCFPIDSMC", "NFSMC", "FPID"])
def test_fused_rollout_equals_native(name, loop, opt, monkeypatch):
    """Five closed loops of 0.1 s (a batch that is no multiple of the kernel's 128 arms), GL blocks of
    8 over a 30-sample memory, saturation and backlash active: q, qd, u and s equal the native loop's
    to rounding, and so do the divergence flags."""
    _fused_equals_native(name, loop, opt, "tile", monkeypatch)


@pytest.mark.slow  # ~20 s each
def test_fused_loop_form_of_the_near_products(monkeypatch):
    """pallas_loop.NEAR = "loop" (the block's direct products as a loop, a benchmark alternative to
    the default tile form): the same rollout as the native loop's, and one kernel per period."""
    _fused_equals_native(*CASES[0], "loop", monkeypatch)
    _lowers_to_one_kernel("loop", False, monkeypatch)


def _fused_equals_native(name, loop, opt, near, monkeypatch):
    monkeypatch.setattr(pallas_loop, "NEAR", near)
    p = _plant()
    ctrl, ref = mj.get_controller(name), hand_to_mouth()
    g = mj.make_gains(**GAINS, mu_s=0.7)
    cfg = mj.LoopConfig(mode="sampled", disturbance_sigma=0.5, **loop)
    opts = mj.ControlOptions(memory_s=0.03, gl_block=8, **opt)
    keys = jax.random.split(jax.random.key(1), 5)
    # The arm starts moving (0.05 rad/s per joint): at rest the exact signs of the law (sign="exact") and
    # of the plant's Coulomb friction read rounding noise in the first period, and two forms of the
    # model need not round alike (with the kernel's mass matrix by the composite-rigid-body algorithm,
    # pallas_plant.MASS_MATRIX, the native loop's by Newton-Euler columns, the two parted by 1e-5 rad
    # in the first period from rest; moving, they agree to 1e-11).
    qd0 = jnp.full(7, 0.05)
    run = lambda be: jax.jit(jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.1, k, cfg=cfg, options=opts, qd0=qd0,
                                                           backend=be)))(keys)
    a, b = run("native"), run("fused")
    # u to 1e-9 of its largest value (12 N m at the limit): the two round differently and the law scales
    # a state's rounding by its gains and the model (NFSMC, moving: 1.4e-9 N m apart at the last step)
    for f, tol in (("q", 1e-11), ("qd", 1e-9), ("u", 1e-9 * float(jnp.max(jnp.abs(a.u)))), ("s", 1e-9)):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=tol, err_msg=f"{f} ({near})")
    np.testing.assert_array_equal(b.diverged, a.diverged)
    assert float(jnp.max(jnp.abs(a.u))) >= 12.0 - 1e-9 or name == "FPID"  # the saturation acted
    assert float(jnp.max(jnp.abs(a.q))) > 1e-2


@pytest.mark.slow  # ~25 s; tuning and Monte-Carlo hand draws over as families (test_fused_with_drawn_families)
def test_fused_with_traced_parameters_gains_and_orders():
    """As in a Monte-Carlo run or a tuning batch: the plant and the nominal model drawn per rollout
    (kernel operands, not constants), and gains -- the fractional order too, so the GL weights -- one
    set per rollout; equal to the native loop."""
    base = _plant()
    ctrl, ref = mj.get_controller("NCFPIDSMC"), hand_to_mouth()
    cfg = mj.LoopConfig(mode="sampled", disturbance_sigma=0.5, integrator="euler", substeps=1, friction_smooth=0.01)
    opts = mj.ControlOptions(memory_s=0.03, gl_block=8, sign="sat")
    keys = jax.random.split(jax.random.key(2), 3)
    scale, mus = jnp.array([0.8, 1.0, 1.3]), jnp.array([0.4, 0.5, 0.7])

    def one(s, mu, k, be):
        pp = base._replace(mass=base.mass * s, friction_viscous=base.friction_viscous * s)
        nom = base._replace(mass=base.mass * (2.0 - s))
        g = mj.make_gains(**{**GAINS, "mu": mu})
        return mj.rollout(pp, nom, ctrl, g, ref, 0.064, k, cfg=cfg, options=opts, backend=be)

    a, b = (jax.jit(jax.vmap(lambda s, m, k, be=be: one(s, m, k, be)))(scale, mus, keys) for be in ("native", "fused"))
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-11)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)
    assert float(jnp.max(jnp.abs(a.q[0] - a.q[2]))) > 1e-4  # the draws changed the loop


@pytest.mark.slow  # ~35-70 s; the kernels' family form is held to the XLA step in the default suite (test_draws)
def test_fused_with_drawn_families(monkeypatch):
    """Tuning's and Monte-Carlo's draws (marse_jax.draws.Drawn: the family compiled in, z per arm
    the only operands): plant in (body mass, friction scale) and nominal model in its mass error,
    equal to the native loop on the same parameters (which reads the Drawn as its ArmParams)."""
    base = _plant()
    fp = mj.draws.Family(lambda z: mj.scale_params(mj.add_human_arm(base, z[0]), 1.0, z[1]), 2, scale=(70.0, 1.0))
    fm = mj.draws.Family(lambda z: mj.scale_params(base, 1.0 + z[0], 1.0), 1, scale=(0.2,))
    ctrl, ref = mj.get_controller("NCFPIDSMC"), hand_to_mouth()
    # (smooth plant friction: starting at rest, the exact Coulomb sign of a velocity of 1e-18 of
    # either sign is +-F_c, so rounding alone would part any two forms of the plant)
    cfg = mj.LoopConfig(mode="sampled", disturbance_sigma=0.5, integrator="euler", substeps=1, friction_smooth=0.01)
    opts = mj.ControlOptions(memory_s=0.03, gl_block=8, sign="tanh")
    keys = jax.random.split(jax.random.key(3), 3)
    z = jnp.array([[50.0, 0.7], [70.0, 1.0], [95.0, 1.4]])
    err = jnp.array([-0.2, 0.0, 0.25])
    g = mj.make_gains(**GAINS)

    def one(zp, e, k, be):
        return mj.rollout(fp(zp), fm(e[None]), ctrl, g, ref, 0.064, k, cfg=cfg, options=opts, backend=be)

    # nested vmaps, the draws outside, two noise keys per draw inside: the draws' operands are shared
    # by the inner vmap and batched by the outer one (as a rollout's draw is under parallel windows)
    seen, op = [], pallas_loop._op
    monkeypatch.setattr(pallas_loop, "_op", lambda *a: seen.append(a[-2:]) or op(*a))
    keys = keys[:2]
    a, b = (jax.jit(jax.vmap(lambda zp, e, be=be: jax.vmap(lambda k: one(zp, e, k, be))(keys)))(z, err) for be in ("native", "fused"))
    assert seen and all(f == (fp, fm) for f in seen)  # the kernel got the families, not the parameters as operands
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-11)
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)
    assert float(jnp.max(jnp.abs(a.q[0, 0] - a.q[2, 0]))) > 1e-4  # the draws changed the loop


def test_fused_kernel_lowers_for_a_gpu(monkeypatch):
    """The float32 loop lowers for CUDA without a GPU, x64 off as there, with the parameters compiled
    in and drawn: ONE Triton kernel per control period, its block buffer updated in place (aliased)."""
    for drawn in (False, True):
        _lowers_to_one_kernel("tile", drawn, monkeypatch)


@pytest.mark.slow  # ~30 s; the adjoint kernels' lowering: test_pallas_plant.test_kernels_lower_for_a_gpu
def test_fused_reverse_mode_lowers_for_a_gpu(monkeypatch):
    """value_and_grad through the fused loop lowers for CUDA: the backward pass is the XLA control
    period with the Pallas plant's kernels and their adjoint kernels."""
    monkeypatch.setattr(pallas_loop, "_interpret", lambda interpret: False)
    with jax.enable_x64(False):
        p, g, ctrl, ref, cfg, opts, keys = _gpu_case()
        # reverse mode lowers too: the backward pass is the XLA control period with the Pallas plant's
        # kernels and their adjoint kernels (besides the fused kernel and the flush's sum); Euler: the
        # same ops as RK4's adjoint, a quarter of the code to lower
        monkeypatch.setattr(pallas_plant, "_interpret", lambda interpret: False)
        cfg_e = cfg._replace(integrator="euler")
        loss = lambda g: jnp.mean(jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.032, k, cfg=cfg_e, options=opts, backend="fused").e)(keys) ** 2)
        text = jax.jit(jax.grad(loss)).trace(g).lower(lowering_platforms=("cuda",)).as_text()
        assert sum("xla.gpu.triton" in line for line in text.splitlines()) >= 5


def _gpu_case():
    """float32 (call under jax.enable_x64(False)): plant, gains, controller, reference, loop, options,
    and 256 keys."""
    p = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _plant())
    g = mj.make_gains(dtype=jnp.float32, **GAINS)
    ctrl, ref = mj.get_controller("NCFPIDSMC"), hand_to_mouth()
    cfg = mj.LoopConfig(mode="sampled", substeps=1, disturbance_sigma=0.5, integrator="rk4")
    opts = mj.ControlOptions(memory_s=0.1, gl_block=16)
    return p, g, ctrl, ref, cfg, opts, jax.random.split(jax.random.key(0), 256)


def _lowers_to_one_kernel(near, drawn, monkeypatch):
    monkeypatch.setattr(pallas_loop, "_interpret", lambda interpret: False)
    monkeypatch.setattr(pallas_loop, "NEAR", near)
    with jax.enable_x64(False):
        p, g, ctrl, ref, cfg, opts, keys = _gpu_case()
        masses = jnp.linspace(0.8, 1.2, 256, dtype=jnp.float32)
        f = jax.vmap(lambda m, k: mj.rollout(p._replace(mass=p.mass * m) if drawn else p, p, ctrl, g, ref, 0.032, k, cfg=cfg,
                                             options=opts, backend="fused").q[-1])
        text = jax.jit(f).trace(masses, keys).lower(lowering_platforms=("cuda",)).as_text()
    calls = [line for line in text.splitlines() if "xla.gpu.triton" in line]
    assert len(calls) == 1, f"expected one kernel, found {len(calls)} ({near}, drawn={drawn})"
    assert "output_operand_aliases" in calls[0]


def test_fused_refuses_what_it_cannot_run():
    p, g, ref, k = _plant(), mj.paper_gains(), hand_to_mouth(), jax.random.key(0)
    ok = dict(cfg=mj.LoopConfig(mode="sampled"), options=mj.ControlOptions(gl_block=8))
    for ctrl, kw, match in (("PID", {}, "fractional controllers"),
                            ("NCFPIDSMC", dict(options=mj.ControlOptions(gl_block=0)), "gl_block"),
                            ("NCFPIDSMC", dict(options=mj.ControlOptions(gl_block=8, fractional="caputo")), "fractional='gl'"),
                            ("NCFPIDSMC", dict(cfg=mj.LoopConfig(mode="continuous")), "sampled")):
        with pytest.raises(ValueError, match=match):
            mj.rollout(p, p, mj.get_controller(ctrl), g, ref, 0.01, k, **{**ok, **kw}, backend="fused")
