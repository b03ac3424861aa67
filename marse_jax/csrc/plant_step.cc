// One plant step of the ETS-MARSE arm (eq 2/3 with viscous + Coulomb friction), compiled: the
// same model as marse_jax.dynamics / marse_jax.plant.step, as an XLA FFI handler for the CPU.
//
// Why it exists: XLA:CPU compiles our scalar Newton-Euler / mass-matrix / Cholesky graph into ~50
// fusions per forward-dynamics evaluation and duplicates shared subexpressions into each (issue 2
// note: 18 554 fused instructions from ~6 230 traced ops), so the XLA-compiled RK4 step costs
// ~13 us on one core against MuJoCo C's ~8 us. Here the same arithmetic is straight-line C++.
//
// Model (must stay identical to the Python; tests/test_kernel.py compares both, and MuJoCo):
//   links     modified DH, Table 2: R_{i-1,i} = RotX(alpha_{i-1}) RotZ(q_i + theta_offset_i),
//             p_{i-1,i} = (a_{i-1}, -sin(alpha) d_i, cos(alpha) d_i)
//   bias      C(q, qd) qd + G(q) by Craig's Newton-Euler (eqs 6.45-6.53), as dynamics._newton_euler
//   M(q)      composite-rigid-body algorithm (Featherstone ch. 6) on the same frames
//   qdd       M^-1 (tau - F(qd) - E - bias), eq (3), Cholesky
//   F(qd)     viscous . qd + coulomb . sign(qd)   (tanh(qd / smooth) for sign when smooth > 0)
//   step      semi-implicit Euler or classical RK4 on (q, qd), tau and E held (plant.step)
//
// Parameter layout per arm (kParams = 136 values), packed by marse_jax.kernel.pack_params:
//   for each link i = 0..6 (19 values): alpha, a, d, theta_offset, mass, com[3], inertia[9]
//   (row-major, about the COM, in link frame), friction_viscous, friction_coulomb; then gravity[3].
#include <cmath>
#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kN = 7;
constexpr int kPerLink = 19;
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

template <typename T>
void links_of(const T* P, const T* q, Link<T>* L) {
  for (int i = 0; i < kN; ++i) {
    const T* l = P + kPerLink * i;
    const T ca = std::cos(l[0]), sa = std::sin(l[0]);
    const T th = q[i] + l[3];
    const T ct = std::cos(th), st = std::sin(th);
    T* R = L[i].R;
    R[0] = ct, R[1] = -st, R[2] = 0;
    R[3] = ca * st, R[4] = ca * ct, R[5] = -sa;
    R[6] = sa * st, R[7] = sa * ct, R[8] = ca;
    L[i].p[0] = l[1], L[i].p[1] = -sa * l[2], L[i].p[2] = ca * l[2];
    L[i].m = l[4];
    for (int k = 0; k < 3; ++k) L[i].c[k] = l[5 + k];
    for (int k = 0; k < 9; ++k) L[i].I[k] = l[8 + k];
  }
}

