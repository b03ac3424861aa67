"""Scenario and gain configs (TOML): defaults, validation with messages that name the key, writing.

Two kinds of file:
* a gain file (``configs/paper.toml``, what ``marse-tune`` writes): ``controller`` and a
  ``[gains]`` table, each gain one number or a list of one value per joint (7 for the ETS-MARSE);
* a tuning config (``configs/default.toml``): ``[scenario]``, ``[loss]``, ``[train]``.
"""
from __future__ import annotations

import math
import os
import tomllib

import numpy as np

from marse_jax import backends
from marse_jax.controllers import CONTROLLERS, GAIN_FIELDS, GAIN_KEYS, GAIN_SPECS  # noqa: F401
from marse_jax.outputs import write_file as atomic_write  # noqa: F401  (one file, renamed into place)



class ConfigError(ValueError):
    """A config value that cannot be used; the message names the key and the fix."""


def shipped_config(name: str) -> str | None:
    """The path of ``configs/<name>`` as shipped with the package (inside it in a wheel install,
    beside it in a source tree), or None."""
    here = os.path.dirname(os.path.abspath(__file__))
    for folder in (os.path.join(here, "configs"), os.path.join(os.path.dirname(here), "configs")):
        path = os.path.join(folder, name)
        if os.path.isfile(path):
            return path
    return None


def find_config(path: str, beside: str | None = None) -> str:
    """Where to read ``path`` from: itself if it exists; a relative path that does not also in the
    folder of the file ``beside`` (a config's ``train.init``, by its file name); a missing
    ``configs/NAME.toml`` or ``NAME.toml`` in the copies shipped with the package (so that the
    defaults work from any folder). Else ``path`` unchanged (its reader reports it missing)."""
    if os.path.isabs(path) or os.path.exists(path):
        return path
    if beside is not None:
        alt = os.path.join(os.path.dirname(os.path.abspath(beside)), os.path.basename(path))
        if os.path.exists(alt):
            return alt
    if os.path.dirname(os.path.normpath(path)) in ("", "configs"):
        return shipped_config(os.path.basename(path)) or path
    return path


DEFAULTS = {  # configs/default.toml's values (tested): a key a config leaves out has the default scenario's value
    "scenario": {
        "robot": "etsmarse", "controller": "NCFPIDSMC", "reference": "hand_to_mouth", "duration": 10.0, "mode": "sampled",
        "control_rate": 1000.0, "substeps": 1, "disturbance_sigma": 0.5, "memory_s": 0.25,
        "nominal_body_mass": 75.0, "body_mass": [50.0, 110.0], "friction_scale": [0.5, 1.5],
        "backend": "auto", "integrator": "euler", "gl_block": 64, "unroll": 4, "dtype": "float64", "model_error": 0.0,
    },
    "loss": {
        "tracking_weight": 1.0, "tracking_scale": [0.0023, 0.082, 0.0046, 0.034, 0.0069, 0.0068, 0.0062],
        "effort_weight": 0.0, "chattering_weight": 1e-4, "workspace_weight": 100.0, "risk_fraction": 0.0,
    },
    "train": {
        "init": "configs/tune_init.toml", "steps": 60, "seeds": 8, "eval_seeds": 64, "learning_rate": 0.15,
        "clip_norm": 1.0, "adam_eps": 1e-8, "phi_start": 0.5, "phi_end": 0.02, "per_joint": True,
        "tune": list(GAIN_KEYS), "checkpoint_every": 128, "seed": 0, "grad_window_s": 1.0,
        "parallel_windows": False, "friction_smooth": 0.0, "window_sample": 0, "time_budget_s": 0.0,
        "validation_draws": 32, "validate_every": 10, "switching_chattering": False,
    },
}


def _fail(key, msg, fix):
    raise ConfigError(f"config key '{key}': {msg}; {fix}")


