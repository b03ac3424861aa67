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
from . import robots
from .controllers import ControlOptions, Controller, get_controller
from .cost import Cost, make_cost
from .gradients import Whole, Windows
from .loop import LoopConfig
from .params import ArmParams, Person, add_human_arm, n_joints


class Scenario(NamedTuple):
    """Everything static about the simulated task (module docstring); an immutable pytree of
    static values and arrays, hashable where jit needs it static through its fields."""

    controller: Controller
    reference: object  # a reference of marse_jax.references
    duration: float  # s per rollout
    loop: LoopConfig  # its disturbance_sigma is the fixed level, or 1 where the level is drawn (disturbance_scale)
    options: ControlOptions
    robot: ArmParams  # the robot without a person, in the scenario's dtype (continuous mode: no saturation or backlash)
    nominal: ArmParams  # the controller's model: the robot with a nominal_body_mass person (before any model error)
    nominal_body_mass: float  # kg
    body_mass: tuple  # (low, high) kg: the person of a draw, uniform (no effect on a robot no person wears)
    friction_scale: tuple  # (low, high): the plant's friction scale of a draw, uniform
    disturbance_sigma: tuple  # (low, high) N m: E(t)'s level of a draw (eq 38), uniform; low == high: fixed
    model_error: float  # the model's masses and inertias off by (1 + err), err uniform in [-model_error, model_error]
    cost: Cost  # the weights of a rollout's cost (marse_jax.cost)
    backend: object  # a marse_jax.backends.Plant, or "mjx" (a model per draw: marse_jax.evaluation)
    q0: object = None  # initial joint angles; None: at rest on the reference's first pose
    person: Person | None = None  # how the robot carries a person (its robot file's [person]); None: it carries none

    def wear(self, params: ArmParams, body_mass) -> ArmParams:
        """``params`` with a person of ``body_mass`` kg on it (:func:`marse_jax.params.add_human_arm`
        with the robot's person), or unchanged for a robot no person wears."""
        return params if self.person is None else add_human_arm(params, body_mass, self.person)

    @property
    def n_joints(self) -> int:
        return n_joints(self.robot)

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


def robot_of(robot: robots.Robot, mode: str, dtype) -> ArmParams:
    """The robot's parameters without a person, in ``dtype``; the continuous mode (the paper's
    idealised loop) has no torque saturation and no backlash."""
    params = robot.arm(dtype)
    if mode == "continuous":
        n = robot.n_joints
        params = params._replace(torque_limit=jnp.full(n, jnp.inf, dtype), backlash=jnp.zeros(n, dtype))
    return params


def reference_of(robot: robots.Robot, name: str):
    """``scenario.reference``: "sine" (the paper's sin t on every joint), a motion of the robot's
    file (minimum-jerk waypoints: the ETS-MARSE's "hand_to_mouth"), or the scenario's own waypoints
    (a table {times, points_deg})."""
    if isinstance(name, dict):
        return RF.waypoints(*robots.motion_of(name, robot, "scenario.reference"))
    if name == "sine":
        return RF.sine(n_joints=robot.n_joints)
    times, points = robot.motions[name]
    return RF.waypoints(times, points)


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
    arm = robots.load(s["robot"])
    robot = robot_of(arm, mode, dt)
    window = int(round(t.get("grad_window_s", 0.0) * s["control_rate"]))
    every = t.get("checkpoint_every", 0)
    gradient = Windows(window, every, t.get("parallel_windows", False), t.get("window_sample", 0)) if window else Whole(every)
    lo, hi = sigma_range(s["disturbance_sigma"])
    loop = LoopConfig(mode=mode, h=1.0 / s["control_rate"], substeps=s["substeps"], disturbance_sigma=lo if lo == hi else 1.0,
                      integrator=s["integrator"] if mode == "sampled" else "rk4", unroll=s["unroll"],
                      gradient=gradient, friction_smooth=t.get("friction_smooth", 0.0))
    wear = lambda p, m: p if arm.person is None else add_human_arm(p, m, arm.person)
    return Scenario(
        controller=controller or get_controller(s["controller"]), reference=reference_of(arm, s["reference"]),
        duration=s["duration"], loop=loop, options=ControlOptions(memory_s=s["memory_s"], gl_block=s["gl_block"]),
        robot=robot, nominal=wear(robot, s["nominal_body_mass"]), nominal_body_mass=s["nominal_body_mass"],
        body_mass=tuple(s["body_mass"]), friction_scale=tuple(s["friction_scale"]), disturbance_sigma=(lo, hi),
        model_error=s["model_error"], cost=make_cost(cfg["loss"], t), backend=resolve_backend(s["backend"], mode),
        person=arm.person,
    )
