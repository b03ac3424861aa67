"""The closed loop's logged s and u held to their definitions, evaluated offline from the logged error.

For FPID, NFSMC and NCFPIDSMC, in both loop modes, with per-step and blocked GL sums and with the
Caputo form, a rollout logs (t, q, qd, e, s, u). The oracle below recomputes, at every logged step,

    s = de/dt + alpha D^mu_s e + lambda int_0^t e^2 sign(e) dt                         (eq 6)
    u = K_p e + K_i D^-mu e + K_d D^mu e                                                 (eq 23, FPID)
      + M (theta_dd_d + alpha mu_s D^{mu_s+1} e + lambda e^2 sign(e)) + C qd + G + F + K_s sign(s)
                                                                        (eqs 10, 22, 24: NFSMC part)

from the logged e alone (plus the initial state), with its own Grünwald–Letnikov sums in plain NumPy
(eq 35: w_0 = 1, w_r = w_{r-1} (1 - (nu+1)/r), memory L samples, zero history before t = 0), the
model terms M, C qd + G from C MuJoCo, and the instants each mode documents (marse_jax/loop.py):

* sampled: everything at the sample t_k, the integral by the rectangle rule over e_0 .. e_{k-1};
* continuous: s logged at t_j (its GL sum over e_j, e_{j-1}, ...); the torque of the step
  t_{j-1} -> t_j has its affine part (the K_p term and every GL sum, the reference) at t_j and the
  explicit part (M, C, G, F, lambda e^2 sign(e), sign(s)) at t_{j-1}.

Nothing here comes from the library's GL code or dynamics: only the rollout under test.
"""
import jax
import mujoco
import numpy as np
import pytest

import marse_jax as mj
from marse_jax import controllers as C
from marse_jax import loop as R
from marse_jax import references as RF

H = 1e-3
DURATION = 0.2  # 200 steps: five times the GL memory below, so the short-memory cut-off is exercised
MEMORY_S = 0.04  # L = 40 samples
AMP, OMEGA, OFFSET = 0.4, 3.0, 0.2  # theta_d = OFFSET + AMP sin(OMEGA t)
Q0 = np.array([0.1, 0.3, -0.2, 0.4, 0.1, -0.1, 0.2])
QD0 = np.array([0.5, -0.3, 0.2, 0.1, -0.4, 0.3, 0.2])
GAINS = dict(kp=np.linspace(30, 60, 7), ki=np.linspace(2, 8, 7), kd=np.linspace(1, 3, 7), mu=np.linspace(0.5, 0.7, 7),
             alpha=np.linspace(3, 6, 7), lam=np.linspace(2, 4, 7), ks=np.linspace(1, 3, 7), mu_s=np.linspace(0.6, 0.8, 7))


def _ref(t):
    return OFFSET + AMP * np.sin(OMEGA * t), AMP * OMEGA * np.cos(OMEGA * t), -AMP * OMEGA**2 * np.sin(OMEGA * t)


def gl(x, nu, h, L):
    """D^nu of the columns of x (time first), eq 35 with memory L, by the direct sum."""
    n = len(x)
    w = np.ones(L)
    for r in range(1, L):
        w[r] = w[r - 1] * (1.0 - (nu + 1.0) / r)
    out = np.zeros(n)
    for k in range(n):
        m = min(k, L - 1)
        out[k] = h ** (-nu) * np.dot(w[: m + 1], x[k - np.arange(m + 1)])
    return out


def _model(p):
    m = mujoco.MjModel.from_xml_string(mj.to_mjcf(p))
    d = mujoco.MjData(m)

    def terms(q, qd):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        return M, d.qfrc_bias.copy()

    return terms


