// Fused CPU kernels of the renderer's training path (codesign/render/fused.py): which bins the occupancy grid
// keeps, and emission-absorption compositing of packed samples with its backward. They must match the
// pure-PyTorch path (renderer._positions, volrend.composite) in values and gradients.
//
// Layout: R rays of S bins each, bin edges t (R, S+1). Samples are packed: flat[k] = ray * S + bin is the
// bin of packed density k (each bin at most once); colour m belongs to packed sample pick[m] (samples without
// a colour composite black, as the dense path's zeros do). Bins without a sample are empty (zero density).
// Compositing works on each ray's packed samples only, in bin order (an empty bin adds nothing to the
// running sum), so its cost follows the samples kept, not R x S.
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

// The packed samples of each ray in bin order: ids[off[r] .. off[r+1]) index the packed arrays. A stable
// counting sort by ray; the renderer's packing is already in bin order within a ray (segments in order,
// row-major within a segment), other orders are sorted per ray.
struct RayLists {
  std::vector<int64_t> off, ids;
  std::vector<int32_t> ray, bin;  // per packed sample (one integer division each, here only)
};

RayLists ray_lists(const torch::Tensor& flat, int64_t R, int64_t S) {
  const int64_t N = flat.size(0);
  const int64_t* fi = flat.data_ptr<int64_t>();
  RayLists L{std::vector<int64_t>(R + 1, 0), std::vector<int64_t>(N), std::vector<int32_t>(N),
             std::vector<int32_t>(N)};
  TORCH_CHECK(R * S < (int64_t{1} << 62) && R < (int64_t{1} << 31), "composite: too many rays");
  for (int64_t k = 0; k < N; ++k) {
    TORCH_CHECK(fi[k] >= 0 && fi[k] < R * S, "composite: a sample index is outside the rays' R x S bins");
    const int64_t r = fi[k] / S;
    L.ray[k] = static_cast<int32_t>(r);
    L.bin[k] = static_cast<int32_t>(fi[k] - r * S);
    ++L.off[r + 1];
  }
  for (int64_t r = 0; r < R; ++r) L.off[r + 1] += L.off[r];
  std::vector<int64_t> pos(L.off.begin(), L.off.end() - 1);
  for (int64_t k = 0; k < N; ++k) L.ids[pos[L.ray[k]]++] = k;
  for (int64_t r = 0; r < R; ++r) {
    auto b = L.ids.begin() + L.off[r], e = L.ids.begin() + L.off[r + 1];
    bool sorted = true;
    for (auto it = b; it + 1 < e && sorted; ++it) sorted = fi[*it] < fi[*(it + 1)];
    if (!sorted) std::sort(b, e, [fi](int64_t a, int64_t c) { return fi[a] < fi[c]; });
    for (auto it = b; it + 1 < e; ++it) TORCH_CHECK(fi[*it] != fi[*(it + 1)], "composite: a bin is given twice");
  }
  return L;
}

const float* bg_row(const torch::Tensor& bg, int64_t r) {
  if (bg.numel() == 0) return nullptr;
  return bg.dim() == 1 ? bg.data_ptr<float>() : bg.data_ptr<float>() + r * 3;
}

struct Inputs {
  int64_t R, S, N;
  const float *t, *sigma, *rgb;
  const int64_t* flat;
  std::vector<int64_t> colour;  // per packed sample: its row of rgb, or -1
};

Inputs inputs_of(const torch::Tensor& t, const torch::Tensor& sigma_p, const torch::Tensor& flat,
                 const torch::Tensor& rgb_p, const torch::Tensor& pick) {
  Inputs in{t.size(0), t.size(1) - 1, flat.size(0), t.data_ptr<float>(), sigma_p.data_ptr<float>(),
            rgb_p.numel() ? rgb_p.data_ptr<float>() : nullptr, flat.data_ptr<int64_t>(), {}};
  TORCH_CHECK(sigma_p.numel() == in.N, "composite: one density per sample index");
  if (pick.numel() > 0) {
    TORCH_CHECK(rgb_p.size(0) == pick.size(0), "composite: one colour per picked sample");
    in.colour.assign(in.N, -1);
    const int64_t* pk = pick.data_ptr<int64_t>();
    for (int64_t m = 0; m < pick.size(0); ++m) {
      TORCH_CHECK(pk[m] >= 0 && pk[m] < in.N, "composite: a picked sample is outside the packed samples");
      in.colour[pk[m]] = m;
    }
  }
  return in;
}

