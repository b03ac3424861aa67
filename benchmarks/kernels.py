"""What one compiled closed-loop step is made of: the ops in each loop body of the suite's rollout.

    python benchmarks/kernels.py [--batch 4096] [--gl-block 64] [--dtype float32] [--json FILE] [--hlo FILE]

Compiles the rollout that ``benchmarks/suite.py`` times (NCFPIDSMC, sampled loop, L = 1000) and
counts, in the optimised HLO of every ``while`` body (the scans over steps, blocks and RK4 stages),
the top-level instructions by opcode. On a GPU each ``fusion`` and ``custom-call`` there is (at least)
one kernel launch per iteration, so the count bounds how fast a step can be when the batch is too
small to fill the device (launch latency), and every such kernel boundary is a round trip of its
operands through device memory when the batch is large. Bookkeeping opcodes (parameter, tuple,
get-tuple-element, constant, bitcast) cost nothing and are left out. Per loop body it also
estimates the device-memory traffic of one iteration (result + operand bytes of every op: an upper
bound) and names the ops that move the most (``traffic``); ``--backend pallas`` looks at the loop
with the Pallas plant (on a GPU).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.suite import ours_fn  # noqa: E402
from marse_jax.config import atomic_write  # noqa: E402

FREE = {"parameter", "tuple", "get-tuple-element", "constant", "bitcast"}
_HEAD = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_OP = re.compile(r"\b([a-z][a-z0-9\-]*)\(")


def computations(hlo: str) -> dict[str, list[str]]:
    """HLO module text -> {computation name: its instruction lines}."""
    comps, name = {}, None
    for line in hlo.splitlines():
        m = _HEAD.match(line) if line[:1] not in (" ", "\t") else None  # headers start in column 0
        if m:
            name = m.group(1)
            comps[name] = []
        elif name is not None and " = " in line:
            comps[name].append(line.strip())
    return comps


def opcode(line: str) -> str:
    m = _OP.search(line.split(" = ", 1)[1])
    return m.group(1) if m else "?"


_ARRAY = re.compile(r"\b(pred|s8|u8|s16|u16|s32|u32|s64|u64|f16|bf16|f32|f64|c64|c128)\[([\d,]*)\]")
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}


def _nbytes(type_text: str) -> int:
    """Bytes of every array in an HLO type (a tuple's elements summed)."""
    total = 0
    for dt, dims in _ARRAY.findall(type_text):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * _BYTES[dt]
    return total


def traffic(lines: list[str], top: int = 8) -> dict:
    """Device-memory traffic of one iteration of a loop body, estimated from the HLO: per op
    (bookkeeping ops left out) the bytes of its result plus those of its operands. An upper bound:
    a dynamic slice reads less than its operand, an in-place dynamic update writes less than its
    result, and a fusion may read an operand twice. Returns the total and the ``top`` ops by bytes,
    which show what moves the bytes when a step is bound by memory traffic between kernels."""
    size, rows = {}, []
    for line in lines:
        name, rhs = line.split(" = ", 1)
        name = name.replace("ROOT", "").strip().lstrip("%")
        op = opcode(line)
        head = rhs[: _OP.search(rhs).start()] if _OP.search(rhs) else rhs
        size[name] = _nbytes(head)
        if op in FREE or op == "while":
            continue
        args = rhs[_OP.search(rhs).end():].split(")", 1)[0] if _OP.search(rhs) else ""
        read = sum(size.get(a.strip().lstrip("%"), 0) for a in args.split(",") if a.strip())
        rows.append({"op": op, "name": name, "bytes": size[name] + read, "result": head.strip()[:80]})
    rows.sort(key=lambda r: -r["bytes"])
    return {"bytes": sum(r["bytes"] for r in rows), "top": rows[:top]}


def census(hlo: str) -> list[dict]:
    """One row per while loop: its body's name, trip count if XLA knows it, and opcode counts."""
    comps = computations(hlo)
    rows = []
    for lines in comps.values():
        for line in lines:
            if opcode(line) != "while":
                continue
            body = re.search(r"body=%?([\w.\-]+)", line).group(1)
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            ops = collections.Counter(opcode(x) for x in comps.get(body, []))
            for k in FREE:
                ops.pop(k, None)
            rows.append({"body": body, "trip_count": int(trip.group(1)) if trip else None,
                         "ops": dict(ops.most_common()), "launches": sum(v for k, v in ops.items() if k != "while"),
                         "traffic": traffic(comps.get(body, []))})
    return rows


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--gl-block", type=int, default=64)
    ap.add_argument("--integrator", default="rk4", choices=["rk4", "euler"])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--backend", default="native", choices=["native", "pallas"], help="rollout backend (pallas: GPU)")
    ap.add_argument("--json")
    ap.add_argument("--hlo", help="also write the optimised HLO text here")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    f, keys, _, _ = ours_fn(args.batch, args.steps, dtype, backend=args.backend, integrator=args.integrator, gl_block=args.gl_block)
    hlo = f.lower(keys).compile().as_text()
    rows = census(hlo)
    dev = jax.devices()[0]
    print(f"device {dev.device_kind} ({dev.platform}), batch {args.batch}, gl_block {args.gl_block}, {args.dtype}")
    for r in rows:
        top = ", ".join(f"{k} {v}" for k, v in list(r["ops"].items())[:8])
        print(f"  while body {r['body']} (trip {r['trip_count']}): {r['launches']} ops -- {top}")
        tr = r["traffic"]
        print(f"    traffic <= {tr['bytes'] / args.batch:.0f} B per arm per iteration; largest: "
              + "; ".join(f"{x['op']} {x['bytes'] / args.batch:.0f} B ({x['result'][:40]})" for x in tr["top"][:4]))
    out = {"device": f"{dev.device_kind} ({dev.platform})", "batch": args.batch, "gl_block": args.gl_block,
           "dtype": args.dtype, "integrator": args.integrator, "backend": args.backend, "loops": rows}
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))
    if args.hlo:
        atomic_write(args.hlo, hlo)


if __name__ == "__main__":
    main()
