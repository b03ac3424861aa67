"""The plant backends as values: how a rollout steps the arm and evaluates the controller's model.

A :class:`Plant` holds the two functions of the closed loop that have several implementations --
the plant's step (eqs 2-3 with friction and the disturbance) and the inverse dynamics of the
controller's nominal model (the ``M a + C qd + G`` of eq 10) -- and, for the continuous mode's
implicit step, the plant's ``M`` and bias forces. :func:`marse_jax.loop.rollout` takes one
(``backend=``) and reads nothing else about the backend::

    rollout(..., backend=NATIVE)                 # XLA, any device (the default)
    rollout(..., backend=ffi())                  # the model compiled from C++ (CPU, sampled mode)
    rollout(..., backend=pallas(block=128))      # single Pallas kernels (GPU, sampled mode)
    rollout(..., backend=mjx(model))             # MuJoCo MJX's rigid-body dynamics as the plant
    rollout(..., backend="ffi")                  # by name (:func:`get`)

Every backend computes the same model (equal to rounding; tests/test_ffi_plant.py,
test_pallas_plant.py, test_mjx.py).
"""
from __future__ import annotations

import functools
import sys
from typing import Callable, NamedTuple

import jax

from . import dynamics, ffi_plant, mjx_plant, plant

NAMES = ("native", "ffi", "pallas", "mjx")
SAMPLED_ONLY = ("ffi", "pallas")  # the backends without the continuous mode's M and bias forces


class Plant(NamedTuple):
    """One backend (module docstring). Functions of concrete settings only: a Plant is hashable
    and can be a static argument."""

    name: str
    step: Callable  # (params, q, qd, tau, h, method, external, friction_smooth) -> (q', qd'), as plant.step
    inverse_dynamics: Callable  # (params, q, qd, qdd) -> tau, as dynamics.inverse_dynamics (the nominal model's)
    terms: Callable | None = None  # (params, q, qd) -> (M, C qd + G): the continuous mode's step; None: sampled mode only
    drawn: bool = False  # takes plant parameters as a draws.Drawn (their family compiled into its kernels)
    gl_flush: str = "xla"  # the GL blocks' flush that ControlOptions.gl_flush = "auto" picks with this backend


NATIVE = Plant("native", plant.step, dynamics.inverse_dynamics, dynamics.dynamics_terms)


def ffi() -> Plant:
    """The plant step and the model's inverse dynamics in compiled C++ (:mod:`marse_jax.ffi_plant`;
    CPU, sampled mode). Raises RuntimeError saying why where it cannot run (no compiler, a GPU)."""
    ok, why = ffi_plant.available()
    if not ok:
        raise RuntimeError(why)
    return FFI


FFI = Plant("ffi", ffi_plant.step, ffi_plant.inverse_dynamics)


def pallas(block: int = 128, adjoint: str = "kernel") -> Plant:
    """The same two as single Pallas kernels (:mod:`marse_jax.pallas_plant`; GPU, sampled mode; off
    a GPU in Pallas' interpreter, for tests). ``block``: arms per program; ``adjoint``: reverse
    mode by the adjoint kernel ("kernel") or by XLA's VJP of the kernel's code ("xla"). The same
    settings give the same value (one compile)."""
    if adjoint not in ("kernel", "xla"):
        raise ValueError(f"pallas(adjoint={adjoint!r}); use 'kernel' or 'xla'")
    return _pallas(int(block), adjoint)


@functools.lru_cache(maxsize=None)
def _pallas(block: int, adjoint: str) -> Plant:
    from . import pallas_plant  # Triton and Pallas load only when a Pallas backend is asked for (~1 s)

    return Plant("pallas", functools.partial(pallas_plant.step, block=block, adjoint=adjoint),
                 functools.partial(pallas_plant.inverse_dynamics, block=block, adjoint=adjoint), drawn=True, gl_flush="pallas")


def mjx(model) -> Plant:
    """MuJoCo MJX's rigid-body dynamics as the plant (``mjx.step`` per substep; ``M`` and the bias
    forces from ``mjx.forward`` in the continuous mode), ``model`` from
    :func:`marse_jax.mjx_plant.mjx_model` at the plant step and integrator of the loop (traced
    models, e.g. one per plant draw under ``vmap``, work too; not with ``Windows(parallel=True)``,
    whose reverse rules would close over a traced model). Friction, saturation, backlash and the
    disturbance still come from the plant parameters; the controller's model is the native one."""

    def step(params, q, qd, tau, h, method="rk4", external=0.0, friction_smooth=0.0):
        return mjx_plant.step(model, q, qd, tau - plant.joint_friction(params, qd, friction_smooth) - external)

    return Plant("mjx", step, dynamics.inverse_dynamics, lambda params, q, qd: mjx_plant.terms(model, q, qd))


def get(backend, params=None, h=None, integrator="rk4") -> Plant:
    """A Plant, or the one of a name in :data:`NAMES`; ``"mjx"`` builds its model from the concrete
    plant ``params`` at step ``h`` with ``integrator``."""
    if isinstance(backend, Plant):
        return backend
    if backend == "native":
        return NATIVE
    if backend == "ffi":
        return ffi()
    if backend == "pallas":
        return pallas()
    if backend == "mjx":
        return mjx(mjx_plant.mjx_model(params, h, integrator))
    raise ValueError(f"backend={backend!r}; use one of {NAMES} or a marse_jax.backends.Plant")


def auto(mode: str) -> str:
    """The name of the fastest backend for a scenario here: the compiled model (ffi) in the sampled
    mode on a CPU where a C++ compiler builds it, else native (with a one-line warning, once, when a
    CPU lacks the compiler)."""
    if mode != "sampled" or jax.default_backend() != "cpu":
        return "native"
    ok, why = ffi_plant.available()
    if not ok:
        _warn_once(f"marse: warning: backend 'auto' uses the XLA model, several times slower per tuning step than the compiled "
                   f"one: {why}. Set CXX to a C++ compiler, or backend = \"native\" to silence this.")
    return "ffi" if ok else "native"


@functools.lru_cache(maxsize=None)
def _warn_once(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
