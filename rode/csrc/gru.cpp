// A GRU over a whole sequence from a zero state, forward and backward, for the learner's CPU
// unrolls (rode/fused_gru.py). nn.GRU on the CPU runs about ten ATen operators per step and,
// with autograd, records each of them; here a step is one matmul and one loop over the gates,
// and the backward pass takes the weight gradient in one matmul over all steps. The equations
// are nn.GRU's (gates ordered r, z, n; r applied to W_hn h + b_hn):
//   r = sigmoid(x_r + W_hr h + b_hr),  z = sigmoid(x_z + W_hz h + b_hz)
//   n = tanh(x_n + r * (W_hn h + b_hn)),  h' = n + z * (h - n)
// where x = W_ih input + b_ih comes in precomputed for every step.
#include <torch/extension.h>

#include <algorithm>
#include <bit>
#include <cstdint>
#include <vector>

// The Fortran BLAS sgemm that torch's x86 builds carry (MKL's). A step's matmul is small (3m:
// 12-84 rows x 64 x 192), so at::addmm_out's dispatch, its bias copy and the step's tensor
// views cost about as much as the product; called directly they go. Weak, so that a torch
// built without it (another BLAS, another platform) loads this file and takes the addmm path.
extern "C" void sgemm_(const char* transa, const char* transb, const int* m, const int* n,
                       const int* k, const float* alpha, const float* a, const int* lda,
                       const float* b, const int* ldb, const float* beta, float* c,
                       const int* ldc) __attribute__((weak));

namespace {

// Off only to test the addmm path on a torch that has sgemm_.
bool direct_blas = true;

// c [R, N] (row-major) = (bias rows, or what c holds when bias is null) + a [R, K] @ op(w),
// op(w) = w^T for a w of [N, K] (transpose) or w itself for a w of [K, N].
void matmul_acc(int64_t R, int64_t N, int64_t K, const float* a, const float* w, bool transpose,
                const float* bias, float* c) {
  if (bias != nullptr) {
    for (int64_t i = 0; i < R; ++i) std::copy(bias, bias + N, c + i * N);
  }
  const int m = static_cast<int>(N), n = static_cast<int>(R), k = static_cast<int>(K);
  const float one = 1.0f;
  // Column-major, as BLAS reads it: c^T [N, R] += op(w)^T [N, K] @ a^T [K, R].
  if (direct_blas && sgemm_ != nullptr) {
    const int ldw = transpose ? k : m;
    sgemm_(transpose ? "T" : "N", "N", &m, &n, &k, &one, w, &ldw, a, &k, &one, c, &m);
    return;
  }
  auto opts = torch::TensorOptions().dtype(torch::kFloat);
  auto cv = torch::from_blob(c, {R, N}, opts);
  auto av = torch::from_blob(const_cast<float*>(a), {R, K}, opts);
  auto wv = torch::from_blob(const_cast<float*>(w), transpose ? std::vector<int64_t>{N, K}
                                                              : std::vector<int64_t>{K, N},
                             opts);
  cv.addmm_(av, transpose ? wv.t() : wv);
}

// exp(x) by range reduction to [-ln2/2, ln2/2] and a degree-6 polynomial, written so that the
// compiler vectorises the gate loops (built with -fno-trapping-math -fno-math-errno; libm's
// expf would need -ffast-math, which sets flush-to-zero for the whole process). Relative
// error about 2e-7 over the float range.
inline float exp_approx(float x) {
  x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
  const float k = __builtin_floorf(x * 1.44269504088896341f + 0.5f);
  const float r = (x - k * 0.693145751953125f) - k * 1.428606765330187045e-06f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  return p * std::bit_cast<float>((static_cast<int32_t>(k) + 127) << 23);
}

inline float sigmoid(float a) { return 1.0f / (1.0f + exp_approx(-a)); }

inline float tanh_approx(float a) { return 1.0f - 2.0f / (1.0f + exp_approx(2.0f * a)); }

// One row's gates: x (its 3H input projections), g (W_hh h + b_hh), h -> o; with Keep, the
// row's r, z, n and W_hn h + b_hn to c for the backward pass.
template <bool Keep>
void gates(int64_t H, const float* __restrict__ x, const float* __restrict__ g,
           const float* __restrict__ h, float* __restrict__ o, float* __restrict__ c) {
  for (int64_t j = 0; j < H; ++j) {
    const float r = sigmoid(x[j] + g[j]);
    const float z = sigmoid(x[H + j] + g[H + j]);
    const float hn = g[2 * H + j];
    const float n = tanh_approx(x[2 * H + j] + r * hn);
    o[j] = n + z * (h[j] - n);
    if constexpr (Keep) {
      c[j] = r;
      c[H + j] = z;
      c[2 * H + j] = n;
      c[3 * H + j] = hn;
    }
  }
}

// One row back through its gates: from dL/dh' (the step's output gradient plus what later
// steps sent back) to the gradients of x (dx), of W_hh h + b_hh (dg) and of h past the
// gates (dd); hp is h_{t-1}.
void gates_backward(int64_t H, const float* __restrict__ go, const float* __restrict__ carry,
                    const float* __restrict__ c, const float* __restrict__ hp,
                    float* __restrict__ dx, float* __restrict__ dg, float* __restrict__ dd) {
  for (int64_t j = 0; j < H; ++j) {
    const float dh = go[j] + carry[j];
    const float r = c[j], z = c[H + j], n = c[2 * H + j], hn = c[3 * H + j];
    const float h = hp[j];
    const float da_n = dh * (1.0f - z) * (1.0f - n * n);
    const float da_r = da_n * hn * r * (1.0f - r);
    const float da_z = dh * (h - n) * z * (1.0f - z);
    dx[j] = da_r;
    dx[H + j] = da_z;
    dx[2 * H + j] = da_n;
    dg[j] = da_r;
    dg[H + j] = da_z;
    dg[2 * H + j] = da_n * r;
    dd[j] = dh * z;
  }
}

}  // namespace

