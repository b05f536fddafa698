// Fused CPU forward and backward of the grid field's tiny MLPs (Linear, ReLU, ..., Linear; float32), for
// codesign/fields/kernels.py. Must match the eager nn.Sequential in values and gradients.
//
// Why: the layers are 64 wide. Eager PyTorch runs one GEMM per layer over the whole batch and sends every
// (N, 64) activation through memory several more times (bias, ReLU, its mask, the bias gradient). Here the
// batch goes through in chunks of kChunk rows: a chunk's activations stay in L1/L2 from one layer to the next,
// bias, ReLU (and its backward mask) are applied as each output tile is stored, and the weight gradients are
// summed per chunk (float32) and over chunks and threads (double, in a fixed order). The colour head's input (its parts and the
// directions' spherical harmonics) is assembled per chunk, and its sigmoid applied there.
//
// Layout: every activation is a row-major (rows, width padded to 16) buffer whose padding columns are zero;
// weights are kept as W (out, in_padded) for the backward pass and W^T (in, out_padded) for the forward pass.
// The backward pass runs each chunk's forward pass again (in cache) instead of keeping activations.
//
// One register-blocked micro-kernel does all three products: C[i, :] = sum_k A(i, k) B[k, :] over 6 rows i at
// a time and up to 64 columns (AVX-512: 24 accumulators of 16 floats; without AVX-512, 16 columns at a time so
// the accumulators still fit the 16 AVX registers), with an epilogue as it stores C: bias, bias and ReLU, or
// the ReLU's backward mask. Built with -march=native, once per CPU (the build is keyed by the CPU).

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <immintrin.h>

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstring>
#include <mutex>
#include <vector>

