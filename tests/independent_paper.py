"""An independent implementation of the paper's continuous-time closed loop, written without reading
marse_jax (plain NumPy + C MuJoCo on the arm's MJCF), kept as the second computation behind the
reproduction's verdict (results/paper/README.md); tests/test_reproduce.py compares the two.

Plain NumPy + MuJoCo. Scheme (linearly-implicit Euler):
  state (q_k, v_k), e_k = sin(t_k) - q_k, history of e kept for GL sums (zero before t=0).
  u = U0_k + B_k e_{k+1}, where B_k e_{k+1} collects every term affine in the newest error at t_{k+1}
  (w_0 of D^{mu+1} [times alpha*mu*M_k], w_0 of D^mu [Kd], w_0 of D^{-mu} [Ki], and Kp);
  U0_k = the remaining GL lags (r>=1, at t_{k+1}) + nonlinear parts at t_k
  (M_k, bias_k = C qd + G, F(v_k), lambda e_k^2 sign e_k, Ks sign(s_k), thdd_d(t_k)).
  M_k (v_{k+1}-v_k)/h = u - bias_k - F(v_k),  e_{k+1} = thd_{k+1} - q_k - h v_{k+1},  q_{k+1} = q_k + h v_{k+1}
  -> [M_k/h + h B_k] v_{k+1} = M_k v_k/h + U0_k - bias_k - F(v_k) + B_k (thd_{k+1} - q_k)   (one 7x7 solve)
  s_k = (cos t_k - v_k) + alpha * D^mu e(t_k) [own GL sum, lags 0.. aligned with e_k] + lambda * I_k,
  I_k = trapezoid integral of e^2 sign(e) up to t_k.
"""
import json, math, sys, time
import numpy as np
import mujoco

KP, KI, KD, MU, ALPHA, LAM, KS = 150.0, 30.0, 80.0, 1.5, 30.0, 15.0, 25.0
FV, FC = 0.05, 0.1
T_END = 10.0
NJ = 7


def gl_weights(nu, n):
    w = np.empty(n)
    w[0] = 1.0
    for r in range(1, n):
        w[r] = w[r - 1] * (1.0 - (nu + 1.0) / r)
    return w


def gl_selfcheck():
    """D^nu t = t^(1-nu)/Gamma(2-nu) on x(t)=t sampled with zero history; GL is O(h) accurate."""
    out = {}
    for nu in (MU, -MU, MU + 1, 0.5, 1.0, -1.0):
        row = {}
        for h in (1e-2, 1e-3, 1e-4):
            t = 0.5
            k = int(round(t / h))
            x = h * np.arange(k + 1)  # x(t_j) = t_j
            w = gl_weights(nu, k + 1)
            gl = h ** (-nu) * np.dot(w, x[::-1])
            exact = t ** (1 - nu) / math.gamma(2 - nu)
            row[f"h={h:g}"] = dict(gl=gl, exact=exact, relerr=abs(gl - exact) / abs(exact))
        out[f"nu={nu:g}"] = row
    return out


def friction(v):
    return FV * v + FC * np.sign(v)


def simulate(ctrl, h, xml, T_END=T_END):
    """One run of ``ctrl`` at step ``h`` on the MJCF text ``xml``: (summary, q history, e history)."""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    N = int(round(T_END / h))
    L = int(round(1.0 / h))  # short memory 1 s -> lags 0..L-1
    use_smc = ctrl in ("NFSMC", "NCFPIDSMC")
    use_pid = ctrl in ("FPID", "NCFPIDSMC")
    # weights: rows = [D^mu, D^-mu, D^{mu+1}] each scaled by h^-nu
    W = np.stack([gl_weights(MU, L) * h ** (-MU),
                  gl_weights(-MU, L) * h ** (MU),
                  gl_weights(MU + 1, L) * h ** (-(MU + 1))])
    c_M = ALPHA * MU * W[2, 0] if use_smc else 0.0          # coefficient of M_k e_{k+1}
    c_I = (KP + KI * W[1, 0] + KD * W[0, 0]) if use_pid else 0.0  # coefficient of I e_{k+1}
    E = np.zeros((N + 1, NJ))
    Q = np.zeros((N + 1, NJ))
    q = np.zeros(NJ)
    v = np.zeros(NJ)
    E[0] = 0.0 - q
    Iint = np.zeros(NJ)
    M = np.zeros((NJ, NJ))
    blow = None
    umax = np.zeros(NJ)
    smax = 0.0
    nsteps = N
    for k in range(N):
        tk = k * h
        t1 = tk + h
        ek = E[k]
        d.qpos[:] = q
        d.qvel[:] = v
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M)
        bias = d.qfrc_bias.copy()
        Fk = friction(v)
        # GL sums at t_{k+1}, lags r>=1 (known samples e_k, e_{k-1}, ..., zero history)
        nold = min(k + 1, L - 1)            # number of lags r = 1..nold
        if nold > 0:
            win = E[k + 1 - nold:k + 1][::-1]   # win[r-1] = e_{k+1-r}
            old = W[:, 1:nold + 1] @ win        # (3, 7)
        else:
            old = np.zeros((3, NJ))
        U0 = np.zeros(NJ)
        if use_smc:
            # s at t_k with its own GL sum (lags 0..min(k,L-1))
            n0 = min(k, L - 1) + 1
            Dmu_k = W[0, :n0] @ E[k + 1 - n0:k + 1][::-1]
            s = (math.cos(tk) - v) + ALPHA * Dmu_k + LAM * Iint
            smax = max(smax, float(np.max(np.abs(s))))
            inner = -math.sin(tk) + ALPHA * MU * old[2] + LAM * ek ** 2 * np.sign(ek)
            U0 += M @ inner + bias + Fk + KS * np.sign(s)
        if use_pid:
            U0 += KI * old[1] + KD * old[0]
        B = c_M * M + c_I * np.eye(NJ)
        thd1 = math.sin(t1)
        A = M / h + h * B
        rhs = M @ v / h + U0 - bias - Fk + B @ (thd1 - q)
        v = np.linalg.solve(A, rhs)
        q = q + h * v
        e1 = thd1 - q
        u = U0 + B @ e1
        umax = np.maximum(umax, np.abs(u))
        Iint += 0.5 * h * (ek ** 2 * np.sign(ek) + e1 ** 2 * np.sign(e1))
        E[k + 1] = e1
        Q[k + 1] = q
        if not np.all(np.isfinite(q)) or np.any(np.abs(q) > 100):
            bad = np.where(~np.isfinite(q) | (np.abs(q) > 100))[0]
            blow = dict(t=t1, joints=[int(j) + 1 for j in bad])
            nsteps = k + 1
            break
    t = h * np.arange(N + 1)
    res = dict(ctrl=ctrl, h=h, bounded=blow is None, blowup=blow,
               max_abs_q=float(np.max(np.abs(Q[:nsteps + 1]))),
               max_abs_u=umax.tolist())
    if use_smc:
        res["max_abs_s"] = smax
    if blow is None:
        res["rmse"] = np.sqrt(np.mean(E ** 2, axis=0)).tolist()
        last = t >= 9.0 - 1e-12
        res["maxabs_last1s"] = np.max(np.abs(E[last]), axis=0).tolist()
        res["e_at_t"] = {f"{tt:g}": E[int(round(tt / h))].tolist() for tt in (0.1, 1, 2, 5, 10)}
    return res, Q[:nsteps + 1], E[:nsteps + 1]

