// Fused CPU kernels for the multi-resolution (dense or hashed) trilinear grid lookup of
// codesign/fields/grid.py, and its backward. Must match grid_lookup_torch in values and gradients.
//
// Layout: table (T, F) row-major; level l occupies rows [offsets[l], offsets[l] + sizes[l]).
// A point u in [0,1]^3 at level l (resolution r cells per axis): pos = u * r, i0 = clamp(floor(pos), 0, r-1),
// frac = pos - i0; corner c = (cx, cy, cz) in {0,1}^3 has weight prod_d (c_d ? frac_d : 1 - frac_d) and
// index i + j (r+1) + k (r+1)^2 (dense) or ((i * 1) ^ (j * 2654435761) ^ (k * 805459861)) % size (hashed).
// Output (N, L*F), level-major.
//
// Forward and point gradient: parallel over points. Table gradient: parallel over levels (disjoint rows, no
// atomics; levels dealt to threads by size) when threads <= levels, else over (level, point chunk) with atomic
// adds.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

constexpr int64_t kGrain = 2048;

struct Level {
  int64_t offset, res, size;
  bool hashed;
};

std::vector<Level> levels_of(const torch::Tensor& offsets, const torch::Tensor& res, const torch::Tensor& hashed,
                             const torch::Tensor& sizes) {
  auto o = offsets.contiguous().to(torch::kCPU, torch::kLong);
  auto r = res.contiguous().to(torch::kCPU, torch::kLong);
  auto s = sizes.contiguous().to(torch::kCPU, torch::kLong);
  auto h = hashed.contiguous().to(torch::kCPU, torch::kBool);
  std::vector<Level> out(o.numel());
  for (int64_t l = 0; l < o.numel(); ++l) {
    out[l] = Level{o.data_ptr<int64_t>()[l], r.data_ptr<int64_t>()[l], s.data_ptr<int64_t>()[l],
                   h.data_ptr<bool>()[l]};
  }
  return out;
}

template <typename scalar_t>
inline void corners_of(const scalar_t* u, const Level& lv, int64_t idx[8], scalar_t w[8], scalar_t frac[3]) {
  int64_t i0[3];
  const int64_t r = lv.res;
  for (int d = 0; d < 3; ++d) {
    const scalar_t pos = u[d] * static_cast<scalar_t>(r);
    scalar_t fl = std::floor(pos);
    // Written so that NaN lands in cell 0 (comparisons with NaN are false): never an out-of-range index.
    if (!(fl >= 0)) fl = 0;
    if (!(fl <= static_cast<scalar_t>(r - 1))) fl = static_cast<scalar_t>(r - 1);
    frac[d] = pos - fl;
    i0[d] = static_cast<int64_t>(fl);
  }
  const int64_t r1 = r + 1;
  for (int c = 0; c < 8; ++c) {
    const int64_t cx = c & 1, cy = (c >> 1) & 1, cz = (c >> 2) & 1;
    const int64_t ix = i0[0] + cx, iy = i0[1] + cy, iz = i0[2] + cz;
    int64_t id;
    if (lv.hashed) {
      const uint64_t hsh = static_cast<uint64_t>(ix) ^ (static_cast<uint64_t>(iy) * 2654435761ULL) ^
                           (static_cast<uint64_t>(iz) * 805459861ULL);
      id = static_cast<int64_t>(hsh % static_cast<uint64_t>(lv.size));
    } else {
      id = ix + iy * r1 + iz * r1 * r1;
    }
    idx[c] = lv.offset + id;
    const scalar_t wx = cx ? frac[0] : 1 - frac[0];
    const scalar_t wy = cy ? frac[1] : 1 - frac[1];
    const scalar_t wz = cz ? frac[2] : 1 - frac[2];
    w[c] = wx * wy * wz;
  }
}

template <typename scalar_t>
inline void atomic_add(scalar_t* addr, scalar_t v) {
#pragma omp atomic
  *addr += v;
}

void check_inputs(const torch::Tensor& u, const torch::Tensor& table) {
  TORCH_CHECK(u.device().is_cpu() && table.device().is_cpu(), "grid ext: CPU tensors only");
  TORCH_CHECK(u.dim() == 2 && u.size(1) == 3, "grid ext: u must be (N, 3)");
  TORCH_CHECK(table.dim() == 2, "grid ext: table must be (T, F)");
  TORCH_CHECK(u.scalar_type() == table.scalar_type(), "grid ext: u and table must share a dtype");
  TORCH_CHECK(u.is_contiguous() && table.is_contiguous(), "grid ext: inputs must be contiguous");
}

}  // namespace