namespace {

// One machine vector of floats: 16 with AVX-512, 8 with AVX/AVX2 (a wider GCC vector type than the registers
// spilled its accumulators there). Activations are padded to 16 columns either way.
// kMaxBlocks: column blocks (of kW floats) per register tile, so that the accumulators of a tile of 6 rows, a
// row of B and a broadcast fit the kRegs vector registers.
#if defined(__AVX512F__)
constexpr int kW = 16, kRegs = 32, kMaxBlocks = 4;
#elif defined(__AVX__)
constexpr int kW = 8, kRegs = 16, kMaxBlocks = 2;
#else
constexpr int kW = 4, kRegs = 16, kMaxBlocks = 2;
#endif
typedef float vec __attribute__((vector_size(4 * kW)));
constexpr int64_t kChunk = 128;  // rows per chunk: a chunk's activations stay in cache across the layers

typedef float vec_u __attribute__((vector_size(4 * kW), aligned(4), may_alias));  // unaligned access
inline vec load(const float* p) { return *reinterpret_cast<const vec_u*>(p); }
inline void store(float* p, vec v) { *reinterpret_cast<vec_u*>(p) = v; }
// max(0, v), by an instruction (a vector ternary made GCC spill without AVX-512). maxps returns its second
// operand when either is NaN, so a NaN passes through as it does through torch.relu.
inline vec relu(vec v) {
#if defined(__AVX512F__)
  return reinterpret_cast<vec>(_mm512_max_ps(_mm512_setzero_ps(), reinterpret_cast<__m512>(v)));
#elif defined(__AVX__)
  return reinterpret_cast<vec>(_mm256_max_ps(_mm256_setzero_ps(), reinterpret_cast<__m256>(v)));
#else
  return reinterpret_cast<vec>(_mm_max_ps(_mm_setzero_ps(), reinterpret_cast<__m128>(v)));
#endif
}
// *p in every lane, as a broadcast straight from memory (a load-port uop): GCC's own lowering of a scalar
// splat loads it and shuffles it on port 5, which the second FMA unit shares.
inline vec splat(const float* p) {
#if defined(__AVX512F__)
  return reinterpret_cast<vec>(_mm512_set1_ps(*p));
#elif defined(__AVX__)
  return reinterpret_cast<vec>(_mm256_broadcast_ss(p));
#else
  return vec{} + *p;
#endif
}
inline int64_t pad16(int64_t n) { return (n + 15) / 16 * 16; }
inline int64_t pad4(int64_t n) { return (n + 3) / 4 * 4; }

// What a tile does as it stores C: nothing more; add a bias row; add a bias row and apply ReLU; keep C only where
// a mask matrix (the ReLU's output, laid out as C) is positive: the ReLU's backward.
enum Epilogue { kPlain, kBias, kBiasRelu, kMask };

inline vec keep_positive(vec v, vec m) {
#if defined(__AVX512F__)
  const __m512 z = _mm512_setzero_ps();
  return reinterpret_cast<vec>(_mm512_maskz_mov_ps(_mm512_cmp_ps_mask(reinterpret_cast<__m512>(m), z, _CMP_GT_OQ),
                                                   reinterpret_cast<__m512>(v)));
#elif defined(__AVX__)
  const __m256 keep = _mm256_cmp_ps(reinterpret_cast<__m256>(m), _mm256_setzero_ps(), _CMP_GT_OQ);
  return reinterpret_cast<vec>(_mm256_and_ps(reinterpret_cast<__m256>(v), keep));
#else
  return reinterpret_cast<vec>(_mm_and_ps(reinterpret_cast<__m128>(v), _mm_cmpgt_ps(reinterpret_cast<__m128>(m),
                                                                                    _mm_setzero_ps())));
#endif
}

template <int NB, int R, int E>
inline void tile(const float* A, int64_t ai, int64_t ak, int64_t K, const float* B, int64_t ldb, float* C,
                 int64_t ldc, const float* aux) {
  // The fixed loops are unrolled first (#pragma GCC unroll), so that the accumulators become registers: left
  // as an array, GCC kept a copy of each in memory, stored on every k without AVX-512 (a store-bound loop).
  vec acc[R][NB];
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 4
    for (int j = 0; j < NB; ++j) acc[r][j] = E == kBias || E == kBiasRelu ? load(aux + kW * j) : vec{};
  }
  for (int64_t k = 0; k < K; ++k) {
    vec b[NB];
#pragma GCC unroll 4
    for (int j = 0; j < NB; ++j) b[j] = load(B + k * ldb + kW * j);
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) {
      const vec a = splat(A + r * ai + k * ak);
#pragma GCC unroll 4
      for (int j = 0; j < NB; ++j) acc[r][j] += a * b[j];
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 4
    for (int j = 0; j < NB; ++j) {
      vec v = acc[r][j];
      if (E == kBiasRelu) v = relu(v);
      if (E == kMask) v = keep_positive(v, load(aux + r * ldc + kW * j));
      store(C + r * ldc + kW * j, v);
    }
  }
}

template <int NB, int E>
void rows_(const float* A, int64_t ai, int64_t ak, int64_t I, int64_t K, const float* B, int64_t ldb, float* C,
           int64_t ldc, const float* aux) {
  // Tiles of 6 rows where 6 x NB accumulators fit the registers (fewer loads per FMA), then 4 and 2; one column
  // block alone: 8 rows, or its few accumulators could not hide the FMA latency.
  constexpr int kBig = NB == 1 ? 8 : (6 * NB + NB + 1 <= kRegs ? 6 : 4);
  auto at = [&](int64_t i) { return E == kMask ? aux + i * ldc : aux; };  // a mask has rows, a bias does not
  int64_t i = 0;
  for (; i + kBig <= I; i += kBig) tile<NB, kBig, E>(A + i * ai, ai, ak, K, B, ldb, C + i * ldc, ldc, at(i));
  for (; i + 4 <= I; i += 4) tile<NB, 4, E>(A + i * ai, ai, ak, K, B, ldb, C + i * ldc, ldc, at(i));
  for (; i < I; i += 2) tile<NB, 2, E>(A + i * ai, ai, ak, K, B, ldb, C + i * ldc, ldc, at(i));
}

