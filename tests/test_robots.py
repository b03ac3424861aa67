"""Robot files and n-joint arms against independent references: MuJoCo on each robot's exported MJCF,
Robotics Toolbox for Python (an independent implementation of standard and modified DH dynamics),
the two-link arm's closed forms, finite differences, and the ETS-MARSE's derivation in params.py."""
import math
import os
import subprocess
import sys
import tomllib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import marse_jax as mj
from fd import assert_grad_matches_fd
from marse_jax import config as C
from marse_jax import dynamics as D
from marse_jax import ffi_plant, plant, robots
from marse_jax import references as RF
from marse_jax.params import ETSMARSE_PERSON

SHIPPED = ("etsmarse", "planar2", "puma560", "panda")
TOL = 1e-10


def _states(n, k, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (k, n)), rng.uniform(-3, 3, (k, n)), rng.normal(0, 2, (k, n))


def _ours(P):
    """M, bias, ID and FD of the XLA model, vmapped over states (one compile each)."""
    return (jax.jit(jax.vmap(D.mass_matrix, (None, 0))), jax.jit(jax.vmap(D.bias_forces, (None, 0, 0))),
            jax.jit(jax.vmap(D.inverse_dynamics, (None, 0, 0, 0))), jax.jit(jax.vmap(D.forward_dynamics, (None, 0, 0, 0))))


def test_the_etsmarse_file_is_the_papers_arm():
    """robots/etsmarse.toml against etsmarse_params() (Tables 1-3 with params.py's assumptions),
    the person model and the hand-to-mouth motion, field by field and exactly."""
    r = robots.load("etsmarse")
    ref = mj.etsmarse_params()
    for k in ref._fields:
        np.testing.assert_array_equal(np.asarray(getattr(r.params, k)), np.asarray(getattr(ref, k)), err_msg=k)
    assert r.person == ETSMARSE_PERSON
    # Table 3 itself: masses and link lengths, and Winter's fractions on links 2, 4, 7
    np.testing.assert_array_equal(r.params.mass, [3.475, 3.737, 0.0, 2.066, 0.0, 0.779, 0.496])
    np.testing.assert_array_equal(r.params.d[[0, 2, 4]], [0.145, 0.25, 0.267])
    assert [(s.name, s.link + 1, s.mass_fraction, s.com_fraction) for s in r.person.segments] == [
        ("upper_arm", 2, 0.028, 0.436), ("forearm", 4, 0.016, 0.430), ("hand", 7, 0.006, 0.506)]
    times, points = r.motions["hand_to_mouth"]
    np.testing.assert_array_equal(times, RF.HAND_TO_MOUTH_TIMES)
    np.testing.assert_array_equal(points, np.radians(np.array(RF.HAND_TO_MOUTH_DEG)))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_robots_match_mujoco_on_their_mjcf(name):
    """M, C qd + G, inverse and forward dynamics of each shipped robot against MuJoCo's on the MJCF
    the robot exports, at 20 random states (angles over the whole circle, speeds to 3 rad/s)."""
    P = robots.load(name).arm()
    n = int(P.mass.shape[0])
    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(P, name=name))
    d = mujoco.MjData(m)
    qs, vs, accs = _states(n, 20)
    M_f, b_f, id_f, fd_f = _ours(P)
    M, b, tau = np.asarray(M_f(P, qs)), np.asarray(b_f(P, qs, vs)), np.asarray(id_f(P, qs, vs, accs))
    qdd = np.asarray(fd_f(P, qs, vs, tau))
    for k in range(len(qs)):
        d.qpos[:], d.qvel[:] = qs[k], vs[k]
        mujoco.mj_forward(m, d)
        M_ref = np.zeros((n, n))
        mujoco.mj_fullM(m, d, M_ref)
        np.testing.assert_allclose(M[k], M_ref, rtol=0, atol=TOL, err_msg="M(q)")
        np.testing.assert_allclose(b[k], d.qfrc_bias, rtol=0, atol=TOL, err_msg="C qd + G")
        d.qacc[:] = accs[k]
        mujoco.mj_inverse(m, d)
        np.testing.assert_allclose(tau[k], d.qfrc_inverse, rtol=0, atol=TOL * (1 + np.abs(tau[k]).max()), err_msg="inverse dynamics")
        d.qfrc_applied[:] = tau[k]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(qdd[k], d.qacc, rtol=0, atol=TOL * (1 + np.abs(d.qacc).max()), err_msg="forward dynamics")
        d.qfrc_applied[:] = 0