// FC > 0: number of features known at compile time (unrolled, vectorised); FC == 0: runtime F.
template <typename scalar_t, int FC>
void forward_kernel(const scalar_t* up, const scalar_t* tp, scalar_t* op, const std::vector<Level>& lv, int64_t N,
                    int64_t F_rt) {
  const int64_t F = FC > 0 ? FC : F_rt;
  const int64_t L = static_cast<int64_t>(lv.size());
  at::parallel_for(0, N, kGrain, [&](int64_t b, int64_t e) {
    int64_t idx[8];
    scalar_t w[8], frac[3];
    // Level by level over the chunk's points: one level's table rows at a time in cache.
    for (int64_t l = 0; l < L; ++l) {
      for (int64_t n = b; n < e; ++n) {
        corners_of<scalar_t>(up + 3 * n, lv[l], idx, w, frac);
        scalar_t acc[FC > 0 ? FC : 1];
        scalar_t* o = op + n * L * F + l * F;
        if constexpr (FC > 0) {
          for (int f = 0; f < FC; ++f) acc[f] = 0;
          for (int c = 0; c < 8; ++c) {
            const scalar_t* t = tp + idx[c] * FC;
            for (int f = 0; f < FC; ++f) acc[f] += w[c] * t[f];
          }
          for (int f = 0; f < FC; ++f) o[f] = acc[f];
        } else {
          for (int64_t f = 0; f < F; ++f) o[f] = 0;
          for (int c = 0; c < 8; ++c) {
            const scalar_t* t = tp + idx[c] * F;
            for (int64_t f = 0; f < F; ++f) o[f] += w[c] * t[f];
          }
        }
      }
    }
  });
}

// Table gradient. Levels own disjoint table rows, so when there are at least as many levels as threads
// each thread takes whole levels and plain (non-atomic, deterministic) adds suffice; otherwise
// (level, point-chunk) tasks run in parallel with atomic adds.
template <typename scalar_t, int FC>
void backward_table_kernel(const scalar_t* up, const scalar_t* gp, scalar_t* gtp, const std::vector<Level>& lv,
                           int64_t N, int64_t F_rt) {
  const int64_t F = FC > 0 ? FC : F_rt;
  const int64_t L = static_cast<int64_t>(lv.size());
  const int64_t nt = at::get_num_threads();
  auto run = [&](int64_t l, int64_t b, int64_t e, bool atomic) {
    int64_t idx[8];
    scalar_t w[8], frac[3];
    for (int64_t n = b; n < e; ++n) {
      corners_of<scalar_t>(up + 3 * n, lv[l], idx, w, frac);
      const scalar_t* go = gp + n * L * F + l * F;
      for (int c = 0; c < 8; ++c) {
        scalar_t* gt = gtp + idx[c] * F;
        if (atomic) {
          for (int64_t f = 0; f < F; ++f) atomic_add<scalar_t>(gt + f, w[c] * go[f]);
        } else if constexpr (FC > 0) {
          for (int f = 0; f < FC; ++f) gt[f] += w[c] * go[f];
        } else {
          for (int64_t f = 0; f < F; ++f) gt[f] += w[c] * go[f];
        }
      }
    }
  };
  if (nt <= 1 || N <= kGrain) {
    for (int64_t l = 0; l < L; ++l) run(l, 0, N, false);
  } else if (nt <= L) {
    // Whole levels per thread, dealt in snake order of size (largest first): the finest levels miss the caches
    // and cost the most, so consecutive blocks of levels (all the fine ones on one thread) would leave the
    // other threads waiting.
    std::vector<int64_t> order(L), owner(L);
    for (int64_t l = 0; l < L; ++l) order[l] = l;
    std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) { return lv[a].size > lv[b].size; });
    for (int64_t i = 0; i < L; ++i) {
      const int64_t round = i / nt, pos = i % nt;
      owner[order[i]] = round % 2 == 0 ? pos : nt - 1 - pos;
    }
    at::parallel_for(0, nt, 1, [&](int64_t tb, int64_t te) {
      for (int64_t t = tb; t < te; ++t) {
        for (int64_t l = 0; l < L; ++l) {
          if (owner[l] == t) run(l, 0, N, false);
        }
      }
    });
  } else {
    const int64_t chunks = (nt + L - 1) / L;
    const int64_t step = (N + chunks - 1) / chunks;
    at::parallel_for(0, L * chunks, 1, [&](int64_t tb, int64_t te) {
      for (int64_t task = tb; task < te; ++task) {
        const int64_t l = task / chunks, c = task % chunks;
        run(l, c * step, std::min(N, (c + 1) * step), true);
      }
    });
  }
}