// The optical depths tau = sigma delta of the packed samples and, per ray in bin order, the running sum of
// the taus before each (in double, as torch's CPU cumsum accumulates; float out). Then, with torch's own
// vectorised exp and expm1 (the pure path's functions, so w and T are its values bit for bit),
// T = exp(-before) and w = -T expm1(-tau). Returns w, T and expm1(-tau).
std::vector<torch::Tensor> packed_weights_of(const Inputs& in, const RayLists& L) {
  auto tau = torch::empty({in.N}, torch::kFloat);
  auto before = torch::empty({in.N}, torch::kFloat);
  float *taup = tau.data_ptr<float>(), *bp = before.data_ptr<float>();
  at::parallel_for(0, in.R, kRayGrain, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      double cum = 0.0;
      for (int64_t j = L.off[r]; j < L.off[r + 1]; ++j) {
        const int64_t k = L.ids[j];
        const float* tb = in.t + r * (in.S + 1) + L.bin[k];
        const float tau_k = in.sigma[k] * (tb[1] - tb[0]);
        taup[k] = tau_k;
        bp[k] = static_cast<float>(cum);
        cum += tau_k;
      }
    }
  });
  auto T = at::exp(before.neg_());
  auto em1 = at::expm1(tau.neg_());
  auto w = T.neg().mul_(em1);
  return {w, T, em1};
}

}  // namespace

// The compositing weights of the packed samples (N), as composite_forward gives them (the colour selection).
torch::Tensor packed_weights(torch::Tensor t, torch::Tensor sigma_p, torch::Tensor flat) {
  check_cpu_float(t, "t");
  check_cpu_float(sigma_p, "sigma");
  t = t.contiguous();
  sigma_p = sigma_p.contiguous();
  flat = flat.contiguous();
  const auto none = torch::empty({0}, torch::kLong);
  const Inputs in = inputs_of(t, sigma_p, flat, torch::empty({0, 3}, torch::kFloat), none);
  const RayLists L = ray_lists(flat, in.R, in.S);
  return packed_weights_of(in, L)[0];
}

