// Fused CPU kernel for nerfvol.composite: fenceposts, densities and colours in, per-ray
// sums out, forward and reverse, one pass over each ray with everything in cache.
//
// Why: XLA's CPU backend cannot fuse across a cumulative sum, so the pure-JAX kernel writes
// tau, alpha, the depth moment, the prefix sum and the transmittances as whole [rays, n]
// arrays (each a fresh buffer, page-faulted in on every call) and reads each back once per
// consumer.  Here only the inputs are read and only the outputs written.
//
// What (nerfvol/composite.py is the reference; tests/test_native.py holds the two to each
// other), per ray with n intervals [t_i, t_{i+1}]:
//   delta_i = max(t_{i+1} - t_i, 0);  x_i = sigma_i delta_i  (rule "linear": the mean of the
//   end densities, and a_i = sigma_i / (sigma_i + sigma_{i+1}), 1/2 where the mean <= tiny);
//   tau_i = min(x_i, cap);  alpha_i = -expm1(-tau_i);  T_i = exp(-sum_{j<i} tau_j);
//   w_i = T_i alpha_i;  q_i = t_i alpha_i + delta_i m(x_i),  m = h (+ (1 - 2 a_i) K, linear);
//   rgb = sum_i w_i c_i  (linear: c_i = a_i color_i + (1 - a_i) color_{i+1});
//   depth = sum_i T_i q_i;  total = sum_i tau_i;  opacity = -expm1(-total);  T_n = exp(-total).
// h and K are nerfvol.numerics.depth_factor and depth_skew_factor (Taylor series below 0.25
// and 1, closed forms above), with their derivatives in the same split.
//
// Numerics: everything is computed in double (float32 inputs are widened on load); sums
// over samples are plain double sums for float32 inputs (far below float32 rounding) and
// Neumaier-compensated for float64.  T_i is the running product of exp(-tau_j) in double
// for float32 inputs (relative error <= n ulp of double) and exp of the compensated prefix
// sum for float64; either way it never rises.  exp and expm1 share one vectorised range
// reduction (x = k ln2 + r, a Taylor polynomial in r, 2^k from the exponent bits), accurate
// to a few ulp of double and exactly 0 below -708 (XLA flushes subnormals too).  Large
// output buffers are advised onto transparent huge pages (see advise_huge).
//
// Reverse (closed form): with cotangents G (rgb), gd, go, gf, gw_i, gT_i, the sums give
//   gu_j = <G, color_j>,  gw'_i = gw_i + gu_i  (linear: a_i gu_i + (1 - a_i) gu_{i+1}),
//   d alpha_i = gw'_i T_i,  d q_i = gd T_i,  d a_i = w_i (gu_i - gu_{i+1}),
//   d color_j = u_j G  (u_j = w_j a_j + w_{j-1} (1 - a_{j-1}), or w_j),
//   d tau_i = (go - gf) T_n - sum_{k>i} T_k (gT_k + gw'_k alpha_k + gd q_k)  (a suffix sum),
// and the interval terms chain these back to t and sigma.
//
// Layout: 4 rays at a time, one per lane of a vector of doubles ([sample][lane] scratch,
// filled by 4 x 4 register transposes).  Rays are split into chunks claimed from an atomic
// counter by the calling thread and by tasks on XLA's intra-op thread pool; the caller never
// waits on a task that has not claimed a chunk, so the call cannot deadlock.

#include <algorithm>
#include <atomic>
#include <cfloat>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <type_traits>
#include <vector>

#include "common.h"