def _toolbox(name):
    """Robotics Toolbox's model of a shipped robot with the robot file's inertial values (the
    toolbox's own, except where the file's header says why not), no friction."""
    rtb = pytest.importorskip("roboticstoolbox")  # a test dependency ([test] extra)
    model = {"puma560": rtb.models.DH.Puma560, "panda": rtb.models.DH.Panda}[name]()
    doc = tomllib.load(open(robots.robot_path(name), "rb"))
    arm = np.broadcast_to(doc["joints"].get("armature", 0.0), (len(model.links),))
    for i, L in enumerate(model.links):
        L.m, L.r = doc["links"]["mass"][i], doc["links"]["com"][i]
        x, y, z, xy, xz, yz = doc["links"]["inertia"][i]
        L.I = np.array([[x, xy, xz], [xy, y, yz], [xz, yz, z]])
        L.B, L.Tc = 0.0, [0.0, 0.0]
        # the toolbox's rotor inertia is Jm on the motor side: Jm G^2 at the joint
        assert math.isclose(L.Jm * L.G**2, arm[i], rel_tol=1e-12, abs_tol=1e-15), f"link {i + 1}: armature is not Jm G^2"
    return model


@pytest.mark.parametrize("name", ["puma560", "panda"])
def test_puma_and_panda_match_robotics_toolbox(name):
    """M, C qd + G, G, inverse dynamics (rne) and forward dynamics (accel) against Robotics Toolbox's
    DH models (the Puma in standard DH: this checks the file's conversion to modified DH too)."""
    model = _toolbox(name)
    P = robots.load(name).arm()
    n = int(P.mass.shape[0])
    qs, vs, accs = _states(n, 10, seed=1)
    M_f, b_f, id_f, fd_f = _ours(P)
    M, b, tau = np.asarray(M_f(P, qs)), np.asarray(b_f(P, qs, vs)), np.asarray(id_f(P, qs, vs, accs))
    g = np.asarray(jax.vmap(D.gravity_torques, (None, 0))(P, qs))
    qdd = np.asarray(fd_f(P, qs, vs, tau))
    for k in range(len(qs)):
        np.testing.assert_allclose(M[k], model.inertia(qs[k]), rtol=0, atol=TOL, err_msg="M(q)")
        np.testing.assert_allclose(g[k], model.gravload(qs[k]), rtol=0, atol=TOL, err_msg="G(q)")
        np.testing.assert_allclose(b[k], model.coriolis(qs[k], vs[k]) @ vs[k] + model.gravload(qs[k]), rtol=0, atol=TOL, err_msg="C qd + G")
        np.testing.assert_allclose(tau[k], model.rne(qs[k], vs[k], accs[k]), rtol=0, atol=TOL, err_msg="inverse dynamics")
        np.testing.assert_allclose(qdd[k], model.accel(qs[k], vs[k], tau[k]), rtol=0, atol=1e-9, err_msg="forward dynamics")


def test_two_link_arm_matches_its_closed_form():
    """The planar arm's M, C qd and G against Spong, Hutchinson & Vidyasagar's closed form
    (section 7.4.1) with the file's lengths, masses and inertias; forward dynamics inverts it."""
    r = robots.load("planar2")
    P = r.arm()
    l1 = float(P.a[1])
    m1, m2 = (float(x) for x in P.mass)
    lc1, lc2 = float(P.com[0, 0]), float(P.com[1, 0])
    I1, I2 = float(P.inertia[0, 2, 2]), float(P.inertia[1, 2, 2])
    g = -float(P.gravity[1])
    qs, vs, accs = _states(2, 30, seed=2)
    M_f, b_f, id_f, fd_f = _ours(P)
    M, b = np.asarray(M_f(P, qs)), np.asarray(b_f(P, qs, vs))
    qdd = np.asarray(fd_f(P, qs, vs, np.asarray(id_f(P, qs, vs, accs))))
    for (q1, q2), (v1, v2), Mk, bk in zip(qs, vs, M, b):
        d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * math.cos(q2)) + I1 + I2
        d12 = m2 * (lc2**2 + l1 * lc2 * math.cos(q2)) + I2
        d22 = m2 * lc2**2 + I2
        h = -m2 * l1 * lc2 * math.sin(q2)
        c = [h * v2 * v2 + 2 * h * v1 * v2, -h * v1 * v1]
        grav = [(m1 * lc1 + m2 * l1) * g * math.cos(q1) + m2 * lc2 * g * math.cos(q1 + q2), m2 * lc2 * g * math.cos(q1 + q2)]
        np.testing.assert_allclose(Mk, [[d11, d12], [d12, d22]], rtol=0, atol=1e-13)
        np.testing.assert_allclose(bk, np.add(c, grav), rtol=0, atol=1e-12)
    np.testing.assert_allclose(qdd, accs, rtol=0, atol=1e-10)