// Composite of packed samples: densities sigma_p (N) in bins flat (N, ray * S + bin, each once), colours
// rgb_p (M, 3) of the packed samples pick (M) (the others black), background bg ((3), (R, 3) or empty: none).
// Returns rgb (R, 3), depth (R), opacity (R), the packed weights (N), transmittance (N) and expm1(-tau) (N),
// and the weights in the dense (R, S) layout when dense_weights (else an empty tensor).
std::vector<torch::Tensor> composite_forward(torch::Tensor t, torch::Tensor sigma_p, torch::Tensor flat,
                                             torch::Tensor rgb_p, torch::Tensor pick, torch::Tensor bg,
                                             double depth_eps, bool dense_weights) {
  check_cpu_float(t, "t");
  check_cpu_float(sigma_p, "sigma");
  check_cpu_float(rgb_p, "rgb");
  t = t.contiguous();
  sigma_p = sigma_p.contiguous();
  rgb_p = rgb_p.contiguous();
  flat = flat.contiguous();
  pick = pick.contiguous();
  bg = bg.contiguous();
  const Inputs in = inputs_of(t, sigma_p, flat, rgb_p, pick);
  const RayLists L = ray_lists(flat, in.R, in.S);
  const int64_t R = in.R, S = in.S;
  auto color = torch::empty({R, 3}, torch::kFloat);
  auto depth = torch::empty({R}, torch::kFloat);
  auto opacity = torch::empty({R}, torch::kFloat);
  auto wT = packed_weights_of(in, L);
  auto w = wT[0], em1 = wT[2];
  float *cp = color.data_ptr<float>(), *dp = depth.data_ptr<float>(), *op = opacity.data_ptr<float>();
  const float* wp = w.data_ptr<float>();
  const float eps = static_cast<float>(depth_eps);
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t* ids = L.ids.data() + L.off[r];
      const int64_t n = L.off[r + 1] - L.off[r];
      double o = 0.0, c[3] = {0.0, 0.0, 0.0}, dm = 0.0;
      for (int64_t j = 0; j < n; ++j) {
        const int64_t k = ids[j], i = L.bin[k];
        const double wk = wp[k];
        const float* tb = in.t + r * (S + 1) + i;
        o += wk;
        dm += wk * static_cast<double>(0.5f * (tb[1] + tb[0]));
        if (!in.colour.empty() && in.colour[k] >= 0) {
          const float* ck = in.rgb + in.colour[k] * 3;
          for (int a = 0; a < 3; ++a) c[a] += wk * ck[a];
        }
      }
      const float of = static_cast<float>(o);
      const float* b = bg_row(bg, r);
      for (int a = 0; a < 3; ++a) cp[r * 3 + a] = static_cast<float>(c[a]) + (b ? (1.0f - of) * b[a] : 0.0f);
      op[r] = of;
      dp[r] = static_cast<float>(dm) / std::max(of, eps);
    }
  });
  torch::Tensor dense = torch::empty({0}, torch::kFloat);
  if (dense_weights) dense = torch::zeros({R * S}, torch::kFloat).index_put_({flat}, w).reshape({R, S});
  return {color, depth, opacity, w, wT[1], em1, dense};
}

