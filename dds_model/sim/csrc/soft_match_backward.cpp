// Backward of the fused soft block matcher (soft_match.cpp): the gradients of the local soft-argmax disparity and of
// the peak ZNCC with respect to every input of the cost volume, recomputing each tile's costs instead of storing them.
//
// Forward, per pixel (matching_torch.soft_argmax): costs C_k = (cross_k - mc mo_k) / sqrt(vc vo_k + eps), cross_k the
// block mean of I_c x (reference shifted by candidate k); located peak l = sum_k u_k d_k, u = softmax(B C) (B =
// LOCATE_BETA); disparity d = sum_k w_k d_k, w = softmax(beta C_k - g (d_k - l)^2) (g = 1 / (2 window^2)); peak P =
// max_k C_k.
// Backward, with the upstream gradients a = dL/dd, p = dL/dP:
//   dL/dC_k = a [beta w_k (d_k - d) + 2 g Var_w(d) B u_k (d_k - l)] + p [k = argmax],   dL/dbeta = a sum_k w_k (d_k - d) C_k,
// then through the ZNCC to cross_k, mc, vc, mo_k, vo_k, and through the block mean (its adjoint: the same window sums
// over the zero-padded gradient) to the padded I_c and references. Per tile, as the forward: the costs into a buffer
// that stays in cache, then the softmaxes' statistics per group of pixels, then candidate by candidate the gradients,
// skipping the candidates whose weights are all below e^-SKIP of their pixels' largest (exactly what the forward skips).
// The tiles are dealt into one run per thread (for_each_tile_run); each run accumulates into its own arrays (tiles'
// halos overlap), summed at the end in run order: the gradients are the same from call to call.

#include <memory>
#include <tuple>

#include "soft_match.h"

