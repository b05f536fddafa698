// Fused CPU kernels of the renderer's training path (codesign/render/fused.py): which bins the occupancy grid
// keeps, and emission-absorption compositing of packed samples with its backward. They must match the
// pure-PyTorch path (renderer._positions, volrend.composite) in values and gradients.
//
// Layout: R rays of S bins each, bin edges t (R, S+1). Samples are packed: flat[k] = ray * S + bin is the
// dense position of packed density k; cflat[m] that of packed colour m (a subset of flat; bins without a
// colour composite black, as the dense path's zeros do). Each flat index occurs once.
//
// Compositing per ray (volrend.py): tau_i = sigma_i delta_i, T_i = exp(-sum_{j<i} tau_j) (the running sum
// in double, as torch's CPU cumsum accumulates), w_i = -T_i expm1(-tau_i), O = sum w_i,
// C = sum w_i c_i + (1 - O) bg, D = sum w_i m_i / max(O, eps). Backward with u_j = dL/dw_j:
// dL/dtau_i = u_i T_i exp(-tau_i) - sum_{j>i} u_j w_j (a reverse running sum), dL/dsigma_i = dL/dtau_i delta_i.
//
// Built without -march flags or FMA contraction, so the positions and cell indices round as torch's
// element-wise operations do (a sample on a cell boundary lands in the same cell).

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <algorithm>
#include <vector>

namespace {

constexpr int64_t kRayGrain = 64;

void check_cpu_float(const torch::Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == torch::kFloat, name, " must be a CPU float32 tensor");
}

}  // namespace

// keep (R, S): the bin has length > 0 and its midpoint o + d m lies in an occupied cell of the grid
// (binary (r, r, r), box [lo, hi]); without a grid (binary undefined) only the length counts.
torch::Tensor occupied_bins(torch::Tensor origins, torch::Tensor dirs, torch::Tensor t, torch::Tensor binary,
                            torch::Tensor box) {
  check_cpu_float(origins, "origins");
  check_cpu_float(dirs, "dirs");
  check_cpu_float(t, "t");
  origins = origins.contiguous();
  dirs = dirs.contiguous();
  t = t.contiguous();
  const int64_t R = t.size(0), S = t.size(1) - 1;
  auto keep = torch::empty({R, S}, torch::kBool);
  const bool has_grid = binary.defined() && binary.numel() > 0;
  torch::Tensor bin, bx;
  int64_t res = 0;
  float lo[3] = {0, 0, 0}, ext[3] = {1, 1, 1};
  if (has_grid) {
    bin = binary.contiguous().to(torch::kBool);
    res = bin.size(0);
    bx = box.contiguous().to(torch::kFloat);
    for (int a = 0; a < 3; ++a) {
      lo[a] = bx.data_ptr<float>()[a];
      ext[a] = bx.data_ptr<float>()[3 + a] - lo[a];
    }
  }
  const float* o = origins.data_ptr<float>();
  const float* d = dirs.data_ptr<float>();
  const float* tp = t.data_ptr<float>();
  const bool* occ = has_grid ? bin.data_ptr<bool>() : nullptr;
  bool* out = keep.data_ptr<bool>();
  const float rf = static_cast<float>(res);
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* tr = tp + r * (S + 1);
      for (int64_t i = 0; i < S; ++i) {
        bool k = (tr[i + 1] - tr[i]) > 0.0f;
        if (k && has_grid) {
          const float m = 0.5f * (tr[i + 1] + tr[i]);
          int64_t ijk[3];
          for (int a = 0; a < 3; ++a) {
            const float x = o[r * 3 + a] + d[r * 3 + a] * m;
            const float u = (x - lo[a]) / ext[a];
            if (!(u >= 0.0f && u <= 1.0f)) k = false;  // NaN is outside
            int64_t c = k ? static_cast<int64_t>(u * rf) : 0;
            ijk[a] = c < 0 ? 0 : (c > res - 1 ? res - 1 : c);
          }
          k = k && occ[(ijk[0] * res + ijk[1]) * res + ijk[2]];
        }
        out[r * S + i] = k;
      }
    }
  });
  return keep;
}

