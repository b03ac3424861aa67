"""The GL blocks' multiply-and-sum as a Pallas kernel (marse_jax.pallas_gl) against the complex
product it packs (numpy, complex128), central finite differences for its reverse mode, and its
Triton lowering (checked without a GPU). That the packed flush gives the GL sums of eq 35:
tests/test_fractional.py::test_gl_blocks_equal_offline (packed=True); the closed loop with it:
tests/test_pallas_plant.py and test_pallas_loop.py (the Pallas backends take it by default)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import pallas_gl, pallas_plant
from tests.fd import assert_grad_matches_fd


def _packed(rng, shape):
    return jnp.asarray(rng.normal(size=shape))


def _complex(Y):
    """Packed (..., 2, b) -> complex128 (..., b+1), in numpy (the layout of the module's docstring)."""
    Y = np.asarray(Y)
    re, im = Y[..., 0, :], Y[..., 1, :]
    out = np.zeros(Y.shape[:-2] + (Y.shape[-1] + 1,), complex)
    out[..., :-1] = re
    out[..., 1:-1] += 1j * im[..., 1:]
    out[..., -1] = im[..., 0]
    return out


@pytest.mark.parametrize("per_arm", [False, True])
def test_mulsum_is_the_complex_product_summed(per_arm):
    """Nested vmaps over (3, 5) arms, 7 components, P = 4 slots, n = 3 orders, b = 8 bins: every
    output bin equals sum_p S X in complex128 (bins 0 and b real)."""
    rng = np.random.default_rng(0)
    X = _packed(rng, (3, 5, 7, 4, 2, 8))
    S = _packed(rng, (3, 5, 7, 3, 4, 2, 8) if per_arm else (7, 3, 4, 2, 8))
    f = lambda x, s: pallas_gl.mulsum(x, s)
    if per_arm:
        Y = jax.vmap(jax.vmap(f))(X, S)
    else:
        Y = jax.vmap(jax.vmap(lambda x: f(x, S)))(X)
    Xc, Sc = _complex(X), _complex(S)
    ref = np.sum((Sc if per_arm else Sc[None, None]) * Xc[..., None, :, :], axis=-2)  # (3, 5, 7, 3, b+1)
    np.testing.assert_allclose(_complex(Y), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(pallas_gl.mulsum_xla(X, S)), np.asarray(Y), rtol=1e-12, atol=1e-12)
    # pack / unpack are inverse on spectra of real signals
    x = rng.normal(size=(7, 16))
    Xf = jnp.fft.rfft(jnp.asarray(x), n=16)
    np.testing.assert_allclose(np.asarray(pallas_gl.unpack(pallas_gl.pack(Xf))), np.asarray(Xf), atol=1e-12)


def test_mulsum_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    X0 = _packed(rng, (2, 7, 3, 2, 4))
    S0 = _packed(rng, (7, 2, 3, 2, 4))
    W = _packed(rng, (2, 7, 2, 2, 4))
    loss = lambda x, s: jnp.sum(W * jnp.sin(jax.vmap(lambda xx: pallas_gl.mulsum(xx, s.reshape(S0.shape)))(x.reshape(X0.shape))))
    xs, ss = X0.reshape(-1)[::7], S0.reshape(-1)[::5]  # a sample of components, to keep it short
    lx = jax.jit(lambda v, s: loss(X0.reshape(-1).at[::7].set(v), s))
    ls = jax.jit(lambda v: loss(X0.reshape(-1), S0.reshape(-1).at[::5].set(v)))
    assert_grad_matches_fd(lx, (xs, S0.reshape(-1)), [0], eps=1e-6, tol=1e-7)
    assert_grad_matches_fd(ls, (ss,), [0], eps=1e-6, tol=1e-7)


def test_mulsum_lowers_for_a_gpu(monkeypatch):
    """At the suite's shapes (b = 64, P = 16, 4 orders) in float32 with x64 off: one Triton kernel."""
    monkeypatch.setattr(pallas_plant, "_interpret", lambda interpret: False)
    with jax.enable_x64(False):
        X = jnp.zeros((4096, 7, 16, 2, 64), jnp.float32)
        S = jnp.zeros((7, 4, 16, 2, 64), jnp.float32)
        text = jax.jit(jax.vmap(lambda x: pallas_gl.mulsum(x, S))).trace(X).lower(lowering_platforms=("cuda",)).as_text()
    assert sum("xla.gpu.triton" in line for line in text.splitlines()) == 1
    with pytest.raises(ValueError, match="gl_block = 48"):  # Triton tiles: b a power of 2, said before lowering
        pallas_gl.mulsum(X[..., :48], S[..., :48])


def test_gl_flush_option():
    """"auto" takes the kernel for the GPU backends when the block is a power of 2 (Triton tiles)."""
    o = mj.ControlOptions(gl_block=64)
    assert o.resolved(mj.backends.pallas().gl_flush).gl_flush == "pallas"
    assert o.resolved(mj.backends.NATIVE.gl_flush).gl_flush == "xla" and o.resolved(mj.backends.FFI.gl_flush).gl_flush == "xla"
    assert mj.ControlOptions(gl_block=48).resolved("pallas").gl_flush == "xla"
    assert mj.ControlOptions(gl_block=0).resolved("pallas").gl_flush == "xla"
    assert mj.ControlOptions(gl_block=64, gl_flush="xla").resolved("pallas").gl_flush == "xla"
    with pytest.raises(ValueError, match="gl_flush"):
        mj.ControlOptions(gl_flush="cuda").validate()
