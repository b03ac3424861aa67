// One plant step of the ETS-MARSE arm (eq 2/3 with viscous + Coulomb friction), compiled: the
// same model as marse_jax.dynamics / marse_jax.plant.step, as an XLA FFI handler for the CPU.
//
// Why it exists: XLA:CPU compiles our scalar Newton-Euler / mass-matrix / Cholesky graph into ~50
// fusions per forward-dynamics evaluation and duplicates shared subexpressions into each (issue 2
// note: 18 554 fused instructions from ~6 230 traced ops), so the XLA-compiled RK4 step costs
// ~13 us on one core against MuJoCo C's ~8 us. Here the same arithmetic is straight-line C++.
//
// Model (must stay identical to the Python; tests/test_ffi_plant.py compares both, and MuJoCo):
//   links     modified DH, Table 2: R_{i-1,i} = RotX(alpha_{i-1}) RotZ(q_i + theta_offset_i),
//             p_{i-1,i} = (a_{i-1}, -sin(alpha) d_i, cos(alpha) d_i)
//   bias      C(q, qd) qd + G(q) by Craig's Newton-Euler (eqs 6.45-6.53), as dynamics._newton_euler
//   M(q)      composite-rigid-body algorithm (Featherstone ch. 6) on the same frames
//   qdd       M^-1 (tau - F(qd) - E - bias), eq (3), Cholesky
//   F(qd)     viscous . qd + coulomb . sign(qd)   (tanh(qd / smooth) for sign when smooth > 0)
//   step      semi-implicit Euler or classical RK4 on (q, qd), tau and E held (plant.step)
//   ID        tau = M qdd + C qd + G by the same Newton-Euler recursion (dynamics.inverse_dynamics)
// and the reverse mode of both for (q, qd, tau, E) / (q, qd, qdd): step_vjp sweeps the stages back,
// each acceleration's cotangent by the implicit-function form (lam = M^-1 qdd_bar, tau_bar = lam,
// (q, qd)_bar = -(dID/d(q, qd))^T lam - F'(qd) lam) with rnea_grad, the recursion's adjoint.
//
// Parameter layout per arm (kParams = 20 n + 3 values: 143 for n = 7), packed by marse_jax.ffi_plant.pack_params:
//   for each link i = 0..n-1 (20 values): alpha, a, d, theta_offset, mass, com[3], inertia[9]
//   (row-major, about the COM, in link frame), friction_viscous, friction_coulomb, armature; then gravity[3].
#include <cmath>
#include <cstdint>
#include <limits>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

#ifndef MARSE_N
#define MARSE_N 7  // the joint count, compiled in (marse_jax.ffi_plant builds one library per n)
#endif
constexpr int kN = MARSE_N;
constexpr int kPerLink = 20;
constexpr int kParams = kN * kPerLink + 3;

template <typename T>
struct Link {
  T R[9];  // R_{i-1,i}, row-major
  T p[3];  // origin of frame i in frame i-1
  T c[3];  // COM in frame i
  T I[9];  // inertia about the COM, frame i
  T m;
};

template <typename T>
inline void cross(const T* a, const T* b, T* o) {
  o[0] = a[1] * b[2] - a[2] * b[1];
  o[1] = a[2] * b[0] - a[0] * b[2];
  o[2] = a[0] * b[1] - a[1] * b[0];
}

template <typename T>
inline void mv(const T* R, const T* v, T* o) {  // R v
  for (int r = 0; r < 3; ++r) o[r] = R[3 * r] * v[0] + R[3 * r + 1] * v[1] + R[3 * r + 2] * v[2];
}

template <typename T>
inline void mtv(const T* R, const T* v, T* o) {  // R^T v
  for (int c = 0; c < 3; ++c) o[c] = R[c] * v[0] + R[3 + c] * v[1] + R[6 + c] * v[2];
}

// What stays fixed over a step: the parameters unpacked, cos / sin of the twists.
template <typename T>
struct Arm {
  T ca[kN], sa[kN], off[kN], p[kN][3], c[kN][3], I[kN][9], m[kN], fv[kN], fc[kN], arm[kN], g[3];
};

// dynamics.twist: cos / sin of a twist within 8 eps of an integer is that integer (cos(pi/2) = 0)
template <typename T>
T snap(T x) {
  const T r = std::floor(x + T(0.5));
  return std::abs(x - r) < T(8) * std::numeric_limits<T>::epsilon() ? r : x;
}

template <typename T>
void arm_of(const T* P, Arm<T>& A) {
  for (int i = 0; i < kN; ++i) {
    const T* l = P + kPerLink * i;
    A.ca[i] = snap(std::cos(l[0])), A.sa[i] = snap(std::sin(l[0])), A.off[i] = l[3];
    A.p[i][0] = l[1], A.p[i][1] = -A.sa[i] * l[2], A.p[i][2] = A.ca[i] * l[2];
    A.m[i] = l[4];
    for (int k = 0; k < 3; ++k) A.c[i][k] = l[5 + k];
    for (int k = 0; k < 9; ++k) A.I[i][k] = l[8 + k];
    A.fv[i] = l[17], A.fc[i] = l[18], A.arm[i] = l[19];
  }
  for (int k = 0; k < 3; ++k) A.g[k] = P[kN * kPerLink + k];
}

