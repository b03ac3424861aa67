"""The plant step compiled: ``plant.step`` as a C++ XLA FFI handler for the CPU (``backend="ffi"``).

:func:`step` takes the same arguments and returns the same (q', qd') as :func:`marse_jax.plant.step`
(eq 2/3 with viscous + Coulomb friction, semi-implicit Euler or RK4, tau and E held over the step),
but the arithmetic runs in ``csrc/plant_step.cc``: straight-line C++ with the bias forces by
Newton-Euler, M(q) by the composite-rigid-body algorithm and a Cholesky solve. It is one
``custom_call`` inside the jitted graph, so it composes with ``jit``, ``vmap`` (any operand may be
batched, parameters included) and ``lax.scan``. Reverse mode is compiled too: the adjoint of the
step with respect to q, qd, tau and external (``step_vjp`` in the C++); the parameters' cotangent
comes from the XLA step's VJP (:func:`marse_jax.plant.step`), traced only when the parameters are
differentiated (``symbolic_zeros``: a plant draw in tuning is not, and its gradient's trace then
holds no XLA dynamics).

Why: XLA:CPU compiles our scalar dynamics into ~50 fusions per forward-dynamics evaluation and
duplicates shared subexpressions into each, so the XLA RK4 step costs ~12 us on one core where
MuJoCo C takes ~8 us (``benchmarks/plant.py``). Straight-line C++ of the same model takes ~3 us.

The library is built on first use with the C++ compiler of the machine (``$CXX``, default ``g++``;
``-O3 -march=native``, no fast-math) against the FFI headers that jaxlib ships, and cached in
``$MARSE_JAX_CACHE`` (default ``~/.cache/marse_jax``) under a hash of the source, the flags, the
compiler, jaxlib and the CPU; a build takes ~4 s. CPU only: on a GPU, use ``backend="native"``.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import itertools
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero, custom_vjp_primal_tree_values

from . import plant
from .params import ArmParams, n_joints

SOURCE = Path(__file__).with_name("csrc") / "plant_step.cc"
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-w")
DTYPES = (jnp.dtype(jnp.float64), jnp.dtype(jnp.float32))
# The library's handlers: (symbol in plant_step.cc, target name without the dtype and joint count)
_HANDLERS = {"step": "MarsePlantStep", "step_vjp": "MarsePlantStepVjp", "id": "MarseId", "id_vjp": "MarseIdVjp"}


def n_packed(n: int) -> int:
    """kParams of plant_step.cc compiled for n joints."""
    return n * 20 + 3


def _target(kind: str, dtype, n: int) -> str:
    """The FFI target of a handler for ``dtype`` in the library compiled for ``n`` joints."""
    return f"marse_{kind}_{'f64' if jnp.dtype(dtype) == jnp.float64 else 'f32'}_n{n}"


def _cpu_id() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def library_path(n: int = 7) -> Path:
    """Build (once; cached on disk) and return the shared library of ``csrc/plant_step.cc``
    compiled for ``n`` joints (``-DMARSE_N=n``)."""
    cxx = os.environ.get("CXX", "g++")
    exe = shutil.which(cxx)
    if exe is None:
        raise RuntimeError(f"backend='ffi' compiles csrc/plant_step.cc with a C++ compiler, and {cxx!r} is not on "
                           f"PATH: install g++ (or set CXX), or use backend='native'")
    import jaxlib

    include = jax.ffi.include_dir()
    version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    flags = (*FLAGS, f"-DMARSE_N={int(n)}")
    key = hashlib.sha256("\0".join([SOURCE.read_text(), *flags, *version, jaxlib.__version__, _cpu_id()]).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("MARSE_JAX_CACHE", Path.home() / ".cache" / "marse_jax"))
    out = cache / f"plant_step-{key}.so"
    if out.exists():
        return out
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: build under the temporary directory instead
        cache = Path(tempfile.gettempdir()) / "marse_jax"
        cache.mkdir(parents=True, exist_ok=True)
        out = cache / out.name
        if out.exists():
            return out
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
    os.close(fd)
    try:
        r = subprocess.run([exe, *flags, "-I", include, str(SOURCE), "-o", tmp], capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"backend='ffi': building {SOURCE.name} failed ({exe}):\n{r.stderr[-2000:]}")
        os.replace(tmp, out)  # atomic: a concurrent build of the same key writes the same file
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return out


@functools.lru_cache(maxsize=None)
def _register(n: int = 7) -> None:
    lib = ctypes.cdll.LoadLibrary(str(library_path(n)))
    for (kind, sym), dt in itertools.product(_HANDLERS.items(), DTYPES):
        name = _target(kind, dt, n)
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, sym + ("F64" if dt == jnp.float64 else "F32"))), platform="cpu")
        # Each arm is independent: under a sharded batch XLA may split the call along the batch
        # dimensions (without this it all-gathers the batch and runs all of it on every device).
        jax.ffi.register_ffi_target_as_batch_partitionable(name)


def available(n: int = 7) -> tuple[bool, str]:
    """(True, "") when :func:`step` can run here for an ``n``-joint arm, else (False, why)."""
    if jax.default_backend() != "cpu":
        return False, f"backend='ffi' has a CPU kernel only, and JAX's default device is {jax.default_backend()}"
    try:
        _register(int(n))
    except (RuntimeError, OSError) as e:
        return False, str(e)
    return True, ""


def pack_params(params: ArmParams, dtype=None):
    """One arm's parameter vector of plant_step.cc, shape (20 n + 3,): per link alpha, a, d,
    theta_offset, mass, com[3], inertia[9] (row-major), friction_viscous, friction_coulomb, armature;
    then gravity[3]."""
    dtype = dtype or params.mass.dtype
    n = n_joints(params)
    col = lambda x: jnp.asarray(x, dtype).reshape(n, -1)
    links = jnp.concatenate([col(params.alpha), col(params.a), col(params.d), col(params.theta_offset), col(params.mass),
                             col(params.com), col(params.inertia), col(params.friction_viscous), col(params.friction_coulomb), col(params.armature)], axis=1)
    return jnp.concatenate([links.reshape(-1), jnp.asarray(params.gravity, dtype)])


def _call(params, q, qd, tau, ext, h, method, smooth):
    n = q.shape[-1]
    _register(n)
    dt = q.dtype
    ops = [pack_params(params, dt), q, qd, tau, ext]  # one arm each; vmap adds the batch dimensions
    out = (jax.ShapeDtypeStruct((n,), dt),) * 2
    return tuple(jax.ffi.ffi_call(_target("step", dt, n), out, vmap_method="expand_dims")(
        *ops, h=np.float64(h), method=np.int64(plant.METHODS.index(method)), smooth=np.float64(smooth)))


def _call_vjp(params, q, qd, tau, ext, gq, gqd, h, method, smooth):
    dt = q.dtype
    n = q.shape[-1]
    ops = [pack_params(params, dt), q, qd, tau, ext, jnp.asarray(gq, dt), jnp.asarray(gqd, dt)]
    out = (jax.ShapeDtypeStruct((n,), dt),) * 3
    return tuple(jax.ffi.ffi_call(_target("step_vjp", dt, n), out, vmap_method="expand_dims")(
        *ops, h=np.float64(h), method=np.int64(plant.METHODS.index(method)), smooth=np.float64(smooth)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7))
def _step(params, q, qd, tau, ext, h, method, smooth):
    return _call(params, q, qd, tau, ext, h, method, smooth)


def _values(*args):
    """The values of custom_vjp primals (symbolic_zeros=True), and whether any leaf of the first
    one is differentiated."""
    vals = custom_vjp_primal_tree_values(args)
    return vals, any(x.perturbed for x in jax.tree.leaves(args[0], is_leaf=lambda x: isinstance(x, CustomVJPPrimal)))


def _residuals(with_params, *res):
    """The residuals, their length telling the backward pass whether the parameters are
    differentiated (a trailing None: no leaf, so nothing traced). They are not in tuning and
    Monte-Carlo runs (the plant draws are inputs), and the backward pass then traces no XLA VJP."""
    return (*res, None) if with_params else res


def _dense(g):
    return jnp.zeros(g.shape, g.dtype) if isinstance(g, SymbolicZero) else g


def _step_fwd(params, q, qd, tau, ext, h, method, smooth):
    (params, q, qd, tau, ext), with_params = _values(params, q, qd, tau, ext)
    return _call(params, q, qd, tau, ext, h, method, smooth), _residuals(with_params, params, q, qd, tau, ext)


def _step_bwd(h, method, smooth, res, g):
    # (q, qd, tau, external): the step's adjoint in C++ (step_vjp in plant_step.cc: the RK4 / Euler
    # stages swept back, each acceleration by the implicit-function form with the Newton-Euler
    # recursion's adjoint). The parameters, when differentiated: the XLA step's VJP. Tracing it
    # (RK4 over the scalar Newton-Euler graph) took ~12 s of each tuning gradient's trace even
    # where XLA then dropped it, hence _residuals.
    params, q, qd, tau, ext = res[:5]
    with_params = len(res) == 6
    g = tuple(_dense(x) for x in g)
    qb, qdb, tnb = _call_vjp(params, q, qd, tau, ext, g[0], g[1], h, method, smooth)
    pb = None
    if with_params:
        _, vjp = jax.vjp(lambda p: plant.step(p, q, qd, tau, h, method, ext, smooth), params)
        (pb,) = vjp(g)
    return pb, qb, qdb, tnb, -tnb


_step.defvjp(_step_fwd, _step_bwd, symbolic_zeros=True)


def step(params: ArmParams, q, qd, tau, h, method="rk4", external=0.0, friction_smooth=0.0):
    """:func:`marse_jax.plant.step`, compiled (see the module docstring): one arm, q, qd, tau of
    shape (n,) and ``external`` scalar or (n,), all of one float dtype (``vmap`` for a batch, as
    with plant.step); ``h``, ``method`` and ``friction_smooth`` are Python numbers."""
    if method not in plant.METHODS:
        raise ValueError(f"step: method={method!r} is not one of {plant.METHODS}")
    for name, v in (("h", h), ("friction_smooth", friction_smooth)):
        if not isinstance(v, (int, float, np.floating, np.integer)):
            raise TypeError(f"ffi_plant.step: {name} must be a Python number (it is compiled into the call), got {type(v).__name__}")
    q = jnp.asarray(q)
    if q.dtype not in DTYPES:
        raise TypeError(f"ffi_plant.step: q has dtype {q.dtype}; the kernel takes float32 or float64")
    dt = q.dtype
    n = n_joints(params)
    qd, tau, ext = (jnp.asarray(x, dt) for x in (qd, tau, external))
    ext = jnp.broadcast_to(ext, (n,)) if ext.ndim == 0 else ext
    for name, x in (("q", q), ("qd", qd), ("tau", tau), ("external", ext)):
        if x.shape != (n,):
            raise ValueError(f"ffi_plant.step: {name} has shape {x.shape}; expected ({n},) for the {n}-joint arm (vmap for a batch)")
    ok, why = available(n)
    if not ok:
        raise RuntimeError(why)
    return _step(params, q, qd, tau, ext, float(h), method, float(friction_smooth))


@jax.custom_vjp
def _inverse_dynamics(params, q, qd, qdd):
    return _id_call(params, q, qd, qdd)


def _id_call(params, q, qd, qdd):
    n = q.shape[-1]
    _register(n)
    dt = q.dtype
    out = jax.ShapeDtypeStruct((n,), dt)
    return jax.ffi.ffi_call(_target("id", dt, n), out, vmap_method="expand_dims")(pack_params(params, dt), q, qd, qdd)


def _id_fwd(params, q, qd, qdd):
    (params, q, qd, qdd), with_params = _values(params, q, qd, qdd)
    return _id_call(params, q, qd, qdd), _residuals(with_params, params, q, qd, qdd)


def _id_bwd(res, g):
    # (q, qd, qdd): the Newton-Euler adjoint in C++; the parameters, when differentiated: the XLA VJP
    params, q, qd, qdd = res[:4]
    with_params = len(res) == 5
    dt = q.dtype
    g = jnp.asarray(_dense(g), dt)
    n = q.shape[-1]
    out = (jax.ShapeDtypeStruct((n,), dt),) * 3
    qb, qdb, qddb = jax.ffi.ffi_call(_target("id_vjp", dt, n), out, vmap_method="expand_dims")(pack_params(params, dt), q, qd, qdd, g)
    pb = None
    if with_params:
        from .dynamics import inverse_dynamics as xla_id

        _, vjp = jax.vjp(lambda p: xla_id(p, q, qd, qdd), params)
        (pb,) = vjp(g)
    return pb, qb, qdb, qddb


_inverse_dynamics.defvjp(_id_fwd, _id_bwd, symbolic_zeros=True)


def inverse_dynamics(params: ArmParams, q, qd, qdd):
    """:func:`marse_jax.inverse_dynamics` (tau = M qdd + C qd + G, eq 2 without friction), compiled:
    one arm, (n,) operands of one float dtype; ``vmap`` for a batch. Reverse mode in C++ for q, qd,
    qdd (the Newton-Euler recursion's adjoint); the XLA VJP for the parameters."""
    q = jnp.asarray(q)
    if q.dtype not in DTYPES:
        raise TypeError(f"ffi_plant.inverse_dynamics: q has dtype {q.dtype}; the kernel takes float32 or float64")
    n = n_joints(params)
    qd, qdd = jnp.asarray(qd, q.dtype), jnp.asarray(qdd, q.dtype)
    for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
        if x.shape != (n,):
            raise ValueError(f"ffi_plant.inverse_dynamics: {name} has shape {x.shape}; expected ({n},) for the {n}-joint arm (vmap for a batch)")
    ok, why = available(n)
    if not ok:
        raise RuntimeError(why)
    return _inverse_dynamics(params, q, qd, qdd)
