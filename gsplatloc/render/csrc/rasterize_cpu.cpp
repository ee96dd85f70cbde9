// Compiled CPU backend of gsplatloc.render: tile binning and front-to-back compositing
// with its backward pass (the "cpp" backend; see gsplatloc/render/cpp_backend.py).
//
// Semantics are those of composite.py / tiles.py: 16x16 tiles, a Gaussian listed in the
// tiles of its 3-sigma rectangle, front to back by depth (the order given), and per pixel
//   alpha = min(0.99, o exp(-q/2)), skipped if < 1/255,
//   stop at the first Gaussian with T (1 - alpha) <= 1e-4 (it and all later dropped).
// Two exact accelerations change no output: a Gaussian is left out of a tile, or of an
// SB x SB sub-block, when no pixel centre there lies in the bounding box of its ellipse
// {alpha >= 1/255}; and exp() is skipped where q exceeds that ellipse's level.
//
// Threads: OpenMP over tiles. The backward pass accumulates per tile into a tile-local
// buffer, then into a per-thread buffer indexed by rank (position in the depth order),
// reduced at the end in thread order: no atomics, and with tiles dealt round-robin
// (static schedule) the gradients are deterministic for a given thread count.
#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int SB = 4;                  // culling sub-block (divides TILE)
constexpr int NSB = (TILE / SB) * (TILE / SB);
constexpr double ALPHA_MAX = 0.99;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double T_MIN = 1e-4;
constexpr int NB = 5;                  // base channels r, g, b, depth, 1
constexpr int NG = 6;                  // d(mx, my, a, b, c, log o)

// One listed Gaussian (by rank), as the compositing loops read it.
template <typename S>
struct Packed {
  S mx, my, a, b, c, o, qmax, ex, ey;
};

struct Grid {
  int width, height, tiles_x, tiles_y;
  Grid(int w, int h) : width(w), height(h), tiles_x((w + TILE - 1) / TILE),
                       tiles_y((h + TILE - 1) / TILE) {}
  int tiles() const { return tiles_x * tiles_y; }
};

template <typename S>
std::vector<Packed<S>> pack(const S* means2d, const S* conics, const S* opac,
                            const int64_t* order, int64_t m) {
  std::vector<Packed<S>> p(m);
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < m; ++r) {
    const int64_t g = order[r];
    Packed<S> e;
    e.mx = means2d[2 * g];
    e.my = means2d[2 * g + 1];
    e.a = conics[3 * g];
    e.b = conics[3 * g + 1];
    e.c = conics[3 * g + 2];
    e.o = opac[g];
    // the ellipse {alpha >= 1/255} = {q <= 2 ln(255 o)} and its bounding box (as tiles.py)
    const double lvl = 2.0 * std::log(std::max(double(e.o) / ALPHA_MIN, 1.0));
    const double det = std::max(double(e.a) * e.c - double(e.b) * e.b, 1e-30);
    e.qmax = S(lvl + 1e-3);  // margin: exp() decides at the boundary
    e.ex = S(std::min(std::sqrt(lvl * e.c / det) * 1.001 + 1e-3, 1e9));
    e.ey = S(std::min(std::sqrt(lvl * e.a / det) * 1.001 + 1e-3, 1e9));
    p[r] = e;
  }
  return p;
}

// Range [t0, t1) of tiles (size `size`) whose pixel centres meet [c - e, c + e].
inline void cells_meeting(double c, double e, int size, int n, int& t0, int& t1) {
  double a = std::ceil((c - e + 0.5) / size - 1.0);
  double b = std::floor((c + e - 0.5) / size + 1.0);
  t0 = int(std::min(std::max(a, 0.0), double(n)));
  t1 = int(std::min(std::max(b, 0.0), double(n)));
}