def test_gradients_of_a_six_joint_arm_match_finite_differences():
    """Reverse mode of the Puma's forward and inverse dynamics (states, torque, masses, armature
    included) against central differences."""
    P = robots.load("puma560").arm()
    rng = np.random.default_rng(4)
    q, v, t = (jnp.asarray(rng.normal(size=6)) for _ in range(3))
    w = jnp.asarray(rng.normal(size=6))
    fd = jax.jit(lambda q_, v_, t_, m_: jnp.dot(w, D.forward_dynamics(P._replace(mass=m_), q_, v_, t_)))
    assert_grad_matches_fd(fd, (q, v, t, P.mass), (0, 1, 2, 3))
    inv = jax.jit(lambda q_, v_, a_: jnp.dot(w, D.inverse_dynamics(P, q_, v_, a_)))
    assert_grad_matches_fd(inv, (q, v, t), (0, 1, 2))


@pytest.mark.slow  # ~2 min on 2 cores, most of it compiling the closed loop's reverse pass
def test_closed_loop_gradient_of_a_six_joint_arm_matches_finite_differences():
    """d(tracking cost)/d(gains) through 0.1 s of CTPD on the Puma against central differences."""
    P = robots.load("puma560").arm()
    ref = RF.sine(amplitude=0.2, n_joints=6)
    ctrl = mj.get_controller("CTPD")
    cfg = mj.loop.LoopConfig(mode="sampled", h=2e-3, substeps=1, integrator="euler")
    plant_p = P._replace(backlash=jnp.zeros(6), torque_limit=jnp.full(6, jnp.inf))

    def cost(kp, kd):
        g = mj.make_gains(n_joints=6, kp=kp, ki=0.0, kd=kd, mu=1.0, alpha=0.0, lam=0.0, ks=0.0)
        tr = mj.rollout(plant_p, plant_p._replace(mass=plant_p.mass * 1.1), ctrl, g, ref, 0.1, cfg=cfg)
        return jnp.mean(tr.e**2)

    assert_grad_matches_fd(jax.jit(cost), (jnp.full(6, 40.0), jnp.full(6, 8.0)), (0, 1))


@pytest.mark.parametrize("name", ["planar2", "puma560"])
def test_the_compiled_plant_is_built_for_n_joints(name):
    """ffi_plant compiled for 2 and 6 joints (armature on the Puma) against the XLA step, batched,
    and its inverse dynamics."""
    ok, why = ffi_plant.available(2)
    if not ok:
        pytest.skip(why)
    P = robots.load(name).arm()
    P = P._replace(friction_viscous=P.friction_viscous + 0.1, friction_coulomb=P.friction_coulomb + 0.05)
    n = int(P.mass.shape[0])
    q, v, t = (jnp.asarray(x) for x in _states(n, 5, seed=3))
    run = lambda f: jax.jit(jax.vmap(lambda a, b_, c: f(P, a, b_, c, 1e-3, "rk4", 0.1 * c, 0.02)))(q, v, t)
    (qa, va), (qb, vb) = run(plant.step), run(ffi_plant.step)
    assert qb.shape == (5, n)
    np.testing.assert_allclose(qb, qa, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vb, va, rtol=0, atol=1e-9)
    ida = jax.vmap(lambda a, b_, c: D.inverse_dynamics(P, a, b_, c))(q, v, t)
    idb = jax.jit(jax.vmap(lambda a, b_, c: ffi_plant.inverse_dynamics(P, a, b_, c)))(q, v, t)
    np.testing.assert_allclose(idb, ida, rtol=0, atol=1e-10)


# ---- MJCF in -----------------------------------------------------------------------------------

