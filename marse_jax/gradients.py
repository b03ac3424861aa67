"""How reverse mode runs through a rollout: gradient strategies as values (``LoopConfig.gradient``).

    LoopConfig(gradient=Whole())                         # the whole pathwise gradient (the default)
    LoopConfig(gradient=Whole(checkpoint_every=128))     # the same, rematerialising blocks of 128 steps
    LoopConfig(gradient=Windows(1000, checkpoint_every=128))                  # truncated backpropagation
    LoopConfig(gradient=Windows(1000, checkpoint_every=128, parallel=True, sample=3))

Every strategy runs the same forward pass (the same values); they differ in what reverse mode
stores and which derivative it returns. A strategy owns the layout of the steps (its checkpoint
blocks and windows, rounded up to whole GL blocks: :func:`layout`) and runs them
(``strategy.run(pieces, carry, head, n_run, B, W)``, called by :func:`marse_jax.loop.rollout` with
the loop's pieces, :class:`Pieces`, and the layout's checkpoint block ``B`` and window ``W``).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

WINDOW_SALT = 0x57A1  # folded into a rollout's key to draw its windows for Windows.sample


class Pieces(NamedTuple):
    """What a strategy runs: the loop's pieces for one rollout."""

    segment: Callable  # (carry, step indices) -> (carry, outputs): the steps, in checkpoint blocks
    machinery: Callable  # (*diff) -> (body, flush, run, segment) over these inputs (the parallel windows' rules rebuild them)
    diff: tuple  # the rollout's differentiable inputs, machinery's arguments
    key: jax.Array | None  # the rollout's key (Windows.sample draws its windows from it)


class Whole(NamedTuple):
    """The whole pathwise gradient through every step. ``checkpoint_every`` > 0: reverse mode
    stores the carry only at the start of blocks of that many steps and recomputes each block
    (gradient checkpointing: memory ~ steps / B + B instead of ~ steps)."""

    checkpoint_every: int = 0

    def validate(self):
        if int(self.checkpoint_every) < 0:
            raise ValueError(f"{self}: checkpoint_every must be >= 0 (0: no checkpoints)")
        return self

    def run(self, pieces: Pieces, carry, head, n_run, B, W):
        return pieces.segment(carry, head + jnp.arange(n_run - head))


class Windows(NamedTuple):
    """Truncated backpropagation: the steps run in windows of ``steps`` (rounded up to whole
    checkpoint or GL blocks) and the carried state -- plant, encoder, controller and its GL
    history -- enters every window after the first with its derivative cut (``stop_gradient``):
    the gradient is the sum over windows of each window's cost's gradient with the window's
    initial state held, which does not grow with the horizon as the whole pathwise gradient of a
    long closed loop does (docs/tuning.md). The values are unchanged.

    ``parallel``: the windows side by side -- a forward pass over the whole horizon keeps the state
    at every checkpoint block's start (what rematerialisation keeps), and the backward pass runs
    all windows at once as one batch, each window's blocks in reverse (recomputed from their kept
    states, then differentiated), its cotangent cut at the window's start: the same values and the
    same truncated gradient as one window after the other, with ~``steps`` of sequential work in
    the backward pass instead of the horizon's (a GPU at a small batch runs ten times the rollouts
    in about the time of one).

    ``sample`` = m > 0 (with ``parallel``): differentiate only m of the windows, drawn per rollout
    from its key, their gradients scaled by (windows / m): an unbiased estimate of the truncated
    gradient."""

    steps: int
    checkpoint_every: int = 0
    parallel: bool = False
    sample: int = 0

    def validate(self):
        if int(self.steps) < 1:
            raise ValueError(f"{self}: steps must be >= 1 (Whole() for no truncation)")
        if int(self.checkpoint_every) < 0:
            raise ValueError(f"{self}: checkpoint_every must be >= 0 (0: no checkpoints)")
        if int(self.sample) < 0 or (int(self.sample) > 0 and not self.parallel):
            raise ValueError(f"{self}: sample must be >= 0, and > 0 only with parallel=True (it picks which of the "
                             "parallel windows are differentiated)")
        return self

    def run(self, pieces: Pieces, carry, head, n_run, B, W):
        if not W:  # one window covers the run: the whole gradient
            return pieces.segment(carry, head + jnp.arange(n_run - head))
        nw = (n_run - head) // W
        if self.parallel:
            chosen = None
            if 0 < int(self.sample) < nw:  # which windows this rollout differentiates: from its own key, apart from the noise
                if pieces.key is None:
                    raise ValueError("Windows.sample draws the windows to differentiate from the rollout's key; give a key")
                chosen = jax.random.permutation(jax.random.fold_in(pieces.key, WINDOW_SALT), nw)[:int(self.sample)]
            o, carry = _parallel_windows(pieces.machinery, pieces.diff, carry, head, nw, W, B or W, chosen)
            return carry, o

        def window(c, x):
            i, ks = x
            c = jax.tree.map(lambda a: jnp.where(i > 0, jax.lax.stop_gradient(a), a), c)
            return pieces.segment(c, ks)

        carry, o = jax.lax.scan(window, carry, (jnp.arange(nw), head + jnp.arange(nw * W).reshape(nw, W)))
        return carry, tuple(x.reshape((-1,) + x.shape[2:]) for x in o)


