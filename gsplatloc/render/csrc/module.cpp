// The Python bindings of the compiled CPU extension (gsplatloc/render/cpp_backend.py).
// The kernels live in their own translation units, which include only <torch/types.h>
// (~15 s of compile time per file on 2 cores); pybind11 and the Python headers are needed
// here alone (<torch/python.h>: 34 s; <torch/extension.h>, which adds the whole C++
// frontend, 41 s, and the kernels' files had each included it).
#include <torch/types.h>
#include <torch/python.h>

#include <cstdint>
#include <string>
#include <vector>

// Compositing (rasterize_cpu.cpp).
std::vector<torch::Tensor> composite_forward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                             int64_t height, int64_t feat_rows);
std::vector<torch::Tensor> composite_backward(const std::vector<torch::Tensor>& tensors, int64_t width,
                                              int64_t height, const std::vector<torch::Tensor>& g_out,
                                              const torch::Tensor& g_feat,
                                              const std::vector<torch::Tensor>& saved);
torch::Tensor composite_tile_counts(const std::vector<torch::Tensor>& tensors, int64_t width, int64_t height);
torch::Tensor composite_depth_order(const torch::Tensor& depths, const torch::Tensor& active);
int64_t omp_threads();

// Projection and SH colour, forward and backward (project_cpu.cpp).
std::vector<torch::Tensor> project_forward(
    const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
    const torch::Tensor& colors, const torch::Tensor& viewmat, const torch::Tensor& K,
    const torch::Tensor& cam_center, int64_t sh_degree, int64_t width, int64_t height,
    double near_plane, double far_plane, double eps2d);
std::vector<torch::Tensor> project_backward(
    const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
    const torch::Tensor& colors, const torch::Tensor& viewmat, const torch::Tensor& K,
    const torch::Tensor& cam_center, int64_t sh_degree, int64_t width, int64_t height,
    double near_plane, double far_plane, double eps2d, const torch::Tensor& g_means2d,
    const torch::Tensor& g_conics, const torch::Tensor& g_depths, const torch::Tensor& g_rgb);

// The photometric warp's per-level sums (gsplatloc/localize/csrc/warp_cpu.cpp).
std::vector<torch::Tensor> warp_terms(const torch::Tensor& X, const torch::Tensor& ref, const torch::Tensor& query,
                                      const torch::Tensor& K, const torch::Tensor& R, const torch::Tensor& t,
                                      const torch::Tensor& ab, double huber, int64_t n_par, bool jacobian);

// Coarse's descriptor matching (gsplatloc/localize/csrc/match_cpu.cpp).
std::vector<torch::Tensor> nearest_top2(const torch::Tensor& desc, const torch::Tensor& targets, bool second);
std::vector<torch::Tensor> guided_best(const torch::Tensor& kp_uv, const torch::Tensor& kp_desc,
                                       const torch::Tensor& pt_uv, const torch::Tensor& pt_desc, double radius,
                                       int64_t max_candidates);

// The training loss's SSIM (gsplatloc/mapping/csrc/ssim_cpu.cpp).
std::vector<torch::Tensor> ssim_forward(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win);
torch::Tensor ssim_backward(const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& win,
                            const torch::Tensor& blurred, double grad);

// The SIMD paths this build compiled: "avx512", "avx2" or "scalar" (gsplatloc.compiled's
// CPU target; an exported name, so modules of several targets loaded side by side each
// answer their own).
std::string compiled_isa() {
#if defined(__AVX512F__)
  return "avx512";
#elif defined(__AVX2__)
  return "avx2";
#else
  return "scalar";
#endif
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &composite_forward, "composite forward (CPU)");
  m.def("backward", &composite_backward, "composite backward (CPU)");
  m.def("tile_counts", &composite_tile_counts, "tile list lengths");
  m.def("depth_order", &composite_depth_order, "active indices sorted by depth (stable)");
  m.def("project_forward", &project_forward, "projection and SH colour forward (CPU)");
  m.def("project_backward", &project_backward, "projection and SH colour backward (CPU)");
  m.def("warp_terms", &warp_terms, "photometric warp: Huber sum and normal equations of one level (CPU)");
  m.def("nearest_top2", &nearest_top2, "best target, best and second similarity per query descriptor (CPU)");
  m.def("guided_best", &guided_best, "Fine's guided matching: best of the nearest points per keypoint (CPU)");
  m.def("ssim_forward", &ssim_forward, "mean SSIM of two [H,W,C] images and the blurred moments (CPU)");
  m.def("ssim_backward", &ssim_backward, "d mean SSIM / d x (CPU)");
  m.def("num_threads", &omp_threads);
  m.def("isa", &compiled_isa, "the SIMD paths compiled: avx512, avx2 or scalar");
}
