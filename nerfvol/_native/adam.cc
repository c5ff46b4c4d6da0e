// Adam on an embedding table in one pass, in place (nerfvol/optim.py).
//
// optax's Adam followed by apply_updates is, for XLA's CPU backend, three or more fused loops
// over the table: the first moment, the second moment, then the parameter from both, each
// reading the gradient or the new moments back from memory.  A grid field's tables are large
// (16 levels of 2^19 rows: 40 MB an array) and a step's update is memory traffic, so here each
// element is read once (gradient, parameter, both moments) and written once (parameter, both
// moments), the moments and the parameter updated in the buffers XLA passes in (aliased to
// the results: with the training state donated, no copy).
//
// Per element, in optax's order of operations (`scale_by_adam`, `scale_by_learning_rate`,
// `apply_updates`, eps_root = 0):
//   g' = g * clip                          (the global-norm clipping factor, 1 when off)
//   m  = (1 - b1) g' + b1 m ;  v = (1 - b2) g'^2 + b2 v
//   p  = p + step * (m / bc1) / (sqrt(v / bc2) + eps)
// with step = -learning rate, bc1 = 1 - b1^t and bc2 = 1 - b2^t computed by the caller exactly
// as optax computes them (scalars: a 4-vector [clip, step, bc1, bc2] in the table's dtype).

#include <cmath>

#include "common.h"

namespace {

template <typename T>
void adam_range(int64_t i0, int64_t i1, const T* g, const T* s, double b1, double b2, double eps,
                T* p, T* m, T* v) {
  const T clip = s[0], step = s[1], bc1 = s[2], bc2 = s[3];
  const T c1 = static_cast<T>(1.0 - b1), d1 = static_cast<T>(b1);
  const T c2 = static_cast<T>(1.0 - b2), d2 = static_cast<T>(b2);
  const T e = static_cast<T>(eps);
  for (int64_t i = i0; i < i1; ++i) {
    const T gi = g[i] * clip;
    const T mi = c1 * gi + d1 * m[i];
    const T vi = c2 * (gi * gi) + d2 * v[i];
    m[i] = mi;
    v[i] = vi;
    p[i] = p[i] + step * ((mi / bc1) / (std::sqrt(vi / bc2) + e));
  }
}

ffi::Error Adam(ffi::ThreadPool pool, ffi::AnyBuffer p_in, ffi::AnyBuffer m_in,
                ffi::AnyBuffer v_in, ffi::AnyBuffer g, ffi::AnyBuffer scalars,
                ffi::Result<ffi::AnyBuffer> p, ffi::Result<ffi::AnyBuffer> m,
                ffi::Result<ffi::AnyBuffer> v, double b1, double b2, double eps) {
  const int64_t n = static_cast<int64_t>(g.element_count());
  if (p_in.element_count() != g.element_count() || m_in.element_count() != g.element_count() ||
      v_in.element_count() != g.element_count() || scalars.element_count() != 4)
    return ffi::Error::InvalidArgument("nerfvol adam: p, m, v, g of one size and 4 scalars");
  for (auto t : {p_in.element_type(), m_in.element_type(), v_in.element_type(),
                 scalars.element_type()})
    if (t != g.element_type()) return ffi::Error::InvalidArgument("nerfvol adam: one dtype");
  return by_dtype(g.element_type(), [&](auto tag) {
    using T = decltype(tag);
    T *pp = out<T>(p), *mp = out<T>(m), *vp = out<T>(v);
    // Not aliased (the caller kept its state): start from a copy of the inputs.
    if (pp != in<T>(p_in)) std::copy_n(in<T>(p_in), n, pp);
    if (mp != in<T>(m_in)) std::copy_n(in<T>(m_in), n, mp);
    if (vp != in<T>(v_in)) std::copy_n(in<T>(v_in), n, vp);
    const T* gp = in<T>(g);
    const T* sp = in<T>(scalars);
    // 64 Ki elements a chunk: a few hundred chunks for a large table, balanced dynamically.
    parallel_chunks(pool, n, int64_t{1} << 16, [&](int64_t i0, int64_t i1) {
      adam_range<T>(i0, i1, gp, sp, b1, b2, eps, pp, mp, vp);
    });
  });
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(NerfvolAdam, Adam,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<double>("b1")
                                  .Attr<double>("b2")
                                  .Attr<double>("eps"));
