"""Robot files: any serial arm of revolute joints, from a TOML description or a MuJoCo MJCF.

A robot file (``robots/NAME.toml``, shipped with the package like ``configs/``; or any path) holds::

    name = "Puma 560"
    convention = "standard"        # or "modified": which DH convention [joints] and [links] follow
    gravity = [0.0, 0.0, -9.81]    # m/s^2, in the base frame
    [joints]                       # one entry per joint, n joints
    alpha = [...]                  # rad; modified: alpha_{i-1} (the twist before joint i); standard: alpha_i (after it)
    a = [...]                      # m;   modified: a_{i-1};  standard: a_i
    d = [...]                      # m, d_i (both conventions)
    theta_offset = [...]           # rad, added to the joint angle (both conventions)
    q_min = [...]                  # rad (-inf: no limit)
    q_max = [...]                  # rad (inf: no limit)
    friction_viscous = [...]       # N m s/rad
    friction_coulomb = [...]       # N m
    backlash = [...]               # rad, total play between motor and link
    torque_limit = [...]           # N m (inf: no saturation)
    armature = [...]               # kg m^2, the rotor's inertia reflected to the joint (J_m G^2); adds to M's diagonal
    [links]
    mass = [...]                   # kg (0: a massless link, with zero inertia)
    com = [[x, y, z], ...]         # m, in link frame i of the file's convention
    inertia = [[ixx, iyy, izz, ixy, ixz, iyz], ...]   # kg m^2 about the COM, same frame
    [person]                       # optional: the robot is worn (an exoskeleton)
    source = "Winter ... Table 4.1"
    radius = 0.045                 # m, each segment a solid cylinder
    [person.segments.upper_arm]    # one table per segment
    link = 2                       # the link that carries it, from 1
    length = 0.25                  # m
    axis = [0.0, -1.0, 0.0]        # along the segment from its proximal joint, in that link's frame
    mass_fraction = 0.028          # of the body mass
    com_fraction = 0.436           # COM's distance from the proximal end / length
    [motions.reach]                # optional: joint-space motions, minimum-jerk between rests
    times = [0.0, 2.0, 3.0, 5.0]   # s
    points_deg = [[...], ...]      # one row of n angles (degrees) per time

A per-joint key may be one number for every joint. Standard DH (frame i = frame i-1 . RotZ(theta_i)
. TransZ(d_i) . TransX(a_i) . RotX(alpha_i), link i's inertial data in frame i) is converted to the
package's modified form exactly: joint i's modified frame is standard frame i-1 . RotZ(theta_i) .
TransZ(d_i), so alpha_{i-1}, a_{i-1} move one place and link i's COM and inertia are mapped through
the fixed transform TransX(a_i) . RotX(alpha_i); the last link's a_n, alpha_n (a tool frame) change
no joint torque. :func:`from_mjcf` reads a chain of hinge joints from an MJCF instead.
"""
from __future__ import annotations

import math
import os
import tomllib
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .params import ArmParams, Person, Segment, validate_params

JOINT_KEYS = ("alpha", "a", "d", "theta_offset", "q_min", "q_max", "friction_viscous", "friction_coulomb", "backlash",
              "torque_limit", "armature")
LINK_KEYS = ("mass", "com", "inertia")
SEGMENT_KEYS = ("link", "length", "axis", "mass_fraction", "com_fraction")


class RobotError(ValueError):
    """A robot file or MJCF that cannot be used; the message names the field or element and the fix."""


class Robot(NamedTuple):
    """A robot: its parameters (modified DH, float64), the person it carries (or None), its motions."""

    name: str
    params: ArmParams
    person: Person | None
    motions: dict  # {name: (times (k,), points (k, n) rad)}
    source: str  # the file it came from

    @property
    def n_joints(self) -> int:
        return int(self.params.mass.shape[0])

    def arm(self, dtype=jnp.float64) -> ArmParams:
        """The parameters in ``dtype``."""
        return ArmParams(*(jnp.asarray(v, dtype) for v in self.params))


