// Compiled CPU kernel of Coarse's descriptor matching (gsplatloc/localize/matching.py):
// for every query descriptor, the most similar target (dot product) and the best and
// second-best similarities, without writing the [K, N] similarity matrix.
//
// Semantics are those of matching.nearest_neighbours (the PyTorch reference): best and
// second start at -2 and only a strictly larger similarity replaces the best (ties keep
// the lower target index); second is the second largest similarity over all targets
// (a tie with the best counts), -2 when there is one target.
//
// Layout: targets are packed per thread in tiles of TN targets, as blocks of 16 targets
// transposed [D][16], so that one block times a broadcast query component is two 8-lane
// FMAs. A 6-query x 16-target register block accumulates the dots over D; each lane then
// keeps its own running best / second / index per query (a lane sees every 16th target of
// a block sequence) and the lanes and threads are merged at the end: the top two of the
// per-lane top twos are the top two overall.
// Threads: OpenMP over target tiles (static schedule); the merge visits the threads in
// order: deterministic, and the same result for any thread count up to float rounding
// (each dot is summed over D in the same order).
#include <torch/types.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

typedef float v8 __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
// the same, for loads and stores at any float alignment (the lane-state vectors)
typedef float v8u __attribute__((vector_size(32), aligned(4)));
typedef int32_t v8iu __attribute__((vector_size(32), aligned(4)));

constexpr int QB = 6;    // queries per register block
constexpr int LB = 16;   // targets per register block (two 8-lane vectors)
constexpr int TN = 256;  // targets per packed tile

struct LaneState {
  // [Kp][16] each: per-lane running best, second and the best's target index
  std::vector<float> best, second;
  std::vector<int32_t> index;
  explicit LaneState(int64_t kp) : best(kp * LB, -2.0f), second(kp * LB, -2.0f), index(kp * LB, 0) {}
};

template <bool SECOND>
void tile_pass(const float* q, int64_t kp, int64_t D, const float* packed, int64_t n_valid, int64_t base,
               LaneState& st) {
  const int64_t blocks = (n_valid + LB - 1) / LB;
  const v8i lane0 = {0, 1, 2, 3, 4, 5, 6, 7};
  const v8 neg_inf = {-INFINITY, -INFINITY, -INFINITY, -INFINITY, -INFINITY, -INFINITY, -INFINITY, -INFINITY};
  for (int64_t k0 = 0; k0 < kp; k0 += QB) {
    const float* qk = q + k0 * D;
    for (int64_t b = 0; b < blocks; ++b) {
      const float* tb = packed + b * D * LB;
      v8 acc[QB][2];
      for (int i = 0; i < QB; ++i) acc[i][0] = acc[i][1] = v8{};
      for (int64_t d = 0; d < D; ++d) {
        const v8 t0 = *reinterpret_cast<const v8*>(tb + d * LB);
        const v8 t1 = *reinterpret_cast<const v8*>(tb + d * LB + 8);
#pragma GCC unroll 6
        for (int i = 0; i < QB; ++i) {
          const float s = qk[i * D + d];
          acc[i][0] += s * t0;
          acc[i][1] += s * t1;
        }
      }
      const int64_t first = base + b * LB;
      const int64_t left = n_valid - b * LB;  // valid targets in this block (may be < 16)
      for (int h = 0; h < 2; ++h) {
        const v8i idx = lane0 + static_cast<int32_t>(first + 8 * h);
        v8i valid = lane0 + 8 * h < static_cast<int32_t>(left);
        for (int i = 0; i < QB; ++i) {
          v8 a = acc[i][h];
          if (left < LB) a = valid ? a : neg_inf;
          float* pb = st.best.data() + (k0 + i) * LB + 8 * h;
          int32_t* pi = st.index.data() + (k0 + i) * LB + 8 * h;
          v8 bv = *reinterpret_cast<v8u*>(pb);
          const v8i gt = a > bv;
          if (SECOND) {
            float* ps = st.second.data() + (k0 + i) * LB + 8 * h;
            v8 sv = *reinterpret_cast<v8u*>(ps);
            const v8 lo = gt ? bv : a;  // min(best, a) where a != best, else a
            sv = lo > sv ? lo : sv;
            *reinterpret_cast<v8u*>(ps) = sv;
          }
          *reinterpret_cast<v8iu*>(pi) = gt ? idx : *reinterpret_cast<v8iu*>(pi);
          *reinterpret_cast<v8u*>(pb) = gt ? a : bv;
        }
      }
    }
  }
}

}  // namespace

