// Compiled CPU backend of gsplatloc.render, part 2: EWA projection of the Gaussians and
// their spherical-harmonics colour, forward and backward, fused per Gaussian (OpenMP
// over Gaussians; float and double). Registered by rasterize_cpu.cpp's module.
//
// Semantics are those of projection.py (project_gaussians) and rasterize.py
// (_gaussian_colors -> sh.py eval_sh), term by term: the 3DGS clamp of the tangents in
// the Jacobian (1.3x the half field of view), eps2d on the diagonal of the 2D
// covariance, the radius rule (3 sigma of the major eigenvalue, the 0.1 clamp), the
// on-image test, and the same finite placeholders for culled Gaussians (depth outside
// (near, far): z treated as 1 and means2d zero; det <= 0: conic with det 1). The
// backward pass is the exact Jacobian of that torch code (including torch's rules at the
// clamps: clamp_min passes the gradient at equality, min/max split it at ties), so that
// it agrees with autograd for any incoming gradients, culled Gaussians included.
#include <torch/types.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace gsplatloc_project {

// The forward's geometry runs on PVL Gaussians at once in float (GCC/Clang vector
// extensions, one Gaussian per lane) where the machine has AVX2 / AVX-512: one Gaussian's
// chain of divisions and square roots is long and latency-bound, the lanes run it side by
// side. geometry(), clamp_tan(), screen() and projection_grads() below are written once for
// both (Lane<S>: the type of a comparison and of a literal), with the same operations per
// Gaussian. The forward's outputs come out the same bit for bit (measured: torch.equal);
// the backward's gradients differ at float rounding, as GCC fuses multiply-adds (C++
// defaults to -ffp-contract=fast) differently in the vector code.
#if defined(__AVX512F__)
constexpr int PVL = 16;
#elif defined(__AVX2__)
constexpr int PVL = 8;
#else
constexpr int PVL = 0;
#endif
#if defined(__AVX2__) || defined(__AVX512F__)
typedef float pvf __attribute__((vector_size(4 * PVL)));
typedef int32_t pvi __attribute__((vector_size(4 * PVL)));
#endif

template <typename S>
struct Lane {
  using M = bool;  // a comparison's result
  static S lit(double x) { return S(x); }
};
template <typename S>
inline S psqrt(S x) { return std::sqrt(x); }
template <typename S>
inline S pceil(S x) { return std::ceil(x); }
template <typename S>
inline S pmax(S a, S b) { return (a < b) ? b : a; }  // std::max(a, b)
#if defined(__AVX2__) || defined(__AVX512F__)
template <>
struct Lane<pvf> {
  using M = pvi;
  static pvf lit(double x) { return pvf{} + float(x); }
};
inline pvf psqrt(pvf x) {
#if defined(__AVX512F__)
  __m512 r = _mm512_sqrt_ps(reinterpret_cast<__m512&>(x));
#else
  __m256 r = _mm256_sqrt_ps(reinterpret_cast<__m256&>(x));
#endif
  return reinterpret_cast<pvf&>(r);
}
inline pvf pceil(pvf x) {
#if defined(__AVX512F__)
  __m512 r = _mm512_roundscale_ps(reinterpret_cast<__m512&>(x), _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC);
#else
  __m256 r = _mm256_round_ps(reinterpret_cast<__m256&>(x), _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC);
#endif
  return reinterpret_cast<pvf&>(r);
}
#endif

// SH constants of sh.py (3DGS / gsplat basis)
constexpr double C0 = 0.28209479177387814;
constexpr double C1 = 0.4886025119029199;
constexpr double C2[5] = {1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
                          -1.0925484305920792, 0.5462742152960396};
constexpr double C3[7] = {-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
                          0.3731763325901154, -0.4570457994644658, 1.445305721320277,
                          -0.5900435899266435};

template <typename S>
struct Camera {
  S R[9], t[3], cc[3];  // world-to-camera rotation (row-major), translation, centre
  S fx, fy, cx, cy, lxp, lxn, lyp, lyn;
  S near, far, eps2d, width, height;
};

// cam_center: -(R^T t) as the caller computed it (torch), so that a mean placed exactly
// at the camera centre has exactly the zero direction here as well.
template <typename S>
Camera<S> make_camera(const torch::Tensor& viewmat, const torch::Tensor& K,
                      const torch::Tensor& cam_center, int64_t width, int64_t height,
                      double near, double far, double eps2d) {
  Camera<S> c;
  const S* v = viewmat.data_ptr<S>();
  const S* k = K.data_ptr<S>();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = v[4 * i + j];
    c.t[i] = v[4 * i + 3];
  }
  const S* cc = cam_center.data_ptr<S>();
  for (int j = 0; j < 3; ++j) c.cc[j] = cc[j];
  c.fx = k[0];
  c.fy = k[4];
  c.cx = k[2];
  c.cy = k[5];
  c.width = S(width);
  c.height = S(height);
  const S tan_fovx = S(0.5 * double(width)) / c.fx;
  const S tan_fovy = S(0.5 * double(height)) / c.fy;
  c.lxp = (c.width - c.cx) / c.fx + S(0.3) * tan_fovx;
  c.lxn = c.cx / c.fx + S(0.3) * tan_fovx;
  c.lyp = (c.height - c.cy) / c.fy + S(0.3) * tan_fovy;
  c.lyn = c.cy / c.fy + S(0.3) * tan_fovy;
  c.near = S(near);
  c.far = S(far);
  c.eps2d = S(eps2d);
  return c;
}