def _number(key, v, lo=None, hi=None, lo_open=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(key, f"expected a number, got {v!r}", "give a number")
    if not math.isfinite(v):
        _fail(key, f"{v} is not finite", "give a finite number")
    if integer and int(v) != v:
        _fail(key, f"expected an integer, got {v}", "give a whole number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        _fail(key, f"{v} is below the allowed range", f"use a value {'>' if lo_open else '>='} {lo}")
    if hi is not None and v > hi:
        _fail(key, f"{v} is above the allowed range", f"use a value <= {hi}")
    return int(v) if integer else float(v)


def _range(key, v, lo_open=0.0, lo=None):
    if not (isinstance(v, list) and len(v) == 2):
        _fail(key, f"expected [low, high], got {v!r}", "give two numbers")
    a, b = (_number(f"{key}[{i}]", x, lo=lo_open if lo is None else lo, lo_open=lo is None) for i, x in enumerate(v))
    if a > b:
        _fail(key, f"low {a} > high {b}", "give [low, high] with low <= high")
    return [a, b]


def validate_tuning(cfg: dict) -> dict:
    """Merge ``cfg`` over the defaults and check every key; raise ConfigError naming the key."""
    unknown = set(cfg) - set(DEFAULTS)
    if unknown:
        _fail(sorted(unknown)[0], "unknown section", f"use only {sorted(DEFAULTS)}")
    out = {}
    for sec, defaults in DEFAULTS.items():
        given = cfg.get(sec, {})
        if not isinstance(given, dict):
            _fail(sec, f"expected a table, got {given!r}", f"write [{sec}]")
        bad = set(given) - set(defaults)
        if f"{sec}.ise_weight" in {f"{sec}.{k}" for k in bad} and sec == "loss":
            _fail("loss.ise_weight", "no longer a key: the tracking term is each joint's ISE over its scale squared, averaged over joints",
                  "use loss.tracking_weight and loss.tracking_scale (docs/tuning.md, 'The cost')")
        if bad:
            _fail(f"{sec}.{sorted(bad)[0]}", "unknown key", f"valid keys of [{sec}] are {sorted(defaults)}")
        out[sec] = {**defaults, **given}
    s, l, t = out["scenario"], out["loss"], out["train"]
    if s["controller"] not in CONTROLLERS:
        _fail("scenario.controller", f"unknown controller {s['controller']!r}", f"use one of {list(CONTROLLERS)}")
    robot = scenario_robot(s)
    n = robot.n_joints
    if isinstance(s["reference"], dict):  # the scenario's own waypoints
        from marse_jax import robots

        try:
            robots.motion_of(s["reference"], robot, "scenario.reference")
        except robots.RobotError as exc:
            raise ConfigError(str(exc)) from None
    elif s["reference"] != "sine" and s["reference"] not in robot.motions:
        _fail("scenario.reference", f"unknown reference {s['reference']!r}: not 'sine' and not a motion of the robot file "
              f"{robot.source}", f"use 'sine', one of the robot's motions {sorted(robot.motions)} (its [motions.NAME] tables), "
              "or a table {times = [...], points_deg = [[...], ...]} of waypoints")
    if s["mode"] not in ("sampled", "continuous"):
        _fail("scenario.mode", f"unknown mode {s['mode']!r}", "use 'sampled' or 'continuous'")
    names = ("auto",) + backends.NAMES  # (mjx: a model per plant draw, evaluation only; marse-tune refuses it)
    if s["backend"] not in names:
        _fail("scenario.backend", f"unknown backend {s['backend']!r}", f"use one of {list(names)}")
    if s["backend"] in backends.SAMPLED_ONLY and s["mode"] != "sampled":
        _fail("scenario.backend", f"'{s['backend']}' compiles the sampled-data loop's model", "use mode = 'sampled', or backend 'auto' / 'native'")
    if s["integrator"] not in ("rk4", "euler"):
        _fail("scenario.integrator", f"unknown integrator {s['integrator']!r}", "use 'rk4' or 'euler' (semi-implicit), the sampled mode's plant step")
    if s["integrator"] != "rk4" and s["mode"] != "sampled":
        _fail("scenario.integrator", f"{s['integrator']!r} steps the sampled mode's plant; the continuous mode has its own implicit step",
              "use mode = 'sampled', or integrator = 'rk4'")
    s["gl_block"] = _number("scenario.gl_block", s["gl_block"], lo=0, hi=4096, integer=True)
    s["unroll"] = _number("scenario.unroll", s["unroll"], lo=1, hi=64, integer=True)
    if s["dtype"] not in ("float64", "float32"):
        _fail("scenario.dtype", f"unknown dtype {s['dtype']!r}",
              "use 'float64' or 'float32' (training rollouts only; the held-out evaluation is always float64)")
    s["duration"] = _number("scenario.duration", s["duration"], lo=0.0, hi=60.0, lo_open=True)
    s["control_rate"] = _number("scenario.control_rate", s["control_rate"], lo=10.0, hi=1e5)
    s["substeps"] = _number("scenario.substeps", s["substeps"], lo=1, hi=100, integer=True)
    ds = s["disturbance_sigma"]
    if isinstance(ds, list):
        s["disturbance_sigma"] = _range("scenario.disturbance_sigma", ds, lo=0.0)
    else:
        s["disturbance_sigma"] = _number("scenario.disturbance_sigma", ds, lo=0.0)
    s["model_error"] = _number("scenario.model_error", s["model_error"], lo=0.0)
    if not s["model_error"] < 1:
        _fail("scenario.model_error", f"{s['model_error']} is not below 1", "give a relative error in [0, 1)")
    s["memory_s"] = _number("scenario.memory_s", s["memory_s"], lo=0.0, lo_open=True, hi=10.0)
    s["nominal_body_mass"] = _number("scenario.nominal_body_mass", s["nominal_body_mass"], lo=0.0)
    s["body_mass"] = _range("scenario.body_mass", s["body_mass"], lo_open=0.0)
    s["friction_scale"] = _range("scenario.friction_scale", s["friction_scale"], lo_open=0.0)
    if s["duration"] * s["control_rate"] < 10:
        _fail("scenario.duration", "shorter than 10 control periods", "give a longer duration")
    for k in ("tracking_weight", "effort_weight", "chattering_weight", "workspace_weight"):
        l[k] = _number(f"loss.{k}", l[k], lo=0.0)
    sc = l["tracking_scale"]
    if not isinstance(sc, list):
        sc = [_number("loss.tracking_scale", sc, lo=0.0, lo_open=True)] * n
    if len(sc) != n:
        where = "the default is the ETS-MARSE's 7; " if "tracking_scale" not in cfg.get("loss", {}) else ""
        _fail("loss.tracking_scale", f"has {len(sc)} values and the robot {robot.name!r} {n} joints ({where}rad, one per joint)",
              f"give one number for every joint or a list of {n}: the RMSE per joint that counts 1 in the tracking term")
    l["tracking_scale"] = [_number(f"loss.tracking_scale[{j}]", x, lo=0.0, lo_open=True) for j, x in enumerate(sc)]
    l["risk_fraction"] = _number("loss.risk_fraction", l["risk_fraction"], lo=0.0, hi=1.0)
    if not isinstance(t["init"], str):
        _fail("train.init", f"expected a file name, got {t['init']!r}", "give the path of a gain file")
    t["steps"] = _number("train.steps", t["steps"], lo=0, hi=100000, integer=True)
    t["seeds"] = _number("train.seeds", t["seeds"], lo=1, hi=100000, integer=True)
    t["eval_seeds"] = _number("train.eval_seeds", t["eval_seeds"], lo=1, hi=100000, integer=True)
    t["learning_rate"] = _number("train.learning_rate", t["learning_rate"], lo=0.0, lo_open=True, hi=10.0)
    t["clip_norm"] = _number("train.clip_norm", t["clip_norm"], lo=0.0, lo_open=True)
    t["adam_eps"] = _number("train.adam_eps", t["adam_eps"], lo=0.0, lo_open=True, hi=1.0)
    t["phi_start"] = _number("train.phi_start", t["phi_start"], lo=0.0, lo_open=True)
    t["phi_end"] = _number("train.phi_end", t["phi_end"], lo=0.0, lo_open=True)
    t["checkpoint_every"] = _number("train.checkpoint_every", t["checkpoint_every"], lo=0, integer=True)
    t["seed"] = _number("train.seed", t["seed"], lo=0, integer=True)
    t["time_budget_s"] = _number("train.time_budget_s", t["time_budget_s"], lo=0.0, hi=7 * 86400.0)
    t["validation_draws"] = _number("train.validation_draws", t["validation_draws"], lo=0, hi=100000, integer=True)
    t["validate_every"] = _number("train.validate_every", t["validate_every"], lo=1, hi=100000, integer=True)
    t["grad_window_s"] = _number("train.grad_window_s", t["grad_window_s"], lo=0.0)
    if 0 < t["grad_window_s"] * s["control_rate"] < 1:
        _fail("train.grad_window_s", f"{t['grad_window_s']} s is shorter than one control period",
              f"use 0 (no truncation) or at least {1 / s['control_rate']} s")
    t["friction_smooth"] = _number("train.friction_smooth", t["friction_smooth"], lo=0.0, hi=10.0)
    if not isinstance(t["parallel_windows"], bool):
        _fail("train.parallel_windows", f"expected true or false, got {t['parallel_windows']!r}", "write true or false")
    t["window_sample"] = _number("train.window_sample", t["window_sample"], lo=0, integer=True)
    if t["window_sample"] and not (t["parallel_windows"] and t["grad_window_s"] > 0):
        _fail("train.window_sample", f"{t['window_sample']} picks windows of the parallel gradient windows, which are off",
              "set train.grad_window_s > 0 and train.parallel_windows = true, or window_sample = 0 (every window)")
    if not isinstance(t["switching_chattering"], bool):
        _fail("train.switching_chattering", f"expected true or false, got {t['switching_chattering']!r}", "write true or false")
    if not isinstance(t["per_joint"], bool):
        _fail("train.per_joint", f"expected true or false, got {t['per_joint']!r}", "write true or false")
    if not (isinstance(t["tune"], list) and t["tune"] and all(k in GAIN_KEYS for k in t["tune"])):
        _fail("train.tune", f"{t['tune']!r} is not a non-empty list of gain names", f"use names from {list(GAIN_KEYS)}")
    return out


def scenario_robot(s: dict):
    """The robot a ``[scenario]`` table names (``robot``: a shipped name or a robot file's path),
    loaded and validated; a bad one raises ConfigError naming ``scenario.robot`` and the field."""
    from marse_jax import robots

    if not isinstance(s.get("robot"), str):
        _fail("scenario.robot", f"expected a robot name or file, got {s.get('robot')!r}", f"give one of {robots.shipped_names()} or a path")
    try:
        return robots.load(s["robot"])
    except robots.RobotError as exc:
        raise ConfigError(f"config key 'scenario.robot': {exc}") from None


def validate_gains_table(table: dict, where: str = "gains", n_joints: int | None = None) -> dict:
    """Check a [gains] table: every gain present, one number or one per joint (``n_joints`` of
    them where given; else any length, the same for every gain), finite, >= 0, mu in (0, 2)."""
    if not isinstance(table, dict):
        _fail(where, f"expected a table, got {table!r}", "write a [gains] table")
    bad = set(table) - set(GAIN_FIELDS)
    if bad:
        _fail(f"{where}.{sorted(bad)[0]}", "unknown gain", f"valid gains are {list(GAIN_FIELDS)}")
    out = {}
    for k in GAIN_FIELDS:
        if k not in table:
            if GAIN_SPECS[k].default is not None:
                continue
            _fail(f"{where}.{k}", "missing", f"give {k} (one number, or a list of one per joint)")
        v = table[k]
        vals = v if isinstance(v, list) else [v]
        if n_joints is None and len(vals) > 1:
            n_joints = len(vals)
        if len(vals) not in (1, n_joints):
            _fail(f"{where}.{k}", f"has {len(vals)} values", f"give one number or a list of {n_joints} (one per joint)")
        nums = [_number(f"{where}.{k}", x) for x in vals]
        wrong = GAIN_SPECS[k].check(nums)
        if wrong:
            what, _, fix = wrong.partition(": ")
            _fail(f"{where}.{k}", f"{v} {what}", fix)
        out[k] = nums[0] if len(nums) == 1 else nums
    return out


def load_toml(path: str) -> dict:
    path = find_config(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {path!r} does not exist; give an existing path") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path!r} is not valid TOML: {exc}") from None


def apply_overrides(cfg: dict, settings) -> dict:
    """``cfg`` with ``SECTION.KEY=VALUE`` settings applied (VALUE in TOML syntax: ``0.1``, ``"rk4"``,
    ``[50.0, 110.0]``, ``true``; a deeper path, ``stress.rate_500hz.control_rate=250.0``, sets a key of
    a nested table); a copy, to be validated by the reader of ``cfg``."""
    out = {sec: dict(v) if isinstance(v, dict) else v for sec, v in cfg.items()}
    for item in settings:
        key, eq, value = item.partition("=")
        path = [p.strip() for p in key.split(".")]
        if not (eq and len(path) >= 2 and all(path)):
            raise ConfigError(f"setting {item!r}: expected SECTION.KEY=VALUE, for example train.learning_rate=0.1")
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"setting {item!r}: the value {value.strip()!r} is not a TOML value; "
                              f'quote strings ({key.strip()}="...")') from None
        node = out
        for p in path[:-1]:
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ConfigError(f"setting {item!r}: {p!r} is not a table of the config")
            node[p] = child = dict(child)  # (a copy: the caller's tables stay as they were)
            node = child
        node[path[-1]] = parsed
    return out


def load_gain_file(path: str, n_joints: int | None = None):
    """(controller name, validated gains table) of a gain file (``n_joints``: the arm's, when known)."""
    doc = load_toml(path)
    unknown = set(doc) - {"controller", "gains", "meta"}
    if unknown:
        _fail(sorted(unknown)[0], f"unknown key in gain file {path}", "a gain file has controller, [gains] and [meta]")
    name = doc.get("controller", "NCFPIDSMC")
    if name not in CONTROLLERS:
        _fail("controller", f"unknown controller {name!r} in {path}", f"use one of {list(CONTROLLERS)}")
    if "gains" not in doc:
        _fail("gains", f"missing in {path}", "add a [gains] table")
    return name, validate_gains_table(doc["gains"], n_joints=n_joints)


def toml_value(v):
    """A number, string, bool or list as TOML."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # an inline table (a scenario's own waypoints)
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def gain_file_text(controller: str, gains: dict, meta: dict | None = None, comment: str = "") -> str:
    lines = [f"# {c}" for c in comment.splitlines()] + [f"controller = {toml_value(controller)}", "", "[gains]"]
    for k in GAIN_FIELDS:
        if k in gains:
            v = gains[k]
            v = [float(x) for x in np.ravel(v)]
            lines.append(f"{k} = {toml_value(v[0] if len(set(v)) == 1 else v)}")
    if meta:
        lines += ["", "[meta]"] + [f"{k} = {toml_value(v)}" for k, v in meta.items()]
    return "\n".join(lines) + "\n"