# An arm not laid out as DH: a rotated and raised base, joint anchors away from their bodies'
# frames, axes not along z, a welded body (its mass belongs to link 2), two parallel axes, a
# joint-less body on the world, damping, frictionloss, armature, a limited joint and a motor.
FREE_FORM = """
<mujoco model="free_form">
  <compiler angle="radian"/>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="stand" pos="0 0 0.3"><inertial pos="0 0 0" mass="5" diaginertia="1 1 1"/></body>
    <body name="base" pos="0.1 -0.2 0.5" quat="0.9238795 0.3826834 0 0">
      <body name="l1" pos="0 0 0.1">
        <joint name="j1" type="hinge" axis="0 0 1" pos="0.02 0 0" damping="0.3" frictionloss="0.1" armature="0.05"/>
        <inertial pos="0.05 0.01 0.02" mass="2.0" fullinertia="0.02 0.03 0.025 0.001 0.002 -0.001"/>
        <body name="l2" pos="0.2 0 0.05" quat="0.7071068 0 0.7071068 0">
          <joint name="j2" type="hinge" axis="0 1 0" pos="0 0 -0.03" range="-2 2" limited="true"/>
          <inertial pos="0.1 0 0" mass="1.5" diaginertia="0.01 0.02 0.02"/>
          <body name="tool_mount" pos="0.25 0 0" quat="0.9659258 0 0 0.2588190">
            <inertial pos="0.02 0.01 0" mass="0.4" diaginertia="0.001 0.0012 0.0015"/>
          </body>
          <body name="l3" pos="0.3 0.05 0">
            <joint name="j3" type="hinge" axis="0 1 0"/>
            <inertial pos="0.08 0.01 -0.01" mass="0.8" fullinertia="0.004 0.006 0.005 0.0002 0 0.0001"/>
            <body name="l4" pos="0.15 0 0" quat="0.8660254 0.5 0 0">
              <joint name="j4" type="hinge" axis="1 0 0.2" armature="0.01"/>
              <inertial pos="0.03 0 0.02" mass="0.3" diaginertia="0.0005 0.0007 0.0006"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="j2" gear="2" ctrlrange="-10 10" ctrllimited="true"/></actuator>
</mujoco>
"""


def test_from_mjcf_has_the_dynamics_of_the_mjcf():
    """from_mjcf of an arm not written in DH form: M, C qd + G and forward dynamics of the robot it
    returns against MuJoCo's on the original XML; its friction, armature, limits and torque limit
    read from the elements."""
    r = robots.from_mjcf(FREE_FORM)
    P = r.arm()
    assert r.n_joints == 4
    np.testing.assert_allclose(P.friction_viscous, [0.3, 0, 0, 0])
    np.testing.assert_allclose(P.friction_coulomb, [0.1, 0, 0, 0])
    np.testing.assert_allclose(P.armature, [0.05, 0, 0, 0.01])
    assert float(P.q_min[1]) == -2 and float(P.q_max[1]) == 2 and np.isinf(P.q_max[0])
    np.testing.assert_allclose(P.torque_limit, [np.inf, 20.0, np.inf, np.inf])
    m = mujoco.MjModel.from_xml_string(FREE_FORM)
    d = mujoco.MjData(m)
    qs, vs, ts = _states(4, 20, seed=5)
    M_f, b_f, _, fd_f = _ours(P)
    M, b = np.asarray(M_f(P, qs)), np.asarray(b_f(P, qs, vs))
    qdd = np.asarray(fd_f(P, qs, vs, ts))
    for k in range(len(qs)):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = qs[k], vs[k], ts[k]
        mujoco.mj_forward(m, d)
        M_ref = np.zeros((4, 4))
        mujoco.mj_fullM(m, d, M_ref)
        np.testing.assert_allclose(M[k], M_ref, rtol=0, atol=TOL, err_msg="M(q)")
        np.testing.assert_allclose(b[k], d.qfrc_bias, rtol=0, atol=TOL, err_msg="C qd + G")
    # MuJoCo's qacc includes its passive damping, friction loss and joint limit; ours is the rigid body's
    m.dof_damping[:] = 0
    m.dof_frictionloss[:] = 0
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
    for k in range(len(qs)):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = qs[k], vs[k], ts[k]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(qdd[k], d.qacc, rtol=0, atol=1e-9 * (1 + np.abs(d.qacc).max()), err_msg="forward dynamics")


@pytest.mark.parametrize("name", ["etsmarse", "puma560", "panda"])
def test_from_mjcf_of_an_exported_robot_is_that_robot(name):
    """to_mjcf then from_mjcf: the same M and C qd + G (the DH frames rebuilt from the MJCF's axes)."""
    P = robots.load(name).arm()
    back = robots.from_mjcf(mj.to_mjcf(P, joint_damping=True, joint_limits=True)).arm()
    n = int(P.mass.shape[0])
    qs, vs, _ = _states(n, 10, seed=6)
    M_f, b_f, _, _ = _ours(P)
    np.testing.assert_allclose(M_f(back, qs), M_f(P, qs), rtol=0, atol=1e-10)
    np.testing.assert_allclose(b_f(back, qs, vs), b_f(P, qs, vs), rtol=0, atol=1e-10)
    np.testing.assert_allclose(back.friction_viscous, P.friction_viscous, rtol=1e-12)


