// Compiled CPU SSIM (gsplatloc/mapping/losses.py): the mean SSIM of two [H,W,C] images
// and its gradient with respect to the first, with the semantics of losses._ssim_torch
// (kornia's): an 11-tap (any odd size) normalised Gaussian window applied separably with
// reflect padding (PyTorch's "reflect": the edge pixel is not repeated) to the five
// moments x, y, x^2, y^2, xy; C1 = 0.01^2, C2 = 0.03^2, eps 1e-12;
//   S = (2 mu1 mu2 + C1)(2 s12 + C2) / ((mu1^2 + mu2^2 + C1)(s11 + s22 + C2) + eps).
// The blurs run on channels-last buffers [H, W, M] (the images' own layout): rows in
// parallel for the horizontal pass, the vertical pass vectorised along W * M.
// The backward applies the adjoint of the reflect-padded blur (the window is symmetric:
// a zero-padded correlation with it, then the padding folded back onto its sources) to
// dL/d(mu1, E[x^2], E[xy]) and combines: dx = G'(d mu1) + 2 x G'(d e11) + y G'(d e12).
#include <torch/types.h>

#include <omp.h>

#include <cmath>
#include <vector>

namespace {

constexpr double SSIM_C1 = 0.01 * 0.01;
constexpr double SSIM_C2 = 0.03 * 0.03;
constexpr double SSIM_EPS = 1e-12;

inline int64_t reflect(int64_t i, int64_t n) {  // PyTorch "reflect" (n > pad)
  if (i < 0) return -i;
  if (i >= n) return 2 * (n - 1) - i;
  return i;
}

// o[q] = sum_t w[t] src[q + t M] for q in [0, n): a correlation along a flattened
// channels-last row (stride M between neighbours), vectorised over q.
template <typename S>
inline void correlate_row(const S* src, S* o, int64_t n, int64_t M, const S* w, int taps) {
  std::fill(o, o + n, S(0));
  for (int t = 0; t < taps; ++t) {
    const S wt = w[t];
    const S* sp = src + t * M;
#pragma omp simd
    for (int64_t q = 0; q < n; ++q) o[q] += wt * sp[q];
  }
}

// out [H, W, M] = reflect-padded blur of in [H, W, M] along W (taps w[0..2r]): each row
// reflect-padded into a buffer, then correlated.
template <typename S>
void blur_w(const S* in, S* out, int64_t H, int64_t W, int64_t M, const S* w, int r) {
#pragma omp parallel
  {
    std::vector<S> pad(size_t(W + 2 * r) * M);
#pragma omp for schedule(static)
    for (int64_t i = 0; i < H; ++i) {
      const S* row = in + i * W * M;
      for (int64_t p = 0; p < W + 2 * r; ++p) {
        const S* src = row + reflect(p - r, W) * M;
        std::copy(src, src + M, pad.data() + p * M);
      }
      correlate_row(pad.data(), out + i * W * M, W * M, M, w, 2 * r + 1);
    }
  }
}

// out [H, W, M] = reflect-padded blur of in [H, W, M] along H.
template <typename S>
void blur_h(const S* in, S* out, int64_t H, int64_t W, int64_t M, const S* w, int r) {
  const int64_t L = W * M;
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < H; ++i) {
    S* o = out + i * L;
    std::fill(o, o + L, S(0));
    for (int k = -r; k <= r; ++k) {
      const S* src = in + reflect(i + k, H) * L;
      const S wk = w[k + r];
#pragma omp simd
      for (int64_t q = 0; q < L; ++q) o[q] += wk * src[q];
    }
  }
}

// Adjoint of blur_w. The padded row's gradient is P[p] = sum_k w_k g[p - r - k] over the
// valid outputs, i.e. (symmetric window) the correlation of g zero-padded by 2r; each padded
// position then adds into the pixel it reflects.
template <typename S>
void blur_w_adjoint(const S* g, S* out, int64_t H, int64_t W, int64_t M, const S* w, int r) {
#pragma omp parallel
  {
    std::vector<S> gz(size_t(W + 4 * r) * M, S(0)), P(size_t(W + 2 * r) * M);
#pragma omp for schedule(static)
    for (int64_t i = 0; i < H; ++i) {
      std::copy(g + i * W * M, g + (i + 1) * W * M, gz.data() + 2 * r * M);
      correlate_row(gz.data(), P.data(), (W + 2 * r) * M, M, w, 2 * r + 1);
      S* orow = out + i * W * M;
      std::copy(P.data() + r * M, P.data() + (W + r) * M, orow);
      for (int64_t p = 0; p < r; ++p) {  // the folds of both padded ends
        S* d0 = orow + reflect(p - r, W) * M;
        S* d1 = orow + reflect(W + r + p - r, W) * M;
        const S* s0 = P.data() + p * M;
        const S* s1 = P.data() + (W + r + p) * M;
        for (int64_t m = 0; m < M; ++m) {
          d0[m] += s0[m];
          d1[m] += s1[m];
        }
      }
    }
  }
}

