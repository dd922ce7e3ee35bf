// Shared pieces of the fused soft block matcher (soft_match.cpp: forward, soft_match_backward.cpp: backward):
// SIMD lanes and exp, the reference's window sums, tile buffers, and the tile's ZNCC costs in the reference's exact
// order of operations (see soft_match.cpp).
#pragma once

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <new>
#include <thread>
#ifdef _OPENMP
#include <omp.h>
#endif
#include <tuple>
#include <type_traits>
#include <utility>
#include <vector>

namespace dds {
namespace {  // internal linkage: each translation unit of the library has its own copy

// Pixels per tile: the tile's cost buffer (K x TILE_H x TILE_W values) stays in a core's L2 cache.
// (16 x 64, 32 x 64, 32 x 32 and 8 x 128 timed alike to within the shared machine's noise.)
constexpr int TILE_H = 16;
constexpr int TILE_W = 64;
// Pixels handled together by the soft-argmax; a tile's pixel count is padded to it. One 512-bit vector of floats
// where the build has AVX-512, else 8 (one AVX register; two SSE ones). 16 lanes on an AVX2 build (2 x 8 registers)
// made the matcher x2.1 slower and the slanted pass x1.2 slower on a 2-core AMD EPYC with GCC 12 (interleaved runs of
// studies/stage_times, kinect_v1 640 x 480: 121 against 56 ms), with the same answers: each lane's arithmetic
// does not depend on how many lanes run together (the matcher's disparity and peak were bit-identical; the later
// passes run up to 2 x GROUP candidates as two vectors, see passes.cpp).
#if defined(__AVX512F__)
constexpr int64_t GROUP = 16;
#else
constexpr int64_t GROUP = 8;
#endif
inline int64_t padded(int64_t px) { return (px + GROUP - 1) / GROUP * GROUP; }

// GROUP pixels as one vector (GCC / Clang vector extensions: one register of floats where the build has AVX-512 or
// AVX, split into narrower ones elsewhere; doubles take two).
template <typename T>
struct Lanes;
template <>
struct Lanes<float> {
  typedef float V __attribute__((vector_size(GROUP * sizeof(float))));
  typedef int32_t I __attribute__((vector_size(GROUP * sizeof(float))));
  static constexpr float round = 12582912.0f, ln2_hi = 0.693359375f, ln2_lo = -2.12194440e-4f, lowest = -87.0f;
  static constexpr int bias = 127, mantissa = 23;
};
template <>
struct Lanes<double> {
  typedef double V __attribute__((vector_size(GROUP * sizeof(double))));
  typedef int64_t I __attribute__((vector_size(GROUP * sizeof(double))));
  static constexpr double round = 6755399441055744.0, ln2_hi = 0.693145751953125, ln2_lo = 1.42860682030941723212e-6;
  static constexpr double lowest = -700.0;
  static constexpr int bias = 1023, mantissa = 52;
};
template <typename T>
using Vec = typename Lanes<T>::V;

// exp(x) for x <= 0, lane by lane: 2^n p(r), n = round(x / ln 2), |r| <= ln 2 / 2. float: the Cephes expf polynomial
// (relative error ~1e-7); double: Taylor to r^11 (~1e-14). x below `lowest` is clamped (no underflow; < 1e-37).
template <typename T>
inline Vec<T> exp_nonpos(Vec<T> x) {
  using L = Lanes<T>;
  x = x < L::lowest ? L::lowest : x;
  const Vec<T> n = (x * T(1.44269504088896341) + L::round) - L::round;  // round to nearest (no -ffast-math)
  Vec<T> r = x - n * L::ln2_hi;
  r = r - n * L::ln2_lo;
  Vec<T> p;
  if constexpr (sizeof(T) == 4) {
    p = 1.9875691500e-4f * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
  } else {
    p = r * (1.0 / 39916800.0) + 1.0 / 3628800.0;
    for (double f : {1.0 / 362880.0, 1.0 / 40320.0, 1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0,
                     0.5, 1.0, 1.0})
      p = p * r + f;
  }
  const typename L::I bits = (__builtin_convertvector(n, typename L::I) + L::bias) << L::mantissa;
  Vec<T> scale;  // 2^n: the bits reinterpreted (memcpy: no aliasing of the integer vector)
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

// Whether any lane of a is above t.
template <typename T>
inline bool any_above(Vec<T> a, T t) {
  const typename Lanes<T>::I m = a > t;
  uint64_t w[sizeof(m) / 8];
  std::memcpy(w, &m, sizeof(m));
  uint64_t acc = 0;
  for (uint64_t v : w) acc |= v;
  return acc != 0;
}

template <typename T>
inline Vec<T> load(const T *x) {
  Vec<T> v;
  std::memcpy(&v, x, sizeof(v));
  return v;
}

template <typename T>
struct Problem {
  const T *irp, *refp, *mc, *vc, *mo, *vo, *cand;
  T *disp, *peak;
  int64_t batch, h, w, n_sub, ref_w, first_col, n_d, block;
  T eps, inv_area, beta, locate_beta, gauss;  // gauss = 0.5 / window^2, 0 = no window
  // Each pixel's search span (B, H, W, 2): [lo, hi] px, the candidates d_k with lo <= d_k <= hi are searched there
  // (matching_torch.candidate_spans); nullptr = every candidate. A candidate outside a pixel's span costs MASKED there:
  // below any ZNCC, so never the peak, and it weighs < e^-30 in the softmaxes (beta (MASKED - peak) <= -30 at
  // beta >= 15), which skip it; a pixel whose span holds no candidate has every cost MASKED (invalid).
  const T *span = nullptr;
};

// The cost of a candidate outside a pixel's span (ZNCC lies in [-1, 1]).
constexpr double MASKED = -3.0;

// Whether disparity d lies outside the span [lo, hi].
template <typename T>
inline bool outside_span(T d, T lo, T hi) {
  return d < lo || d > hi;
}

// out[i] = sum of in[i * stride .. (i + block - 1) * stride] (each "entry" a run of len values), i < count, by the
// reference's binary doubling: the same partial sums added in the same order (window_sum in matching_torch.py).
template <typename T>
void doubling_sum(const T *in, int64_t n, int64_t len, int block, T *out, T *part, T *next) {
  const int64_t count = n - block + 1;
  bool have = false;
  int64_t size = 1, offset = 0, cur = n;
  const T *src = in;
  for (int rem = block;;) {
    if (rem & 1) {
      const T *piece = src + offset * len;
      if (have) {
        for (int64_t i = 0; i < count * len; ++i) out[i] = out[i] + piece[i];
      } else {
        for (int64_t i = 0; i < count * len; ++i) out[i] = piece[i];
      }
      have = true;
      offset += size;
    }
    rem >>= 1;
    if (!rem) return;
    const int64_t m = cur - size;
    for (int64_t i = 0; i < m * len; ++i) next[i] = src[i] + src[i + size * len];
    std::swap(part, next);
    src = part;
    cur = m;
    size *= 2;
  }
}

// part_{2^L}[0] of the doubling: the balanced pairwise sum of x[0], x[s], .., x[(2^L - 1) s].
template <int L, typename T>
inline T tree(const T *x, int64_t s) {
  if constexpr (L == 0) {
    return x[0];
  } else {
    return tree<L - 1>(x, s) + tree<L - 1>(x + (int64_t{1} << (L - 1)) * s, s);
  }
}

// window_sum's value for a block of W entries at stride s, the pieces added as doubling_sum adds them (set bits of W,
// low to high); written out per W so a loop over outputs vectorises with no partial-sum buffers.
template <int W, int B, int OFF, typename T>
inline T wsum_from(const T *x, int64_t s, T acc) {
  if constexpr ((W >> B) == 0) {
    return acc;
  } else if constexpr (((W >> B) & 1) != 0) {
    return wsum_from<W, B + 1, OFF + (1 << B)>(x, s, acc + tree<B>(x + OFF * s, s));
  } else {
    return wsum_from<W, B + 1, OFF>(x, s, acc);
  }
}

template <int W, int B = 0, typename T>
inline T wsum(const T *x, int64_t s) {
  if constexpr ((W & (1 << B)) != 0) {
    return wsum_from<W, B + 1, (1 << B)>(x, s, tree<B>(x, s));
  } else {
    return wsum<W, B + 1>(x, s);
  }
}

// Block sums along a row (stride 1) or across rows (stride len), count outputs, for block W (0: any, by buffers).
template <int W, typename T>
void window_sums(const T *__restrict in, int64_t n, int64_t len, int block, T *__restrict out, T *part, T *next) {
  if constexpr (W == 0) {
    doubling_sum(in, n, len, block, out, part, next);
  } else {
    const int64_t count = (n - W + 1) * len;
    for (int64_t i = 0; i < count; ++i) out[i] = wsum<W>(in + i, len);
  }
}

// A cache-line-aligned array (so rows of TILE_W values start on a line and vector loads of them never split).
template <typename T>
class Buffer {
 public:
  explicit Buffer(int64_t n) : data_(static_cast<T *>(std::aligned_alloc(64, (n * sizeof(T) + 63) / 64 * 64))) {
    if (!data_) throw std::bad_alloc();
  }
  Buffer(const Buffer &) = delete;
  Buffer &operator=(const Buffer &) = delete;
  ~Buffer() { std::free(data_); }
  T *data() { return data_; }

 private:
  T *data_;
};

template <typename T>
struct Workspace {
  static constexpr int64_t px = TILE_H * TILE_W;  // a multiple of GROUP
  Buffer<T> cost, prod, hsum, part, next, vsum, best;
  Buffer<int32_t> arg;
  Buffer<T> lo, hi;  // the tile's pixels' spans (Problem::span), px; padding lanes: every candidate
  int64_t k_first = 0, k_last = 0;  // the candidates within the union of the tile's spans: the only costs computed
  Workspace(int64_t k, int block)
      : cost(k * px),
        prod(TILE_W + block),
        hsum((TILE_H + block) * TILE_W),
        part((TILE_H + block) * (TILE_W + block)),
        next((TILE_H + block) * (TILE_W + block)),
        vsum(px),
        best(px),
        arg(px),
        lo(px),
        hi(px) {}
};

// One row of costs: ZNCC = (cross / w^2 - mc mo) / sqrt(vc vo + eps), in the reference's order; running peak / argmax.
template <typename T>
void zncc_row(const T *__restrict cross, const T *__restrict mc, const T *__restrict vc, const T *__restrict mo,
              const T *__restrict vo, T inv_area, T eps, int64_t n, int32_t k, T *__restrict out, T *__restrict best,
              int32_t *__restrict arg) {
  for (int64_t x = 0; x < n; ++x) {
    const T cov = cross[x] * inv_area - mc[x] * mo[x];
    const T v = vc[x] * vo[x] + eps;
    const T zncc = cov * (T(1) / std::sqrt(v));
    out[x] = zncc;
    const bool up = zncc > best[x];
    best[x] = up ? zncc : best[x];
    arg[x] = up ? k : arg[x];
  }
}

// zncc_row for pixels with spans (lo, hi): a candidate k outside a pixel's span costs MASKED there.
template <typename T>
void zncc_row_spans(const T *__restrict cross, const T *__restrict mc, const T *__restrict vc, const T *__restrict mo,
                    const T *__restrict vo, T inv_area, T eps, int64_t n, int32_t k, T d_k, const T *__restrict lo,
                    const T *__restrict hi, T *__restrict out, T *__restrict best, int32_t *__restrict arg) {
  for (int64_t x = 0; x < n; ++x) {
    const T cov = cross[x] * inv_area - mc[x] * mo[x];
    const T v = vc[x] * vo[x] + eps;
    const T zncc = outside_span(d_k, lo[x], hi[x]) ? static_cast<T>(MASKED) : cov * (T(1) / std::sqrt(v));
    out[x] = zncc;
    const bool up = zncc > best[x];
    best[x] = up ? zncc : best[x];
    arg[x] = up ? k : arg[x];
  }
}

// The tile's spans into ws.lo / ws.hi and the candidates within their union into ws.k_first .. ws.k_last (every
// candidate without spans, or where no candidate lies in the union: then every cost of the tile is MASKED).
template <typename T>
void tile_spans(const Problem<T> &p, int64_t b, int64_t y0, int64_t x0, int64_t th, int64_t tw, Workspace<T> &ws) {
  const int64_t k_total = p.n_d * p.n_sub, px = th * tw, stride = padded(px);
  int64_t first = 0, last = k_total - 1;
  T lo_all = -INFINITY, hi_all = INFINITY;
  if (p.span) {
    lo_all = INFINITY, hi_all = -INFINITY;
    for (int64_t y = 0; y < th; ++y) {
      const T *s = p.span + 2 * ((b * p.h + y0 + y) * p.w + x0);
      for (int64_t x = 0; x < tw; ++x) {
        const T lo = s[2 * x], hi = s[2 * x + 1];
        ws.lo.data()[y * tw + x] = lo, ws.hi.data()[y * tw + x] = hi;
        if (lo <= hi) lo_all = std::min(lo_all, lo), hi_all = std::max(hi_all, hi);
      }
    }
    // Candidates descend: the first at most hi_all, the last at least lo_all.
    while (first < k_total && p.cand[first] > hi_all) ++first;
    while (last >= 0 && p.cand[last] < lo_all) --last;
    if (first > last) first = 0, last = k_total - 1;
  }
  std::fill(ws.lo.data() + px, ws.lo.data() + stride, lo_all);  // padding lanes: the union
  std::fill(ws.hi.data() + px, ws.hi.data() + stride, hi_all);
  ws.k_first = first, ws.k_last = last;
}

// Costs of one tile (rows y0 .. y0 + th - 1, columns x0 .. x0 + tw - 1 of image b) into ws.cost[k][y][x], with the
// peak and its candidate per pixel.
template <int W, typename T>
void tile_costs(const Problem<T> &p, int64_t b, int64_t y0, int64_t x0, int64_t th, int64_t tw, Workspace<T> &ws) {
  const int64_t r = p.block / 2, halo = 2 * r, ir_w = p.w + halo, px = th * tw;
  const int64_t mo_w = p.ref_w - halo;
  const int64_t stride = padded(px);
  tile_spans(p, b, y0, x0, th, tw, ws);
  std::fill(ws.best.data(), ws.best.data() + px, -INFINITY);
  std::fill(ws.best.data() + px, ws.best.data() + stride, T(0));  // padding lanes: cost 0, peak 0
  std::fill(ws.arg.data(), ws.arg.data() + stride, static_cast<int32_t>(ws.k_first));
  for (int64_t k = ws.k_first; k <= ws.k_last; ++k) {
    const int64_t j = k / p.n_sub, i = k % p.n_sub, s = p.first_col + j;
    for (int64_t yy = 0; yy < th + halo; ++yy) {
      const T *__restrict a = p.irp + (b * (p.h + halo) + y0 + yy) * ir_w + x0;
      const T *__restrict c = p.refp + (i * (p.h + halo) + y0 + yy) * p.ref_w + s + x0;
      T *__restrict prod = ws.prod.data();
      for (int64_t q = 0; q < tw + halo; ++q) prod[q] = a[q] * c[q];
      window_sums<W>(prod, tw + halo, 1, p.block, ws.hsum.data() + yy * tw, ws.part.data(), ws.next.data());
    }
    window_sums<W>(ws.hsum.data(), th + halo, tw, p.block, ws.vsum.data(), ws.part.data(), ws.next.data());
    T *cost = ws.cost.data() + k * stride;
    std::fill(cost + px, cost + stride, T(0));
    const T inv_area = p.inv_area, eps = p.eps;
    for (int64_t y = 0; y < th; ++y) {
      const int64_t row = b * p.h + y0 + y, orow = i * p.h + y0 + y;
      const T *mc = p.mc + row * p.w + x0, *vc = p.vc + row * p.w + x0;
      const T *mo = p.mo + orow * mo_w + s + x0, *vo = p.vo + orow * mo_w + s + x0;
      if (p.span) {
        zncc_row_spans(ws.vsum.data() + y * tw, mc, vc, mo, vo, inv_area, eps, tw, static_cast<int32_t>(k),
                       p.cand[k], ws.lo.data() + y * tw, ws.hi.data() + y * tw, cost + y * tw, ws.best.data() + y * tw,
                       ws.arg.data() + y * tw);
      } else {
        zncc_row(ws.vsum.data() + y * tw, mc, vc, mo, vo, inv_area, eps, tw, static_cast<int32_t>(k),
                 cost + y * tw, ws.best.data() + y * tw, ws.arg.data() + y * tw);
      }
    }
  }
}

// The captured image zero-padded by r on every side, and its block mean and variance (matching_torch.block_stats: mean
// = window sums / w^2, var = max(mean of squares - mean^2, 0)), in the reference's order of operations.
template <int W, typename T>
void image_stats(const T *ir, int64_t batch, int64_t h, int64_t w, int block, T inv_area, std::vector<T> &irp,
                 std::vector<T> &mean, std::vector<T> &var) {
  const int64_t r = block / 2, hp = h + 2 * r, wp = w + 2 * r;
  irp.assign(batch * hp * wp, T(0));
  mean.resize(batch * h * w);
  var.resize(batch * h * w);
  std::vector<T> sq(hp * wp), rows(hp * w), sum(h * w), sum_sq(h * w), part(hp * wp), next(hp * wp);
  for (int64_t b = 0; b < batch; ++b) {
    T *img = irp.data() + b * hp * wp;
    for (int64_t y = 0; y < h; ++y) std::memcpy(img + (y + r) * wp + r, ir + (b * h + y) * w, w * sizeof(T));
    for (int64_t i = 0; i < hp * wp; ++i) sq[i] = img[i] * img[i];
    for (auto [src, dst] : {std::pair<const T *, T *>{img, sum.data()}, {sq.data(), sum_sq.data()}}) {
      for (int64_t y = 0; y < hp; ++y) {
        window_sums<W>(src + y * wp, wp, 1, block, rows.data() + y * w, part.data(), next.data());
      }
      window_sums<W>(rows.data(), hp, w, block, dst, part.data(), next.data());
    }
    T *m = mean.data() + b * h * w, *v = var.data() + b * h * w;
    for (int64_t i = 0; i < h * w; ++i) {
      m[i] = sum[i] * inv_area;
      const T d = sum_sq[i] * inv_area - m[i] * m[i];
      v[i] = d < T(0) ? T(0) : d;
    }
  }
}

// Logits more than SKIP below a pixel's largest are left out of its softmax: each weighs < e^-30 = 1e-13 of the
// largest, so all of them together move the disparity by < K e^-30 x 100 px ~ 2e-9 px. A group of pixels skips a
// candidate only if every one of them may.
constexpr double SKIP = 30.0;

// What both softmaxes of the local soft-argmax (matching_torch.soft_argmax) share, for GROUP pixels of a tile (q0 .. q0
// + GROUP - 1; costs in ws.cost[k * stride + q]): the peak, the located peak loc (and the locate softmax's normaliser
// su, 1 without a window), the window softmax's largest logit top = max_k beta C_k - (d_k - loc)^2 gauss, and the
// candidate range [k_lo, k_hi] outside which every pixel's window weight is below e^-SKIP of its largest.
template <typename T>
struct SoftStats {
  Vec<T> best, loc, su, top;
  int64_t k_lo, k_hi;
};

// The first candidate and the last (descending disparities d_k = cand[0] - k / n_sub) within [lo, hi] px, one more
// on each side for rounding, clipped to the candidates.
template <typename T>
inline std::pair<int64_t, int64_t> candidate_span(const Problem<T> &p, const Workspace<T> &ws, T lo, T hi) {
  const double n_sub = static_cast<double>(p.n_sub), c0 = static_cast<double>(p.cand[0]);
  return {std::max<int64_t>(ws.k_first, static_cast<int64_t>(std::floor((c0 - hi) * n_sub)) - 1),
          std::min<int64_t>(ws.k_last, static_cast<int64_t>(std::ceil((c0 - lo) * n_sub)) + 1)};
}

template <typename T>
SoftStats<T> soft_stats(const Problem<T> &p, Workspace<T> &ws, int64_t q0, int64_t stride) {
  using V = Vec<T>;
  const T beta = p.beta, locate_beta = p.locate_beta, gauss = p.gauss, skip = static_cast<T>(SKIP);
  const T *__restrict cand = p.cand;
  const T *cost = ws.cost.data() + q0;
  SoftStats<T> st{load(ws.best.data() + q0), V{}, V{} + T(1), beta * load(ws.best.data() + q0), ws.k_first,
                  ws.k_last};
  V at_arg;  // d of each pixel's best candidate
  for (int64_t l = 0; l < GROUP; ++l) at_arg[l] = cand[ws.arg.data()[q0 + l]];
  st.loc = at_arg;
  if (gauss <= 0) return st;  // no window: loc is unused, top = beta peak, every candidate counts
  // Locate: the softmax at locate_beta (largest logit locate_beta peak), sums relative to the best candidate's d.
  V s0 = V{} + T(0), s1 = s0;
  const V top_u = locate_beta * st.best;
  for (int64_t k = ws.k_first; k <= ws.k_last; ++k) {
    const V logit = locate_beta * load(cost + k * stride) - top_u;
    if (!any_above<T>(logit, -skip)) continue;
    const V wgt = exp_nonpos<T>(logit);
    s0 += wgt;
    s1 += wgt * (cand[k] - at_arg);
  }
  st.loc = at_arg + s1 / s0;
  st.su = s0;
  // top: as C_k <= peak, a candidate farther from loc than the best one has a lower logit than the best one's; only
  // those within |d_arg - loc| of loc can hold the largest.
  const V reach_arg = at_arg - st.loc;
  T lo = INFINITY, hi = -INFINITY;
  for (int64_t l = 0; l < GROUP; ++l) {
    const T a = std::abs(reach_arg[l]);
    lo = std::min(lo, st.loc[l] - a);
    hi = std::max(hi, st.loc[l] + a);
  }
  auto [t_lo, t_hi] = candidate_span(p, ws, lo, hi);
  V top = V{} - INFINITY;
  for (int64_t k = t_lo; k <= t_hi; ++k) {
    const V off = cand[k] - st.loc;
    const V logit = beta * load(cost + k * stride) - off * off * gauss;
    top = logit > top ? logit : top;
  }
  st.top = top;
  // Candidates farther from loc than sqrt((beta peak - top + SKIP) / gauss) weigh < e^-SKIP: their logit is at most
  // beta peak - off^2 gauss.
  lo = INFINITY, hi = -INFINITY;
  const V room = (beta * st.best - top + skip) / gauss;
  for (int64_t l = 0; l < GROUP; ++l) {
    const T reach = std::sqrt(std::max(T(0), room[l]));
    hi = std::max(hi, st.loc[l] + reach);
    lo = std::min(lo, st.loc[l] - reach);
  }
  std::tie(st.k_lo, st.k_hi) = candidate_span(p, ws, lo, hi);
  return st;
}

// Calls fn(std::integral_constant<int, W>) with W = block for the usual widths (written-out window sums), else W = 0
// (any odd width, by buffers).
template <typename Fn>
void with_block(int64_t block, Fn fn) {
  switch (block) {
    case 3: fn(std::integral_constant<int, 3>{}); break;
    case 5: fn(std::integral_constant<int, 5>{}); break;
    case 7: fn(std::integral_constant<int, 7>{}); break;
    case 9: fn(std::integral_constant<int, 9>{}); break;
    case 11: fn(std::integral_constant<int, 11>{}); break;
    case 13: fn(std::integral_constant<int, 13>{}); break;
    case 15: fn(std::integral_constant<int, 15>{}); break;
    default: fn(std::integral_constant<int, 0>{});
  }
}

// Runs worker(id) for id = 0 .. used - 1 on up to `threads` threads of the OpenMP pool, never more than `tasks`, and
// returns `used` (the pool may give fewer). The library is built with -fopenmp and needs libgomp.so.1, which resolves to the copy torch has
// already loaded, so these are torch's own intra-op threads. Threads of our own (std::thread, as before) raced torch's:
// after a parallel torch op its OpenMP workers spin-wait for the next one (libgomp's default spin count, about 10 ms
// on this 2-core AMD EPYC), so a kernel started right after one shared a core with a spinning thread. Measured
// (recentre.local_plane at 640 x 480, 2 threads): 13.6 ms with std::threads, 12.4 ms on one thread, 8.8 ms with the
// spinning turned off (OMP_WAIT_POLICY=PASSIVE); on the pool it is no longer raced.
// A build without OpenMP (a compiler that has none: matching_kernels._build retries without -fopenmp) spawns and joins
// std::threads instead.
template <typename Worker>
int on_threads(int threads, int64_t tasks, Worker worker) {
  threads = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, tasks)));
  if (threads == 1) {
    worker(0);
    return 1;
  }
#ifdef _OPENMP
  int used = 1;
#pragma omp parallel num_threads(threads)
  {
#pragma omp master
    used = omp_get_num_threads();
    worker(omp_get_thread_num());
  }
  return used;
#else
  std::vector<std::thread> pool;
  for (int i = 1; i < threads; ++i) pool.emplace_back(worker, i);
  worker(0);
  for (auto &t : pool) t.join();
  return threads;
#endif
}

