"""Grünwald–Letnikov fractional differ-integrals as fixed-length convolutions (eqs 35-37).

    D^mu x(t_k) ~= h^-mu sum_{r=0}^{L-1} w_r x(t_{k-r}),   w_0 = 1,  w_r = w_{r-1} (1 - (mu+1)/r)

(eq 35 with the binomial coefficients of eq 36 written as a recursion). Negative mu gives the
fractional integral. The history before t = 0 is zero, so this is the Riemann–Liouville operator
with zero initial history (for orders above 1 initial values matter: the Caputo form, ``ControlOptions.fractional``).
``L`` is the memory length in samples (the short-memory principle); full memory is L = k + 1.

Three forms, one set of weights:

* :func:`gl_derivative` -- offline, on a sampled signal (time on the last axis), by an FFT
  convolution (exact up to rounding; zero padded) or by an explicit Toeplitz product;
* :func:`gl_stream_init` / :func:`gl_stream_step` -- streaming inside ``lax.scan``: one ring
  buffer of the last L samples, several orders read from it at once (the controllers need
  D^mu, D^-mu and D^{mu+1} of the same error);
* :class:`GLBlocks` (:func:`gl_block_init` / ``_past`` / ``_push`` / ``_flush``) -- streaming
  a block of b steps at a time: the part of each sum reaching back before the block comes from
  a partitioned FFT convolution once per block, the part inside it from a direct product;
  O(L / b + b) work per step instead of O(L) (the loop's ``ControlOptions.gl_block``);
* :func:`gl_blocked` -- offline, the same sums computed a block of b steps at a time: the part reaching
  back before the block is one (b x L) Toeplitz matrix product per block, the part inside the
  block a (b x b) one. Exact; it reads the history once per block instead of once per step.

All are pure, jit/vmap/grad-able (also in mu), and follow the dtype of their inputs.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

MU_RANGE = (-2.0, 3.0)


def _einsum(*args):
    """jnp.einsum at full float32 precision. On a GPU, XLA's default precision lets float32 products
    run in TF32 (10-bit mantissa); the GL weights span 1 .. h^-mu (3e4 for D^1.5 at 1 kHz) and the
    sums cancel, so TF32 wrecks them: measured on one H100 (benchmarks/pallas_plant.py
    --closed-loop), a float32 closed loop then left the float64 one by 0.55 rad within 1 s."""
    return jnp.einsum(*args, precision=jax.lax.Precision.HIGHEST)


def gl_weights(mu, L: int, dtype=None):
    """The L Grünwald–Letnikov weights w_r = (-1)^r binom(mu, r) of eq (35)-(36).

    ``mu`` may be a scalar or an array (weights on a new last axis); smooth in ``mu``.
    """
    mu = jnp.asarray(mu, dtype=dtype if dtype is not None else None)
    if not jnp.issubdtype(mu.dtype, jnp.floating):
        mu = mu.astype(jnp.result_type(float))
    r = jnp.arange(1, L, dtype=mu.dtype)
    factors = 1.0 - (mu[..., None] + 1.0) / r
    ones = jnp.ones(mu.shape + (1,), mu.dtype)
    return jnp.cumprod(jnp.concatenate([ones, factors], axis=-1), axis=-1)


def _toeplitz_lower(w, n):
    """(n, n) lower-triangular Toeplitz matrix T[k, j] = w[k - j] (zero above the diagonal)."""
    k = jnp.arange(n)
    lag = k[:, None] - k[None, :]
    L = w.shape[-1]
    return jnp.where((lag >= 0) & (lag < L), w[..., jnp.clip(lag, 0, L - 1)], 0.0)


def gl_derivative(x, mu, h, memory: int | None = None, method: str = "fft"):
    """D^mu of ``x`` sampled every ``h`` (time on the last axis, any leading batch shape).

    ``memory``: number of past samples kept (short memory); None keeps the full history.
    ``method``: "fft" (zero-padded FFT convolution, O(N log N)) or "toeplitz" (explicit
    O(N^2) product, the plain reading of eq 35).
    """
    x = jnp.asarray(x)
    n = x.shape[-1]
    L = n if memory is None else min(int(memory), n)
    w = gl_weights(mu, L, dtype=x.dtype) * jnp.asarray(h, x.dtype) ** (-jnp.asarray(mu, x.dtype))
    if method == "toeplitz":
        return _einsum("kj,...j->...k", _toeplitz_lower(w, n), x)
    if method == "fft":
        size = 1 << (n + L - 1).bit_length()
        X = jnp.fft.rfft(x, size, axis=-1)
        W = jnp.fft.rfft(w, size, axis=-1)
        return jnp.fft.irfft(X * W, size, axis=-1)[..., :n].astype(x.dtype)
    raise ValueError(f"gl_derivative: method={method!r}; use 'fft' or 'toeplitz'")


# ---- streaming -------------------------------------------------------------------------------


class GLStream(NamedTuple):
    """Ring buffer of the last L samples of a signal of shape S."""

    history: jax.Array  # S + (L,): history[..., j] holds x at the step k with k mod L == j
    count: jax.Array  # () int32: samples pushed so far


def gl_stream_table(mus, h, L: int, dtype=jnp.float64, newest: bool = True):
    """Scaled, reversed and doubled weights for :func:`gl_stream_step`, shape (n_orders, 2L).

    Row j holds h^-mu_j w(mu_j) reversed twice over, so that the weights aligned with a ring
    buffer at any position are one contiguous slice. ``newest=False`` zeroes the lag-0 weight:
    the table of :func:`gl_stream_past`.
    """
    mus = jnp.atleast_1d(jnp.asarray(mus, dtype))
    w = gl_weights(mus, L, dtype=dtype) * jnp.asarray(h, dtype) ** (-mus[:, None])
    if not newest:
        w = w.at[:, 0].set(0.0)
    rev = w[:, ::-1]
    return jnp.concatenate([rev, rev], axis=-1)


def gl_stream_init(shape, L: int, dtype=jnp.float64) -> GLStream:
    """An empty history (zero before t = 0) for a signal of shape ``shape``."""
    return GLStream(jnp.zeros(tuple(shape) + (L,), dtype), jnp.zeros((), jnp.int32))


def _aligned(table, count, L: int):
    """The weights of a doubled stream table (last axis 2L) aligned with a ring buffer that has
    had ``count`` samples pushed: one contiguous slice of length L."""
    return jax.lax.dynamic_slice_in_dim(table, L - 1 - count % L, L, axis=-1)


def gl_stream_push(history, count, x):
    """The ring buffer with sample ``x`` written at position ``count mod L``."""
    L = history.shape[-1]
    return jax.lax.dynamic_update_index_in_dim(history, jnp.asarray(x, history.dtype), count % L, axis=-1)


def gl_stream_peek(state: GLStream, x, table):
    """D^mu_j at the step that ``x`` would be pushed, without changing the state: shape S + (n,)."""
    hist = gl_stream_push(state.history, state.count, x)
    coeff = _aligned(table, state.count, state.history.shape[-1])  # (n, L)
    return _einsum("...l,nl->...n", hist, coeff), hist


def gl_stream_past(state: GLStream, table):
    """The GL sums over lags 1..L-1 at the step the next sample would be pushed (the newest
    sample's term, h^-mu x, left out): shape S + (n,), from a ``newest=False`` table of shape
    S' + (n, 2L) that broadcasts against S (one row set per signal component, or shared).

    Reads the ring buffer in place: the slot the next sample will overwrite holds the sample L
    steps back, which the zeroed lag-0 weight removes, so no copy of the history is made.
    """
    coeff = _aligned(table, state.count, state.history.shape[-1])  # S' + (n, L)
    return _einsum("...l,...nl->...n", state.history, coeff)


def gl_past_tables(orders, h, L: int, dtype=jnp.float64):
    """(table, dtable) for :func:`gl_past`: the ``newest=False`` stream tables of ``orders``
    (any shape S, tables S + (2L,)) and their derivative in the order, both held constant
    (``stop_gradient``): :func:`gl_past` takes the derivative in the order through ``dtable``."""
    orders = jnp.asarray(orders, dtype)
    flat = orders.reshape(-1)
    tab = lambda o: gl_stream_table(o, h, L, dtype=dtype, newest=False)
    t, dt = jax.jvp(tab, (flat,), (jnp.ones_like(flat),))  # row j depends on order j only
    shape = orders.shape + (2 * L,)
    return jax.lax.stop_gradient(t.reshape(shape)), jax.lax.stop_gradient(dt.reshape(shape))


@jax.custom_vjp
def gl_past(history, count, orders, table, dtable):
    """:func:`gl_stream_past` of a ring buffer (``history`` S + (L,), ``count``) with the tables
    of :func:`gl_past_tables` for ``orders`` (shape S' + (n,), S' broadcasting against S), with a
    reverse rule that keeps reverse mode cheap inside a ``lax.scan``:

    the cotangent of the history is sum_n g_n coeff_n (one pass over the weights) and that of
    each order is g_n * sum_l history_l dcoeff_n,l, a number computed in the forward pass -- so
    a step saves only ``count`` and those n numbers, not the L-sample history (plain autodiff
    saves the history every step and accumulates an S' x n x 2L table cotangent every step).
    ``table``/``dtable`` get no cotangent (the order's derivative goes to ``orders``)."""
    return gl_stream_past(GLStream(history, count), table)


def _gl_past_fwd(history, count, orders, table, dtable):
    L = history.shape[-1]
    coeff, dcoeff = _aligned(table, count, L), _aligned(dtable, count, L)
    y = _einsum("...l,...nl->...n", history, coeff)
    dy = _einsum("...l,...nl->...n", history, dcoeff)
    return y, (count, dy, table)


def _gl_past_bwd(res, g):
    count, dy, table = res
    coeff = _aligned(table, count, table.shape[-1] // 2)
    ct_hist = _einsum("...n,...nl->...l", g, coeff)
    return ct_hist, None, g * dy, None, None


gl_past.defvjp(_gl_past_fwd, _gl_past_bwd)


def gl_stream_step(state: GLStream, x, table):
    """Push sample ``x`` (shape S); return the new state and D^mu_j x at this step, S + (n,)."""
    out, hist = gl_stream_peek(state, x, table)
    return GLStream(hist, state.count + 1), out


# ---- streaming in blocks: partitioned FFT convolution ---------------------------------------------


class GLBlocks(NamedTuple):
    """Streaming GL sums computed a block of b samples at a time (uniformly partitioned FFT
    convolution, the "frequency-domain delay line" of real-time audio filters).

    For the sample k = j b + i of block j, the sum over lags 1..L-1 splits at the block start:
    lags 1..i reach samples of this block (``rbuf``; a direct product of <= b terms per step)
    and lags i+1..L-1 reach the P blocks before it. That far part does not change while the
    block is filled, so it is computed once per block for all b positions (``far``): block p
    back (p = 1..P) contributes the linear convolution of its b samples with the weight segment
    of lags (p-1) b + 1 .. (p+1) b - 1, which an FFT of size 2b gives without wrap-around at the
    b outputs needed. The spectra of the last P blocks are kept (``fdl``, a ring buffer: block j's
    spectrum in slot j mod P, so a flush writes one slot instead of shifting the delay line, and the
    weight spectra -- shared by the batch -- are the ones put in the slots' order), so one forward FFT
    per component and one inverse FFT per component and order are done per block, plus P (b+1)
    complex products per component and order: O(L + b log b) per block instead of O(b L).
    Exact up to rounding (FFT error ~ eps log b).

    The spectra are complex, or *packed* as real (..., 2, b) arrays (``gl_block_init(packed=True)``,
    :func:`marse_jax.pallas_gl.pack`): then the flush's multiply-and-sum runs as one Pallas kernel
    (:func:`marse_jax.pallas_gl.mulsum`), the GPU form; the storage tells which.

    Reverse mode: the near weights are held constant and their derivative in the order rides
    beside them (``orders``, ``dnear``; :func:`_near_part`), so inside a scan a step gives the
    orders one number each, not a cotangent of the whole table.
    """

    rbuf: jax.Array  # S + (b,): this block's samples, newest-first: rbuf[..., b-1-i] holds position i
    fdl: jax.Array  # S + (P, b+1) complex (or packed S + (P, 2, b)): rfft (size 2b) of the P blocks before this one, block j in slot j mod P
    far: jax.Array  # S + (b, n): the far part of each order's sum at each position of this block (position-major:
    # a step reads its n numbers together -- one 16-byte piece per component, not n strided numbers)
    count: jax.Array  # () int32: samples pushed so far
    spec: jax.Array  # S' + (n, P, b+1) complex (or packed S' + (n, P, 2, b)), constant: rfft of each order's weight segments
    near: jax.Array  # S' + (n, 2b-1), constant, held (stop_gradient): near[..., m] = h^-mu w_{m-b+1} for m-b+1 >= 1, else 0
    orders: jax.Array  # S' + (n,), constant: the orders; the near part's derivative in them goes through ``dnear``
    dnear: jax.Array  # S' + (n, 2b-1), constant, held: d near / d order (row by row)


def gl_block_partitions(L: int, b: int) -> int:
    """P, the number of past blocks of b samples that lags 1..L-1 reach beyond the current one."""
    return max(1, (int(L) - 2) // int(b) + 1)


def gl_block_init(shape, orders, h, L: int, b: int, dtype=jnp.float64, packed: bool = False) -> GLBlocks:
    """An empty history (zero before t = 0) of a signal of shape ``shape`` = S, with the weight
    spectra of ``orders`` (shape S' + (n,), S' broadcasting against S) for memory L and block b;
    ``packed``: spectra stored as real (..., 2, b) arrays, flushed by the Pallas kernel."""
    L, b = int(L), int(b)
    if b < 1:
        raise ValueError(f"gl_block_init: block = {b}; give a block of >= 1 samples")
    P = gl_block_partitions(L, b)
    orders = jnp.asarray(orders, dtype)
    w = gl_weights(orders, L, dtype=dtype) * jnp.asarray(h, dtype) ** (-orders[..., None])  # S' + (n, L)
    w = jnp.concatenate([w, jnp.zeros(w.shape[:-1] + ((P + 2) * b,), dtype)], -1)  # lags >= L weigh 0
    seg = (jnp.arange(P)[:, None]) * b + 1 + jnp.arange(2 * b - 1)[None, :]  # (P, 2b-1): lags of block p = 1..P
    spec = jnp.fft.rfft(w[..., seg], n=2 * b, axis=-1)  # S' + (n, P, b+1)
    near, dnear = _near_tables(orders, h, L, b, dtype)
    n = orders.shape[-1]
    S = tuple(shape)
    if packed:
        from .pallas_gl import pack

        spec = pack(spec)
    return GLBlocks(
        rbuf=jnp.zeros(S + (b,), dtype),
        fdl=jnp.zeros(S + (P,) + spec.shape[-2 if packed else -1:], spec.dtype),
        far=jnp.zeros(S + (b, n), dtype),
        count=jnp.zeros((), jnp.int32),
        spec=spec,
        near=near,
        orders=orders,
        dnear=dnear,
    )


def _near_tables(orders, h, L: int, b: int, dtype):
    """(near, dnear) of :class:`GLBlocks`, both held (``stop_gradient``): near[..., m] = h^-mu
    w_{m-b+1}(mu) for lags m-b+1 = 1 .. b-1 below L, else 0 (S' + (n, 2b-1)), and its derivative
    in the order, row by row (row j depends on order j only: one jvp with unit tangents)."""
    lag = jnp.arange(2 * b - 1) - (b - 1)
    ok = (lag >= 1) & (lag < L)

    def near(o):
        w = gl_weights(o, b, dtype=dtype) * jnp.asarray(h, dtype) ** (-o[..., None])  # lags 0 .. b-1
        return jnp.where(ok, w[..., jnp.clip(lag, 0, b - 1)], 0.0)

    t, dt = jax.jvp(near, (orders,), (jnp.ones_like(orders),))
    return jax.lax.stop_gradient(t), jax.lax.stop_gradient(dt)


def gl_block_past(state: GLBlocks):
    """The GL sums over lags 1..L-1 at the step the next sample would be pushed, S + (n,): as
    :func:`gl_stream_past`, the newest sample's term left out."""
    b = state.rbuf.shape[-1]
    i = state.count % b
    far = jax.lax.dynamic_index_in_dim(state.far, i, axis=-2, keepdims=False)
    return far + _near_part(state.rbuf, i, state.orders, state.near, state.dnear)


def _near_slice(table, i, b: int):
    """The near weights (or their derivative) aligned with position i of the block, S' + (n, b):
    lag i - position."""
    return jax.lax.dynamic_slice_in_dim(table, i, b, axis=-1)


def _near_dot(coeff, rbuf):
    # a dot, not a multiply-and-sum: on an H200 (benchmarks/profile.py, batch 4096 / 65 536) the sum
    # became two reduce kernels per step and the loop 13 % / 29 % slower than with the dot's GEMM kernel
    return _einsum("...nb,...b->...n", coeff, rbuf)


@jax.custom_vjp
def _near_part(rbuf, i, orders, near, dnear):
    """The part of :func:`gl_block_past` inside the block, sum_b near[..., n, i + b] rbuf[..., b]
    (S + (n,)), with a reverse rule that keeps reverse mode cheap inside a ``lax.scan`` (the same
    idea as :func:`gl_past`): the cotangent of the block's samples is g . near (one pass over the
    b weights) and that of each order g_n sum_b dnear rbuf, a number computed in the forward pass.
    Plain autodiff instead accumulates an S' x n x (2b-1) cotangent of the table every step, per
    rollout under vmap: for gpu.toml's windows (10 x 1024 rollouts, 7 x 4 x 127 weights) 0.29 GB
    written and read at each of their 1 024 steps. ``near``/``dnear`` get no cotangent."""
    return _near_dot(_near_slice(near, i, rbuf.shape[-1]), rbuf)


def _near_part_fwd(rbuf, i, orders, near, dnear):
    b = rbuf.shape[-1]
    return _near_dot(_near_slice(near, i, b), rbuf), (i, _near_dot(_near_slice(dnear, i, b), rbuf), orders, near)


def _near_part_bwd(res, g):
    i, dy, orders, near = res
    ct_rbuf = _einsum("...n,...nb->...b", g, _near_slice(near, i, (near.shape[-1] + 1) // 2))
    ct_orders = g * dy  # S + (n,): summed down to the orders' shape S' where they broadcast
    lead = ct_orders.ndim - orders.ndim
    ct_orders = jnp.sum(ct_orders, axis=tuple(range(lead))) if lead else ct_orders
    ct_orders = jnp.sum(ct_orders, axis=tuple(a for a in range(orders.ndim) if orders.shape[a] == 1 and ct_orders.shape[a] != 1),
                        keepdims=True)
    return ct_rbuf, None, ct_orders, None, None


_near_part.defvjp(_near_part_fwd, _near_part_bwd)


def gl_block_push(state: GLBlocks, x) -> GLBlocks:
    """Write sample ``x`` (shape S) into the block. The block must be flushed
    (:func:`gl_block_flush`) after every b pushes, before the next sum is read."""
    b = state.rbuf.shape[-1]
    i = state.count % b
    rbuf = jax.lax.dynamic_update_index_in_dim(state.rbuf, jnp.asarray(x, state.rbuf.dtype), b - 1 - i, axis=-1)
    return state._replace(rbuf=rbuf, count=state.count + 1)


def gl_block_flush(state: GLBlocks) -> GLBlocks:
    """Close a full block: its spectrum enters the delay line and the far parts of the next
    block are computed. Call when ``count`` is a multiple of b."""
    b = state.rbuf.shape[-1]
    packed = not jnp.iscomplexobj(state.fdl)
    ax = -3 if packed else -2  # the slot axis
    P = state.fdl.shape[ax]
    j = state.count // b - 1  # the block just filled
    X = jnp.fft.rfft(jnp.flip(state.rbuf, -1), n=2 * b, axis=-1)  # S + (b+1,)
    if packed:
        from . import pallas_gl

        X = pallas_gl.pack(X).astype(state.fdl.dtype)
    fdl = jax.lax.dynamic_update_index_in_dim(state.fdl, X, j % P, axis=ax)
    # slot s holds block j' = j - ((j - s) mod P): p = j - j' + 1 blocks back, weight segment (j - s) mod P
    spec = jnp.take(state.spec, (j - jnp.arange(P)) % P, axis=ax)
    if packed:  # one Pallas kernel (XLA's sum below runs at ~1/6 of a GPU's bandwidth: pallas_gl)
        Y = pallas_gl.unpack(pallas_gl.mulsum(fdl, spec))
    else:
        # multiply-and-sum, not a dot: a dot over p wants fdl laid out (S, f, p) and XLA transposes
        # the whole delay line each flush to get it (benchmarks/kernels.py); the sum reads it once
        Y = jnp.sum(spec * fdl[..., None, :, :], axis=-2)
    far = jnp.fft.irfft(Y, n=2 * b, axis=-1)[..., b - 1 : 2 * b - 1].astype(state.far.dtype)
    return state._replace(fdl=fdl, far=jnp.swapaxes(far, -1, -2))


# ---- blocked exact scheme --------------------------------------------------------------------


def gl_blocked(x, mu, h, memory: int, block: int):
    """D^mu of ``x`` (time on the last axis) with memory L, computed ``block`` steps at a time.

    For the outputs k in [k0, k0 + b) the sum splits at k0: samples inside the block (a b x b
    lower-triangular Toeplitz product) and samples before it, at lags 1..L-1 from k0 - 1 back
    (one b x (L-1) Toeplitz product of the L-1 samples before k0). Equal to the direct sum; the
    history is read once per block. The signal length must be a multiple of ``block``.
    """
    x = jnp.asarray(x)
    n, L, b = x.shape[-1], int(memory), int(block)
    if n % b:
        raise ValueError(f"gl_blocked: signal length {n} is not a multiple of block={b}")
    w = gl_weights(mu, L + b, dtype=x.dtype) * jnp.asarray(h, x.dtype) ** (-jnp.asarray(mu, x.dtype))
    w = jnp.where(jnp.arange(L + b) < L, w, 0.0)  # the memory cut-off: lags >= L do not count
    near = _toeplitz_lower(w[:b], b)  # (b, b): lag i - j
    # far[i, j]: weight of the sample (L - 1 - j) + 1 steps before k0 for output k0 + i,
    # i.e. lag i + (L - 1 - j) + 1.
    i = jnp.arange(b)[:, None]
    j = jnp.arange(L - 1)[None, :]
    far = w[i + (L - 1 - j)]
    lead = x.shape[:-1]
    xb = jnp.moveaxis(x.reshape(lead + (n // b, b)), -2, 0)  # (blocks,) + lead + (b,)
    past0 = jnp.zeros(lead + (L - 1,), x.dtype)

    def body(past, blk):
        y = _einsum("ij,...j->...i", near, blk) + _einsum("ij,...j->...i", far, past)
        past = jnp.concatenate([past, blk], axis=-1)[..., b:]
        return past, y

    _, ys = jax.lax.scan(body, past0, xb)
    return jnp.moveaxis(ys, 0, -2).reshape(lead + (n,))


def check_order(name: str, mu) -> None:
    """Raise ValueError if a concrete order ``mu`` lies outside the supported range [-2, 3]."""
    lo, hi = MU_RANGE
    m = jnp.asarray(mu)
    if not bool(jnp.all(jnp.isfinite(m))) or bool(jnp.any((m < lo) | (m > hi))):
        raise ValueError(f"{name} = {m} is outside the supported fractional order range [{lo}, {hi}]")
