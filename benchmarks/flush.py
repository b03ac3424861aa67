"""The GL blocks' flush (fractional.gl_block_flush) alone, in the forms its frequency-domain
multiply-and-sum can take, timed against the library's form in one process.

    python benchmarks/flush.py [--batch 65536] [--block 64] [--memory 1000] [--flushes 8] [--json FILE]

The flush of a batch of arms (7 components, 4 orders: what NCFPIDSMC carries) runs ``--flushes``
times inside a jitted scan whose carry is the delay line (so its one-slot update is in place, as in
the loop); each form is checked equal to the library's (far parts to float32 rounding) before it is
timed. Forms of Y[o, f] = sum_p spec[o, p, f] X[p, f]:
  library  -- fractional.gl_block_flush (complex multiply, sum over the slot axis);
  packed   -- the same with the spectra packed real and the sum as a Pallas kernel (pallas_gl; GPU form);
  dot      -- the same as an einsum (a dot_general over the slots);
  split    -- the delay line as real and imaginary float32 arrays, four real products;
  pminor   -- the slot axis last (delay line (.., b+1, P)), the sum over the minor axis;
  unrolled -- the P products written out as one sum of P terms.
Reported: ms per flush for the whole batch, ns per arm-step (a flush serves --block steps), ratio
to the library form, and the compile time of each.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def forms(stp):
    """The forms and their delay lines' initial values; ``stp``: the packed initial state."""
    import jax
    import jax.numpy as jnp

    from marse_jax import fractional as F

    def tail(st, Y):
        b = st.rbuf.shape[-1]
        return jnp.swapaxes(jnp.fft.irfft(Y, n=2 * b, axis=-1)[..., b - 1 : 2 * b - 1], -1, -2).astype(st.far.dtype)

    def head(st):
        b = st.rbuf.shape[-1]
        P = st.spec.shape[-2]
        j = st.count // b - 1
        X = jnp.fft.rfft(jnp.flip(st.rbuf, -1), n=2 * b, axis=-1)
        return X, j % P, jnp.take(st.spec, (j - jnp.arange(P)) % P, axis=-2)

    def dot(st, dl):
        X, slot, spec = head(st)
        dl = jax.lax.dynamic_update_index_in_dim(dl, X, slot, axis=-2)
        Y = jnp.einsum("...pf,...opf->...of", dl, spec, precision="highest")
        return tail(st, Y), dl

    def split(st, dl):
        X, slot, spec = head(st)
        re, im = dl
        re = jax.lax.dynamic_update_index_in_dim(re, X.real, slot, axis=-2)
        im = jax.lax.dynamic_update_index_in_dim(im, X.imag, slot, axis=-2)
        sr, si = spec.real, spec.imag
        a, c = re[..., None, :, :], im[..., None, :, :]
        Y = jax.lax.complex(jnp.sum(sr * a - si * c, axis=-2), jnp.sum(sr * c + si * a, axis=-2))
        return tail(st, Y), (re, im)

    def pminor(st, dl):
        X, slot, spec = head(st)
        dl = jax.lax.dynamic_update_index_in_dim(dl, X, slot, axis=-1)
        Y = jnp.sum(jnp.swapaxes(spec, -1, -2) * dl[..., None, :, :], axis=-1)
        return tail(st, Y), dl

    def unrolled(st, dl):
        X, slot, spec = head(st)
        dl = jax.lax.dynamic_update_index_in_dim(dl, X, slot, axis=-2)
        Y = sum(spec[..., p, :] * dl[..., None, p, :] for p in range(dl.shape[-2]))
        return tail(st, Y), dl

    def library(st, dl):
        s = F.gl_block_flush(st._replace(fdl=dl))
        return s.far, s.fdl

    def packed(st, dl):  # the library's GPU form: spectra packed real, the sum as a Pallas kernel
        s = F.gl_block_flush(st._replace(fdl=dl, spec=stp.spec))
        return s.far, s.fdl

    init = {"library": lambda f: f, "packed": lambda f: stp.fdl, "dot": lambda f: f, "split": lambda f: (f.real, f.imag),
            "pminor": lambda f: jnp.swapaxes(f, -1, -2), "unrolled": lambda f: f}
    return {"library": library, "packed": packed, "dot": dot, "split": split, "pminor": pminor, "unrolled": unrolled}, init


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--block", type=int, default=64)
    ap.add_argument("--memory", type=int, default=1000)
    ap.add_argument("--flushes", type=int, default=8)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--only", nargs="*", help="forms to time (default: all)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from marse_jax import fractional as F

    B, b = args.batch, args.block
    orders = jnp.asarray(np.array([-0.5, 0.5, 0.5, 0.5] * 7).reshape(7, 4) * np.linspace(0.8, 1.2, 7)[:, None], jnp.float32)
    st0 = F.gl_block_init((7,), orders, 1e-3, args.memory, b, jnp.float32)
    stp = F.gl_block_init((7,), orders, 1e-3, args.memory, b, jnp.float32, packed=True)
    key = jax.random.PRNGKey(0)
    rb = jax.random.normal(key, (B, args.flushes, 7, b), jnp.float32)
    fns, init = forms(stp)
    names = args.only or list(fns)

    def make(name):
        fn = fns[name]

        def one(rbs):  # one arm: its delay line through --flushes flushes, the far parts of each
            def body(c, r):
                dl, count = c
                st = st0._replace(rbuf=r, count=count)
                far, dl = fn(st, dl)
                return (dl, count + b), far

            (_, _), fars = jax.lax.scan(body, (init[name](st0.fdl), jnp.int32(b)), rbs)
            return fars

        return jax.jit(jax.vmap(one))

    ref = None
    rows = []
    for name in names:
        f = make(name)
        t0 = time.perf_counter()
        comp = f.lower(rb).compile()
        t_c = time.perf_counter() - t0
        out = jax.block_until_ready(comp(rb))
        if ref is None:
            ref = out
        err = float(jnp.max(jnp.abs(out - ref)) / jnp.max(jnp.abs(ref)))
        best = float("inf")
        for _ in range(args.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(comp(rb))
            best = min(best, time.perf_counter() - t0)
        per = best / args.flushes
        rows.append({"form": name, "ms_per_flush": per * 1e3, "ns_per_arm_step": per / (B * b) * 1e9, "compile_s": t_c,
                     "rel_err_vs_first": err})
        print(f"  {name:9s} {per * 1e3:8.3f} ms per flush  {per / (B * b) * 1e9:7.3f} ns per arm-step  x{rows[0]['ms_per_flush'] / (per * 1e3):5.2f}"
              f"  compile {t_c:5.1f} s  rel. err {err:.1e}", flush=True)
    dev = jax.devices()[0]
    out = {"device": f"{dev.device_kind} ({dev.platform})", "batch": B, "block": b, "memory": args.memory, "rows": rows}
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
