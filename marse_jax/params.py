"""Parameters of a serial arm (the ETS-MARSE by default): one pytree, its defaults, its checks.

Everything the paper gives (Tables 1-3) and every value it does not give (inertia tensors, COM
directions, friction, torque limits, backlash) is set here, in :func:`etsmarse_params`, with the
reason for each assumption next to it. Nothing else in the package holds a physical constant.

Conventions
-----------
* Modified (Craig) Denavit-Hartenberg, Table 2: frame i = frame i-1 . RotX(alpha_{i-1}) .
  TransX(a_{i-1}) . RotZ(theta_i + theta_offset_i) . TransZ(d_i). Index i-1 of ``alpha``/``a`` is
  stored at position i-1 of the length-n arrays, i.e. ``alpha[i]`` is the twist *before* joint i+1.
* n, the number of joints, is the length of the per-joint fields (:func:`n_joints`); every
  function of the package takes it from there. Other robots come from robot files
  (:mod:`marse_jax.robots`).
* ``com[i]`` (3,) and ``inertia[i]`` (3, 3, about the COM) are expressed in link frame i+1.
* ``gravity`` (3,) is in the base frame 0, whose z axis is joint 1's (vertical) axis.
* Angles in rad, lengths in m, masses in kg, torques in N m.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

ETSMARSE_JOINTS = 7  # the ETS-MARSE's joint count (Table 2)


class ArmParams(NamedTuple):
    """Physical parameters of an n-joint serial arm of revolute joints (a JAX pytree; every leaf an
    array; the shapes below for n = 7)."""

    alpha: jax.Array  # (7,) modified-DH twist alpha_{i-1}, rad
    a: jax.Array  # (7,) modified-DH length a_{i-1}, m
    d: jax.Array  # (7,) modified-DH offset d_i, m
    theta_offset: jax.Array  # (7,) constant added to the joint angle, rad
    mass: jax.Array  # (7,) link mass, kg
    com: jax.Array  # (7, 3) centre of mass in link frame, m
    inertia: jax.Array  # (7, 3, 3) inertia tensor about the COM in link frame, kg m^2
    gravity: jax.Array  # (3,) gravitational acceleration in base frame, m/s^2
    friction_viscous: jax.Array  # (7,) viscous friction coefficient, N m s/rad
    friction_coulomb: jax.Array  # (7,) Coulomb friction level, N m
    backlash: jax.Array  # (7,) total play (width) between motor and link, rad
    torque_limit: jax.Array  # (7,) actuator saturation |tau| <= limit, N m (inf: none)
    q_min: jax.Array  # (7,) lower joint limit (Table 1), rad (-inf: none)
    q_max: jax.Array  # (7,) upper joint limit (Table 1), rad (inf: none)
    armature: jax.Array  # (7,) rotor inertia reflected to the joint (J_m G^2 of a geared motor), kg m^2; adds to M's diagonal


def shapes(n: int) -> dict:
    """{field: shape} of an n-joint arm."""
    return {name: (3,) if name == "gravity" else (n, 3) if name == "com" else (n, 3, 3) if name == "inertia" else (n,)
            for name in ArmParams._fields}


def n_joints(params: ArmParams) -> int:
    """The number of joints n of ``params`` (the length of its per-joint fields; static under jit)."""
    return int(params.mass.shape[-1])

# Table 3 of the paper.
TABLE3_MASS = (3.475, 3.737, 0.0, 2.066, 0.0, 0.779, 0.496)
TABLE3_COM = (0.0984, 0.1959, 0.0, 0.163, 0.0, 0.121, 0.0622)
D_SHOULDER, D_ELBOW, D_WRIST = 0.145, 0.25, 0.267  # d_s, d_e, d_w (Table 3 "link length")
# Table 1 of the paper, degrees.
TABLE1_LIMITS_DEG = ((0, 140), (0, 140), (-85, 75), (0, 120), (-85, 85), (-30, 20), (-50, 60))

# ---- Assumptions (the paper gives none of these) -------------------------------------------------
# COM direction: each link's mass lies along the segment it carries, at Table 3's distance.
#   link 1: on its own axis, inside the shoulder offset d_s (below frame 1) -- it only spins about z;
#   link 2 (upper arm): towards the elbow, which is at (0, -d_e, 0) in frame 2 (alpha_2 = +pi/2);
#   link 4 (forearm): towards the wrist, at (0, -d_w, 0) in frame 4 (alpha_4 = +pi/2);
#   links 6, 7 (hand/handle): beyond the wrist, along +x of their frames, which at q = 0 continues
#   the forearm direction (theta_6 offset -pi/2).
COM_DIRECTIONS = ((0, 0, -1), (0, -1, 0), (0, 0, 0), (0, -1, 0), (0, 0, 0), (1, 0, 0), (1, 0, 0))
# Inertia: a solid cylinder of radius LINK_RADIUS along the COM direction, of length 2 x COM
# distance (uniform-rod reading of Table 3), about its COM.
LINK_RADIUS = 0.04
# Friction: harmonic-drive-like joints, small compared with the gravity torques (~10 N m).
FRICTION_VISCOUS = 0.05
FRICTION_COULOMB = 0.1
# Backlash: 0.2 deg of play, a typical value for harmonic drives with a worn flex spline.
BACKLASH = math.radians(0.2)
# Torque limits: shoulder joints > elbow > wrist, of the order of the motors used in such arms.
TORQUE_LIMIT = (60.0, 60.0, 30.0, 30.0, 15.0, 15.0, 15.0)
GRAVITY = (0.0, 0.0, -9.81)


def cylinder_inertia(mass: float, length: float, radius: float, axis: np.ndarray) -> np.ndarray:
    """Inertia about the COM of a solid cylinder whose axis is the unit vector ``axis``."""
    axis = np.asarray(axis, dtype=float)
    i_axial = 0.5 * mass * radius**2
    i_trans = mass * (3.0 * radius**2 + length**2) / 12.0
    outer = np.outer(axis, axis)
    return i_trans * (np.eye(3) - outer) + i_axial * outer


def etsmarse_params(dtype=jnp.float64, **overrides) -> ArmParams:
    """The ETS-MARSE arm of Tables 1-3, with the documented assumptions of this module.

    Any field can be replaced by keyword, e.g. ``etsmarse_params(friction_coulomb=np.zeros(7))``.
    The result is validated (see :func:`validate_params`).
    """
    alpha = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2])
    d = np.array([D_SHOULDER, 0.0, D_ELBOW, 0.0, D_WRIST, 0.0, 0.0])
    offset = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -np.pi / 2, 0.0])
    mass = np.array(TABLE3_MASS)
    dirs = np.array(COM_DIRECTIONS, dtype=float)
    com = dirs * np.array(TABLE3_COM)[:, None]
    inertia = np.stack(
        [
            cylinder_inertia(m, 2.0 * c, LINK_RADIUS, u) if m > 0 else np.zeros((3, 3))
            for m, c, u in zip(TABLE3_MASS, TABLE3_COM, dirs)
        ]
    )
    lim = np.radians(np.array(TABLE1_LIMITS_DEG, dtype=float))
    fields = dict(
        alpha=alpha,
        a=np.zeros(ETSMARSE_JOINTS),
        d=d,
        theta_offset=offset,
        mass=mass,
        com=com,
        inertia=inertia,
        gravity=np.array(GRAVITY),
        friction_viscous=np.full(ETSMARSE_JOINTS, FRICTION_VISCOUS),
        friction_coulomb=np.full(ETSMARSE_JOINTS, FRICTION_COULOMB),
        backlash=np.full(ETSMARSE_JOINTS, BACKLASH),
        torque_limit=np.array(TORQUE_LIMIT),
        q_min=lim[:, 0],
        q_max=lim[:, 1],
        armature=np.zeros(ETSMARSE_JOINTS),  # the paper's eq 2 has none
    )
    unknown = set(overrides) - set(fields)
    if unknown:
        raise ValueError(
            f"etsmarse_params: unknown field(s) {sorted(unknown)}; valid fields are {list(fields)}"
        )
    fields.update(overrides)
    params = ArmParams(**{k: jnp.asarray(v, dtype=dtype) for k, v in fields.items()})
    validate_params(params)
    return params


def ideal(params: ArmParams) -> ArmParams:
    """The same arm without non-idealities: no friction, no backlash, no saturation."""
    z = jnp.zeros_like(params.mass)
    return params._replace(
        friction_viscous=z, friction_coulomb=z, backlash=z, torque_limit=jnp.full_like(z, jnp.inf)
    )


def validate_params(params: ArmParams) -> ArmParams:
    """Check shapes, finiteness and physical validity; raise ``ValueError`` naming the field.

    Runs on concrete values (not under ``jit``); call it where parameters enter the program.
    """
    if not isinstance(params, ArmParams):
        raise TypeError(f"expected ArmParams, got {type(params).__name__}")
    n = np.shape(params.mass)[0] if np.ndim(params.mass) == 1 else 0
    if n < 1:
        raise ValueError(f"ArmParams.mass has shape {np.shape(params.mass)}; give one mass per joint, shape (n,) with n >= 1")
    for name, shape in shapes(n).items():
        v = np.asarray(getattr(params, name))
        if v.shape != shape:
            raise ValueError(f"ArmParams.{name} has shape {v.shape}; expected {shape} for the {n}-joint arm that "
                             f"ArmParams.mass describes: give every per-joint field {n} entries")
        finite_ok = np.isfinite(v) | ((name in ("torque_limit", "q_max")) & (v == np.inf)) | ((name == "q_min") & (v == -np.inf))
        if not np.all(finite_ok):
            raise ValueError(f"ArmParams.{name} contains NaN or inf: {v}; give finite values")
    mass = np.asarray(params.mass)
    if np.any(mass < 0):
        i = int(np.argmin(mass))
        raise ValueError(f"ArmParams.mass[{i}] = {mass[i]} is negative; masses must be >= 0 kg")
    for name in ("friction_viscous", "friction_coulomb", "backlash", "armature"):
        v = np.asarray(getattr(params, name))
        if np.any(v < 0):
            raise ValueError(f"ArmParams.{name} = {v} has a negative entry; use values >= 0")
    if np.any(np.asarray(params.torque_limit) <= 0):
        raise ValueError("ArmParams.torque_limit must be > 0 (use inf for no saturation)")
    bad = np.flatnonzero(np.asarray(params.q_min) >= np.asarray(params.q_max))
    if bad.size:
        j = int(bad[0])
        raise ValueError(f"ArmParams.q_min[{j}] = {float(params.q_min[j])} is not below ArmParams.q_max[{j}] = "
                         f"{float(params.q_max[j])}; give every joint a range with min < max")
    inertia = np.asarray(params.inertia, dtype=float)
    for i in range(n):
        I = inertia[i]
        scale = max(np.abs(I).max(), 1e-30)
        if np.abs(I - I.T).max() > 1e-9 * scale:
            raise ValueError(f"ArmParams.inertia[{i}] is not symmetric: {I.tolist()}")
        ev = np.linalg.eigvalsh(I)
        if mass[i] > 0 and ev.min() <= 0:
            raise ValueError(
                f"ArmParams.inertia[{i}] is not positive definite (eigenvalues {ev}) although "
                f"link {i + 1} has mass {mass[i]} kg; give a symmetric positive definite tensor"
            )
        if mass[i] == 0 and np.abs(I).max() > 0:
            raise ValueError(f"ArmParams.inertia[{i}] is nonzero for a massless link {i + 1}")
        if mass[i] > 0 and (ev[0] + ev[1] < ev[2] * (1 - 1e-9)):
            raise ValueError(
                f"ArmParams.inertia[{i}] violates the triangle inequality of principal moments "
                f"{ev}: no rigid body has it"
            )
    return params


def combine_bodies(m1, c1, I1, m2, c2, I2):
    """Mass, COM and inertia (about the new COM) of two rigid bodies fixed in one frame."""
    m = m1 + m2
    c = jnp.where(m > 0, (m1 * c1 + m2 * c2) / jnp.where(m > 0, m, 1.0), c1)

    def shifted(mk, ck, Ik):
        r = ck - c
        return Ik + mk * (jnp.dot(r, r) * jnp.eye(3, dtype=r.dtype) - jnp.outer(r, r))

    return m, c, shifted(m1, c1, I1) + shifted(m2, c2, I2)


class Segment(NamedTuple):
    """One segment of a person's arm worn by the robot: a solid cylinder fixed to one link."""

    name: str  # e.g. "upper_arm"
    link: int  # the link that carries it, from 0 (link i+1 of the robot)
    length: float  # m
    axis: tuple  # unit vector (3,) along the segment from its proximal joint, in the link's frame
    mass_fraction: float  # of the body mass (anthropometric table)
    com_fraction: float  # COM's distance from the proximal end / length