std::vector<torch::Tensor> nearest_top2(const torch::Tensor& desc, const torch::Tensor& targets, bool second) {
  TORCH_CHECK(desc.device().is_cpu() && targets.device().is_cpu() && desc.scalar_type() == torch::kFloat32 &&
                  targets.scalar_type() == torch::kFloat32,
              "nearest_top2: expected float32 CPU tensors");
  TORCH_CHECK(desc.dim() == 2 && targets.dim() == 2 && desc.size(1) == targets.size(1),
              "nearest_top2: desc [K,D] and targets [N,D] with the same D");
  const int64_t K = desc.size(0), N = targets.size(0), D = desc.size(1);
  TORCH_CHECK(N < INT32_MAX, "nearest_top2: too many targets");
  auto arg = torch::zeros({K}, torch::kInt64);
  auto best = torch::full({K}, -2.0, torch::kFloat32);
  auto sec = torch::full({K}, -2.0, torch::kFloat32);
  if (K == 0 || N == 0) return {arg, best, sec};

  const int64_t kp = (K + QB - 1) / QB * QB;
  std::vector<float> q(kp * D, 0.0f);  // queries padded to whole blocks with zeros
  {
    auto dc = desc.contiguous();
    std::copy(dc.data_ptr<float>(), dc.data_ptr<float>() + K * D, q.begin());
  }
  auto tc = targets.contiguous();
  const float* tp = tc.data_ptr<float>();
  const int64_t tiles = (N + TN - 1) / TN;
  const int nthreads = std::max(1, std::min<int>(omp_get_max_threads(), static_cast<int>(tiles)));
  std::vector<LaneState> states;
  states.reserve(nthreads);
  for (int i = 0; i < nthreads; ++i) states.emplace_back(kp);

#pragma omp parallel num_threads(nthreads)
  {
    LaneState& st = states[omp_get_thread_num()];
    std::vector<float> buf(TN * D + 16);
    // 32-byte aligned view of the packing buffer
    float* packed = reinterpret_cast<float*>((reinterpret_cast<uintptr_t>(buf.data()) + 31) & ~uintptr_t(31));
#pragma omp for schedule(static)
    for (int64_t tile = 0; tile < tiles; ++tile) {
      const int64_t base = tile * TN;
      const int64_t n = std::min<int64_t>(TN, N - base);
      for (int64_t j = 0; j < (n + LB - 1) / LB * LB; ++j) {
        float* dst = packed + (j / LB) * D * LB + (j % LB);
        if (j < n) {
          const float* src = tp + (base + j) * D;
          for (int64_t d = 0; d < D; ++d) dst[d * LB] = src[d];
        } else {
          for (int64_t d = 0; d < D; ++d) dst[d * LB] = 0.0f;
        }
      }
      if (second)
        tile_pass<true>(q.data(), kp, D, packed, n, base, st);
      else
        tile_pass<false>(q.data(), kp, D, packed, n, base, st);
    }
  }

  auto pa = arg.data_ptr<int64_t>();
  auto pb = best.data_ptr<float>();
  auto ps = sec.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t k = 0; k < K; ++k) {
    float b = -2.0f;
    int64_t bi = 0;
    int64_t bt = -1, bl = -1;  // the (thread, lane) holding the best
    for (int t = 0; t < nthreads; ++t) {
      for (int l = 0; l < LB; ++l) {
        const float v = states[t].best[k * LB + l];
        const int64_t i = states[t].index[k * LB + l];
        if (v > b || (v == b && bt >= 0 && i < bi)) {
          b = v, bi = i, bt = t, bl = l;
        }
      }
    }
    float s = -2.0f;
    for (int t = 0; second && t < nthreads; ++t) {
      for (int l = 0; l < LB; ++l) {
        s = std::max(s, states[t].second[k * LB + l]);
        if (t != bt || l != bl) s = std::max(s, states[t].best[k * LB + l]);
      }
    }
    pa[k] = bi;
    pb[k] = b;
    ps[k] = s;
  }
  return {arg, best, sec};
}