template <typename T>
void links_of(const Arm<T>& A, const T* q, Link<T>* L) {
  for (int i = 0; i < kN; ++i) {
    const T ca = A.ca[i], sa = A.sa[i];
    const T th = q[i] + A.off[i];
    const T ct = std::cos(th), st = std::sin(th);
    T* R = L[i].R;
    R[0] = ct, R[1] = -st, R[2] = 0;
    R[3] = ca * st, R[4] = ca * ct, R[5] = -sa;
    R[6] = sa * st, R[7] = sa * ct, R[8] = ca;
    for (int k = 0; k < 3; ++k) L[i].p[k] = A.p[i][k], L[i].c[k] = A.c[i][k];
    L[i].m = A.m[i];
    for (int k = 0; k < 9; ++k) L[i].I[k] = A.I[i][k];
  }
}

// M(q) qdd + C(q, qd) qd + G(q): Newton-Euler with base acceleration -g; qdd = nullptr: zero
// (the bias forces).
template <typename T>
void bias(const Link<T>* L, const T* qd, const T* g, T* tau, const T* qdd = nullptr) {
  T w[3] = {0, 0, 0}, wd[3] = {0, 0, 0}, vd[3] = {-g[0], -g[1], -g[2]};
  T F[kN][3], N[kN][3];
  for (int i = 0; i < kN; ++i) {
    const Link<T>& k = L[i];
    T a[3], b[3], t[3];
    cross(wd, k.p, a);
    cross(w, k.p, t);
    cross(w, t, b);
    for (int j = 0; j < 3; ++j) t[j] = a[j] + b[j] + vd[j];
    mtv(k.R, t, vd);
    T w_in[3];
    mtv(k.R, w, w_in);
    w[0] = w_in[0], w[1] = w_in[1], w[2] = w_in[2] + qd[i];
    T wd_in[3];
    mtv(k.R, wd, wd_in);
    // w_in x (0, 0, qd_i) = (w_in[1] qd_i, -w_in[0] qd_i, 0)
    wd[0] = wd_in[0] + w_in[1] * qd[i];
    wd[1] = wd_in[1] - w_in[0] * qd[i];
    wd[2] = wd_in[2] + (qdd ? qdd[i] : T(0));
    cross(wd, k.c, a);
    cross(w, k.c, t);
    cross(w, t, b);
    for (int j = 0; j < 3; ++j) F[i][j] = k.m * (a[j] + b[j] + vd[j]);
    T Iw[3], Iwd[3];
    mv(k.I, w, Iw);
    mv(k.I, wd, Iwd);
    cross(w, Iw, t);
    for (int j = 0; j < 3; ++j) N[i][j] = Iwd[j] + t[j];
  }
  T f[3] = {0, 0, 0}, n[3] = {0, 0, 0};
  for (int i = kN - 1; i >= 0; --i) {
    const Link<T>& k = L[i];
    T ni[3], fi[3], t[3];
    cross(k.c, F[i], t);
    for (int j = 0; j < 3; ++j) ni[j] = N[i][j] + t[j], fi[j] = F[i][j];
    if (i < kN - 1) {
      const Link<T>& ch = L[i + 1];
      T fc[3], nc[3];
      mv(ch.R, f, fc);
      mv(ch.R, n, nc);
      cross(ch.p, fc, t);
      for (int j = 0; j < 3; ++j) ni[j] += nc[j] + t[j], fi[j] += fc[j];
    }
    for (int j = 0; j < 3; ++j) f[j] = fi[j], n[j] = ni[j];
    tau[i] = n[2];
  }
}