// Tile rectangle of rank r: the 3-sigma rule intersected with the exact culling box.
template <typename S>
inline void tile_rect(const Packed<S>& e, S radius, const Grid& gr, int rect[4]) {
  const S ts = S(TILE);
  auto clampd = [](S v, int n) { return int(std::min(std::max(double(v), 0.0), double(n))); };
  int x0 = clampd(std::floor((e.mx - radius) / ts), gr.tiles_x);
  int x1 = clampd(std::ceil((e.mx + radius) / ts), gr.tiles_x);
  int y0 = clampd(std::floor((e.my - radius) / ts), gr.tiles_y);
  int y1 = clampd(std::ceil((e.my + radius) / ts), gr.tiles_y);
  int bx0, bx1, by0, by1;
  cells_meeting(e.mx, e.ex, TILE, gr.tiles_x, bx0, bx1);
  cells_meeting(e.my, e.ey, TILE, gr.tiles_y, by0, by1);
  rect[0] = std::max(x0, bx0);
  rect[1] = std::min(x1, bx1);
  rect[2] = std::max(y0, by0);
  rect[3] = std::min(y1, by1);
}

// Counting sort of (tile, rank) pairs by tile; ranks stay in depth order within a tile.
template <typename S>
void bin(const std::vector<Packed<S>>& p, const S* radii_s, const Grid& gr,
         std::vector<int32_t>& offsets, std::vector<int32_t>& ranks) {
  const int64_t m = int64_t(p.size());
  std::vector<int32_t> rects(4 * m);
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < m; ++r) tile_rect(p[r], radii_s[r], gr, &rects[4 * r]);
  offsets.assign(gr.tiles() + 1, 0);
  for (int64_t r = 0; r < m; ++r) {
    const int32_t* q = &rects[4 * r];
    for (int ty = q[2]; ty < q[3]; ++ty)
      for (int tx = q[0]; tx < q[1]; ++tx) offsets[ty * gr.tiles_x + tx + 1]++;
  }
  for (int t = 0; t < gr.tiles(); ++t) offsets[t + 1] += offsets[t];
  ranks.resize(offsets[gr.tiles()]);
  std::vector<int32_t> fill(offsets.begin(), offsets.end() - 1);
  for (int64_t r = 0; r < m; ++r) {
    const int32_t* q = &rects[4 * r];
    for (int ty = q[2]; ty < q[3]; ++ty)
      for (int tx = q[0]; tx < q[1]; ++tx) ranks[fill[ty * gr.tiles_x + tx]++] = int32_t(r);
  }
}

// The tile's Gaussians gathered, and per sub-block the local indices that can reach it.
template <typename S>
struct TileLists {
  std::vector<Packed<S>> g;
  std::vector<const S*> base, feat;
  std::vector<int> sub[NSB];

  void build(const std::vector<Packed<S>>& p, const int32_t* rk, int n, const int64_t* order,
             const S* base_vals, const S* feat_vals, int D, int tx, int ty) {
    g.resize(n);
    base.resize(n);
    feat.resize(n);
    for (auto& s : sub) s.clear();
    constexpr int ns = TILE / SB;
    for (int l = 0; l < n; ++l) {
      const Packed<S>& e = p[rk[l]];
      const int64_t gi = order[rk[l]];
      g[l] = e;
      base[l] = base_vals + NB * gi;
      feat[l] = D > 0 ? feat_vals + int64_t(D) * gi : nullptr;
      int sx0, sx1, sy0, sy1;  // sub-blocks meeting the culling box (tile-relative)
      cells_meeting(double(e.mx) - tx * TILE, e.ex, SB, ns, sx0, sx1);
      cells_meeting(double(e.my) - ty * TILE, e.ey, SB, ns, sy0, sy1);
      for (int sy = sy0; sy < sy1; ++sy)
        for (int sx = sx0; sx < sx1; ++sx) sub[sy * ns + sx].push_back(l);
    }
  }
};