namespace {

struct Packed {
  int64_t R, S;
  torch::Tensor sigma, rgb;  // dense (R*S), (R*S*3), zeros where no sample
};

Packed scatter_packed(const torch::Tensor& t, const torch::Tensor& sigma_p, const torch::Tensor& flat,
                      const torch::Tensor& rgb_p, const torch::Tensor& cflat) {
  const int64_t R = t.size(0), S = t.size(1) - 1;
  Packed p{R, S, torch::zeros({R * S}, torch::kFloat), torch::zeros({R * S * 3}, torch::kFloat)};
  const int64_t N = flat.size(0), M = cflat.size(0);
  const int64_t* fi = flat.data_ptr<int64_t>();
  const int64_t* ci = cflat.data_ptr<int64_t>();
  const float* sp = sigma_p.data_ptr<float>();
  const float* cp = rgb_p.data_ptr<float>();
  float* sd = p.sigma.data_ptr<float>();
  float* cd = p.rgb.data_ptr<float>();
  const int64_t n_dense = R * S;
  for (int64_t k = 0; k < N; ++k) {
    TORCH_CHECK(fi[k] >= 0 && fi[k] < n_dense, "composite_packed: flat index out of range");
    sd[fi[k]] = sp[k];
  }
  for (int64_t k = 0; k < M; ++k) {
    TORCH_CHECK(ci[k] >= 0 && ci[k] < n_dense, "composite_packed: colour index out of range");
    for (int a = 0; a < 3; ++a) cd[ci[k] * 3 + a] = cp[k * 3 + a];
  }
  return p;
}

// Per-ray weights and transmittance of dense densities (row r of sigma / t).
inline void ray_weights(const float* sig, const float* tr, int64_t S, float* w, float* trans) {
  double cum = 0.0;
  float T = 1.0f;  // exp(-(float)cum), refreshed only when cum changes (most bins are empty)
  for (int64_t i = 0; i < S; ++i) {
    const float tau = sig[i] * (tr[i + 1] - tr[i]);
    trans[i] = T;
    if (tau != 0.0f) {
      w[i] = -T * std::expm1(-tau);
      cum += tau;
      T = std::exp(-static_cast<float>(cum));
    } else {
      w[i] = -T * 0.0f;  // the sign of torch's -T * expm1(-0)
    }
  }
}

const float* bg_row(const torch::Tensor& bg, int64_t r) {
  if (!bg.defined() || bg.numel() == 0) return nullptr;
  return bg.dim() == 1 ? bg.data_ptr<float>() : bg.data_ptr<float>() + r * 3;
}

}  // namespace

// Densities of the packed samples' compositing weights, w at flat[k] (the colour pass's selection).
torch::Tensor packed_weights(torch::Tensor t, torch::Tensor sigma_p, torch::Tensor flat) {
  check_cpu_float(t, "t");
  check_cpu_float(sigma_p, "sigma");
  t = t.contiguous();
  sigma_p = sigma_p.contiguous();
  flat = flat.contiguous();
  auto none = torch::empty({0, 3}, torch::kFloat);
  auto p = scatter_packed(t, sigma_p, flat, none, torch::empty({0}, torch::kLong));
  const int64_t R = p.R, S = p.S;
  auto w = torch::empty({R * S}, torch::kFloat);
  const float* sd = p.sigma.data_ptr<float>();
  const float* tp = t.data_ptr<float>();
  float* wp = w.data_ptr<float>();
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    std::vector<float> trans(S);
    for (int64_t r = r0; r < r1; ++r) ray_weights(sd + r * S, tp + r * (S + 1), S, wp + r * S, trans.data());
  });
  return w.index_select(0, flat);
}