// xp [T, R, 3H] (W_ih input + b_ih), w_hh [3H, H], b_hh [3H]. Returns the outputs [T, R, H]
// and, if ``keep`` (for the backward pass), the gates r, z, n and W_hn h + b_hn as [T, R, 4H].
std::vector<torch::Tensor> gru_forward(const torch::Tensor& xp, const torch::Tensor& w_hh,
                                       const torch::Tensor& b_hh, bool keep) {
  TORCH_CHECK(xp.dim() == 3 && xp.is_contiguous() && xp.scalar_type() == torch::kFloat,
              "xp: a contiguous float [T, R, 3H]");
  const int64_t T = xp.size(0), R = xp.size(1), H = w_hh.size(1);
  TORCH_CHECK(xp.size(2) == 3 * H && w_hh.size(0) == 3 * H, "xp and w_hh disagree on H");
  auto out = torch::empty({T, R, H}, xp.options());
  auto cache = torch::empty({keep ? T : 0, R, 4 * H}, xp.options());
  auto gh = torch::empty({R, 3 * H}, xp.options());
  const auto h0 = torch::zeros({R, H}, xp.options());
  const auto w = w_hh.contiguous(), b = b_hh.contiguous();
  for (int64_t t = 0; t < T; ++t) {
    const float* hp = t > 0 ? out.data_ptr<float>() + (t - 1) * R * H : h0.data_ptr<float>();
    float* g = gh.data_ptr<float>();
    matmul_acc(R, 3 * H, H, hp, w.data_ptr<float>(), true, b.data_ptr<float>(), g);
    const float* x = xp.data_ptr<float>() + t * R * 3 * H;
    float* o = out.data_ptr<float>() + t * R * H;
    float* c = keep ? cache.data_ptr<float>() + t * R * 4 * H : nullptr;
    for (int64_t i = 0; i < R; ++i) {
      if (keep) {
        gates<true>(H, x + i * 3 * H, g + i * 3 * H, hp + i * H, o + i * H, c + i * 4 * H);
      } else {
        gates<false>(H, x + i * 3 * H, g + i * 3 * H, hp + i * H, o + i * H, nullptr);
      }
    }
  }
  return {out, cache};
}

// Back through the sequence: the gradients of xp [T, R, 3H], w_hh and b_hh from those of the
// outputs [T, R, H] (``out`` and ``cache`` from gru_forward).
std::vector<torch::Tensor> gru_backward(const torch::Tensor& grad_out, const torch::Tensor& out,
                                        const torch::Tensor& cache, const torch::Tensor& w_hh) {
  const int64_t T = out.size(0), R = out.size(1), H = out.size(2);
  const auto go = grad_out.contiguous();
  auto grad_xp = torch::empty({T, R, 3 * H}, out.options());
  auto grad_gh = torch::empty({T, R, 3 * H}, out.options());  // d/d(W_hh h + b_hh), per step
  // dL/dh_t from the steps after t, and dh' z (the path past the gates) that becomes the next
  // carry once the step's matmul is added to it: two buffers that swap every step.
  auto carry = torch::zeros({R, H}, out.options());
  auto direct = torch::empty({R, H}, out.options());
  const auto w = w_hh.contiguous();
  // h_{t-1} of the first step is the zero state: a row of zeros, not a branch in the loop,
  // which would keep the compiler from vectorising it.
  const auto h0 = torch::zeros({R, H}, out.options());
  for (int64_t t = T - 1; t >= 0; --t) {
    const float* gt = go.data_ptr<float>() + t * R * H;
    const float* ct = cache.data_ptr<float>() + t * R * 4 * H;
    const float* hprev = t > 0 ? out.data_ptr<float>() + (t - 1) * R * H : h0.data_ptr<float>();
    const float* cr = carry.data_ptr<float>();
    float* dx = grad_xp.data_ptr<float>() + t * R * 3 * H;
    float* dg = grad_gh.data_ptr<float>() + t * R * 3 * H;
    float* dd = direct.data_ptr<float>();
    for (int64_t i = 0; i < R; ++i) {
      gates_backward(H, gt + i * H, cr + i * H, ct + i * 4 * H, hprev + i * H, dx + i * 3 * H,
                     dg + i * 3 * H, dd + i * H);
    }
    matmul_acc(R, H, 3 * H, dg, w.data_ptr<float>(), false, nullptr, dd);
    std::swap(carry, direct);
  }
  // dW_hh = sum_t dgh_t^T h_{t-1}: the first step's h_{t-1} is the zero state.
  auto grad_w_hh = T > 1 ? grad_gh.slice(0, 1).reshape({-1, 3 * H}).t().mm(
                               out.slice(0, 0, T - 1).reshape({-1, H}))
                         : torch::zeros_like(w_hh);
  auto grad_b_hh = grad_gh.reshape({-1, 3 * H}).sum(0);
  return {grad_xp, grad_w_hh, grad_b_hh};
}

// Without the GIL, as torch's own ops run: the learner's second thread unrolls the target
// networks while the first unrolls the online ones.
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  using release = pybind11::call_guard<pybind11::gil_scoped_release>;
  m.def("forward", &gru_forward, "GRU over a sequence from a zero state", release());
  m.def("backward", &gru_backward, "its backward pass", release());
  m.def(
      "use_direct_blas",
      [](bool on) {
        direct_blas = on;
        return direct_blas && sgemm_ != nullptr;
      },
      "step matmuls through sgemm_ where torch has it (the default); returns whether they are");
}