// e^x for x <= 0 in float, branch-free so that loops over pixels vectorise (Cephes-style
// range reduction and polynomial, about 1 ulp); double uses std::exp.
inline float exp_neg(float x) {
  x = std::max(x, -30.0f);  // no denormals (e^-30 is cut anyway)
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  float r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + r + 1.0f;
  int32_t bits = (int32_t(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(float));
  return y * scale;
}
inline double exp_neg(double x) { return std::exp(x); }

constexpr int SBP = SB * SB;  // pixels per sub-block

// Contributors of the pixels of one sub-block, front to back: Gaussian (local index),
// alpha (0.99 where clamped) and weight w = alpha T.
template <typename S>
struct Contribs {
  std::vector<int> idx;  // [SBP, cap]
  std::vector<S> alpha, w;
  int cap = 0;
  int count[SBP];

  void reserve(int n) {
    if (n > cap) {
      cap = n;
      idx.resize(size_t(SBP) * cap);
      alpha.resize(size_t(SBP) * cap);
      w.resize(size_t(SBP) * cap);
    }
  }
};

// Evaluates the sub-block's Gaussians at its pixel centres, vectorised over the pixels.
template <typename S>
void contributors(const TileLists<S>& tl, const std::vector<int>& lst, int x0, int y0,
                  const Grid& gr, Contribs<S>& cb) {
  S px[SBP], py[SBP], T[SBP], al[SBP], wt[SBP];
  int live_n = 0;
  bool live[SBP];
  for (int p = 0; p < SBP; ++p) {
    const int x = x0 + p % SB, y = y0 + p / SB;
    px[p] = S(x + 0.5);
    py[p] = S(y + 0.5);
    T[p] = S(1);
    live[p] = x < gr.width && y < gr.height;
    live_n += live[p];
    cb.count[p] = 0;
  }
  cb.reserve(int(lst.size()));
  const int cap = cb.cap;
  for (int l : lst) {
    if (live_n == 0) break;
    const Packed<S>& e = tl.g[l];
    int hits = 0, stops = 0;
#pragma omp simd reduction(+ : hits, stops)
    for (int p = 0; p < SBP; ++p) {
      const S dx = px[p] - e.mx, dy = py[p] - e.my;
      const S q = e.a * dx * dx + S(2) * e.b * dx * dy + e.c * dy * dy;
      S a = q <= e.qmax ? e.o * exp_neg(S(-0.5) * q) : S(0);
      a = std::min(a, S(ALPHA_MAX));
      const bool use = live[p] && a >= S(ALPHA_MIN);
      const S nT = T[p] * (S(1) - a);
      const bool stop = use && nT <= S(T_MIN);
      const bool take = use && !stop;
      al[p] = a;
      wt[p] = take ? a * T[p] : S(0);
      T[p] = take ? nT : T[p];
      live[p] = live[p] && !stop;
      hits += take;
      stops += stop;
    }
    live_n -= stops;
    if (hits == 0) continue;
    for (int p = 0; p < SBP; ++p) {
      if (wt[p] == S(0)) continue;
      const int k = p * cap + cb.count[p]++;
      cb.idx[k] = l;
      cb.alpha[k] = al[p];
      cb.w[k] = wt[p];
    }
  }
}

// float: the same evaluation with explicit 16-lane vectors (GCC/Clang vector extensions;
// AVX-512 or pairs of AVX2 registers under -march=native), one lane per pixel.
typedef float vf16 __attribute__((vector_size(64)));
typedef int32_t vi16 __attribute__((vector_size(64)));
static_assert(SBP == 16, "the vector path holds one 4x4 sub-block");

inline vf16 exp_neg_v(vf16 x) {  // e^x for x <= 0, as exp_neg
  // e^-30 = 1e-13 is far below 1/255; a lower floor would produce denormals (slow)
  x = x > -30.0f ? x : vf16{} - 30.0f;
  const vf16 nf = x * 1.44269504088896341f - 0.5f;
  const vi16 ni = __builtin_convertvector(nf, vi16);  // trunc: round to nearest for x <= 0
  const vf16 n = __builtin_convertvector(ni, vf16);
  vf16 r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  vf16 y = r * 1.9875691500e-4f + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + r + 1.0f;
  const vi16 bits = (ni + 127) << 23;
  return y * reinterpret_cast<const vf16&>(bits);
}

template <>
void contributors<float>(const TileLists<float>& tl, const std::vector<int>& lst, int x0,
                         int y0, const Grid& gr, Contribs<float>& cb) {
  vf16 px, py, T;
  vi16 live;
  for (int p = 0; p < SBP; ++p) {
    const int x = x0 + p % SB, y = y0 + p / SB;
    px[p] = float(x + 0.5);
    py[p] = float(y + 0.5);
    T[p] = 1.0f;
    live[p] = (x < gr.width && y < gr.height) ? -1 : 0;
    cb.count[p] = 0;
  }
  cb.reserve(int(lst.size()));
  const int cap = cb.cap;
  for (int l : lst) {
    const Packed<float>& e = tl.g[l];
    const vf16 dx = px - e.mx, dy = py - e.my;
    const vf16 q = e.a * dx * dx + (2.0f * e.b) * dx * dy + e.c * dy * dy;
    vf16 a = e.o * exp_neg_v(-0.5f * q);
    a = q <= e.qmax ? a : vf16{};
    a = a < float(ALPHA_MAX) ? a : vf16{} + float(ALPHA_MAX);
    const vf16 nT = T * (1.0f - a);
    const vi16 use = live & (a >= float(ALPHA_MIN));
    const vi16 stop = use & (nT <= float(T_MIN));
    const vi16 take = use & ~stop;
    const vf16 wt = take ? a * T : vf16{};
    T = take ? nT : T;
    live &= ~stop;
    unsigned bits = 0, alive = 0;
    for (int p = 0; p < SBP; ++p) {
      bits |= unsigned(take[p] & 1) << p;
      alive |= unsigned(live[p] & 1) << p;
    }
    while (bits) {
      const int p = __builtin_ctz(bits);
      bits &= bits - 1;
      const int k = p * cap + cb.count[p]++;
      cb.idx[k] = l;
      cb.alpha[k] = a[p];
      cb.w[k] = wt[p];
    }
    if (!alive) break;
  }
}

template <typename S>
struct FwdArgs {
  const S* base_vals;
  const S* feat_vals;
  const int64_t* order;
  const int32_t* pixel_slot;  // [H*W] feature row per pixel (-1: none), or null: row = pixel
  S* rgb;
  S* dsum;
  S* alpha;
  S* feat_out;
  int D;
};

// Sums the contributions of pixel p of the sub-block; writes its outputs.
template <typename S, int DC>
inline void forward_pixel(const TileLists<S>& tl, const Contribs<S>& cb, int p, int64_t pix,
                          const FwdArgs<S>& a) {
  const int D = DC > 0 ? DC : a.D;
  S acc[NB] = {0, 0, 0, 0, 0};
  const int64_t row = a.pixel_slot ? a.pixel_slot[pix] : pix;
  S* fo = (D > 0 && row >= 0) ? a.feat_out + row * D : nullptr;
  S facc[DC > 0 ? DC : 1];
  if (DC > 0)
    for (int d = 0; d < DC; ++d) facc[d] = 0;
  else if (fo)
    std::fill(fo, fo + D, S(0));
  const int n = cb.count[p];
  const int* ids = cb.idx.data() + size_t(p) * cb.cap;
  const S* ws = cb.w.data() + size_t(p) * cb.cap;
  for (int k = 0; k < n; ++k) {
    const int l = ids[k];
    const S w = ws[k];
    const S* v = tl.base[l];
    for (int c = 0; c < NB; ++c) acc[c] += w * v[c];
    if (fo) {
      const S* f = tl.feat[l];
      if (DC > 0) {
#pragma omp simd
        for (int d = 0; d < DC; ++d) facc[d] += w * f[d];
      } else {
#pragma omp simd
        for (int d = 0; d < D; ++d) fo[d] += w * f[d];
      }
    }
  }
  a.rgb[3 * pix] = acc[0];
  a.rgb[3 * pix + 1] = acc[1];
  a.rgb[3 * pix + 2] = acc[2];
  a.dsum[pix] = acc[3];
  a.alpha[pix] = acc[4];
  if (DC > 0 && fo)
    for (int d = 0; d < DC; ++d) fo[d] = facc[d];
}

// Calls fn(sub-block list, x0, y0) for the sub-blocks of tile t.
template <typename F>
inline void for_sub_blocks(int t, const Grid& gr, F&& fn) {
  const int tx = t % gr.tiles_x, ty = t / gr.tiles_x;
  for (int s = 0; s < NSB; ++s) {
    const int x0 = tx * TILE + (s % (TILE / SB)) * SB;
    const int y0 = ty * TILE + (s / (TILE / SB)) * SB;
    if (x0 < gr.width && y0 < gr.height) fn(s, x0, y0);
  }
}

template <typename S, int DC>
void forward_tiles(const std::vector<Packed<S>>& p, const std::vector<int32_t>& offsets,
                   const std::vector<int32_t>& ranks, const Grid& gr, const FwdArgs<S>& a) {
#pragma omp parallel
  {
    TileLists<S> tl;
    Contribs<S> cb;
#pragma omp for schedule(dynamic, 1)
    for (int t = 0; t < gr.tiles(); ++t) {
      const int n = offsets[t + 1] - offsets[t];
      tl.build(p, ranks.data() + offsets[t], n, a.order, a.base_vals, a.feat_vals, a.D,
               t % gr.tiles_x, t / gr.tiles_x);
      for_sub_blocks(t, gr, [&](int s, int x0, int y0) {
        contributors(tl, tl.sub[s], x0, y0, gr, cb);
        for (int q = 0; q < SBP; ++q) {
          const int x = x0 + q % SB, y = y0 + q / SB;
          if (x < gr.width && y < gr.height)
            forward_pixel<S, DC>(tl, cb, q, int64_t(y) * gr.width + x, a);
        }
      });
    }
  }
}

template <typename S>
struct BwdArgs {
  const S* base_vals;
  const S* feat_vals;
  const int64_t* order;
  const int32_t* pixel_slot;
  const S* g_base;  // [H*W, 5]
  const S* g_feat;  // [rows, D] or null
  int D;
  int stride;       // NG + NB + D: one accumulator row
};

// Reverse traversal of pixel p's contributors, accumulating into `local` ([n, stride]).
template <typename S, int DC>
inline void backward_pixel(const TileLists<S>& tl, const Contribs<S>& cb, int p, S px, S py,
                           int64_t pix, const BwdArgs<S>& a, S* local) {
  const int D = DC > 0 ? DC : a.D;
  const int n = cb.count[p];
  if (n == 0) return;
  const int* ids = cb.idx.data() + size_t(p) * cb.cap;
  const S* ws = cb.w.data() + size_t(p) * cb.cap;
  const S* as = cb.alpha.data() + size_t(p) * cb.cap;
  const S* gb = a.g_base + NB * pix;
  const int64_t row = a.pixel_slot ? a.pixel_slot[pix] : pix;
  const S* gf = (D > 0 && a.g_feat && row >= 0) ? a.g_feat + row * D : nullptr;
  S suffix = 0;  // sum over later contributors of w_j <dL/dout, v_j>
  for (int k = n - 1; k >= 0; --k) {
    const int l = ids[k];
    const S w = ws[k], al = as[k];
    const S* v = tl.base[l];
    S* acc = local + int64_t(l) * a.stride;
    S g = 0;
    for (int c = 0; c < NB; ++c) {
      g += gb[c] * v[c];
      acc[NG + c] += w * gb[c];
    }
    if (gf) {
      const S* f = tl.feat[l];
      S* df = acc + NG + NB;
      S gs = 0;
#pragma omp simd reduction(+ : gs)
      for (int d = 0; d < D; ++d) {
        gs += gf[d] * f[d];
        df[d] += w * gf[d];
      }
      g += gs;
    }
    const S wg = w * g;
    // d L / d log(alpha); zero where the 0.99 clamp is active (as composite.py)
    const S dla = al == S(ALPHA_MAX) ? S(0) : wg - al / (S(1) - al) * suffix;
    suffix += wg;
    const Packed<S>& e = tl.g[l];
    const S dx = px - e.mx, dy = py - e.my;
    acc[0] += dla * (e.a * dx + e.b * dy);
    acc[1] += dla * (e.b * dx + e.c * dy);
    acc[2] += S(-0.5) * dla * dx * dx;
    acc[3] -= dla * dx * dy;
    acc[4] += S(-0.5) * dla * dy * dy;
    acc[5] += dla;
  }
}

template <typename S, int DC>
void backward_tiles(const std::vector<Packed<S>>& p, const std::vector<int32_t>& offsets,
                    const std::vector<int32_t>& ranks, const Grid& gr, const BwdArgs<S>& a,
                    std::vector<std::vector<S>>& bufs) {
  const int64_t m = int64_t(p.size());
#pragma omp parallel
  {
    const int tid = omp_get_thread_num();
    std::vector<S>& buf = bufs[tid];
    buf.assign(m * a.stride, S(0));
    TileLists<S> tl;
    Contribs<S> cb;
    std::vector<S> local;
#pragma omp for schedule(static, 1)  // deterministic for a given thread count
    for (int t = 0; t < gr.tiles(); ++t) {
      const int n = offsets[t + 1] - offsets[t];
      if (n == 0) continue;
      const int32_t* rk = ranks.data() + offsets[t];
      tl.build(p, rk, n, a.order, a.base_vals, a.feat_vals, a.D, t % gr.tiles_x,
               t / gr.tiles_x);
      local.assign(int64_t(n) * a.stride, S(0));
      for_sub_blocks(t, gr, [&](int s, int x0, int y0) {
        contributors(tl, tl.sub[s], x0, y0, gr, cb);
        for (int q = 0; q < SBP; ++q) {
          const int x = x0 + q % SB, y = y0 + q / SB;
          if (x < gr.width && y < gr.height)
            backward_pixel<S, DC>(tl, cb, q, S(x + 0.5), S(y + 0.5),
                                  int64_t(y) * gr.width + x, a, local.data());
        }
      });
      for (int l = 0; l < n; ++l) {
        const S* src = local.data() + int64_t(l) * a.stride;
        S* dst = buf.data() + int64_t(rk[l]) * a.stride;
#pragma omp simd
        for (int j = 0; j < a.stride; ++j) dst[j] += src[j];
      }
    }
  }
}

void check(const torch::Tensor& t, const char* name, torch::ScalarType st) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == st, name, " has the wrong dtype");
}