template <int E>
void gemm_(const float* A, int64_t ai, int64_t ak, int64_t I, int64_t K, const float* B, int64_t ldb, int64_t N,
           float* C, int64_t ldc, const float* aux) {
  for (int64_t c = 0; c < N; c += kW * kMaxBlocks) {
    const int nb = static_cast<int>(std::min<int64_t>(kMaxBlocks, (N - c) / kW));
    const float* ac = E == kPlain ? nullptr : aux + c;
    switch (nb) {
      case 4: rows_<4, E>(A, ai, ak, I, K, B + c, ldb, C + c, ldc, ac); break;
      case 3: rows_<3, E>(A, ai, ak, I, K, B + c, ldb, C + c, ldc, ac); break;
      case 2: rows_<2, E>(A, ai, ak, I, K, B + c, ldb, C + c, ldc, ac); break;
      default: rows_<1, E>(A, ai, ak, I, K, B + c, ldb, C + c, ldc, ac); break;
    }
  }
}

// C[0:I, 0:N] = A(0:I, 0:K) B[0:K, 0:N] with the epilogue (aux: the bias row, or the mask laid out as C),
// A(i, k) = A[i * ai + k * ak]; I % 2 == 0, N % 16 == 0.
void gemm(const float* A, int64_t ai, int64_t ak, int64_t I, int64_t K, const float* B, int64_t ldb, int64_t N,
          float* C, int64_t ldc, Epilogue e = kPlain, const float* aux = nullptr) {
  switch (e) {
    case kBias: gemm_<kBias>(A, ai, ak, I, K, B, ldb, N, C, ldc, aux); break;
    case kBiasRelu: gemm_<kBiasRelu>(A, ai, ak, I, K, B, ldb, N, C, ldc, aux); break;
    case kMask: gemm_<kMask>(A, ai, ak, I, K, B, ldb, N, C, ldc, aux); break;
    default: gemm_<kPlain>(A, ai, ak, I, K, B, ldb, N, C, ldc, nullptr); break;
  }
}

struct Net {
  std::vector<int64_t> dim, pdim;    // widths d_0..d_L and padded to 16
  std::vector<std::vector<float>> w;   // layer l (1..L) at l-1: W (d_l, pd_{l-1})
  std::vector<std::vector<float>> wt;  // W^T (d_{l-1}, pd_l)
  std::vector<std::vector<float>> b;   // bias (pd_l)
  int64_t layers() const { return static_cast<int64_t>(w.size()); }
};

Net pack(const std::vector<torch::Tensor>& weights, const std::vector<torch::Tensor>& biases) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "mlp: one bias per weight");
  Net net;
  net.dim.push_back(weights[0].size(1));
  for (const auto& w : weights) {
    TORCH_CHECK(w.dim() == 2 && w.size(1) == net.dim.back() && w.scalar_type() == torch::kFloat,
                "mlp: weights must be float32 (out, in) with matching widths");
    net.dim.push_back(w.size(0));
  }
  for (auto d : net.dim) net.pdim.push_back(pad16(d));
  for (size_t l = 0; l < weights.size(); ++l) {
    const int64_t o = net.dim[l + 1], i = net.dim[l], po = net.pdim[l + 1], pi = net.pdim[l];
    auto w = weights[l].contiguous();
    auto bb = biases[l].contiguous();
    TORCH_CHECK(bb.numel() == o && bb.scalar_type() == torch::kFloat, "mlp: bias ", l, " must be float32 (", o, ")");
    const float* wp = w.data_ptr<float>();
    std::vector<float> W(o * pi, 0.f), WT(i * po, 0.f), B(po, 0.f);
    for (int64_t r = 0; r < o; ++r) {
      for (int64_t c = 0; c < i; ++c) {
        W[r * pi + c] = wp[r * i + c];
        WT[c * po + r] = wp[r * i + c];
      }
    }
    std::memcpy(B.data(), bb.data_ptr<float>(), o * sizeof(float));
    net.w.push_back(std::move(W));
    net.wt.push_back(std::move(WT));
    net.b.push_back(std::move(B));
  }
  return net;
}

