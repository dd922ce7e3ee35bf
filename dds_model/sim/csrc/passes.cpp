// Kernels of the later matching passes (dds_model/sim/recentre.py, slanted_rematch.py), forward only: the passes run
// them when nothing needs gradients, their torch versions otherwise.
//
// dds_window_means: means over the s x s window centred on each pixel of a stack of planes, zero outside (recentre.py's
// _window_means: box_mean of the zero-padded image), by running sums in double along rows then down columns.
//
// dds_local_plane: recentre.local_plane (the channels, their window means and the planes in one call).
//
// dds_slant_pass: one whole slanted pass after its plane (slanted_rematch._one_pass): per pixel the weight, the
// slanted-block ZNCC costs (the w x w block of the standardised image against the fine reference signal sampled along
// the pixel's disparity plane, for the K candidates one fine sample apart: slanted_rematch.slanted_costs's arithmetic
// in its order, so the costs agree to float rounding), the soft-argmax over the candidates and the blend.
//
// Built into the fused matcher's library (matching_kernels.py: same flags; no fused multiply-add). Plain C ABI.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>
#include <vector>

#include "soft_match.h"

namespace {

// Candidates per pixel at most: 2 R n_sub + 1 for n_sub <= 16 and R = 1 px.
constexpr int64_t MAX_CAND = 33;
// Rows whose running sums window_means advances together.
constexpr int64_t ROWS = 8;
// Window sums local_plane adds side by side along a row (a vector of doubles on AVX-512, two on AVX2).
constexpr int64_t SUM_LANES = 8;
typedef double SumVec __attribute__((vector_size(SUM_LANES * sizeof(double))));

// body(id, i) for i = 0 .. n - 1 on up to `threads` threads of the pool (dds::on_threads), in chunks of `chunk`; id:
// the thread's, 0 .. used - 1. Returns `used`.
template <typename Body>
int parallel_for_ids(int64_t n, int64_t chunk, int threads, Body body) {
  std::atomic<int64_t> next{0};
  return dds::on_threads(threads, (n + chunk - 1) / chunk, [&](int id) {
    for (int64_t c; (c = next.fetch_add(chunk)) < n;)
      for (int64_t i = c; i < std::min(n, c + chunk); ++i) body(id, i);
  });
}

// body(i) for i = 0 .. n - 1, as parallel_for_ids.
template <typename Body>
void parallel_for(int64_t n, int64_t chunk, int threads, Body body) {
  parallel_for_ids(n, chunk, threads, [&](int, int64_t i) { body(i); });
}

// Up to dds::GROUP candidates (16 on AVX-512 builds: n_sub <= 7; 8 elsewhere: n_sub <= 3) run as one vector of the
// fused matcher's (soft_match.h), the rest of its lanes idle; up to 2 x GROUP as two vectors, with the arithmetic
// of one vector of 2 x GROUP lanes (kinect_v1's 9 candidates on AVX2: the results of the 16-lane build, bit for bit);
// more run one by one, their soft-argmax with std::exp.
constexpr int64_t LANES = dds::GROUP;
template <typename T>
using Lane = dds::Vec<T>;

// The ZNCC of each candidate from the block's sums (the torch version's order of operations).
template <typename T>
void finish_costs(const T *s, const T *ss, const T *cross, T si, T sii, int64_t block, T eps, int64_t kc,
                  T *__restrict cost, uint8_t *__restrict inside, bool in) {
  const T norm = T(1) / static_cast<T>(block * block);
  const T mean_i = si * norm, var_i = std::max(sii * norm - mean_i * mean_i, T(0));
  for (int64_t k = 0; k < kc; ++k) {
    const T mean_r = s[k] * norm;
    const T var_r = std::max(ss[k] * norm - mean_r * mean_r, T(0));
    const T cov = cross[k] * norm - mean_i * mean_r;
    cost[k] = cov / std::sqrt(var_i * var_r + eps);
  }
  *inside = in;
}

// Sums of one block's samples (and of the image's) for every candidate: s, ss, cross in LANES-wide vectors where the
// candidates fit (kc <= LANES), one by one otherwise. The arithmetic per candidate is the same either way.
// No fused multiply-add here either (the library's -ffp-contract=off): with contraction (-ffp-contract=fast) the
// compiler picks which products to fuse by -march, and znver3 and x86-64-v3 builds gave different slanted costs on
// the same AVX2 machine (the SSE2 baseline, which has no FMA, differed from both). Without it the x86-64, x86-64-v3
// and -march=native (znver3) builds give bit-identical results in every kernel. Contraction was at most a few
// percent faster on this pass (interleaved A/B, 2-core AVX2 EPYC: paired median x1.07 without, quartiles 1.01 ..
// 1.09; the fastest runs alike); an explicit FMA through _mm256_fmadd_ps on the 2 x 8 halves made GCC 12 shuffle
// the 16-lane vectors through the stack (x2.2 slower).
// Where sample (u, v) of the block of pixel column x lies along its plane (d_c, g_x, g_y): the fine reference's index
// of the highest candidate's first tap, n (P + x + u - d(u, v) + d_min) + n - 1 - k_half
// (slanted_rematch.slanted_costs).
template <typename T>
struct PlanePosition {
  T n, p, tail, d_c, gx, gy, d_min;
  int64_t x;
  T operator()(int64_t u, int64_t v) const {
    return n * (p + static_cast<T>(x + u) - d_c - gx * static_cast<T>(u) - gy * static_cast<T>(v) + d_min) + tail;
  }
};

template <typename T>
PlanePosition<T> plane_position(int64_t x, T d_c, T gx, T gy, int64_t n_sub, int64_t pad, T d_min, int64_t kc) {
  const int64_t k_half = (kc - 1) / 2;
  return {static_cast<T>(n_sub), static_cast<T>(pad), static_cast<T>(n_sub - 1 - k_half), d_c, gx, gy, d_min, x};
}

// One slanted block's sums: per candidate of its samples (s), their squares (ss) and their products with the image
// (cross); of the image (si) and its squares (sii); and whether every sample lay within the reference (inside).
template <typename T>
struct BlockSums {
  alignas(64) T s[MAX_CAND + LANES], ss[MAX_CAND + LANES], cross[MAX_CAND + LANES];
  T si, sii;
  bool inside;
};

// The sums of one block's samples (and of the image's) for every candidate: s, ss, cross in LANES-wide vectors where
// the candidates fit (kc <= LANES), one by one otherwise. The arithmetic per candidate is the same either way. `out`
// starts at zero (value-initialised).
template <typename T>
void block_sums(const T *__restrict ir, const T *__restrict fine, int64_t width, int64_t length, int64_t y, int64_t x,
                T d_c, T gx, T gy, int64_t block, int64_t n_sub, int64_t pad, T d_min, int64_t kc, BlockSums<T> &out) {
  const int64_t r = block / 2;
  T *__restrict s = out.s, *__restrict ss = out.ss, *__restrict cross = out.cross;
  Lane<T> vs = Lane<T>{} + T(0), vss = vs, vcross = vs, vs2 = vs, vss2 = vs, vcross2 = vs;
  const bool lanes = kc <= LANES, lanes2 = !lanes && kc <= 2 * LANES;  // the candidates fill one or two vectors
  const int64_t reach = lanes2 ? 2 * LANES : LANES;  // samples a vector path reads past lo, less 1
  T si = 0, sii = 0;
  bool in = true;
  const PlanePosition<T> position = plane_position(x, d_c, gx, gy, n_sub, pad, d_min, kc);
  // The position is affine in (u, v), so its extremes are at the block's corners: where they leave a sample of
  // margin, every sample of every lane is inside the row (`clear`) and the loop skips its checks.
  T lo_pos = position(-r, -r), hi_pos = lo_pos;
  for (const auto &[cu, cv] : {std::pair{-r, r}, std::pair{r, -r}, std::pair{r, r}}) {
    const T q = position(cu, cv);
    lo_pos = std::min(lo_pos, q), hi_pos = std::max(hi_pos, q);
  }
  const bool clear = lo_pos >= T(1) && hi_pos + static_cast<T>(reach + 2) <= static_cast<T>(length);
  for (int64_t v = -r; v <= r; ++v) {
    const T *__restrict frow = fine + (y + v) * length;
    const T *__restrict irow = ir + (y + v) * width;
    for (int64_t u = -r; u <= r; ++u) {
      const T pos = position(u, v);
      const T lo_f = std::floor(pos);
      const T frac = pos - lo_f, keep = T(1) - frac;
      int64_t lo = static_cast<int64_t>(lo_f);
      if (!clear && (lo < 0 || lo + kc >= length)) {
        in = false;
        lo = std::clamp<int64_t>(lo, 0, length - kc - 1);
      }
      const T a = irow[x + u];
      const T *__restrict f = frow + lo;
      if (lanes && (clear || lo + LANES + 1 <= length)) {  // the lanes beyond kc read the row's next samples, unused
        const Lane<T> sample = dds::load(f) * keep + dds::load(f + 1) * frac;
        vs += sample;
        vss += sample * sample;
        vcross += a * sample;
      } else if (lanes2 && (clear || lo + 2 * LANES + 1 <= length)) {  // as one vector of 2 x LANES lanes
        const Lane<T> first = dds::load(f) * keep + dds::load(f + 1) * frac;
        const Lane<T> second = dds::load(f + LANES) * keep + dds::load(f + LANES + 1) * frac;
        vs += first, vs2 += second;
        vss += first * first, vss2 += second * second;
        vcross += a * first, vcross2 += a * second;
      } else {
        for (int64_t k = 0; k < kc; ++k) {
          const T sample = f[k] * keep + f[k + 1] * frac;
          s[k] += sample;
          ss[k] += sample * sample;
          cross[k] += a * sample;
        }
      }
      si += a;
      sii += a * a;
    }
  }
  if (lanes || lanes2)
    for (int64_t k = 0; k < std::min(kc, LANES); ++k) s[k] += vs[k], ss[k] += vss[k], cross[k] += vcross[k];
  if (lanes2)
    for (int64_t k = LANES; k < kc; ++k)
      s[k] += vs2[k - LANES], ss[k] += vss2[k - LANES], cross[k] += vcross2[k - LANES];
  out.si = si, out.sii = sii, out.inside = in;
}

// The slanted block's ZNCC for every candidate (block_sums, then finish_costs).
template <typename T>
void pixel_costs(const T *__restrict ir, const T *__restrict fine, int64_t width, int64_t length, int64_t y, int64_t x,
                 T d_c, T gx, T gy, int64_t block, int64_t n_sub, int64_t pad, T d_min, T eps, int64_t kc,
                 T *__restrict cost, uint8_t *__restrict inside) {
  BlockSums<T> b{};
  block_sums(ir, fine, width, length, y, x, d_c, gx, gy, block, n_sub, pad, d_min, kc, b);
  finish_costs(b.s, b.ss, b.cross, b.si, b.sii, block, eps, kc, cost, inside, b.inside);
}

// Zero-padded s x s window means of n planes of h x w: row sums, then column sums of those, each a running sum in
// double (the rounding a running sum gathers over a row stays far below the float32 result's).
template <typename T>
int window_means(const void *x_v, void *out_v, int64_t n, int64_t h, int64_t w, int64_t size, int threads) {
  if (size < 1 || size % 2 == 0) return 1;
  const auto *x = static_cast<const T *>(x_v);
  auto *out = static_cast<T *>(out_v);
  const int64_t r = size / 2;
  const double norm = 1.0 / static_cast<double>(size * size);
  std::atomic<int64_t> next{0};
  auto worker = [&]() {
    static thread_local std::vector<double> rows, col;  // kept between calls, as local_plane's buffers
    rows.resize(h * w), col.resize(w);
    for (int64_t k; (k = next.fetch_add(1)) < n;) {
      const T *plane = x + k * h * w;
      // rows[y, j] = sum of x[y, j - r .. j + r]; ROWS rows side by side, so their running sums do not wait on each
      // other.
      for (int64_t y0 = 0; y0 < h; y0 += ROWS) {
        const int64_t nr = std::min<int64_t>(ROWS, h - y0);
        double acc[ROWS] = {};
        for (int64_t j = 0; j < std::min(r, w); ++j)
          for (int64_t q = 0; q < nr; ++q) acc[q] += plane[(y0 + q) * w + j];
        for (int64_t j = 0; j < w; ++j) {
          for (int64_t q = 0; q < nr; ++q) {
            const T *src = plane + (y0 + q) * w;
            if (j + r < w) acc[q] += src[j + r];
            rows[(y0 + q) * w + j] = acc[q];
            if (j - r >= 0) acc[q] -= src[j - r];
          }
        }
      }
      // Then the same down the columns, a row at a time (col[j]: column j's running sum).
      std::fill(col.begin(), col.end(), 0.0);
      for (int64_t y = 0; y < std::min(r, h); ++y)
        for (int64_t j = 0; j < w; ++j) col[j] += rows[y * w + j];
      T *dst = out + k * h * w;
      for (int64_t y = 0; y < h; ++y) {
        if (y + r < h)
          for (int64_t j = 0; j < w; ++j) col[j] += rows[(y + r) * w + j];
        for (int64_t j = 0; j < w; ++j) dst[y * w + j] = static_cast<T>(col[j] * norm);
        if (y - r >= 0)
          for (int64_t j = 0; j < w; ++j) col[j] -= rows[(y - r) * w + j];
      }
    }
  };
  dds::on_threads(threads, n, [&](int) { worker(); });
  return 0;
}

// One output row of local_plane from its window means q (nc rows of w): g_x, g_y, d_c (with `centre`), filled and
// spread. The restrict parameters let the compiler vectorise it.
template <typename T>
void plane_row(const T *__restrict q, T *__restrict gx, T *__restrict gy, T *__restrict dc, T *__restrict filled,
               T *__restrict spread, int64_t w, T one, T i, T cj, int centre) {
  for (int64_t x = 0; x < w; ++x) {
    const T nx = std::max(q[w + x], one), ny = std::max(q[2 * w + x], one);
    const T sx = q[3 * w + x] / nx, sy = q[4 * w + x] / ny;
    gx[x] = sx, gy[x] = sy, filled[x] = q[x];
    spread[x] = std::max(q[5 * w + x] / nx - sx * sx, q[6 * w + x] / ny - sy * sy);
  }
  if (centre)
    for (int64_t x = 0; x < w; ++x) {
      const T n = std::max(q[x], one);
      const T j = static_cast<T>(x) - cj;
      dc[x] = q[7 * w + x] / n + gx[x] * (j - q[8 * w + x] / n) + gy[x] * (i - q[9 * w + x] / n);
    }
}

// recentre.local_plane's planes of (B, H, W) disparities d and validity m: out = (g_x, g_y, d_c, filled, spread), each
// (B, H, W) (d_c left as it is without `centre`). The channels (m, the x / y neighbour pairs and differences lag
// apart, their squares, and with `centre` d, m j, m i, indices from the image's centre) are window-summed as they are
// made, a band of rows per task: each row's channels go into a ring of the window's rows (as T) and their change into
// running column sums (double, padded by r zeros on both sides); each output row's window sums are then the sums of
// `size` neighbouring column sums, added one offset at a time across the row (vector adds, no serial chain). Nothing
// of the channels' size is written to memory.
template <typename T>
int local_plane(const void *d_v, const void *m_v, void *out_v, int64_t batch, int64_t h, int64_t w, int64_t size,
                int64_t lag, int centre, int threads) {
  if (size < 1 || size % 2 == 0 || lag < 1 || 2 * lag >= std::min(h, w)) return 1;
  const auto *disp = static_cast<const T *>(d_v);
  const auto *valid = static_cast<const uint8_t *>(m_v);
  auto *out = static_cast<T *>(out_v);
  const int64_t hw = h * w, nc = centre ? 10 : 7, r = size / 2, band = 64, bands = (h + band - 1) / band;
  const int64_t wp = w + 2 * r;  // a padded column-sum row
  const T ci = static_cast<T>(h - 1) / T(2), cj = static_cast<T>(w - 1) / T(2);
  const T one = T(1) / static_cast<T>(size * size);  // a window's mean of a count of one
  const double norm = 1.0 / static_cast<double>(size * size);
  parallel_for(batch * bands, 1, threads, [&](int64_t task) {
    const int64_t b = task / bands, y0 = (task % bands) * band, y1 = std::min(h, y0 + band);
    const T *d = disp + b * hw;
    const uint8_t *m = valid + b * hw;
    std::vector<T> ch(nc * w), ring(size * nc * w, T(0)), means(nc * w);
    std::vector<double> col(nc * wp, 0.0);
    std::vector<T> mrow(3 * w), drow(3 * w);  // rows y - lag, y, y + lag: validity as 0 / 1, d where valid
    auto make_row = [&](int64_t y) {  // row y's channels into ch
      for (int64_t k = 0; k < 3; ++k) {
        const int64_t yy = y + (k - 1) * lag;
        T *mr = mrow.data() + k * w, *dr = drow.data() + k * w;
        if (yy < 0 || yy >= h) {
          std::fill(mr, mr + w, T(0)), std::fill(dr, dr + w, T(0));
          continue;
        }
        for (int64_t x = 0; x < w; ++x) {
          const bool ok = m[yy * w + x] != 0;
          mr[x] = ok ? T(1) : T(0);
          dr[x] = ok ? d[yy * w + x] : T(0);
        }
      }
      const T *mu = mrow.data(), *mc = mu + w, *md = mc + w, *du = drow.data(), *dc0 = du + w, *dd = dc0 + w;
      T *c = ch.data();  // every entry is written below (the pairs' and differences' borders as 0)
      for (int64_t k : {int64_t(1), int64_t(3), int64_t(5)}) {
        std::fill(c + k * w, c + k * w + std::min(lag, w), T(0));
        std::fill(c + k * w + std::max<int64_t>(0, w - lag), c + (k + 1) * w, T(0));
      }
      for (int64_t x = 0; x < w; ++x) c[x] = mc[x];
      const T half = T(0.5) / static_cast<T>(lag);
      for (int64_t x = lag; x < w - lag; ++x) {
        const T both = mc[x - lag] * mc[x + lag];
        const T diff = (dc0[x + lag] - dc0[x - lag]) * half * both;
        c[w + x] = both, c[3 * w + x] = diff, c[5 * w + x] = diff * diff;
      }
      if (y >= lag && y < h - lag) {
        for (int64_t x = 0; x < w; ++x) {
          const T both = mu[x] * md[x];
          const T diff = (dd[x] - du[x]) * half * both;
          c[2 * w + x] = both, c[4 * w + x] = diff, c[6 * w + x] = diff * diff;
        }
      } else {
        for (int64_t k : {int64_t(2), int64_t(4), int64_t(6)}) std::fill(c + k * w, c + (k + 1) * w, T(0));
      }
      if (centre) {
        const T i = static_cast<T>(y) - ci;
        for (int64_t x = 0; x < w; ++x)
          c[7 * w + x] = dc0[x], c[8 * w + x] = mc[x] * (static_cast<T>(x) - cj), c[9 * w + x] = mc[x] * i;
      }
    };
    // Row yy enters the column sums (zeros outside the image) and row yy - size, in the same ring slot, leaves.
    auto enter = [&](int64_t yy) {
      T *slot = ring.data() + (((yy % size) + size) % size) * nc * w;
      const bool inside = yy >= 0 && yy < h;
      if (inside) make_row(yy);
      for (int64_t k = 0; k < nc; ++k) {
        double *__restrict cs = col.data() + k * wp + r;
        T *__restrict old = slot + k * w;
        const T *__restrict now = ch.data() + k * w;
        if (inside)
          for (int64_t x = 0; x < w; ++x)
            cs[x] += static_cast<double>(now[x]) - static_cast<double>(old[x]), old[x] = now[x];
        else
          for (int64_t x = 0; x < w; ++x) cs[x] -= static_cast<double>(old[x]), old[x] = T(0);
      }
    };
    for (int64_t yy = y0 - r; yy < y1 + r; ++yy) {
      enter(yy);
      const int64_t y = yy - r;
      if (y < y0) continue;
      for (int64_t k = 0; k < nc; ++k) {  // this row's window means, as T (the arithmetic below then vectorises)
        const double *__restrict cs = col.data() + k * wp;
        T *__restrict q = means.data() + k * w;
        int64_t x = 0;
        for (; x + 4 * SUM_LANES <= w; x += 4 * SUM_LANES) {  // 4 x SUM_LANES sums side by side, in registers
          SumVec acc[4] = {}, v;
          for (int64_t j = 0; j < size; ++j)
            for (int u = 0; u < 4; ++u) std::memcpy(&v, cs + x + u * SUM_LANES + j, sizeof v), acc[u] += v;
          for (int u = 0; u < 4; ++u)
            for (int64_t l = 0; l < SUM_LANES; ++l) q[x + u * SUM_LANES + l] = static_cast<T>(acc[u][l] * norm);
        }
        for (; x < w; ++x) {
          double acc = 0.0;
          for (int64_t j = 0; j < size; ++j) acc += cs[x + j];
          q[x] = static_cast<T>(acc * norm);
        }
      }
      const int64_t r0 = y * w;
      plane_row(means.data(), out + b * hw + r0, out + (batch + b) * hw + r0, out + (2 * batch + b) * hw + r0,
                out + (3 * batch + b) * hw + r0, out + (4 * batch + b) * hw + r0, w, one, static_cast<T>(y) - ci, cj,
                centre);
    }
  });
  return 0;
}

// matching_torch.soft_argmax over one pixel's candidates (offsets off, descending): with gauss > 0 the peak is located
// by a sharp softmax (locate per unit of ZNCC), then weighted by a Gaussian window around it. The exps by the fused
// matcher's exp_nonpos, all candidates in one vector where they fit (the padding lanes weigh 0).
template <typename T>
T soft_argmax_offset(const T *cost, const T *off, int64_t kc, T top, T beta, T gauss, T locate) {
  using V = dds::Vec<T>;
  const int64_t nv = kc <= LANES ? 1 : kc <= 2 * LANES ? 2 : 0;  // vectors the candidates fill (0: too many)
  if (nv > 0) {
    alignas(64) T c[2 * LANES], o[2 * LANES];
    for (int64_t k = 0; k < nv * LANES; ++k) c[k] = k < kc ? cost[k] : top, o[k] = k < kc ? off[k] : T(0);
    V vc[2], vo[2], pad[2];
    for (int64_t h = 0; h < nv; ++h) {
      std::memcpy(&vc[h], c + h * LANES, sizeof(V)), std::memcpy(&vo[h], o + h * LANES, sizeof(V));
      for (int64_t k = 0; k < LANES; ++k) pad[h][k] = h * LANES + k < kc ? T(0) : T(1);
    }
    auto mean = [&](auto logit_of) {  // sum softmax(logit) o over the real lanes
      V logit[2];
      for (int64_t h = 0; h < nv; ++h) logit[h] = logit_of(h);
      T m = -std::numeric_limits<T>::infinity();
      for (int64_t k = 0; k < kc; ++k) m = std::max(m, logit[k / LANES][k % LANES]);
      alignas(64) T e[2 * LANES];
      for (int64_t h = 0; h < nv; ++h) {
        V x = logit[h] - m;
        x = x > T(0) ? T(0) : x;  // the padding lanes may stand above the real ones' largest; they weigh 0 below
        V eh = dds::exp_nonpos<T>(x);
        eh = pad[h] > T(0) ? T(0) : eh;
        std::memcpy(e + h * LANES, &eh, sizeof(V));
      }
      T s0 = 0, s1 = 0;
      for (int64_t k = 0; k < kc; ++k) s0 += e[k], s1 += e[k] * o[k];
      return s1 / s0;
    };
    const T located = gauss > 0 ? mean([&](int64_t h) { return locate * vc[h]; }) : T(0);
    return mean([&](int64_t h) { return beta * vc[h] - (vo[h] - located) * (vo[h] - located) * gauss; });
  }
  T located = 0;
  if (gauss > 0) {
    T s0 = 0, s1 = 0;
    for (int64_t k = 0; k < kc; ++k) {
      const T e = std::exp(locate * (cost[k] - top));
      s0 += e, s1 += e * off[k];
    }
    located = s1 / s0;
  }
  T logit[MAX_CAND], lmax = -std::numeric_limits<T>::infinity();
  for (int64_t k = 0; k < kc; ++k) {
    logit[k] = beta * cost[k] - (off[k] - located) * (off[k] - located) * gauss;
    lmax = std::max(lmax, logit[k]);
  }
  T s0 = 0, s1 = 0;
  for (int64_t k = 0; k < kc; ++k) {
    const T e = std::exp(logit[k] - lmax);
    s0 += e, s1 += e * off[k];
  }
  return s1 / s0;
}

// One slanted pass (slanted_rematch._one_pass after its plane): per pixel inside the border, the weight (slant_weight,
// times the refill ramp when filled_before is given); where it is > 0 the slanted costs, the local soft-argmax over the
// candidates (matching_torch.soft_argmax) and the blend into disparity / peak (in place). consts: the module constants
// and the matcher's, in the order of slanted_rematch.pass_constants.
template <typename T>
int slant_pass(const void *ir_v, const void *fine_v, const void *gx_v, const void *gy_v, const void *dc_v,
               const void *filled_v, const void *spread_v, const void *before_v, const void *valid_v, void *disp_v,
               void *peak_v, int64_t batch, int64_t h, int64_t width, int64_t length, int64_t block, int64_t n_sub,
               int64_t pad, int64_t n_cand, const double *consts, int threads) {
  if (block % 2 == 0 || block < 1 || n_sub < 1 || n_cand < 1 || n_cand > MAX_CAND || length <= n_cand) return 1;
  auto in = [](const void *x) { return static_cast<const T *>(x); };
  const T *ir = in(ir_v), *fine = in(fine_v), *gxs = in(gx_v), *gys = in(gy_v), *dcs = in(dc_v);
  const T *filled = in(filled_v), *spread = in(spread_v), *before = in(before_v);
  const auto *valid = static_cast<const uint8_t *>(valid_v);
  T *disp = static_cast<T *>(disp_v), *peak = static_cast<T *>(peak_v);
  const T d_min = consts[0], eps = consts[1], beta = consts[2], gauss = consts[3], locate = consts[4];
  const T min_zncc = consts[5], steep_lo = consts[6], steep_hi = consts[7], fill_lo = consts[8], fill_hi = consts[9];
  const T edge2 = consts[10], edge_soft = consts[11], max_slope = consts[12], slope_soft = consts[13];
  const T prefer = consts[14], refill_lo = consts[15], refill_hi = consts[16];
  const int64_t r = block / 2, k_half = (n_cand - 1) / 2, hw = h * width;
  auto sigmoid = [](T x) { return T(1) / (T(1) + std::exp(-x)); };
  auto ramp = [](T x, T lo, T hi) { return std::clamp((x - lo) / (hi - lo), T(0), T(1)); };
  parallel_for(batch * (h - 2 * r), 4, threads, [&](int64_t task) {
    const int64_t b = task / (h - 2 * r), y = r + task % (h - 2 * r);
    const T *ir_b = ir + b * hw;
    T cost[MAX_CAND], off[MAX_CAND];
    for (int64_t k = 0; k < n_cand; ++k) off[k] = static_cast<T>(k_half - k) / static_cast<T>(n_sub);
    for (int64_t x = r; x < width - r; ++x) {
      const int64_t o = b * hw + y * width + x;
      const T gx = gxs[o], gy = gys[o], steep = std::max(std::abs(gx), std::abs(gy));
      if (!(steep > steep_lo) || !(filled[o] > fill_lo)) continue;
      if (before && !(filled[o] - before[o] > refill_lo)) continue;
      T weight = ramp(steep, steep_lo, steep_hi) * ramp(filled[o], fill_lo, fill_hi) *
                 sigmoid((edge2 - spread[o]) / (edge_soft * edge2)) *
                 sigmoid((max_slope - steep) / (slope_soft * max_slope));
      if (before) weight *= ramp(filled[o] - before[o], refill_lo, refill_hi);
      if (!(weight > 0)) continue;
      uint8_t inside = 1;
      pixel_costs<T>(ir_b, fine, width, length, y, x, dcs[o], gx, gy, block, n_sub, pad, d_min, eps, n_cand, cost,
                     &inside);
      T top = -1;
      for (int64_t k = 0; k < n_cand; ++k) {
        if (!inside) cost[k] = T(-1);
        top = std::max(top, cost[k]);
      }
      const T found = soft_argmax_offset(cost, off, n_cand, top, beta, gauss, locate) + dcs[o];
      const T take = weight * sigmoid((top - peak[o]) / prefer);
      const T d_new = valid[o] ? disp[o] + take * (found - disp[o]) : found;
      const T p_new = peak[o] + take * (top - peak[o]);
      disp[o] = p_new >= min_zncc ? d_new : T(0);
      peak[o] = p_new;
    }
  });
  return 0;
}

// 0, or why slanted_costs_forward / _backward cannot run: 1 bad block, n_sub or candidate count; 2 a pixel (bs, ys,
// xs) outside the batch or within block / 2 of the image's edge.
inline int check_slanted(const int64_t *bs, const int64_t *ys, const int64_t *xs, int64_t n, int64_t batch, int64_t h,
                         int64_t width, int64_t length, int64_t block, int64_t n_sub, int64_t n_cand) {
  if (block % 2 == 0 || block < 1 || n_sub < 1 || n_cand < 1 || n_cand > MAX_CAND || length <= n_cand) return 1;
  const int64_t r = block / 2;
  for (int64_t i = 0; i < n; ++i)
    if (bs[i] < 0 || bs[i] >= batch || ys[i] < r || ys[i] >= h - r || xs[i] < r || xs[i] >= width - r) return 2;
  return 0;
}

// slanted_rematch.slanted_costs for the selected pixels (bs, ys, xs, each at least block / 2 from the image's edges)
// with gradients (matching_kernels._FusedSlantedCosts, used where the torch pass needs them): the forward by
// pixel_costs (the same costs as the no-gradient pass), the backward recomputing each pixel's block sums, so nothing of
// the (N, w, w, K) samples the torch version gathers is stored.
template <typename T>
int slanted_costs_forward(const T *ir, const T *fine, const int64_t *bs, const int64_t *ys, const int64_t *xs,
                          const T *dc, const T *gx, const T *gy, int64_t n, int64_t batch, int64_t h, int64_t width,
                          int64_t length, int64_t block, int64_t n_sub, int64_t pad, int64_t n_cand, T d_min, T eps,
                          T *cost, uint8_t *inside, int threads) {
  if (const int bad = check_slanted(bs, ys, xs, n, batch, h, width, length, block, n_sub, n_cand)) return bad;
  parallel_for(n, 64, threads, [&](int64_t i) {
    pixel_costs<T>(ir + bs[i] * h * width, fine, width, length, ys[i], xs[i], dc[i], gx[i], gy[i], block, n_sub, pad,
                   d_min, eps, n_cand, cost + i * n_cand, inside + i);
  });
  return 0;
}

// The backward of slanted_costs_forward: from g_cost (N, K), the gradients of the image (B, H, W), the fine
// reference (H, L) and the planes (N,) each. Per pixel, the block's sums again (s, ss, cross per candidate; si, sii),
// then the chain rule back through cost = cov / sqrt(var_i+ var_r+ + eps) (no gradient through a variance clamped at
// 0, as torch's clamp_min), the means and the linear interpolation of each sample: d sample / d pos = f[lo + 1] -
// f[lo], d pos / (d_c, g_x, g_y) = -n_sub (1, u, v). Image and reference gradients of overlapping blocks are summed
// in one buffer per thread (the first thread's are the outputs), added up at the end. The outputs start at zero.
template <typename T>
int slanted_costs_backward(const T *ir, const T *fine, const int64_t *bs, const int64_t *ys, const int64_t *xs,
                           const T *dc, const T *gx, const T *gy, const T *g_cost, int64_t n, int64_t batch, int64_t h,
                           int64_t width, int64_t length, int64_t block, int64_t n_sub, int64_t pad, int64_t n_cand,
                           T d_min, T eps, T *g_ir, T *g_fine, T *g_dc, T *g_gx, T *g_gy, int threads) {
  if (const int bad = check_slanted(bs, ys, xs, n, batch, h, width, length, block, n_sub, n_cand)) return bad;
  const int64_t r = block / 2, kc = n_cand, n_ir = batch * h * width, n_fine = h * length;
  const T norm = T(1) / static_cast<T>(block * block), nn = static_cast<T>(n_sub);
  std::vector<std::vector<T>> own(static_cast<size_t>(std::max(1, threads)));  // threads 1 ..: made on first use
  const int used = parallel_for_ids(n, 64, threads, [&](int id, int64_t i) {
    T *gi = g_ir, *gf = g_fine;
    if (id > 0) {
      if (own[id].empty()) own[id].assign(n_ir + n_fine, T(0));
      gi = own[id].data(), gf = gi + n_ir;
    }
    const int64_t b = bs[i], y = ys[i], x = xs[i];
    const T *img = ir + b * h * width;
    T *gimg = gi + b * h * width;
    BlockSums<T> sums{};
    block_sums(img, fine, width, length, y, x, dc[i], gx[i], gy[i], block, n_sub, pad, d_min, kc, sums);
    const T mean_i = sums.si * norm, var_i = sums.sii * norm - mean_i * mean_i, vi = std::max(var_i, T(0));
    T g_s[MAX_CAND], g_ss[MAX_CAND], g_x[MAX_CAND], g_mean_i = 0, g_vi = 0;
    for (int64_t k = 0; k < kc; ++k) {
      const T g = g_cost[i * kc + k];
      const T mean_r = sums.s[k] * norm, var_r = sums.ss[k] * norm - mean_r * mean_r, vr = std::max(var_r, T(0));
      const T cov = sums.cross[k] * norm - mean_i * mean_r;
      const T q = vi * vr + eps, rs = T(1) / std::sqrt(q);
      const T g_cov = g * rs, g_q = T(-0.5) * g * cov * rs / q;
      const T g_vr = var_r > 0 ? g_q * vi : T(0);
      if (var_i > 0) g_vi += g_q * vr;
      g_mean_i -= g_cov * mean_r;
      g_x[k] = g_cov * norm;
      g_s[k] = (-g_cov * mean_i - T(2) * mean_r * g_vr) * norm;
      g_ss[k] = g_vr * norm;
    }
    g_mean_i -= T(2) * mean_i * g_vi;
    const T g_si = g_mean_i * norm, g_sii = g_vi * norm;
    const PlanePosition<T> position = plane_position(x, dc[i], gx[i], gy[i], n_sub, pad, d_min, kc);
    T g_pos_c = 0, g_pos_x = 0, g_pos_y = 0;
    for (int64_t v = -r; v <= r; ++v)
      for (int64_t u = -r; u <= r; ++u) {
        const T pos = position(u, v), lo_f = std::floor(pos), frac = pos - lo_f, keep = T(1) - frac;
        const int64_t lo = std::clamp<int64_t>(static_cast<int64_t>(lo_f), 0, length - kc - 1);  // as the forward
        const int64_t row = (y + v) * length + lo;
        const T *__restrict f = fine + row;
        T *__restrict gfr = gf + row;
        const T a = img[(y + v) * width + x + u];
        T g_a = g_si + T(2) * a * g_sii, g_frac = 0;
        T g_smp[MAX_CAND];  // per candidate; then the two taps of each into the reference's gradient
        for (int64_t k = 0; k < kc; ++k) {
          const T smp = f[k] * keep + f[k + 1] * frac;
          g_smp[k] = g_s[k] + T(2) * smp * g_ss[k] + a * g_x[k];
          g_a += smp * g_x[k];
          g_frac += g_smp[k] * (f[k + 1] - f[k]);
        }
        gfr[0] += g_smp[0] * keep;
        for (int64_t k = 1; k < kc; ++k) gfr[k] += g_smp[k] * keep + g_smp[k - 1] * frac;
        gfr[kc] += g_smp[kc - 1] * frac;
        gimg[(y + v) * width + x + u] += g_a;
        g_pos_c += g_frac, g_pos_x += g_frac * static_cast<T>(u), g_pos_y += g_frac * static_cast<T>(v);
      }
    g_dc[i] = -nn * g_pos_c, g_gx[i] = -nn * g_pos_x, g_gy[i] = -nn * g_pos_y;
  });
  for (int t = 1; t < used; ++t) {
    if (own[t].empty()) continue;  // a thread that took no pixel
    const T *src = own[t].data();
    for (int64_t q = 0; q < n_ir; ++q) g_ir[q] += src[q];
    for (int64_t q = 0; q < n_fine; ++q) g_fine[q] += src[n_ir + q];
  }
  return 0;
}

}  // namespace