// C(q, qd) qd + G(q): Newton-Euler with qdd = 0 and base acceleration -g.
template <typename T>
void bias(const Link<T>* L, const T* qd, const T* g, T* tau) {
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
    wd[2] = wd_in[2];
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

// qdd = M^-1 (tau - F(qd) - E - bias), eq (3); tau_net = tau - E.
template <typename T>
void acceleration(const T* P, const T* q, const T* qd, const T* tau_net, T smooth, T* qdd) {
  Link<T> L[kN];
  links_of(P, q, L);
  const T* g = P + kN * kPerLink;
  T b[kN], M[kN][kN], rhs[kN];
  bias(L, qd, g, b);
  mass_matrix(L, M);
  for (int i = 0; i < kN; ++i) {
    const T* l = P + kPerLink * i;
    const T s = smooth > 0 ? std::tanh(qd[i] / smooth) : T((qd[i] > 0) - (qd[i] < 0));
    rhs[i] = tau_net[i] - (l[17] * qd[i] + l[18] * s) - b[i];
  }
  // Cholesky M = C C^T, lower triangle in place
  for (int j = 0; j < kN; ++j) {
    T s = M[j][j];
    for (int k = 0; k < j; ++k) s -= M[j][k] * M[j][k];
    M[j][j] = std::sqrt(s);
    const T inv = T(1) / M[j][j];
    for (int i = j + 1; i < kN; ++i) {
      T t = M[i][j];
      for (int k = 0; k < j; ++k) t -= M[i][k] * M[j][k];
      M[i][j] = t * inv;
    }
  }
  for (int i = 0; i < kN; ++i) {
    T t = rhs[i];
    for (int k = 0; k < i; ++k) t -= M[i][k] * rhs[k];
    rhs[i] = t / M[i][i];
  }
  for (int i = kN - 1; i >= 0; --i) {
    T t = rhs[i];
    for (int k = i + 1; k < kN; ++k) t -= M[k][i] * qdd[k];
    qdd[i] = t / M[i][i];
  }
}

template <typename T>
void step(const T* P, const T* q, const T* qd, const T* tau, const T* ext, T h, int64_t method, T smooth, T* qo, T* qdo) {
  T tn[kN];
  for (int i = 0; i < kN; ++i) tn[i] = tau[i] - ext[i];
  if (method == 0) {  // semi-implicit Euler
    T a[kN];
    acceleration(P, q, qd, tn, smooth, a);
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
    acceleration(P, qs, vs, tn, smooth, a);
    for (int i = 0; i < kN; ++i) {
      kq[i] = vs[i], kv[i] = a[i];
      aq[i] += w[s] * kq[i], av[i] += w[s] * kv[i];
    }
  }
  for (int i = 0; i < kN; ++i) qo[i] = q[i] + h * aq[i], qdo[i] = qd[i] + h * av[i];
}

// The leading dimensions of the results are the batch; an operand has each of them or 1 there
// (broadcast: vmap's "expand_dims" passes unbatched operands so). Rows are contiguous.
struct Batch {
  int rank = 0;
  int64_t dims[8];
  int64_t stride[5][8];  // per operand, per leading dimension, in rows (0 where broadcast)
};

template <ffi::DataType DT>
ffi::Error StepHandler(ffi::Buffer<DT> P, ffi::Buffer<DT> q, ffi::Buffer<DT> qd, ffi::Buffer<DT> tau,
                       ffi::Buffer<DT> ext, ffi::ResultBuffer<DT> qo, ffi::ResultBuffer<DT> qdo, double h,
                       int64_t method, double smooth) {
  using T = ffi::NativeType<DT>;
  const ffi::Buffer<DT>* ops[5] = {&P, &q, &qd, &tau, &ext};
  const int64_t width[5] = {kParams, kN, kN, kN, kN};
  Batch bt;
  auto qdims = qo->dimensions();
  bt.rank = static_cast<int>(qdims.size()) - 1;
  if (bt.rank < 0 || bt.rank > 8 || qdims[bt.rank] != kN)
    return ffi::Error::InvalidArgument("marse plant step: the results must have shape (..., 7)");
  int64_t n = 1;
  for (int d = 0; d < bt.rank; ++d) bt.dims[d] = qdims[d], n *= qdims[d];
  for (int o = 0; o < 5; ++o) {
    auto dims = ops[o]->dimensions();
    if (static_cast<int>(dims.size()) != bt.rank + 1 || dims[bt.rank] != width[o])
      return ffi::Error::InvalidArgument("marse plant step: an operand's rank or last dimension is wrong");
    int64_t s = 1;
    for (int d = bt.rank - 1; d >= 0; --d) {
      if (dims[d] != 1 && dims[d] != bt.dims[d])
        return ffi::Error::InvalidArgument("marse plant step: operands' batch dimensions differ");
      bt.stride[o][d] = dims[d] == 1 ? 0 : s;
      s *= dims[d];
    }
  }
  const T* base[5];
  for (int o = 0; o < 5; ++o) base[o] = ops[o]->typed_data();
  T *oq = qo->typed_data(), *ov = qdo->typed_data();
  int64_t idx[8] = {0};
  int64_t row[5] = {0, 0, 0, 0, 0};
  for (int64_t b = 0; b < n; ++b) {
    step<T>(base[0] + kParams * row[0], base[1] + kN * row[1], base[2] + kN * row[2], base[3] + kN * row[3],
            base[4] + kN * row[4], T(h), method, T(smooth), oq + kN * b, ov + kN * b);
    for (int d = bt.rank - 1; d >= 0; --d) {  // next multi-index, row offsets updated in step
      ++idx[d];
      for (int o = 0; o < 5; ++o) row[o] += bt.stride[o][d];
      if (idx[d] < bt.dims[d]) break;
      for (int o = 0; o < 5; ++o) row[o] -= bt.stride[o][d] * bt.dims[d];
      idx[d] = 0;
    }
  }
  return ffi::Error::Success();
}

}  // namespace

#define MARSE_STEP_BINDING(DT)                                                                       \
  ffi::Ffi::Bind()                                                                                   \
      .Arg<ffi::Buffer<DT>>()                                                                        \
      .Arg<ffi::Buffer<DT>>()                                                                        \
      .Arg<ffi::Buffer<DT>>()                                                                        \
      .Arg<ffi::Buffer<DT>>()                                                                        \
      .Arg<ffi::Buffer<DT>>()                                                                        \
      .Ret<ffi::Buffer<DT>>()                                                                        \
      .Ret<ffi::Buffer<DT>>()                                                                        \
      .Attr<double>("h")                                                                             \
      .Attr<int64_t>("method")                                                                       \
      .Attr<double>("smooth")

XLA_FFI_DEFINE_HANDLER_SYMBOL(MarsePlantStepF64, StepHandler<ffi::F64>, MARSE_STEP_BINDING(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(MarsePlantStepF32, StepHandler<ffi::F32>, MARSE_STEP_BINDING(ffi::F32));