// M(q) by the composite-rigid-body algorithm. Composite body i (links i..6) in frame i: mass m,
// first moment h = sum m c, rotational inertia Io about frame i's origin. Its column: the spatial
// force of a unit angular acceleration about z_i, f = z x h, n = Io z, carried to the parents'
// frames (f' = R f, n' = R n + p x f'); M[j][i] is the z-moment in frame j.
template <typename T>
void mass_matrix(const Link<T>* L, T M[kN][kN]) {
  T m = 0, h[3] = {0, 0, 0}, Io[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
  for (int i = kN - 1; i >= 0; --i) {
    const Link<T>& k = L[i];
    if (i < kN - 1) {  // carry the composite of i+1 into frame i
      const Link<T>& ch = L[i + 1];
      T hr[3], RI[9], RIRt[9];
      mv(ch.R, h, hr);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
          RI[3 * r + c] = ch.R[3 * r] * Io[c] + ch.R[3 * r + 1] * Io[3 + c] + ch.R[3 * r + 2] * Io[6 + c];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
          RIRt[3 * r + c] = RI[3 * r] * ch.R[3 * c] + RI[3 * r + 1] * ch.R[3 * c + 1] + RI[3 * r + 2] * ch.R[3 * c + 2];
      const T* p = ch.p;
      const T pp = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
      const T ph = p[0] * hr[0] + p[1] * hr[1] + p[2] * hr[2];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c)
          Io[3 * r + c] = RIRt[3 * r + c] - m * p[r] * p[c] - p[r] * hr[c] - hr[r] * p[c] +
                          (r == c ? m * pp + 2 * ph : T(0));
      for (int j = 0; j < 3; ++j) h[j] = hr[j] + m * p[j];
    }
    // add link i itself: inertia about the COM moved to the frame origin (parallel axes)
    const T cc = k.c[0] * k.c[0] + k.c[1] * k.c[1] + k.c[2] * k.c[2];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c)
        Io[3 * r + c] += k.I[3 * r + c] + k.m * ((r == c ? cc : T(0)) - k.c[r] * k.c[c]);
    for (int j = 0; j < 3; ++j) h[j] += k.m * k.c[j];
    m += k.m;
    // column i
    T f[3] = {-h[1], h[0], 0}, n[3] = {Io[2], Io[5], Io[8]};
    M[i][i] = n[2];
    for (int j = i; j > 0; --j) {
      const Link<T>& lj = L[j];
      T f2[3], n2[3], t[3];
      mv(lj.R, f, f2);
      mv(lj.R, n, n2);
      cross(lj.p, f2, t);
      for (int r = 0; r < 3; ++r) f[r] = f2[r], n[r] = n2[r] + t[r];
      M[j - 1][i] = M[i][j - 1] = n[2];
    }
  }
}

template <typename T>
void chol_solve(const T C[kN][kN], const T* b, T* x) {  // M x = b with M = C C^T, C lower
  T y[kN];
  for (int i = 0; i < kN; ++i) {
    T t = b[i];
    for (int k = 0; k < i; ++k) t -= C[i][k] * y[k];
    y[i] = t / C[i][i];
  }
  for (int i = kN - 1; i >= 0; --i) {
    T t = y[i];
    for (int k = i + 1; k < kN; ++k) t -= C[k][i] * x[k];
    x[i] = t / C[i][i];
  }
}

template <typename T>
inline T sign_of(T x, T smooth) {
  return smooth > 0 ? std::tanh(x / smooth) : T((x > 0) - (x < 0));
}

// qdd = M^-1 (tau - F(qd) - E - bias), eq (3); tau_net = tau - E. Leaves the links in L and the
// Cholesky factor of M (lower) in C, for the reverse pass.
template <typename T>
void acceleration(const Arm<T>& A, const T* q, const T* qd, const T* tau_net, T smooth, T* qdd, Link<T>* L, T C[kN][kN]) {
  links_of(A, q, L);
  T b[kN], rhs[kN];
  bias(L, qd, A.g, b);
  mass_matrix(L, C);
  for (int i = 0; i < kN; ++i) C[i][i] += A.arm[i];  // the rotors' armature (0: the same M)
  for (int i = 0; i < kN; ++i) rhs[i] = tau_net[i] - (A.fv[i] * qd[i] + A.fc[i] * sign_of(qd[i], smooth)) - b[i];
  for (int j = 0; j < kN; ++j) {  // Cholesky M = C C^T in place (lower triangle)
    T s = C[j][j];
    for (int k = 0; k < j; ++k) s -= C[j][k] * C[j][k];
    C[j][j] = std::sqrt(s);
    const T inv = T(1) / C[j][j];
    for (int i = j + 1; i < kN; ++i) {
      T t = C[i][j];
      for (int k = 0; k < j; ++k) t -= C[i][k] * C[j][k];
      C[i][j] = t * inv;
    }
  }
  chol_solve(C, rhs, qdd);
}

template <typename T>
void acceleration(const Arm<T>& A, const T* q, const T* qd, const T* tau_net, T smooth, T* qdd) {
  Link<T> L[kN];
  T C[kN][kN];
  acceleration(A, q, qd, tau_net, smooth, qdd, L, C);
}