def layout(gradient, n: int, b: int, continuous: bool):
    """How a rollout of ``n`` steps runs, with GL blocks of ``b`` (0: none): ``(head, B, W, n_run)``
    -- a first shorter block of ``head`` steps (the continuous mode pushed e_0 before the loop, and
    blocks count samples pushed), checkpoint blocks of ``B`` steps (0: none), gradient windows of
    ``W`` steps (0: none) and ``n_run >= n`` steps run in all (the last block padded)."""
    unit = max(b, 1)
    head = min((b - (1 if continuous else 0) % b) % b, n) if b else 0
    rest = n - head
    B = int(gradient.checkpoint_every)
    B = -(-B // unit) * unit if B > 0 and rest > B else 0
    W = int(gradient.steps) if isinstance(gradient, Windows) else 0
    W = -(-W // max(B, unit)) * max(B, unit) if 0 < W < rest else 0
    n_run = head + (-(-rest // W) * W if W else -(-rest // B) * B if B else -(-rest // unit) * unit)
    return head, B, W, n_run


def _parallel_windows(machinery, diff, carry, head, nw, W, Bk, pick=None):
    """(outputs, final carry) of ``nw`` windows of ``W`` steps from step ``head``, run in blocks of
    ``Bk`` steps by ``machinery(*diff)``'s ``run``; reverse mode as described in :class:`Windows`.
    ``pick`` (m window indices, or None: all): the backward pass differentiates only these windows
    and scales their sum by nw / m (``Windows.sample``)."""
    nb = W // Bk
    # the step indices, made where they are used: an array made here would be a value of the
    # enclosing trace closed over by the rules below, which JAX may trace again later (under a
    # kernel's custom_vjp it then escapes its trace: UnexpectedTracerError)
    steps = lambda: head + jnp.arange(nw * W).reshape(nw, nb, Bk)
    inexact = lambda x: jnp.issubdtype(jnp.result_type(x), jnp.inexact)

    def forward(diff, carry, keep):
        run = machinery(*diff)[2]

        def blk(c, kb):
            c1, o = run(c, kb)
            return c1, (c if keep else None, o)

        c, (starts, o) = jax.lax.scan(blk, carry, steps().reshape(nw * nb, Bk))
        o = tuple(x.reshape((nw * W,) + x.shape[2:]) for x in o)
        return (o, c), starts

    @jax.custom_vjp
    def windows(diff, carry, pick):
        return forward(diff, carry, False)[0]

    def fwd(diff, carry, pick):
        # symbolic zeros: only the inputs that carry a derivative get a cotangent (in tuning the
        # plant's parameters do not; asking for theirs would run the plant kernels' heaviest
        # adjoint). Which ones travels to bwd in the residuals' structure: () or None per leaf.
        flags = tuple(() if r.perturbed else None for r in jax.tree.leaves(diff))
        value = lambda t: jax.tree.map(lambda r: r.value, t)
        out, starts = forward(value(diff), value(carry), True)
        return out, (value(diff), starts, flags, value(pick))

    def bwd(res, ct):
        diff, starts, flags, pick = res
        mask = [f is not None for f in flags]
        d_leaves, d_tdef = jax.tree.flatten(diff)
        pert = [x for x, m in zip(d_leaves, mask) if m]

        def rebuild(p):
            it = iter(p)
            return jax.tree.unflatten(d_tdef, [next(it) if m else x for x, m in zip(d_leaves, mask)])

        dense = lambda z: jnp.zeros(z.shape, z.dtype) if isinstance(z, SymbolicZero) else z
        ct_o, ct_end = ct
        ct_o = tuple(dense(x).reshape((nw, nb, Bk) + x.shape[1:]) for x in ct_o)
        starts = jax.tree.map(lambda x: x.reshape((nw, nb) + x.shape[1:]), starts)
        # the carry's float leaves carry derivatives; its counters and flags are re-run from the kept states
        s_leaves, tdef = jax.tree.flatten(starts)
        fl = [inexact(x) for x in s_leaves]
        part = lambda c: [x for x, f in zip(jax.tree.leaves(c), fl) if f]
        ints = lambda c: [x for x, f in zip(jax.tree.leaves(c), fl) if not f]

        def whole(cf, c_int):
            it_f, it_i = iter(cf), iter(c_int)
            return jax.tree.unflatten(tdef, [next(it_f) if f else next(it_i) for f in fl])

        def window(starts_w, ks_w, ct_o_w, ct_c):
            def back(acc, x):
                ct_c, ct_p = acc
                c_j, k_j, ct_o_j = x
                run = lambda p, cf: machinery(*rebuild(p))[2](whole(cf, ints(c_j)), k_j)
                f = lambda p, cf: (lambda r: (part(r[0]), r[1]))(run(p, cf))
                _, vjp = jax.vjp(f, pert, part(c_j))
                p_j, ct_cj = vjp((ct_c, ct_o_j))
                return (ct_cj, [a + b for a, b in zip(ct_p, p_j)]), None

            zero_p = [jnp.zeros_like(x) for x in pert]
            (ct_start, ct_p), _ = jax.lax.scan(back, (ct_c, zero_p), (starts_w, ks_w, ct_o_w), reverse=True)
            return ct_start, ct_p

        # each window's end receives no cotangent (cut), except the last one's: the final carry's
        last = [dense(x) for x, f in zip(jax.tree.leaves(ct_end, is_leaf=lambda v: isinstance(v, SymbolicZero)), fl) if f]
        ct_ends = [jnp.zeros((nw,) + x.shape, x.dtype).at[-1].set(x) for x in last]
        xs = (starts, steps(), ct_o, ct_ends)
        if pick is None:
            ct_start, ct_p = jax.vmap(window)(*xs)
            it = iter([jnp.sum(x, 0) for x in ct_p])
            first = [x[0] for x in ct_start]  # window 0 starts at the rollout's own initial state
        else:  # the picked windows only, each standing for nw / m of them
            ct_start, ct_p = jax.vmap(window)(*jax.tree.map(lambda x: x[pick], xs))
            scale = nw / pick.shape[0]
            it = iter([scale * jnp.sum(x, 0) for x in ct_p])
            is0 = pick == 0
            first = [scale * jnp.sum(jnp.where(is0.reshape(is0.shape + (1,) * (x.ndim - 1)), x, 0), 0) for x in ct_start]
        ct_d = jax.tree.unflatten(d_tdef, [next(it) if m else None for m in mask])
        it = iter(first)
        ct_carry = jax.tree.unflatten(tdef, [next(it) if f else None for f in fl])
        return ct_d, ct_carry, None

    windows.defvjp(fwd, bwd, symbolic_zeros=True)
    return windows(diff, carry, pick)