// Fine's pose-guided matching (gsplatloc/localize/guided.py, whose cKDTree path is the
// reference): for every keypoint, among the at most `max_candidates` projected points
// nearest to it at a distance below `radius` px, the most similar one (dot product of
// the descriptors; a tie keeps the nearer point), its similarity and the second-best
// similarity among those candidates. Points are binned once into a grid; a keypoint
// visits rings of cells outwards from its own while they can hold a nearer point. Threads: OpenMP
// over keypoints; each keypoint's answer depends on nothing else (deterministic).
// Keypoints or points with a non-finite pixel take part in nothing.
// Returns j [K] (index into pt_uv, -1: no candidate), s1 [K], s2 [K] (-2: none).
std::vector<torch::Tensor> guided_best(const torch::Tensor& kp_uv, const torch::Tensor& kp_desc,
                                       const torch::Tensor& pt_uv, const torch::Tensor& pt_desc, double radius,
                                       int64_t max_candidates) {
  TORCH_CHECK(kp_uv.device().is_cpu() && pt_uv.device().is_cpu() && kp_uv.scalar_type() == torch::kFloat64 &&
                  pt_uv.scalar_type() == torch::kFloat64,
              "guided_best: pixel coordinates must be float64 CPU tensors");
  TORCH_CHECK(kp_desc.device().is_cpu() && pt_desc.device().is_cpu() && kp_desc.scalar_type() == torch::kFloat32 &&
                  pt_desc.scalar_type() == torch::kFloat32,
              "guided_best: descriptors must be float32 CPU tensors");
  TORCH_CHECK(kp_uv.dim() == 2 && kp_uv.size(1) == 2 && pt_uv.dim() == 2 && pt_uv.size(1) == 2,
              "guided_best: pixels must be [K,2] and [M,2]");
  TORCH_CHECK(kp_desc.dim() == 2 && pt_desc.dim() == 2 && kp_desc.size(0) == kp_uv.size(0) &&
                  pt_desc.size(0) == pt_uv.size(0) && kp_desc.size(1) == pt_desc.size(1),
              "guided_best: descriptors [K,D] and [M,D] matching the pixels");
  TORCH_CHECK(radius > 0 && std::isfinite(radius), "guided_best: radius must be positive");
  TORCH_CHECK(max_candidates >= 1 && max_candidates <= 256, "guided_best: 1 to 256 candidates");
  const int64_t K = kp_uv.size(0), M = pt_uv.size(0), D = kp_desc.size(1);
  auto jt = torch::full({K}, -1, torch::kInt64);
  auto s1t = torch::full({K}, -2.0, torch::kFloat32);
  auto s2t = torch::full({K}, -2.0, torch::kFloat32);
  if (K == 0 || M == 0) return {jt, s1t, s2t};
  auto kuv = kp_uv.contiguous(), puv = pt_uv.contiguous(), kd = kp_desc.contiguous(), pd = pt_desc.contiguous();
  const double* ku = kuv.data_ptr<double>();
  const double* pu = puv.data_ptr<double>();
  const float* kdp = kd.data_ptr<float>();
  const float* pdp = pd.data_ptr<float>();

  // grid over the points' bounding box, ~4 points per cell (at most ~4M cells); a
  // keypoint visits rings of cells around its own until the nearest a ring can hold is
  // beyond the radius or beyond the farthest of its max_candidates nearest so far
  // (a point with a non-finite pixel is no candidate of any keypoint)
  double u0 = INFINITY, v0 = INFINITY, u1 = -INFINITY, v1 = -INFINITY;
  int64_t n_finite = 0;
  for (int64_t i = 0; i < M; ++i) {
    const double u = pu[2 * i], v = pu[2 * i + 1];
    if (!(std::isfinite(u) && std::isfinite(v))) continue;
    ++n_finite;
    u0 = std::min(u0, u), u1 = std::max(u1, u), v0 = std::min(v0, v), v1 = std::max(v1, v);
  }
  if (n_finite == 0) return {jt, s1t, s2t};
  const double area = std::max(u1 - u0, 1.0) * std::max(v1 - v0, 1.0);
  const double cell = std::max({std::sqrt(4.0 * area / n_finite), std::sqrt(area / 4.0e6), (u1 - u0) / 2048.0,
                                (v1 - v0) / 2048.0, 1e-6});
  const int64_t nx = static_cast<int64_t>((u1 - u0) / cell) + 1, ny = static_cast<int64_t>((v1 - v0) / cell) + 1;
  std::vector<int64_t> start(nx * ny + 1, 0), order(M);
  std::vector<int64_t> cell_of(M);
  for (int64_t i = 0; i < M; ++i) {
    if (!(std::isfinite(pu[2 * i]) && std::isfinite(pu[2 * i + 1]))) {
      cell_of[i] = -1;
      continue;
    }
    const int64_t cx = std::min(nx - 1, static_cast<int64_t>((pu[2 * i] - u0) / cell));
    const int64_t cy = std::min(ny - 1, static_cast<int64_t>((pu[2 * i + 1] - v0) / cell));
    cell_of[i] = cy * nx + cx;
    ++start[cell_of[i] + 1];
  }
  for (int64_t c = 0; c < nx * ny; ++c) start[c + 1] += start[c];
  {
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < M; ++i)
      if (cell_of[i] >= 0) order[fill[cell_of[i]]++] = i;  // ascending index within a cell
  }
  const double r2 = radius * radius;
  const int kmax = static_cast<int>(std::min<int64_t>(max_candidates, M));
  const int64_t max_ring = static_cast<int64_t>(std::ceil(radius / cell)) + 1;
  auto pj = jt.data_ptr<int64_t>();
  auto ps1 = s1t.data_ptr<float>();
  auto ps2 = s2t.data_ptr<float>();

