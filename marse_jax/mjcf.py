"""MuJoCo MJCF of an arm (the ETS-MARSE, or any robot file): an independent reference and an alternative plant.

Body i sits in body i-1 at pos = (a_{i-1}, -sin(alpha_{i-1}) d_i, cos(alpha_{i-1}) d_i) with
orientation RotX(alpha_{i-1}) . RotZ(theta_offset_i); joint i is a hinge about the body's z axis;
the inertial frame is at the link's COM with the full inertia tensor of ``params``. This is the
modified-DH chain of Table 2 written as MuJoCo bodies, so MuJoCo's M(q) and bias forces must equal
ours (``tests/test_dynamics.py`` checks it).
"""
from __future__ import annotations

import numpy as np

from .dynamics import twist
from .params import ArmParams, n_joints, validate_params


# MuJoCo rejects a moving body whose mass or inertia is below mjMINVAL (1e-15), and Table 3 has
# two massless links (3 and 5). They get this stand-in mass (kg) and inertia (kg m^2): it changes
# M(q) by ~2e-14 and the bias forces by ~2e-13 (measured at |qd| <= 3 rad/s), far below the 1e-10
# tolerance of the reference tests.
MASSLESS_STANDIN = 1e-14


def _quat_rx_rz(alpha: float, theta: float) -> np.ndarray:
    qx = np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])
    qz = np.array([np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)])
    w1, x1, y1, z1 = qx
    w2, x2, y2, z2 = qz
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def to_mjcf(
    params: ArmParams,
    timestep: float = 1e-3,
    integrator: str = "Euler",
    joint_damping: bool = False,
    joint_limits: bool = False,
    name: str = "ets_marse",
) -> str:
    """An MJCF string of the arm described by ``params``.

    ``joint_damping`` puts ``params.friction_viscous`` into MuJoCo's joint damping (off by default:
    friction is applied by :mod:`marse_jax.plant`). ``joint_limits`` adds Table 1's ranges as
    MuJoCo limits (constraints: MJX cannot differentiate through them). No body has a collision
    geom; the capsules are visual only (``contype=0``) and carry no mass.
    """
    validate_params(params)
    P = {k: np.asarray(v, dtype=float) for k, v in params._asdict().items()}
    lines = [
        f'<mujoco model="{name}">',
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
        f'  <option timestep="{timestep!r}" integrator="{integrator}" gravity="{_fmt(P["gravity"])}">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <worldbody>",
    ]
    indent = "    "
    n = n_joints(params)
    for i in range(n):
        al, a, d, off = P["alpha"][i], P["a"][i], P["d"][i], P["theta_offset"][i]
        ca, sa = twist(np.float64(al))  # cos(pi/2) = 0, as in the other forms of the model
        pos = np.array([a, -sa * d, ca * d])
        quat = _quat_rx_rz(al, off)
        lines.append(f'{indent}<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">')
        ind2 = indent + "  "
        attrs = f'name="j{i + 1}" type="hinge" axis="0 0 1"'
        if P["armature"][i] != 0:
            attrs += f' armature="{float(P["armature"][i])!r}"'
        if joint_damping:
            attrs += f' damping="{float(P["friction_viscous"][i])!r}"'
        if joint_limits and np.isfinite(P["q_min"][i]) and np.isfinite(P["q_max"][i]):
            attrs += f' range="{_fmt([P["q_min"][i], P["q_max"][i]])}"'
        lines.append(f"{ind2}<joint {attrs}/>")
        m, I = P["mass"][i], P["inertia"][i]
        if m <= 0:  # MuJoCo refuses massless moving bodies; see MASSLESS_STANDIN
            m, I = MASSLESS_STANDIN, MASSLESS_STANDIN * np.eye(3)
        full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        lines.append(
            f'{ind2}<inertial pos="{_fmt(P["com"][i])}" mass="{float(m)!r}" fullinertia="{_fmt(full)}"/>'
        )
        if P["mass"][i] > 0:
            c = P["com"][i]
            if np.linalg.norm(c) > 1e-9:
                lines.append(
                    f'{ind2}<geom type="capsule" fromto="0 0 0 {_fmt(2 * c)}" size="0.03" '
                    'contype="0" conaffinity="0" mass="0"/>'
                )
        indent = ind2
    for i in reversed(range(n)):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines += ["  </worldbody>", "  <actuator>"]
    lines += [f'    <motor name="m{i + 1}" joint="j{i + 1}" gear="1"/>' for i in range(n)]
    lines += ["  </actuator>", "</mujoco>"]
    return "\n".join(lines) + "\n"
