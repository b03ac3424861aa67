"""The benchmark helpers that read compiled programs (benchmarks/kernels.py)."""
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.kernels import census  # noqa: E402


def test_census_finds_each_scan_and_its_trip_count():
    """Two nested scans of known lengths: the census names two loops with those trip counts,
    and the inner body holds its ops (in one or more fusions), not a loop."""

    def f(x):
        def inner(c, _):
            return jnp.sin(c) * jnp.cos(c) + 1.0, None

        def outer(c, _):
            return jax.lax.scan(inner, c, None, length=13)[0] * 0.5, None

        return jax.lax.scan(outer, x, None, length=7)[0]

    rows = census(jax.jit(f).lower(jnp.ones(5)).compile().as_text())
    trips = sorted(r["trip_count"] for r in rows)
    assert trips == [7, 13], rows
    inner = next(r for r in rows if r["trip_count"] == 13)
    assert inner["launches"] >= 1 and "while" not in inner["ops"]
    outer = next(r for r in rows if r["trip_count"] == 7)
    assert outer["ops"].get("while", 0) + outer["ops"].get("call", 0) >= 1  # XLA:CPU may wrap the inner loop in a call


def test_pallas_plant_step_equals_plant_step():
    """The fused-kernel RK4 step (benchmarks/pallas_plant.py, Pallas' interpreter on a CPU) against
    marse_jax.plant.step at random states with friction, a batch that is no multiple of the block."""
    import numpy as np
    import pytest

    import marse_jax as mj
    from benchmarks.pallas_plant import make_step
    from marse_jax import plant

    p = mj.add_human_arm(mj.etsmarse_params(), 75.0)._replace(friction_viscous=jnp.full(7, 0.3), friction_coulomb=jnp.full(7, 0.2))
    rng = np.random.default_rng(3)
    B = 70
    q, v, f = (jnp.asarray(x) for x in (rng.uniform(-1, 1, (B, 7)), rng.normal(size=(B, 7)), 3 * rng.normal(size=(B, 7))))
    rq, rv = jax.vmap(lambda a, b, c: plant.step(p, a, b, c, 1e-3, "rk4"))(q, v, f)
    for loop_stages in (False, True):
        q1, v1 = jax.jit(make_step(p, 1e-3, block=32, loop_stages=loop_stages))(q, v, f)
        np.testing.assert_allclose(q1, rq, rtol=0, atol=1e-13, err_msg=f"loop_stages={loop_stages}")
        np.testing.assert_allclose(v1, rv, rtol=0, atol=1e-12, err_msg=f"loop_stages={loop_stages}")
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda m: make_step(p._replace(mass=m), 1e-3))(p.mass)


def test_pallas_plant_step_lowers_for_a_gpu():
    """Every op of the kernel has a Triton lowering: lowering for CUDA (no GPU needed) succeeds."""
    import marse_jax as mj
    from benchmarks.pallas_plant import make_step

    p = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), mj.add_human_arm(mj.etsmarse_params(), 75.0))
    q = jnp.zeros((256, 7), jnp.float32)
    for loop_stages in (False, True):
        text = jax.jit(make_step(p, 1e-3, interpret=False, loop_stages=loop_stages)).trace(q, q, q).lower(
            lowering_platforms=("cuda",)).as_text()
        assert "triton" in text