// Gradients of the packed densities (N), the picked colours (M, 3) and the background (its own shape; empty
// when there is none) from the gradients of rgb (R, 3), depth (R) and opacity (R) (undefined = 0), given
// composite_forward's packed weights w, transmittance T, expm1(-tau), depth and opacity.
std::vector<torch::Tensor> composite_backward(torch::Tensor g_rgb, torch::Tensor g_depth, torch::Tensor g_opacity,
                                              torch::Tensor t, torch::Tensor sigma_p, torch::Tensor flat,
                                              torch::Tensor rgb_p, torch::Tensor pick, torch::Tensor bg,
                                              torch::Tensor w, torch::Tensor T, torch::Tensor em1,
                                              torch::Tensor depth, torch::Tensor opacity, double depth_eps) {
  t = t.contiguous();
  sigma_p = sigma_p.contiguous();
  rgb_p = rgb_p.contiguous();
  flat = flat.contiguous();
  pick = pick.contiguous();
  bg = bg.contiguous();
  w = w.contiguous();
  T = T.contiguous();
  em1 = em1.contiguous();
  const bool has_c = g_rgb.defined(), has_d = g_depth.defined(), has_o = g_opacity.defined();
  if (has_c) g_rgb = g_rgb.contiguous().to(torch::kFloat);
  if (has_d) g_depth = g_depth.contiguous().to(torch::kFloat);
  if (has_o) g_opacity = g_opacity.contiguous().to(torch::kFloat);
  const Inputs in = inputs_of(t, sigma_p, flat, rgb_p, pick);
  const RayLists L = ray_lists(flat, in.R, in.S);
  const int64_t R = in.R, S = in.S, N = in.N;
  const bool has_bg = bg.numel() > 0;
  auto g_sigma = torch::empty({N}, torch::kFloat);
  auto g_bg_rows = torch::zeros({has_bg ? R : 0, 3}, torch::kFloat);
  const float *wp = w.data_ptr<float>(), *Tp = T.data_ptr<float>(), *ep = em1.data_ptr<float>();
  const float *dp = depth.data_ptr<float>(), *op = opacity.data_ptr<float>();
  const float* gc = has_c ? g_rgb.data_ptr<float>() : nullptr;
  const float* gd = has_d ? g_depth.data_ptr<float>() : nullptr;
  const float* go = has_o ? g_opacity.data_ptr<float>() : nullptr;
  float* gs = g_sigma.data_ptr<float>();
  float* gb = g_bg_rows.data_ptr<float>();
  const float eps = static_cast<float>(depth_eps);
  at::parallel_for(0, R, kRayGrain, [&](int64_t r0, int64_t r1) {
    std::vector<double> u;
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t* ids = L.ids.data() + L.off[r];
      const int64_t n = L.off[r + 1] - L.off[r];
      const float* b = bg_row(bg, r);
      const float gcr[3] = {gc ? gc[r * 3] : 0.0f, gc ? gc[r * 3 + 1] : 0.0f, gc ? gc[r * 3 + 2] : 0.0f};
      const float o = op[r];
      const double gdr = gd ? static_cast<double>(gd[r]) / std::max(o, eps) : 0.0;  // dL/dD / max(O, eps)
      // dL/dO: the opacity's own gradient, the background's share of the colour and the depth's normaliser
      // (max(O, eps) passes the gradient where O >= eps, as torch's clamp_min).
      double g_o = go ? go[r] : 0.0;
      if (b) g_o -= static_cast<double>(gcr[0]) * b[0] + static_cast<double>(gcr[1]) * b[1] +
                    static_cast<double>(gcr[2]) * b[2];
      if (gd && o >= eps) g_o -= gdr * dp[r];
      if (b && gc) {
        for (int a = 0; a < 3; ++a) gb[r * 3 + a] = gcr[a] * (1.0f - o);
      }
      u.resize(n);
      for (int64_t j = 0; j < n; ++j) {  // u_j = dL/dw_j
        const int64_t k = ids[j], i = L.bin[k];
        const float* tb = in.t + r * (S + 1) + i;
        double uj = g_o + gdr * static_cast<double>(0.5f * (tb[1] + tb[0]));
        if (!in.colour.empty() && in.colour[k] >= 0) {
          const float* ck = in.rgb + in.colour[k] * 3;
          uj += static_cast<double>(gcr[0]) * ck[0] + static_cast<double>(gcr[1]) * ck[1] +
                static_cast<double>(gcr[2]) * ck[2];
        }
        u[j] = uj;
      }
      double after = 0.0;  // sum over the later samples of u_j w_j
      for (int64_t j = n - 1; j >= 0; --j) {
        const int64_t k = ids[j], i = L.bin[k];
        const float* tb = in.t + r * (S + 1) + i;
        const float delta = tb[1] - tb[0];
        // dw/dtau = T exp(-tau), with exp(-tau) as expm1(-tau) + 1 (torch's expm1 backward).
        const double own = u[j] * static_cast<double>(Tp[k]) * (static_cast<double>(ep[k]) + 1.0);
        gs[k] = static_cast<float>(own - after) * delta;
        after += u[j] * static_cast<double>(wp[k]);
      }
    }
  });
  const int64_t M = pick.numel();
  auto g_col = torch::zeros({M, 3}, torch::kFloat);
  if (gc) {
    const int64_t* pk = pick.data_ptr<int64_t>();
    float* gcol = g_col.data_ptr<float>();
    for (int64_t m = 0; m < M; ++m) {
      const int64_t k = pk[m], r = L.ray[k];
      for (int a = 0; a < 3; ++a) gcol[m * 3 + a] = gc[r * 3 + a] * wp[k];
    }
  }
  torch::Tensor g_bg = torch::empty({0}, torch::kFloat);
  if (has_bg) g_bg = bg.dim() == 1 ? g_bg_rows.sum(0) : g_bg_rows;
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

