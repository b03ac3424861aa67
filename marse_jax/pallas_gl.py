"""The GL blocks' frequency-domain multiply-and-sum as one Pallas kernel (``ControlOptions.gl_flush = "pallas"``).

A flush of :class:`marse_jax.fractional.GLBlocks` computes, per component and order, the spectrum
Y[f] = sum_p S[p, f] X[p, f] of the far part: the P weight spectra S of the order times the P block
spectra X in the delay line. That sum reads the whole delay line (P (b+1) complex numbers per
component, ~58 KB per arm for L = 1000), once per block. Written in XLA it ran at ~1/6 of the
GPU's memory bandwidth (benchmarks/profile.py on an H200: 1.26 ns per arm-step, a quarter of the
Pallas loop's step at batch 65 536; benchmarks/flush.py: no XLA form of it did better). Here each
program reads its arms' delay line of one component once, as (arms, b) tiles, and accumulates
the n orders' products in registers.

Triton has no complex numbers, so the spectra are stored *packed* as float (..., 2, b): row 0 the
real parts of bins 0..b-1, row 1 the imaginary parts of bins 1..b-1 with the (real) Nyquist bin b
in the place of bin 0's (zero) imaginary part. Bins 0 and b are real for a real signal, so their
products are real too: the kernel multiplies them as such (:func:`pack`, :func:`unpack`).

Reverse mode: a ``custom_vjp`` with the VJP of :func:`mulsum_xla` (the same sum in jnp, also the
reference of the tests). Off a GPU the kernel runs in Pallas' interpreter.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

ARMS = 32  # arms per program at most (a power of 2 dividing the batch is taken)
NUM_WARPS = 4


def pack(X):
    """Complex spectra (..., b+1) of real signals -> packed float (..., 2, b)."""
    b = X.shape[-1] - 1
    re = X.real[..., :b]
    im = jnp.concatenate([X.real[..., b:], X.imag[..., 1:b]], -1)
    return jnp.stack([re, im], -2)


def unpack(Y):
    """Packed (..., 2, b) -> complex (..., b+1)."""
    re, im = Y[..., 0, :], Y[..., 1, :]
    zero = jnp.zeros_like(re[..., :1])
    return jax.lax.complex(jnp.concatenate([re, im[..., :1]], -1), jnp.concatenate([zero, im[..., 1:], zero], -1))


def mulsum_xla(X, S):
    """sum_p S[..., o, p, :] * X[..., p, :] for packed spectra: X S + (P, 2, b), S S' + (n, P, 2, b)
    -> S + (n, 2, b). The reference of the kernel, and its reverse mode."""
    xr, xi = X[..., None, :, 0, :], X[..., None, :, 1, :]
    sr, si = S[..., 0, :], S[..., 1, :]
    first = jnp.arange(X.shape[-1]) == 0  # bins 0 (row 0) and b (row 1): real products
    yr = jnp.sum(jnp.where(first, sr * xr, sr * xr - si * xi), -2)
    yi = jnp.sum(jnp.where(first, si * xi, sr * xi + si * xr), -2)
    return jnp.stack([yr, yi], -2)


def _arms(B: int) -> int:
    a = ARMS
    while B % a:
        a //= 2
    return a


@functools.lru_cache(maxsize=16)
def _op(P: int, n: int, b: int, interpret: bool):
    from jax.experimental import pallas as pl

    w = 2 * b

    def kernel(x_ref, s_ref, o_ref):
        rows = x_ref.shape[0]
        first = jax.lax.broadcasted_iota(jnp.int32, (rows, b), 1) == 0

        def body(p, acc):
            xr, xi = x_ref[:, pl.ds(p * w, b)], x_ref[:, pl.ds(p * w + b, b)]
            out = []
            for o in range(n):
                sr, si = s_ref[:, pl.ds((o * P + p) * w, b)], s_ref[:, pl.ds((o * P + p) * w + b, b)]
                out.append(acc[2 * o] + jnp.where(first, sr * xr, sr * xr - si * xi))
                out.append(acc[2 * o + 1] + jnp.where(first, si * xi, sr * xi + si * xr))
            return out

        z = jnp.zeros((rows, b), o_ref.dtype)
        acc = jax.lax.fori_loop(0, P, body, [z] * (2 * n))
        for o in range(n):
            o_ref[:, o * w:o * w + b] = acc[2 * o]
            o_ref[:, o * w + b:(o + 1) * w] = acc[2 * o + 1]

    def launch(X, S):
        lead = X.shape[:-4]  # X: lead + (c, P, 2, b); S: lead or () + (c, n, P, 2, b)
        c = X.shape[-4]
        B = int(np.prod(lead, dtype=np.int64)) if lead else 1
        a = _arms(B)
        x = X.reshape(B, c * P * w)
        shared = S.shape[:-5] == ()
        if shared:
            s, sspec = S.reshape(1, c * n * P * w), pl.BlockSpec((1, n * P * w), lambda i, j: (0, j))
        else:
            s = jnp.broadcast_to(S, lead + S.shape[-5:]).reshape(B, c * n * P * w)
            sspec = pl.BlockSpec((a, n * P * w), lambda i, j: (i, j))
        params = None
        if not interpret:
            from jax.experimental.pallas import triton as plt

            params = plt.CompilerParams(num_warps=NUM_WARPS, num_stages=1)
        y = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((B, c * n * w), X.dtype), grid=(B // a, c),
                           in_specs=[pl.BlockSpec((a, P * w), lambda i, j: (i, j)), sspec],
                           out_specs=pl.BlockSpec((a, n * w), lambda i, j: (i, j)), interpret=interpret,
                           compiler_params=params)(x, s.astype(X.dtype))
        return y.reshape(lead + (c, n, 2, b))

    @jax.custom_batching.custom_vmap
    def op(X, S):
        return launch(X, S)

    @op.def_vmap
    def _rule(axis_size, in_batched, X, S):
        # one more leading axis on the batched operands (the delay line always is), the shared
        # weight spectra stay one copy; op again, so nested vmaps end in one launch
        xb, sb = in_batched
        X = X if xb else jnp.broadcast_to(X, (axis_size,) + X.shape)
        if sb:  # S's new axis is X's new axis; X may have more leading axes than S
            S = S.reshape(S.shape[:1] + (1,) * ((X.ndim - 4) - (S.ndim - 5)) + S.shape[1:])
            S = jnp.broadcast_to(S, X.shape[:-4] + S.shape[-5:])
        return op(X, S), True

    return op


def mulsum(X, S, interpret=None):
    """:func:`mulsum_xla` as one Pallas kernel for the whole batch: X (..., c, P, 2, b) the delay
    lines of c components, S (c, n, P, 2, b) the weight spectra (or one set per arm, with X's
    leading shape) -> (..., c, n, 2, b)."""
    from .pallas_plant import _interpret

    P, b = X.shape[-3], X.shape[-1]
    n = S.shape[-4]
    if X.shape[-2] != 2 or S.shape[-2:] != (2, b) or S.shape[-3] != P or S.shape[-5] != X.shape[-4]:
        raise ValueError(f"pallas_gl.mulsum: packed shapes (..., c, P, 2, b) and (c, n, P, 2, b) expected; got {X.shape}, {S.shape}")
    interp = _interpret(interpret)
    if not interp and b & (b - 1):
        raise ValueError(f"pallas_gl.mulsum: the GPU kernel needs a block of 2^k samples (Triton tiles); ControlOptions.gl_block = {b}: "
                         "give a power of 2 (e.g. 64), or ControlOptions.gl_flush = 'xla'")
    op = _op(int(P), int(n), int(b), interp)

    @jax.custom_vjp
    def f(X, S):
        return op(X, S)

    def fwd(X, S):
        return op(X, S), (X, S)

    def bwd(res, g):
        return jax.vjp(mulsum_xla, *res)[1](g)

    f.defvjp(fwd, bwd)
    return f(X, S)