// min(max(u, -lo), hi) and its derivative by torch's rules (ties: half the gradient)
template <typename S>
inline S clamp_tan(S u, S lo, S hi, S& d) {
  using L = Lane<S>;
  const S nlo = -lo;
  const S v = u > nlo ? u : nlo;
  const S d1 = u > nlo ? L::lit(1) : (u == nlo ? L::lit(0.5) : L::lit(0));
  const S r = v < hi ? v : hi;
  const S d2 = v < hi ? L::lit(1) : (v == hi ? L::lit(0.5) : L::lit(0));
  d = d1 * d2;
  return r;
}

// Everything of one Gaussian's projection that the backward pass reuses.
template <typename S>
struct Geo {
  S p[3];            // camera-space centre
  typename Lane<S>::M in_depth, ok;
  S zs, rz, xz, yz, ux, uy, dux, duy, tx, ty;
  S J00, J02, J11, J12;
  S qn, nc, q[4];    // |quat|, max(|quat|, 1e-12), the normalised quat
  S rot[9], Wm[9];   // rotation, W = R_view rot diag(s)
  S Cc[6];           // camera covariance W W^T: 00 01 02 11 12 22
  S a, b, c, det, dets;
};

// (S: float or double, one Gaussian; or pvf, PVL Gaussians: m, qu, s then point to their
// components, one vector each)
template <typename S>
inline void geometry(const Camera<S>& cm, const S* m, const S* qu, const S* s, Geo<S>& g) {
  using L = Lane<S>;
  const S* R = cm.R;
  for (int i = 0; i < 3; ++i)
    g.p[i] = R[3 * i] * m[0] + R[3 * i + 1] * m[1] + R[3 * i + 2] * m[2] + cm.t[i];
  const S x = g.p[0], y = g.p[1], z = g.p[2];
  g.in_depth = (z > cm.near) & (z < cm.far);
  g.zs = g.in_depth ? z : L::lit(1);
  g.xz = x / g.zs;
  g.yz = y / g.zs;
  g.ux = clamp_tan(g.xz, cm.lxn, cm.lxp, g.dux);
  g.uy = clamp_tan(g.yz, cm.lyn, cm.lyp, g.duy);
  g.tx = g.zs * g.ux;
  g.ty = g.zs * g.uy;
  g.rz = L::lit(1) / g.zs;
  g.J00 = cm.fx * g.rz;
  g.J02 = -cm.fx * g.tx * g.rz * g.rz;
  g.J11 = cm.fy * g.rz;
  g.J12 = -cm.fy * g.ty * g.rz * g.rz;

  g.qn = psqrt(qu[0] * qu[0] + qu[1] * qu[1] + qu[2] * qu[2] + qu[3] * qu[3]);
  g.nc = pmax(g.qn, L::lit(1e-12));
  for (int i = 0; i < 4; ++i) g.q[i] = qu[i] / g.nc;
  const S w = g.q[0], qx = g.q[1], qy = g.q[2], qz = g.q[3];
  S* r = g.rot;
  r[0] = 1 - 2 * (qy * qy + qz * qz);
  r[1] = 2 * (qx * qy - w * qz);
  r[2] = 2 * (qx * qz + w * qy);
  r[3] = 2 * (qx * qy + w * qz);
  r[4] = 1 - 2 * (qx * qx + qz * qz);
  r[5] = 2 * (qy * qz - w * qx);
  r[6] = 2 * (qx * qz - w * qy);
  r[7] = 2 * (qy * qz + w * qx);
  r[8] = 1 - 2 * (qx * qx + qy * qy);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      g.Wm[3 * i + j] = (R[3 * i] * r[j] + R[3 * i + 1] * r[3 + j] + R[3 * i + 2] * r[6 + j])
                        * s[j];
  const S* W = g.Wm;
  auto dot = [W](int i, int k) {
    return W[3 * i] * W[3 * k] + W[3 * i + 1] * W[3 * k + 1] + W[3 * i + 2] * W[3 * k + 2];
  };
  g.Cc[0] = dot(0, 0);
  g.Cc[1] = dot(0, 1);
  g.Cc[2] = dot(0, 2);
  g.Cc[3] = dot(1, 1);
  g.Cc[4] = dot(1, 2);
  g.Cc[5] = dot(2, 2);
  // cov2d = J Cc J^T with J = [[J00, 0, J02], [0, J11, J12]]
  const S* C = g.Cc;
  const S c00 = g.J00 * g.J00 * C[0] + 2 * g.J00 * g.J02 * C[2] + g.J02 * g.J02 * C[5];
  const S c01 = g.J00 * g.J11 * C[1] + g.J00 * g.J12 * C[2] + g.J02 * g.J11 * C[4]
                + g.J02 * g.J12 * C[5];
  const S c11 = g.J11 * g.J11 * C[3] + 2 * g.J11 * g.J12 * C[4] + g.J12 * g.J12 * C[5];
  g.a = c00 + cm.eps2d;
  g.b = c01;
  g.c = c11 + cm.eps2d;
  g.det = g.a * g.c - g.b * g.b;
  g.ok = g.in_depth & (g.det > 0);
  g.dets = g.ok ? g.det : L::lit(1);
}

