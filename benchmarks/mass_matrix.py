"""The mass matrix's two algorithms through XLA (dynamics._mass_matrix_entries: Newton-Euler columns,
the XLA form's; _mass_matrix_entries_crba: composite rigid body, the Pallas kernels') side by side: operations traced
(jaxpr equations), operations XLA compiled (multiplies in the optimised HLO, after its fusion has
duplicated shared subexpressions into each consumer), compile time and run time, the run time as
a ratio to the Newton-Euler form's.

    python benchmarks/mass_matrix.py [--batch 64] [--steps 100] [--json FILE]

Programs: M alone (vmapped over the batch); and a `--steps` semi-implicit Euler rollout of the
plant under a PD law, forward and value_and_grad in the parameters (where M enters through
forward_dynamics; its reverse mode is the implicit-function form, so M is not differentiated).
float64, the person's arm, this machine's CPU. Each form is measured in a subprocess of its own
(`--form`): JAX may reuse a traced custom_vjp body within one process, so a form patched in later
could be traced as the first.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json")
    ap.add_argument("--form", choices=["crba", "ne"], help=argparse.SUPPRESS)  # one form, in the subprocess
    args = ap.parse_args(argv)
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import marse_jax as mj
    from marse_jax import dynamics as D
    from marse_jax import plant as P

    p = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    q0 = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (args.batch, 7)))
    forms = {"crba": D._mass_matrix_entries_crba, "ne": D._mass_matrix_entries}

    def programs():
        M = jax.vmap(lambda pp, q: D.mass_matrix(pp, q), (None, 0))

        def roll(pp, q):
            def body(c, _):
                q, qd = c
                q, qd = jax.vmap(lambda a, b: P.step(pp, a, b, -10.0 * a - 2.0 * b, 1e-3, method="euler"))(q, qd)
                return (q, qd), q[:, 0]
            return jax.lax.scan(body, (q, jnp.zeros_like(q)), None, length=args.steps)[1].sum()

        return {"mass_matrix": M, "rollout": roll, "rollout_value_and_grad": jax.value_and_grad(roll)}

    if args.form:
        entries = forms[args.form]
        D._mass_matrix_entries = entries  # mass_matrix and forward_dynamics read it at trace time
        row = {"jaxpr_eqns": len(jax.make_jaxpr(lambda q: D._stack_matrix(entries(D._links(p, q))))(q0[0]).jaxpr.eqns)}
        for prog, f in programs().items():
            lowered = jax.jit(f).lower(p, q0)
            t0 = time.perf_counter()
            compiled = lowered.compile()
            t_compile = time.perf_counter() - t0
            jax.block_until_ready(compiled(p, q0))
            t0 = time.perf_counter()
            for _ in range(args.repeat):
                r = compiled(p, q0)
            jax.block_until_ready(r)
            row[prog] = {"compile_s": t_compile, "run_s": (time.perf_counter() - t0) / args.repeat,
                         "hlo_multiplies": len(re.findall(r" multiply\(", compiled.as_text()))}
        print("ROW " + json.dumps(row))
        return
    out = {"batch": args.batch, "steps": args.steps, "forms": {}}
    for name in forms:
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--form", name, "--batch", str(args.batch),
                            "--steps", str(args.steps), "--repeat", str(args.repeat)], capture_output=True, text=True)
        line = next((x for x in r.stdout.splitlines() if x.startswith("ROW ")), None)
        if r.returncode != 0 or line is None:
            raise SystemExit(f"mass_matrix: the {name} form failed:\n{r.stderr[-3000:]}")
        out["forms"][name] = json.loads(line[4:])
    c, n = out["forms"]["crba"], out["forms"]["ne"]
    print(f"jaxpr equations of M: crba {c['jaxpr_eqns']}, ne {n['jaxpr_eqns']}")
    for prog in ("mass_matrix", "rollout", "rollout_value_and_grad"):
        a, b = c[prog], n[prog]
        print(f"{prog:24s} compile {a['compile_s']:6.2f} / {b['compile_s']:6.2f} s   run {a['run_s'] * 1e3:8.3f} / "
              f"{b['run_s'] * 1e3:8.3f} ms (crba/ne {a['run_s'] / b['run_s']:.2f})   HLO multiplies {a['hlo_multiplies']} / {b['hlo_multiplies']}")
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
