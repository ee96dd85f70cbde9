// Compiled CPU kernel of the photometric warp (gsplatloc/localize/warp.py): one pass over
// a pyramid level's reference pixels at a relative pose that returns what a
// Levenberg-Marquardt step needs, the Huber sum of the colour residuals and the sums of
// the normal equations, instead of the per-pixel residual and Jacobian tensors.
//
// Semantics are those of warp._residuals / _huber_weights / _penalized (the PyTorch reference):
//   Xq = R X + t; (u, v) = K-projection; valid iff z > 1e-6 and 1 <= u <= W-1, 1 <= v <= H-1;
//   the query's colours and central-difference gradients sampled bilinearly at (u, v)
//   (grid_sample, align_corners=False: pixel centres at +0.5);
//   r_c = I_c - (exp(ab0) ref_c + ab1); Huber weight w = 1 if |r| <= k else k / |r|;
//   J_c = gx_c du/dxi + gy_c dv/dxi (left se(3) increment, xi = (v, w)), then
//   d r / d(log gain, bias) = (-exp(ab0) ref_c, -1);
//   H = sum w J J^T, g = sum w J r over valid pixels and channels (the caller divides).
// Threads: OpenMP over fixed chunks of CHUNK pixels, each summed in pixel order, and the
// chunks' sums added in chunk order: the same bits for any thread count.
#include <torch/types.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int MAXP = 8;  // (v, w, log gain, bias)
constexpr int MAXC = 8;  // colour channels handled per pixel
constexpr int64_t CHUNK = 1024;  // pixels per partial sum (independent of the thread count)
constexpr int STRIDE = MAXP * MAXP + MAXP + 2;  // one partial: H, g, Huber sum, valid count

}  // namespace