// The MLP's input: column blocks taken from `parts` (each (N, k_i), rows `ld_i` floats apart), then, when
// `dirs` is given, the real spherical harmonics of degree `sh_degree` of the directions (N, 3) (as
// codesign.fields.encoding.real_sh: unit-normalised, constants from the caller).
struct Input {
  std::vector<const float*> ptr;
  std::vector<int64_t> width, ld;
  const float* dirs = nullptr;
  int64_t sh_degree = 0;
  float c[14] = {0};  // C0, C1, C2[5], C3[7]
  int64_t cols() const {
    int64_t k = sh_degree * sh_degree;
    for (auto w : width) k += w;
    return k;
  }
};

Input input_of(const std::vector<torch::Tensor>& parts, const torch::Tensor& dirs, const torch::Tensor& sh_consts,
               int64_t sh_degree, int64_t N) {
  Input in;
  for (const auto& t : parts) {
    TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kFloat && t.dim() == 2 && t.size(0) == N &&
                    (t.size(1) <= 1 || t.stride(1) == 1),
                "mlp: inputs must be CPU float32 (N, k) with unit column stride");
    in.ptr.push_back(t.data_ptr<float>());
    in.width.push_back(t.size(1));
    in.ld.push_back(t.stride(0));
  }
  if (sh_degree > 0) {
    TORCH_CHECK(sh_degree <= 4, "mlp: spherical harmonics up to degree 4");
    TORCH_CHECK(dirs.is_contiguous() && dirs.scalar_type() == torch::kFloat && dirs.dim() == 2 && dirs.size(0) == N &&
                    dirs.size(1) == 3, "mlp: dirs must be contiguous float32 (N, 3)");
    TORCH_CHECK(sh_consts.numel() == 14 && sh_consts.scalar_type() == torch::kFloat, "mlp: 14 SH constants");
    in.dirs = dirs.data_ptr<float>();
    in.sh_degree = sh_degree;
    std::memcpy(in.c, sh_consts.contiguous().data_ptr<float>(), sizeof in.c);
  }
  return in;
}

inline void real_sh(const float* d, int64_t degree, const float* c, float* out) {
  const float nrm = std::max(std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), FLT_EPSILON);
  const float x = d[0] / nrm, y = d[1] / nrm, z = d[2] / nrm;
  out[0] = c[0];
  if (degree > 1) {
    out[1] = -c[1] * y;
    out[2] = c[1] * z;
    out[3] = -c[1] * x;
  }
  if (degree > 2) {
    const float xx = x * x, yy = y * y, zz = z * z;
    out[4] = c[2] * (x * y);
    out[5] = c[3] * (y * z);
    out[6] = c[4] * (2 * zz - xx - yy);
    out[7] = c[5] * (x * z);
    out[8] = c[6] * (xx - yy);
    if (degree > 3) {
      out[9] = c[7] * y * (3 * xx - yy);
      out[10] = c[8] * (x * y) * z;
      out[11] = c[9] * y * (4 * zz - xx - yy);
      out[12] = c[10] * z * (2 * zz - 3 * xx - 3 * yy);
      out[13] = c[11] * x * (4 * zz - xx - yy);
      out[14] = c[12] * z * (xx - yy);
      out[15] = c[13] * x * (xx - 3 * yy);
    }
  }
}

// Rows [r0, r0 + n) of the input into buf (pad4(n), pd), zero-padded.
void gather_in(const Input& in, int64_t r0, int64_t n, float* buf, int64_t pd) {
  std::memset(buf, 0, sizeof(float) * pad4(n) * pd);
  for (int64_t r = 0; r < n; ++r) {
    float* row = buf + r * pd;
    for (size_t p = 0; p < in.ptr.size(); ++p) {
      std::memcpy(row, in.ptr[p] + (r0 + r) * in.ld[p], sizeof(float) * in.width[p]);
      row += in.width[p];
    }
    if (in.sh_degree > 0) real_sh(in.dirs + 3 * (r0 + r), in.sh_degree, in.c, row);
  }
}