// Adjoint of blur_h (same scheme along H; the padded rows folded after, serially).
template <typename S>
void blur_h_adjoint(const S* g, S* out, int64_t H, int64_t W, int64_t M, const S* w, int r) {
  const int64_t L = W * M;
  std::vector<S> pad(size_t(2 * r) * L);  // rows p < r, then p >= H + r
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < H + 2 * r; ++p) {
    S* o = p < r ? pad.data() + p * L : (p >= H + r ? pad.data() + (p - H) * L : out + (p - r) * L);
    std::fill(o, o + L, S(0));
    for (int k = -r; k <= r; ++k) {
      const int64_t i = p - r - k;
      if (i < 0 || i >= H) continue;
      const S* src = g + i * L;
      const S wk = w[k + r];
#pragma omp simd
      for (int64_t q = 0; q < L; ++q) o[q] += wk * src[q];
    }
  }
  for (int64_t p = 0; p < 2 * r; ++p) {
    const int64_t padded = p < r ? p : p + H;  // back to the padded index
    S* dst = out + reflect(padded - r, H) * L;
    const S* src = pad.data() + p * L;
    for (int64_t q = 0; q < L; ++q) dst[q] += src[q];
  }
}

template <typename S>
void moments(const S* x, const S* y, S* mom, int64_t n, int64_t C) {  // [n, 5C]
#pragma omp parallel for schedule(static)
  for (int64_t q = 0; q < n; ++q) {
    const S* a = x + q * C;
    const S* b = y + q * C;
    S* o = mom + q * 5 * C;
    for (int64_t c = 0; c < C; ++c) {
      o[c] = a[c];
      o[C + c] = b[c];
      o[2 * C + c] = a[c] * a[c];
      o[3 * C + c] = b[c] * b[c];
      o[4 * C + c] = a[c] * b[c];
    }
  }
}

template <typename S>
std::vector<torch::Tensor> ssim_forward_t(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win) {
  const int64_t H = x.size(0), W = x.size(1), C = x.size(2), M = 5 * C;
  const int r = int(win.numel() / 2);
  auto opts = x.options();
  auto mom = torch::empty({H, W, M}, opts), tmp = torch::empty({H, W, M}, opts);
  moments(x.data_ptr<S>(), y.data_ptr<S>(), mom.data_ptr<S>(), H * W, C);
  const S* w = win.data_ptr<S>();
  blur_w(mom.data_ptr<S>(), tmp.data_ptr<S>(), H, W, M, w, r);
  blur_h(tmp.data_ptr<S>(), mom.data_ptr<S>(), H, W, M, w, r);  // mom <- blurred moments
  const S* B = mom.data_ptr<S>();
  // one partial sum per row, added in row order: the same bits for any thread count
  std::vector<double> rows(size_t(H), 0.0);
#pragma omp parallel for schedule(static)
  for (int64_t y = 0; y < H; ++y) {
    double row = 0.0;
    for (int64_t q = y * W; q < (y + 1) * W; ++q) {
      const S* b = B + q * M;
      double part = 0.0;
      for (int64_t c = 0; c < C; ++c) {
        const S mu1 = b[c], mu2 = b[C + c], e11 = b[2 * C + c], e22 = b[3 * C + c], e12 = b[4 * C + c];
        const S mu11 = mu1 * mu1, mu22 = mu2 * mu2, mu12 = mu1 * mu2;
        const S num = (S(2) * mu12 + S(SSIM_C1)) * (S(2) * (e12 - mu12) + S(SSIM_C2));
        const S den = (mu11 + mu22 + S(SSIM_C1)) * ((e11 - mu11) + (e22 - mu22) + S(SSIM_C2));
        part += double(num / (den + S(SSIM_EPS)));
      }
      row += part;
    }
    rows[size_t(y)] = row;
  }
  double total = 0.0;
  for (int64_t y = 0; y < H; ++y) total += rows[size_t(y)];
  auto value = torch::full({}, total / double(H * W * C), opts);
  return {value, mom};
}

