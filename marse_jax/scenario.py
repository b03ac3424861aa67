"""One scenario value: what every command simulates, built one way from a config's tables.

A :class:`Scenario` holds the robot, the reference, the loop, the controller and its options, the
ranges of the plant draws (the person's body mass, the friction scale, the disturbance level, the
error of the controller's model) and the cost that scores a rollout. It is built by
:func:`make_scenario` from a validated config (:func:`marse_jax.config.validate_tuning`: the
``[scenario]`` and ``[loss]`` tables, and ``[train]`` for the training rollouts' options), the
same way for ``marse-tune``, :func:`tuning.objective.make_objective`, ``marse-mc`` and
``marse-study``. Draws of it are :mod:`marse_jax.draws`; rollouts and scores of a draw are
:mod:`marse_jax.evaluation`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import backends
from . import references as RF
from .controllers import ControlOptions, Controller, get_controller
from .cost import Cost, make_cost
from .gradients import Whole, Windows
from .loop import LoopConfig
from .params import ArmParams, add_human_arm, etsmarse_params

REFERENCES = {"hand_to_mouth": RF.hand_to_mouth, "sine": RF.sine}  # scenario.reference's names


class Scenario(NamedTuple):
    """Everything static about the simulated task (module docstring); an immutable pytree of
    static values and arrays, hashable where jit needs it static through its fields."""

    controller: Controller
    reference: object  # a reference of marse_jax.references
    duration: float  # s per rollout
    loop: LoopConfig  # its disturbance_sigma is the fixed level, or 1 where the level is drawn (disturbance_scale)
    options: ControlOptions
    robot: ArmParams  # the exoskeleton without a person, in the scenario's dtype (continuous mode: no saturation or backlash)
    nominal: ArmParams  # the controller's model: the robot with a nominal_body_mass person (before any model error)
    nominal_body_mass: float  # kg
    body_mass: tuple  # (low, high) kg: the person of a draw, uniform
    friction_scale: tuple  # (low, high): the plant's friction scale of a draw, uniform
    disturbance_sigma: tuple  # (low, high) N m: E(t)'s level of a draw (eq 38), uniform; low == high: fixed
    model_error: float  # the model's masses and inertias off by (1 + err), err uniform in [-model_error, model_error]
    cost: Cost  # the weights of a rollout's cost (marse_jax.cost)
    backend: object  # a marse_jax.backends.Plant, or "mjx" (a model per draw: marse_jax.evaluation)
    q0: object = None  # initial joint angles; None: at rest on the reference's first pose

    @property
    def sigma_drawn(self) -> bool:
        """Whether each draw has its own disturbance level (else every rollout has loop.disturbance_sigma)."""
        return self.disturbance_sigma[0] != self.disturbance_sigma[1]

    @property
    def dtype(self):
        return self.robot.mass.dtype


def resolve_backend(backend: str, mode: str):
    """The rollout backend of a scenario: the named one (:mod:`marse_jax.backends`); "auto": the
    compiled model (ffi) where it runs -- the sampled mode on a CPU with a C++ compiler -- else the
    XLA one. The two agree to rounding (tests/test_ffi_plant.py); on one CPU core the compiled one
    makes value_and_grad of the default loss ~10x faster. The continuous mode runs the native one
    (the other backends step the sampled-data loop only). "mjx" stays a name: it needs a MuJoCo
    model per plant draw (:func:`marse_jax.evaluation.mjx_models`)."""
    if backend == "mjx":
        return "mjx"
    if mode != "sampled":
        return backends.NATIVE
    return backends.get(backends.auto(mode) if backend == "auto" else backend)


def robot_of(mode: str, dtype) -> ArmParams:
    """The ETS-MARSE without a person, in ``dtype``; the continuous mode (the paper's idealised
    loop) has no torque saturation and no backlash."""
    robot = etsmarse_params(dtype=dtype)
    if mode == "continuous":
        robot = robot._replace(torque_limit=jnp.full(7, jnp.inf, dtype), backlash=jnp.zeros(7, dtype))
    return robot


def sigma_range(v) -> tuple:
    """(low, high) of ``scenario.disturbance_sigma``: one level, or a range each draw's is uniform in."""
    return (float(v[0]), float(v[1])) if isinstance(v, (list, tuple)) else (float(v), float(v))


def make_scenario(cfg: dict, mode: str | None = None, dtype: str | None = None, controller: Controller | None = None) -> Scenario:
    """The scenario of a validated config (:func:`marse_jax.config.validate_tuning`). ``mode`` and
    ``dtype`` override the config's; ``controller``: a controller value instead of the one
    ``scenario.controller`` names (a variant with the same gains). The loop's gradient options
    (``train.grad_window_s``, ``checkpoint_every``, ...) and the training plant's smoothed friction
    come from ``[train]``: they change how reverse mode runs and the training rollouts, never a
    forward evaluation (:mod:`marse_jax.evaluation` runs those with the exact plant and sign)."""
    s, t = cfg["scenario"], cfg.get("train", {})
    mode = mode or s["mode"]
    dt = jnp.dtype(dtype or s["dtype"])
    robot = robot_of(mode, dt)
    window = int(round(t.get("grad_window_s", 0.0) * s["control_rate"]))
    every = t.get("checkpoint_every", 0)
    gradient = Windows(window, every, t.get("parallel_windows", False), t.get("window_sample", 0)) if window else Whole(every)
    lo, hi = sigma_range(s["disturbance_sigma"])
    loop = LoopConfig(mode=mode, h=1.0 / s["control_rate"], substeps=s["substeps"], disturbance_sigma=lo if lo == hi else 1.0,
                      integrator=s["integrator"] if mode == "sampled" else "rk4", unroll=s["unroll"],
                      gradient=gradient, friction_smooth=t.get("friction_smooth", 0.0))
    return Scenario(
        controller=controller or get_controller(s["controller"]), reference=REFERENCES[s["reference"]](),
        duration=s["duration"], loop=loop, options=ControlOptions(memory_s=s["memory_s"], gl_block=s["gl_block"]),
        robot=robot, nominal=add_human_arm(robot, s["nominal_body_mass"]), nominal_body_mass=s["nominal_body_mass"],
        body_mass=tuple(s["body_mass"]), friction_scale=tuple(s["friction_scale"]), disturbance_sigma=(lo, hi),
        model_error=s["model_error"], cost=make_cost(cfg["loss"], t), backend=resolve_backend(s["backend"], mode),
    )