// Per-thread buffers: one (kChunk, pd_l) activation per layer.
std::vector<std::vector<float>> buffers(const Net& net) {
  std::vector<std::vector<float>> b(net.layers() + 1);
  for (size_t l = 0; l < b.size(); ++l) b[l].resize(kChunk * net.pdim[l]);
  return b;
}

// The forward pass over rows [r0, r0 + n) up to layer `last`: act[0] = the input rows (padded), act[l] = layer
// l's output (before the output's sigmoid).
void forward_chunk(const Net& net, const Input& in, int64_t r0, int64_t n, std::vector<std::vector<float>>& act,
                   int64_t last) {
  const int64_t L = net.layers(), rows = pad4(n);
  gather_in(in, r0, n, act[0].data(), net.pdim[0]);
  for (int64_t l = 1; l <= last; ++l) {
    gemm(act[l - 1].data(), net.pdim[l - 1], 1, rows, net.dim[l - 1], net.wt[l - 1].data(), net.pdim[l], net.pdim[l],
         act[l].data(), net.pdim[l], l < L ? kBiasRelu : kBias, net.b[l - 1].data());
  }
}

inline float sigmoid(float v) { return 1.f / (1.f + std::exp(-v)); }

// sum[k] += part[k] (float into double), k < n: one contiguous, vectorisable loop.
inline void accumulate(double* __restrict sum, const float* __restrict part, int64_t n) {
  for (int64_t k = 0; k < n; ++k) sum[k] += part[k];
}

}  // namespace

// MLP(cat(*parts, SH(dirs))) (N, d_L), through a sigmoid when asked, returned as column blocks of out_widths
// (empty: one block). parts: float32 (N, k_i) with unit column stride (views such as h[:, 1:] need no copy);
// dirs: (N, 3) or an empty tensor with sh_degree 0.
std::vector<torch::Tensor> mlp_forward(std::vector<torch::Tensor> parts, torch::Tensor dirs, torch::Tensor sh_consts,
                                       int64_t sh_degree, std::vector<torch::Tensor> weights,
                                       std::vector<torch::Tensor> biases, bool out_sigmoid,
                                       std::vector<int64_t> out_widths) {
  const Net net = pack(weights, biases);
  TORCH_CHECK(!parts.empty(), "mlp: no input");
  const int64_t N = parts[0].size(0), L = net.layers(), dout = net.dim[L], pout = net.pdim[L];
  const Input in = input_of(parts, dirs, sh_consts, sh_degree, N);
  TORCH_CHECK(in.cols() == net.dim[0], "mlp: the input has ", in.cols(), " columns, the first layer takes ",
              net.dim[0]);
  if (out_widths.empty()) out_widths.push_back(dout);
  int64_t total = 0;
  for (auto w : out_widths) total += w;
  TORCH_CHECK(total == dout, "mlp: the output blocks' widths must add up to ", dout);
  std::vector<torch::Tensor> ys;
  std::vector<float*> yp;
  for (auto w : out_widths) {
    ys.push_back(torch::empty({N, w}, parts[0].options()));
    yp.push_back(ys.back().data_ptr<float>());
  }
  at::parallel_for(0, (N + kChunk - 1) / kChunk, 1, [&](int64_t c0, int64_t c1) {
    auto act = buffers(net);
    for (int64_t c = c0; c < c1; ++c) {
      const int64_t r0 = c * kChunk, n = std::min(kChunk, N - r0);
      forward_chunk(net, in, r0, n, act, L);
      for (int64_t r = 0; r < n; ++r) {
        const float* o = act[L].data() + r * pout;
        for (size_t b = 0; b < out_widths.size(); ++b) {
          float* yr = yp[b] + (r0 + r) * out_widths[b];
          for (int64_t k = 0; k < out_widths[b]; ++k) yr[k] = out_sigmoid ? sigmoid(o[k]) : o[k];
          o += out_widths[b];
        }
      }
    }
  });
  return ys;
}