class Person(NamedTuple):
    """How a robot carries a person's arm: its segments and the anthropometric table they use."""

    segments: tuple  # of Segment
    radius: float = 0.045  # m, every segment's cylinder radius
    source: str = ""  # the anthropometric table


# Winter, Biomechanics and Motor Control of Human Movement, Table 4.1: mass fraction of the body,
# COM's distance from the proximal joint as a fraction of the segment's length.
SEGMENT_MASS_FRACTION = {"upper_arm": 0.028, "forearm": 0.016, "hand": 0.006}
SEGMENT_COM_FRACTION = {"upper_arm": 0.436, "forearm": 0.430, "hand": 0.506}
WINTER = "Winter, Biomechanics and Motor Control of Human Movement, Table 4.1"
HAND_LENGTH = 0.19  # m (Winter's hand is wrist to finger tip; the ETS-MARSE's handle is held mid-hand)
# The ETS-MARSE's person: the upper arm rides on link 2, the forearm on link 4, the hand on link 7 (the
# handle); the upper arm and forearm are the robot's d_e and d_w long (Table 3).
ETSMARSE_PERSON = Person(
    segments=tuple(Segment(name, link, length, axis, SEGMENT_MASS_FRACTION[name], SEGMENT_COM_FRACTION[name])
                   for name, link, length, axis in (("upper_arm", 1, D_ELBOW, (0.0, -1.0, 0.0)),
                                                    ("forearm", 3, D_WRIST, (0.0, -1.0, 0.0)),
                                                    ("hand", 6, HAND_LENGTH, (1.0, 0.0, 0.0)))),
    radius=0.045, source=WINTER)


