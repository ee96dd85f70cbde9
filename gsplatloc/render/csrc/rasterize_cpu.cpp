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
// Data layout: a tile's listed Gaussians are gathered (TileLists: parameters, base and
// feature rows copied contiguously); each 4x4 sub-block is one 16-lane vector (lane p =
// pixel (p % 4, p / 4)); its contributions are dense rows, one per Gaussian that reaches
// one of its pixels: lane mask, 16 weights w = alpha T, 16 alphas (Rows). The forward
// sums w * values per lane; the backward scans the rows back to front, vectorised over
// the lanes, with the pixels' feature gradients transposed to [D, 16] for the dots
// (float: the dots and the feature-gradient sums of all of a sub-block's rows computed
// first, as register-blocked products: row_dots_f, row_feature_grads_f64).
//
// Threads: OpenMP over blocks of 2 x 2 tiles, dealt dynamically. The backward pass
// accumulates per block into a block-local buffer, stored per block, and the blocks' sums
// are added per Gaussian in block order at the end: no atomics, and the gradients are the
// same, bit for bit, for any thread count and schedule.
#include <torch/types.h>

#include <omp.h>
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <type_traits>
#include <utility>
#include <vector>
#if defined(__linux__)
#include <sys/mman.h>
#endif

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

static_assert(sizeof(Packed<float>) == 9 * sizeof(float) && sizeof(Packed<double>) == 9 * sizeof(double),
              "Packed is stored as [M, 9] tensors");