// Gradients of mlp_forward given dL/dy as its output blocks: (d parts[i] (N, k_i), or an empty tensor where not
// need_parts[i], then dW_1, db_1, ..., dW_L, db_L). Each chunk's forward pass is run again here, in cache,
// rather than kept from mlp_forward: keeping the hidden layers' outputs means writing and reading (N, 64)
// floats per layer through memory, which cost more.
std::vector<torch::Tensor> mlp_backward(std::vector<torch::Tensor> grad_y, std::vector<torch::Tensor> parts,
                                        torch::Tensor dirs, torch::Tensor sh_consts, int64_t sh_degree,
                                        std::vector<torch::Tensor> weights,
                                        std::vector<torch::Tensor> biases, bool out_sigmoid,
                                        std::vector<bool> need_parts) {
  const Net net = pack(weights, biases);
  TORCH_CHECK(!parts.empty() && need_parts.size() == parts.size(), "mlp: one need flag per input");
  const int64_t L = net.layers(), N = parts[0].size(0);
  const Input in = input_of(parts, dirs, sh_consts, sh_degree, N);
  TORCH_CHECK(in.cols() == net.dim[0], "mlp: the input has ", in.cols(), " columns, the first layer takes ",
              net.dim[0]);
  const Input gin = input_of(grad_y, torch::Tensor(), torch::Tensor(), 0, N);  // the output blocks' gradients
  TORCH_CHECK(gin.cols() == net.dim[L], "mlp: the output gradients have ", gin.cols(), " columns, not ", net.dim[L]);
  bool need_x = false;
  std::vector<torch::Tensor> gparts;
  for (size_t p = 0; p < parts.size(); ++p) {
    need_x = need_x || need_parts[p];
    gparts.push_back(torch::empty({need_parts[p] ? N : 0, in.width[p]}, parts[0].options()));
  }
  std::vector<std::vector<double>> gw(L), gb(L);  // summed over the tasks
  for (int64_t l = 0; l < L; ++l) {
    gw[l].assign(net.dim[l + 1] * net.dim[l], 0.0);
    gb[l].assign(net.dim[l + 1], 0.0);
  }
  // Each task's sums, keyed by its first chunk and added in that order afterwards: the same gradients run after
  // run whichever thread finishes first.
  std::vector<std::pair<int64_t, std::vector<std::vector<double>>>> task_w, task_b;
  std::mutex sum_lock;
  at::parallel_for(0, (N + kChunk - 1) / kChunk, 1, [&](int64_t c0, int64_t c1) {
    auto act = buffers(net);
    auto g = buffers(net);
    std::vector<std::vector<float>> cw(L), cb(L);  // one chunk's weight and bias gradients
    std::vector<std::vector<double>> tw(L), tb(L);  // this thread's sums of them
    for (int64_t l = 0; l < L; ++l) {  // laid out as the chunk's: (pad4(d_l), pd_{l-1}) and (pd_l)
      cw[l].resize(pad4(net.dim[l + 1]) * net.pdim[l]);
      cb[l].resize(net.pdim[l + 1]);
      tw[l].assign(cw[l].size(), 0.0);
      tb[l].assign(cb[l].size(), 0.0);
    }
    for (int64_t c = c0; c < c1; ++c) {
      const int64_t r0 = c * kChunk, n = std::min(kChunk, N - r0), rows = pad4(n);
      // the layers' inputs (and, behind a sigmoid, the output its gradient needs)
      forward_chunk(net, in, r0, n, act, out_sigmoid ? L : L - 1);
      gather_in(gin, r0, n, g[L].data(), net.pdim[L]);
      if (out_sigmoid) {
        for (int64_t r = 0; r < n; ++r) {
          for (int64_t k = 0; k < net.dim[L]; ++k) {
            const float s = sigmoid(act[L][r * net.pdim[L] + k]);
            g[L][r * net.pdim[L] + k] *= s * (1.f - s);
          }
        }
      }
      for (int64_t l = L; l >= 1; --l) {
        const int64_t pin = net.pdim[l - 1], pout = net.pdim[l];
        const float* a = act[l - 1].data();  // the layer's input
        float* gl = g[l].data();
        // dW_l += g_l^T a_{l-1}; db_l += sum_rows g_l: per chunk in float32, summed over chunks in double (a
        // float32 running sum over 70k rows had drifted 20 times further from float64 than eager's GEMM)
        float* cwl = cw[l - 1].data();
        float* cbl = cb[l - 1].data();
        gemm(gl, 1, pout, pad4(net.dim[l]), rows, a, pin, pin, cwl, pin);
        for (int64_t j = 0; j < pout; j += kW) {  // in registers: a sum through memory waits on each store
          vec s0{}, s1{}, s2{}, s3{};
          for (int64_t r = 0; r < rows; r += 4) {  // rows % 4 == 0
            s0 += load(gl + r * pout + j);
            s1 += load(gl + (r + 1) * pout + j);
            s2 += load(gl + (r + 2) * pout + j);
            s3 += load(gl + (r + 3) * pout + j);
          }
          store(cbl + j, (s0 + s1) + (s2 + s3));
        }
        accumulate(tw[l - 1].data(), cwl, static_cast<int64_t>(cw[l - 1].size()));
        accumulate(tb[l - 1].data(), cbl, pout);
        if (l == 1 && !need_x) break;
        // g_{l-1} = g_l W_l, times the ReLU's mask below the first layer
        float* gp = g[l - 1].data();
        gemm(gl, pout, 1, rows, net.dim[l], net.w[l - 1].data(), pin, pin, gp, pin, l > 1 ? kMask : kPlain, a);
        if (l == 1) {
          int64_t col = 0;
          for (size_t p = 0; p < parts.size(); ++p) {
            if (need_parts[p]) {
              float* dst = gparts[p].data_ptr<float>();
              for (int64_t r = 0; r < n; ++r) {
                std::memcpy(dst + (r0 + r) * in.width[p], gp + r * pin + col, sizeof(float) * in.width[p]);
              }
            }
            col += in.width[p];
          }
        }
      }
    }
    std::lock_guard<std::mutex> hold(sum_lock);
    task_w.emplace_back(c0, std::move(tw));
    task_b.emplace_back(c0, std::move(tb));
  });
  std::sort(task_w.begin(), task_w.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  std::sort(task_b.begin(), task_b.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  for (size_t t = 0; t < task_w.size(); ++t) {
    const auto& tw = task_w[t].second;
    const auto& tb = task_b[t].second;
    for (int64_t l = 0; l < L; ++l) {
      const int64_t din = net.dim[l], pin = net.pdim[l];
      for (int64_t o = 0; o < net.dim[l + 1]; ++o) {
        for (int64_t k = 0; k < din; ++k) gw[l][o * din + k] += tw[l][o * pin + k];
        gb[l][o] += tb[l][o];
      }
    }
  }
  std::vector<torch::Tensor> out = gparts;
  for (int64_t l = 0; l < L; ++l) {
    auto w = torch::empty({net.dim[l + 1], net.dim[l]}, parts[0].options());
    auto b = torch::empty({net.dim[l + 1]}, parts[0].options());
    std::copy(gw[l].begin(), gw[l].end(), w.data_ptr<float>());
    std::copy(gb[l].begin(), gb[l].end(), b.data_ptr<float>());
    out.push_back(w);
    out.push_back(b);
  }
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("mlp_forward", &mlp_forward, "fused tiny-MLP forward (CPU, float32): MLP(cat(*parts, SH(dirs)))");
  m.def("mlp_backward", &mlp_backward, "fused tiny-MLP backward (CPU, float32)");
}