namespace {

constexpr int L = 4;  // rays per block, one vector lane each
typedef double V __attribute__((vector_size(L * sizeof(double))));
typedef int64_t VI __attribute__((vector_size(L * sizeof(int64_t))));
typedef uint64_t VU __attribute__((vector_size(L * sizeof(uint64_t))));

inline V splat(double x) { return V{} + x; }
inline V vmin(V a, V b) { return a < b ? a : b; }
inline V vmax(V a, V b) { return a > b ? a : b; }
inline V vabs(V a) { return a < 0 ? -a : a; }
inline bool any(VI m) {
  int64_t r = 0;
  for (int l = 0; l < L; ++l) r |= m[l];
  return r != 0;
}
inline bool all(VI m) {
  int64_t r = -1;
  for (int l = 0; l < L; ++l) r &= m[l];
  return r != 0;
}

// sum_{j < N} c[j] x^j by Estrin's scheme (pairs, then pairs of pairs with x^2, x^4, ...):
// a short dependency chain, so neighbouring samples' polynomials overlap in the pipeline.
template <int N>
inline V poly(const double* c, V x) {
  V a[(N + 1) / 2];
  for (int j = 0; j < N / 2; ++j) a[j] = c[2 * j] + c[2 * j + 1] * x;
  if constexpr (N % 2 == 1) a[N / 2] = splat(c[N - 1]);
  V p = x * x;
  for (int m = (N + 1) / 2; m > 1; m = (m + 1) / 2, p = p * p) {
    for (int j = 0; j < m / 2; ++j) a[j] = a[2 * j] + a[2 * j + 1] * p;
    if (m % 2 == 1) a[m / 2] = a[m - 1];
  }
  return a[0];
}

// Coefficient tables, built at compile time: index j holds the coefficient of x^j.
constexpr double factorial(int j) { return j <= 1 ? 1.0 : j * factorial(j - 1); }
template <int N>
struct Table {
  double c[N] = {};
};
// e^r - 1 = sum_{j>=1} r^j / j!
constexpr Table<15> kEm1 = [] {
  Table<15> t;
  for (int j = 1; j < 15; ++j) t.c[j] = 1.0 / factorial(j);
  return t;
}();
// depth_factor h(x) = sum_{j>=1} (-1)^(j+1) j x^j / (j+1)!, and h'
constexpr Table<16> kH = [] {
  Table<16> t;
  for (int j = 1; j < 16; ++j) t.c[j] = (j % 2 ? 1 : -1) * j / factorial(j + 1);
  return t;
}();
// depth_skew_factor K(x) = sum_{j>=1} (-1)^(j-1) x^j / ((j-1)! (j+1) (j+2)), and K'
constexpr Table<20> kK = [] {
  Table<20> t;
  for (int j = 1; j < 20; ++j) t.c[j] = (j % 2 ? 1 : -1) / (factorial(j - 1) * (j + 1) * (j + 2));
  return t;
}();
template <int N>
constexpr Table<N - 1> derivative(const Table<N>& f) {
  Table<N - 1> t;
  for (int j = 0; j + 1 < N; ++j) t.c[j] = (j + 1) * f.c[j + 1];
  return t;
}
constexpr Table<15> kDH = derivative(kH);
constexpr Table<19> kDK = derivative(kK);

// e^x and e^x - 1 for x <= 0 from one range reduction; below -708: 0 and -1.
template <bool kF64>
inline void exp_expm1(V x, V& e, V& em1) {
  const VI low = x < -708.0;
  const V xc = vmax(x, splat(-708.0));
  const V shift = splat(6755399441055744.0);  // 1.5 * 2^52: adding it rounds to an integer
  V kd = xc * 1.4426950408889634 + shift;
  const VU kb = reinterpret_cast<VU&>(kd);
  kd -= shift;
  const V r = (xc - kd * 0.693147180369123816490) - kd * 1.90821492927058770002e-10;
  // Truncation below 1e-17 (double) / 2e-10 (float32 results) relative, |r| <= ln2 / 2.
  const V p = kF64 ? poly<15>(kEm1.c, r) : poly<10>(kEm1.c, r);
  const VU bits = (kb + 1023) << 52;
  const V s = reinterpret_cast<const V&>(bits);  // 2^k
  e = low ? V{} : s + s * p;
  em1 = low ? splat(-1.0) : s * p + (s - 1.0);
}

// Depth moment m(x) = h(x) (+ skew K(x)) and dm/dx, for x = sigma delta >= 0 (may be inf for
// float64 inputs), given e = exp(-min(x, cap)) and alpha = 1 - e.
// Also returns K(x) itself in kval (rule "linear": the derivative with respect to the skew).
template <bool kF64, bool kSkew, bool kDeriv>
inline void moment(V x, V e, V alpha, V skew, V& m, V& dm, V& kval) {
  // h: series below 0.25 (15 / 9 terms; nerfvol.numerics uses 14 / 8), closed form above.
  // Each branch is evaluated only where some lane needs it.
  constexpr int nh = kF64 ? 16 : 10;
  const VI small_h = x < 0.25;
  const V xs = vmin(x, splat(0.25));
  const V xl = vmin(vmax(x, splat(0.25)), splat(DBL_MAX));
  const V inv = 1.0 / xl;
  const V cutoff = x < DBL_MAX ? splat(1.0) : V{};  // d min(x, DBL_MAX) / dx
  const bool any_small = any(small_h), all_small = all(small_h);
  const V hs = any_small ? poly<nh>(kH.c, xs) : V{};
  m = all_small ? hs : small_h ? hs : (alpha - xl * e) * inv;
  if constexpr (kDeriv) {
    const V dhs = any_small ? poly<nh - 1>(kDH.c, xs) : V{};
    dm = all_small ? dhs : small_h ? dhs : (e * (1.0 + inv) - alpha * inv * inv) * cutoff;
  }
  if constexpr (kSkew) {
    constexpr int nk = kF64 ? 20 : 13;
    const VI small_k = x < 1.0;
    const V ys = vmin(x, splat(1.0));
    const V iv = small_k ? splat(1.0) : inv;  // 1 / x where the closed form is used (x >= 1)
    const bool any_k = any(small_k);
    const V kk = small_k ? (any_k ? poly<nk>(kK.c, ys) : V{})
                         : ((1.0 - 2.0 * iv) + (1.0 + 2.0 * iv) * e) * iv;
    m += skew * kk;
    kval = kk;
    if constexpr (kDeriv) {
      const V iv2 = iv * iv;
      const V dkk = small_k ? (any_k ? poly<nk - 1>(kDK.c, ys) : V{})
                            : (-iv2 + 4.0 * iv2 * iv - e * (iv + 3.0 * iv2 + 4.0 * iv2 * iv)) *
                                  cutoff;
      dm += skew * dkk;
    }
  }
}

// A running sum per lane: plain double for float32 inputs, Neumaier-compensated for float64.
template <bool kCompensated>
struct Sum {
  V s{}, c{};
  inline V get() const { return kCompensated ? s + c : s; }
  inline void add(V x) {
    if constexpr (kCompensated) {
      const V t = s + x;
      c += vabs(s) >= vabs(x) ? (s - t) + x : (x - t) + s;
      s = t;
    } else {
      s += x;
    }
  }
};

// 4 x 4 transposes in registers, rows a[l] -> columns a[i], with in-lane unpacks first so
// that only two 128-bit lane swaps are needed (doubles) or none at all (floats).
typedef float F4 __attribute__((vector_size(4 * sizeof(float))));
typedef int32_t I4 __attribute__((vector_size(4 * sizeof(int32_t))));
inline void transpose4(V a[4]) {
  const V t0 = __builtin_shuffle(a[0], a[1], VI{0, 4, 2, 6});
  const V t1 = __builtin_shuffle(a[0], a[1], VI{1, 5, 3, 7});
  const V t2 = __builtin_shuffle(a[2], a[3], VI{0, 4, 2, 6});
  const V t3 = __builtin_shuffle(a[2], a[3], VI{1, 5, 3, 7});
  a[0] = __builtin_shuffle(t0, t2, VI{0, 1, 4, 5});
  a[1] = __builtin_shuffle(t1, t3, VI{0, 1, 4, 5});
  a[2] = __builtin_shuffle(t0, t2, VI{2, 3, 6, 7});
  a[3] = __builtin_shuffle(t1, t3, VI{2, 3, 6, 7});
}
inline void transpose4(F4 a[4]) {
  const F4 t0 = __builtin_shuffle(a[0], a[1], I4{0, 4, 1, 5});
  const F4 t1 = __builtin_shuffle(a[0], a[1], I4{2, 6, 3, 7});
  const F4 t2 = __builtin_shuffle(a[2], a[3], I4{0, 4, 1, 5});
  const F4 t3 = __builtin_shuffle(a[2], a[3], I4{2, 6, 3, 7});
  a[0] = __builtin_shuffle(t0, t2, I4{0, 1, 4, 5});
  a[1] = __builtin_shuffle(t0, t2, I4{2, 3, 6, 7});
  a[2] = __builtin_shuffle(t1, t3, I4{0, 1, 4, 5});
  a[3] = __builtin_shuffle(t1, t3, I4{2, 3, 6, 7});
}

// A 4 x 4 tile of rows[l][i .. i + 4) -> columns as doubles, and back.
template <typename T>
inline void load_tile(const T* const rows[4], int64_t i, V out[4]) {
  if constexpr (std::is_same_v<T, double>) {
    for (int l = 0; l < 4; ++l) std::memcpy(&out[l], rows[l] + i, sizeof(V));
    transpose4(out);
  } else {
    F4 f[4];
    for (int l = 0; l < 4; ++l) std::memcpy(&f[l], rows[l] + i, sizeof(F4));
    transpose4(f);
    for (int k = 0; k < 4; ++k) out[k] = __builtin_convertvector(f[k], V);
  }
}
template <typename T>
inline void store_tile(T* const rows[4], int nl, int64_t i, const V in[4]) {
  if constexpr (std::is_same_v<T, double>) {
    V a[4] = {in[0], in[1], in[2], in[3]};
    transpose4(a);
    for (int l = 0; l < nl; ++l) std::memcpy(rows[l] + i, &a[l], sizeof(V));
  } else {
    F4 f[4];
    for (int k = 0; k < 4; ++k) f[k] = __builtin_convertvector(in[k], F4);
    transpose4(f);
    for (int l = 0; l < nl; ++l) std::memcpy(rows[l] + i, &f[l], sizeof(F4));
  }
}

// Rows x[ray rb + l][0, len) of the block's nl <= L rays -> xt[i] (lane l).  Lanes past nl
// repeat the last ray (computed, never stored).
template <typename T>
void gather(const T* x, int64_t rb, int nl, int64_t len, V* xt) {
  const T* rows[L];
  for (int l = 0; l < L; ++l) rows[l] = x + (rb + std::min(l, nl - 1)) * len;
  int64_t i = 0;
  for (; i + 4 <= len; i += 4) load_tile(rows, i, xt + i);
  for (; i < len; ++i)
    xt[i] = V{double(rows[0][i]), double(rows[1][i]), double(rows[2][i]), double(rows[3][i])};
}

template <typename T>
void scatter(const V* xt, int64_t rb, int nl, int64_t len, T* x) {
  T* rows[L];
  for (int l = 0; l < L; ++l) rows[l] = x + (rb + std::min(l, nl - 1)) * len;
  int64_t i = 0;
  for (; i + 4 <= len; i += 4) store_tile(rows, nl, i, xt + i);
  for (; i < len; ++i)
    for (int l = 0; l < nl; ++l) rows[l][i] = static_cast<T>(xt[i][l]);
}

// Per-lane values of a per-ray array (nl lanes used).
template <typename T>
V lanes(const T* x, int64_t rb, int nl, int64_t stride = 1, int64_t offset = 0) {
  V v{};
  for (int l = 0; l < nl; ++l) v[l] = x[(rb + l) * stride + offset];
  return v;
}

struct Params {
  int64_t rays, n, m, nc;    // m samples of sigma / colour per ray: n, or n + 1 (linear rule)
  double cap, tiny, fmax;    // max_optical_depth(dtype), finfo(dtype).tiny, finfo(dtype).max
};

// Non-finite fenceposts (reachable under jit or with validate=False), as in composite.py's
// _replace_nonfinite: each becomes its ray's largest finite fencepost (-inf: the smallest;
// NaN counts as +inf); a ray without finite fenceposts gets -fmax (and +fmax for -inf), so
// all its intervals are empty.  src[i * L + l] is the index the value was taken from (-1:
// none; -2: not replaced), for the reverse pass to route the derivative there.  Returns
// whether any lane of the block was repaired; an all-finite block costs one compare per
// sample.
bool repair_fenceposts(V* t, int64_t len, double fmax, std::vector<int64_t>& src) {
  VI bad{};
  for (int64_t i = 0; i < len; ++i) bad |= ~((t[i] - t[i]) == 0.0);
  if (!any(bad)) return false;
  src.assign(len * L, -2);
  for (int l = 0; l < L; ++l) {
    if (!bad[l]) continue;
    double hi = -fmax, lo = fmax;
    int64_t hi_i = -1, lo_i = -1;
    for (int64_t i = 0; i < len; ++i) {
      const double x = t[i][l];
      if (!std::isfinite(x)) continue;
      if (hi_i < 0 || x > hi) hi = x, hi_i = i;
      if (lo_i < 0 || x < lo) lo = x, lo_i = i;
    }
    for (int64_t i = 0; i < len; ++i) {
      const double x = t[i][l];
      if (std::isfinite(x)) continue;
      const bool neg = x == -INFINITY;
      t[i][l] = neg ? lo : hi;
      src[i * L + l] = neg ? lo_i : hi_i;
    }
  }
  return true;
}

// One block's per-interval quantities, from t [n + 1] and sigma [m] (lanes = rays).
struct Intervals {
  std::vector<V> t, s, dpos, x, e, alpha, a, mom, dmom, kval, trans;
  explicit Intervals(const Params& p)
      : t(p.n + 1), s(p.m), dpos(p.n), x(p.n), e(p.n), alpha(p.n), a(p.n), mom(p.n),
        dmom(p.n), kval(p.n), trans(p.n) {}
};

// kMoment: the depth moment (and with kDeriv its derivative).  T_i: float32 inputs take the
// running product of exp(-tau_j) in double (relative error <= n ulp of double); float64
// inputs take exp(-S_i) of the compensated prefix sum S_i.
template <typename T, bool kLinear, bool kMoment, bool kDeriv>
V intervals(const Params& p, Intervals& iv) {
  constexpr bool kF64 = std::is_same_v<T, double>;
  Sum<kF64> total;
  V running = splat(1.0);
  for (int64_t i = 0; i < p.n; ++i) {
    const V d = iv.t[i + 1] - iv.t[i];
    const V dpos = d >= 0 ? d : V{};
    V x, skew{};
    if constexpr (kLinear) {
      const V mean = 0.5 * iv.s[i] + 0.5 * iv.s[i + 1];
      const VI ok = mean > p.tiny;
      const V a = ok ? (0.5 * iv.s[i]) / (ok ? mean : splat(1.0)) : splat(0.5);
      iv.a[i] = a;
      skew = 1.0 - 2.0 * a;
      x = mean * dpos;
    } else {
      x = iv.s[i] * dpos;
    }
    const V tau = vmin(x, splat(p.cap));
    V e, em1;
    exp_expm1<kF64>(-tau, e, em1);
    iv.dpos[i] = dpos;
    iv.x[i] = x;
    iv.e[i] = e;
    iv.alpha[i] = -em1;
    if constexpr (kMoment)
      moment<kF64, kLinear, kDeriv>(x, e, -em1, skew, iv.mom[i], iv.dmom[i], iv.kval[i]);
    if constexpr (kF64) {
      iv.trans[i] = -total.get();  // exponentiated below
    } else {
      iv.trans[i] = running;
      running *= e;
      running = running < 1e-300 ? V{} : running;  // no subnormal arithmetic
    }
    total.add(tau);
  }
  if constexpr (kF64) {
    for (int64_t i = 0; i < p.n; ++i) {
      V e, em1;
      exp_expm1<kF64>(iv.trans[i], e, em1);
      iv.trans[i] = e;
    }
  }
  return total.get();
}

// Forward.  kSums: rgb, depth (medium), opacity, T_n per ray.  kFields: weights, trans.
template <typename T, bool kLinear, bool kSums, bool kFields>
void forward_rays(const Params& p, int64_t r0, int64_t r1, const T* t, const T* sigma,
                  const T* color, T* rgb, T* depth, T* opacity, T* t_final, T* t_far,
                  T* weights, T* trans) {
  constexpr bool kF64 = std::is_same_v<T, double>;
  const int64_t n = p.n, nc = p.nc, mc = p.m * p.nc;
  Intervals iv(p);
  std::vector<V> c(kSums ? mc : 0), w(kFields ? n : 0);
  std::vector<Sum<kF64>> acc(nc);
  std::vector<int64_t> src;
  for (int64_t rb = r0; rb < r1; rb += L) {
    const int nl = static_cast<int>(std::min<int64_t>(L, r1 - rb));
    gather(t, rb, nl, n + 1, iv.t.data());
    repair_fenceposts(iv.t.data(), n + 1, p.fmax, src);
    gather(sigma, rb, nl, p.m, iv.s.data());
    const V total = intervals<T, kLinear, kSums, false>(p, iv);
    if constexpr (kFields) {
      for (int64_t i = 0; i < n; ++i) w[i] = iv.trans[i] * iv.alpha[i];
      scatter(w.data(), rb, nl, n, weights);
      scatter(iv.trans.data(), rb, nl, n, trans);
    }
    if constexpr (kSums) {
      gather(color, rb, nl, mc, c.data());
      for (auto& s : acc) s = Sum<kF64>();
      Sum<kF64> dep;
      for (int64_t i = 0; i < n; ++i) {
        const V tr = iv.trans[i], wi = tr * iv.alpha[i];
        dep.add(tr * (iv.t[i] * iv.alpha[i] + iv.dpos[i] * iv.mom[i]));
        const V* ci = &c[i * nc];
        if constexpr (kLinear) {
          const V wa = wi * iv.a[i], wb = wi - wa;
          for (int64_t k = 0; k < nc; ++k) acc[k].add(wa * ci[k] + wb * ci[nc + k]);
        } else {
          for (int64_t k = 0; k < nc; ++k) acc[k].add(wi * ci[k]);
        }
      }
      for (int l = 0; l < nl; ++l) {
        const int64_t r = rb + l;
        for (int64_t k = 0; k < nc; ++k) rgb[r * nc + k] = static_cast<T>(acc[k].get()[l]);
        depth[r] = static_cast<T>(dep.get()[l]);
        opacity[r] = static_cast<T>(-std::expm1(-total[l]));
        t_final[r] = static_cast<T>(std::exp(-total[l]));
        t_far[r] = static_cast<T>(iv.t[n][l]);
      }
    }
  }
}

// Reverse: cotangents of (rgb, depth, opacity, T_n [, weights, trans]) -> d t, d sigma,
// d color.
template <typename T, bool kLinear>
void backward_rays(const Params& p, int64_t r0, int64_t r1, const T* t, const T* sigma,
                   const T* color, const T* g_rgb, const T* g_depth, const T* g_opacity,
                   const T* g_final, const T* g_far, const T* g_weights, const T* g_trans,
                   bool has_gw,
                   bool has_gt, T* d_t, T* d_sigma, T* d_color) {
  // A null output is not wanted (that input is not differentiated): not written.
  constexpr bool kF64 = std::is_same_v<T, double>;
  const int64_t n = p.n, nc = p.nc, mc = p.m * p.nc;
  Intervals iv(p);
  std::vector<V> c(mc), dc(mc), g(nc), gw_in(n), gt_in(n), dt(n + 1), ds(p.m);
  std::vector<int64_t> src;
  for (int64_t rb = r0; rb < r1; rb += L) {
    const int nl = static_cast<int>(std::min<int64_t>(L, r1 - rb));
    gather(t, rb, nl, n + 1, iv.t.data());
    const bool repaired = repair_fenceposts(iv.t.data(), n + 1, p.fmax, src);
    gather(sigma, rb, nl, p.m, iv.s.data());
    gather(color, rb, nl, mc, c.data());
    if (has_gw) gather(g_weights, rb, nl, n, gw_in.data());
    if (has_gt) gather(g_trans, rb, nl, n, gt_in.data());
    const V total = intervals<T, kLinear, true, true>(p, iv);
    V t_n;
    for (int l = 0; l < L; ++l) t_n[l] = std::exp(-total[l]);
    for (int64_t k = 0; k < nc; ++k) g[k] = lanes(g_rgb, rb, nl, nc, k);
    const V gd = lanes(g_depth, rb, nl);
    const V base = (lanes(g_opacity, rb, nl) - lanes(g_final, rb, nl)) * t_n;
    auto dot = [&](int64_t j) {  // <G, color_j> per lane
      V s{};
      for (int64_t k = 0; k < nc; ++k) s += g[k] * c[j * nc + k];
      return s;
    };
    for (auto& v : dt) v = V{};
    for (auto& v : ds) v = V{};
    V gu_next{};
    if constexpr (kLinear) {  // the last fencepost colour: u_n = w_{n-1} (1 - a_{n-1})
      const V u = iv.trans[n - 1] * iv.alpha[n - 1] * (1.0 - iv.a[n - 1]);
      for (int64_t k = 0; k < nc; ++k) dc[n * nc + k] = u * g[k];
      gu_next = dot(n);
    }
    Sum<kF64> suffix;
    for (int64_t i = n - 1; i >= 0; --i) {
      const V tr = iv.trans[i], alpha = iv.alpha[i], w = tr * alpha, gu = dot(i);
      const V t0 = iv.t[i], dpos = iv.dpos[i], mom = iv.mom[i];
      const V q = t0 * alpha + dpos * mom;
      V gw = has_gw ? gw_in[i] : V{}, u = w, d_a{};
      if constexpr (kLinear) {
        const V a = iv.a[i];
        gw += a * gu + (1.0 - a) * gu_next;
        d_a = w * (gu - gu_next);
        u = w * a + (i > 0 ? iv.trans[i - 1] * iv.alpha[i - 1] * (1.0 - iv.a[i - 1]) : V{});
        gu_next = gu;
      } else {
        gw += gu;
      }
      for (int64_t k = 0; k < nc; ++k) dc[i * nc + k] = u * g[k];
      // Cotangents of tau_i (through T_{k>i} and T_n), alpha_i and q_i.
      const V d_tau = base + suffix.get();
      suffix.add(-tr * ((has_gt ? gt_in[i] : V{}) + gw * alpha + gd * q));
      const V d_alpha = gw * tr + gd * tr * t0;  // q_i = t_i alpha_i + ...
      const V d_q = gd * tr;
      // Interval terms: x = (sigma or mean) delta, tau = min(x, cap), alpha(tau), m(x).
      const V d_x = (iv.x[i] < p.cap ? d_tau + d_alpha * iv.e[i] : V{}) + d_q * dpos * iv.dmom[i];
      V d_dpos = d_q * mom;
      if constexpr (kLinear) {
        const V mean = 0.5 * iv.s[i] + 0.5 * iv.s[i + 1];
        V d_mean = d_x * dpos;
        d_dpos += d_x * mean;
        const V d_aa = d_a - 2.0 * d_q * dpos * iv.kval[i];  // m = h + (1 - 2a) K
        const VI ok = mean > p.tiny;
        const V safe = ok ? mean : splat(1.0);
        const V a = iv.a[i];
        // a = (s_i / 2) / mean:  d s_i += d_a / (2 mean),  d mean -= d_a a / mean.
        ds[i] += ok ? d_aa * 0.5 / safe : V{};
        d_mean -= ok ? d_aa * a / safe : V{};
        ds[i] += 0.5 * d_mean;
        ds[i + 1] += 0.5 * d_mean;
      } else {
        ds[i] += d_x * dpos;
        d_dpos += d_x * iv.s[i];
      }
      if (d_t) {
        const V d_delta = iv.t[i + 1] - t0 >= 0 ? d_dpos : V{};
        dt[i + 1] += d_delta;
        dt[i] += d_q * alpha - d_delta;
      }
    }
    dt[n] += lanes(g_far, rb, nl);
    if (repaired && d_t) {  // a replaced fencepost's derivative belongs to the one it copies
      for (int64_t i = 0; i <= n; ++i)
        for (int l = 0; l < L; ++l) {
          const int64_t j = src[i * L + l];
          if (j >= 0) dt[j][l] += dt[i][l];
          if (j != -2) dt[i][l] = 0.0;
        }
    }
    if (d_t) scatter(dt.data(), rb, nl, n + 1, d_t);
    if (d_sigma) scatter(ds.data(), rb, nl, p.m, d_sigma);
    if (d_color) scatter(dc.data(), rb, nl, mc, d_color);
  }
}

// Run body(r0, r1) over [0, rays) on the caller and the intra-op pool, in chunks of about
// 8192 samples (a multiple of the 4-ray blocks).
template <typename Body>
void parallel_rays(ffi::ThreadPool& pool, int64_t rays, int64_t samples_per_ray, Body body) {
  const int64_t per_chunk =
      std::max<int64_t>(L, (8192 / std::max<int64_t>(1, samples_per_ray)) / L * L);
  parallel_chunks(pool, rays, per_chunk, body);
}

// t [..., n + 1], sigma [..., m], color [..., m, C]: any leading axes (vmap adds its own).
Params params_of(const ffi::AnyBuffer& t, const ffi::AnyBuffer& sigma,
                 const ffi::AnyBuffer& color, double cap, double tiny, double fmax) {
  auto td = t.dimensions();
  auto sd = sigma.dimensions();
  auto cd = color.dimensions();
  int64_t rays = 1;
  for (size_t k = 0; k + 1 < td.size(); ++k) rays *= td[k];
  return Params{rays, td[td.size() - 1] - 1, sd[sd.size() - 1], cd[cd.size() - 1], cap, tiny,
                fmax};
}

template <bool kLinear>
ffi::Error Sums(ffi::ThreadPool pool, ffi::AnyBuffer t, ffi::AnyBuffer sigma,
                ffi::AnyBuffer color, ffi::Result<ffi::AnyBuffer> rgb,
                ffi::Result<ffi::AnyBuffer> depth, ffi::Result<ffi::AnyBuffer> opacity,
                ffi::Result<ffi::AnyBuffer> t_final, ffi::Result<ffi::AnyBuffer> t_far,
                double cap, double tiny, double fmax) {
  const Params p = params_of(t, sigma, color, cap, tiny, fmax);
  return by_dtype(t.element_type(), [&](auto tag) {
    using T = decltype(tag);
    parallel_rays(pool, p.rays, p.n, [&](int64_t r0, int64_t r1) {
      forward_rays<T, kLinear, true, false>(p, r0, r1, in<T>(t), in<T>(sigma), in<T>(color),
                                            out<T>(rgb), out<T>(depth), out<T>(opacity),
                                            out<T>(t_final), out<T>(t_far), nullptr, nullptr);
    });
  });
}

template <bool kLinear>
ffi::Error Fields(ffi::ThreadPool pool, ffi::AnyBuffer t, ffi::AnyBuffer sigma,
                  ffi::Result<ffi::AnyBuffer> weights, ffi::Result<ffi::AnyBuffer> trans,
                  double cap, double tiny, double fmax) {
  const Params p = params_of(t, sigma, sigma, cap, tiny, fmax);  // (no colour read)
  advise_huge(weights);
  advise_huge(trans);
  return by_dtype(t.element_type(), [&](auto tag) {
    using T = decltype(tag);
    parallel_rays(pool, p.rays, p.n, [&](int64_t r0, int64_t r1) {
      forward_rays<T, kLinear, false, true>(p, r0, r1, in<T>(t), in<T>(sigma), nullptr,
                                            nullptr, nullptr, nullptr, nullptr, nullptr,
                                            out<T>(weights), out<T>(trans));
    });
  });
}

template <bool kLinear>
ffi::Error Backward(ffi::ThreadPool pool, ffi::AnyBuffer t, ffi::AnyBuffer sigma,
                    ffi::AnyBuffer color, ffi::AnyBuffer g_rgb, ffi::AnyBuffer g_depth,
                    ffi::AnyBuffer g_opacity, ffi::AnyBuffer g_final, ffi::AnyBuffer g_far,
                    ffi::AnyBuffer g_weights,
                    ffi::AnyBuffer g_trans, ffi::Result<ffi::AnyBuffer> d_t,
                    ffi::Result<ffi::AnyBuffer> d_sigma, ffi::Result<ffi::AnyBuffer> d_color,
                    double cap, double tiny, double fmax, bool has_gw, bool has_gt,
                    bool need_dt,
                    bool need_ds, bool need_dc) {
  const Params p = params_of(t, sigma, color, cap, tiny, fmax);
  for (auto* r : {&d_t, &d_sigma, &d_color}) advise_huge(*r);
  return by_dtype(t.element_type(), [&](auto tag) {
    using T = decltype(tag);
    parallel_rays(pool, p.rays, p.n, [&](int64_t r0, int64_t r1) {
      backward_rays<T, kLinear>(p, r0, r1, in<T>(t), in<T>(sigma), in<T>(color), in<T>(g_rgb),
                                in<T>(g_depth), in<T>(g_opacity), in<T>(g_final),
                                in<T>(g_far), in<T>(g_weights), in<T>(g_trans), has_gw, has_gt,
                                need_dt ? out<T>(d_t) : nullptr,
                                need_ds ? out<T>(d_sigma) : nullptr,
                                need_dc ? out<T>(d_color) : nullptr);
    });
  });
}

}  // namespace