// What the forward outputs of one Gaussian's geometry (or PVL of them): the conic, the
// pixel centre (0 outside (near, far)), the radius (3 sigma of the major eigenvalue, the 0.1
// clamp) and whether it is drawn (ok, radius > 0 and finite, the square on the image).
template <typename S>
struct Screen {
  S c0, c1, c2, mx, my, radius;
  typename Lane<S>::M v;
};

template <typename S>
inline Screen<S> screen(const Camera<S>& cm, const Geo<S>& g) {
  using L = Lane<S>;
  Screen<S> o;
  o.c0 = g.c / g.dets;
  o.c1 = -g.b / g.dets;
  o.c2 = g.a / g.dets;
  o.mx = g.in_depth ? cm.fx * g.xz + cm.cx : L::lit(0);
  o.my = g.in_depth ? cm.fy * g.yz + cm.cy : L::lit(0);
  const S mid = L::lit(0.5) * (g.a + g.c);
  const S lam = mid + psqrt(pmax(mid * mid - g.det, L::lit(0.1)));
  o.radius = pceil(L::lit(3) * psqrt(pmax(lam, L::lit(0))));
  // (radius < inf: finite, as radius is >= 0 or NaN)
  o.v = g.ok & (o.radius > 0) & (o.mx + o.radius > 0) & (o.mx - o.radius < cm.width) &
        (o.my + o.radius > 0) & (o.my - o.radius < cm.height) &
        (o.radius < L::lit(std::numeric_limits<double>::infinity()));
  return o;
}

// SH basis values Y_k (k < nb) towards d; derivatives dY_k/d(x, y, z) when dY is given.
template <typename S>
inline void sh_basis(int degree, S x, S y, S z, S* Y, S (*dY)[3]) {
  Y[0] = S(C0);
  if (dY) dY[0][0] = dY[0][1] = dY[0][2] = 0;
  if (degree < 1) return;
  const S c1 = S(C1);
  Y[1] = -c1 * y;
  Y[2] = c1 * z;
  Y[3] = -c1 * x;
  if (dY) {
    dY[1][0] = 0, dY[1][1] = -c1, dY[1][2] = 0;
    dY[2][0] = 0, dY[2][1] = 0, dY[2][2] = c1;
    dY[3][0] = -c1, dY[3][1] = 0, dY[3][2] = 0;
  }
  if (degree < 2) return;
  const S xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  Y[4] = S(C2[0]) * xy;
  Y[5] = S(C2[1]) * yz;
  Y[6] = S(C2[2]) * (2 * zz - xx - yy);
  Y[7] = S(C2[3]) * xz;
  Y[8] = S(C2[4]) * (xx - yy);
  if (dY) {
    const S a0 = S(C2[0]), a1 = S(C2[1]), a2 = S(C2[2]), a3 = S(C2[3]), a4 = S(C2[4]);
    dY[4][0] = a0 * y, dY[4][1] = a0 * x, dY[4][2] = 0;
    dY[5][0] = 0, dY[5][1] = a1 * z, dY[5][2] = a1 * y;
    dY[6][0] = -2 * a2 * x, dY[6][1] = -2 * a2 * y, dY[6][2] = 4 * a2 * z;
    dY[7][0] = a3 * z, dY[7][1] = 0, dY[7][2] = a3 * x;
    dY[8][0] = 2 * a4 * x, dY[8][1] = -2 * a4 * y, dY[8][2] = 0;
  }
  if (degree < 3) return;
  Y[9] = S(C3[0]) * y * (3 * xx - yy);
  Y[10] = S(C3[1]) * xy * z;
  Y[11] = S(C3[2]) * y * (4 * zz - xx - yy);
  Y[12] = S(C3[3]) * z * (2 * zz - 3 * xx - 3 * yy);
  Y[13] = S(C3[4]) * x * (4 * zz - xx - yy);
  Y[14] = S(C3[5]) * z * (xx - yy);
  Y[15] = S(C3[6]) * x * (xx - 3 * yy);
  if (dY) {
    const S b0 = S(C3[0]), b1 = S(C3[1]), b2 = S(C3[2]), b3 = S(C3[3]), b4 = S(C3[4]),
            b5 = S(C3[5]), b6 = S(C3[6]);
    dY[9][0] = b0 * 6 * xy, dY[9][1] = b0 * (3 * xx - 3 * yy), dY[9][2] = 0;
    dY[10][0] = b1 * yz, dY[10][1] = b1 * xz, dY[10][2] = b1 * xy;
    dY[11][0] = b2 * (-2 * xy), dY[11][1] = b2 * (4 * zz - xx - 3 * yy),
    dY[11][2] = b2 * 8 * yz;
    dY[12][0] = b3 * (-6 * xz), dY[12][1] = b3 * (-6 * yz),
    dY[12][2] = b3 * (6 * zz - 3 * xx - 3 * yy);
    dY[13][0] = b4 * (4 * zz - 3 * xx - yy), dY[13][1] = b4 * (-2 * xy),
    dY[13][2] = b4 * 8 * xz;
    dY[14][0] = b5 * 2 * xz, dY[14][1] = b5 * (-2 * yz), dY[14][2] = b5 * (xx - yy);
    dY[15][0] = b6 * (3 * xx - 3 * yy), dY[15][1] = b6 * (-6 * xy), dY[15][2] = 0;
  }
}

