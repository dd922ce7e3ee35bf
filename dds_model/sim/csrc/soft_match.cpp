// Fused soft block matching (dds_model/matching_kernels.py): ZNCC of w x w blocks against the interlaced sub-pixel
// references, then the local soft-argmax, per tile of pixels, never materialising the whole cost volume.
//
// The ZNCC is computed in the input's precision with the reference implementation's exact order of operations
// (dds_model/sim/matching_torch.py: product, window sums by binary doubling along columns then rows, times 1 / w^2,
// minus the product of block means, times 1 / sqrt(var_c var_o + eps)), so the costs, the peak and the validity are
// bit-identical to torch's. The soft-argmax differs in rounding only: exp by a polynomial, sums relative to a per-pixel
// reference disparity (so a float sum of weights x offsets keeps its precision at disparities near 100 px).
//
// Compiled by matching_kernels.py with -O3 -march=native -ffp-contract=off (no fused multiply-add: it would change the
// costs' rounding) -fno-math-errno -fno-trapping-math (let sqrt vectorise; no value changes). Plain C ABI, called
// through ctypes.

#include <memory>

#include "soft_match.h"

namespace {

using namespace dds;

// The local soft-argmax of matching_torch.soft_argmax over a tile's costs, GROUP pixels at a time: weights relative to
// the largest logit, disparity sums relative to a per-pixel reference disparity (the peak's candidate, then the located
// peak), so float sums keep their precision at disparities near 100 px.
template <typename T>
void tile_softargmax(const Problem<T> &p, int64_t b, int64_t y0, int64_t x0, int64_t th, int64_t tw,
                     Workspace<T> &ws) {
  const int64_t px = th * tw, stride = padded(px);
  const T beta = p.beta, gauss = p.gauss, skip = static_cast<T>(SKIP);
  const T *__restrict cand = p.cand;
  for (int64_t q0 = 0; q0 < stride; q0 += GROUP) {
    using V = Vec<T>;
    const SoftStats<T> st = soft_stats(p, ws, q0, stride);
    const T *cost = ws.cost.data() + q0;
    const V loc = st.loc, top = st.top;
    V s0 = V{} + T(0), s1 = s0;
    for (int64_t k = st.k_lo; k <= st.k_hi; ++k) {
      const V off = cand[k] - loc;
      const V logit = beta * load(cost + k * stride) - off * off * gauss - top;
      if (!any_above<T>(logit, -skip)) continue;
      const V wgt = exp_nonpos<T>(logit);
      s0 += wgt;
      s1 += wgt * off;
    }
    const V disp = loc + s1 / s0;
    for (int64_t l = 0; l < GROUP && q0 + l < px; ++l) {
      const int64_t y = (q0 + l) / tw, x = (q0 + l) % tw, o = (b * p.h + y0 + y) * p.w + x0 + x;
      p.disp[o] = disp[l];
      p.peak[o] = st.best[l];
    }
  }
}

template <int W, typename T>
void run(const Problem<T> &p, int threads) {
  auto make = [&](int) { return std::make_unique<Workspace<T>>(p.n_d * p.n_sub, static_cast<int>(p.block)); };
  for_each_tile(p, threads, make, [&](Workspace<T> &ws, int64_t b, int64_t y0, int64_t x0, int64_t th, int64_t tw) {
    tile_costs<W>(p, b, y0, x0, th, tw, ws);
    tile_softargmax(p, b, y0, x0, th, tw, ws);
  });
}

// ir: the (B, H, W) image, padded and its block statistics computed here; or, with ir = nullptr, irp (B, H + 2r,
// W + 2r), mc and vc (B, H, W) as given.
template <typename T>
int entry(const void *ir, const void *irp, const void *mc, const void *vc, const void *refp, const void *mo,
          const void *vo, const void *cand, const void *span, void *disp, void *peak, int64_t batch, int64_t h,
          int64_t w, int64_t n_sub, int64_t ref_w, int64_t first_col, int64_t n_d, int64_t block, double eps,
          double inv_area, double beta, double locate_beta, double gauss, int threads) {
  auto in = [](const void *x) { return static_cast<const T *>(x); };
  Problem<T> p{in(irp), in(refp), in(mc), in(vc), in(mo), in(vo), in(cand), static_cast<T *>(disp),
               static_cast<T *>(peak), batch, h, w, n_sub, ref_w, first_col, n_d, block, static_cast<T>(eps),
               static_cast<T>(inv_area), static_cast<T>(beta), static_cast<T>(locate_beta), static_cast<T>(gauss)};
  p.span = static_cast<const T *>(span);
  if (const int bad = check_problem(p)) return bad;
  std::vector<T> own_irp, mean, var;
  with_block(block, [&](auto W) {
    if (ir) {
      image_stats<decltype(W)::value>(in(ir), batch, h, w, static_cast<int>(block), p.inv_area, own_irp, mean, var);
      p.irp = own_irp.data(), p.mc = mean.data(), p.vc = var.data();
    }
    run<decltype(W)::value>(p, threads);
  });
  return 0;
}

}  // namespace

#define DDS_ENTRY(NAME, T)                                                                                             \
  extern "C" int NAME(const void *ir, const void *refp, const void *mo, const void *vo, const void *cand,              \
                      const void *span, void *disp, void *peak, int64_t batch, int64_t h, int64_t w, int64_t n_sub,    \
                      int64_t ref_w, int64_t first_col, int64_t n_d, int64_t block, double eps, double inv_area,       \
                      double beta, double locate_beta, double gauss, int threads) {                                    \
    return entry<T>(ir, nullptr, nullptr, nullptr, refp, mo, vo, cand, span, disp, peak, batch, h, w, n_sub, ref_w,    \
                    first_col, n_d, block, eps, inv_area, beta, locate_beta, gauss, threads);                          \
  }                                                                                                                    \
  extern "C" int NAME##_prepared(const void *irp, const void *mc, const void *vc, const void *refp, const void *mo,    \
                                 const void *vo, const void *cand, const void *span, void *disp, void *peak,           \
                                 int64_t batch, int64_t h, int64_t w, int64_t n_sub, int64_t ref_w,                    \
                                 int64_t first_col, int64_t n_d, int64_t block, double eps, double inv_area,           \
                                 double beta, double locate_beta, double gauss, int threads) {                         \
    return entry<T>(nullptr, irp, mc, vc, refp, mo, vo, cand, span, disp, peak, batch, h, w, n_sub, ref_w, first_col,  \
                    n_d, block, eps, inv_area, beta, locate_beta, gauss, threads);                                     \
  }

DDS_ENTRY(dds_soft_match_f32, float)
DDS_ENTRY(dds_soft_match_f64, double)