// ---- reverse mode ------------------------------------------------------------------------------
// Gradient of lam . ID(q, qd, qdd) with respect to q and qd (qdd held), ID = M qdd + C qd + G by the
// Newton-Euler recursion of bias() with qdd: the forward recursion, then its adjoint swept back.
template <typename T>
void rnea_grad(const Link<T>* L, const T* qd, const T* qdd, const T* g, const T* lam, T* gq, T* gqd, T* gqdd = nullptr) {
  // forward, keeping what the adjoint needs
  T wp[kN][3], wdp[kN][3], win[kN][3], u[kN][3], w[kN][3], wd[kN][3], F[kN][3], f[kN][3], n[kN][3];
  {
    T w0[3] = {0, 0, 0}, wd0[3] = {0, 0, 0}, vd[3] = {-g[0], -g[1], -g[2]};
    for (int i = 0; i < kN; ++i) {
      const Link<T>& k = L[i];
      T a[3], b[3], t[3], vdi[3];
      for (int j = 0; j < 3; ++j) wp[i][j] = w0[j], wdp[i][j] = wd0[j];
      cross(wd0, k.p, a);
      cross(w0, k.p, t);
      cross(w0, t, b);
      for (int j = 0; j < 3; ++j) u[i][j] = a[j] + b[j] + vd[j];
      mtv(k.R, u[i], vdi);
      mtv(k.R, w0, win[i]);
      w[i][0] = win[i][0], w[i][1] = win[i][1], w[i][2] = win[i][2] + qd[i];
      T wdin[3];
      mtv(k.R, wd0, wdin);
      wd[i][0] = wdin[0] + win[i][1] * qd[i];
      wd[i][1] = wdin[1] - win[i][0] * qd[i];
      wd[i][2] = wdin[2] + qdd[i];
      cross(wd[i], k.c, a);
      cross(w[i], k.c, t);
      cross(w[i], t, b);
      for (int j = 0; j < 3; ++j) F[i][j] = k.m * (a[j] + b[j] + vdi[j]);
      for (int j = 0; j < 3; ++j) w0[j] = w[i][j], wd0[j] = wd[i][j], vd[j] = vdi[j];
    }
    for (int i = kN - 1; i >= 0; --i) {
      const Link<T>& k = L[i];
      T Iw[3], Iwd[3], t[3];
      mv(k.I, w[i], Iw);
      mv(k.I, wd[i], Iwd);
      cross(w[i], Iw, t);
      for (int j = 0; j < 3; ++j) n[i][j] = Iwd[j] + t[j];
      cross(k.c, F[i], t);
      for (int j = 0; j < 3; ++j) n[i][j] += t[j], f[i][j] = F[i][j];
      if (i < kN - 1) {
        const Link<T>& ch = L[i + 1];
        T fc[3], nc[3];
        mv(ch.R, f[i + 1], fc);
        mv(ch.R, n[i + 1], nc);
        cross(ch.p, fc, t);
        for (int j = 0; j < 3; ++j) n[i][j] += nc[j] + t[j], f[i][j] += fc[j];
      }
    }
  }
  // adjoint of the inward pass, parents first: nb, fb are the cotangents of n_i, f_i
  T nb[kN][3], fb[kN][3], Rb[kN][9] = {};
  for (int j = 0; j < 3; ++j) nb[0][j] = 0, fb[0][j] = 0;
  for (int i = 0; i < kN; ++i) {
    nb[i][2] += lam[i];
    if (i < kN - 1) {
      const Link<T>& ch = L[i + 1];
      // n_i += R n_{i+1} + p x (R f_{i+1});  f_i += R f_{i+1}
      T fcb[3], t[3];
      cross(nb[i], ch.p, t);  // (p x)^T nb = nb x p
      for (int j = 0; j < 3; ++j) fcb[j] = fb[i][j] + t[j];
      mtv(ch.R, nb[i], nb[i + 1]);
      mtv(ch.R, fcb, fb[i + 1]);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) Rb[i + 1][3 * r + c] += nb[i][r] * n[i + 1][c] + fcb[r] * f[i + 1][c];
    }
  }
  // adjoint of the outward pass, children first
  T wb[3] = {0, 0, 0}, wdb[3] = {0, 0, 0}, vdb[3] = {0, 0, 0};  // cotangents of w_i, wd_i, vd_i
  for (int i = kN - 1; i >= 0; --i) {
    const Link<T>& k = L[i];
    T t[3], s[3];
    gqd[i] = 0;
    // n_i = I wd + w x (I w) + c x F (+ children: done);  f_i = F (+ children)
    T Nb[3] = {nb[i][0], nb[i][1], nb[i][2]}, Fb[3];
    cross(nb[i], k.c, t);  // (c x)^T nb
    for (int j = 0; j < 3; ++j) Fb[j] = fb[i][j] + t[j];
    T Iw[3], vb[3], ITNb[3];
    mv(k.I, w[i], Iw);
    mtv(k.I, Nb, ITNb);
    for (int j = 0; j < 3; ++j) wdb[j] += ITNb[j];
    cross(Iw, Nb, t);  // d(w x Iw): w_b += Iw x Nb, (Iw)_b = Nb x w
    for (int j = 0; j < 3; ++j) wb[j] += t[j];
    cross(Nb, w[i], vb);
    mtv(k.I, vb, t);
    for (int j = 0; j < 3; ++j) wb[j] += t[j];
    // F = m (wd x c + w x (w x c) + vd)
    T vcb[3] = {k.m * Fb[0], k.m * Fb[1], k.m * Fb[2]};
    cross(k.c, vcb, t);  // wd x c: wd_b += c x vcb
    for (int j = 0; j < 3; ++j) wdb[j] += t[j];
    cross(w[i], k.c, s);  // s = w x c
    cross(s, vcb, t);     // w x s: w_b += s x vcb
    for (int j = 0; j < 3; ++j) wb[j] += t[j];
    T sb[3];
    cross(vcb, w[i], sb);  // s_b = vcb x w
    cross(k.c, sb, t);     // s = w x c: w_b += c x s_b
    for (int j = 0; j < 3; ++j) wb[j] += t[j], vdb[j] += vcb[j];
    // wd_i = R^T wd_{i-1} + w_in x (0, 0, qd_i) + (0, 0, qdd_i)
    if (gqdd) gqdd[i] = wdb[2];
    T winb[3] = {0, 0, 0};
    const T zq[3] = {0, 0, qd[i]};
    cross(zq, wdb, t);  // w_in_b += zq x wdb
    for (int j = 0; j < 3; ++j) winb[j] += t[j];
    cross(wdb, win[i], t);
    gqd[i] += t[2];
    T wdpb[3];
    mv(k.R, wdb, wdpb);
    // w_i = w_in + (0, 0, qd_i)
    for (int j = 0; j < 3; ++j) winb[j] += wb[j];
    gqd[i] += wb[2];
    // w_in = R^T w_{i-1}
    T wpb[3];
    mv(k.R, winb, wpb);
    // vd_i = R^T u, u = wd_{i-1} x p + w_{i-1} x (w_{i-1} x p) + vd_{i-1}
    T ub[3];
    mv(k.R, vdb, ub);
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) Rb[i][3 * r + c] += wdp[i][r] * wdb[c] + wp[i][r] * winb[c] + u[i][r] * vdb[c];
    cross(k.p, ub, t);  // wd_{i-1} x p: wdp_b += p x ub
    for (int j = 0; j < 3; ++j) wdpb[j] += t[j];
    T t2[3], t2b[3];
    cross(wp[i], k.p, t2);
    cross(t2, ub, t);  // w x t2: w_b += t2 x ub
    for (int j = 0; j < 3; ++j) wpb[j] += t[j];
    cross(ub, wp[i], t2b);
    cross(k.p, t2b, t);  // t2 = w x p: w_b += p x t2b
    for (int j = 0; j < 3; ++j) wpb[j] += t[j];
    for (int j = 0; j < 3; ++j) wb[j] = wpb[j], wdb[j] = wdpb[j], vdb[j] = ub[j];
    // R(theta) = [ct, -st, 0; ca st, ca ct, -sa; sa st, sa ct, ca]
    const T ct = k.R[0], st = -k.R[1], ca = k.R[8], sa = -k.R[5];
    const T dR[9] = {-st, -ct, 0, ca * ct, -ca * st, 0, sa * ct, -sa * st, 0};
    T acc = 0;
    for (int e = 0; e < 9; ++e) acc += Rb[i][e] * dR[e];
    gq[i] = acc;
  }
}