// Returns rgb (R, 3), depth (R), opacity (R), weights (R, S), transmittance (R, S).
std::vector<torch::Tensor> composite_forward(torch::Tensor t, torch::Tensor sigma_p, torch::Tensor flat,
                                             torch::Tensor rgb_p, torch::Tensor cflat, torch::Tensor bg,
                                             double depth_eps) {
  check_cpu_float(t, "t");
  check_cpu_float(sigma_p, "sigma");
  check_cpu_float(rgb_p, "rgb");
  t = t.contiguous();
  sigma_p = sigma_p.contiguous();
  rgb_p = rgb_p.contiguous();
  flat = flat.contiguous();
  cflat = cflat.contiguous();
  if (bg.defined()) bg = bg.contiguous();
  auto p = scatter_packed(t, sigma_p, flat, rgb_p, cflat);
  const int64_t R = p.R, S = p.S;
  auto color = torch::empty({R, 3}, torch::kFloat);
  auto depth = torch::empty({R}, torch::kFloat);
  auto opacity = torch::empty({R}, torch::kFloat);
  auto weights = torch::empty({R, S}, torch::kFloat);
  auto trans = torch::empty({R, S}, torch::kFloat);
  const float* sd = p.sigma.data_ptr<float>();
  const float* cd = p.rgb.data_ptr<float>();
  const float* tp = t.data_ptr<float>();
  float *cp = color.data_ptr<float>(), *dp = depth.data_ptr<float>(), *op = opacity.data_ptr<float>();
  float *wp = weights.data_ptr<float>(), *trp = trans.data_ptr<float>();
  const float eps = static_cast<float>(depth_eps);
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const float* tr = tp + r * (S + 1);
      float* w = wp + r * S;
      ray_weights(sd + r * S, tr, S, w, trp + r * S);
      double o = 0.0, c[3] = {0.0, 0.0, 0.0}, dm = 0.0;
      for (int64_t i = 0; i < S; ++i) {
        const double wi = w[i];
        o += wi;
        for (int a = 0; a < 3; ++a) c[a] += wi * cd[(r * S + i) * 3 + a];
        dm += wi * static_cast<double>(0.5f * (tr[i + 1] + tr[i]));
      }
      const float of = static_cast<float>(o);
      const float* b = bg_row(bg, r);
      for (int a = 0; a < 3; ++a) cp[r * 3 + a] = static_cast<float>(c[a]) + (b ? (1.0f - of) * b[a] : 0.0f);
      op[r] = of;
      dp[r] = static_cast<float>(dm) / std::max(of, eps);
    }
  });
  return {color, depth, opacity, weights, trans};
}