// Direction camera centre -> mean, normalised as sh.py does (clamp_min(1e-12)).
template <typename S>
struct Dir {
  S v[3], n, nc, d[3];
};

template <typename S>
inline void direction(const Camera<S>& cm, const S* m, Dir<S>& dr) {
  for (int i = 0; i < 3; ++i) dr.v[i] = m[i] - cm.cc[i];
  dr.n = std::sqrt(dr.v[0] * dr.v[0] + dr.v[1] * dr.v[1] + dr.v[2] * dr.v[2]);
  dr.nc = std::max(dr.n, S(1e-12));
  for (int i = 0; i < 3; ++i) dr.d[i] = dr.v[i] / dr.nc;
}

void check(const torch::Tensor& t, const char* name, torch::ScalarType st,
           std::vector<int64_t> shape) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == st, name, " has the wrong dtype");
  TORCH_CHECK(t.sizes().vec() == shape, name, " has the wrong shape");
}

struct Args {
  torch::Tensor means, quats, scales, colors, viewmat, K, cam_center;
  int64_t n, kc;  // Gaussians; SH coefficients per channel (0: plain colours)
  int degree;     // -1: plain colours
};

Args make_args(const torch::Tensor& means, const torch::Tensor& quats,
               const torch::Tensor& scales, const torch::Tensor& colors,
               const torch::Tensor& viewmat, const torch::Tensor& K,
               const torch::Tensor& cam_center, int64_t sh_degree) {
  Args a{means, quats, scales, colors, viewmat, K, cam_center, means.size(0), 0,
         int(sh_degree)};
  const auto st = means.scalar_type();
  TORCH_CHECK(st == torch::kFloat || st == torch::kDouble, "means must be float or double");
  TORCH_CHECK(means.dim() == 2, "means must be [N,3]");
  check(means, "means", st, {a.n, 3});
  check(quats, "quats", st, {a.n, 4});
  check(scales, "scales", st, {a.n, 3});
  check(viewmat, "viewmat", st, {4, 4});
  check(K, "K", st, {3, 3});
  check(cam_center, "cam_center", st, {3});
  TORCH_CHECK(sh_degree >= -1 && sh_degree <= 3, "sh_degree must be -1 (none) or 0..3");
  if (sh_degree < 0) {
    check(colors, "colors", st, {a.n, 3});
  } else {
    TORCH_CHECK(colors.dim() == 3, "SH colors must be [N,K,3]");
    a.kc = colors.size(1);
    check(colors, "colors", st, {a.n, a.kc, 3});
    TORCH_CHECK(a.kc >= (sh_degree + 1) * (sh_degree + 1), "too few SH coefficients");
  }
  return a;
}

#if defined(__AVX2__) || defined(__AVX512F__)
// The camera's constants in every lane.
inline Camera<pvf> lanes_camera(const Camera<float>& cm) {
  static_assert(sizeof(Camera<pvf>) == PVL * sizeof(Camera<float>), "lane layout");
  Camera<pvf> cv;
  const float* src = reinterpret_cast<const float*>(&cm);
  pvf* dst = reinterpret_cast<pvf*>(&cv);
  for (size_t k = 0; k < sizeof(Camera<float>) / sizeof(float); ++k) dst[k] = pvf{} + src[k];
  return cv;
}

// Calls fn(b) for the batches b = 0, PVL, 2 PVL, ... of whole PVL Gaussians (OpenMP over
// the batches); returns where they end: the Gaussians from there on are the scalar path's.
template <typename F>
int64_t lane_batches(int64_t n, F&& fn) {
  const int64_t end = n / PVL * PVL;
#pragma omp parallel for schedule(static)
  for (int64_t b = 0; b < end; b += PVL) fn(b);
  return end;
}