// Tile t of the (batch, tiles_y, tiles_x) tiles in raster order: tile(state, b, y0, x0, th, tw), th x tw pixels from
// row y0 and column x0 of image b (the last row and column of tiles cut at the image's edge).
template <typename T, typename State, typename Tile>
inline void run_tile(const Problem<T> &p, int64_t t, int64_t tiles_y, int64_t tiles_x, State &state, Tile &tile) {
  const int64_t b = t / (tiles_y * tiles_x), ty = (t / tiles_x) % tiles_y, tx = t % tiles_x;
  const int64_t y0 = ty * TILE_H, x0 = tx * TILE_W;
  const int64_t th = std::min<int64_t>(TILE_H, p.h - y0), tw = std::min<int64_t>(TILE_W, p.w - x0);
  tile(state, b, y0, x0, th, tw);
}

// The problem's tiles shared by up to `threads` threads (on_threads): thread t makes its state once, state =
// make(t), then calls tile(state, b, y0, x0, th, tw) for each tile it takes. Returns the number of threads used (ids
// 0 .. used - 1 made a state).
template <typename T, typename Make, typename Tile>
int for_each_tile(const Problem<T> &p, int threads, Make make, Tile tile) {
  const int64_t tiles_y = (p.h + TILE_H - 1) / TILE_H, tiles_x = (p.w + TILE_W - 1) / TILE_W;
  const int64_t n_tiles = p.batch * tiles_y * tiles_x;
  std::atomic<int64_t> next{0};
  auto worker = [&](int id) {
    auto state = make(id);
    for (int64_t t; (t = next.fetch_add(1)) < n_tiles;) run_tile(p, t, tiles_y, tiles_x, *state, tile);
  };
  return on_threads(threads, n_tiles, worker);
}