#define NERFVOL_SUMS(name, linear)                                                       \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, Sums<linear>,                                      \
                                ffi::Ffi::Bind()                                         \
                                    .Ctx<ffi::ThreadPool>()                              \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Attr<double>("cap")                                 \
                                    .Attr<double>("tiny")                                \
                                    .Attr<double>("fmax"));

#define NERFVOL_FIELDS(name, linear)                                                     \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, Fields<linear>,                                    \
                                ffi::Ffi::Bind()                                         \
                                    .Ctx<ffi::ThreadPool>()                              \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Attr<double>("cap")                                 \
                                    .Attr<double>("tiny")                                \
                                    .Attr<double>("fmax"));

#define NERFVOL_BACKWARD(name, linear)                                                   \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, Backward<linear>,                                  \
                                ffi::Ffi::Bind()                                         \
                                    .Ctx<ffi::ThreadPool>()                              \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Arg<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Ret<ffi::AnyBuffer>()                               \
                                    .Attr<double>("cap")                                 \
                                    .Attr<double>("tiny")                                \
                                    .Attr<double>("fmax")                                \
                                    .Attr<bool>("has_gw")                                \
                                    .Attr<bool>("has_gt")                                \
                                    .Attr<bool>("need_dt")                               \
                                    .Attr<bool>("need_ds")                               \
                                    .Attr<bool>("need_dc"));

NERFVOL_SUMS(NerfvolCompositeSums, false)
NERFVOL_SUMS(NerfvolCompositeSumsLinear, true)
NERFVOL_FIELDS(NerfvolCompositeFields, false)
NERFVOL_FIELDS(NerfvolCompositeFieldsLinear, true)
NERFVOL_BACKWARD(NerfvolCompositeBackward, false)
NERFVOL_BACKWARD(NerfvolCompositeBackwardLinear, true)