// Gradients of the packed densities (N), packed colours (M, 3) and the background (its own shape; empty when
// bg is undefined) from the gradients of rgb (R, 3), depth (R) and opacity (R) (undefined = 0).
std::vector<torch::Tensor> composite_backward(torch::Tensor g_rgb, torch::Tensor g_depth, torch::Tensor g_opacity,
                                              torch::Tensor t, torch::Tensor sigma_p, torch::Tensor flat,
                                              torch::Tensor rgb_p, torch::Tensor cflat, torch::Tensor bg,
                                              torch::Tensor weights, torch::Tensor trans, torch::Tensor depth,
                                              torch::Tensor opacity, double depth_eps) {
  t = t.contiguous();
  sigma_p = sigma_p.contiguous();
  rgb_p = rgb_p.contiguous();
  flat = flat.contiguous();
  cflat = cflat.contiguous();
  weights = weights.contiguous();
  trans = trans.contiguous();
  if (bg.defined()) bg = bg.contiguous();
  const bool has_c = g_rgb.defined(), has_d = g_depth.defined(), has_o = g_opacity.defined();
  if (has_c) g_rgb = g_rgb.contiguous().to(torch::kFloat);
  if (has_d) g_depth = g_depth.contiguous().to(torch::kFloat);
  if (has_o) g_opacity = g_opacity.contiguous().to(torch::kFloat);
  auto p = scatter_packed(t, sigma_p, flat, rgb_p, cflat);
  const int64_t R = p.R, S = p.S;
  auto g_tau = torch::empty({R * S}, torch::kFloat);
  const bool bg_ray = bg.defined() && bg.numel() > 0 && bg.dim() == 2;
  const bool bg_one = bg.defined() && bg.numel() > 0 && bg.dim() == 1;
  auto g_bg_rows = torch::zeros({bg_one || bg_ray ? R : 0, 3}, torch::kFloat);
  const float* sd = p.sigma.data_ptr<float>();
  const float* cd = p.rgb.data_ptr<float>();
  const float* tp = t.data_ptr<float>();
  const float* wp = weights.data_ptr<float>();
  const float* trp = trans.data_ptr<float>();
  const float* dp = depth.data_ptr<float>();
  const float* op = opacity.data_ptr<float>();
  const float* gc = has_c ? g_rgb.data_ptr<float>() : nullptr;
  const float* gd = has_d ? g_depth.data_ptr<float>() : nullptr;
  const float* go = has_o ? g_opacity.data_ptr<float>() : nullptr;
  float* gt = g_tau.data_ptr<float>();
  float* gb = g_bg_rows.data_ptr<float>();
  const float eps = static_cast<float>(depth_eps);
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    std::vector<double> u(S);
    for (int64_t r = r0; r < r1; ++r) {
      const float* tr = tp + r * (S + 1);
      const float* w = wp + r * S;
      const float* T = trp + r * S;
      const float* b = bg_row(bg, r);
      const float gcr[3] = {gc ? gc[r * 3] : 0.0f, gc ? gc[r * 3 + 1] : 0.0f, gc ? gc[r * 3 + 2] : 0.0f};
      const float o = op[r];
      const float o_hat = std::max(o, eps);
      const double gdr = gd ? static_cast<double>(gd[r]) / o_hat : 0.0;  // dL/dD / max(O, eps)
      // dL/dO: the opacity's own gradient, the background's share of the colour and the depth's normaliser.
      double g_o = go ? go[r] : 0.0;
      if (b) g_o -= static_cast<double>(gcr[0]) * b[0] + static_cast<double>(gcr[1]) * b[1] +
                    static_cast<double>(gcr[2]) * b[2];
      if (gd && o >= eps) g_o -= gdr * dp[r];
      if ((bg_one || bg_ray) && gc) {
        for (int a = 0; a < 3; ++a) gb[r * 3 + a] = gcr[a] * (1.0f - o);
      }
      for (int64_t i = 0; i < S; ++i) {
        const float* c = cd + (r * S + i) * 3;
        const double mid = static_cast<double>(0.5f * (tr[i + 1] + tr[i]));
        u[i] = static_cast<double>(gcr[0]) * c[0] + static_cast<double>(gcr[1]) * c[1] +
               static_cast<double>(gcr[2]) * c[2] + g_o + gdr * mid;
      }
      double after = 0.0;  // sum_{j > i} u_j w_j
      for (int64_t i = S - 1; i >= 0; --i) {
        const float tau = sd[r * S + i] * (tr[i + 1] - tr[i]);
        const double own = u[i] * static_cast<double>(T[i]) * (tau != 0.0f ? static_cast<double>(std::exp(-tau)) : 1.0);
        gt[r * S + i] = static_cast<float>(own - after);
        after += u[i] * static_cast<double>(w[i]);
      }
    }
  });
  // Back to the packed samples.
  const int64_t N = flat.size(0), M = cflat.size(0);
  auto g_sigma = torch::empty({N}, torch::kFloat);
  auto g_col = torch::empty({M, 3}, torch::kFloat);
  const int64_t* fi = flat.data_ptr<int64_t>();
  const int64_t* ci = cflat.data_ptr<int64_t>();
  float* gs = g_sigma.data_ptr<float>();
  float* gcol = g_col.data_ptr<float>();
  at::parallel_for(0, N, 4096, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      const int64_t f = fi[k], r = f / S, i = f % S;
      gs[k] = gt[f] * (tp[r * (S + 1) + i + 1] - tp[r * (S + 1) + i]);
    }
  });
  at::parallel_for(0, M, 4096, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      const int64_t f = ci[k], r = f / S;
      for (int a = 0; a < 3; ++a) gcol[k * 3 + a] = gc ? gc[r * 3 + a] * wp[f] : 0.0f;
    }
  });
  torch::Tensor g_bg;
  if (bg_one) g_bg = g_bg_rows.sum(0);
  else if (bg_ray) g_bg = g_bg_rows;
  else g_bg = torch::empty({0}, torch::kFloat);
  return {g_sigma, g_col, g_bg};
}