// As for_each_tile, but the tiles are dealt into `runs` runs (run k: tiles k, k + runs, k + 2 runs, ..., so every run
// holds tiles from the whole image and the runs cost about the same), each done by one thread in tile order after
// start(state, k): what a run accumulates is then the same whichever thread ran it and whenever, so sums reduced in
// run order are the same from one call to the next (for_each_tile's tiles go to whichever thread asks first, and
// per-thread sums of overlapping halos or of a scalar differed in their last bits between calls; runs of consecutive
// tiles, the image's halves, were 18 % slower on the tabletop, its halves' costs unequal). Returns the number of
// threads used.
template <typename T, typename Make, typename Start, typename Tile>
int for_each_tile_run(const Problem<T> &p, int threads, int64_t runs, Make make, Start start, Tile tile) {
  const int64_t tiles_y = (p.h + TILE_H - 1) / TILE_H, tiles_x = (p.w + TILE_W - 1) / TILE_W;
  const int64_t n_tiles = p.batch * tiles_y * tiles_x;
  std::atomic<int64_t> next{0};
  auto worker = [&](int id) {
    auto state = make(id);
    for (int64_t k; (k = next.fetch_add(1)) < runs;) {
      start(*state, k);
      for (int64_t t = k; t < n_tiles; t += runs) run_tile(p, t, tiles_y, tiles_x, *state, tile);
    }
  };
  return on_threads(threads, runs, worker);
}

// 0, or why the problem cannot be run: 1 bad block, shift count or window; 2 a window would read past the references.
template <typename T>
int check_problem(const Problem<T> &p) {
  if (p.block % 2 == 0 || p.block < 1 || p.n_d < 1 || p.n_sub < 1 || p.first_col < 0) return 1;
  if (p.first_col + p.n_d - 1 + p.w + p.block - 1 > p.ref_w) return 2;
  return 0;
}

}  // namespace
}  // namespace dds