struct Inputs {
  torch::Tensor means2d, conics, opac, base_vals, feat_vals, order, radii, pixel_slot;
  int width, height;
};

Inputs make_inputs(const std::vector<torch::Tensor>& v, int64_t width, int64_t height) {
  TORCH_CHECK(v.size() == 8, "expected 8 tensors");
  Inputs in{v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], int(width), int(height)};
  const auto st = in.means2d.scalar_type();
  check(in.means2d, "means2d", st);
  check(in.conics, "conics", st);
  check(in.opac, "opacities", st);
  check(in.base_vals, "base_vals", st);
  check(in.feat_vals, "feat_vals", st);
  check(in.order, "order", torch::kLong);
  check(in.radii, "radii", st);
  if (in.pixel_slot.numel() > 0) check(in.pixel_slot, "pixel_slot", torch::kInt);
  TORCH_CHECK(in.base_vals.size(1) == NB, "base_vals must be [N,5]");
  return in;
}

// Binning shared by both passes: the packed Gaussians (by rank), tile offsets and lists.
template <typename S>
struct Binned {
  std::vector<Packed<S>> p;
  std::vector<int32_t> offsets, ranks;
  Binned(const Inputs& in, const Grid& gr) {
    const int64_t m = in.order.numel();
    p = pack<S>(in.means2d.data_ptr<S>(), in.conics.data_ptr<S>(), in.opac.data_ptr<S>(),
                in.order.data_ptr<int64_t>(), m);
    bin<S>(p, in.radii.data_ptr<S>(), gr, offsets, ranks);
  }
};