// Gaussians b .. b + PVL - 1 in lanes: their means, quats and scales, one vector per
// component.
inline void load_lanes(const float* means, const float* quats, const float* scales, int64_t b,
                       pvf mv[3], pvf qv[4], pvf sv[3]) {
  for (int j = 0; j < PVL; ++j) {
    const int64_t i = b + j;
    for (int k = 0; k < 3; ++k) mv[k][j] = means[3 * i + k];
    for (int k = 0; k < 4; ++k) qv[k][j] = quats[4 * i + k];
    for (int k = 0; k < 3; ++k) sv[k][j] = scales[3 * i + k];
  }
}
#endif

template <typename S>
void forward_impl(const Args& in, const Camera<S>& cm, std::vector<torch::Tensor>& out) {
  const S* means = in.means.data_ptr<S>();
  const S* quats = in.quats.data_ptr<S>();
  const S* scales = in.scales.data_ptr<S>();
  const S* colors = in.colors.data_ptr<S>();
  S* m2 = out[0].data_ptr<S>();
  S* cn = out[1].data_ptr<S>();
  S* dp = out[2].data_ptr<S>();
  int32_t* rd = out[3].data_ptr<int32_t>();
  bool* vis = out[4].data_ptr<bool>();
  S* rgb = out[5].data_ptr<S>();
  const int deg = in.degree;
  const int nb = (deg + 1) * (deg + 1);
  const int64_t kc = in.kc;
  int64_t first = 0;  // the Gaussians before it: by the vector path
#if defined(__AVX2__) || defined(__AVX512F__)
  if constexpr (std::is_same<S, float>::value) {
    const Camera<pvf> cv = lanes_camera(cm);
    first = lane_batches(in.n, [&](int64_t b) {
      pvf mv[3], qv[4], sv[3];
      load_lanes(means, quats, scales, b, mv, qv, sv);
      Geo<pvf> g;
      geometry(cv, mv, qv, sv, g);
      const Screen<pvf> o = screen(cv, g);
      const pvi rv = __builtin_convertvector(o.v ? o.radius : pvf{}, pvi);
      for (int j = 0; j < PVL; ++j) {
        const int64_t i = b + j;
        cn[3 * i] = o.c0[j];
        cn[3 * i + 1] = o.c1[j];
        cn[3 * i + 2] = o.c2[j];
        m2[2 * i] = o.mx[j];
        m2[2 * i + 1] = o.my[j];
        dp[i] = g.p[2][j];
        vis[i] = o.v[j] != 0;
        rd[i] = rv[j];
      }
    });
  }
#endif
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < in.n; ++i) {
    const S* m = means + 3 * i;
    if (i >= first) {  // (the rest: the vector path above)
      Geo<S> g;
      geometry(cm, m, quats + 4 * i, scales + 3 * i, g);
      const Screen<S> o = screen(cm, g);
      cn[3 * i] = o.c0;
      cn[3 * i + 1] = o.c1;
      cn[3 * i + 2] = o.c2;
      m2[2 * i] = o.mx;
      m2[2 * i + 1] = o.my;
      dp[i] = g.p[2];
      vis[i] = o.v;
      rd[i] = o.v ? static_cast<int32_t>(o.radius) : 0;
    }

    S* o = rgb + 3 * i;
    if (deg < 0) {
      for (int ch = 0; ch < 3; ++ch) o[ch] = colors[3 * i + ch];
      continue;
    }
    S Y[16];
    if (deg == 0) {
      Y[0] = S(C0);
    } else {
      Dir<S> dr;
      direction(cm, m, dr);
      sh_basis<S>(deg, dr.d[0], dr.d[1], dr.d[2], Y, nullptr);
    }
    const S* co = colors + i * kc * 3;
    for (int ch = 0; ch < 3; ++ch) {
      S acc = 0;
      for (int k = 0; k < nb; ++k) acc += Y[k] * co[3 * k + ch];
      o[ch] = std::max(acc + S(0.5), S(0));
    }
  }
}