// Point gradient: d out / d u_d = r * sum_c (d w_c / d frac_d) <go, table[idx_c]>, parallel over points.
template <typename scalar_t>
void backward_u_kernel(const scalar_t* up, const scalar_t* tp, const scalar_t* gp, scalar_t* gup,
                       const std::vector<Level>& lv, int64_t N, int64_t F) {
  const int64_t L = static_cast<int64_t>(lv.size());
  at::parallel_for(0, N, kGrain, [&](int64_t b, int64_t e) {
    int64_t idx[8];
    scalar_t w[8], frac[3];
    for (int64_t k = 3 * b; k < 3 * e; ++k) gup[k] = 0;
    for (int64_t l = 0; l < L; ++l) {  // level by level over the chunk's points, as the forward pass
      for (int64_t n = b; n < e; ++n) {
        scalar_t gu[3] = {0, 0, 0};
        corners_of<scalar_t>(up + 3 * n, lv[l], idx, w, frac);
        const scalar_t* go = gp + n * L * F + l * F;
        const scalar_t r = static_cast<scalar_t>(lv[l].res);
        for (int c = 0; c < 8; ++c) {
          const scalar_t* t = tp + idx[c] * F;
          scalar_t dot = 0;
          for (int64_t f = 0; f < F; ++f) dot += go[f] * t[f];
          const int cx = c & 1, cy = (c >> 1) & 1, cz = (c >> 2) & 1;
          const scalar_t wx = cx ? frac[0] : 1 - frac[0];
          const scalar_t wy = cy ? frac[1] : 1 - frac[1];
          const scalar_t wz = cz ? frac[2] : 1 - frac[2];
          gu[0] += (cx ? 1 : -1) * wy * wz * dot * r;
          gu[1] += (cy ? 1 : -1) * wx * wz * dot * r;
          gu[2] += (cz ? 1 : -1) * wx * wy * dot * r;
        }
        for (int d = 0; d < 3; ++d) gup[3 * n + d] += gu[d];
      }
    }
  });
}

#define CODESIGN_DISPATCH_F(F, FN, ...) \
  switch (F) {                          \
    case 1: FN<scalar_t, 1>(__VA_ARGS__); break; \
    case 2: FN<scalar_t, 2>(__VA_ARGS__); break; \
    case 4: FN<scalar_t, 4>(__VA_ARGS__); break; \
    case 8: FN<scalar_t, 8>(__VA_ARGS__); break; \
    default: FN<scalar_t, 0>(__VA_ARGS__); break; \
  }

torch::Tensor grid_forward(torch::Tensor u, torch::Tensor table, torch::Tensor offsets, torch::Tensor res,
                           torch::Tensor hashed, torch::Tensor sizes) {
  check_inputs(u, table);
  const auto lv = levels_of(offsets, res, hashed, sizes);
  const int64_t N = u.size(0), F = table.size(1), L = static_cast<int64_t>(lv.size());
  auto out = torch::empty({N, L * F}, u.options());
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "grid_forward", [&] {
    CODESIGN_DISPATCH_F(F, forward_kernel, u.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(),
                        out.data_ptr<scalar_t>(), lv, N, F);
  });
  return out;
}

std::vector<torch::Tensor> grid_backward(torch::Tensor grad_out, torch::Tensor u, torch::Tensor table,
                                         torch::Tensor offsets, torch::Tensor res, torch::Tensor hashed,
                                         torch::Tensor sizes, bool need_grad_u) {
  check_inputs(u, table);
  const auto lv = levels_of(offsets, res, hashed, sizes);
  const int64_t N = u.size(0), F = table.size(1), L = static_cast<int64_t>(lv.size());
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.size(0) == N && grad_out.size(1) == L * F,
              "grid ext: grad_out must be contiguous (N, L*F)");
  TORCH_CHECK(grad_out.scalar_type() == u.scalar_type(), "grid ext: grad_out must share u's dtype");
  auto g_table = torch::zeros_like(table);
  auto g_u = need_grad_u ? torch::empty_like(u) : torch::Tensor();
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "grid_backward", [&] {
    CODESIGN_DISPATCH_F(F, backward_table_kernel, u.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(),
                        g_table.data_ptr<scalar_t>(), lv, N, F);
    if (need_grad_u) {
      backward_u_kernel<scalar_t>(u.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(),
                                  g_u.data_ptr<scalar_t>(), lv, N, F);
    }
  });
  return {g_table, g_u};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &grid_forward, "multi-resolution grid trilinear lookup (CPU)");
  m.def("backward", &grid_backward, "backward of the grid lookup: table gradient (+ point gradient)");
}