#define DDS_PASS_ENTRY(NAME, T)                                                                                   \
  extern "C" int NAME(const void *ir, const void *fine, const void *gx, const void *gy, const void *dc,              \
                      const void *filled, const void *spread, const void *before, const void *valid, void *disp,       \
                      void *peak, int64_t batch, int64_t h, int64_t width, int64_t length, int64_t block,              \
                      int64_t n_sub, int64_t pad, int64_t n_cand, const double *consts, int threads) {                 \
    return slant_pass<T>(ir, fine, gx, gy, dc, filled, spread, before, valid, disp, peak, batch, h, width, length,     \
                         block, n_sub, pad, n_cand, consts, threads);                                                  \
  }

DDS_PASS_ENTRY(dds_slant_pass_f32, float)
DDS_PASS_ENTRY(dds_slant_pass_f64, double)

extern "C" int dds_local_plane_f32(const void *d, const void *m, void *out, int64_t batch, int64_t h, int64_t w,
                                   int64_t size, int64_t lag, int centre, int threads) {
  return local_plane<float>(d, m, out, batch, h, w, size, lag, centre, threads);
}
extern "C" int dds_local_plane_f64(const void *d, const void *m, void *out, int64_t batch, int64_t h, int64_t w,
                                   int64_t size, int64_t lag, int centre, int threads) {
  return local_plane<double>(d, m, out, batch, h, w, size, lag, centre, threads);
}
extern "C" int dds_window_means_f32(const void *x, void *out, int64_t n, int64_t h, int64_t w, int64_t size,
                                    int threads) {
  return window_means<float>(x, out, n, h, w, size, threads);
}
extern "C" int dds_window_means_f64(const void *x, void *out, int64_t n, int64_t h, int64_t w, int64_t size,
                                    int threads) {
  return window_means<double>(x, out, n, h, w, size, threads);
}

