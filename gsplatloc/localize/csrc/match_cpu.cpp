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
#include <torch/extension.h>

#include <omp.h>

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
  at::parallel_for(0, K, 64, [&](int64_t k_begin, int64_t k_end) {
    for (int64_t k = k_begin; k < k_end; ++k) {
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
  });
  return {arg, best, sec};
}