def shipped_robot(name: str) -> str | None:
    """The path of ``robots/<name>.toml`` as shipped with the package (``marse_jax/robot_files`` in a
    wheel install, ``robots/`` beside it in a source tree), or None."""
    here = os.path.dirname(os.path.abspath(__file__))
    for folder in (os.path.join(here, "robot_files"), os.path.join(os.path.dirname(here), "robots")):
        path = os.path.join(folder, name if name.endswith(".toml") else f"{name}.toml")
        if os.path.isfile(path):
            return path
    return None


def shipped_names() -> list:
    """The names of the shipped robot files."""
    here = os.path.dirname(os.path.abspath(__file__))
    for folder in (os.path.join(here, "robot_files"), os.path.join(os.path.dirname(here), "robots")):
        if os.path.isdir(folder):
            return sorted(f[:-5] for f in os.listdir(folder) if f.endswith(".toml"))
    return []


def robot_path(name_or_path: str) -> str:
    """A robot file's path: an existing path, or the name of a shipped robot file; else RobotError."""
    if os.path.isfile(name_or_path):
        return name_or_path
    found = shipped_robot(name_or_path) if os.sep not in name_or_path else None
    if found is None:
        raise RobotError(f"robot {name_or_path!r}: no such file and no shipped robot of that name; give a robot file's "
                         f"path or one of {shipped_names()}")
    return found