#pragma omp parallel
  {
    std::vector<double> cd(kmax + 1);
    std::vector<int64_t> ci(kmax + 1);
#pragma omp for schedule(dynamic, 64)
    for (int64_t k = 0; k < K; ++k) {
      const double u = ku[2 * k], v = ku[2 * k + 1];
      if (!std::isfinite(u) || !std::isfinite(v)) continue;
      // no point can lie within the radius of a keypoint that far from the bounding box
      const double gu = std::max({u0 - u, u - u1, 0.0}), gv = std::max({v0 - v, v - v1, 0.0});
      if (gu * gu + gv * gv >= r2) continue;
      const int64_t cx = static_cast<int64_t>(std::floor((u - u0) / cell));
      const int64_t cy = static_cast<int64_t>(std::floor((v - v0) / cell));
      int n = 0;  // candidates kept, sorted by (distance, index)
      auto visit = [&](int64_t x, int64_t y) {
        if (x < 0 || y < 0 || x >= nx || y >= ny) return;
        const int64_t c = y * nx + x;
        for (int64_t o = start[c]; o < start[c + 1]; ++o) {
          const int64_t i = order[o];
          const double du = pu[2 * i] - u, dv = pu[2 * i + 1] - v, d2 = du * du + dv * dv;
          if (!(d2 < r2)) continue;
          if (n == kmax && !(d2 < cd[n - 1] || (d2 == cd[n - 1] && i < ci[n - 1]))) continue;
          int p = n < kmax ? n++ : n - 1;
          while (p > 0 && (cd[p - 1] > d2 || (cd[p - 1] == d2 && ci[p - 1] > i))) {
            cd[p] = cd[p - 1], ci[p] = ci[p - 1];
            --p;
          }
          cd[p] = d2, ci[p] = i;
        }
      };
      for (int64_t ring = 0; ring <= max_ring; ++ring) {
        // every point of this ring's cells is at least (ring - 1) cells away
        const double near = std::max<int64_t>(ring - 1, 0) * cell, near2 = near * near;
        if (ring > 1 && (near2 >= r2 || (n == kmax && near2 > cd[n - 1]))) break;
        if (cx - ring < 0 && cy - ring < 0 && cx + ring >= nx && cy + ring >= ny && ring > 0) break;
        if (ring == 0) {
          visit(cx, cy);
          continue;
        }
        for (int64_t x = cx - ring; x <= cx + ring; ++x) visit(x, cy - ring), visit(x, cy + ring);
        for (int64_t y = cy - ring + 1; y <= cy + ring - 1; ++y) visit(cx - ring, y), visit(cx + ring, y);
      }
      if (n == 0) continue;
      const float* q = kdp + k * D;
      float b1 = -INFINITY, b2 = -2.0f;
      int64_t j1 = -1;
      for (int c = 0; c < n; ++c) {
        const float* p = pdp + ci[c] * D;
        float dot = 0.0f;
#pragma omp simd reduction(+ : dot)
        for (int64_t d = 0; d < D; ++d) dot += q[d] * p[d];
        if (dot > b1) {
          if (j1 >= 0) b2 = std::max(b2, b1);
          b1 = dot, j1 = ci[c];
        } else {
          b2 = std::max(b2, dot);
        }
      }
      pj[k] = j1, ps1[k] = b1, ps2[k] = b2;
    }
  }
  return {jt, s1t, s2t};
}
