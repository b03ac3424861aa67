"""marse_jax.hlo: reading compiled programs (the loops, copies and launch sites the benchmarks count)."""
import jax
import jax.numpy as jnp
import numpy as np

from marse_jax.hlo import census, computations, copies, launch_counts, traffic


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



def test_traffic_counts_result_and_operand_bytes():
    """A loop body of known shapes: an elementwise op on a (100, 8) float32 carry reads 3200 B and
    writes 3200 B per iteration; the bookkeeping ops (get-tuple-element, tuple) count nothing."""
    def f(x):
        return jax.lax.fori_loop(0, 3, lambda i, c: jnp.sin(c) * 2.0, x)

    hlo = jax.jit(f).lower(jnp.ones((100, 8), jnp.float32)).compile().as_text()
    rows = census(hlo)
    assert len(rows) == 1
    body = computations(hlo)[rows[0]["body"]]
    t = traffic(body)
    big = [r for r in t["top"] if r["bytes"] >= 6400]
    assert big and all(r["op"] in ("fusion", "sine", "multiply") for r in big), t
    assert 6400 <= t["bytes"] <= 6400 + 64, t  # the sine-and-scale pass, plus the loop counter's few bytes


def test_triton_launch_counts_follow_the_call_graph():
    """launch_counts on a hand-written module: a kernel in a function
    called twice from a helper that main calls three times runs 6 times per evaluation; one in main
    once; one in a function nobody calls counts once (an entry)."""
    tri = '  %0 = stablehlo.custom_call @__gpu$xla.gpu.triton(%arg0) {backend_config = ""}\n'
    text = ("module @m {\n"
            "  func.func public @main(%arg0: tensor<8xf64>) {\n" + tri +
            "    %1 = call @helper(%arg0) : (tensor<8xf64>) -> tensor<8xf64>\n"
            "    %2 = call @helper(%1) : (tensor<8xf64>) -> tensor<8xf64>\n"
            "    %3 = call @helper(%2) : (tensor<8xf64>) -> tensor<8xf64>\n  }\n"
            "  func.func private @helper(%arg0: tensor<8xf64>) {\n"
            "    %0 = call @launch(%arg0) : (tensor<8xf64>) -> tensor<8xf64>\n"
            "    %1 = call @launch(%0) : (tensor<8xf64>) -> tensor<8xf64>\n  }\n"
            "  func.func private @launch(%arg0: tensor<8xf64>) {\n" + tri + "  }\n"
            "  func.func private @orphan(%arg0: tensor<8xf64>) {\n" + tri + "  }\n}\n")
    assert launch_counts(text) == [1, 6, 1]


def test_copies_finds_the_history_copy_that_the_law_order_removes():
    """copies on the sampled loop (NCFPIDSMC, GL blocks of 16, 2 rollouts of 64
    periods): with the law reading the history before the update writes it (law_state off, the old
    order), XLA copies the (2, 7, 16) history buffer at every period -- the tool counts >= 64 such
    copies per call, each in a loop body run 64 times; with the law reading the updated buffer
    (Controller.law_state, the loop's order) there is no copy of it left, and the loop is the same."""
    import marse_jax as mj
    from marse_jax import controllers as C
    from marse_jax import references as RF

    p = mj.ideal(mj.etsmarse_params())
    g = C.make_gains(kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
    opts = C.ControlOptions(memory_s=0.05, gl_block=16, sign="tanh")
    cfg = mj.LoopConfig(mode="sampled", substeps=1, disturbance_sigma=0.5)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    ref = RF.hand_to_mouth()

    def run(ctrl):
        f = jax.jit(jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 0.064, k, cfg=cfg, options=opts, backend="ffi").q))
        rows = [r for r in copies(f.lower(keys).compile().as_text()) if r["shape"].startswith("f64[2,7,16]")]
        return sum(r["executions_per_call"] for r in rows), f(keys)

    n_old, q_old = run(C.NCFPIDSMC._replace(law_state=None))
    n_new, q_new = run(C.NCFPIDSMC)
    assert n_old >= 64, n_old  # (XLA:CPU, jax 0.10.2: 128, two per period)
    assert n_new == 0, n_new
    np.testing.assert_array_equal(np.asarray(q_new), np.asarray(q_old))