def _xml(joints):
    body = '<body name="b{i}" pos="0 0 0.1"><joint name="j{i}" {j}/><inertial pos="0 0 0.05" mass="1" diaginertia="0.01 0.01 0.01"/>'
    inner = "".join(body.format(i=i, j=j) for i, j in enumerate(joints)) + "</body>" * len(joints)
    return f'<mujoco><worldbody>{inner}</worldbody></mujoco>'


@pytest.mark.parametrize("xml, named", [
    (_xml(['type="slide" axis="0 0 1"']), "'j0' is a slide joint"),
    (_xml(['type="hinge"', 'type="ball"']), "'j1' is a ball joint"),
    (_xml(['type="hinge" stiffness="3"']), "'j0' has stiffness"),
    ('<mujoco><worldbody><body name="b"><joint name="a" type="hinge"/><joint name="c" type="hinge" axis="1 0 0"/>'
     '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body></worldbody></mujoco>', "body 'b' has 2 joints"),
    ('<mujoco><worldbody><body name="b"><joint type="hinge"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
     '<body name="c"><joint type="hinge"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body>'
     '<body name="e"><joint type="hinge"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body></body></worldbody></mujoco>',
     "body 'e' branches off the chain"),
    ('<mujoco><worldbody><body name="b"><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body></worldbody></mujoco>', "no hinge joint"),
])
def test_from_mjcf_refuses_what_it_cannot_represent(xml, named):
    with pytest.raises(robots.RobotError, match=named.replace("(", r"\(")):
        robots.from_mjcf(xml)


# ---- bad robot files ---------------------------------------------------------------------------


def _doc(**change):
    doc = tomllib.load(open(robots.robot_path("planar2"), "rb"))
    for key, value in change.items():
        sec, _, k = key.partition("__")
        if k:
            doc[sec][k] = value
        else:
            doc[sec] = value
    return doc


@pytest.mark.parametrize("change, named", [
    ({"joints__a": [0.0, 0.5, 0.1]}, "joints.a.*shape \\(3,\\).*2 joints"),
    ({"links__mass": [2.0, -1.0]}, "links.mass\\[1\\]"),
    ({"links__inertia": [[0.0004, 0.0419, 0.0419, 0, 0, 0], [0.1, 0.01612, 0.01612, 0.2, 0, 0]]}, "links.inertia\\[1\\].*not positive definite"),
    ({"links__inertia": [[0.0004, 0.0419, 0.0419, 0, 0, 0], [0.00024, 0.01612, 0.04, 0, 0, 0]]}, "links.inertia\\[1\\].*triangle inequality"),
    ({"joints__q_min": [-3.0, 2.9]}, "joints.q_min\\[1\\].*not below q_max"),
    ({"joints__stiffness": [1.0, 1.0]}, "joints.stiffness.*unknown key"),
    ({"colour": "red"}, "'colour'.*unknown key"),
    ({"convention": "craig"}, "'convention'"),
    ({"joints__torque_limit": [0.0, 1.0]}, "joints.torque_limit\\[0\\]"),
    ({"links__com": [[0.25, 0.0, 0.0]]}, "links.com.*shape \\(1, 3\\)"),
])
def test_bad_robot_files_are_refused_naming_the_key(change, named):
    with pytest.raises(robots.RobotError, match=named):
        robots.from_dict(_doc(**change), "bad.toml")