template <typename S, int DC>
void run_forward(const Inputs& in, const Grid& gr, std::vector<torch::Tensor>& out) {
  Binned<S> bn(in, gr);
  FwdArgs<S> a{in.base_vals.data_ptr<S>(), in.feat_vals.data_ptr<S>(),
               in.order.data_ptr<int64_t>(),
               in.pixel_slot.numel() ? in.pixel_slot.data_ptr<int32_t>() : nullptr,
               out[0].data_ptr<S>(), out[1].data_ptr<S>(), out[2].data_ptr<S>(),
               out[3].data_ptr<S>(), int(in.feat_vals.size(1))};
  forward_tiles<S, DC>(bn.p, bn.offsets, bn.ranks, gr, a);
}

// Forward. tensors: means2d [N,2], conics [N,3], opacities [N], base_vals [N,5],
// feat_vals [N,D], order [M] (listed Gaussians, front to back), radii [M] (of order, in
// the Gaussians' dtype), pixel_slot [H*W] int32 or empty. feat_rows: rows of the
// feature output (H*W when pixel_slot is empty; D == 0: no features).
// Returns rgb [H,W,3], dsum [H,W], alpha [H,W], features [feat_rows, D].
std::vector<torch::Tensor> forward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                   int64_t height, int64_t feat_rows) {
  Inputs in = make_inputs(tensors, width, height);
  Grid gr(in.width, in.height);
  const int64_t D = in.feat_vals.size(1);
  auto opt = in.means2d.options();
  // every pixel of the image is written (zero in tiles without Gaussians); the rows of a
  // feature subset are all written too (each belongs to one pixel)
  const bool any = in.order.numel() > 0;
  auto alloc = [&](at::IntArrayRef shape) {
    return any ? torch::empty(shape, opt) : torch::zeros(shape, opt);
  };
  std::vector<torch::Tensor> out{alloc({height, width, 3}), alloc({height, width}),
                                 alloc({height, width}), alloc({feat_rows, D})};
  if (!any) return out;
  AT_DISPATCH_FLOATING_TYPES(in.means2d.scalar_type(), "gsplatloc_forward", [&] {
    if (D == 64)
      run_forward<scalar_t, 64>(in, gr, out);
    else
      run_forward<scalar_t, 0>(in, gr, out);
  });
  return out;
}