def oracle(name, mode, fractional, t, q, qd, e, p, L):
    """(s, u) at the logged steps from the definitions; for the continuous mode the log starts at
    t_1 and the initial state supplies e_0, q_0, qd_0."""
    g = GAINS
    f = lambda x: x**2 * np.sign(x)
    if mode == "continuous":
        t_all = np.concatenate([[0.0], t])
        q_all, qd_all = np.vstack([Q0, q]), np.vstack([QD0, qd])
        e_all = np.vstack([_ref(0.0)[0] - Q0, e])
    else:
        t_all, q_all, qd_all, e_all = t, q, qd, e
    r, rd, rdd = (np.repeat(x[:, None], 7, 1) for x in _ref(t_all))
    ed_all = rd - qd_all
    n = len(t_all)
    e0, ed0 = e_all[0], ed_all[0]

    def D(nu, j, caputo):
        x = e_all[:, j] - ((e0[j] + ed0[j] * t_all) if caputo else 0.0)
        return gl(x, nu, H, L)

    cap = fractional == "caputo"
    s = np.zeros((n, 7))
    u_aff = np.zeros((n, 7))  # the FPID part and the GL part of the model acceleration, at each instant
    acc_gl = np.zeros((n, 7))
    for j in range(7):
        integral = H * np.concatenate([[0.0], np.cumsum(f(e_all[:-1, j]))])
        s[:, j] = ed_all[:, j] + g["alpha"][j] * D(g["mu_s"][j], j, cap) + g["lam"][j] * integral
        u_aff[:, j] = g["kp"][j] * e_all[:, j] + g["ki"][j] * D(-g["mu"][j], j, False) + g["kd"][j] * D(g["mu"][j], j, cap)
        acc_gl[:, j] = rdd[:, j] + g["alpha"][j] * g["mu_s"][j] * D(g["mu_s"][j] + 1.0, j, cap)
    terms = _model(p)
    fpid, nfsmc = name in ("FPID", "NCFPIDSMC"), name in ("NFSMC", "NCFPIDSMC")
    u = np.zeros((n, 7))
    for k in range(n):
        # the instant of the explicit terms: this sample (sampled), the step's start (continuous)
        x = k if mode == "sampled" else k - 1
        if x < 0:
            continue
        u[k] = u_aff[k] if fpid else 0.0
        if nfsmc:
            M, b = terms(q_all[x], qd_all[x])
            F = np.asarray(p.friction_viscous) * qd_all[x] + np.asarray(p.friction_coulomb) * np.sign(qd_all[x])
            u[k] += M @ (acc_gl[k] + g["lam"] * f(e_all[x])) + b + F + g["ks"] * np.sign(s[x])
    if mode == "continuous":
        return s[1:], u[1:], s[:-1]
    return s, u, s


CASES = [(name, mode, block, frac) for name in ("FPID", "NFSMC", "NCFPIDSMC") for mode in ("sampled", "continuous")
         for block, frac in ((0, "gl"), (8, "gl"), (0, "caputo"))]
CASES += [("NCFPIDSMC", mode, 1, "gl") for mode in ("sampled", "continuous")]  # blocks of one sample: a flush every step


@pytest.mark.parametrize("name,mode,block,fractional", CASES)
def test_logged_surface_and_torque_equal_their_definitions(name, mode, block, fractional):
    # friction (the model's F term), no saturation or backlash: u is the law's value, the encoder reads q
    p = mj.etsmarse_params(torque_limit=np.full(7, np.inf), backlash=np.zeros(7))
    opts = C.ControlOptions(memory_s=MEMORY_S, gl_block=block, fractional=fractional, share_mu=False)
    # from e(0) != 0 the GL impulse (D^{mu_s+1} of a zero history) swings the joints past the default bounds
    # of physical motion (100 rad/s, pi rad of error) in the first samples: raised here, the definitions are
    # what is tested
    cfg = R.LoopConfig(mode=mode, h=H, substeps=2, disturbance_sigma=0.5, qd_bound=1e3, e_bound=20.0)
    gains = C.make_gains(**GAINS)
    ref = RF.sine(AMP, OMEGA, OFFSET)
    run = jax.jit(lambda pl, g, key: R.rollout(pl, pl, C.get_controller(name), g, ref, DURATION, key, cfg=cfg, options=opts,
                                               q0=Q0, qd0=QD0))
    tr = jax.tree.map(np.asarray, run(p, gains, jax.random.PRNGKey(3)))
    assert not tr.diverged
    L = C.memory_samples(H, opts)
    assert L == 40 and len(tr.t) == 200
    s, u, s_switch = oracle(name, mode, fractional, tr.t, tr.q, tr.qd, tr.e, p, L)
    _close(tr.s, s, np.ones(len(s), bool), f"s against eq 6 ({name}, {mode}, block {block}, {fractional})")
    # Where s(t) is within rounding of 0 its sign is not defined by the log; such steps are left out of u.
    ok = np.all(np.abs(s_switch) > 1e-9 * np.maximum(np.abs(s).max(0), 1.0), axis=1) if name != "FPID" else np.ones(len(u), bool)
    assert ok.mean() > 0.98
    _close(tr.u, u, ok, f"u against eqs 22-24 ({name}, {mode}, block {block}, {fractional})")


def _close(got, want, rows, what):
    """|got - want| <= 1e-9 max(|want| over time, 1) per joint, at the rows picked."""
    err = np.abs(got - want)[rows] / (1e-9 * np.maximum(np.abs(want).max(0), 1.0))
    if err.max() > 1.0:
        k, j = np.unravel_index(np.argmax(err), err.shape)
        k = np.flatnonzero(rows)[k]
        raise AssertionError(f"{what}: step {k} joint {j + 1}: logged {got[k, j]!r}, definition {want[k, j]!r} "
                             f"({int(np.sum(err > 1))} of {err.size} entries beyond 1e-9 of the joint's largest value)")