def load(name_or_path: str) -> Robot:
    """The robot of a robot file (a path, or a shipped name such as ``"etsmarse"``, ``"puma560"``),
    validated: a wrong field raises :class:`RobotError` naming it."""
    path = robot_path(name_or_path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise RobotError(f"robot file {path!r} is not valid TOML: {exc}") from None
    return from_dict(doc, path)


def _fail(where, key, msg, fix):
    if where == "config":  # a scenario's own motion: the config key
        raise RobotError(f"config key '{key}': {msg}; {fix}")
    raise RobotError(f"robot file {where!r}, key '{key}': {msg}; {fix}")


def _array(where, key, v, shape):
    """``v`` as a float array of ``shape`` (a single number broadcast over the joints)."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        _fail(where, key, f"expected numbers, got {v!r}", f"give {shape[0]} numbers (one per joint) or one number")
    if a.ndim == 0 or (a.ndim == len(shape) - 1 and a.shape == shape[1:]):
        a = np.broadcast_to(a, shape).copy()
    if a.shape != shape:
        _fail(where, key, f"has shape {a.shape}, the robot has {shape[0]} joints ({shape} expected)",
              f"give every per-joint key {shape[0]} entries (or one value for all)")
    if np.isnan(a).any():
        _fail(where, key, "contains NaN", "give numbers")
    return a


def from_dict(doc: dict, where: str = "<robot>") -> Robot:
    """The robot of a parsed robot file (module docstring)."""
    if not isinstance(doc, dict):
        raise RobotError(f"robot file {where!r}: expected a table")
    unknown = set(doc) - {"name", "convention", "gravity", "joints", "links", "person", "motions", "notes"}
    if unknown:
        _fail(where, sorted(unknown)[0], "unknown key", "a robot file has name, convention, gravity, notes, [joints], [links], "
              "[person], [motions]")
    convention = doc.get("convention")
    if convention not in ("modified", "standard"):
        _fail(where, "convention", f"{convention!r}", "write convention = \"modified\" (Craig) or \"standard\" (DH's own)")
    for sec in ("joints", "links"):
        if not isinstance(doc.get(sec), dict):
            _fail(where, sec, "missing or not a table", f"add a [{sec}] table")
    J, L = doc["joints"], doc["links"]
    for sec, table, keys in (("joints", J, JOINT_KEYS), ("links", L, LINK_KEYS)):
        bad = set(table) - set(keys)
        if bad:
            _fail(where, f"{sec}.{sorted(bad)[0]}", "unknown key", f"[{sec}] has {list(keys)}")
        missing = [k for k in keys if k not in table and not (sec == "joints" and k in _JOINT_DEFAULTS)]
        if missing:
            _fail(where, f"{sec}.{missing[0]}", "missing", f"give {missing[0]} (one per joint)")
    if not isinstance(L["mass"], list) or not L["mass"]:
        _fail(where, "links.mass", f"expected a list of one mass per link, got {L['mass']!r}", "give n masses (kg)")
    n = len(L["mass"])
    mass = _array(where, "links.mass", L["mass"], (n,))
    com = _array(where, "links.com", L["com"], (n, 3))
    six = _array(where, "links.inertia", L["inertia"], (n, 6))
    inertia = np.array([[[x, xy, xz], [xy, y, yz], [xz, yz, z]] for x, y, z, xy, xz, yz in six])
    joints = {k: _array(where, f"joints.{k}", J.get(k, _JOINT_DEFAULTS.get(k)), (n,)) for k in JOINT_KEYS}
    gravity = _array(where, "gravity", doc.get("gravity", [0.0, 0.0, -9.81]), (3,))
    _check_physics(where, mass, inertia, joints)
    if convention == "standard":
        joints["alpha"], joints["a"], com, inertia = standard_to_modified(joints["alpha"], joints["a"], com, inertia)
    params = ArmParams(alpha=joints["alpha"], a=joints["a"], d=joints["d"], theta_offset=joints["theta_offset"], mass=mass,
                       com=com, inertia=inertia, gravity=gravity, friction_viscous=joints["friction_viscous"],
                       friction_coulomb=joints["friction_coulomb"], backlash=joints["backlash"],
                       torque_limit=joints["torque_limit"], q_min=joints["q_min"], q_max=joints["q_max"], armature=joints["armature"])
    try:
        validate_params(params)
    except ValueError as exc:
        raise RobotError(f"robot file {where!r}: {exc}") from None
    person = _person(where, doc.get("person"), n)
    motions = _motions(where, doc.get("motions", {}), n, joints["q_min"], joints["q_max"])
    return Robot(str(doc.get("name", os.path.basename(where))), params, person, motions, where)


_JOINT_DEFAULTS = {"theta_offset": 0.0, "q_min": -math.inf, "q_max": math.inf, "friction_viscous": 0.0,
                   "friction_coulomb": 0.0, "backlash": 0.0, "torque_limit": math.inf, "armature": 0.0}


def _check_physics(where, mass, inertia, joints):
    """The checks of :func:`marse_jax.params.validate_params`, named by the robot file's keys."""
    for i, m in enumerate(mass):
        if not (math.isfinite(m) and m >= 0):
            _fail(where, f"links.mass[{i}]", f"{m} kg", "give a finite mass >= 0 (0 only for a massless link)")
        I = inertia[i]
        if not np.isfinite(I).all():
            _fail(where, f"links.inertia[{i}]", "not finite", "give finite moments")
        ev = np.linalg.eigvalsh(I)
        if m > 0 and ev.min() <= 0:
            _fail(where, f"links.inertia[{i}]", f"not positive definite (principal moments {ev.tolist()})",
                  "give the inertia about the COM of a body with mass: every principal moment > 0")
        if m > 0 and ev[0] + ev[1] < ev[2] * (1 - 1e-9):
            _fail(where, f"links.inertia[{i}]", f"principal moments {ev.tolist()} break the triangle inequality "
                  "(I1 + I2 >= I3)", "no rigid body has them; check the tensor and its frame")
        if m == 0 and np.abs(I).max() > 0:
            _fail(where, f"links.inertia[{i}]", "nonzero for a massless link", "give zeros, or the link's mass")
    for k in ("friction_viscous", "friction_coulomb", "backlash", "armature"):
        bad = np.flatnonzero(~(joints[k] >= 0) | ~np.isfinite(joints[k]))
        if bad.size:
            _fail(where, f"joints.{k}[{bad[0]}]", f"{joints[k][bad[0]]}", "give a finite value >= 0")
    bad = np.flatnonzero(~(joints["torque_limit"] > 0))
    if bad.size:
        _fail(where, f"joints.torque_limit[{bad[0]}]", f"{joints['torque_limit'][bad[0]]}", "give a limit > 0 (inf: none)")
    bad = np.flatnonzero(~(joints["q_min"] < joints["q_max"]))
    if bad.size:
        j = bad[0]
        _fail(where, f"joints.q_min[{j}]", f"{joints['q_min'][j]} is not below q_max[{j}] = {joints['q_max'][j]}",
              "give min < max (rad)")
    for k in ("alpha", "a", "d", "theta_offset"):
        if not np.isfinite(joints[k]).all():
            _fail(where, f"joints.{k}", "not finite", "give finite DH parameters")


def rot_x(alpha):
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def standard_to_modified(alpha, a, com, inertia):
    """Modified-DH (alpha_{i-1}, a_{i-1}) and the links' COM and inertia in the modified frames, of a
    standard-DH arm (module docstring): modified frame i = standard frame i . (TransX(a_i) RotX(alpha_i))^-1."""
    n = len(alpha)
    alpha_m = np.concatenate([[0.0], alpha[:-1]])
    a_m = np.concatenate([[0.0], a[:-1]])
    com_m, inertia_m = np.empty_like(com), np.empty_like(inertia)
    for i in range(n):
        R = rot_x(alpha[i])
        com_m[i] = np.array([a[i], 0.0, 0.0]) + R @ com[i]
        inertia_m[i] = R @ inertia[i] @ R.T
    return alpha_m, a_m, com_m, inertia_m


def _person(where, table, n) -> Person | None:
    if table is None:
        return None
    if not isinstance(table, dict):
        _fail(where, "person", "not a table", "write [person] with [person.segments.NAME] tables")
    bad = set(table) - {"source", "radius", "segments"}
    if bad:
        _fail(where, f"person.{sorted(bad)[0]}", "unknown key", "[person] has source, radius and segments")
    radius = table.get("radius", 0.045)
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius > 0:
        _fail(where, "person.radius", f"{radius!r}", "give a radius > 0 (m)")
    segs = table.get("segments")
    if not isinstance(segs, dict) or not segs:
        _fail(where, "person.segments", "missing or empty", "give one [person.segments.NAME] table per segment")
    out = []
    for name, seg in segs.items():
        key = f"person.segments.{name}"
        if not isinstance(seg, dict):
            _fail(where, key, "not a table", f"give {list(SEGMENT_KEYS)}")
        bad = set(seg) - set(SEGMENT_KEYS)
        missing = [k for k in SEGMENT_KEYS if k not in seg]
        if bad or missing:
            _fail(where, f"{key}.{sorted(bad)[0] if bad else missing[0]}", "unknown key" if bad else "missing", f"give {list(SEGMENT_KEYS)}")
        link = seg["link"]
        if isinstance(link, bool) or not isinstance(link, int) or not 1 <= link <= n:
            _fail(where, f"{key}.link", f"{link!r}", f"give the carrying link's number, 1 to {n}")
        axis = np.asarray(seg["axis"], np.float64)
        if axis.shape != (3,) or not abs(np.linalg.norm(axis) - 1) < 1e-9:
            _fail(where, f"{key}.axis", f"{seg['axis']!r}", "give a unit vector of 3 numbers")
        for k, hi in (("length", math.inf), ("mass_fraction", 1.0), ("com_fraction", 1.0)):
            v = seg[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= hi:
                _fail(where, f"{key}.{k}", f"{v!r}", f"give a number in (0, {hi:g}]")
        out.append(Segment(name, link - 1, float(seg["length"]), tuple(float(x) for x in axis), float(seg["mass_fraction"]),
                           float(seg["com_fraction"])))
    return Person(tuple(out), float(radius), str(table.get("source", "")))


def motion_of(table: dict, robot: Robot, key: str):
    """(times, points in rad) of a waypoint table {times, points_deg} for ``robot`` (a scenario's
    own motion), checked as a robot file's motions are; RobotError naming ``key``."""
    p = robot.params
    return _motion("config", key, table, robot.n_joints, np.asarray(p.q_min), np.asarray(p.q_max))


def _motions(where, table, n, q_min, q_max) -> dict:
    if not isinstance(table, dict):
        _fail(where, "motions", "not a table", "write [motions.NAME] tables")
    return {name: _motion(where, f"motions.{name}", m, n, q_min, q_max) for name, m in table.items()}


def _motion(where, key, m, n, q_min, q_max):
    """(times, points in rad) of one waypoint table, checked (RobotError naming ``key``)."""
    if not isinstance(m, dict) or set(m) != {"times", "points_deg"}:
        _fail(where, key, f"has keys {sorted(m) if isinstance(m, dict) else m!r}", "give times (s) and points_deg (one row of n angles per time)")
    T = np.asarray(m["times"], np.float64)
    P = np.asarray(m["points_deg"], np.float64)
    if T.ndim != 1 or T.size < 2 or not (np.diff(T) > 0).all():
        _fail(where, f"{key}.times", f"{m['times']!r}", "give at least two strictly increasing times")
    if P.shape != (T.size, n):
        _fail(where, f"{key}.points_deg", f"has shape {P.shape}", f"give {T.size} rows (one per time) of {n} angles")
    rad = np.radians(P)
    out_of = np.argwhere((rad < q_min - 1e-12) | (rad > q_max + 1e-12))
    if out_of.size:
        k, j = out_of[0]
        _fail(where, f"{key}.points_deg[{k}][{j}]", f"{P[k, j]} deg is outside joint {j + 1}'s range",
              "keep every waypoint inside [q_min, q_max]")
    return T, rad


# ---- MJCF ----------------------------------------------------------------------------------------


def _mj_quat_mat(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def from_mjcf(path: str, name: str | None = None) -> Robot:
    """The robot of an MJCF (a file path or an XML string) whose moving bodies form one chain of
    hinge joints, as a modified-DH :class:`Robot` with the same dynamics.

    The model is compiled by MuJoCo; at q = 0, every joint's axis line in the world gives the DH
    frames (Khalil and Kleinfinger's construction: x_i along the common normal of axes i and i+1;
    parallel axes take the normal through the previous origin, intersecting ones their cross
    product); each body's inertial data are mapped into its joint's frame, bodies welded to a moving
    body are merged into it, and gravity is expressed in frame 0 (z along joint 1's axis). Joint
    ``damping``, ``frictionloss`` and ``armature`` become viscous and Coulomb friction and the rotor
    inertia, a limited joint's ``range``
    its limits, a motor's ``ctrlrange`` times its gear (or ``forcerange``) its torque limit.
    Refused, naming the element: a slide, ball or free joint, a body with more than one joint, a
    branch of moving bodies, a joint's ``stiffness`` (springs are not modelled),
    no hinge at all."""
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_path(path) if os.path.isfile(path) else mujoco.MjModel.from_xml_string(path)
    except ValueError as exc:
        raise RobotError(f"MJCF {path[:200]!r}: MuJoCo cannot load it: {exc}") from None
    where = path if os.path.isfile(path) else "<MJCF string>"
    bname = lambda b: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body {b}"
    jname = lambda j: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint {j}"
    kinds = {int(mujoco.mjtJoint.mjJNT_SLIDE): "slide", int(mujoco.mjtJoint.mjJNT_BALL): "ball", int(mujoco.mjtJoint.mjJNT_FREE): "free"}
    for j in range(model.njnt):
        if int(model.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_HINGE):
            raise RobotError(f"MJCF {where!r}: joint {jname(j)!r} is a {kinds[int(model.jnt_type[j])]} joint; a robot here is a "
                             "chain of revolute (hinge) joints -- remove it or make it a hinge")
        if model.jnt_stiffness[j] != 0:
            raise RobotError(f"MJCF {where!r}: joint {jname(j)!r} has stiffness {model.jnt_stiffness[j]}; joint springs are not "
                             "modelled -- remove it")
    if model.njnt == 0:
        raise RobotError(f"MJCF {where!r}: no hinge joint; give a chain of revolute joints")
    moving = [b for b in range(1, model.nbody) if model.body_jntnum[b] > 0]
    for b in moving:
        if model.body_jntnum[b] > 1:
            raise RobotError(f"MJCF {where!r}: body {bname(b)!r} has {model.body_jntnum[b]} joints; give each moving body one hinge")
    # the chain: each moving body's nearest moving ancestor is the previous one
    def moving_parent(b):
        p = model.body_parentid[b]
        while p != 0 and model.body_jntnum[p] == 0:
            p = model.body_parentid[p]
        return p

    chain = []
    for b in moving:
        if moving_parent(b) != (chain[-1] if chain else 0):
            raise RobotError(f"MJCF {where!r}: body {bname(b)!r} branches off the chain (its moving parent is "
                             f"{bname(moving_parent(b))!r}); a robot here is one serial chain")
        chain.append(b)
    n = len(chain)
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    mujoco.mj_kinematics(model, data)
    # joint axis lines in the world at q = 0
    jnt = [model.body_jntadr[b] for b in chain]
    axis = np.array([data.xaxis[j] for j in jnt])
    anchor = np.array([data.xanchor[j] for j in jnt])
    frames = _dh_frames(axis, anchor)
    # inertial data per link: the body and every joint-less body welded below it, in the world
    owner = {}
    for b in range(1, model.nbody):
        p = b
        while p != 0 and model.body_jntnum[p] == 0:
            p = model.body_parentid[p]
        owner[b] = p
    mass, com, inertia = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
    for i, b in enumerate(chain):
        m_tot, first, I_sum = 0.0, np.zeros(3), []
        for c in range(1, model.nbody):
            if owner[c] != b or model.body_mass[c] <= 0:
                continue
            mc = float(model.body_mass[c])
            pc = data.xipos[c]
            Rc = data.ximat[c].reshape(3, 3)
            Ic = Rc @ np.diag(model.body_inertia[c]) @ Rc.T
            m_tot += mc
            first += mc * pc
            I_sum.append((mc, pc, Ic))
        if m_tot <= 0:
            continue
        cw = first / m_tot
        Iw = sum(Ic + mc * (np.dot(pc - cw, pc - cw) * np.eye(3) - np.outer(pc - cw, pc - cw)) for mc, pc, Ic in I_sum)
        R, o = frames[i + 1]
        mass[i], com[i], inertia[i] = m_tot, R.T @ (cw - o), R.T @ Iw @ R
    R0, _ = frames[0]
    gravity = R0.T @ model.opt.gravity
    alpha, a, d, offset = _dh_params(frames, anchor, axis)
    dof = [model.jnt_dofadr[j] for j in jnt]
    fv = np.array([model.dof_damping[k] for k in dof])
    fc = np.array([model.dof_frictionloss[k] for k in dof])
    arm = np.array([model.dof_armature[k] for k in dof])
    lo = np.array([model.jnt_range[j][0] if model.jnt_limited[j] else -math.inf for j in jnt])
    hi = np.array([model.jnt_range[j][1] if model.jnt_limited[j] else math.inf for j in jnt])
    limit = np.full(n, math.inf)
    for u in range(model.nu):
        j = model.actuator_trnid[u][0]
        if j in jnt:
            k = jnt.index(j)
            gear = abs(model.actuator_gear[u][0])
            if model.actuator_ctrllimited[u]:
                limit[k] = min(limit[k], gear * np.abs(model.actuator_ctrlrange[u]).max())
            if model.actuator_forcelimited[u]:
                limit[k] = min(limit[k], np.abs(model.actuator_forcerange[u]).max())
    # a joint's forcerange is a torque limit too
    for k, j in enumerate(jnt):
        if model.jnt_actfrclimited[j]:
            limit[k] = min(limit[k], np.abs(model.jnt_actfrcrange[j]).max())
    # the MJCF's q = 0 is the DH frames' q = 0 by construction (theta_offset), and its joint angle is
    # the DH one up to the axis' sign: _dh_frames keeps MuJoCo's axis direction as z_i.
    params = ArmParams(alpha=alpha, a=a, d=d, theta_offset=offset, mass=mass, com=com, inertia=inertia, gravity=gravity,
                       friction_viscous=fv, friction_coulomb=fc, backlash=np.zeros(n), torque_limit=limit, q_min=lo, q_max=hi, armature=arm)
    try:
        validate_params(params)
    except ValueError as exc:
        raise RobotError(f"MJCF {where!r}: the chain is not a valid arm: {exc}") from None
    return Robot(name or (os.path.splitext(os.path.basename(where))[0] if where != "<MJCF string>" else "mjcf"), params, None, {}, where)


def _unit(v):
    return v / np.linalg.norm(v)


def _dh_frames(z, p, tol=1e-9):
    """Modified-DH frames (R, origin) 0..n in the world for joint axes z_i (unit) through points p_i:
    frame i's z is axis i, its x the common normal towards axis i+1 (module of from_mjcf)."""
    n = len(z)
    z = np.array([_unit(v) for v in z])
    origins, xs = [], []
    for i in range(n):
        if i + 1 < n:
            zi, zj, pi, pj = z[i], z[i + 1], p[i], p[i + 1]
            c = np.cross(zi, zj)
            if np.linalg.norm(c) < tol:  # parallel: the normal through the previous origin (or p_i)
                base = origins[-1] if origins else pi
                oi = pi + np.dot(base - pi, zi) * zi
                w = (pj - oi) - np.dot(pj - oi, zi) * zi
                x = _unit(w) if np.linalg.norm(w) > tol else (xs[-1] if xs else _perp(zi))
            else:
                # closest points of the two lines
                dp = pj - pi
                A = np.array([[zi @ zi, -zi @ zj], [zi @ zj, -zj @ zj]])
                s, t = np.linalg.solve(A, [dp @ zi, dp @ zj])
                oi = pi + s * zi
                w = (pj + t * zj) - oi
                x = _unit(w) if np.linalg.norm(w) > tol else _unit(c)
        else:  # the last frame: on its axis at the previous normal's foot, x as the previous x
            base = origins[-1] if origins else p[i]
            oi = p[i] + np.dot(base - p[i], z[i]) * z[i] if n > 1 else p[i]
            xprev = xs[-1] if xs else _perp(z[i])
            w = xprev - np.dot(xprev, z[i]) * z[i]
            x = _unit(w) if np.linalg.norm(w) > tol else _perp(z[i])
        origins.append(oi)
        xs.append(x)
    frames = []
    # frame 0: z along axis 1, origin at frame 1's, x as frame 1's (so alpha_0 = a_0 = 0, theta_offset_1 = 0)
    R1 = np.stack([xs[0], np.cross(z[0], xs[0]), z[0]], axis=1)
    frames.append((R1, origins[0]))
    for i in range(n):
        frames.append((np.stack([xs[i], np.cross(z[i], xs[i]), z[i]], axis=1), origins[i]))
    return frames


def _perp(z):
    e = np.eye(3)[int(np.argmin(np.abs(z)))]
    return _unit(e - np.dot(e, z) * z)


def _dh_params(frames, anchor, axis):
    """alpha_{i-1}, a_{i-1}, d_i, theta_offset_i of consecutive frames (modified DH at q = 0)."""
    n = len(frames) - 1
    alpha, a, d, off = (np.zeros(n) for _ in range(4))
    for i in range(1, n + 1):
        Rp, op = frames[i - 1]
        Ri, oi = frames[i]
        x, z = Rp[:, 0], Rp[:, 2]
        zi, xi = Ri[:, 2], Ri[:, 0]
        alpha[i - 1] = math.atan2(np.dot(np.cross(z, zi), x), np.dot(z, zi))
        dp = oi - op
        a[i - 1] = np.dot(dp, x)
        d[i - 1] = np.dot(dp, zi)
        xp_in = x  # x_{i-1}; theta_i rotates it onto x_i about z_i
        off[i - 1] = math.atan2(np.dot(np.cross(xp_in, xi), zi), np.dot(xp_in, xi))
        rest = dp - a[i - 1] * x - d[i - 1] * zi
        if np.linalg.norm(rest) > 1e-9 * max(1.0, np.linalg.norm(dp)):
            raise RobotError(f"MJCF: the frames of joints {i - 1} and {i} are not a DH pair (residual {rest}); this is a bug "
                             "in the frame construction -- please report the MJCF")
    return alpha, a, d, off