template <typename S>
void pack(const S* means2d, const S* conics, const S* opac, const int64_t* order, int64_t m,
          Packed<S>* p) {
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
// Parallel over NCHUNK fixed chunks of consecutive ranks: each chunk counts its pairs per
// tile, the prefix sums give every (chunk, tile) its start, and each chunk fills its
// part; chunk k's ranks precede chunk k+1's in every tile, so the lists are those of a
// serial pass. Returns offsets [tiles + 1] and ranks [pairs] (int32).
constexpr int NCHUNK = 16;

template <typename S>
std::pair<torch::Tensor, torch::Tensor> bin(const Packed<S>* p, int64_t m, const S* radii_s,
                                            const Grid& gr) {
  const int nt = gr.tiles();
  std::vector<int32_t> rects(4 * m);
  std::vector<int32_t> start(size_t(NCHUNK) * nt, 0);  // per chunk: count, then fill position
  auto chunk = [m](int k) { return m * k / NCHUNK; };
#pragma omp parallel for schedule(static)
  for (int k = 0; k < NCHUNK; ++k) {
    int32_t* c = &start[size_t(k) * nt];
    for (int64_t r = chunk(k); r < chunk(k + 1); ++r) {
      int32_t* q = &rects[4 * r];
      tile_rect(p[r], radii_s[r], gr, q);
      for (int ty = q[2]; ty < q[3]; ++ty)
        for (int tx = q[0]; tx < q[1]; ++tx) c[ty * gr.tiles_x + tx]++;
    }
  }
  auto offsets_t = torch::empty({nt + 1}, torch::kInt);
  int32_t* offsets = offsets_t.data_ptr<int32_t>();
  int64_t pos = 0;
  for (int t = 0; t < nt; ++t) {
    offsets[t] = int32_t(pos);
    for (int k = 0; k < NCHUNK; ++k) {
      const int32_t n = start[size_t(k) * nt + t];
      start[size_t(k) * nt + t] = int32_t(pos);
      pos += n;
    }
  }
  TORCH_CHECK(pos < (int64_t(1) << 31), "too many (tile, Gaussian) pairs for int32 lists");
  offsets[nt] = int32_t(pos);
  auto ranks_t = torch::empty({pos}, torch::kInt);
  int32_t* ranks = ranks_t.data_ptr<int32_t>();
#pragma omp parallel for schedule(static)
  for (int k = 0; k < NCHUNK; ++k) {
    int32_t* f = &start[size_t(k) * nt];
    for (int64_t r = chunk(k); r < chunk(k + 1); ++r) {
      const int32_t* q = &rects[4 * r];
      for (int ty = q[2]; ty < q[3]; ++ty)
        for (int tx = q[0]; tx < q[1]; ++tx) ranks[f[ty * gr.tiles_x + tx]++] = int32_t(r);
    }
  }
  return {offsets_t, ranks_t};
}

// The tile's Gaussians gathered, and per sub-block the local indices that can reach it.
// Their base channels and features are copied into contiguous tile-local rows (`vals`,
// [n, NB + D]): the compositing loops read them once per sub-block, and scattered rows
// of the [N, D] input would miss the caches each time. Both passes gather a block of
// SPAN x SPAN tiles at once (build_block): a Gaussian listed in several of its tiles is
// copied once (fewer scattered reads; in the backward its sums leave the block once), and
// enters the lists of a tile's sub-blocks only where that tile listed it, so that every
// pixel sees the Gaussians of its own tile's list, in its order: the outputs of a per-tile
// pass, bit for bit.
constexpr int SPAN = 2;

// The grid's blocks of SPAN x SPAN tiles: per row, and in all (block b: row b / blocks_x).
inline int blocks_x(const Grid& gr) { return (gr.tiles_x + SPAN - 1) / SPAN; }
inline int blocks(const Grid& gr) { return blocks_x(gr) * ((gr.tiles_y + SPAN - 1) / SPAN); }

template <typename S>
struct TileLists {
  std::vector<Packed<S>> g;
  std::vector<const S*> base, feat;
  std::vector<S> vals;
  std::vector<int> sub[SPAN * SPAN * NSB];  // sub-block (sy, sx) of the block: sy * ns + sx
  std::vector<int32_t> uniq;                // build_block: the block's ranks, ascending
  std::vector<uint8_t> tiles;               //   and the bit mask of the tiles listing each
  static constexpr int ns = SPAN * (TILE / SB);  // sub-blocks per side of the block

  // The block of SPAN x SPAN tiles whose first tile is (tx0, ty0): the union of their
  // lists (tile b = (ty - ty0) * SPAN + (tx - tx0), list lists[b][0, lens[b]), ascending).
  void build_block(const Packed<S>* p, const int32_t* const lists[SPAN * SPAN],
                   const int lens[SPAN * SPAN], const int64_t* order, const S* base_vals,
                   const S* feat_vals, int D, int tx0, int ty0) {
    constexpr int NT = SPAN * SPAN;
    int total = 0;
    for (int b = 0; b < NT; ++b) total += lens[b];
    uniq.resize(total);
    tiles.resize(total);
    int pos[NT] = {}, n = 0;
    for (;;) {  // merge of the sorted lists, equal ranks once with the bits of their tiles
      int32_t r = INT32_MAX;
      for (int b = 0; b < NT; ++b)
        if (pos[b] < lens[b]) r = std::min(r, lists[b][pos[b]]);
      if (r == INT32_MAX) break;
      uint8_t bits = 0;
      for (int b = 0; b < NT; ++b)
        if (pos[b] < lens[b] && lists[b][pos[b]] == r) {
          bits |= uint8_t(1u << b);
          ++pos[b];
        }
      uniq[n] = r;
      tiles[n++] = bits;
    }
    fill(p, uniq.data(), tiles.data(), n, order, base_vals, feat_vals, D, tx0 * TILE,
         ty0 * TILE);
  }

 private:
  // Rows of the block's ranks rk[0, n), those of row l listed by the block's tiles in the
  // bits of bits[l]; the block's pixel (0, 0) is (x0, y0).
  void fill(const Packed<S>* p, const int32_t* rk, const uint8_t* bits, int n,
            const int64_t* order, const S* base_vals, const S* feat_vals, int D, int x0,
            int y0) {
    g.resize(n);
    base.resize(n);
    feat.resize(n);
    const int row = NB + D;
    vals.resize(size_t(n) * row);
    for (int i = 0; i < ns * ns; ++i) sub[i].clear();
    constexpr int tsb = TILE / SB;  // sub-blocks per tile side
    constexpr int AHEAD = 8;  // the ranks are scattered: prefetch their rows
    for (int l = 0; l < std::min(n, 2 * AHEAD); ++l) __builtin_prefetch(&order[rk[l]]);
    for (int l = 0; l < n; ++l) {
      if (l + AHEAD < n) {
        __builtin_prefetch(&p[rk[l + AHEAD]]);
        __builtin_prefetch(&order[rk[l + 2 * AHEAD < n ? l + 2 * AHEAD : l + AHEAD]]);
        const int64_t gn = order[rk[l + AHEAD]];
        __builtin_prefetch(base_vals + NB * gn);
        const char* f = reinterpret_cast<const char*>(feat_vals + int64_t(D) * gn);
        for (size_t o = 0; o < D * sizeof(S); o += 64) __builtin_prefetch(f + o);
      }
      const Packed<S>& e = p[rk[l]];
      const int64_t gi = order[rk[l]];
      g[l] = e;
      S* v = vals.data() + size_t(l) * row;
      std::copy(base_vals + NB * gi, base_vals + NB * (gi + 1), v);
      std::copy(feat_vals + int64_t(D) * gi, feat_vals + int64_t(D) * (gi + 1), v + NB);
      base[l] = v;
      feat[l] = D > 0 ? v + NB : nullptr;
      int sx0, sx1, sy0, sy1;  // sub-blocks meeting the culling box (block-relative)
      cells_meeting(double(e.mx) - x0, e.ex, SB, ns, sx0, sx1);
      cells_meeting(double(e.my) - y0, e.ey, SB, ns, sy0, sy1);
      const unsigned listed = bits[l];  // the tiles (of the block) listing it
      for (int sy = sy0; sy < sy1; ++sy)
        for (int sx = sx0; sx < sx1; ++sx)
          if ((listed >> ((sy / tsb) * SPAN + sx / tsb)) & 1) sub[sy * ns + sx].push_back(l);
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

constexpr int SBP = SB * SB;  // pixels per sub-block (lanes of the vector loops)
static_assert(SBP == 16, "the vector code holds one 4x4 sub-block in 16 lanes");

// The 16 pixels of one sub-block, lane p = (x0 + p % SB, y0 + p / SB).
template <typename S>
struct Lanes {
  S px[SBP], py[SBP];   // pixel centres
  int64_t pix[SBP];     // flat pixel index, -1 outside the image
  uint32_t valid = 0;   // bit p: lane p inside the image

  Lanes(int x0, int y0, const Grid& gr) {
    for (int p = 0; p < SBP; ++p) {
      const int x = x0 + p % SB, y = y0 + p / SB;
      px[p] = S(x + 0.5);
      py[p] = S(y + 0.5);
      const bool in = x < gr.width && y < gr.height;
      pix[p] = in ? int64_t(y) * gr.width + x : -1;
      valid |= uint32_t(in) << p;
    }
  }
};

// The sub-block's contributions as dense rows, front to back: one row per listed
// Gaussian that contributes to at least one of the 16 pixels, holding its tile-local
// index, the bit mask of the pixels it contributes to, and per lane its weight
// w = alpha T (0 where it does not contribute) and alpha (0.99 where clamped).
template <typename S>
struct Rows {
  std::vector<int> idx;
  std::vector<uint32_t> mask;
  std::vector<S> w, alpha;  // [cap, 16]
  int n = 0, cap = 0;

  void reserve(int m) {
    if (m > cap) {
      cap = m;
      idx.resize(cap);
      mask.resize(cap);
      w.resize(size_t(cap) * SBP);
      alpha.resize(size_t(cap) * SBP);
    }
    n = 0;
  }
  const S* w_row(int r) const { return w.data() + size_t(r) * SBP; }
  const S* alpha_row(int r) const { return alpha.data() + size_t(r) * SBP; }
};

// Evaluates the sub-block's Gaussians (list `lst`, front to back) at its pixel centres,
// vectorised over the 16 lanes, and fills `rw`; stops when every pixel has stopped.
template <typename S>
void sub_block_rows(const TileLists<S>& tl, const std::vector<int>& lst, const Lanes<S>& ln,
                    Rows<S>& rw) {
  S T[SBP], al[SBP], wt[SBP];
  bool live[SBP];
  for (int p = 0; p < SBP; ++p) {
    T[p] = S(1);
    live[p] = (ln.valid >> p) & 1;
  }
  rw.reserve(int(lst.size()));
  int live_n = __builtin_popcount(ln.valid);
  for (int l : lst) {
    if (live_n == 0) break;
    const Packed<S>& e = tl.g[l];
    uint32_t take_bits = 0;
    int stops = 0;
    for (int p = 0; p < SBP; ++p) {
      const S dx = ln.px[p] - e.mx, dy = ln.py[p] - e.my;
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
      take_bits |= uint32_t(take) << p;
      stops += stop;
    }
    live_n -= stops;
    if (take_bits == 0) continue;
    const int r = rw.n++;
    rw.idx[r] = l;
    rw.mask[r] = take_bits;
    std::copy(wt, wt + SBP, rw.w.data() + size_t(r) * SBP);
    std::copy(al, al + SBP, rw.alpha.data() + size_t(r) * SBP);
  }
}

// float: vectors of the machine's native width (GCC/Clang vector extensions): 16 lanes
// with AVX-512, 8 otherwise (AVX2). A 4x4 sub-block is NV = 16 / VL of them. (Wider
// vector types than the hardware's are lowered through the stack, many times slower.)
#if defined(__AVX512F__)
constexpr int VL = 16;
#else
constexpr int VL = 8;
#endif
constexpr int NV = SBP / VL;
typedef float vfN __attribute__((vector_size(4 * VL)));
typedef int32_t viN __attribute__((vector_size(4 * VL)));
// 16-lane vectors: the AVX-512 shuffle trees below
typedef float vf16 __attribute__((vector_size(64)));

inline vfN exp_neg_v(vfN x) {  // e^x for x <= 0, as exp_neg
  // e^-30 = 1e-13 is far below 1/255; a lower floor would produce denormals (slow)
  x = x > -30.0f ? x : vfN{} - 30.0f;
  const vfN nf = x * 1.44269504088896341f - 0.5f;
  const viN ni = __builtin_convertvector(nf, viN);  // trunc: round to nearest for x <= 0
  const vfN n = __builtin_convertvector(ni, vfN);
  vfN r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  vfN y = r * 1.9875691500e-4f + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + r + 1.0f;
  const viN bits = (ni + 127) << 23;
  return y * reinterpret_cast<const vfN&>(bits);
}

inline vfN loadN(const float* p) {
  vfN v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
inline void storeN(float* p, vfN v) { std::memcpy(p, &v, sizeof(v)); }
inline vf16 load16(const float* p) {
  vf16 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
inline void store16(float* p, vf16 v) { std::memcpy(p, &v, sizeof(v)); }

// Bit p set where lane p of the comparison result is true.
inline uint32_t lane_bits(viN m) {
#if defined(__AVX512F__)
  return _mm512_movepi32_mask(reinterpret_cast<__m512i&>(m));
#elif defined(__AVX2__)
  return uint32_t(_mm256_movemask_ps(reinterpret_cast<__m256&>(m)));
#else
  uint32_t b = 0;
  for (int p = 0; p < VL; ++p) b |= uint32_t(m[p] & 1) << p;
  return b;
#endif
}

template <>
void sub_block_rows<float>(const TileLists<float>& tl, const std::vector<int>& lst,
                           const Lanes<float>& ln, Rows<float>& rw) {
  vfN px[NV], py[NV], T[NV];
  viN live[NV];
  for (int k = 0; k < NV; ++k) {
    px[k] = loadN(ln.px + k * VL);
    py[k] = loadN(ln.py + k * VL);
    T[k] = vfN{} + 1.0f;
    for (int p = 0; p < VL; ++p) live[k][p] = ((ln.valid >> (k * VL + p)) & 1) ? -1 : 0;
  }
  uint32_t alive = ln.valid;
  rw.reserve(int(lst.size()));
  // In chunks of CH listed Gaussians: first their alphas (independent of each other: the
  // exps' long polynomial chains overlap), then the compositing front to back (a short
  // chain through T). The same operations per lane as one pass: the same rows bit for bit;
  // at most a chunk of alphas computed past the point where every pixel has stopped.
  constexpr int CH = 16;
  vfN al[CH][NV];
  int li[CH];
  const int n = int(lst.size());
  for (int c0 = 0; c0 < n && alive; c0 += CH) {
    const int c1 = std::min(n, c0 + CH);
    int m = 0;
    for (int c = c0; c < c1; ++c) {
      const int l = lst[c];
      const Packed<float>& e = tl.g[l];
      vfN q[NV];
      viN near{};
      for (int k = 0; k < NV; ++k) {
        const vfN dx = px[k] - e.mx, dy = py[k] - e.my;
        q[k] = e.a * dx * dx + (2.0f * e.b) * dx * dy + e.c * dy * dy;
        near |= q[k] <= e.qmax;
      }
      // no pixel centre inside its ellipse {alpha >= 1/255} (the culling box holds the
      // ellipse, not only it): no row, nothing changes; skip the exp
      if (!lane_bits(near)) continue;
      for (int k = 0; k < NV; ++k) {
        vfN ak = e.o * exp_neg_v(-0.5f * q[k]);
        ak = q[k] <= e.qmax ? ak : vfN{};
        al[m][k] = ak < float(ALPHA_MAX) ? ak : vfN{} + float(ALPHA_MAX);
      }
      li[m++] = l;
    }
    for (int i = 0; i < m && alive; ++i) {
      vfN wt[NV];
      uint32_t bits = 0, still = 0;
      for (int k = 0; k < NV; ++k) {
        const vfN ak = al[i][k];
        const vfN nT = T[k] * (1.0f - ak);
        const viN use = live[k] & (ak >= float(ALPHA_MIN));
        const viN stop = use & (nT <= float(T_MIN));
        const viN take = use & ~stop;
        live[k] &= ~stop;
        still |= lane_bits(live[k]) << (k * VL);
        bits |= lane_bits(take) << (k * VL);
        wt[k] = take ? ak * T[k] : vfN{};
        T[k] = take ? nT : T[k];
      }
      alive = still;
      if (!bits) continue;
      const int r = rw.n++;
      rw.idx[r] = li[i];
      rw.mask[r] = bits;
      for (int k = 0; k < NV; ++k) {
        storeN(rw.w.data() + size_t(r) * SBP + k * VL, wt[k]);
        storeN(rw.alpha.data() + size_t(r) * SBP + k * VL, al[i][k]);
      }
    }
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

// Feature row of every lane (-1: none) and the mask of the lanes that have one.
template <typename S, typename A>
inline uint32_t feature_rows(const Lanes<S>& ln, const A& a, int64_t row[SBP]) {
  uint32_t m = 0;
  for (int p = 0; p < SBP; ++p) {
    row[p] = ln.pix[p] < 0 ? -1 : a.pixel_slot ? a.pixel_slot[ln.pix[p]] : ln.pix[p];
    m |= uint32_t(row[p] >= 0) << p;
  }
  return a.D > 0 ? m : 0;
}

// The features of the lanes in `fmask`: facc[p, :] = sum over rows of w[p] f (front to
// back), as rank-1 updates over the contributing lanes only.
template <typename S>
void features_sparse(const TileLists<S>& tl, const Rows<S>& rw, uint32_t fmask, int D,
                     S* facc) {
  std::fill(facc, facc + size_t(SBP) * D, S(0));
  for (int r = 0; r < rw.n; ++r) {
    const S* f = tl.feat[rw.idx[r]];
    const S* w = rw.w_row(r);
    for (uint32_t bits = rw.mask[r] & fmask; bits; bits &= bits - 1) {
      const int p = __builtin_ctz(bits);
      const S wp = w[p];
      S* o = facc + size_t(p) * D;
#pragma omp simd
      for (int d = 0; d < D; ++d) o[d] += wp * f[d];
    }
  }
}

// float, D = 64: the same sums per group of 4 lanes (one pixel row of the sub-block) in
// vector registers, updated densely by every row that reaches the group (w = 0 adds an
// exact 0: the sums are those of features_sparse). Per group the rows that reach it are
// first gathered (feature pointer, the group's 4 weights) so that the register loops run
// without a test per row; then per chunk of channels [4 lanes, V vectors] accumulate in
// registers (AVX-512: all 64 channels in 4 x 4 of its 32 registers; AVX2: chunks of 24, 24
// and 16, 4 x 3 accumulators, the 3 feature vectors and a broadcast in its 16) and are
// stored straight into the output rows dst[p] (null: no feature row).
template <int V>
inline void features_chunk(const float* const* fp, const float* wc, int m, int c0,
                           float* const dst[4]) {
  vfN acc[4][V] = {};
  for (int i = 0; i < m; ++i) {
    const float* f = fp[i] + c0;
    vfN fv[V];
    for (int k = 0; k < V; ++k) fv[k] = loadN(f + VL * k);
    const float* w = wc + 4 * i;
    for (int j = 0; j < 4; ++j) {
      const float wj = w[j];
      for (int k = 0; k < V; ++k) acc[j][k] += wj * fv[k];
    }
  }
  for (int j = 0; j < 4; ++j)
    if (float* o = dst[j])
      for (int k = 0; k < V; ++k) storeN(o + c0 + VL * k, acc[j][k]);
}

inline void features_f64(const TileLists<float>& tl, const Rows<float>& rw, uint32_t fmask,
                         float* const dst[SBP], std::vector<const float*>& fp,
                         std::vector<float>& wc) {
  constexpr int NQ = SBP / 4;
  if (int(fp.size()) < NQ * rw.n) {
    fp.resize(size_t(NQ) * rw.n);
    wc.resize(size_t(4 * NQ) * rw.n);
  }
  // one pass over the rows, branch-free: every row is written to each group's list and
  // kept (its count advanced) where it reaches the group
  int m[NQ] = {};
  const float** fq[NQ];
  float* wq[NQ];
  for (int q = 0; q < NQ; ++q) {
    fq[q] = fp.data() + size_t(q) * rw.n;
    wq[q] = wc.data() + size_t(4 * q) * rw.n;
  }
  for (int r = 0; r < rw.n; ++r) {
    const float* f = tl.feat[rw.idx[r]];
    const float* w = rw.w_row(r);
    const uint32_t mk = rw.mask[r];
    for (int q = 0; q < NQ; ++q) {
      fq[q][m[q]] = f;
      std::memcpy(wq[q] + 4 * m[q], w + 4 * q, 4 * sizeof(float));
      m[q] += ((mk >> (4 * q)) & 15) != 0;
    }
  }
  for (int q = 0; q < NQ; ++q) {
    if (!((fmask >> (4 * q)) & 15)) continue;
    float* const* d = dst + 4 * q;
#if defined(__AVX512F__)
    features_chunk<4>(fq[q], wq[q], m[q], 0, d);
#else
    static_assert(VL == 8, "the chunks below are 8-float vectors");
    features_chunk<3>(fq[q], wq[q], m[q], 0, d);
    features_chunk<3>(fq[q], wq[q], m[q], 24, d);
    features_chunk<2>(fq[q], wq[q], m[q], 48, d);
#endif
  }
}

// Forward of one sub-block from its rows: the base channels vectorised over the lanes,
// the features as rank-1 updates f_l w_l[p] of the [16, D] accumulator `facc` over the
// contributing lanes only (front to back per pixel: the sums of the torch backend).
template <typename S, int DC>
void forward_sub_block(const TileLists<S>& tl, const Rows<S>& rw, const Lanes<S>& ln,
                       const FwdArgs<S>& a, S* facc, std::vector<const S*>& fp, std::vector<S>& wc) {
  const int D = DC > 0 ? DC : a.D;
  S acc[NB][SBP] = {};
  for (int r = 0; r < rw.n; ++r) {
    const S* v = tl.base[rw.idx[r]];
    const S* w = rw.w_row(r);
    for (int c = 0; c < NB; ++c) {
      const S vc = v[c];
#pragma omp simd
      for (int p = 0; p < SBP; ++p) acc[c][p] += w[p] * vc;
    }
  }
  for (int p = 0; p < SBP; ++p) {
    const int64_t pix = ln.pix[p];
    if (pix < 0) continue;
    a.rgb[3 * pix] = acc[0][p];
    a.rgb[3 * pix + 1] = acc[1][p];
    a.rgb[3 * pix + 2] = acc[2][p];
    a.dsum[pix] = acc[3][p];
    a.alpha[pix] = acc[4][p];
  }
  int64_t row[SBP];
  const uint32_t fmask = feature_rows(ln, a, row);
  if (!fmask) return;
  if constexpr (std::is_same<S, float>::value && DC == 64) {
    // the sums go to a sub-block buffer (facc, [16, 64]), then whole rows to the output
    // with streaming stores: no read of the destination lines for ownership (a 640x480
    // feature image is 79 MB written once) where the rows are 32-byte aligned
    float* dst[SBP];
    for (int p = 0; p < SBP; ++p) dst[p] = (fmask >> p) & 1 ? facc + size_t(p) * D : nullptr;
    features_f64(tl, rw, fmask, dst, fp, wc);
    for (uint32_t bits = fmask; bits; bits &= bits - 1) {
      const int p = __builtin_ctz(bits);
      float* o = a.feat_out + row[p] * D;
      const float* src = facc + size_t(p) * D;
#if defined(__AVX2__) || defined(__AVX512F__)
      if ((reinterpret_cast<uintptr_t>(o) & 31) == 0) {
        for (int d = 0; d < 64; d += 8) _mm256_stream_ps(o + d, _mm256_loadu_ps(src + d));
        continue;
      }
#endif
      std::copy(src, src + D, o);
    }
    return;
  }
  features_sparse(tl, rw, fmask, D, facc);
  for (uint32_t bits = fmask; bits; bits &= bits - 1) {
    const int p = __builtin_ctz(bits);
    std::copy(facc + size_t(p) * D, facc + size_t(p + 1) * D, a.feat_out + row[p] * D);
  }
}

// Calls fn(sub-block index, x0, y0) for the sub-blocks inside the image of the block of
// SPAN x SPAN tiles whose first tile is (tx0, ty0).
template <typename F>
inline void for_sub_blocks(int tx0, int ty0, const Grid& gr, F&& fn) {
  constexpr int ns = TileLists<float>::ns;  // sub-blocks per side, indexed as TileLists::sub
  for (int s = 0; s < ns * ns; ++s) {
    const int x0 = tx0 * TILE + (s % ns) * SB;
    const int y0 = ty0 * TILE + (s / ns) * SB;
    if (x0 < gr.width && y0 < gr.height) fn(s, x0, y0);
  }
}

// The tile lists of block blk (blocks of SPAN x SPAN tiles, bx per row) for
// TileLists::build_block: its first tile (tx0, ty0); returns their total length.
inline int block_lists(int blk, int bx, const int32_t* offsets, const int32_t* ranks,
                       const Grid& gr, const int32_t* lists[SPAN * SPAN], int lens[SPAN * SPAN],
                       int& tx0, int& ty0) {
  tx0 = (blk % bx) * SPAN;
  ty0 = (blk / bx) * SPAN;
  int total = 0;
  for (int b = 0; b < SPAN * SPAN; ++b) {
    const int tx = tx0 + b % SPAN, ty = ty0 + b / SPAN;
    const bool in = tx < gr.tiles_x && ty < gr.tiles_y;
    const int t = ty * gr.tiles_x + tx;
    lists[b] = in ? ranks + offsets[t] : ranks;
    lens[b] = in ? offsets[t + 1] - offsets[t] : 0;
    total += lens[b];
  }
  return total;
}

template <typename S, int DC>
void forward_tiles(const Packed<S>* p, const int32_t* offsets, const int32_t* ranks,
                   const Grid& gr, const FwdArgs<S>& a) {
  // blocks of SPAN x SPAN tiles (TileLists::build_block)
  const int bx = blocks_x(gr), nblk = blocks(gr);
#pragma omp parallel
  {
    TileLists<S> tl;
    Rows<S> rw;
    std::vector<S> facc(size_t(SBP) * std::max(a.D, 1));
    std::vector<const S*> fp;  // features_f64's gathered rows
    std::vector<S> wc;
#pragma omp for schedule(dynamic, 1)
    for (int blk = 0; blk < nblk; ++blk) {
      const int32_t* lists[SPAN * SPAN];
      int lens[SPAN * SPAN], tx0, ty0;
      block_lists(blk, bx, offsets, ranks, gr, lists, lens, tx0, ty0);
      tl.build_block(p, lists, lens, a.order, a.base_vals, a.feat_vals, a.D, tx0, ty0);
      for_sub_blocks(tx0, ty0, gr, [&](int s, int x0, int y0) {
        const Lanes<S> ln(x0, y0, gr);
        sub_block_rows(tl, tl.sub[s], ln, rw);
        forward_sub_block<S, DC>(tl, rw, ln, a, facc.data(), fp, wc);
      });
    }
#if defined(__AVX2__) || defined(__AVX512F__)
    _mm_sfence();  // the streaming stores visible before the threads join
#endif
  }
}

template <typename S>
struct BwdArgs {
  const S* base_vals;
  const S* feat_vals;
  const int64_t* order;
  const int32_t* pixel_slot;
  const S* g_rgb;    // [H*W, 3], or null: zero
  const S* g_dsum;   // [H*W], or null: zero
  const S* g_alpha;  // [H*W], or null: zero
  const S* g_feat;  // [rows, D] or null
  int D;
  int stride;       // NG + NB + D: one accumulator row
};

// Sum of the 16 lanes (a fixed pairwise order).
template <typename S>
inline S lane_sum(const S* v) {
  S h[8];
  for (int i = 0; i < 8; ++i) h[i] = v[i] + v[i + 8];
  for (int i = 0; i < 4; ++i) h[i] += h[i + 4];
  return (h[0] + h[2]) + (h[1] + h[3]);
}

// The backward's feature dot products run against all 16 lanes at once (transposed
// gradients) unless only a few lanes have a feature row (a feature subset).
inline bool dense_dots(uint32_t fmask) { return __builtin_popcount(fmask) > 4; }

// acc[j] += the sum of the 16 lanes of sums[j], j < NG + NB.
template <typename S>
inline void add_lane_sums(const S (&sums)[NG + NB][SBP], S* acc) {
  for (int j = 0; j < NG + NB; ++j) acc[j] += lane_sum(sums[j]);
}

#if defined(__AVX512F__) && (defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12))
// float: the 11 sums at once, by a transposing tree (16 vectors -> 8 -> 4 -> 2 -> 1,
// each step adding the two halves of interleaved pairs): lane j of the result is the
// sum of sums[j], for about 4 shuffles per sum instead of a reduction each.
template <>
inline void add_lane_sums<float>(const float (&sums)[NG + NB][SBP], float* acc) {
  static_assert(NG + NB <= SBP, "one result lane per sum");
  vf16 v[SBP];
  for (int j = 0; j < SBP; ++j) v[j] = j < NG + NB ? load16(sums[j]) : vf16{};
  vf16 t[8], u[4], w[2];
  for (int i = 0; i < 8; ++i)  // t[i]: 8 partials of v[i], then 8 of v[i + 8]
    t[i] = __builtin_shufflevector(v[i], v[i + 8], 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19,
                                   20, 21, 22, 23) +
           __builtin_shufflevector(v[i], v[i + 8], 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26,
                                   27, 28, 29, 30, 31);
  for (int i = 0; i < 4; ++i)  // u[i]: 4 partials each of v[i], v[i+4], v[i+8], v[i+12]
    u[i] = __builtin_shufflevector(t[i], t[i + 4], 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11,
                                   24, 25, 26, 27) +
           __builtin_shufflevector(t[i], t[i + 4], 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14,
                                   15, 28, 29, 30, 31);
  for (int i = 0; i < 2; ++i)  // w[i]: 2 partials each of v[i], v[i+2], ..., v[i+14]
    w[i] = __builtin_shufflevector(u[i], u[i + 2], 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25,
                                   12, 13, 28, 29) +
           __builtin_shufflevector(u[i], u[i + 2], 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27,
                                   14, 15, 30, 31);
  const vf16 x = __builtin_shufflevector(w[0], w[1], 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10,
                                         26, 12, 28, 14, 30) +
                 __builtin_shufflevector(w[0], w[1], 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11,
                                         27, 13, 29, 15, 31);
  for (int j = 0; j < NG + NB; ++j) acc[j] += x[j];
}
#endif

#if defined(__AVX2__) && !defined(__AVX512F__)
// float with AVX2: the halves of each sum added, then 8 sums at a time by horizontal adds.
template <>
inline void add_lane_sums<float>(const float (&sums)[NG + NB][SBP], float* acc) {
  constexpr int NS = NG + NB;
  __m256 h[16];
  for (int j = 0; j < 16; ++j)
    h[j] = j < NS ? _mm256_add_ps(_mm256_loadu_ps(sums[j]), _mm256_loadu_ps(sums[j] + 8))
                  : _mm256_setzero_ps();
  for (int b = 0; b < NS; b += 8) {
    const __m256 t0 = _mm256_hadd_ps(_mm256_hadd_ps(h[b], h[b + 1]), _mm256_hadd_ps(h[b + 2], h[b + 3]));
    const __m256 t1 = _mm256_hadd_ps(_mm256_hadd_ps(h[b + 4], h[b + 5]), _mm256_hadd_ps(h[b + 6], h[b + 7]));
    const __m256 r = _mm256_add_ps(_mm256_permute2f128_ps(t0, t1, 0x20),
                                   _mm256_permute2f128_ps(t0, t1, 0x31));
    float out[8];
    _mm256_storeu_ps(out, r);
    for (int j = 0; j < 8 && b + j < NS; ++j) acc[b + j] += out[j];
  }
}
#endif

// gt[d, p] = rows[p][d] for the 16 rows of length D.
template <typename S>
inline void transpose_rows(const S* const rows[SBP], int D, S* gt) {
  for (int p = 0; p < SBP; ++p)
    for (int d = 0; d < D; ++d) gt[size_t(d) * SBP + p] = rows[p][d];
}

#if defined(__AVX512F__) && (defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12))
// float: 16x16 blocks transposed in registers (4 interleaving stages, as add_lane_sums).
template <>
inline void transpose_rows<float>(const float* const rows[SBP], int D, float* gt) {
  int d0 = 0;
  for (; d0 + 16 <= D; d0 += 16) {
    vf16 v[SBP], t[SBP];
    for (int p = 0; p < SBP; ++p) v[p] = load16(rows[p] + d0);
    for (int i = 0; i < 8; ++i) {
      t[i] = __builtin_shufflevector(v[i], v[i + 8], 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19,
                                     20, 21, 22, 23);
      t[i + 8] = __builtin_shufflevector(v[i], v[i + 8], 8, 9, 10, 11, 12, 13, 14, 15, 24,
                                         25, 26, 27, 28, 29, 30, 31);
    }
    for (int b = 0; b < SBP; b += 8)
      for (int i = b; i < b + 4; ++i) {
        v[i] = __builtin_shufflevector(t[i], t[i + 4], 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10,
                                       11, 24, 25, 26, 27);
        v[i + 4] = __builtin_shufflevector(t[i], t[i + 4], 4, 5, 6, 7, 20, 21, 22, 23, 12,
                                           13, 14, 15, 28, 29, 30, 31);
      }
    for (int b = 0; b < SBP; b += 4)
      for (int i = b; i < b + 2; ++i) {
        t[i] = __builtin_shufflevector(v[i], v[i + 2], 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24,
                                       25, 12, 13, 28, 29);
        t[i + 2] = __builtin_shufflevector(v[i], v[i + 2], 2, 3, 18, 19, 6, 7, 22, 23, 10, 11,
                                           26, 27, 14, 15, 30, 31);
      }
    for (int i = 0; i < SBP; i += 2) {
      v[i] = __builtin_shufflevector(t[i], t[i + 1], 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10,
                                     26, 12, 28, 14, 30);
      v[i + 1] = __builtin_shufflevector(t[i], t[i + 1], 1, 17, 3, 19, 5, 21, 7, 23, 9, 25,
                                         11, 27, 13, 29, 15, 31);
    }
    for (int j = 0; j < SBP; ++j) store16(gt + size_t(d0 + j) * SBP, v[j]);
  }
  for (int p = 0; p < SBP; ++p)  // the remainder, D not a multiple of 16
    for (int d = d0; d < D; ++d) gt[size_t(d) * SBP + p] = rows[p][d];
}
#endif

#if defined(__AVX2__) && !defined(__AVX512F__)
// float with AVX2: 8x8 blocks transposed in registers (unpack, shuffle, lane permute).
template <>
inline void transpose_rows<float>(const float* const rows[SBP], int D, float* gt) {
  int d0 = 0;
  for (; d0 + 8 <= D; d0 += 8)
    for (int p0 = 0; p0 < SBP; p0 += 8) {
      __m256 r[8];
      for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(rows[p0 + i] + d0);
      __m256 t[8];
      for (int i = 0; i < 8; i += 2) {
        t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
        t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
      }
      __m256 u[8];
      for (int i = 0; i < 8; i += 4)
        for (int j = 0; j < 2; ++j) {
          u[i + 2 * j] = _mm256_shuffle_ps(t[i + j], t[i + j + 2], _MM_SHUFFLE(1, 0, 1, 0));
          u[i + 2 * j + 1] = _mm256_shuffle_ps(t[i + j], t[i + j + 2], _MM_SHUFFLE(3, 2, 3, 2));
        }
      // u[0..3]: columns 0,1,2,3 (and 4..7 in the high halves) of rows 0-3; u[4..7]: rows 4-7
      for (int j = 0; j < 4; ++j) {
        _mm256_storeu_ps(gt + size_t(d0 + j) * SBP + p0, _mm256_permute2f128_ps(u[j], u[j + 4], 0x20));
        _mm256_storeu_ps(gt + size_t(d0 + j + 4) * SBP + p0, _mm256_permute2f128_ps(u[j], u[j + 4], 0x31));
      }
    }
  for (int p = 0; p < SBP; ++p)  // the remainder, D not a multiple of 8
    for (int d = d0; d < D; ++d) gt[size_t(d) * SBP + p] = rows[p][d];
}
#endif

// The output gradients of the sub-block's pixels, lane-major: the 5 base channels
// gb[c][p] and, for the features, the rows gf[p] (zeros: none) and, where dense_dots,
// their transpose gt[d][p] (0 where none).
template <typename S>
struct LaneGrads {
  S gb[NB][SBP];
  const S* gf[SBP];
  uint32_t fmask = 0;
  std::vector<S> gt;  // [D, 16]
  std::vector<S> zero;  // [D] zeros: gf of the lanes without a feature row

  void load(const Lanes<S>& ln, const BwdArgs<S>& a) {
    for (int p = 0; p < SBP; ++p) {
      const int64_t px = ln.pix[p];
      for (int c = 0; c < 3; ++c) gb[c][p] = px >= 0 && a.g_rgb ? a.g_rgb[3 * px + c] : S(0);
      gb[3][p] = px >= 0 && a.g_dsum ? a.g_dsum[px] : S(0);
      gb[4][p] = px >= 0 && a.g_alpha ? a.g_alpha[px] : S(0);
    }
    int64_t row[SBP];
    fmask = a.g_feat ? feature_rows(ln, a, row) : 0;
    if (!fmask) return;
    const bool dense = dense_dots(fmask);
    if (dense) gt.resize(size_t(a.D) * SBP);  // all written by transpose_rows
    zero.assign(a.D, S(0));
    for (int p = 0; p < SBP; ++p)
      gf[p] = (fmask >> p) & 1 ? a.g_feat + row[p] * a.D : zero.data();
    if (dense) transpose_rows(gf, a.D, gt.data());
  }
};

// Per lane, <dL/dfeature of the pixel, f> for the Gaussian's features f (D = DC or a.D).
template <typename S, int DC>
inline void feature_dots(const S* f, const S* gt, int D, S out[SBP]) {
  constexpr int K = 4;  // independent partial sums (hides the FMA latency)
  S part[K][SBP] = {};
  int d = 0;
  for (; d + K <= D; d += K)
    for (int k = 0; k < K; ++k) {
      const S fd = f[d + k];
      const S* g = gt + size_t(d + k) * SBP;
#pragma omp simd
      for (int p = 0; p < SBP; ++p) part[k][p] += fd * g[p];
    }
  for (; d < D; ++d)
#pragma omp simd
    for (int p = 0; p < SBP; ++p) part[0][p] += f[d] * gt[size_t(d) * SBP + p];
#pragma omp simd
  for (int p = 0; p < SBP; ++p) out[p] = (part[0][p] + part[1][p]) + (part[2][p] + part[3][p]);
}

// float, dense feature gradients: the backward's two products with the sub-block's
// feature gradients as small matrix products over all its rows at once, register-blocked
// (each loaded vector feeds several FMAs; the per-row loops had two loads per FMA):
//   dots[r, p] = <f_r, dL/dfeature(p)>   (RD rows x 16 lanes at a time, over d)
//   df_r += sum_p w[r, p] dL/dfeature(p)  (2 rows x CW channels at a time, over the
//                                         lanes with a feature row)
// Lanes a row does not reach get a dot that is never used (their weight is 0) and add
// w = 0 exact zeros to df: df is the same, bit for bit, as the per-row loop that skipped
// them; a dot is one sum over d in order (the per-row loop had 4 partial sums).
constexpr int RD = 8 / NV;  // rows per block of dots: 8 accumulators

// Keeps v in a register: GCC otherwise folds its load into each FMA that uses it (one
// load per FMA, where the loop is bound by the loads, not by the FMAs).
inline void in_register(vfN& v) {
#if defined(__GNUC__) && defined(__AVX__)  // (the "x" constraint: an AVX register)
  __asm__("" : "+x"(v));
#else
  (void)v;
#endif
}

inline void row_dots_f(const TileLists<float>& tl, const Rows<float>& rw, const float* gt,
                       int D, float* dots) {
  int r = 0;
  for (; r + RD <= rw.n; r += RD) {
    const float* f[RD];
    for (int j = 0; j < RD; ++j) f[j] = tl.feat[rw.idx[r + j]];
    vfN acc[RD][NV] = {};
    for (int d = 0; d < D; ++d) {
      vfN gk[NV];
      for (int k = 0; k < NV; ++k) {
        gk[k] = loadN(gt + size_t(d) * SBP + k * VL);
        in_register(gk[k]);
      }
      for (int j = 0; j < RD; ++j) {
        const float fj = f[j][d];
        for (int k = 0; k < NV; ++k) acc[j][k] += fj * gk[k];
      }
    }
    for (int j = 0; j < RD; ++j)
      for (int k = 0; k < NV; ++k) storeN(dots + size_t(r + j) * SBP + k * VL, acc[j][k]);
  }
  for (; r < rw.n; ++r) {
    const float* f = tl.feat[rw.idx[r]];
    vfN acc[NV] = {};
    for (int d = 0; d < D; ++d)
      for (int k = 0; k < NV; ++k) acc[k] += f[d] * loadN(gt + size_t(d) * SBP + k * VL);
    for (int k = 0; k < NV; ++k) storeN(dots + size_t(r) * SBP + k * VL, acc[k]);
  }
}

// df_r (the row's feature-gradient sums in `local`, stride `stride`, after NG + NB) for
// D = 64: per pair of rows and chunk of CW = 4 VL channels, 8 accumulators.
inline void row_feature_grads_f64(const Rows<float>& rw, const LaneGrads<float>& lg,
                                  float* local, int stride) {
  constexpr int CV = 4, CW = CV * VL;
  static_assert(64 % CW == 0, "64 channels in chunks of 4 vectors");
  int r = 0;
  for (; r + 2 <= rw.n; r += 2) {
    const float* w0 = rw.w_row(r);
    const float* w1 = rw.w_row(r + 1);
    float* d0 = local + int64_t(rw.idx[r]) * stride + NG + NB;
    float* d1 = local + int64_t(rw.idx[r + 1]) * stride + NG + NB;
    for (int c0 = 0; c0 < 64; c0 += CW) {
      vfN a0[CV] = {}, a1[CV] = {};
      for (uint32_t bits = lg.fmask; bits; bits &= bits - 1) {
        const int p = __builtin_ctz(bits);
        const float* g = lg.gf[p] + c0;
        const float u = w0[p], v = w1[p];
        for (int k = 0; k < CV; ++k) {
          vfN gk = loadN(g + VL * k);
          in_register(gk);
          a0[k] += u * gk;
          a1[k] += v * gk;
        }
      }
      for (int k = 0; k < CV; ++k) {
        storeN(d0 + c0 + VL * k, loadN(d0 + c0 + VL * k) + a0[k]);
        storeN(d1 + c0 + VL * k, loadN(d1 + c0 + VL * k) + a1[k]);
      }
    }
  }
  for (; r < rw.n; ++r) {
    const float* w = rw.w_row(r);
    float* df = local + int64_t(rw.idx[r]) * stride + NG + NB;
    for (int c0 = 0; c0 < 64; c0 += CW) {
      vfN a0[CV] = {};
      for (uint32_t bits = lg.fmask; bits; bits &= bits - 1) {
        const int p = __builtin_ctz(bits);
        for (int k = 0; k < CV; ++k) a0[k] += w[p] * loadN(lg.gf[p] + c0 + VL * k);
      }
      for (int k = 0; k < CV; ++k) storeN(df + c0 + VL * k, loadN(df + c0 + VL * k) + a0[k]);
    }
  }
}

// float: the per-lane sums of one row of backward_sub_block (the loop of its generic
// path) in native vectors: lane gradients of the 6 parameters and the 5 base channels,
// and the suffix update.
inline void row_sums_f(const float* w, const float* al, const float* g, uint32_t take,
                       const Packed<float>& e, const Lanes<float>& ln,
                       const LaneGrads<float>& lg, float* suffix,
                       float (&sums)[NG + NB][SBP]) {
  for (int k = 0; k < NV; ++k) {
    const int o = k * VL;
    viN bit;
    for (int p = 0; p < VL; ++p) bit[p] = int32_t(1) << (o + p);
    const vfN wk = loadN(w + o), ak = loadN(al + o), gk = loadN(g + o);
    // d L / d log(alpha); zero where the 0.99 clamp is active (as composite.py)
    const viN use = (((viN{} + int32_t(take)) & bit) != 0) & (ak != float(ALPHA_MAX));
    const vfN wg = wk * gk;
    const vfN sk = loadN(suffix + o);
    const vfN dla = use ? wg - ak / (1.0f - ak) * sk : vfN{};
    storeN(suffix + o, sk + wg);
    const vfN dx = loadN(ln.px + o) - e.mx, dy = loadN(ln.py + o) - e.my;
    storeN(sums[0] + o, dla * (e.a * dx + e.b * dy));
    storeN(sums[1] + o, dla * (e.b * dx + e.c * dy));
    storeN(sums[2] + o, -0.5f * dla * dx * dx);
    storeN(sums[3] + o, -dla * dx * dy);
    storeN(sums[4] + o, -0.5f * dla * dy * dy);
    storeN(sums[5] + o, dla);
    for (int c = 0; c < NB; ++c) storeN(sums[NG + c] + o, wk * loadN(lg.gb[c] + o));
  }
}

// Backward of one sub-block: its rows in reverse (back to front), vectorised over the
// lanes, accumulating into `local` ([tile list length, stride]).
template <typename S, int DC>
void backward_sub_block(const TileLists<S>& tl, const Rows<S>& rw, const Lanes<S>& ln,
                        const LaneGrads<S>& lg, const BwdArgs<S>& a, S* local,
                        std::vector<S>& dots) {
  const int D = DC > 0 ? DC : a.D;
  S suffix[SBP] = {};  // per pixel: sum over later contributors of w_j <dL/dout, v_j>
  const bool dense = dense_dots(lg.fmask);
  // float with dense feature gradients: the dots of all rows first, and (D = 64) the
  // feature-gradient sums, as blocked products (row_dots_f, row_feature_grads_f64)
  constexpr bool blocked = std::is_same<S, float>::value;
  constexpr bool blocked_df = blocked && DC == 64;
  if constexpr (blocked) {
    if (dense) {
      if (dots.size() < size_t(rw.n) * SBP) dots.resize(size_t(rw.n) * SBP);
      row_dots_f(tl, rw, lg.gt.data(), D, dots.data());
    }
  }
  if constexpr (blocked_df) {
    if (lg.fmask) row_feature_grads_f64(rw, lg, local, a.stride);
  }
  for (int r = rw.n - 1; r >= 0; --r) {
    const int l = rw.idx[r];
    const S* w = rw.w_row(r);
    const S* al = rw.alpha_row(r);
    const uint32_t take = rw.mask[r];
    const S* v = tl.base[l];
    S g[SBP];
    if (dense) {
      if constexpr (blocked) {
        // in whole vectors: g is read back as vectors, and a vector load from narrower
        // stores is not forwarded (std::copy's 16-byte moves stalled each row's loads)
        for (int k = 0; k < NV; ++k)
          storeN(g + k * VL, loadN(dots.data() + size_t(r) * SBP + k * VL));
      } else
        feature_dots<S, DC>(tl.feat[l], lg.gt.data(), D, g);
    } else {  // few feature lanes (a feature subset): per contributing lane
      std::fill(g, g + SBP, S(0));
      const S* f = tl.feat[l];
      for (uint32_t bits = take & lg.fmask; bits; bits &= bits - 1) {
        const int p = __builtin_ctz(bits);
        const S* gf = lg.gf[p];
        S dot = 0;
#pragma omp simd reduction(+ : dot)
        for (int d = 0; d < D; ++d) dot += f[d] * gf[d];
        g[p] = dot;
      }
    }
    for (int c = 0; c < NB; ++c) {
      const S vc = v[c];
#pragma omp simd
      for (int p = 0; p < SBP; ++p) g[p] += lg.gb[c][p] * vc;
    }
    const Packed<S>& e = tl.g[l];
    S sums[NG + NB][SBP];
    if constexpr (std::is_same<S, float>::value) {
      row_sums_f(w, al, g, take, e, ln, lg, suffix, sums);
    } else {
#pragma omp simd
    for (int p = 0; p < SBP; ++p) {
      const S wg = w[p] * g[p];
      // d L / d log(alpha); zero where the 0.99 clamp is active (as composite.py)
      const bool use = ((take >> p) & 1) && al[p] != S(ALPHA_MAX);
      const S dla = use ? wg - al[p] / (S(1) - al[p]) * suffix[p] : S(0);
      suffix[p] += wg;
      const S dx = ln.px[p] - e.mx, dy = ln.py[p] - e.my;
      sums[0][p] = dla * (e.a * dx + e.b * dy);
      sums[1][p] = dla * (e.b * dx + e.c * dy);
      sums[2][p] = S(-0.5) * dla * dx * dx;
      sums[3][p] = -dla * dx * dy;
      sums[4][p] = S(-0.5) * dla * dy * dy;
      sums[5][p] = dla;
      for (int c = 0; c < NB; ++c) sums[NG + c][p] = w[p] * lg.gb[c][p];
    }
    }
    S* acc = local + int64_t(l) * a.stride;
    add_lane_sums(sums, acc);
    if constexpr (!blocked_df) {  // (else done above, row_feature_grads_f64)
      S* df = acc + NG + NB;
      for (uint32_t bits = take & lg.fmask; bits; bits &= bits - 1) {
        const int p = __builtin_ctz(bits);
        const S wp = w[p];
        const S* gf = lg.gf[p];
#pragma omp simd
        for (int d = 0; d < D; ++d) df[d] += wp * gf[d];
      }
    }
  }
}

// dst[0, n) = src[0, n); float: with streaming stores where dst is 32-byte aligned (the
// blocks' sums are written once, read once: no read of the destination for ownership).
template <typename S>
inline void stream_copy(const S* src, size_t n, S* dst) { std::copy(src, src + n, dst); }
#if defined(__AVX2__) || defined(__AVX512F__)
template <>
inline void stream_copy<float>(const float* src, size_t n, float* dst) {
  size_t i = 0;
  if ((reinterpret_cast<uintptr_t>(dst) & 31) == 0)
    for (; i + 8 <= n; i += 8) _mm256_stream_ps(dst + i, _mm256_loadu_ps(src + i));
  std::copy(src + i, src + n, dst + i);
}
#endif

// Gradient sums of one backward pass, by block: block b's rows (one per Gaussian it
// lists: the NG + NB parameter sums and the D feature sums, `a.stride` values) go to rows
// [start[b], start[b] + count[b]) of `sums`, their ranks to the same entries of `rank`
// (start: prefix sums of the blocks' list lengths, a bound on their row counts). The
// blocks are dealt dynamically (balanced, and a thread that the system deschedules holds
// the others up less); merge_block_sums adds them per Gaussian in block order, so the
// gradients do not depend on the thread count or the schedule.
template <typename S, int DC>
void backward_tiles(const Packed<S>* p, const int32_t* offsets, const int32_t* ranks,
                    const Grid& gr, const BwdArgs<S>& a, const int64_t* start, S* sums,
                    int32_t* rank, int32_t* count) {
  const int bx = blocks_x(gr), nblk = blocks(gr);
#pragma omp parallel
  {
    TileLists<S> tl;
    Rows<S> rw;
    LaneGrads<S> lg;
    std::vector<S> local, dots;
    // blocks of SPAN x SPAN tiles, gathered once as in the forward (TileLists::build_block):
    // a Gaussian listed in several of the block's tiles is copied, and its sums leave the
    // block, once per block instead of once per tile
#pragma omp for schedule(dynamic, 1)
    for (int blk = 0; blk < nblk; ++blk) {
      const int32_t* lists[SPAN * SPAN];
      int lens[SPAN * SPAN], tx0, ty0;
      count[blk] = 0;
      if (block_lists(blk, bx, offsets, ranks, gr, lists, lens, tx0, ty0) == 0) continue;
      tl.build_block(p, lists, lens, a.order, a.base_vals, a.feat_vals, a.D, tx0, ty0);
      const int n = int(tl.g.size());
      local.assign(int64_t(n) * a.stride, S(0));  // (small: stays in the cache)
      for_sub_blocks(tx0, ty0, gr, [&](int s, int x0, int y0) {
        const Lanes<S> ln(x0, y0, gr);
        sub_block_rows(tl, tl.sub[s], ln, rw);
        if (rw.n == 0) return;
        lg.load(ln, a);
        backward_sub_block<S, DC>(tl, rw, ln, lg, a, local.data(), dots);
      });
      stream_copy(local.data(), local.size(), sums + start[blk] * a.stride);
      std::copy(tl.uniq.data(), tl.uniq.data() + n, rank + start[blk]);
      count[blk] = n;
    }
#if defined(__AVX2__) || defined(__AVX512F__)
    _mm_sfence();  // the streaming stores visible before the threads join
#endif
  }
}

// The blocks' sums (backward_tiles) added per Gaussian in block order into the gradients
// d means2d, d conics, d opacities (from d log o), d base_vals and d feat_vals (rows by
// Gaussian; those of Gaussians not in `order`, whose rows no block wrote, zeroed here).
template <typename S>
void merge_block_sums(const Packed<S>* p, const int64_t* order, int64_t m, int64_t n_all,
                      int nblk, const int64_t* start, const S* sums, const int32_t* rank,
                      const int32_t* count, int D, S* dm, S* dcn, S* dop, S* dbase, S* dfeat) {
  constexpr int NS = NG + NB;
  const int stride = NS + D;
  // entries of each rank in block order (a counting sort of the blocks' rows by rank)
  std::vector<int32_t> first(m + 1, 0);
  for (int b = 0; b < nblk; ++b)
    for (int i = 0; i < count[b]; ++i) ++first[rank[start[b] + i] + 1];
  for (int64_t r = 0; r < m; ++r) first[r + 1] += first[r];
  std::vector<int64_t> entry(first[m]);
  {
    std::vector<int32_t> pos(first.begin(), first.end() - 1);
    for (int b = 0; b < nblk; ++b)
      for (int i = 0; i < count[b]; ++i) {
        const int64_t e = start[b] + i;
        entry[pos[rank[e]]++] = e;
      }
  }
  if (D > 0 && m < n_all) {  // rows of the Gaussians not listed
    std::vector<uint8_t> listed(n_all, 0);
    for (int64_t r = 0; r < m; ++r) listed[order[r]] = 1;
#pragma omp parallel for schedule(static)
    for (int64_t g = 0; g < n_all; ++g)
      if (!listed[g]) std::fill(dfeat + g * D, dfeat + (g + 1) * D, S(0));
  }
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < m; ++r) {
    const int64_t g = order[r];
    S row[NS];
    for (int j = 0; j < NS; ++j) row[j] = 0;
    S* df = dfeat + int64_t(D) * g;
    if (D > 0) std::fill(df, df + D, S(0));
    for (int32_t k = first[r]; k < first[r + 1]; ++k) {
      const S* src = sums + entry[k] * stride;
      for (int j = 0; j < NS; ++j) row[j] += src[j];
#pragma omp simd
      for (int d = 0; d < D; ++d) df[d] += src[NS + d];
    }
    dm[2 * g] = row[0];
    dm[2 * g + 1] = row[1];
    for (int j = 0; j < 3; ++j) dcn[3 * g + j] = row[2 + j];
    dop[g] = row[5] / std::max(p[r].o, S(ALPHA_MIN));
    for (int j = 0; j < NB; ++j) dbase[NB * g + j] = row[NG + j];
  }
}

// Large outputs (a 640x480x64 float feature image is 79 MB) from a small pool of reused
// blocks: a fresh allocation of that size is a new mapping whose ~20k pages the kernel
// faults in and zeroes on first touch, which took a quarter of a 100k-Gaussian render's
// time (perf: page faults, memcg charging, clear_page). Blocks are 2 MB-aligned with
// transparent huge pages requested; a block returns to the pool when its tensor is freed
// (at most POOL_BLOCKS blocks / POOL_BYTES are kept, the rest go back to the system).
constexpr size_t POOL_MIN_BYTES = size_t(8) << 20;
constexpr size_t POOL_ALIGN = size_t(2) << 20;
constexpr size_t POOL_BYTES = size_t(512) << 20;
constexpr size_t POOL_BLOCKS = 6;

struct BlockPool {
  std::mutex m;
  std::vector<std::pair<void*, size_t>> free_blocks;
  size_t held = 0;
};

BlockPool& block_pool() {
  static BlockPool* p = new BlockPool();  // never destroyed: tensors may outlive statics
  return *p;
}

void release_block(void* ptr, size_t size) {
  BlockPool& bp = block_pool();
  {
    std::lock_guard<std::mutex> g(bp.m);
    if (bp.free_blocks.size() < POOL_BLOCKS && bp.held + size <= POOL_BYTES) {
      bp.free_blocks.emplace_back(ptr, size);
      bp.held += size;
      return;
    }
  }
  std::free(ptr);
}

// An uninitialised CPU tensor; from the pool when it is large.
torch::Tensor pooled_empty(at::IntArrayRef shape, const torch::TensorOptions& opt) {
  int64_t numel = 1;
  for (int64_t d : shape) numel *= d;
  const size_t bytes = size_t(numel) * c10::elementSize(c10::typeMetaToScalarType(opt.dtype()));
  if (bytes < POOL_MIN_BYTES) return torch::empty(shape, opt);
  const size_t cap = (bytes + POOL_ALIGN - 1) / POOL_ALIGN * POOL_ALIGN;
  void* ptr = nullptr;
  size_t size = 0;
  {
    BlockPool& bp = block_pool();
    std::lock_guard<std::mutex> g(bp.m);
    int best = -1;  // the smallest free block that fits without wasting half of it
    for (int i = 0; i < int(bp.free_blocks.size()); ++i) {
      const size_t sz = bp.free_blocks[i].second;
      if (sz >= cap && sz <= 2 * cap && (best < 0 || sz < bp.free_blocks[best].second)) best = i;
    }
    if (best >= 0) {
      std::tie(ptr, size) = bp.free_blocks[best];
      bp.free_blocks.erase(bp.free_blocks.begin() + best);
      bp.held -= size;
    }
  }
  if (!ptr) {
    ptr = std::aligned_alloc(POOL_ALIGN, cap);
    if (!ptr) return torch::empty(shape, opt);
    size = cap;
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    madvise(ptr, cap, MADV_HUGEPAGE);  // advisory: ignored where THP is off
#endif
  }
  return torch::from_blob(ptr, shape, [ptr, size](void*) { release_block(ptr, size); }, opt);
}

torch::Tensor pooled_zeros(at::IntArrayRef shape, const torch::TensorOptions& opt) {
  torch::Tensor t = pooled_empty(shape, opt);
  if (t.numel()) std::memset(t.data_ptr(), 0, t.nbytes());
  return t;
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

// Binning shared by both passes: the packed Gaussians (by rank, [M, 9]), tile offsets
// [tiles + 1] and lists (int32). The forward returns them and the backward takes them
// back (the autograd function keeps them), so that a training step bins once.
template <typename S>
struct Binned {
  torch::Tensor packed, offsets, ranks;
  int64_t m = 0;
  Binned(const Inputs& in, const Grid& gr, const std::vector<torch::Tensor>& saved = {}) {
    m = in.order.numel();
    if (saved.size() == 3) {
      packed = saved[0];
      offsets = saved[1];
      ranks = saved[2];
      check(packed, "packed", in.means2d.scalar_type());
      check(offsets, "offsets", torch::kInt);
      check(ranks, "ranks", torch::kInt);
      TORCH_CHECK(packed.dim() == 2 && packed.size(0) == m && packed.size(1) == 9 &&
                      offsets.numel() == gr.tiles() + 1 &&
                      ranks.numel() == offsets.data_ptr<int32_t>()[gr.tiles()],
                  "saved binning does not match these inputs");
      return;
    }
    TORCH_CHECK(saved.empty(), "expected the 3 tensors of the forward's binning, or none");
    packed = torch::empty({m, 9}, in.means2d.options());
    pack<S>(in.means2d.data_ptr<S>(), in.conics.data_ptr<S>(), in.opac.data_ptr<S>(),
            in.order.data_ptr<int64_t>(), m, reinterpret_cast<Packed<S>*>(packed.data_ptr<S>()));
    std::tie(offsets, ranks) = bin<S>(p(), m, in.radii.data_ptr<S>(), gr);
  }
  const Packed<S>* p() const { return reinterpret_cast<const Packed<S>*>(packed.data_ptr<S>()); }
  const int32_t* off() const { return offsets.data_ptr<int32_t>(); }
  const int32_t* rk() const { return ranks.data_ptr<int32_t>(); }
};

template <typename S, int DC>
void run_forward(const Inputs& in, const Grid& gr, std::vector<torch::Tensor>& out) {
  Binned<S> bn(in, gr);
  FwdArgs<S> a{in.base_vals.data_ptr<S>(), in.feat_vals.data_ptr<S>(),
               in.order.data_ptr<int64_t>(),
               in.pixel_slot.numel() ? in.pixel_slot.data_ptr<int32_t>() : nullptr,
               out[0].data_ptr<S>(), out[1].data_ptr<S>(), out[2].data_ptr<S>(),
               out[3].data_ptr<S>(), int(in.feat_vals.size(1))};
  forward_tiles<S, DC>(bn.p(), bn.off(), bn.rk(), gr, a);
  out.insert(out.end(), {bn.packed, bn.offsets, bn.ranks});
}

// Forward. tensors: means2d [N,2], conics [N,3], opacities [N], base_vals [N,5],
// feat_vals [N,D], order [M] (listed Gaussians, front to back), radii [M] (of order, in
// the Gaussians' dtype), pixel_slot [H*W] int32 or empty. feat_rows: rows of the
// feature output (H*W when pixel_slot is empty; D == 0: no features).
// Returns rgb [H,W,3], dsum [H,W], alpha [H,W], features [feat_rows, D], and the binning
// for the backward: packed [M,9], offsets [tiles+1], ranks [pairs] (see Binned).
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
    return any ? pooled_empty(shape, opt) : pooled_zeros(shape, opt);
  };
  std::vector<torch::Tensor> out{alloc({height, width, 3}), alloc({height, width}),
                                 alloc({height, width}), alloc({feat_rows, D})};
  if (!any) {
    out.insert(out.end(), {torch::empty({0, 9}, opt), torch::zeros({gr.tiles() + 1}, torch::kInt),
                           torch::empty({0}, torch::kInt)});
    return out;
  }
  AT_DISPATCH_FLOATING_TYPES(in.means2d.scalar_type(), "gsplatloc_forward", [&] {
    if (D == 64)
      run_forward<scalar_t, 64>(in, gr, out);
    else
      run_forward<scalar_t, 0>(in, gr, out);
  });
  return out;
}

template <typename S, int DC>
void run_backward(const Inputs& in, const Grid& gr, const std::vector<torch::Tensor>& g_out,
                  const torch::Tensor& g_feat, const std::vector<torch::Tensor>& saved,
                  std::vector<torch::Tensor>& out) {
  Binned<S> bn(in, gr, saved);
  const int D = int(in.feat_vals.size(1));
  BwdArgs<S> a{in.base_vals.data_ptr<S>(), in.feat_vals.data_ptr<S>(),
               in.order.data_ptr<int64_t>(),
               in.pixel_slot.numel() ? in.pixel_slot.data_ptr<int32_t>() : nullptr,
               g_out[0].numel() ? g_out[0].data_ptr<S>() : nullptr,
               g_out[1].numel() ? g_out[1].data_ptr<S>() : nullptr,
               g_out[2].numel() ? g_out[2].data_ptr<S>() : nullptr,
               g_feat.numel() ? g_feat.data_ptr<S>() : nullptr, D,
               NG + NB + D};
  const int64_t m = bn.m;
  const int bx = blocks_x(gr), nblk = blocks(gr);
  // block b's rows start at the sum of the list lengths of the blocks before it, each
  // rounded up to 8 rows (8 rows of stride values are a multiple of 32 bytes: the blocks'
  // rows start aligned for stream_copy)
  std::vector<int64_t> start(nblk + 1, 0);
  {
    const int32_t* lists[SPAN * SPAN];
    int lens[SPAN * SPAN], tx0, ty0;
    for (int b = 0; b < nblk; ++b) {
      const int len = block_lists(b, bx, bn.off(), bn.rk(), gr, lists, lens, tx0, ty0);
      start[b + 1] = start[b] + (len + 7) / 8 * 8;
    }
  }
  auto opt = in.means2d.options();
  // large and reused call after call: from the block pool (no page faults)
  torch::Tensor sums = pooled_empty({start[nblk], a.stride}, opt);
  torch::Tensor rank = pooled_empty({start[nblk]}, opt.dtype(torch::kInt32));
  std::vector<int32_t> count(nblk);
  backward_tiles<S, DC>(bn.p(), bn.off(), bn.rk(), gr, a, start.data(), sums.data_ptr<S>(),
                        rank.data_ptr<int32_t>(), count.data());
  merge_block_sums<S>(bn.p(), in.order.data_ptr<int64_t>(), m, in.feat_vals.size(0), nblk,
                      start.data(), sums.data_ptr<S>(), rank.data_ptr<int32_t>(), count.data(),
                      D, out[0].data_ptr<S>(), out[1].data_ptr<S>(), out[2].data_ptr<S>(),
                      out[3].data_ptr<S>(), out[4].data_ptr<S>());
}

// Backward. tensors as forward; g_out: the gradients of rgb [H*W*3], dsum [H*W] and alpha
// [H*W], each empty where zero; g_feat [feat_rows, D] or empty; saved: the forward's
// binning (packed, offsets, ranks) or empty (binned again).
// Returns d means2d [N,2], d conics [N,3], d opacities [N], d base_vals [N,5],
// d feat_vals [N,D] (zero for Gaussians not in `order`).
std::vector<torch::Tensor> backward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                    int64_t height, const std::vector<torch::Tensor>& g_out,
                                    const torch::Tensor& g_feat,
                                    const std::vector<torch::Tensor>& saved) {
  Inputs in = make_inputs(tensors, width, height);
  Grid gr(in.width, in.height);
  TORCH_CHECK(g_out.size() == 3, "output gradients: rgb, dsum, alpha");
  const char* names[3] = {"g_rgb", "g_dsum", "g_alpha"};
  for (int k = 0; k < 3; ++k) {
    if (!g_out[k].numel()) continue;
    check(g_out[k], names[k], in.means2d.scalar_type());
    TORCH_CHECK(g_out[k].numel() == (k == 0 ? 3 : 1) * width * height, names[k],
                " has the wrong size");
  }
  if (g_feat.numel()) check(g_feat, "g_feat", in.means2d.scalar_type());
  auto zeros_like = [](const torch::Tensor& t) { return pooled_zeros(t.sizes(), t.options()); };
  const bool any = in.order.numel() > 0;
  // d feat_vals: every row written by merge_block_sums when there is a pass
  std::vector<torch::Tensor> out{zeros_like(in.means2d), zeros_like(in.conics),
                                 zeros_like(in.opac), zeros_like(in.base_vals),
                                 any ? pooled_empty(in.feat_vals.sizes(), in.feat_vals.options())
                                     : zeros_like(in.feat_vals)};
  if (!any) return out;
  const int64_t D = in.feat_vals.size(1);
  AT_DISPATCH_FLOATING_TYPES(in.means2d.scalar_type(), "gsplatloc_backward", [&] {
    if (D == 64)
      run_backward<scalar_t, 64>(in, gr, g_out, g_feat, saved, out);
    else
      run_backward<scalar_t, 0>(in, gr, g_out, g_feat, saved, out);
  });
  return out;
}

// Order-preserving unsigned key of a float / double (-0 as +0: they compare equal).
inline uint32_t sort_key(float x) {
  x += 0.0f;
  uint32_t b;
  std::memcpy(&b, &x, sizeof(b));
  return b & 0x80000000u ? ~b : b | 0x80000000u;
}
inline uint64_t sort_key(double x) {
  x += 0.0;
  uint64_t b;
  std::memcpy(&b, &x, sizeof(b));
  return b & (uint64_t(1) << 63) ? ~b : b | (uint64_t(1) << 63);
}

// The indices i with active[i], sorted by depths[i], ties by index: what
// torch.argsort(stable=True) gives, by a stable LSD radix sort (11-bit digits).
template <typename S>
torch::Tensor depth_order_impl(const S* depths, const bool* active, int64_t n) {
  using K = decltype(sort_key(S(0)));
  std::vector<K> key, key2;
  std::vector<int64_t> idx, idx2;
  for (int64_t i = 0; i < n; ++i)
    if (active[i]) {
      key.push_back(sort_key(depths[i]));
      idx.push_back(i);
    }
  const size_t m = idx.size();
  key2.resize(m);
  idx2.resize(m);
  constexpr int BITS = 11, R = 1 << BITS;
  for (int shift = 0; shift < int(8 * sizeof(K)); shift += BITS) {
    std::vector<size_t> count(R + 1, 0);
    for (size_t i = 0; i < m; ++i) count[((key[i] >> shift) & (R - 1)) + 1]++;
    if (count[((key.empty() ? 0 : key[0]) >> shift & (R - 1)) + 1] == m) continue;  // one digit
    for (int d = 0; d < R; ++d) count[d + 1] += count[d];
    for (size_t i = 0; i < m; ++i) {
      const size_t pos = count[(key[i] >> shift) & (R - 1)]++;
      key2[pos] = key[i];
      idx2[pos] = idx[i];
    }
    key.swap(key2);
    idx.swap(idx2);
  }
  auto out = torch::empty({int64_t(m)}, torch::kLong);
  std::copy(idx.begin(), idx.end(), out.data_ptr<int64_t>());
  return out;
}

// Depth order of the active Gaussians (depths [N] float/double, active [N] bool).
torch::Tensor depth_order(const torch::Tensor& depths, const torch::Tensor& active) {
  check(active, "active", torch::kBool);
  TORCH_CHECK(depths.dim() == 1 && active.dim() == 1 && depths.size(0) == active.size(0),
              "depths and active must be [N]");
  torch::Tensor res;
  AT_DISPATCH_FLOATING_TYPES(depths.scalar_type(), "gsplatloc_depth_order", [&] {
    check(depths, "depths", depths.scalar_type());
    res = depth_order_impl<scalar_t>(depths.data_ptr<scalar_t>(), active.data_ptr<bool>(),
                                     depths.size(0));
  });
  return res;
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
    const int32_t* off = bn.off();
    for (int t = 0; t < gr.tiles(); ++t) r[t] = off[t + 1] - off[t];
  });
  return res;
}

}  // namespace

// Entry points, bound to Python in module.cpp.
std::vector<torch::Tensor> composite_forward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                             int64_t height, int64_t feat_rows) {
  return forward(tensors, width, height, feat_rows);
}
std::vector<torch::Tensor> composite_backward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                              int64_t height, const std::vector<torch::Tensor>& g_out,
                                              const torch::Tensor& g_feat,
                                              const std::vector<torch::Tensor>& saved) {
  return backward(tensors, width, height, g_out, g_feat, saved);
}
torch::Tensor composite_tile_counts(const std::vector<torch::Tensor>& tensors, int64_t width, int64_t height) {
  return tile_counts(tensors, width, height);
}
torch::Tensor composite_depth_order(const torch::Tensor& depths, const torch::Tensor& active) {
  return depth_order(depths, active);
}
int64_t omp_threads() { return omp_get_max_threads(); }