// The gradients of one Gaussian's SH colour (deg >= 0) or plain colour: writes every
// entry of its g_colors row (allocated uninitialised) and returns in gm [3] the part of
// d means through the SH direction.
template <typename S>
inline void colour_grads(const Args& in, const Camera<S>& cm, int64_t i, const S* grgb,
                         S* g_colors, S gm[3]) {
  const S* means = in.means.data_ptr<S>();
  const S* colors = in.colors.data_ptr<S>();
  const int deg = in.degree;
  const int nb = (deg + 1) * (deg + 1);
  const int64_t kc = in.kc;
  gm[0] = gm[1] = gm[2] = 0;
  S* gco = g_colors + (deg < 0 ? 3 * i : i * kc * 3);
  const S* m = means + 3 * i;
  if (!grgb) {
    for (int64_t k = 0; k < (deg < 0 ? 3 : kc * 3); ++k) gco[k] = 0;
    return;
  }
  const S* gr = grgb + 3 * i;
  if (deg < 0) {
    for (int ch = 0; ch < 3; ++ch) gco[ch] = gr[ch];
    return;
  }
  S Y[16], dY[16][3];
  Dir<S> dr;
  if (deg == 0) {
    Y[0] = S(C0);
  } else {
    direction(cm, m, dr);
    sh_basis<S>(deg, dr.d[0], dr.d[1], dr.d[2], Y, dY);
  }
  const S* co = colors + i * kc * 3;
  S gsh[3];
  for (int ch = 0; ch < 3; ++ch) {
    S acc = 0;
    for (int k = 0; k < nb; ++k) acc += Y[k] * co[3 * k + ch];
    gsh[ch] = acc + S(0.5) >= 0 ? gr[ch] : S(0);  // clamp_min passes at equality
  }
  for (int k = 0; k < nb; ++k)
    for (int ch = 0; ch < 3; ++ch) gco[3 * k + ch] = gsh[ch] * Y[k];
  for (int64_t k = 3 * nb; k < 3 * kc; ++k) gco[k] = 0;  // unused coefficients
  if (deg > 0) {
    S gd[3] = {0, 0, 0};
    for (int k = 1; k < nb; ++k) {
      const S w = gsh[0] * co[3 * k] + gsh[1] * co[3 * k + 1] + gsh[2] * co[3 * k + 2];
      for (int j = 0; j < 3; ++j) gd[j] += w * dY[k][j];
    }
    // d = v / max(|v|, 1e-12)
    S corr = 0;
    if (dr.n >= S(1e-12))
      corr = (gd[0] * dr.v[0] + gd[1] * dr.v[1] + gd[2] * dr.v[2]) / (dr.nc * dr.nc * dr.n);
    for (int j = 0; j < 3; ++j) gm[j] += gd[j] / dr.nc - corr * dr.v[j];
  }
}

// The projection's part of the backward of one Gaussian (S scalar) or of PVL of them (S =
// pvf, one per lane): from d means2d gm2 [2] and d conics gcn [3] (each null: none) to
// d camera-space centre gp [3] (gp[2] holding d depth on entry), d quats gq [4] and
// d scales gs [3] (both zero on entry); g is the Gaussian's geometry(), qu and s its
// quaternion and scales. The branches of the scalar code are selects, evaluated the same
// way in both (unselected values are computed and dropped).
template <typename S>
inline void projection_grads(const Camera<S>& cm, const Geo<S>& g, const S* qu, const S* s,
                             const S* gm2, const S* gcn, S gp[3], S gq[4], S gs[3]) {
  using L = Lane<S>;
  const S* R = cm.R;
  const S zero = L::lit(0);
  S gxz = zero, gyz = zero, gzs = zero;
  if (gm2) {
    gxz += g.in_depth ? cm.fx * gm2[0] : zero;
    gyz += g.in_depth ? cm.fy * gm2[1] : zero;
  }
  if (gcn) {
    const S gA = gcn[0], gB = gcn[1], gC = gcn[2];
    // conics = (c, -b, a) / det, det = a c - b^2 (where !ok the det is the constant 1)
    const S D = g.dets;
    const S u = (gA * g.c - gB * g.b + gC * g.a) / (D * D);
    const S ga = g.ok ? gC / D - u * g.c : gC;
    const S gb = g.ok ? -gB / D + u * 2 * g.b : -gB;
    const S gc = g.ok ? gA / D - u * g.a : gA;
    // G2 = d cov2d (symmetric: b is the mean of the off-diagonal entries)
    const S G00 = ga, G01 = L::lit(0.5) * gb, G11 = gc;
    const S J[6] = {g.J00, zero, g.J02, zero, g.J11, g.J12};
    const S* C = g.Cc;
    const S Cf[9] = {C[0], C[1], C[2], C[1], C[3], C[4], C[2], C[4], C[5]};
    // T = J Cc (2x3); d J = 2 G2 T
    S T[6];
    for (int r = 0; r < 2; ++r)
      for (int j = 0; j < 3; ++j)
        T[3 * r + j] = J[3 * r] * Cf[j] + J[3 * r + 1] * Cf[3 + j] + J[3 * r + 2] * Cf[6 + j];
    const S gJ00 = 2 * (G00 * T[0] + G01 * T[3]);
    const S gJ02 = 2 * (G00 * T[2] + G01 * T[5]);
    const S gJ11 = 2 * (G01 * T[1] + G11 * T[4]);
    const S gJ12 = 2 * (G01 * T[2] + G11 * T[5]);
    // d Cc = J^T G2 J (3x3 symmetric)
    S H[6];
    for (int j = 0; j < 3; ++j) {
      H[j] = G00 * J[j] + G01 * J[3 + j];
      H[3 + j] = G01 * J[j] + G11 * J[3 + j];
    }
    S gC3[9];
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) gC3[3 * a + b] = J[a] * H[b] + J[3 + a] * H[3 + b];
    // Cc = W W^T: d W = (gC + gC^T) W;  W = R_view M, M = rot diag(s)
    const S* W = g.Wm;
    S gW[9];
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        S acc = zero;
        for (int k = 0; k < 3; ++k) acc += (gC3[3 * a + k] + gC3[3 * k + a]) * W[3 * k + b];
        gW[3 * a + b] = acc;
      }
    S grot[9];
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        const S gM = R[a] * gW[b] + R[3 + a] * gW[3 + b] + R[6 + a] * gW[6 + b];
        grot[3 * a + b] = gM * s[b];
        gs[b] += gM * g.rot[3 * a + b];
      }
    const S w = g.q[0], x = g.q[1], y = g.q[2], z = g.q[3];
    const S* G = grot;
    S gqh[4];
    gqh[0] = 2 * (-z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]);
    gqh[1] = 2 * (y * G[1] + z * G[2] + y * G[3] - 2 * x * G[4] - w * G[5] + z * G[6]
                  + w * G[7] - 2 * x * G[8]);
    gqh[2] = 2 * (-2 * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6]
                  + z * G[7] - 2 * y * G[8]);
    gqh[3] = 2 * (-2 * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2 * z * G[4]
                  + y * G[5] + x * G[6] + y * G[7]);
    // q / max(|q|, 1e-12)
    const S corr = g.qn >= L::lit(1e-12)
                       ? (gqh[0] * qu[0] + gqh[1] * qu[1] + gqh[2] * qu[2] + gqh[3] * qu[3])
                             / (g.nc * g.nc * g.qn)
                       : zero;
    for (int k = 0; k < 4; ++k) gq[k] = gqh[k] / g.nc - corr * qu[k];
    // the Jacobian: J00 = fx rz, J02 = -fx tx rz^2, J11 = fy rz, J12 = -fy ty rz^2
    const S rz = g.rz;
    const S grz = cm.fx * gJ00 + cm.fy * gJ11 - 2 * cm.fx * g.tx * rz * gJ02
                  - 2 * cm.fy * g.ty * rz * gJ12;
    const S gtx = -cm.fx * rz * rz * gJ02;
    const S gty = -cm.fy * rz * rz * gJ12;
    gzs += g.ux * gtx + g.uy * gty - grz / (g.zs * g.zs);  // tx = zs ux, rz = 1 / zs
    gxz += g.zs * gtx * g.dux;
    gyz += g.zs * gty * g.duy;
  }
  // xz = x / zs, yz = y / zs
  gp[0] += gxz / g.zs;
  gp[1] += gyz / g.zs;
  gzs -= (gxz * g.p[0] + gyz * g.p[1]) / (g.zs * g.zs);
  gp[2] = g.in_depth ? gp[2] + gzs : gp[2];
}