namespace {

using namespace dds;

template <typename T>
struct Grads {
  const T *g_disp, *g_peak;         // (B, H, W) upstream gradients
  T *irp, *refp, *mc, *vc, *mo, *vo;  // outputs, shaped as the inputs, accumulated
};

// One run's gradient arrays: the outputs themselves for run 0, zeroed copies for the others.
template <typename T>
struct Accumulator {
  std::vector<T> own;
  T *irp, *refp, *mc, *vc, *mo, *vo;
  double beta = 0;
};

template <typename T>
struct BackwardState {
  Workspace<T> ws;
  Buffer<T> grad, gd, gp, pad, hsum, box, part, next;
  std::vector<uint8_t> active;
  Accumulator<T> *acc;
  BackwardState(int64_t k, int block, Accumulator<T> *a)
      : ws(k, block),
        grad(k * Workspace<T>::px),
        gd(Workspace<T>::px),
        gp(Workspace<T>::px),
        pad((TILE_H + 2 * block) * (TILE_W + 2 * block)),
        hsum((TILE_H + 2 * block) * (TILE_W + block)),
        box((TILE_H + block) * (TILE_W + block)),
        part((TILE_H + 2 * block) * (TILE_W + 2 * block)),
        next((TILE_H + 2 * block) * (TILE_W + 2 * block)),
        active(k),
        acc(a) {}
};

template <typename T>
inline void store(T *x, Vec<T> v) {
  std::memcpy(x, &v, sizeof(v));
}

// dL/dC_k of every candidate and pixel of the tile into st.grad[k], st.active[k] = whether any is nonzero; adds the
// tile's share of dL/dbeta. The softmaxes are recomputed as tile_softargmax computes them (same skips and ranges).
template <typename T>
void tile_cost_grads(const Problem<T> &p, int64_t px, BackwardState<T> &st) {
  using V = Vec<T>;
  const int64_t stride = padded(px);
  const T beta = p.beta, locate_beta = p.locate_beta, gauss = p.gauss, skip = static_cast<T>(SKIP);
  const T *__restrict cand = p.cand;
  Workspace<T> &ws = st.ws;
  std::fill(st.active.begin(), st.active.end(), uint8_t{0});
  for (int64_t q0 = 0; q0 < stride; q0 += GROUP) {
    const SoftStats<T> sm = soft_stats(p, ws, q0, stride);
    const V a = load(st.gd.data() + q0), loc = sm.loc, top = sm.top, top_u = locate_beta * sm.best;
    const int64_t k_lo = sm.k_lo, k_hi = sm.k_hi;
    const T *cost = ws.cost.data() + q0;
    T *grad = st.grad.data() + q0;
    // The window softmax's weights (unnormalised, into grad) and moments: S0 = sum e, S1 = sum e o, S2 = sum e o^2,
    // SC = sum e C, SOC = sum e o C, with o = d_k - l.
    V s0 = V{} + T(0), s1 = s0, s2 = s0, sc = s0, soc = s0;
    for (int64_t k = k_lo; k <= k_hi; ++k) {
      const V off = cand[k] - loc, c = load(cost + k * stride);
      const V logit = beta * c - off * off * gauss - top;
      if (!any_above<T>(logit, -skip)) {
        store(grad + k * stride, V{} + T(0));
        continue;
      }
      const V wgt = exp_nonpos<T>(logit);
      store(grad + k * stride, wgt);
      s0 += wgt;
      s1 += wgt * off;
      s2 += wgt * off * off;
      sc += wgt * c;
      soc += wgt * off * c;
    }
    const V mean = s1 / s0;  // d - l
    const V g_beta = a * (soc - mean * sc) / s0;
    for (int64_t l = 0; l < GROUP; ++l) st.acc->beta += static_cast<double>(g_beta[l]);
    const V coef_w = a * beta / s0;
    const V coef_u = gauss > 0 ? a * (T(2) * gauss) * (s2 / s0 - mean * mean) * locate_beta / sm.su : V{} + T(0);
    const T *span_lo = ws.lo.data() + q0, *span_hi = ws.hi.data() + q0;
    for (int64_t k = ws.k_first; k <= ws.k_last; ++k) {
      const V off = cand[k] - loc;
      V g = V{} + T(0);
      if (k >= k_lo && k <= k_hi) g = coef_w * load(grad + k * stride) * (off - mean);
      if (gauss > 0) {
        const V logit = locate_beta * load(cost + k * stride) - top_u;
        if (any_above<T>(logit, -skip)) g += coef_u * exp_nonpos<T>(logit) * off;
      }
      if (p.span)  // a masked cost is a constant: no gradient (its weight is below e^-30, not exactly 0)
        for (int64_t l = 0; l < GROUP; ++l)
          if (outside_span(cand[k], span_lo[l], span_hi[l])) g[l] = T(0);
      store(grad + k * stride, g);
      if (any_above<T>(g * g, T(0))) st.active[k] = 1;
    }
    for (int64_t l = 0; l < GROUP && q0 + l < px; ++l) {
      const int64_t k = ws.arg.data()[q0 + l];
      if (p.span && outside_span(cand[k], span_lo[l], span_hi[l])) continue;  // every cost masked: a constant peak
      grad[k * stride + l] += st.gp.data()[q0 + l];
      if (st.gp.data()[q0 + l] != T(0)) st.active[k] = 1;
    }
  }
}

// Gradients of one tile: its costs recomputed, dL/dC, then per active candidate through the ZNCC and the block mean.
template <int W, typename T>
void tile_backward(const Problem<T> &p, const Grads<T> &g, int64_t b, int64_t y0, int64_t x0, int64_t th,
                   int64_t tw, BackwardState<T> &st) {
  const int64_t r = p.block / 2, halo = 2 * r, ir_w = p.w + halo, k_total = p.n_d * p.n_sub, px = th * tw;
  const int64_t mo_w = p.ref_w - halo, stride = padded(px), edge = p.block - 1;
  const int64_t pad_w = tw + 2 * edge, pad_h = th + 2 * edge, box_w = tw + halo, box_h = th + halo;
  Accumulator<T> &acc = *st.acc;
  std::fill(st.gd.data(), st.gd.data() + stride, T(0));
  std::fill(st.gp.data(), st.gp.data() + stride, T(0));
  for (int64_t y = 0; y < th; ++y) {
    const int64_t o = (b * p.h + y0 + y) * p.w + x0;
    std::memcpy(st.gd.data() + y * tw, g.g_disp + o, tw * sizeof(T));
    std::memcpy(st.gp.data() + y * tw, g.g_peak + o, tw * sizeof(T));
  }
  tile_costs<W>(p, b, y0, x0, th, tw, st.ws);
  tile_cost_grads(p, px, st);
  std::fill(st.pad.data(), st.pad.data() + pad_h * pad_w, T(0));
  const T inv_area = p.inv_area, eps = p.eps;
  for (int64_t k = 0; k < k_total; ++k) {
    if (!st.active[k]) continue;
    const int64_t j = k / p.n_sub, i = k % p.n_sub, s = p.first_col + j;
    for (int64_t y = 0; y < th; ++y) {
      const int64_t row = b * p.h + y0 + y, orow = i * p.h + y0 + y;
      const T *__restrict mc = p.mc + row * p.w + x0, *__restrict vc = p.vc + row * p.w + x0;
      const T *__restrict mo = p.mo + orow * mo_w + s + x0, *__restrict vo = p.vo + orow * mo_w + s + x0;
      const T *__restrict gk = st.grad.data() + k * stride + y * tw, *__restrict c = st.ws.cost.data() + k * stride + y * tw;
      T *__restrict gmo = acc.mo + orow * mo_w + s + x0, *__restrict gvo = acc.vo + orow * mo_w + s + x0;
      T *__restrict gmc = acc.mc + row * p.w + x0, *__restrict gvc = acc.vc + row * p.w + x0;  // tiles are disjoint
      T *__restrict gcross = st.pad.data() + (y + edge) * pad_w + edge;
      for (int64_t x = 0; x < tw; ++x) {
        const T v = vc[x] * vo[x] + eps, inv = T(1) / std::sqrt(v);
        const T gs = gk[x] * inv, gv = T(-0.5) * gk[x] * c[x] / v;
        gmc[x] -= gs * mo[x];
        gmo[x] -= gs * mc[x];
        gvc[x] += gv * vo[x];
        gvo[x] += gv * vc[x];
        gcross[x] = gs * inv_area;
      }
    }
    // Adjoint of the block mean: every padded pixel gets the sum of dL/dcross over the blocks that contain it.
    for (int64_t y = 0; y < pad_h; ++y) {
      window_sums<W>(st.pad.data() + y * pad_w, pad_w, 1, p.block, st.hsum.data() + y * box_w, st.part.data(),
                     st.next.data());
    }
    window_sums<W>(st.hsum.data(), pad_h, box_w, p.block, st.box.data(), st.part.data(), st.next.data());
    for (int64_t yy = 0; yy < box_h; ++yy) {
      const int64_t a_off = (b * (p.h + halo) + y0 + yy) * ir_w + x0, c_off = (i * (p.h + halo) + y0 + yy) * p.ref_w + s + x0;
      const T *__restrict a = p.irp + a_off, *__restrict ref = p.refp + c_off, *__restrict bx = st.box.data() + yy * box_w;
      T *__restrict ga = acc.irp + a_off, *__restrict gr = acc.refp + c_off;
      for (int64_t q = 0; q < box_w; ++q) {
        ga[q] += bx[q] * ref[q];
        gr[q] += bx[q] * a[q];
      }
    }
  }
}

template <typename T>
int backward(Problem<T> p, const Grads<T> &g, T *g_beta, int threads) {
  if (const int bad = check_problem(p)) return bad;
  const int64_t r = p.block / 2, halo = 2 * r;
  const int64_t n_irp = p.batch * (p.h + halo) * (p.w + halo), n_refp = p.n_sub * (p.h + halo) * p.ref_w;
  const int64_t n_c = p.batch * p.h * p.w, n_o = p.n_sub * p.h * (p.ref_w - halo);
  const int64_t n_own = n_irp + n_refp + 2 * n_c + 2 * n_o;
  const int64_t runs = std::max(1, threads);
  std::vector<Accumulator<T>> accs(static_cast<size_t>(runs));
  auto make = [&](int) {
    return std::make_unique<BackwardState<T>>(p.n_d * p.n_sub, static_cast<int>(p.block), nullptr);
  };
  auto start = [&](BackwardState<T> &st, int64_t k) {
    Accumulator<T> &a = accs[k];
    if (k == 0) {
      a.irp = g.irp, a.refp = g.refp, a.mc = g.mc, a.vc = g.vc, a.mo = g.mo, a.vo = g.vo;
    } else {
      a.own.assign(n_own, T(0));
      T *x = a.own.data();
      a.irp = x, a.refp = x + n_irp, a.mc = a.refp + n_refp, a.vc = a.mc + n_c, a.mo = a.vc + n_c, a.vo = a.mo + n_o;
    }
    st.acc = &a;
  };
  with_block(p.block, [&](auto W) {
    for_each_tile_run(p, threads, runs, make, start,
                      [&](BackwardState<T> &st, int64_t b, int64_t y0, int64_t x0, int64_t th, int64_t tw) {
                        tile_backward<decltype(W)::value>(p, g, b, y0, x0, th, tw, st);
                      });
  });
  double beta = accs[0].beta;
  for (int64_t t = 1; t < runs; ++t) {
    const Accumulator<T> &a = accs[t];
    for (auto [src, dst, n] : {std::tuple<const T *, T *, int64_t>{a.irp, g.irp, n_irp}, {a.refp, g.refp, n_refp},
                               {a.mc, g.mc, n_c}, {a.vc, g.vc, n_c}, {a.mo, g.mo, n_o}, {a.vo, g.vo, n_o}}) {
      for (int64_t q = 0; q < n; ++q) dst[q] += src[q];
    }
    beta += a.beta;
  }
  *g_beta = static_cast<T>(beta);
  return 0;
}

template <typename T>
int backward_entry(const void *irp, const void *refp, const void *mc, const void *vc, const void *mo, const void *vo,
                   const void *cand, const void *span, const void *g_disp, const void *g_peak, void *g_irp,
                   void *g_refp, void *g_mc, void *g_vc, void *g_mo, void *g_vo, void *g_beta, int64_t batch,
                   int64_t h, int64_t w, int64_t n_sub, int64_t ref_w, int64_t first_col, int64_t n_d, int64_t block,
                   double eps, double inv_area, double beta, double locate_beta, double gauss, int threads) {
  auto in = [](const void *x) { return static_cast<const T *>(x); };
  auto out = [](void *x) { return static_cast<T *>(x); };
  Problem<T> p{in(irp), in(refp), in(mc), in(vc), in(mo), in(vo), in(cand), nullptr, nullptr, batch, h, w, n_sub,
               ref_w, first_col, n_d, block, static_cast<T>(eps), static_cast<T>(inv_area), static_cast<T>(beta),
               static_cast<T>(locate_beta), static_cast<T>(gauss)};
  p.span = static_cast<const T *>(span);
  Grads<T> g{in(g_disp), in(g_peak), out(g_irp), out(g_refp), out(g_mc), out(g_vc), out(g_mo), out(g_vo)};
  return backward(p, g, out(g_beta), threads);
}

}  // namespace

#define DDS_BACKWARD(NAME, T)                                                                                          \
  extern "C" int NAME(const void *irp, const void *refp, const void *mc, const void *vc, const void *mo,               \
                      const void *vo, const void *cand, const void *span, const void *g_disp, const void *g_peak,      \
                      void *g_irp, void *g_refp, void *g_mc, void *g_vc, void *g_mo, void *g_vo, void *g_beta,         \
                      int64_t batch, int64_t h, int64_t w, int64_t n_sub, int64_t ref_w, int64_t first_col,            \
                      int64_t n_d, int64_t block, double eps, double inv_area, double beta, double locate_beta,        \
                      double gauss, int threads) {                                                                     \
    return backward_entry<T>(irp, refp, mc, vc, mo, vo, cand, span, g_disp, g_peak, g_irp, g_refp, g_mc, g_vc, g_mo,   \
                             g_vo, g_beta, batch, h, w, n_sub, ref_w, first_col, n_d, block, eps, inv_area, beta,      \
                             locate_beta, gauss, threads);                                                             \
  }

DDS_BACKWARD(dds_soft_match_backward_f32, float)
DDS_BACKWARD(dds_soft_match_backward_f64, double)
