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