template <typename S>
void backward_impl(const Args& in, const Camera<S>& cm, const S* gm2, const S* gcn,
                   const S* gdp, const S* grgb, std::vector<torch::Tensor>& out) {
  const S* means = in.means.data_ptr<S>();
  const S* quats = in.quats.data_ptr<S>();
  const S* scales = in.scales.data_ptr<S>();
  S* g_means = out[0].data_ptr<S>();
  S* g_quats = out[1].data_ptr<S>();
  S* g_scales = out[2].data_ptr<S>();
  S* g_colors = out[3].data_ptr<S>();
  const S* R = cm.R;
  const bool need_geo = gm2 || gcn;
  int64_t first = 0;  // the Gaussians before it: by the vector path
#if defined(__AVX2__) || defined(__AVX512F__)
  if constexpr (std::is_same<S, float>::value) {
    const Camera<pvf> cv = lanes_camera(cm);
    first = lane_batches(in.n, [&](int64_t b) {
      pvf gmv[3], gp[3] = {}, gq[4] = {}, gs[3] = {};
      for (int j = 0; j < PVL; ++j) {
        float gm[3];
        colour_grads(in, cm, b + j, grgb, g_colors, gm);
        for (int k = 0; k < 3; ++k) gmv[k][j] = gm[k];
        gp[2][j] = gdp ? gdp[b + j] : 0.0f;
      }
      if (need_geo) {
        pvf mv[3], qv[4], sv[3], gm2v[2], gcnv[3];
        load_lanes(means, quats, scales, b, mv, qv, sv);
        for (int j = 0; j < PVL; ++j) {
          const int64_t i = b + j;
          if (gm2)
            for (int k = 0; k < 2; ++k) gm2v[k][j] = gm2[2 * i + k];
          if (gcn)
            for (int k = 0; k < 3; ++k) gcnv[k][j] = gcn[3 * i + k];
        }
        Geo<pvf> g;
        geometry(cv, mv, qv, sv, g);
        projection_grads(cv, g, qv, sv, gm2 ? gm2v : nullptr, gcn ? gcnv : nullptr, gp, gq, gs);
      }
      pvf gmo[3];
      for (int k = 0; k < 3; ++k)
        gmo[k] = gmv[k] + cv.R[k] * gp[0] + cv.R[3 + k] * gp[1] + cv.R[6 + k] * gp[2];
      for (int j = 0; j < PVL; ++j) {
        const int64_t i = b + j;
        for (int k = 0; k < 3; ++k) g_means[3 * i + k] = gmo[k][j];
        for (int k = 0; k < 4; ++k) g_quats[4 * i + k] = gq[k][j];
        for (int k = 0; k < 3; ++k) g_scales[3 * i + k] = gs[k][j];
      }
    });
  }
#endif
#pragma omp parallel for schedule(static)
  for (int64_t i = first; i < in.n; ++i) {
    const S* m = means + 3 * i;
    const S* qu = quats + 4 * i;
    const S* s = scales + 3 * i;
    S gp[3] = {0, 0, gdp ? gdp[i] : S(0)};  // d camera-space centre
    S gm[3];                                 // d means (the SH direction's part)
    S gq[4] = {0, 0, 0, 0}, gs[3] = {0, 0, 0};
    colour_grads(in, cm, i, grgb, g_colors, gm);
    if (need_geo) {
      Geo<S> g;
      geometry(cm, m, qu, s, g);
      projection_grads(cm, g, qu, s, gm2 ? gm2 + 2 * i : nullptr, gcn ? gcn + 3 * i : nullptr,
                       gp, gq, gs);
    }
    for (int j = 0; j < 3; ++j)
      g_means[3 * i + j] = gm[j] + R[j] * gp[0] + R[3 + j] * gp[1] + R[6 + j] * gp[2];
    for (int k = 0; k < 4; ++k) g_quats[4 * i + k] = gq[k];
    for (int j = 0; j < 3; ++j) g_scales[3 * i + j] = gs[j];
  }
}

}  // namespace gsplatloc_project