// Stratified bins on [near, far] clipped to the box (sampling.stratified_bins with geometry.ray_aabb): edges
// t (R, S+1) and hit (R). With jitter (R, S) the samples are (i + jitter) / S of the segment and the edges the
// midpoints between them (first and last edge at the segment's ends); else the edges are at u (S+1).
std::vector<torch::Tensor> stratified_bins(torch::Tensor origins, torch::Tensor dirs, torch::Tensor near,
                                           torch::Tensor far, torch::Tensor box, torch::Tensor jitter,
                                           torch::Tensor u) {
  check_cpu_float(origins, "origins");
  check_cpu_float(dirs, "dirs");
  origins = origins.contiguous();
  dirs = dirs.contiguous();
  near = near.contiguous().to(torch::kFloat);
  far = far.contiguous().to(torch::kFloat);
  const int64_t R = origins.size(0);
  const bool perturb = jitter.numel() > 0;
  const int64_t S = perturb ? jitter.size(1) : u.numel() - 1;
  if (perturb) jitter = jitter.contiguous();
  else u = u.contiguous().to(torch::kFloat);
  const bool has_box = box.numel() == 6;
  float lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};
  if (has_box) {
    auto b = box.contiguous().to(torch::kFloat);
    for (int a = 0; a < 3; ++a) {
      lo[a] = b.data_ptr<float>()[a];
      hi[a] = b.data_ptr<float>()[3 + a];
    }
  }
  auto t = torch::empty({R, S + 1}, torch::kFloat);
  auto hit = torch::empty({R}, torch::kBool);
  const float *o = origins.data_ptr<float>(), *d = dirs.data_ptr<float>();
  const float *np = near.data_ptr<float>(), *fp = far.data_ptr<float>();
  const int64_t n_stride = near.numel() == 1 ? 0 : 1, f_stride = far.numel() == 1 ? 0 : 1;
  const float* jp = perturb ? jitter.data_ptr<float>() : nullptr;
  const float* up = perturb ? nullptr : u.data_ptr<float>();
  float* tp = t.data_ptr<float>();
  bool* hp = hit.data_ptr<bool>();
  const float inf = std::numeric_limits<float>::infinity();
  const float Sf = static_cast<float>(S);
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      float a_lo = np[r * n_stride], a_hi = fp[r * f_stride];
      if (has_box) {
        float t_min = -inf, t_max = inf;
        bool all_parallel = true;
        for (int a = 0; a < 3; ++a) {
          const float oa = o[r * 3 + a], da = d[r * 3 + a];
          float mn, mx;
          if (da == 0.0f) {
            const bool inside = oa >= lo[a] && oa <= hi[a];
            mn = inside ? -inf : inf;
            mx = inside ? inf : -inf;
          } else {
            all_parallel = false;
            const float t0 = (lo[a] - oa) / da, t1 = (hi[a] - oa) / da;
            mn = std::min(t0, t1);
            mx = std::max(t0, t1);
          }
          t_min = std::max(t_min, mn);
          t_max = std::min(t_max, mx);
        }
        const float t_near = std::max(t_min, 0.0f);
        const bool box_hit = t_max >= t_near && !all_parallel;
        const float t_in = box_hit ? t_near : 0.0f, t_out = box_hit ? t_max : 0.0f;
        a_lo = std::max(a_lo, t_in);
        a_hi = box_hit ? std::min(a_hi, t_out) : a_lo;
      }
      const bool h = a_hi > a_lo;
      if (!h) a_hi = a_lo;
      hp[r] = h;
      const float span = a_hi - a_lo;
      float* tr = tp + r * (S + 1);
      if (perturb) {
        const float* jr = jp + r * S;
        tr[0] = a_lo + span * 0.0f;
        float prev = (0.0f + jr[0]) / Sf;
        for (int64_t i = 1; i < S; ++i) {
          const float pt = (static_cast<float>(i) + jr[i]) / Sf;
          tr[i] = a_lo + span * (0.5f * (pt + prev));
          prev = pt;
        }
        tr[S] = a_lo + span * 1.0f;
      } else {
        for (int64_t i = 0; i <= S; ++i) tr[i] = a_lo + span * up[i];
      }
    }
  });
  return {t, hit};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("stratified_bins", &stratified_bins, "stratified bins clipped to the box (CPU, float32)");
  m.def("occupied_bins", &occupied_bins, "which bins the occupancy grid keeps (CPU, float32)");
  m.def("packed_weights", &packed_weights, "compositing weights of packed samples (CPU, float32)");
  m.def("composite_forward", &composite_forward, "composite packed samples (CPU, float32)");
  m.def("composite_backward", &composite_backward, "backward of composite_forward");
}
