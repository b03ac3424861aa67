"""Reading compiled programs: the loops, ops, copies and memory traffic in XLA's optimised HLO text,
and the Triton launch sites of a lowered module. What the benchmarks under ``benchmarks/`` use to
say what one compiled closed-loop step is made of (``kernels.py``, ``hlo_copies.py``, ``triton_ir.py``).

    txt = jax.jit(f).lower(x).compile().as_text()
    census(txt)       # one row per while loop: trip count, opcode counts, traffic estimate
    copies(txt)       # the unfused copy instructions, with how many times each runs per call
"""
from __future__ import annotations

import collections
import re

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


def nbytes(type_text: str) -> int:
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
        size[name] = nbytes(head)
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


def parse(txt):
    """{computation: [instruction lines]} of an HLO module's text (kernels.computations), and the
    entry computation's name under "__entry__"."""
    comps = computations(txt)
    comps["__entry__"] = re.search(r"^ENTRY\s+%?([\w.\-]+)", txt, re.M).group(1)
    return comps


def multipliers(comps):
    """How many times each computation runs per call of the entry: trip counts multiplied along while
    bodies (conditions, calls and conditional branches count once; fusions are not followed)."""
    mult = collections.Counter()
    fused = set()

    def visit(c, k):
        mult[c] += k
        for line in comps.get(c, []):
            op = opcode(line)
            if op == "fusion":
                fused.update(re.findall(r"calls=%([\w.\-]+)", line))
            elif op == "while":
                n = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                n = int(n.group(1)) if n else 1
                visit(re.search(r"body=%([\w.\-]+)", line).group(1), k * n)
                visit(re.search(r"condition=%([\w.\-]+)", line).group(1), k * (n + 1))
            elif op in ("call", "conditional", "async-start", "custom-call"):
                # (reduce, scatter, sort, map: their computations run per element inside the op)
                m = re.search(r"branch_computations=\{([^}]*)\}", line)
                callees = re.findall(r"%([\w.\-]+)", m.group(1)) if m else re.findall(r"(?:to_apply|calls)=%([\w.\-]+)", line)
                callees += re.findall(r"(?:true|false)_computation=%([\w.\-]+)", line)
                for callee in callees:
                    visit(callee, k)

    visit(comps["__entry__"], 1)
    return mult, fused


def copies(txt):
    comps = parse(txt)
    mult, fused = multipliers(comps)
    rows = collections.defaultdict(lambda: {"count": 0, "bytes": 0})
    for c, lines in comps.items():
        if c == "__entry__" or c in fused or not mult.get(c):
            continue
        for line in lines:
            if opcode(line) not in ("copy", "copy-start"):
                continue
            shape = line.split(" = ", 1)[1].split(" ", 1)[0]
            op = re.search(r'op_name="([^"]*)"', line)
            r = rows[(c, shape)]
            r["count"] += 1
            r["bytes"] = nbytes(shape)
            r["runs"] = mult[c]
            r["op_name"] = op.group(1)[-160:] if op else ""
    out = [{"computation": c, "shape": s, "copies": r["count"], "bytes_each": r["bytes"], "runs_per_call": r["runs"],
            "executions_per_call": r["count"] * r["runs"], "bytes_per_call": r["count"] * r["runs"] * r["bytes"],
            "op_name": r["op_name"]} for (c, s), r in rows.items()]
    out.sort(key=lambda r: -r["bytes_per_call"])
    return out


def launch_counts(text):
    """For each Triton call site of a lowered module (in text order): how many times one evaluation of
    the module runs it -- the calls of the function holding it, counted back to the entry function
    through every caller (the kernels' jitted launches are private functions called from several
    places). Calls inside loops count once: a launch site, not a dynamic count."""
    bodies, order = {}, []
    for chunk in re.split(r"\n\s*func\.func ", "\n" + text)[1:]:
        m = re.match(r"(?:(?:public|private) )?@([\w.$-]+)", chunk)
        if m:
            bodies[m.group(1)] = chunk
            order.append(m.group(1))
    callers = {name: [] for name in bodies}
    for g, body in bodies.items():
        for f in re.findall(r"call @([\w.$-]+)\(", body):
            if f in callers:
                callers[f].append(g)
    memo = {}

    def count(f):
        if f not in memo:
            memo[f] = sum(count(g) for g in callers[f]) if callers[f] else 1
        return memo[f]

    out = []
    for name in order:
        out += [count(name)] * sum("xla.gpu.triton" in line for line in bodies[name].splitlines())
    return out