// Cotangents (q, qd, tau_net) of qdd = f(q, qd, tau_net) for the cotangent ab of qdd, by the
// implicit-function form: lam = M^-1 ab; tau_net_b = lam; (q, qd)_b = -(d ID / d(q, qd))^T lam
// at qdd = f, minus F'(qd) lam for qd. L, C, qdd: what acceleration() left at (q, qd, tau_net).
template <typename T>
void acceleration_vjp(const Arm<T>& A, const T* qd, T smooth, const Link<T>* L, const T C[kN][kN], const T* qdd,
                      const T* ab, T* qb, T* qdb, T* tnb) {
  T lam[kN], gq[kN], gqd[kN];
  chol_solve(C, ab, lam);
  rnea_grad(L, qd, qdd, A.g, lam, gq, gqd);
  for (int i = 0; i < kN; ++i) {
    T ds = 0;
    if (smooth > 0) {
      const T th = std::tanh(qd[i] / smooth);
      ds = (1 - th * th) / smooth;
    }
    qb[i] = -gq[i];
    qdb[i] = -gqd[i] - (A.fv[i] + A.fc[i] * ds) * lam[i];
    tnb[i] = lam[i];
  }
}

template <typename T>
void step(const T* P, const T* q, const T* qd, const T* tau, const T* ext, T h, int64_t method, T smooth, T* qo, T* qdo) {
  Arm<T> A;
  arm_of(P, A);
  T tn[kN];
  for (int i = 0; i < kN; ++i) tn[i] = tau[i] - ext[i];
  if (method == 0) {  // semi-implicit Euler
    T a[kN];
    acceleration(A, q, qd, tn, smooth, a);
    for (int i = 0; i < kN; ++i) {
      qdo[i] = qd[i] + h * a[i];
      qo[i] = q[i] + h * qdo[i];
    }
    return;
  }
  const T c[4] = {T(0), T(0.5), T(0.5), T(1)};
  const T w[4] = {T(1) / T(6), T(2) / T(6), T(2) / T(6), T(1) / T(6)};
  T kq[kN] = {0}, kv[kN] = {0}, aq[kN] = {0}, av[kN] = {0}, qs[kN], vs[kN];
  for (int s = 0; s < 4; ++s) {
    const T ch = c[s] * h;
    for (int i = 0; i < kN; ++i) qs[i] = q[i] + ch * kq[i], vs[i] = qd[i] + ch * kv[i];
    T a[kN];
    acceleration(A, qs, vs, tn, smooth, a);
    for (int i = 0; i < kN; ++i) {
      kq[i] = vs[i], kv[i] = a[i];
      aq[i] += w[s] * kq[i], av[i] += w[s] * kv[i];
    }
  }
  for (int i = 0; i < kN; ++i) qo[i] = q[i] + h * aq[i], qdo[i] = qd[i] + h * av[i];
}