#define DDS_SLANTED_COSTS_ENTRIES(SUFFIX, T)                                                                       \
  extern "C" int dds_slanted_costs_##SUFFIX(const void *ir, const void *fine, const int64_t *bs, const int64_t *ys,   \
                                            const int64_t *xs, const void *dc, const void *gx, const void *gy,         \
                                            int64_t n, int64_t batch, int64_t h, int64_t width, int64_t length,        \
                                            int64_t block, int64_t n_sub, int64_t pad, int64_t n_cand, double d_min,   \
                                            double eps, void *cost, void *inside, int threads) {                       \
    auto in = [](const void *x) { return static_cast<const T *>(x); };                                              \
    return slanted_costs_forward<T>(in(ir), in(fine), bs, ys, xs, in(dc), in(gx), in(gy), n, batch, h, width, length, \
                                    block, n_sub, pad, n_cand, static_cast<T>(d_min), static_cast<T>(eps),             \
                                    static_cast<T *>(cost), static_cast<uint8_t *>(inside), threads);                  \
  }                                                                                                                    \
  extern "C" int dds_slanted_costs_backward_##SUFFIX(                                                                 \
      const void *ir, const void *fine, const int64_t *bs, const int64_t *ys, const int64_t *xs, const void *dc,       \
      const void *gx, const void *gy, const void *g_cost, int64_t n, int64_t batch, int64_t h, int64_t width,          \
      int64_t length, int64_t block, int64_t n_sub, int64_t pad, int64_t n_cand, double d_min, double eps,             \
      void *g_ir, void *g_fine, void *g_dc, void *g_gx, void *g_gy, int threads) {                                     \
    auto in = [](const void *x) { return static_cast<const T *>(x); };                                              \
    auto out = [](void *x) { return static_cast<T *>(x); };                                                          \
    return slanted_costs_backward<T>(in(ir), in(fine), bs, ys, xs, in(dc), in(gx), in(gy), in(g_cost), n, batch, h,   \
                                     width, length, block, n_sub, pad, n_cand, static_cast<T>(d_min),                  \
                                     static_cast<T>(eps), out(g_ir), out(g_fine), out(g_dc), out(g_gx), out(g_gy),     \
                                     threads);                                                                         \
  }