template <typename S, int DC>
void run_backward(const Inputs& in, const Grid& gr, const torch::Tensor& g_base,
                  const torch::Tensor& g_feat, std::vector<torch::Tensor>& out) {
  Binned<S> bn(in, gr);
  const int D = int(in.feat_vals.size(1));
  BwdArgs<S> a{in.base_vals.data_ptr<S>(), in.feat_vals.data_ptr<S>(),
               in.order.data_ptr<int64_t>(),
               in.pixel_slot.numel() ? in.pixel_slot.data_ptr<int32_t>() : nullptr,
               g_base.data_ptr<S>(), g_feat.numel() ? g_feat.data_ptr<S>() : nullptr, D,
               NG + NB + D};
  std::vector<std::vector<S>> bufs(omp_get_max_threads());
  backward_tiles<S, DC>(bn.p, bn.offsets, bn.ranks, gr, a, bufs);
  const int64_t m = in.order.numel();
  const int64_t* order = in.order.data_ptr<int64_t>();
  S* dm = out[0].data_ptr<S>();
  S* dcn = out[1].data_ptr<S>();
  S* dop = out[2].data_ptr<S>();
  S* dbase = out[3].data_ptr<S>();
  S* dfeat = out[4].data_ptr<S>();
  const int nt = int(bufs.size());
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < m; ++r) {
    const int64_t g = order[r];
    S row[NG + NB];
    for (int j = 0; j < NG + NB; ++j) row[j] = 0;
    S* df = dfeat + int64_t(D) * g;
    for (int t = 0; t < nt; ++t) {
      if (bufs[t].empty()) continue;
      const S* src = bufs[t].data() + r * a.stride;
      for (int j = 0; j < NG + NB; ++j) row[j] += src[j];
#pragma omp simd
      for (int d = 0; d < D; ++d) df[d] += src[NG + NB + d];
    }
    dm[2 * g] = row[0];
    dm[2 * g + 1] = row[1];
    for (int j = 0; j < 3; ++j) dcn[3 * g + j] = row[2 + j];
    dop[g] = row[5] / std::max(bn.p[r].o, S(ALPHA_MIN));
    for (int j = 0; j < NB; ++j) dbase[NB * g + j] = row[NG + j];
  }
}

