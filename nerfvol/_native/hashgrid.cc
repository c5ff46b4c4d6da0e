// Fused CPU kernel for nerfvol.encoding.hashgrid_encode: positions and the one table in,
// features out, forward and reverse, every level in one pass over the points.
//
// Why: XLA's CPU backend runs the pure-JAX encoding as separate whole-array passes (cell
// corners [P, L, 8, 3], rows, weights, a gather [P, L, 8, F], a batched dot), and its
// reverse as a scatter-add into the table, which dominates the training step and grows with
// the level count (benchmarks/hashgrid.json).  Here a point's cell, rows and weights live in
// registers; only x, the table and the features are read or written.
//
// What (nerfvol/encoding.py is the reference; tests/test_native_hashgrid.py holds the two to
// each other), per point x [3] and level l with N = res[l] cells per axis:
//   v = (x + 1) / 2;  u = clamp(v, 0, 1);  p = u N;  i = clamp(floor(p), 0, N - 1);  f = p - i;
//   corner c = (c0, c1, c2) in {0,1}^3: w_c = prod_a (c_a ? f_a : 1 - f_a);
//   row_c = offsets[l] + (dense[l] ? i0 + (N+1) (i1 + (N+1) i2)            (corner i + c)
//                                  : (i0 * 1 ^ i1 * 2654435761 ^ i2 * 805459861) & (T - 1));
//   out[l F + k] = sum_c w_c table[row_c, k].
// Arithmetic is in the input's precision, in the reference's order, so that the features
// agree to rounding (the corner sums' order may differ).
//
// Reverse, with cotangents G [L F]:
//   d table[row_c, k] += w_c G[l F + k];
//   d x_a += s_a N sum_c (sum_k G[l F + k] table[row_c, k]) d w_c / d f_a,
// s_a the clamp's slope times 1/2: 1/2 inside the box, 1/4 on its faces (jnp.clip is
// maximum then minimum, whose derivative at a tie is 1/2), 0 outside.
//
// No atomics.  Two ways to accumulate the table gradient, chosen by the `strategy`
// attribute (scripts/bench_hashgrid.py measures both):
//   0 (levels): the levels' rows are disjoint, so each task owns a group of levels and runs
//     over every point, scattering into its own rows only; d x is summed over the groups
//     from one small double buffer per group.
//   1 (partial tables): each task takes a range of points and scatters into a private
//     zeroed copy of the table (the first task into the output), reduced once at the end.
//   2 (auto): partial tables for tables up to 1 MiB, else levels (the faster of the two in
//     scripts/bench_hashgrid.py on a 2-core machine).

#include <cmath>
#include <cstring>
#include <vector>

#include "common.h"