def add_human_arm(params: ArmParams, body_mass, person: Person = ETSMARSE_PERSON) -> ArmParams:
    """Add a person's arm segments (a body of ``body_mass`` kg) to the links that carry them.

    Each segment of ``person`` has ``mass_fraction * body_mass`` kg, its COM at ``com_fraction *
    length`` along its axis from the link frame's origin, and the inertia of a solid cylinder of
    ``person.radius``; it is merged into its link (:func:`combine_bodies`). The default is the
    ETS-MARSE's person (Winter's fractions: upper arm 0.028 at 0.436 of its length, forearm 0.016
    at 0.430, hand 0.006 at 0.506; on links 2, 4 and 7). Differentiable in ``body_mass``.
    """
    dt = params.mass.dtype
    r = person.radius
    mass, com, inertia = params.mass, params.com, params.inertia
    for seg in person.segments:
        length = seg.length
        ms = jnp.asarray(body_mass, dt) * seg.mass_fraction
        cs = jnp.asarray(seg.axis, dt) * seg.com_fraction * length
        u = jnp.asarray(seg.axis, dt)
        outer = jnp.outer(u, u)
        Is = ms * (3 * r**2 + length**2) / 12 * (jnp.eye(3, dtype=dt) - outer)
        Is = Is + 0.5 * ms * r**2 * outer
        link = seg.link
        m, c, I = combine_bodies(mass[link], com[link], inertia[link], ms, cs, Is)
        mass, com, inertia = mass.at[link].set(m), com.at[link].set(c), inertia.at[link].set(I)
    return params._replace(mass=mass, com=com, inertia=inertia)


def scale_params(params: ArmParams, mass_scale=1.0, friction_scale=1.0) -> ArmParams:
    """The same arm with masses/inertias and friction scaled (a plant unlike the nominal model)."""
    mass_scale = jnp.asarray(mass_scale, params.mass.dtype)
    return params._replace(
        mass=params.mass * mass_scale,
        inertia=params.inertia * mass_scale[..., None, None],
        friction_viscous=params.friction_viscous * friction_scale,
        friction_coulomb=params.friction_coulomb * friction_scale,
    )