// Cotangents (q, qd, tau_net) of step() for the cotangents (qob, qdob) of (q', qd').
template <typename T>
void step_vjp(const T* P, const T* q, const T* qd, const T* tau, const T* ext, T h, int64_t method, T smooth,
              const T* qob, const T* qdob, T* qb, T* qdb, T* tnb) {
  Arm<T> A;
  arm_of(P, A);
  T tn[kN];
  for (int i = 0; i < kN; ++i) tn[i] = tau[i] - ext[i];
  if (method == 0) {  // qd' = qd + h a(q, qd); q' = q + h qd'
    Link<T> L[kN];
    T C[kN][kN], a[kN], vb[kN], ab[kN], qa[kN], va[kN];
    acceleration(A, q, qd, tn, smooth, a, L, C);
    for (int i = 0; i < kN; ++i) vb[i] = qdob[i] + h * qob[i], ab[i] = h * vb[i];
    acceleration_vjp(A, qd, smooth, L, C, a, ab, qa, va, tnb);
    for (int i = 0; i < kN; ++i) qb[i] = qob[i] + qa[i], qdb[i] = vb[i] + va[i];
    return;
  }
  const T c[4] = {T(0), T(0.5), T(0.5), T(1)};
  const T w[4] = {T(1) / T(6), T(2) / T(6), T(2) / T(6), T(1) / T(6)};
  // the stages recomputed, with what each stage's reverse pass needs
  T qs[4][kN], vs[4][kN], as[4][kN], C[4][kN][kN];
  Link<T> L[4][kN];
  for (int s = 0; s < 4; ++s) {
    const T ch = c[s] * h;
    for (int i = 0; i < kN; ++i)
      qs[s][i] = q[i] + (s ? ch * vs[s - 1][i] : T(0)), vs[s][i] = qd[i] + (s ? ch * as[s - 1][i] : T(0));
    acceleration(A, qs[s], vs[s], tn, smooth, as[s], L[s], C[s]);
  }
  T kqb[kN], kvb[kN];
  for (int i = 0; i < kN; ++i) qb[i] = qob[i], qdb[i] = qdob[i], tnb[i] = 0;
  for (int s = 3; s >= 0; --s) {
    // k_s = (vs_s, f(qs_s, vs_s)) enters the output with h w_s and stage s+1's state with c_{s+1} h
    for (int i = 0; i < kN; ++i) {
      kqb[i] = (s == 3 ? T(0) : kqb[i]) + h * w[s] * qob[i];
      kvb[i] = (s == 3 ? T(0) : kvb[i]) + h * w[s] * qdob[i];
    }
    T qsb[kN], vsb[kN], tb[kN];
    acceleration_vjp(A, vs[s], smooth, L[s], C[s], as[s], kvb, qsb, vsb, tb);
    const T ch = c[s] * h;
    for (int i = 0; i < kN; ++i) {
      vsb[i] += kqb[i];
      tnb[i] += tb[i];
      qb[i] += qsb[i], qdb[i] += vsb[i];
      kqb[i] = ch * qsb[i], kvb[i] = ch * vsb[i];  // into stage s-1's k
    }
  }
}

// Inverse dynamics tau = M(q) qdd + C(q, qd) qd + G(q) (no friction; dynamics.inverse_dynamics)
// and its VJP: the cotangents of (q, qd, qdd) for the cotangent lam of tau.
template <typename T>
void inverse_dynamics(const T* P, const T* q, const T* qd, const T* qdd, T* tau) {
  Arm<T> A;
  arm_of(P, A);
  Link<T> L[kN];
  links_of(A, q, L);
  bias(L, qd, A.g, tau, qdd);
  for (int i = 0; i < kN; ++i)
    if (A.arm[i] != 0) tau[i] += A.arm[i] * qdd[i];  // (not 0 * inf = nan in a diverging rollout)
}