namespace {

struct Grid {
  int64_t points, levels, features, rows;
  const int64_t* res;
  const int64_t* offsets;
  const int64_t* dense;
  uint32_t mask;
  int64_t level_rows(int64_t l) const {
    return (l + 1 < levels ? offsets[l + 1] : rows) - offsets[l];
  }
};

// One point's cell at one level: its 8 corner rows and weights, and per axis the two
// weight factors (1 - f, f) and d f / d x.
template <typename T>
struct Cell {
  int64_t row[8];
  T w[8];
  T fac[3][2];
  T slope[3];
};

template <typename T, bool kSlope>
inline void locate(const Grid& g, int64_t l, const T* x, Cell<T>& c) {
  const int64_t n = g.res[l];
  const T nf = static_cast<T>(n);
  int64_t i[3];
  for (int a = 0; a < 3; ++a) {
    const T v = (x[a] + T(1)) * T(0.5);
    const T u = std::min(std::max(v, T(0)), T(1));
    const T p = u * nf;
    const T fl = std::floor(p);
    i[a] = fl >= nf ? n - 1 : (fl >= T(0) ? static_cast<int64_t>(fl) : 0);  // NaN: 0
    const T f = p - static_cast<T>(i[a]);
    c.fac[a][0] = T(1) - f;
    c.fac[a][1] = f;
    if constexpr (kSlope) {
      const T tie = (v > T(0) && v < T(1)) ? T(1) : ((v == T(0) || v == T(1)) ? T(0.5) : T(0));
      c.slope[a] = tie * T(0.5) * nf;
    }
  }
  const int64_t base = g.offsets[l];
  if (g.dense[l]) {
    const int64_t side = n + 1;
    for (int k = 0; k < 8; ++k) {
      const int64_t a = i[0] + (k & 1), b = i[1] + ((k >> 1) & 1), d = i[2] + ((k >> 2) & 1);
      c.row[k] = base + a + side * (b + side * d);
    }
  } else {
    for (int k = 0; k < 8; ++k) {
      const uint32_t a = static_cast<uint32_t>(i[0] + (k & 1));
      const uint32_t b = static_cast<uint32_t>(i[1] + ((k >> 1) & 1));
      const uint32_t d = static_cast<uint32_t>(i[2] + ((k >> 2) & 1));
      c.row[k] = base + ((a ^ (b * 2654435761u) ^ (d * 805459861u)) & g.mask);
    }
  }
  for (int k = 0; k < 8; ++k)
    c.w[k] = c.fac[0][k & 1] * c.fac[1][(k >> 1) & 1] * c.fac[2][(k >> 2) & 1];
}

// F known at compile time for the common widths (the corner loops unroll), else F = 0: read
// from the grid.
template <int kF>
inline int64_t width(const Grid& g) {
  return kF > 0 ? kF : g.features;
}

// Visit the points [p0, p1) at level l, each point's cell located kAhead points before its
// visit and its rows in `a` (and `b`, if not null) prefetched then: the gathers (or the
// scatter's reads) of several points are in flight at once instead of one after another.
constexpr int kAhead = 8;  // a power of two
template <typename T, bool kSlope, bool kWrite, typename Visit>
inline void for_cells(const Grid& g, int64_t l, int64_t p0, int64_t p1, const T* x,
                      const T* a, const T* b, int64_t F, Visit visit) {
  Cell<T> ring[kAhead];
  const int64_t n = p1 - p0;
  auto load = [&](int64_t q) {
    Cell<T>& c = ring[q % kAhead];
    locate<T, kSlope>(g, l, x + 3 * (p0 + q), c);
    for (int j = 0; j < 8; ++j) {
      __builtin_prefetch(a + c.row[j] * F, kWrite, 3);
      if (b) __builtin_prefetch(b + c.row[j] * F, 0, 3);
    }
  };
  for (int64_t q = 0; q < std::min<int64_t>(kAhead, n); ++q) load(q);
  for (int64_t q = 0; q < n; ++q) {
    visit(p0 + q, ring[q % kAhead]);
    if (q + kAhead < n) load(q + kAhead);
  }
}

template <typename T, int kF>
void forward_points(const Grid& g, int64_t p0, int64_t p1, const T* x, const T* table, T* out) {
  const int64_t F = width<kF>(g), LF = g.levels * F;
  for (int64_t l = 0; l < g.levels; ++l)  // level-major: one level's rows stay in cache
    for_cells<T, false, false>(g, l, p0, p1, x, table, nullptr, F, [&](int64_t p, auto& c) {
      T* o = out + p * LF + l * F;
      if constexpr (kF > 0) {  // the sums in registers
        T acc[kF] = {};
        for (int j = 0; j < 8; ++j)
          for (int k = 0; k < kF; ++k) acc[k] += c.w[j] * table[c.row[j] * kF + k];
        for (int k = 0; k < kF; ++k) o[k] = acc[k];
      } else {
        for (int64_t k = 0; k < F; ++k) o[k] = T(0);
        for (int j = 0; j < 8; ++j)
          for (int64_t k = 0; k < F; ++k) o[k] += c.w[j] * table[c.row[j] * F + k];
      }
    });
}

// Points [p0, p1) at level l: scatter w G into d_table (kTable) and add d x into dx (kDx).
template <typename T, int kF, bool kTable, bool kDx>
inline void backward_points(const Grid& g, int64_t l, int64_t p0, int64_t p1, const T* x,
                            const T* table, const T* gout, T* dtable, double* dx) {
  const int64_t F = width<kF>(g), LF = g.levels * F;
  const T* first = kTable ? dtable : table;
  const T* second = kTable && kDx ? table : nullptr;
  for_cells<T, kDx, kTable>(g, l, p0, p1, x, first, second, F, [&](int64_t p, auto& c) {
    const T* gp = gout + p * LF + l * F;
    if constexpr (kTable)
      for (int j = 0; j < 8; ++j) {
        T* r = dtable + c.row[j] * F;
        for (int64_t k = 0; k < F; ++k) r[k] += c.w[j] * gp[k];
      }
    if constexpr (kDx) {
      T dot[8];
      for (int j = 0; j < 8; ++j) {
        const T* r = table + c.row[j] * F;
        T s = T(0);
        for (int64_t k = 0; k < F; ++k) s += gp[k] * r[k];
        dot[j] = s;
      }
      for (int a = 0; a < 3; ++a) {
        const int b0 = (a + 1) % 3, b1 = (a + 2) % 3;
        T d = T(0);
        for (int j = 0; j < 8; ++j) {
          const T other = c.fac[b0][(j >> b0) & 1] * c.fac[b1][(j >> b1) & 1];
          d += ((j >> a) & 1 ? dot[j] : -dot[j]) * other;
        }
        dx[3 * p + a] += static_cast<double>(d * c.slope[a]);
      }
    }
  });
}

template <typename T, int kF, bool kTable, bool kDx>
void backward(ffi::ThreadPool& pool, const Grid& g, int64_t strategy, const T* x,
              const T* table, const T* gout, T* dtable, T* dx) {
  const int64_t F = width<kF>(g);
  const int64_t threads = std::max<int64_t>(1, pool.num_threads() + 1);
  if (strategy == 2)  // auto: partial tables while a copy per thread is cheap to zero and add
    strategy = sizeof(T) * g.rows * F <= (size_t{1} << 20) ? 1 : 0;
  if (strategy == 0 || !kTable) {
    // Levels: tasks own disjoint row ranges; d x per group of levels, summed after.  Without
    // d x, one level a chunk (claimed dynamically: balanced); with it, one group per thread
    // (one d x buffer each).
    const int64_t groups = kDx ? std::min<int64_t>(g.levels, threads) : g.levels;
    const int64_t per = (g.levels + groups - 1) / groups;
    std::vector<double> part(kDx ? static_cast<size_t>(groups * 3 * g.points) : 0, 0.0);
    parallel_chunks(pool, g.levels, per, [&](int64_t l0, int64_t l1) {
      double* mine = kDx ? part.data() + (l0 / per) * 3 * g.points : nullptr;
      if constexpr (kTable)
        for (int64_t l = l0; l < l1; ++l)
          std::memset(dtable + g.offsets[l] * F, 0, sizeof(T) * g.level_rows(l) * F);
      // Points in blocks, the group's levels inside: a block's cotangents (strided by L F)
      // stay in cache while its levels are visited.
      constexpr int64_t kBlock = 2048;
      for (int64_t q0 = 0; q0 < g.points; q0 += kBlock)
        for (int64_t l = l0; l < l1; ++l)
          backward_points<T, kF, kTable, kDx>(g, l, q0, std::min(g.points, q0 + kBlock), x,
                                              table, gout, dtable, mine);
    });
    if constexpr (kDx) {
      const int64_t used = (g.levels + per - 1) / per;
      for (int64_t i = 0; i < 3 * g.points; ++i) {
        double s = 0.0;
        for (int64_t q = 0; q < used; ++q) s += part[q * 3 * g.points + i];
        dx[i] = static_cast<T>(s);
      }
    }
    return;
  }
  // Partial tables: tasks own ranges of points and a private table each (task 0: d_table).
  const int64_t size = g.rows * F;
  const int64_t per = std::max<int64_t>(1, (g.points + threads - 1) / threads);
  const int64_t chunks = (g.points + per - 1) / per;
  std::vector<std::unique_ptr<T[]>> copies(static_cast<size_t>(std::max<int64_t>(0, chunks - 1)));
  std::vector<double> dxd(kDx ? static_cast<size_t>(3 * g.points) : 0, 0.0);
  parallel_chunks(pool, g.points, per, [&](int64_t p0, int64_t p1) {
    const int64_t q = p0 / per;
    T* mine = dtable;
    if (q > 0) {
      copies[q - 1].reset(new T[size]);
      mine = copies[q - 1].get();
    }
    std::memset(mine, 0, sizeof(T) * size);
    for (int64_t l = 0; l < g.levels; ++l)
      backward_points<T, kF, true, kDx>(g, l, p0, p1, x, table, gout, mine, dxd.data());
  });
  if (chunks > 1) {
    const int64_t block = 1 << 16;
    parallel_chunks(pool, size, block, [&](int64_t i0, int64_t i1) {
      for (auto& copy : copies)
        for (int64_t i = i0; i < i1; ++i) dtable[i] += copy[i];
    });
  }
  if constexpr (kDx)
    for (int64_t i = 0; i < 3 * g.points; ++i) dx[i] = static_cast<T>(dxd[i]);
}

Grid grid_of(const ffi::AnyBuffer& x, const ffi::AnyBuffer& table, ffi::Span<const int64_t> res,
             ffi::Span<const int64_t> offsets, ffi::Span<const int64_t> dense,
             int64_t log2_table_size) {
  auto xd = x.dimensions();
  auto td = table.dimensions();
  int64_t points = 1;
  for (size_t k = 0; k + 1 < xd.size(); ++k) points *= xd[k];
  return Grid{points,        static_cast<int64_t>(res.size()),
              td[1],         td[0],
              res.begin(),   offsets.begin(),
              dense.begin(), static_cast<uint32_t>((uint64_t{1} << log2_table_size) - 1)};
}

// fn(kF-tagged) for F = 1, 2, 4, 8 compiled with F known, else generic.
template <typename Fn>
void by_width(int64_t F, Fn fn) {
  switch (F) {
    case 1: fn(std::integral_constant<int, 1>{}); break;
    case 2: fn(std::integral_constant<int, 2>{}); break;
    case 4: fn(std::integral_constant<int, 4>{}); break;
    case 8: fn(std::integral_constant<int, 8>{}); break;
    default: fn(std::integral_constant<int, 0>{}); break;
  }
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::AnyBuffer x, ffi::AnyBuffer table,
                   ffi::Result<ffi::AnyBuffer> feats, ffi::Span<const int64_t> res,
                   ffi::Span<const int64_t> offsets, ffi::Span<const int64_t> dense,
                   int64_t log2_table_size) {
  const Grid g = grid_of(x, table, res, offsets, dense, log2_table_size);
  advise_huge(feats);
  return by_dtype(x.element_type(), [&](auto tag) {
    using T = decltype(tag);
    by_width(g.features, [&](auto kf) {
      constexpr int kF = decltype(kf)::value;
      parallel_chunks(pool, g.points, 1024, [&](int64_t p0, int64_t p1) {
        forward_points<T, kF>(g, p0, p1, in<T>(x), in<T>(table), out<T>(feats));
      });
    });
  });
}

ffi::Error Backward(ffi::ThreadPool pool, ffi::AnyBuffer x, ffi::AnyBuffer table,
                    ffi::AnyBuffer g_feats, ffi::Result<ffi::AnyBuffer> d_table,
                    ffi::Result<ffi::AnyBuffer> d_x, ffi::Span<const int64_t> res,
                    ffi::Span<const int64_t> offsets, ffi::Span<const int64_t> dense,
                    int64_t log2_table_size, bool need_dt, bool need_dx, int64_t strategy) {
  const Grid g = grid_of(x, table, res, offsets, dense, log2_table_size);
  if (need_dt) advise_huge(d_table);
  return by_dtype(x.element_type(), [&](auto tag) {
    using T = decltype(tag);
    const T *xp = in<T>(x), *tp = in<T>(table), *gp = in<T>(g_feats);
    T* dt = need_dt ? out<T>(d_table) : nullptr;
    T* dx = need_dx ? out<T>(d_x) : nullptr;
    by_width(g.features, [&](auto kf) {
      constexpr int kF = decltype(kf)::value;
      if (need_dt && need_dx) backward<T, kF, true, true>(pool, g, strategy, xp, tp, gp, dt, dx);
      if (need_dt && !need_dx) backward<T, kF, true, false>(pool, g, strategy, xp, tp, gp, dt, dx);
      if (!need_dt && need_dx) backward<T, kF, false, true>(pool, g, strategy, xp, tp, gp, dt, dx);
    });
  });
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(NerfvolHashgridForward, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<ffi::Span<const int64_t>>("res")
                                  .Attr<ffi::Span<const int64_t>>("offsets")
                                  .Attr<ffi::Span<const int64_t>>("dense")
                                  .Attr<int64_t>("log2_table_size"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(NerfvolHashgridBackward, Backward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<ffi::Span<const int64_t>>("res")
                                  .Attr<ffi::Span<const int64_t>>("offsets")
                                  .Attr<ffi::Span<const int64_t>>("dense")
                                  .Attr<int64_t>("log2_table_size")
                                  .Attr<bool>("need_dt")
                                  .Attr<bool>("need_dx")
                                  .Attr<int64_t>("strategy"));