std::vector<torch::Tensor> warp_terms(const torch::Tensor& X, const torch::Tensor& ref, const torch::Tensor& query,
                                      const torch::Tensor& K, const torch::Tensor& R, const torch::Tensor& t,
                                      const torch::Tensor& ab, double huber, int64_t n_par, bool jacobian) {
  for (const torch::Tensor* a : {&X, &ref, &query, &K, &R, &t, &ab}) {
    TORCH_CHECK(a->device().is_cpu() && a->scalar_type() == torch::kFloat64,
                "warp_terms: expected float64 CPU tensors");
  }
  TORCH_CHECK(X.dim() == 2 && X.size(1) == 3, "warp_terms: X must be [P,3]");
  TORCH_CHECK(ref.dim() == 2 && ref.size(0) == X.size(0), "warp_terms: ref must be [P,C]");
  const int64_t P = X.size(0), C = ref.size(1);
  TORCH_CHECK(C >= 1 && C <= MAXC, "warp_terms: 1 to 8 colour channels");
  TORCH_CHECK(query.dim() == 3 && query.size(2) == 3 * C, "warp_terms: query must be [H,W,3C]");
  TORCH_CHECK(n_par == 6 || n_par == 8, "warp_terms: n_par must be 6 or 8");
  TORCH_CHECK(K.numel() == 9 && R.numel() == 9 && t.numel() == 3 && ab.numel() == 2, "warp_terms: pose shapes");
  const int64_t Hq = query.size(0), Wq = query.size(1), CH = 3 * C;
  const auto Xc = X.contiguous(), refc = ref.contiguous(), qc = query.contiguous();
  const auto Kc = K.contiguous(), Rc = R.contiguous(), tc = t.contiguous(), abc = ab.contiguous();
  const double* xp = Xc.data_ptr<double>();
  const double* rp = refc.data_ptr<double>();
  const double* qp = qc.data_ptr<double>();
  const double* k = Kc.data_ptr<double>();
  const double* rm = Rc.data_ptr<double>();
  const double* tv = tc.data_ptr<double>();
  const double gain = std::exp(abc.data_ptr<double>()[0]), bias = abc.data_ptr<double>()[1];
  const double fx = k[0], fy = k[4], cx = k[2], cy = k[5];
  const double umax = double(Wq) - 1.0, vmax = double(Hq) - 1.0;
  const int np = int(n_par);
  const int64_t chunks = (P + CHUNK - 1) / CHUNK;
  std::vector<double> acc(size_t(chunks) * STRIDE, 0.0);

#pragma omp parallel for schedule(static)
  for (int64_t ch = 0; ch < chunks; ++ch) {
    double Hl[MAXP * MAXP] = {0}, gl[MAXP] = {0}, hsum = 0.0, nok = 0.0;  // locals: no aliasing with the inputs
    const int64_t end = std::min(P, (ch + 1) * CHUNK);
    for (int64_t i = ch * CHUNK; i < end; ++i) {
      const double* x = xp + 3 * i;
      const double X0 = rm[0] * x[0] + rm[1] * x[1] + rm[2] * x[2] + tv[0];
      const double X1 = rm[3] * x[0] + rm[4] * x[1] + rm[5] * x[2] + tv[1];
      const double X2 = rm[6] * x[0] + rm[7] * x[1] + rm[8] * x[2] + tv[2];
      const double zi = 1.0 / (X2 > 1e-6 ? X2 : 1e-6);
      const double u = fx * X0 * zi + cx, v = fy * X1 * zi + cy;
      if (!(X2 > 1e-6 && u >= 1.0 && u <= umax && v >= 1.0 && v <= vmax)) continue;
      nok += 1.0;
      const double sx = u - 0.5, sy = v - 0.5;
      const int64_t x0 = int64_t(std::floor(sx)), y0 = int64_t(std::floor(sy));
      const double ax = sx - double(x0), ay = sy - double(y0);
      const double w00 = (1 - ax) * (1 - ay), w01 = ax * (1 - ay), w10 = (1 - ax) * ay, w11 = ax * ay;
      const double* q00 = qp + (y0 * Wq + x0) * CH;
      const double* q01 = q00 + CH;
      const double* q10 = q00 + Wq * CH;
      const double* q11 = q10 + CH;
      double s[3 * MAXC];
      for (int c = 0; c < CH; ++c) s[c] = w00 * q00[c] + w01 * q01[c] + w10 * q10[c] + w11 * q11[c];
      // d(u, v)/d(xi): rows (a, 0, c, c y, a z - c x, -a y), (0, b, e, e y - b z, -e x, b x)
      const double a = fx * zi, b = fy * zi, cu = -a * X0 * zi, ev = -b * X1 * zi;
      const double du[6] = {a, 0.0, cu, cu * X1, a * X2 - cu * X0, -a * X1};
      const double dv[6] = {0.0, b, ev, ev * X1 - b * X2, -ev * X0, b * X0};
      const double* rf = rp + C * i;
      for (int c = 0; c < C; ++c) {
        const double scaled = gain * rf[c];
        const double r = s[c] - (scaled + bias);
        const double ar = std::fabs(r);
        const bool in = ar <= huber;
        hsum += in ? 0.5 * ar * ar : huber * (ar - 0.5 * huber);
        if (!jacobian) continue;
        const double w = in ? 1.0 : huber / (ar > 1e-12 ? ar : 1e-12);
        const double gx = s[C + c], gy = s[2 * C + c];
        double J[MAXP];
        for (int p = 0; p < 6; ++p) J[p] = gx * du[p] + gy * dv[p];
        J[6] = -scaled;
        J[7] = -1.0;
        for (int p = 0; p < np; ++p) {
          const double wj = w * J[p];
          gl[p] += wj * r;
          for (int q = p; q < np; ++q) Hl[p * MAXP + q] += wj * J[q];
        }
      }
    }
    double* mine = acc.data() + size_t(ch) * STRIDE;
    std::copy(Hl, Hl + MAXP * MAXP, mine);
    std::copy(gl, gl + MAXP, mine + MAXP * MAXP);
    mine[MAXP * MAXP + MAXP] = hsum;
    mine[MAXP * MAXP + MAXP + 1] = nok;
  }
  auto Hout = torch::zeros({n_par, n_par}, torch::kFloat64);
  auto gout = torch::zeros({n_par}, torch::kFloat64);
  auto stats = torch::zeros({2}, torch::kFloat64);
  double* ho = Hout.data_ptr<double>();
  double* go = gout.data_ptr<double>();
  double* so = stats.data_ptr<double>();
  for (int64_t ch = 0; ch < chunks; ++ch) {  // chunk order: the same for any thread count
    const double* a = acc.data() + size_t(ch) * STRIDE;
    for (int p = 0; p < np; ++p) {
      go[p] += a[MAXP * MAXP + p];
      for (int q = p; q < np; ++q) ho[p * np + q] += a[p * MAXP + q];
    }
    so[0] += a[MAXP * MAXP + MAXP];
    so[1] += a[MAXP * MAXP + MAXP + 1];
  }
  for (int p = 0; p < np; ++p)
    for (int q = 0; q < p; ++q) ho[p * np + q] = ho[q * np + p];
  return {Hout, gout, stats};
}