template <typename T>
void inverse_dynamics_vjp(const T* P, const T* q, const T* qd, const T* qdd, const T* lam, T* qb, T* qdb, T* qddb) {
  Arm<T> A;
  arm_of(P, A);
  Link<T> L[kN];
  links_of(A, q, L);
  rnea_grad(L, qd, qdd, A.g, lam, qb, qdb, qddb);
  for (int i = 0; i < kN; ++i)
    if (A.arm[i] != 0) qddb[i] += A.arm[i] * lam[i];
}

// The leading dimensions of the results are the batch; an operand has each of them or 1 there
// (broadcast: vmap's "expand_dims" passes unbatched operands so). Rows are contiguous.
// Calls fn(b, rows) for every arm b, rows[o] the row of operand o.
template <int NOPS, typename Fn>
ffi::Error for_each_arm(ffi::Span<const int64_t> out_dims, const ffi::Span<const int64_t>* dims, const int64_t* width,
                        Fn fn) {
  const int rank = static_cast<int>(out_dims.size()) - 1;
  if (rank < 0 || rank > 8 || out_dims[rank] != kN)
    return ffi::Error::InvalidArgument("marse plant step: the results must have shape (..., n) for the compiled joint count n");
  int64_t n = 1, bdims[8];
  for (int d = 0; d < rank; ++d) bdims[d] = out_dims[d], n *= out_dims[d];
  int64_t stride[NOPS][8];
  for (int o = 0; o < NOPS; ++o) {
    if (static_cast<int>(dims[o].size()) != rank + 1 || dims[o][rank] != width[o])
      return ffi::Error::InvalidArgument("marse plant step: an operand's rank or last dimension is wrong");
    int64_t st = 1;
    for (int d = rank - 1; d >= 0; --d) {
      if (dims[o][d] != 1 && dims[o][d] != bdims[d])
        return ffi::Error::InvalidArgument("marse plant step: operands' batch dimensions differ");
      stride[o][d] = dims[o][d] == 1 ? 0 : st;
      st *= dims[o][d];
    }
  }
  int64_t idx[8] = {0}, row[NOPS] = {0};
  for (int64_t b = 0; b < n; ++b) {
    fn(b, row);
    for (int d = rank - 1; d >= 0; --d) {  // next multi-index; the rows follow
      ++idx[d];
      for (int o = 0; o < NOPS; ++o) row[o] += stride[o][d];
      if (idx[d] < bdims[d]) break;
      for (int o = 0; o < NOPS; ++o) row[o] -= stride[o][d] * bdims[d];
      idx[d] = 0;
    }
  }
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error StepHandler(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> qd, ffi::Buffer<DT> tau,
                       ffi::Buffer<DT> ext, ffi::ResultBuffer<DT> qo, ffi::ResultBuffer<DT> qdo, double h,
                       int64_t method, double smooth) {
  using T = ffi::NativeType<DT>;
  const ffi::Span<const int64_t> dims[5] = {P.dimensions(), q.dimensions(), qd.dimensions(), tau.dimensions(),
                                            ext.dimensions()};
  const int64_t width[5] = {kParams, kN, kN, kN, kN};
  const T* base[5] = {P.typed_data(), q.typed_data(), qd.typed_data(), tau.typed_data(), ext.typed_data()};
  T *oq = qo->typed_data(), *ov = qdo->typed_data();
  return for_each_arm<5>(qo->dimensions(), dims, width, [&](int64_t b, const int64_t* r) {
    step<T>(base[0] + width[0] * r[0], base[1] + kN * r[1], base[2] + kN * r[2], base[3] + kN * r[3],
            base[4] + kN * r[4], T(h), method, T(smooth), oq + kN * b, ov + kN * b);
  });
}

template <ffi::DataType DT>
ffi::Error StepVjpHandler(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> qd, ffi::Buffer<DT> tau,
                          ffi::Buffer<DT> ext, ffi::Buffer<DT> gq, ffi::Buffer<DT> gqd, ffi::ResultBuffer<DT> qb,
                          ffi::ResultBuffer<DT> qdb, ffi::ResultBuffer<DT> tnb, double h, int64_t method,
                          double smooth) {
  using T = ffi::NativeType<DT>;
  const ffi::Span<const int64_t> dims[7] = {P.dimensions(),   q.dimensions(),  qd.dimensions(), tau.dimensions(),
                                            ext.dimensions(), gq.dimensions(), gqd.dimensions()};
  const int64_t width[7] = {kParams, kN, kN, kN, kN, kN, kN};
  const T* base[7] = {P.typed_data(),   q.typed_data(),  qd.typed_data(), tau.typed_data(),
                      ext.typed_data(), gq.typed_data(), gqd.typed_data()};
  T *oq = qb->typed_data(), *ov = qdb->typed_data(), *ot = tnb->typed_data();
  return for_each_arm<7>(qb->dimensions(), dims, width, [&](int64_t b, const int64_t* r) {
    step_vjp<T>(base[0] + width[0] * r[0], base[1] + kN * r[1], base[2] + kN * r[2], base[3] + kN * r[3],
                base[4] + kN * r[4], T(h), method, T(smooth), base[5] + kN * r[5], base[6] + kN * r[6], oq + kN * b,
                ov + kN * b, ot + kN * b);
  });
}

template <ffi::DataType DT>
ffi::Error IdHandler(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> qd, ffi::Buffer<DT> qdd,
                     ffi::ResultBuffer<DT> tau) {
  using T = ffi::NativeType<DT>;
  const ffi::Span<const int64_t> dims[4] = {P.dimensions(), q.dimensions(), qd.dimensions(), qdd.dimensions()};
  const int64_t width[4] = {kParams, kN, kN, kN};
  const T* base[4] = {P.typed_data(), q.typed_data(), qd.typed_data(), qdd.typed_data()};
  T* ot = tau->typed_data();
  return for_each_arm<4>(tau->dimensions(), dims, width, [&](int64_t b, const int64_t* r) {
    inverse_dynamics<T>(base[0] + width[0] * r[0], base[1] + kN * r[1], base[2] + kN * r[2], base[3] + kN * r[3],
                        ot + kN * b);
  });
}

template <ffi::DataType DT>
ffi::Error IdVjpHandler(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> qd, ffi::Buffer<DT> qdd,
                        ffi::Buffer<DT> lam, ffi::ResultBuffer<DT> qb, ffi::ResultBuffer<DT> qdb,
                        ffi::ResultBuffer<DT> qddb) {
  using T = ffi::NativeType<DT>;
  const ffi::Span<const int64_t> dims[5] = {P.dimensions(), q.dimensions(), qd.dimensions(), qdd.dimensions(),
                                            lam.dimensions()};
  const int64_t width[5] = {kParams, kN, kN, kN, kN};
  const T* base[5] = {P.typed_data(), q.typed_data(), qd.typed_data(), qdd.typed_data(), lam.typed_data()};
  T *o1 = qb->typed_data(), *o2 = qdb->typed_data(), *o3 = qddb->typed_data();
  return for_each_arm<5>(qb->dimensions(), dims, width, [&](int64_t b, const int64_t* r) {
    inverse_dynamics_vjp<T>(base[0] + width[0] * r[0], base[1] + kN * r[1], base[2] + kN * r[2], base[3] + kN * r[3],
                            base[4] + kN * r[4], o1 + kN * b, o2 + kN * b, o3 + kN * b);
  });
}

}  // namespace