// Backward. tensors as forward; g_base [H*W,5]; g_feat [feat_rows, D] or empty.
// Returns d means2d [N,2], d conics [N,3], d opacities [N], d base_vals [N,5],
// d feat_vals [N,D] (zero for Gaussians not in `order`).
std::vector<torch::Tensor> backward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                    int64_t height, const torch::Tensor& g_base,
                                    const torch::Tensor& g_feat) {
  Inputs in = make_inputs(tensors, width, height);
  Grid gr(in.width, in.height);
  check(g_base, "g_base", in.means2d.scalar_type());
  if (g_feat.numel()) check(g_feat, "g_feat", in.means2d.scalar_type());
  std::vector<torch::Tensor> out{torch::zeros_like(in.means2d), torch::zeros_like(in.conics),
                                 torch::zeros_like(in.opac), torch::zeros_like(in.base_vals),
                                 torch::zeros_like(in.feat_vals)};
  if (in.order.numel() == 0) return out;
  const int64_t D = in.feat_vals.size(1);
  AT_DISPATCH_FLOATING_TYPES(in.means2d.scalar_type(), "gsplatloc_backward", [&] {
    if (D == 64)
      run_backward<scalar_t, 64>(in, gr, g_base, g_feat, out);
    else
      run_backward<scalar_t, 0>(in, gr, g_base, g_feat, out);
  });
  return out;
}

// Tile list lengths [tiles_y, tiles_x] (for tests and benchmarks).
torch::Tensor tile_counts(const std::vector<torch::Tensor>& tensors, int64_t width,
                          int64_t height) {
  Inputs in = make_inputs(tensors, width, height);
  Grid gr(in.width, in.height);
  auto res = torch::zeros({gr.tiles_y, gr.tiles_x}, torch::kLong);
  if (in.order.numel() == 0) return res;
  AT_DISPATCH_FLOATING_TYPES(in.means2d.scalar_type(), "gsplatloc_tile_counts", [&] {
    Binned<scalar_t> bn(in, gr);
    int64_t* r = res.data_ptr<int64_t>();
    for (int t = 0; t < gr.tiles(); ++t) r[t] = bn.offsets[t + 1] - bn.offsets[t];
  });
  return res;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "composite forward (CPU)");
  m.def("backward", &backward, "composite backward (CPU)");
  m.def("tile_counts", &tile_counts, "tile list lengths");
  m.def("num_threads", []() { return omp_get_max_threads(); });
}