DDS_SLANTED_COSTS_ENTRIES(f32, float)
DDS_SLANTED_COSTS_ENTRIES(f64, double)

// ---- The capture's shading without gradients (sim/capture.py, shade and Capture.forward): eq. 3 and 4 per pixel in
// one pass. The torch path's formulas with its divisions as products by one reciprocal per pixel (8.6 -> about 5 ms
// on one thread at 640 x 480 against the exact order of operations; float32 results within 5e-5 of the image's
// brightest pixel of torch's, on dots' edges). points, normals: (n, 3); hit: (n,) bytes; refl, occ_z: (n,);
// pattern: (he, we). Out: intensity, shadow, depth (n,).
namespace {

template <typename T>
T pattern_at(const T *pattern, int64_t he, int64_t we, int64_t y, int64_t x) {
  return (x < 0 || y < 0 || x >= we || y >= he) ? T(0) : pattern[y * we + x];
}

template <typename T>
int shade(const T *points, const T *normals, const uint8_t *hit, const T *refl, const T *occ_z, const T *pattern,
          int64_t n, int64_t he, int64_t we, T focal_e, T baseline, T eta_c, T xi, T tau, T ambient, T unit,
          T *intensity, T *shadow_out, T *depth, int threads) {
  if (he < 2 || we < 2 || n < 0) return 1;
  const T cx = T(we - 1) / T(2), cy = T(he - 1) / T(2), inv_tau = T(1) / tau;
  parallel_for(n, 4096, threads, [&](int64_t i) {
    const T px = points[3 * i], py = points[3 * i + 1], pz = points[3 * i + 2];
    const bool h = hit[i] != 0;
    const T ex = px - baseline, ey = py, ez = pz;
    const T z_e = h ? ez : T(1);
    const T inv_z = T(1) / z_e;
    // Bilinear lookup, pattern pixel centres at integers, zeros outside (grid_sample's, align_corners).
    const T ix = focal_e * ex * inv_z + cx, iy = focal_e * ey * inv_z + cy;
    T gamma = T(0);
    if (ix > T(-1) && iy > T(-1) && ix < T(we) && iy < T(he)) {
      const T x0 = std::floor(ix), y0 = std::floor(iy);
      const T w = ix - x0, e = T(1) - w, s_ = iy - y0, nn = T(1) - s_;
      const int64_t xi0 = static_cast<int64_t>(x0), yi0 = static_cast<int64_t>(y0);
      gamma = nn * e * pattern_at(pattern, he, we, yi0, xi0) + nn * w * pattern_at(pattern, he, we, yi0, xi0 + 1) +
              s_ * e * pattern_at(pattern, he, we, yi0 + 1, xi0) + s_ * w * pattern_at(pattern, he, we, yi0 + 1, xi0 + 1);
    }
    const T shadow = T(1) / (T(1) + std::exp(-((z_e - occ_z[i] - xi) * inv_tau)));  // torch's order: z_e ~ occ_z
    const T q = unit * inv_z;
    const T d2 = ex * ex + ey * ey + ez * ez;
    const T inv_dist = d2 > T(1e-18) ? T(1) / std::sqrt(d2) : T(1e9);
    const T cos_inc = std::fabs(normals[3 * i] * ex + normals[3 * i + 1] * ey + normals[3 * i + 2] * ez) * inv_dist;
    const bool front = h && ez > T(0);
    const T lit = gamma * (eta_c * (q * q)) * (T(1) - shadow) * cos_inc;
    intensity[i] = front ? refl[i] * (lit + ambient) : T(0);
    shadow_out[i] = front ? shadow : T(0);
    depth[i] = h ? pz : T(0);
  });
  return 0;
}

}  // namespace

#define DDS_SHADE_ENTRY(SUFFIX, T)                                                                                   \
  extern "C" int dds_shade_##SUFFIX(const void *points, const void *normals, const void *hit, const void *refl,       \
                                    const void *occ_z, const void *pattern, void *intensity, void *shadow,             \
                                    void *depth, int64_t n, int64_t he, int64_t we, double focal_e, double baseline,   \
                                    double eta_c, double xi, double tau, double ambient, double unit, int threads) {   \
    auto in = [](const void *x) { return static_cast<const T *>(x); };                                              \
    auto out = [](void *x) { return static_cast<T *>(x); };                                                          \
    return shade<T>(in(points), in(normals), static_cast<const uint8_t *>(hit), in(refl), in(occ_z), in(pattern), n,  \
                    he, we, static_cast<T>(focal_e), static_cast<T>(baseline), static_cast<T>(eta_c),                  \
                    static_cast<T>(xi), static_cast<T>(tau), static_cast<T>(ambient), static_cast<T>(unit),            \
                    out(intensity), out(shadow), out(depth), threads);                                                 \
  }

DDS_SHADE_ENTRY(f32, float)
DDS_SHADE_ENTRY(f64, double)