#define MARSE_ARG(DT) .Arg<ffi::Buffer<DT>>()
#define MARSE_RET(DT) .Ret<ffi::Buffer<DT>>()
#define MARSE_ATTRS .Attr<double>("h").Attr<int64_t>("method").Attr<double>("smooth")
// step: (params, q, qd, tau, external) -> (q', qd'); its VJP: (..., q'_bar, qd'_bar) -> (q, qd, tau - external)_bar
#define MARSE_STEP_BINDING(DT) \
  ffi::Ffi::Bind() MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_RET(DT) MARSE_RET(DT) MARSE_ATTRS
#define MARSE_VJP_BINDING(DT)                                                                                        \
  ffi::Ffi::Bind() MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) \
      MARSE_RET(DT) MARSE_RET(DT) MARSE_RET(DT) MARSE_ATTRS

XLA_FFI_DEFINE_HANDLER_SYMBOL(MarsePlantStepF64, StepHandler<ffi::F64>, MARSE_STEP_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarsePlantStepF32, StepHandler<ffi::F32>, MARSE_STEP_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarsePlantStepVjpF64, StepVjpHandler<ffi::F64>, MARSE_VJP_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarsePlantStepVjpF32, StepVjpHandler<ffi::F32>, MARSE_VJP_BINDING(ffi::F32));

#define MARSE_ID_BINDING(DT) ffi::Ffi::Bind() MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_RET(DT)
#define MARSE_ID_VJP_BINDING(DT) \
  ffi::Ffi::Bind() MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_ARG(DT) MARSE_RET(DT) MARSE_RET(DT) MARSE_RET(DT)

XLA_FFI_DEFINE_HANDLER_SYMBOL(MarseIdF64, IdHandler<ffi::F64>, MARSE_ID_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarseIdF32, IdHandler<ffi::F32>, MARSE_ID_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarseIdVjpF64, IdVjpHandler<ffi::F64>, MARSE_ID_VJP_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarseIdVjpF32, IdVjpHandler<ffi::F32>, MARSE_ID_VJP_BINDING(ffi::F32));