// Forward. Returns means2d [N,2], conics [N,3], depths [N], radii [N] int32,
// visible [N] bool, rgb [N,3]. sh_degree -1: colors are plain [N,3] RGB.
std::vector<torch::Tensor> project_forward(
    const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
    const torch::Tensor& colors, const torch::Tensor& viewmat, const torch::Tensor& K,
    const torch::Tensor& cam_center, int64_t sh_degree, int64_t width, int64_t height,
    double near_plane, double far_plane, double eps2d) {
  using namespace gsplatloc_project;
  Args in = make_args(means, quats, scales, colors, viewmat, K, cam_center, sh_degree);
  const int64_t n = in.n;
  std::vector<torch::Tensor> out{means.new_empty({n, 2}), means.new_empty({n, 3}),
                                 means.new_empty({n}),
                                 torch::empty({n}, means.options().dtype(torch::kInt32)),
                                 torch::empty({n}, means.options().dtype(torch::kBool)),
                                 means.new_empty({n, 3})};
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gsplatloc_project_forward", [&] {
    auto cm = make_camera<scalar_t>(viewmat, K, cam_center, width, height, near_plane,
                                    far_plane, eps2d);
    forward_impl<scalar_t>(in, cm, out);
  });
  return out;
}

// Backward. g_* are the incoming gradients (an empty tensor: zero). Returns d means,
// d quats, d scales, d colors (zero for SH coefficients beyond (sh_degree + 1)^2).
std::vector<torch::Tensor> project_backward(
    const torch::Tensor& means, const torch::Tensor& quats, const torch::Tensor& scales,
    const torch::Tensor& colors, const torch::Tensor& viewmat, const torch::Tensor& K,
    const torch::Tensor& cam_center, int64_t sh_degree, int64_t width, int64_t height,
    double near_plane, double far_plane, double eps2d, const torch::Tensor& g_means2d,
    const torch::Tensor& g_conics, const torch::Tensor& g_depths, const torch::Tensor& g_rgb) {
  using namespace gsplatloc_project;
  Args in = make_args(means, quats, scales, colors, viewmat, K, cam_center, sh_degree);
  const int64_t n = in.n;
  const auto st = means.scalar_type();
  if (g_means2d.numel()) check(g_means2d, "g_means2d", st, {n, 2});
  if (g_conics.numel()) check(g_conics, "g_conics", st, {n, 3});
  if (g_depths.numel()) check(g_depths, "g_depths", st, {n});
  if (g_rgb.numel()) check(g_rgb, "g_rgb", st, {n, 3});
  std::vector<torch::Tensor> out{means.new_empty({n, 3}), quats.new_empty({n, 4}),
                                 scales.new_empty({n, 3}), torch::empty_like(colors)};
  AT_DISPATCH_FLOATING_TYPES(st, "gsplatloc_project_backward", [&] {
    using S = scalar_t;
    auto cm = make_camera<S>(viewmat, K, cam_center, width, height, near_plane, far_plane,
                             eps2d);
    auto ptr = [](const torch::Tensor& t) -> const S* {
      return t.numel() ? t.data_ptr<S>() : nullptr;
    };
    backward_impl<S>(in, cm, ptr(g_means2d), ptr(g_conics), ptr(g_depths), ptr(g_rgb), out);
  });
  return out;
}