def test_a_bad_robot_file_stops_the_command_before_any_work(tmp_path):
    """marse-tune with a config naming a broken robot file: exit 2, the key and the field named,
    nothing written."""
    doc = _doc(**{"links__mass": [2.0, -1.0]})
    lines = [f'{k} = {C.toml_value(v)}' for k, v in doc.items() if not isinstance(v, dict)]
    for sec in ("joints", "links"):
        lines += [f"[{sec}]"] + [f"{k} = {C.toml_value(v)}" for k, v in doc[sec].items()]
    (tmp_path / "arm.toml").write_text("\n".join(lines) + "\n")
    (tmp_path / "cfg.toml").write_text(f'[scenario]\nrobot = "{tmp_path / "arm.toml"}"\nreference = "sine"\n[loss]\ntracking_scale = 0.01\n')
    out = tmp_path / "out" / "gains.toml"
    r = subprocess.run([sys.executable, "-m", "marse_jax.cli.tune", "--config", str(tmp_path / "cfg.toml"), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "scenario.robot" in r.stderr and "links.mass[1]" in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_config_checks_lengths_against_the_robot():
    """A 7-value tracking scale (the ETS-MARSE default) or a motion the robot lacks, on the Puma."""
    with pytest.raises(C.ConfigError, match="loss.tracking_scale.*7 values.*6 joints"):
        C.validate_tuning({"scenario": {"robot": "puma560", "reference": "reach"}})
    with pytest.raises(C.ConfigError, match="scenario.reference.*'hand_to_mouth'.*\\['reach'\\]"):
        C.validate_tuning({"scenario": {"robot": "puma560"}, "loss": {"tracking_scale": 0.01}})
    with pytest.raises(C.ConfigError, match="gains.kp.*7 values.*list of 6"):
        C.validate_gains_table({"kp": [1.0] * 7}, n_joints=6)


# ---- the pipeline on the Puma ------------------------------------------------------------------


def _env():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1"
    return dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = {"scenario.duration": "0.5", "train.steps": "3", "train.seeds": "2", "train.eval_seeds": "2", "train.validation_draws": "2",
        "train.validate_every": "2"}


def _tiny_puma_config(tmp_path):
    """configs/puma560.toml with a tiny budget (its own keys otherwise)."""
    doc = tomllib.load(open(os.path.join(ROOT, "configs", "puma560.toml"), "rb"))
    doc["train"]["init"] = os.path.join(ROOT, "configs", "tune_init_puma560.toml")
    for key, v in TINY.items():
        sec, _, k = key.partition(".")
        doc[sec][k] = tomllib.loads(f"v = {v}")["v"]
    text = "\n".join(f"[{sec}]\n" + "\n".join(f"{k} = {C.toml_value(v)}" for k, v in table.items()) for sec, table in doc.items())
    path = tmp_path / "puma.toml"
    path.write_text(text + "\n")
    return path, doc


def test_the_pipeline_runs_on_the_puma(tmp_path):
    """marse-tune on configs/puma560.toml (a tiny budget), then marse-mc --config on its gains: the
    gain file has 6 values per gain, and each Monte-Carlo draw's scores are, from first principles,
    those of that draw: the Puma built from its file by hand (tomllib, the standard-DH conversion
    written out here), the draw's friction scale, the file's reach motion, the loop rolled out here,
    the cost's definition in NumPy."""
    from marse_jax.cli import mc

    cfg_path, doc = _tiny_puma_config(tmp_path)
    out = tmp_path / "tuned.toml"
    r = subprocess.run([sys.executable, "-m", "marse_jax.cli.tune", "--config", str(cfg_path), "--out", str(out)],
                       capture_output=True, text=True, timeout=600, env=_env(), cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    name, table = C.load_gain_file(str(out))
    assert name == "NCFPIDSMC"
    assert all(np.shape(table[k]) in ((), (6,)) for k in table) and any(np.shape(v) == (6,) for v in table.values()), table
    report = open(str(out).replace(".toml", ".report.md")).read()
    assert "| joint | 1 | 2 | 3 | 4 | 5 | 6 |" in report

    mc_out = tmp_path / "mc"
    mc.main(["--config", str(cfg_path), "--gains", str(out), "--seeds", "3", "--out", str(mc_out), "--no-plots", "--quiet"])
    d = np.load(mc_out / "draws.npz")
    assert d["rmse"].shape == (3, 6) and not d["diverged"].any()

    # the Puma by hand: standard DH -> modified (frame i's data through TransX(a_i) RotX(alpha_i))
    pf = tomllib.load(open(robots.robot_path("puma560"), "rb"))
    J, Lk = pf["joints"], pf["links"]
    al, a = np.array(J["alpha"]), np.array(J["a"])
    com, inertia = [], []
    for i in range(6):
        Rx = np.array([[1, 0, 0], [0, math.cos(al[i]), -math.sin(al[i])], [0, math.sin(al[i]), math.cos(al[i])]])
        x, y, z, xy, xz, yz = Lk["inertia"][i]
        com.append(np.array([a[i], 0, 0]) + Rx @ np.array(Lk["com"][i]))
        inertia.append(Rx @ np.array([[x, xy, xz], [xy, y, yz], [xz, yz, z]]) @ Rx.T)
    six = lambda v: np.broadcast_to(np.asarray(v, float), (6,))
    robot = mj.ArmParams(alpha=jnp.asarray(np.r_[0.0, al[:-1]]), a=jnp.asarray(np.r_[0.0, a[:-1]]), d=jnp.asarray(J["d"]),
                         theta_offset=jnp.asarray(J["theta_offset"]), mass=jnp.asarray(Lk["mass"]), com=jnp.asarray(np.array(com)),
                         inertia=jnp.asarray(np.array(inertia)), gravity=jnp.asarray(pf["gravity"]),
                         friction_viscous=jnp.asarray(J["friction_viscous"]), friction_coulomb=jnp.asarray(J["friction_coulomb"]),
                         backlash=jnp.asarray(six(J["backlash"])), torque_limit=jnp.asarray(six(J["torque_limit"])),
                         q_min=jnp.asarray(J["q_min"]), q_max=jnp.asarray(J["q_max"]), armature=jnp.asarray(J["armature"]))
    motion = pf["motions"]["reach"]
    ref = RF.waypoints(motion["times"], np.radians(motion["points_deg"]))
    s = doc["scenario"]
    loop = mj.LoopConfig(mode="sampled", h=1e-3, substeps=1, disturbance_sigma=s["disturbance_sigma"], integrator="euler", unroll=4)
    g = mj.make_gains(n_joints=6, **table)
    T = s["duration"]

    def one(f, key):
        plant_ = mj.scale_params(robot, 1.0, f)
        return mj.rollout(plant_, robot, mj.get_controller("NCFPIDSMC"), g, ref, T, key, cfg=loop,
                          options=mj.ControlOptions(memory_s=0.25, gl_block=64), q0=ref(jnp.asarray(0.0))[0], backend="native")

    tr = jax.jit(jax.vmap(one))(jnp.asarray(d["draw_friction_scale"]), jnp.asarray(d["draw_key"]))
    np.testing.assert_allclose(d["rmse"], jax.vmap(mj.compute_metrics)(tr)["rmse"], rtol=1e-7)
    e, u, q = (np.asarray(x) for x in (tr.e, tr.u, tr.q))
    w = doc["loss"]
    tracking = w.get("tracking_weight", 1.0) * np.mean(np.mean(e**2, axis=1) / w["tracking_scale"] ** 2, axis=1)
    chatter = w["chattering_weight"] * np.abs(np.diff(u, axis=1)).sum(axis=(1, 2)) / T
    over = np.maximum(q - np.asarray(J["q_max"]), 0) ** 2 + np.maximum(np.asarray(J["q_min"]) - q, 0) ** 2
    np.testing.assert_allclose(d["cost"], tracking + chatter + w["workspace_weight"] * over.sum(axis=2).mean(axis=1), rtol=1e-7)


def test_a_scenario_may_give_its_own_waypoints():
    """scenario.reference as a table of waypoints: the scenario's reference is those minimum-jerk
    segments (checked against the closed form at mid-segment); a waypoint outside a joint's range is
    refused naming the config key."""
    from marse_jax import scenario as S

    table = {"times": [0.0, 2.0], "points_deg": [[0.0, 10.0], [30.0, 50.0]]}
    sc = S.make_scenario(C.validate_tuning({"scenario": {"robot": "planar2", "reference": table}, "loss": {"tracking_scale": 0.01}}))
    r, rd, _ = sc.reference(1.0)  # s = 1/2: the min-jerk profile is 1/2, its rate 15/8 / T
    np.testing.assert_allclose(r, np.radians([15.0, 30.0]), rtol=1e-12)
    np.testing.assert_allclose(rd, np.radians([30.0, 40.0]) * 15 / 8 / 2.0, rtol=1e-12)
    bad = {"times": [0.0, 2.0], "points_deg": [[0.0, 10.0], [30.0, 170.0]]}
    with pytest.raises(C.ConfigError, match=r"scenario.reference.points_deg\[1\]\[1\].*joint 2"):
        C.validate_tuning({"scenario": {"robot": "planar2", "reference": bad}, "loss": {"tracking_scale": 0.01}})


@pytest.mark.parametrize("name", ["planar2", "puma560"])
def test_mjx_steps_the_exported_arm_as_the_native_plant_does(name):
    """MJX on the exported MJCF (armature included) against the native plant: M, C qd + G of
    mjx.forward, and one Euler step (MuJoCo's Euler is semi-implicit, as the native one)."""
    from marse_jax import mjx_plant

    robot = robots.load(name)
    n = robot.n_joints
    P = mj.ideal(robot.arm())._replace(friction_viscous=jnp.zeros(n), friction_coulomb=jnp.zeros(n))
    model = mjx_plant.mjx_model(P, timestep=1e-3, integrator="euler")
    q, v, t = (jnp.asarray(x[0]) for x in _states(n, 1, seed=7))
    M, b = jax.jit(mjx_plant.terms)(model, q, v)
    np.testing.assert_allclose(M, D.mass_matrix(P, q), rtol=0, atol=1e-10)
    np.testing.assert_allclose(b, D.bias_forces(P, q, v), rtol=0, atol=1e-10)
    q1, v1 = jax.jit(mjx_plant.step)(model, q, v, t)
    q2, v2 = plant.step(P, q, v, t, 1e-3, method="euler")
    np.testing.assert_allclose(v1, v2, rtol=0, atol=1e-10)
    np.testing.assert_allclose(q1, q2, rtol=0, atol=1e-12)


def _pallas_case(name):
    P = robots.load(name).arm()
    n = int(P.mass.shape[0])
    P = P._replace(armature=jnp.zeros(n))  # (the kernels take no armature: refused, below)
    q, v, t = (jnp.asarray(x) for x in _states(n, 3, seed=8))
    return P, q, v, t


@pytest.mark.parametrize("name", ["planar2", pytest.param("puma560", marks=pytest.mark.slow)])
def test_the_pallas_kernels_take_n_joints(name):
    """The Pallas step and inverse dynamics (Pallas' interpreter off a GPU) laid out for 2 and 6
    joints against the XLA model; with traced masses, the adjoint kernel's gradient against XLA's."""
    from marse_jax import pallas_plant

    P, q, v, t = _pallas_case(name)
    run = lambda f: jax.jit(jax.vmap(lambda a_, b_, c_: f(P, a_, b_, c_, 1e-3, "rk4", 0.1 * c_, 0.02)))(q, v, t)
    (qa, va), (qb, vb) = run(plant.step), run(pallas_plant.step)
    np.testing.assert_allclose(qb, qa, rtol=0, atol=1e-13)
    np.testing.assert_allclose(vb, va, rtol=0, atol=1e-10)
    ida = jax.vmap(lambda a_, b_, c_: D.inverse_dynamics(P, a_, b_, c_))(q, v, t)
    idb = jax.jit(jax.vmap(lambda a_, b_, c_: pallas_plant.inverse_dynamics(P, a_, b_, c_)))(q, v, t)
    np.testing.assert_allclose(idb, ida, rtol=0, atol=1e-11)
    loss = lambda f: jax.jit(jax.grad(lambda m: jnp.sum(f(P._replace(mass=m), q[0], v[0], t[0], 1e-3, "euler")[1])))(P.mass)
    np.testing.assert_allclose(loss(pallas_plant.step), loss(plant.step), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="no rotor armature"):
        pallas_plant.step(P._replace(armature=jnp.full(P.mass.shape, 0.1)), q[0], v[0], t[0], 1e-3)


@pytest.mark.slow  # ~2 min on 2 cores
def test_a_small_study_runs_on_the_puma(tmp_path):
    """marse-study --config configs/study_puma560.toml at a tiny budget: it writes its summary with
    six-joint rows for every law and set, and its report names the Puma and says it carries no person."""
    import json

    out = tmp_path / "study"
    r = subprocess.run([sys.executable, "-m", "marse_jax.cli.study", "--config", os.path.join(ROOT, "configs", "study_puma560.toml"),
                        "--out", str(out), "--quiet", "--set", "train.steps=2", "train.seeds=2", "scenario.duration=0.3",
                        "study.validation_draws=2", "study.test_draws=3", "study.stress_draws=2", "study.tuning_seeds=[0]"],
                       capture_output=True, text=True, timeout=900, env=_env(), cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert set(s["controllers"]) == {"CTPD", "SMC", "NCFPIDSMC"}
    assert all(len(c["rmse_per_joint"]) == 6 for c in s["controllers"].values())
    text = (out / "README.md").read_text()
    assert "on the Puma 560" in text and "carries no person" in text
    assert C.load_gain_file(str(out / "gains" / "NCFPIDSMC.toml"), 6)[0] == "NCFPIDSMC"