// The samples of segment [s0, s1) still to evaluate: kept bins of rays whose optical depth so far is not above
// log_stop (early termination; +inf: none stops). Returns ray (n) and flat bin (n) indices in row-major order
// (torch.nonzero's), and, when origins/dirs are given, the positions o + d m at the bin centres (n, 3).
std::vector<torch::Tensor> segment_samples(torch::Tensor keep, torch::Tensor optical, int64_t s0, int64_t s1,
                                           double log_stop, torch::Tensor t, torch::Tensor origins,
                                           torch::Tensor dirs) {
  keep = keep.contiguous();
  optical = optical.contiguous();
  t = t.contiguous();
  const int64_t R = keep.size(0), S = keep.size(1);
  TORCH_CHECK(0 <= s0 && s0 < s1 && s1 <= S, "segment_samples: need 0 <= s0 < s1 <= S");
  const bool* kp = keep.data_ptr<bool>();
  const float* op = optical.data_ptr<float>();
  const float stop = static_cast<float>(log_stop);
  std::vector<int64_t> rows, flats;
  rows.reserve(R * (s1 - s0) / 2);
  flats.reserve(R * (s1 - s0) / 2);
  for (int64_t r = 0; r < R; ++r) {
    if (op[r] > stop) continue;
    for (int64_t i = s0; i < s1; ++i) {
      if (kp[r * S + i]) {
        rows.push_back(r);
        flats.push_back(r * S + i);
      }
    }
  }
  const int64_t n = static_cast<int64_t>(rows.size());
  auto rr = torch::empty({n}, torch::kLong), fl = torch::empty({n}, torch::kLong);
  std::copy(rows.begin(), rows.end(), rr.data_ptr<int64_t>());
  std::copy(flats.begin(), flats.end(), fl.data_ptr<int64_t>());
  torch::Tensor x = torch::empty({0, 3}, torch::kFloat);
  if (origins.numel() > 0) {
    check_cpu_float(origins, "origins");
    check_cpu_float(dirs, "dirs");
    origins = origins.contiguous();
    dirs = dirs.contiguous();
    x = torch::empty({n, 3}, torch::kFloat);
    const float *o = origins.data_ptr<float>(), *d = dirs.data_ptr<float>(), *tp = t.data_ptr<float>();
    float* xp = x.data_ptr<float>();
    for (int64_t k = 0; k < n; ++k) {
      const int64_t r = rows[k], i = flats[k] - r * S;
      const float* tb = tp + r * (S + 1) + i;
      const float m = 0.5f * (tb[1] + tb[0]);
      for (int a = 0; a < 3; ++a) xp[k * 3 + a] = o[r * 3 + a] + d[r * 3 + a] * m;
    }
  }
  return {rr, fl, x};
}

// optical[ray[k]] += sigma[k] * delta(flat[k]), in sample order (as index_add).
void add_optical_depth(torch::Tensor optical, torch::Tensor ray, torch::Tensor flat, torch::Tensor sigma,
                       torch::Tensor t) {
  TORCH_CHECK(optical.is_contiguous() && optical.scalar_type() == torch::kFloat, "optical: contiguous float32");
  ray = ray.contiguous();
  flat = flat.contiguous();
  sigma = sigma.contiguous().to(torch::kFloat);
  t = t.contiguous();
  const int64_t S = t.size(1) - 1, n = ray.numel();
  const int64_t *rp = ray.data_ptr<int64_t>(), *fp = flat.data_ptr<int64_t>();
  const float *sp = sigma.data_ptr<float>(), *tp = t.data_ptr<float>();
  float* op = optical.data_ptr<float>();
  for (int64_t k = 0; k < n; ++k) {
    const int64_t r = rp[k], i = fp[k] - r * S;
    const float* tb = tp + r * (S + 1) + i;
    op[r] += sp[k] * (tb[1] - tb[0]);
  }
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("stratified_bins", &stratified_bins, "stratified bins clipped to the box (CPU, float32)");
  m.def("segment_samples", &segment_samples, "a segment's samples to evaluate, and their positions");
  m.def("add_optical_depth", &add_optical_depth, "accumulate the optical depth of evaluated samples");
  m.def("occupied_bins", &occupied_bins, "which bins the occupancy grid keeps (CPU, float32)");
  m.def("packed_weights", &packed_weights, "compositing weights of packed samples (CPU, float32)");
  m.def("composite_forward", &composite_forward, "composite packed samples (CPU, float32)");
  m.def("composite_backward", &composite_backward, "backward of composite_forward");
}