template <typename S>
torch::Tensor ssim_backward_t(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win,
                              const torch::Tensor& blurred, double grad) {
  const int64_t H = x.size(0), W = x.size(1), C = x.size(2), M = 5 * C, N3 = 3 * C;
  const int r = int(win.numel() / 2);
  auto opts = x.options();
  auto q3 = torch::empty({H, W, N3}, opts), t3 = torch::empty({H, W, N3}, opts);
  const S* B = blurred.data_ptr<S>();
  S* Q = q3.data_ptr<S>();
  const S scale = S(grad / double(H * W * C));
#pragma omp parallel for schedule(static)
  for (int64_t q = 0; q < H * W; ++q) {
    const S* b = B + q * M;
    S* o = Q + q * N3;
    for (int64_t c = 0; c < C; ++c) {
      const S mu1 = b[c], mu2 = b[C + c], e11 = b[2 * C + c], e22 = b[3 * C + c], e12 = b[4 * C + c];
      const S mu11 = mu1 * mu1, mu22 = mu2 * mu2, mu12 = mu1 * mu2;
      const S A1 = S(2) * mu12 + S(SSIM_C1), A2 = S(2) * (e12 - mu12) + S(SSIM_C2);
      const S B1 = mu11 + mu22 + S(SSIM_C1), B2 = (e11 - mu11) + (e22 - mu22) + S(SSIM_C2);
      const S D = B1 * B2 + S(SSIM_EPS);
      const S s = A1 * A2 / D;
      // dS/d mu1, dS/d e11, dS/d e12 (e11 = G x^2, e12 = G xy)
      o[c] = scale * ((S(2) * mu2 * A2 - S(2) * mu2 * A1) / D - s / D * (S(2) * mu1 * B2 - S(2) * mu1 * B1));
      o[C + c] = scale * (-s / D * B1);
      o[2 * C + c] = scale * (S(2) * A1 / D);
    }
  }
  const S* w = win.data_ptr<S>();
  blur_h_adjoint(Q, t3.data_ptr<S>(), H, W, N3, w, r);
  blur_w_adjoint(t3.data_ptr<S>(), Q, H, W, N3, w, r);  // q3 <- G'(partials)
  auto dx = torch::empty({H, W, C}, opts);
  const S* xp = x.data_ptr<S>();
  const S* yp = y.data_ptr<S>();
  S* d = dx.data_ptr<S>();
#pragma omp parallel for schedule(static)
  for (int64_t q = 0; q < H * W; ++q) {
    const S* g = Q + q * N3;
    for (int64_t c = 0; c < C; ++c)
      d[q * C + c] = g[c] + S(2) * xp[q * C + c] * g[C + c] + yp[q * C + c] * g[2 * C + c];
  }
  return dx;
}

void check(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win) {
  TORCH_CHECK(x.device().is_cpu() && y.device().is_cpu() && win.device().is_cpu(), "ssim: CPU tensors");
  TORCH_CHECK(x.dim() == 3 && x.sizes() == y.sizes(), "ssim: two [H,W,C] images of one shape");
  TORCH_CHECK(x.is_contiguous() && y.is_contiguous() && win.is_contiguous(), "ssim: contiguous tensors");
  TORCH_CHECK(x.scalar_type() == y.scalar_type() && x.scalar_type() == win.scalar_type(), "ssim: one dtype");
  TORCH_CHECK(win.dim() == 1 && win.numel() % 2 == 1, "ssim: an odd 1-D window");
  const int64_t r = win.numel() / 2;
  TORCH_CHECK(x.size(0) > r && x.size(1) > r, "ssim: the image must be larger than window // 2");
}

}  // namespace

std::vector<torch::Tensor> ssim_forward(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win) {
  check(x, y, win);
  if (x.scalar_type() == torch::kFloat64) return ssim_forward_t<double>(x, y, win);
  TORCH_CHECK(x.scalar_type() == torch::kFloat32, "ssim: float32 or float64");
  return ssim_forward_t<float>(x, y, win);
}

torch::Tensor ssim_backward(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win,
                            const torch::Tensor& blurred, double grad) {
  check(x, y, win);
  if (x.scalar_type() == torch::kFloat64) return ssim_backward_t<double>(x, y, win, blurred, grad);
  return ssim_backward_t<float>(x, y, win, blurred, grad);
}
