// Fused CPU kernel for one "separable layer" of the detector (pipeline.models.detector.SeparableConv):
//   3x3 depthwise (stride 1, pad 1, no bias) -> 1x1 pointwise (no bias) -> GroupNorm (affine)
//   -> optional residual add -> optional ReLU,
// forward and backward, float32, NHWC (channels_last) activations.
//
// Why: per sample the feature maps are tiny (16x16x32 floats = 32 KB), so the PyTorch layer is
// dominated by memory passes and per-op overhead (four to six separate kernels, oneDNN's fixed
// cost per call). Here each sample runs every stage on cache-resident data, samples in parallel.
//
// Determinism: forward outputs and grad_x are computed per sample with a fixed arithmetic order.
// Weight gradients are summed per fixed chunk of kChunk samples (independent of the thread count)
// into that chunk's own buffer, and the chunk partials are added in chunk order on one thread, so
// they are bit-identical between runs and for any number of threads.
//
// Saved for backward: the pre-norm values z (one activation-sized tensor) and per-sample group
// mean / rstd. The depthwise output is recomputed in backward (9 FMAs per element, cheaper than
// writing and re-reading it), and so is the ReLU mask (bit-exactly: same code as the forward).
//
// Layout of the work per sample (all buffers thread-local, a few tens of KB):
//   forward:  depthwise -> pointwise GEMM (z) -> group stats (two passes) -> scale/shift/residual/ReLU
//   backward: mask + per-channel sums -> dz -> recompute depthwise -> dW_pointwise += d^T dz
//             -> dd = dz W -> dW_depthwise -> dx = depthwise(dd, flipped taps) (+ residual grad)

// ATen and torch's pybind11 casters, not <torch/extension.h>: the whole C++ API there doubles the
// build time of each source (the fused kernels are compiled on a user's machine, on first use).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/utils/pybind.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#ifdef __AVX2__
#include <immintrin.h>
#endif

namespace {

constexpr int64_t kChunk = 4;  // samples per weight-gradient partial; fixed (not per thread) for determinism

// ---------------------------------------------------------------------------------------------
// Depthwise 3x3, pad 1, stride 1, one sample, NHWC: out[h][w][c] = sum_k in[h+kh-1][w+kw-1][c] * wT[k][c]
// (k = kh * 3 + kw). Taps outside the map are skipped; the order of the taps is fixed.
template <int CT>
void depthwise(const float* __restrict in, const float* __restrict wT, float* __restrict out,
               int H, int W, int Crt) {
  const int C = CT > 0 ? CT : Crt;
#ifdef __AVX2__
  if (C % 8 == 0) {
    for (int h = 0; h < H; ++h) {
      const float* rows[3];
      for (int kh = 0; kh < 3; ++kh) {
        const int hh = h + kh - 1;
        rows[kh] = (hh >= 0 && hh < H) ? in + (int64_t)hh * W * C : nullptr;
      }
      for (int c0 = 0; c0 < C; c0 += 8) {
        __m256 wk[9];
        for (int k = 0; k < 9; ++k) wk[k] = _mm256_loadu_ps(wT + k * C + c0);
        float* o = out + (int64_t)h * W * C + c0;
        // One output pixel with edge checks (taps in the same order as the block below).
        auto one = [&](int w) {
          __m256 acc = _mm256_setzero_ps();
          for (int kh = 0; kh < 3; ++kh) {
            if (!rows[kh]) continue;
            const float* r = rows[kh] + c0;
            if (w > 0) acc = _mm256_fmadd_ps(_mm256_loadu_ps(r + (w - 1) * C), wk[kh * 3 + 0], acc);
            acc = _mm256_fmadd_ps(_mm256_loadu_ps(r + w * C), wk[kh * 3 + 1], acc);
            if (w < W - 1) acc = _mm256_fmadd_ps(_mm256_loadu_ps(r + (w + 1) * C), wk[kh * 3 + 2], acc);
          }
          _mm256_storeu_ps(o + w * C, acc);
        };
        int w = 0;
        if (W >= 6) {
          one(0);
          // Interior: 4 independent outputs per step (FMA latency), 6 loads per row for 12 FMAs.
          for (w = 1; w + 4 <= W - 1; w += 4) {
            __m256 acc[4];
            for (int j = 0; j < 4; ++j) acc[j] = _mm256_setzero_ps();
            for (int kh = 0; kh < 3; ++kh) {
              if (!rows[kh]) continue;
              const float* r = rows[kh] + c0 + (w - 1) * C;
              __m256 v[6];
              for (int i = 0; i < 6; ++i) v[i] = _mm256_loadu_ps(r + i * C);
              for (int j = 0; j < 4; ++j) {
                acc[j] = _mm256_fmadd_ps(v[j], wk[kh * 3 + 0], acc[j]);
                acc[j] = _mm256_fmadd_ps(v[j + 1], wk[kh * 3 + 1], acc[j]);
                acc[j] = _mm256_fmadd_ps(v[j + 2], wk[kh * 3 + 2], acc[j]);
              }
            }
            for (int j = 0; j < 4; ++j) _mm256_storeu_ps(o + (w + j) * C, acc[j]);
          }
        }
        for (; w < W; ++w) one(w);
      }
    }
    return;
  }
#endif
  // Other channel counts (the 3-channel first layer): a row of the map is one flat vector of
  // L = W * C floats, tap kw is a shift by (kw - 1) * C and the weights repeat with period C, so
  // the loops below vectorise over the flat row whatever C is.
  const int L = W * C;
  std::vector<float> wrow(9 * (size_t)L);
  for (int k = 0; k < 9; ++k)
    for (int j = 0; j < L; ++j) wrow[(size_t)k * L + j] = wT[k * C + j % C];
  const int lo = std::min(C, L), hi = std::max(lo, L - C);
  for (int h = 0; h < H; ++h) {
    float* __restrict o = out + (int64_t)h * L;
    for (int j = 0; j < L; ++j) o[j] = 0.f;
    for (int kh = 0; kh < 3; ++kh) {
      const int hh = h + kh - 1;
      if (hh < 0 || hh >= H) continue;
      const float* __restrict r = in + (int64_t)hh * L;
      const float* __restrict w0 = wrow.data() + (size_t)(kh * 3 + 0) * L;
      const float* __restrict w1 = w0 + L;
      const float* __restrict w2 = w1 + L;
      for (int j = 0; j < lo; ++j) {
        float acc = std::fma(r[j], w1[j], o[j]);
        if (j + C < L) acc = std::fma(r[j + C], w2[j], acc);
        o[j] = acc;
      }
      for (int j = lo; j < hi; ++j)
        o[j] = std::fma(r[j + C], w2[j], std::fma(r[j], w1[j], std::fma(r[j - C], w0[j], o[j])));
      for (int j = hi; j < L; ++j) {
        float acc = o[j];
        if (j >= C) acc = std::fma(r[j - C], w0[j], acc);
        o[j] = std::fma(r[j], w1[j], acc);
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Row GEMM: out[P][N] = in[P][K] * Wm[K][N] (overwrites out). AVX2 tiles hold 12 accumulators
// (enough independent FMA chains to cover the FMA latency): 6 rows x 16 columns, or 12 x 8.
#ifdef __AVX2__
template <int NV, int PB>
inline void gemm_tile(const float* __restrict in, int K, const float* __restrict Wm, int ldw, float* __restrict out,
                      int ldo) {
  __m256 acc[PB][NV];
  for (int i = 0; i < PB; ++i)
    for (int v = 0; v < NV; ++v) acc[i][v] = _mm256_setzero_ps();
  for (int k = 0; k < K; ++k) {
    __m256 wv[NV];
    for (int v = 0; v < NV; ++v) wv[v] = _mm256_loadu_ps(Wm + k * ldw + 8 * v);
    for (int i = 0; i < PB; ++i) {
      const __m256 a = _mm256_broadcast_ss(in + i * K + k);
      for (int v = 0; v < NV; ++v) acc[i][v] = _mm256_fmadd_ps(a, wv[v], acc[i][v]);
    }
  }
  for (int i = 0; i < PB; ++i)
    for (int v = 0; v < NV; ++v) _mm256_storeu_ps(out + i * ldo + 8 * v, acc[i][v]);
}

// N = NCOL * NV * 8: NCOL column strips of NV vectors each.
template <int NV, int PB, int NCOL>
inline void gemm_rows_avx(const float* in, int P, int K, const float* Wm, float* out) {
  constexpr int N = NCOL * NV * 8;
  int p = 0;
  for (; p + PB <= P; p += PB)
    for (int j = 0; j < NCOL; ++j)
      gemm_tile<NV, PB>(in + (int64_t)p * K, K, Wm + j * NV * 8, N, out + (int64_t)p * N + j * NV * 8, N);
  for (; p < P; ++p)
    for (int j = 0; j < NCOL; ++j)
      gemm_tile<NV, 1>(in + (int64_t)p * K, K, Wm + j * NV * 8, N, out + (int64_t)p * N + j * NV * 8, N);
}
#endif

template <int NT>
void gemm_rows(const float* __restrict in, int P, int K, const float* __restrict Wm, float* __restrict out, int Nrt) {
  const int N = NT > 0 ? NT : Nrt;
#ifdef __AVX2__
  if (NT == 32) return gemm_rows_avx<2, 6, 2>(in, P, K, Wm, out);
  if (NT == 16) return gemm_rows_avx<2, 6, 1>(in, P, K, Wm, out);
  if (NT == 8) return gemm_rows_avx<1, 12, 1>(in, P, K, Wm, out);
#endif
  for (int p = 0; p < P; ++p) {
    float* o = out + (int64_t)p * N;
    for (int n = 0; n < N; ++n) o[n] = 0.f;
    for (int k = 0; k < K; ++k) {
      const float a = in[(int64_t)p * K + k];
      const float* wr = Wm + (int64_t)k * N;
      for (int n = 0; n < N; ++n) o[n] = std::fma(a, wr[n], o[n]);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Weight-gradient GEMM: out[K][N] += sum_p A[p][K] * B[p][N]. The pixels are summed in blocks
// of kPB (whose rows of A and B stay in L1); each block's sum is added to out in block order.
#ifdef __AVX2__
template <int NV, int KB>
inline void gemm_at_tile(const float* __restrict A, int K, int k0, const float* __restrict B, int ldb, int P,
                         float* __restrict out, int ldo) {
  __m256 acc[KB][NV];
  for (int j = 0; j < KB; ++j)
    for (int v = 0; v < NV; ++v) acc[j][v] = _mm256_setzero_ps();
  for (int p = 0; p < P; ++p) {
    __m256 bv[NV];
    for (int v = 0; v < NV; ++v) bv[v] = _mm256_loadu_ps(B + (int64_t)p * ldb + 8 * v);
    for (int j = 0; j < KB; ++j) {
      const __m256 a = _mm256_broadcast_ss(A + (int64_t)p * K + k0 + j);
      for (int v = 0; v < NV; ++v) acc[j][v] = _mm256_fmadd_ps(a, bv[v], acc[j][v]);
    }
  }
  for (int j = 0; j < KB; ++j)
    for (int v = 0; v < NV; ++v) {
      float* o = out + (int64_t)(k0 + j) * ldo + 8 * v;
      _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[j][v]));
    }
}

template <int NV, int KB, int NCOL>
inline void gemm_at_avx(const float* A, int K, const float* B, int P, float* out) {
  constexpr int kPB = 64;
  constexpr int N = NCOL * NV * 8;
  for (int p0 = 0; p0 < P; p0 += kPB) {
    const int np = std::min(kPB, P - p0);
    const float* Ab = A + (int64_t)p0 * K;
    const float* Bb = B + (int64_t)p0 * N;
    for (int jc = 0; jc < NCOL; ++jc) {
      const float* Bc = Bb + jc * NV * 8;
      float* oc = out + jc * NV * 8;
      int k0 = 0;
      for (; k0 + KB <= K; k0 += KB) gemm_at_tile<NV, KB>(Ab, K, k0, Bc, N, np, oc, N);
      while (k0 < K) {  // the rest in one narrower tile (several FMA chains), up to 4 rows at a time
        const int r = std::min(K - k0, 4);
        switch (r) {
          case 4: gemm_at_tile<NV, 4>(Ab, K, k0, Bc, N, np, oc, N); break;
          case 3: gemm_at_tile<NV, 3>(Ab, K, k0, Bc, N, np, oc, N); break;
          case 2: gemm_at_tile<NV, 2>(Ab, K, k0, Bc, N, np, oc, N); break;
          default: gemm_at_tile<NV, 1>(Ab, K, k0, Bc, N, np, oc, N); break;
        }
        k0 += r;
      }
    }
  }
}
#endif

template <int NT>
void gemm_at(const float* __restrict A, int K, const float* __restrict B, int P, float* __restrict out, int Nrt,
             float* __restrict tmp /* N floats */) {
  const int N = NT > 0 ? NT : Nrt;
#ifdef __AVX2__
  if (NT == 32) return gemm_at_avx<2, 6, 2>(A, K, B, P, out);
  if (NT == 16) return gemm_at_avx<2, 6, 1>(A, K, B, P, out);
  if (NT == 8) return gemm_at_avx<1, 12, 1>(A, K, B, P, out);
#endif
  for (int k = 0; k < K; ++k) {
    for (int n = 0; n < N; ++n) tmp[n] = 0.f;
    for (int p = 0; p < P; ++p) {
      const float a = A[(int64_t)p * K + k];
      const float* br = B + (int64_t)p * N;
      for (int n = 0; n < N; ++n) tmp[n] = std::fma(a, br[n], tmp[n]);
    }
    float* o = out + (int64_t)k * N;
    for (int n = 0; n < N; ++n) o[n] += tmp[n];
  }
}

// ---------------------------------------------------------------------------------------------
// Depthwise weight gradient: gT[k][c] += sum_p dd[p][c] * x[p shifted by tap k][c].
template <int CT>
void depthwise_wgrad(const float* __restrict x, const float* __restrict dd, float* __restrict gT, int H, int W,
                     int Crt) {
  const int C = CT > 0 ? CT : Crt;
#ifdef __AVX2__
  if (C % 8 == 0) {
    for (int c0 = 0; c0 < C; c0 += 8) {
      __m256 acc[9];
      for (int k = 0; k < 9; ++k) acc[k] = _mm256_setzero_ps();
      for (int h = 0; h < H; ++h) {
        for (int w = 0; w < W; ++w) {
          const __m256 g = _mm256_loadu_ps(dd + ((int64_t)h * W + w) * C + c0);
          for (int kh = 0; kh < 3; ++kh) {
            const int hh = h + kh - 1;
            if (hh < 0 || hh >= H) continue;
            const float* r = x + (int64_t)hh * W * C + c0;
            if (w > 0) acc[kh * 3 + 0] = _mm256_fmadd_ps(g, _mm256_loadu_ps(r + (w - 1) * C), acc[kh * 3 + 0]);
            acc[kh * 3 + 1] = _mm256_fmadd_ps(g, _mm256_loadu_ps(r + w * C), acc[kh * 3 + 1]);
            if (w < W - 1) acc[kh * 3 + 2] = _mm256_fmadd_ps(g, _mm256_loadu_ps(r + (w + 1) * C), acc[kh * 3 + 2]);
          }
        }
      }
      for (int k = 0; k < 9; ++k) {
        float* o = gT + k * C + c0;
        _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[k]));
      }
    }
    return;
  }
#endif
  // Other channel counts: flat rows as in depthwise(); per-tap sums over the flat row, folded
  // into the channels (j % C) at the end.
  const int L = W * C;
  std::vector<float> acc(9 * (size_t)L, 0.f);
  const int lo = std::min(C, L), hi = std::max(lo, L - C);
  for (int h = 0; h < H; ++h) {
    const float* __restrict g = dd + (int64_t)h * L;
    for (int kh = 0; kh < 3; ++kh) {
      const int hh = h + kh - 1;
      if (hh < 0 || hh >= H) continue;
      const float* __restrict r = x + (int64_t)hh * L;
      float* __restrict a0 = acc.data() + (size_t)(kh * 3 + 0) * L;
      float* __restrict a1 = a0 + L;
      float* __restrict a2 = a1 + L;
      for (int j = 0; j < lo; ++j) {
        a1[j] = std::fma(g[j], r[j], a1[j]);
        if (j + C < L) a2[j] = std::fma(g[j], r[j + C], a2[j]);
      }
      for (int j = lo; j < hi; ++j) {
        a0[j] = std::fma(g[j], r[j - C], a0[j]);
        a1[j] = std::fma(g[j], r[j], a1[j]);
        a2[j] = std::fma(g[j], r[j + C], a2[j]);
      }
      for (int j = hi; j < L; ++j) {
        if (j >= C) a0[j] = std::fma(g[j], r[j - C], a0[j]);
        a1[j] = std::fma(g[j], r[j], a1[j]);
      }
    }
  }
  for (int k = 0; k < 9; ++k) {
    const float* a = acc.data() + (size_t)k * L;
    for (int c = 0; c < C; ++c) {
      float t = 0.f;
      for (int w = 0; w < W; ++w) t += a[w * C + c];
      gT[k * C + c] += t;
    }
  }
}

// ---------------------------------------------------------------------------------------------
// GroupNorm helpers. Per-channel scale/shift from the group statistics:
//   ypre = z * scale[o] + shift[o] (+ x),  scale = rstd * gamma, shift = beta - mean * scale.
// Forward and backward (ReLU mask) use the same function, so the mask is recomputed bit-exactly.
inline void norm_affine(const float* mean, const float* rstd, const float* gamma, const float* beta, int N, int G,
                        float* scale, float* shift) {
  const int cpg = N / G;
  for (int o = 0; o < N; ++o) {
    const int g = o / cpg;
    scale[o] = rstd[g] * gamma[o];
    shift[o] = beta[o] - mean[g] * scale[o];
  }
}

inline float ypre_scalar(float z, float scale, float shift) { return std::fma(z, scale, shift); }

// Per-sample GroupNorm statistics of z[P][N] (two passes: mean, then centred squares); per-channel
// sums over the pixels in order, then the channels of a group in order.
template <int NT>
void group_stats(const float* __restrict z, int P, int Nrt, int G, float eps, float* mean, float* rstd,
                 float* __restrict csum /* N */, float* __restrict cm /* N */) {
  const int N = NT > 0 ? NT : Nrt;
  const int cpg = N / G;
  const float inv_n = 1.f / (float)((int64_t)P * cpg);
  for (int o = 0; o < N; ++o) csum[o] = 0.f;
  for (int p = 0; p < P; ++p) {
    const float* zr = z + (int64_t)p * N;
    for (int o = 0; o < N; ++o) csum[o] += zr[o];
  }
  for (int g = 0; g < G; ++g) {
    float s = 0.f;
    for (int j = 0; j < cpg; ++j) s += csum[g * cpg + j];
    mean[g] = s * inv_n;
    for (int j = 0; j < cpg; ++j) cm[g * cpg + j] = mean[g];
  }
  for (int o = 0; o < N; ++o) csum[o] = 0.f;
  for (int p = 0; p < P; ++p) {
    const float* zr = z + (int64_t)p * N;
    for (int o = 0; o < N; ++o) {
      const float d = zr[o] - cm[o];
      csum[o] = std::fma(d, d, csum[o]);
    }
  }
  for (int g = 0; g < G; ++g) {
    float s = 0.f;
    for (int j = 0; j < cpg; ++j) s += csum[g * cpg + j];
    rstd[g] = 1.f / std::sqrt(s * inv_n + eps);
  }
}

// y = relu?(z * scale + shift (+ x)) over one sample.
template <int NT>
void normalize_out(const float* __restrict z, const float* __restrict x, const float* __restrict scale,
                   const float* __restrict shift, float* __restrict y, int P, int Nrt, bool residual, bool act) {
  const int N = NT > 0 ? NT : Nrt;
#ifdef __AVX2__
  if (NT > 0 && NT % 8 == 0) {
    constexpr int NV = NT > 0 ? NT / 8 : 1;
    __m256 sc[NV], sh[NV];
    for (int v = 0; v < NV; ++v) {
      sc[v] = _mm256_loadu_ps(scale + 8 * v);
      sh[v] = _mm256_loadu_ps(shift + 8 * v);
    }
    const __m256 zero = _mm256_setzero_ps();
    for (int p = 0; p < P; ++p) {
      for (int v = 0; v < NV; ++v) {
        const int64_t i = (int64_t)p * NT + 8 * v;
        __m256 t = _mm256_fmadd_ps(_mm256_loadu_ps(z + i), sc[v], sh[v]);
        if (residual) t = _mm256_add_ps(t, _mm256_loadu_ps(x + i));
        if (act) t = _mm256_max_ps(zero, t);
        _mm256_storeu_ps(y + i, t);
      }
    }
    return;
  }
#endif
  for (int p = 0; p < P; ++p) {
    const float* zr = z + (int64_t)p * N;
    float* yr = y + (int64_t)p * N;
    const float* xr = x + (int64_t)p * N;  // residual: C == N
    for (int o = 0; o < N; ++o) {
      float v = ypre_scalar(zr[o], scale[o], shift[o]);
      if (residual) v += xr[o];
      if (act) v = v < 0.f ? 0.f : v;  // NaN passes through, as in torch.relu
      yr[o] = v;
    }
  }
}

// Backward first pass over one sample: g = dy * relu'(forward pre-activation) (or dy), and the
// per-channel sums sg = sum g, sgx = sum g * xhat (xhat = z * xs + xb). g goes to gbuf when act.
template <int NT>
void backward_pass1(const float* __restrict dy, const float* __restrict z, const float* __restrict x,
                    const float* __restrict scale, const float* __restrict shift, const float* __restrict xs,
                    const float* __restrict xb, float* __restrict gbuf, float* __restrict sg, float* __restrict sgx,
                    int P, int Nrt, bool residual, bool act) {
  const int N = NT > 0 ? NT : Nrt;
#ifdef __AVX2__
  if (NT > 0 && NT % 8 == 0) {
    constexpr int NV = NT > 0 ? NT / 8 : 1;
    __m256 sc[NV], sh[NV], vs[NV], vb[NV], a1[NV], a2[NV];
    for (int v = 0; v < NV; ++v) {
      sc[v] = _mm256_loadu_ps(scale + 8 * v);
      sh[v] = _mm256_loadu_ps(shift + 8 * v);
      vs[v] = _mm256_loadu_ps(xs + 8 * v);
      vb[v] = _mm256_loadu_ps(xb + 8 * v);
      a1[v] = a2[v] = _mm256_setzero_ps();
    }
    const __m256 zero = _mm256_setzero_ps();
    for (int p = 0; p < P; ++p) {
      for (int v = 0; v < NV; ++v) {
        const int64_t i = (int64_t)p * NT + 8 * v;
        const __m256 zz = _mm256_loadu_ps(z + i);
        __m256 g = _mm256_loadu_ps(dy + i);
        if (act) {
          __m256 t = _mm256_fmadd_ps(zz, sc[v], sh[v]);
          if (residual) t = _mm256_add_ps(t, _mm256_loadu_ps(x + i));
          g = _mm256_and_ps(_mm256_cmp_ps(t, zero, _CMP_GT_OQ), g);
          _mm256_storeu_ps(gbuf + i, g);
        }
        const __m256 xh = _mm256_fmadd_ps(zz, vs[v], vb[v]);
        a1[v] = _mm256_add_ps(a1[v], g);
        a2[v] = _mm256_fmadd_ps(g, xh, a2[v]);
      }
    }
    for (int v = 0; v < NV; ++v) {
      _mm256_storeu_ps(sg + 8 * v, a1[v]);
      _mm256_storeu_ps(sgx + 8 * v, a2[v]);
    }
    return;
  }
#endif
  for (int o = 0; o < N; ++o) sg[o] = sgx[o] = 0.f;
  for (int p = 0; p < P; ++p) {
    const float* zr = z + (int64_t)p * N;
    const float* dyr = dy + (int64_t)p * N;
    const float* xr = x + (int64_t)p * N;
    float* gr = gbuf + (int64_t)p * N;
    for (int o = 0; o < N; ++o) {
      float g = dyr[o];
      if (act) {
        float v = ypre_scalar(zr[o], scale[o], shift[o]);
        if (residual) v += xr[o];
        g = v > 0.f ? g : 0.f;
        gr[o] = g;
      }
      const float xh = std::fma(zr[o], xs[o], xb[o]);
      sg[o] += g;
      sgx[o] = std::fma(g, xh, sgx[o]);
    }
  }
}

// dz = g * A[o] + z * Bc[o] + Cc[o] over one sample.
template <int NT>
void backward_dz(const float* __restrict g, const float* __restrict z, const float* __restrict A,
                 const float* __restrict Bc, const float* __restrict Cc, float* __restrict dz, int P, int Nrt) {
  const int N = NT > 0 ? NT : Nrt;
#ifdef __AVX2__
  if (NT > 0 && NT % 8 == 0) {
    constexpr int NV = NT > 0 ? NT / 8 : 1;
    __m256 va[NV], vb[NV], vc[NV];
    for (int v = 0; v < NV; ++v) {
      va[v] = _mm256_loadu_ps(A + 8 * v);
      vb[v] = _mm256_loadu_ps(Bc + 8 * v);
      vc[v] = _mm256_loadu_ps(Cc + 8 * v);
    }
    for (int p = 0; p < P; ++p)
      for (int v = 0; v < NV; ++v) {
        const int64_t i = (int64_t)p * NT + 8 * v;
        _mm256_storeu_ps(dz + i, _mm256_fmadd_ps(_mm256_loadu_ps(g + i), va[v],
                                                  _mm256_fmadd_ps(_mm256_loadu_ps(z + i), vb[v], vc[v])));
      }
    return;
  }
#endif
  for (int p = 0; p < P; ++p) {
    const float* zr = z + (int64_t)p * N;
    const float* gr = g + (int64_t)p * N;
    float* dzr = dz + (int64_t)p * N;
    for (int o = 0; o < N; ++o) dzr[o] = std::fma(gr[o], A[o], std::fma(zr[o], Bc[o], Cc[o]));
  }
}

// ---------------------------------------------------------------------------------------------
// The backward from dz (the gradient of the pre-norm values) on, one sample, whatever the norm:
// dW_pointwise += d^T dz, dd = dz W, dW_depthwise += dd * x, dx = depthwise(dd, flipped taps) (+ g
// for a residual layer). The depthwise output d is recomputed from x.
template <int CT, int NT>
void backward_from_dz(const float* x, const float* dz, const float* g, const float* wdT, const float* wdTf,
                      const float* wp, float* dx, float* gwpT, float* gwdT, float* dbuf, float* ddbuf, float* tmp,
                      int H, int W, int Crt, int Nrt, bool residual) {
  const int C = CT > 0 ? CT : Crt;
  const int N = NT > 0 ? NT : Nrt;
  const int P = H * W;
  depthwise<CT>(x, wdT, dbuf, H, W, C);
  gemm_at<NT>(dbuf, C, dz, P, gwpT, N, tmp);
  gemm_rows<CT>(dz, P, N, wp, ddbuf, C);  // dd[p][c] = sum_o dz[p][o] * wp[o][c]
  depthwise_wgrad<CT>(x, ddbuf, gwdT, H, W, C);
  if (dx) {
    depthwise<CT>(ddbuf, wdTf, dx, H, W, C);
    if (residual) {
      for (int64_t i = 0; i < (int64_t)P * C; ++i) dx[i] += g[i];
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Forward, one sample.
template <int CT, int NT>
void forward_sample(const float* x, const float* wdT, const float* wpT, const float* gamma, const float* beta,
                    float* y, float* z, float* mean, float* rstd, float* dbuf, float* scale, float* shift,
                    float* csum, int H, int W, int Crt, int Nrt, int G, float eps, bool residual, bool act) {
  const int C = CT > 0 ? CT : Crt;
  const int N = NT > 0 ? NT : Nrt;
  const int P = H * W;
  depthwise<CT>(x, wdT, dbuf, H, W, C);
  gemm_rows<NT>(dbuf, P, C, wpT, z, N);
  group_stats<NT>(z, P, N, G, eps, mean, rstd, csum, csum + N);
  norm_affine(mean, rstd, gamma, beta, N, G, scale, shift);
  normalize_out<NT>(z, x, scale, shift, y, P, N, residual, act);
}

template <int CT, int NT>
void forward_impl(const float* x, const float* wdT, const float* wpT, const float* gamma, const float* beta,
                  float* y, float* z_out /* nullable */, float* mean, float* rstd, int64_t B, int H, int W, int C,
                  int N, int G, float eps, bool residual, bool act) {
  const int64_t P = (int64_t)H * W;
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> dbuf(P * C), zbuf(z_out ? 0 : P * N), scale(N), shift(N), csum(2 * N);
    for (int64_t b = b0; b < b1; ++b) {
      float* z = z_out ? z_out + b * P * N : zbuf.data();
      forward_sample<CT, NT>(x + b * P * C, wdT, wpT, gamma, beta, y + b * P * N, z, mean + b * G, rstd + b * G,
                             dbuf.data(), scale.data(), shift.data(), csum.data(), H, W, C, N, G, eps, residual, act);
    }
  });
}

// Backward, one sample. Accumulates this sample's weight gradients into the chunk buffers
// (gwpT [C][N], gwdT [9][C], ggamma [N], gbeta [N]); writes dx when dx is not null.
template <int CT, int NT>
void backward_sample(const float* dy, const float* x, const float* z, const float* mean, const float* rstd,
                     const float* wdT, const float* wdTf, const float* wp, const float* gamma, const float* beta,
                     float* dx, float* gwpT, float* gwdT, float* ggamma, float* gbeta, float* gbuf, float* dzbuf,
                     float* dbuf, float* ddbuf, float* scale, float* shift, float* sg, float* sgx, float* ca,
                     float* cb, float* cc, float* tmp, int H, int W, int Crt, int Nrt, int G, bool residual, bool act) {
  const int C = CT > 0 ? CT : Crt;
  const int N = NT > 0 ? NT : Nrt;
  const int P = H * W;
  const int cpg = N / G;
  norm_affine(mean, rstd, gamma, beta, N, G, scale, shift);
  // xhat = z * xs + xb per channel (xs = rstd of the channel's group, xb = -mean * rstd)
  float* xs = ca;
  float* xb = cb;
  for (int o = 0; o < N; ++o) {
    xs[o] = rstd[o / cpg];
    xb[o] = -mean[o / cpg] * rstd[o / cpg];
  }
  backward_pass1<NT>(dy, z, x, scale, shift, xs, xb, gbuf, sg, sgx, P, N, residual, act);
  const float* g = act ? gbuf : dy;
  for (int o = 0; o < N; ++o) {
    ggamma[o] += sgx[o];
    gbeta[o] += sg[o];
  }
  // dz = rstd * (g * gamma - m1 - xhat * m2), m1 = mean_group(g * gamma), m2 = mean_group(g * gamma * xhat)
  //    = g * A[o] + z * Bg + Cg
  const float inv_n = 1.f / (float)((int64_t)P * cpg);
  for (int gi = 0; gi < G; ++gi) {
    float m1 = 0.f, m2 = 0.f;
    for (int j = 0; j < cpg; ++j) {
      const int o = gi * cpg + j;
      m1 = std::fma(gamma[o], sg[o], m1);
      m2 = std::fma(gamma[o], sgx[o], m2);
    }
    m1 *= inv_n;
    m2 *= inv_n;
    const float r = rstd[gi];
    const float bg = -r * r * m2;
    const float cg = r * (r * m2 * mean[gi] - m1);
    for (int j = 0; j < cpg; ++j) {
      const int o = gi * cpg + j;
      sg[o] = r * gamma[o];  // reuse sg as A
      cb[o] = bg;
      cc[o] = cg;
    }
  }
  backward_dz<NT>(g, z, sg, cb, cc, dzbuf, P, N);
  backward_from_dz<CT, NT>(x, dzbuf, g, wdT, wdTf, wp, dx, gwpT, gwdT, dbuf, ddbuf, tmp, H, W, C, N, residual);
}

template <int CT, int NT>
void backward_impl(const float* dy, const float* x, const float* z, const float* mean, const float* rstd,
                   const float* wdT, const float* wdTf, const float* wp, const float* gamma, const float* beta,
                   float* dx, float* part, int64_t B, int H, int W, int C, int N, int G, bool residual, bool act) {
  const int64_t P = (int64_t)H * W;
  const int64_t nchunks = (B + kChunk - 1) / kChunk;
  const int64_t psz = (int64_t)C * N + 9 * C + 2 * N;
  at::parallel_for(0, nchunks, 1, [&](int64_t c0, int64_t c1) {
    std::vector<float> gbuf(P * N), dzbuf(P * N), dbuf(P * C), ddbuf(P * C), small(7 * N), tmp(N);
    float* sm = small.data();
    for (int64_t ch = c0; ch < c1; ++ch) {
      float* pp = part + ch * psz;
      std::memset(pp, 0, sizeof(float) * psz);
      float* gwpT = pp;
      float* gwdT = gwpT + C * N;
      float* ggamma = gwdT + 9 * C;
      float* gbeta = ggamma + N;
      const int64_t e = std::min(B, (ch + 1) * kChunk);
      for (int64_t b = ch * kChunk; b < e; ++b) {
        backward_sample<CT, NT>(dy + b * P * N, x + b * P * C, z + b * P * N, mean + b * G, rstd + b * G, wdT, wdTf,
                                wp, gamma, beta, dx ? dx + b * P * C : nullptr, gwpT, gwdT, ggamma, gbeta,
                                gbuf.data(), dzbuf.data(), dbuf.data(), ddbuf.data(), sm, sm + N, sm + 2 * N,
                                sm + 3 * N, sm + 4 * N, sm + 5 * N, sm + 6 * N, tmp.data(), H, W, C, N, G, residual, act);
      }
    }
  });
}

// ---------------------------------------------------------------------------------------------
// The BatchNorm layer: per-channel statistics over the whole batch (training) or given ones (the
// running statistics, eval), so forward and backward each take two passes over the batch. The
// per-sample partial sums of a pass are added in sample order on one thread (in double): the
// result does not depend on the thread count. GroupNorm's helpers serve with one channel a group.

// s[o] = sum_p z[p][o] (centre null) or sum_p (z[p][o] - centre[o])^2, pixels in order.
template <int NT>
void channel_sums(const float* __restrict z, int P, int Nrt, const float* __restrict centre, float* __restrict s) {
  const int N = NT > 0 ? NT : Nrt;
  for (int o = 0; o < N; ++o) s[o] = 0.f;
  for (int p = 0; p < P; ++p) {
    const float* zr = z + (int64_t)p * N;
    if (centre) {
      for (int o = 0; o < N; ++o) {
        const float d = zr[o] - centre[o];
        s[o] = std::fma(d, d, s[o]);
      }
    } else {
      for (int o = 0; o < N; ++o) s[o] += zr[o];
    }
  }
}

// total[o] = sum_b part[b][o], samples in order.
void sum_samples(const float* part, int64_t B, int N, double* total) {
  for (int o = 0; o < N; ++o) total[o] = 0.0;
  for (int64_t b = 0; b < B; ++b)
    for (int o = 0; o < N; ++o) total[o] += part[b * N + o];
}

template <int CT, int NT>
void bn_forward_impl(const float* x, const float* wdT, const float* wpT, const float* gamma, const float* beta,
                     float* y, float* z, float* mean, float* rstd, float* var, int64_t B, int H, int W, int C, int N,
                     float eps, bool residual, bool act, bool training) {
  const int64_t P = (int64_t)H * W;
  std::vector<float> part(training ? B * N : 0);
  std::vector<double> total(N);
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> dbuf(P * C);
    for (int64_t b = b0; b < b1; ++b) {
      depthwise<CT>(x + b * P * C, wdT, dbuf.data(), H, W, C);
      gemm_rows<NT>(dbuf.data(), (int)P, C, wpT, z + b * P * N, N);
      if (training) channel_sums<NT>(z + b * P * N, (int)P, N, nullptr, part.data() + b * N);
    }
  });
  if (training) {  // mean and rstd (given ones otherwise), then the biased variance of the batch
    const double inv_m = 1.0 / (double)(B * P);
    sum_samples(part.data(), B, N, total.data());
    for (int o = 0; o < N; ++o) mean[o] = (float)(total[o] * inv_m);
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) channel_sums<NT>(z + b * P * N, (int)P, N, mean, part.data() + b * N);
    });
    sum_samples(part.data(), B, N, total.data());
    for (int o = 0; o < N; ++o) {
      var[o] = (float)(total[o] * inv_m);
      rstd[o] = 1.f / std::sqrt(var[o] + eps);
    }
  }
  std::vector<float> scale(N), shift(N);
  norm_affine(mean, rstd, gamma, beta, N, N, scale.data(), shift.data());
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b)
      normalize_out<NT>(z + b * P * N, x + b * P * C, scale.data(), shift.data(), y + b * P * N, (int)P, N, residual,
                        act);
  });
}

// dz = g * A + z * Bc + Cc with, in training, the batch statistics' own gradient:
//   dz = gamma * rstd * (g - mean_batch(g) - xhat * mean_batch(g * xhat)),
// and in eval (fixed statistics) dz = g * gamma * rstd.
template <int CT, int NT>
void bn_backward_impl(const float* dy, const float* x, const float* z, const float* mean, const float* rstd,
                      const float* wdT, const float* wdTf, const float* wp, const float* gamma, const float* beta,
                      float* dx, float* part, float* ggamma, float* gbeta, int64_t B, int H, int W, int C, int N,
                      bool residual, bool act, bool training) {
  const int64_t P = (int64_t)H * W;
  std::vector<float> scale(N), shift(N), xs(N), xb(N), A(N), Bc(N), Cc(N);
  norm_affine(mean, rstd, gamma, beta, N, N, scale.data(), shift.data());
  for (int o = 0; o < N; ++o) {
    xs[o] = rstd[o];
    xb[o] = -mean[o] * rstd[o];
  }
  // Pass 1: per-sample sums of g and g * xhat.
  std::vector<float> sums(B * 2 * N);
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> gbuf(P * N);
    for (int64_t b = b0; b < b1; ++b)
      backward_pass1<NT>(dy + b * P * N, z + b * P * N, x + b * P * C, scale.data(), shift.data(), xs.data(),
                         xb.data(), gbuf.data(), sums.data() + b * 2 * N, sums.data() + b * 2 * N + N, (int)P, N,
                         residual, act);
  });
  std::vector<double> sg(N, 0.0), sgx(N, 0.0);
  for (int64_t b = 0; b < B; ++b)
    for (int o = 0; o < N; ++o) {
      sg[o] += sums[b * 2 * N + o];
      sgx[o] += sums[b * 2 * N + N + o];
    }
  const double inv_m = 1.0 / (double)(B * P);
  for (int o = 0; o < N; ++o) {
    ggamma[o] = (float)sgx[o];
    gbeta[o] = (float)sg[o];
    const double a = (double)gamma[o] * rstd[o];
    A[o] = (float)a;
    Bc[o] = training ? (float)(-a * rstd[o] * sgx[o] * inv_m) : 0.f;
    Cc[o] = training ? (float)(a * ((double)mean[o] * rstd[o] * sgx[o] - sg[o]) * inv_m) : 0.f;
  }
  // Pass 2: dz, then the weight gradients and dx, per fixed chunk of samples.
  const int64_t nchunks = (B + kChunk - 1) / kChunk;
  const int64_t psz = (int64_t)C * N + 9 * C;
  at::parallel_for(0, nchunks, 1, [&](int64_t c0, int64_t c1) {
    std::vector<float> gbuf(P * N), dzbuf(P * N), dbuf(P * C), ddbuf(P * C), tmp(N), unused(2 * N);
    for (int64_t ch = c0; ch < c1; ++ch) {
      float* gwpT = part + ch * psz;
      std::memset(gwpT, 0, sizeof(float) * psz);
      float* gwdT = gwpT + C * N;
      const int64_t e = std::min(B, (ch + 1) * kChunk);
      for (int64_t b = ch * kChunk; b < e; ++b) {
        const float* g = dy + b * P * N;
        if (act) {  // the ReLU mask again, bit-exactly as in pass 1
          backward_pass1<NT>(g, z + b * P * N, x + b * P * C, scale.data(), shift.data(), xs.data(), xb.data(),
                             gbuf.data(), unused.data(), unused.data() + N, (int)P, N, residual, act);
          g = gbuf.data();
        }
        backward_dz<NT>(g, z + b * P * N, A.data(), Bc.data(), Cc.data(), dzbuf.data(), (int)P, N);
        backward_from_dz<CT, NT>(x + b * P * C, dzbuf.data(), g, wdT, wdTf, wp, dx ? dx + b * P * C : nullptr, gwpT,
                                 gwdT, dbuf.data(), ddbuf.data(), tmp.data(), H, W, C, N, residual);
      }
    }
  });
}

void check_act(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
  TORCH_CHECK(t.dim() == 4, name, " must be 4-D [N, C, H, W]");
  TORCH_CHECK(t.is_contiguous(at::MemoryFormat::ChannelsLast), name, " must be channels_last contiguous");
}

void check_params(const at::Tensor& wd, const at::Tensor& wp, const at::Tensor& gamma,
                  const at::Tensor& beta) {
  for (const auto* t : {&wd, &wp, &gamma, &beta}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kFloat, "parameters must be float32 CPU tensors");
  }
}

// Compile-time channel counts for the detector's layers (fully unrolled, AVX2 tiles); any other
// combination runs the same code with runtime sizes (scalar loops where a size is not a multiple of 8).
#define SEP_DISPATCH(C, N, FN, ...)                                         \
  do {                                                                      \
    if (C == 32 && N == 32) FN<32, 32>(__VA_ARGS__);                        \
    else if (C == 16 && N == 32) FN<16, 32>(__VA_ARGS__);                   \
    else if (C == 8 && N == 16) FN<8, 16>(__VA_ARGS__);                     \
    else if (C == 3 && N == 8) FN<3, 8>(__VA_ARGS__);                       \
    else FN<0, 0>(__VA_ARGS__);                                             \
  } while (0)

// The parameters rearranged for the kernels (tiny: a few KB), with plain loops rather than
// ATen ops: at small batches the per-op overhead of a dozen reshapes/transposes was comparable
// to the kernel itself.
struct Params {
  std::vector<float> wdT, wdTf, wpT;  // [9][C], flipped taps [9][C], [C][N]
  at::Tensor wp, gamma, beta;      // contiguous
};

Params prepare_params(const at::Tensor& wd, const at::Tensor& wp, const at::Tensor& gamma,
                      const at::Tensor& beta, int64_t C, int64_t N, bool flipped, bool transposed) {
  check_params(wd, wp, gamma, beta);
  TORCH_CHECK(wd.numel() == C * 9 && wp.numel() == N * C && gamma.numel() == N && beta.numel() == N,
              "parameter shapes do not match the input");
  Params pr;
  const auto wdc = wd.contiguous();
  const float* w = wdc.data_ptr<float>();
  pr.wdT.resize(9 * C);
  for (int64_t c = 0; c < C; ++c)
    for (int k = 0; k < 9; ++k) pr.wdT[k * C + c] = w[c * 9 + k];
  if (flipped) {
    pr.wdTf.resize(9 * C);
    for (int64_t c = 0; c < C; ++c)
      for (int k = 0; k < 9; ++k) pr.wdTf[k * C + c] = w[c * 9 + (8 - k)];
  }
  pr.wp = wp.contiguous();
  if (transposed) {
    const float* q = pr.wp.data_ptr<float>();
    pr.wpT.resize(C * N);
    for (int64_t o = 0; o < N; ++o)
      for (int64_t c = 0; c < C; ++c) pr.wpT[c * N + o] = q[o * C + c];
  }
  pr.gamma = gamma.contiguous();
  pr.beta = beta.contiguous();
  return pr;
}

// Sums the chunk partials (each [C][N] pointwise, [9][C] depthwise, then anything else) in chunk
// order on this thread, into chunk 0's buffer (the result does not depend on threads), and returns
// the depthwise [C,1,3,3] and pointwise [N,C,1,1] weight gradients in PyTorch's layout.
std::pair<at::Tensor, at::Tensor> weight_grads(std::vector<float>& part, int64_t nchunks, int64_t C, int64_t N,
                                                     const at::TensorOptions& opts) {
  const int64_t psz = (int64_t)part.size() / std::max<int64_t>(nchunks, 1);
  for (int64_t ch = 1; ch < nchunks; ++ch)
    for (int64_t i = 0; i < psz; ++i) part[i] += part[ch * psz + i];
  auto gwd = at::empty({C, 1, 3, 3}, opts), gwp = at::empty({N, C, 1, 1}, opts);
  float* pwp = gwp.data_ptr<float>();
  float* pwd = gwd.data_ptr<float>();
  const float* tw = part.data();  // [C][N]
  const float* td = tw + C * N;   // [9][C]
  for (int64_t o = 0; o < N; ++o)
    for (int64_t c = 0; c < C; ++c) pwp[o * C + c] = tw[c * N + o];
  for (int64_t c = 0; c < C; ++c)
    for (int k = 0; k < 9; ++k) pwd[c * 9 + k] = td[k * C + c];
  return {gwd, gwp};
}

}  // namespace

// Returns (y, z, mean, rstd); z (pre-norm values, channels_last) is empty unless save is true.
std::vector<at::Tensor> separable_forward(at::Tensor x, at::Tensor wd, at::Tensor wp, at::Tensor gamma,
                                             at::Tensor beta, int64_t groups, double eps, bool residual, bool act,
                                             bool save) {
  check_act(x, "x");
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const int64_t N = wp.size(0);
  TORCH_CHECK(groups > 0 && N % groups == 0, "groups must divide the output channels");
  TORCH_CHECK(!residual || C == N, "a residual layer keeps the channel count");
  const Params pr = prepare_params(wd, wp, gamma, beta, C, N, false, true);
  auto opts = x.options();
  auto y = at::empty({B, N, H, W}, opts.memory_format(at::MemoryFormat::ChannelsLast));
  at::Tensor z = save ? at::empty({B, N, H, W}, opts.memory_format(at::MemoryFormat::ChannelsLast)) : at::Tensor();
  auto mean = at::empty({B, groups}, opts), rstd = at::empty({B, groups}, opts);
  SEP_DISPATCH(C, N, forward_impl, x.data_ptr<float>(), pr.wdT.data(), pr.wpT.data(), pr.gamma.data_ptr<float>(),
               pr.beta.data_ptr<float>(), y.data_ptr<float>(), save ? z.data_ptr<float>() : nullptr,
               mean.data_ptr<float>(), rstd.data_ptr<float>(), B, (int)H, (int)W, (int)C, (int)N, (int)groups,
               (float)eps, residual, act);
  return {y, z, mean, rstd};
}

// Returns (dx or undefined, d depthwise weight [C,1,3,3], d pointwise weight [N,C,1,1], d gamma, d beta).
std::vector<at::Tensor> separable_backward(at::Tensor dy, at::Tensor x, at::Tensor z, at::Tensor mean,
                                              at::Tensor rstd, at::Tensor wd, at::Tensor wp,
                                              at::Tensor gamma, at::Tensor beta, int64_t groups, bool residual,
                                              bool act, bool need_dx) {
  check_act(dy, "grad_output");
  check_act(x, "x");
  check_act(z, "z");
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const int64_t N = wp.size(0);
  TORCH_CHECK(dy.sizes() == z.sizes() && z.size(0) == B && z.size(1) == N && z.size(2) == H && z.size(3) == W,
              "grad_output shape does not match the layer output");
  TORCH_CHECK(groups > 0 && N % groups == 0, "groups must divide the output channels");
  TORCH_CHECK(mean.is_contiguous() && rstd.is_contiguous() && mean.numel() == B * groups && rstd.numel() == B * groups,
              "bad saved statistics");
  const Params pr = prepare_params(wd, wp, gamma, beta, C, N, true, false);
  auto opts = x.options();
  at::Tensor dx = need_dx ? at::empty({B, C, H, W}, opts.memory_format(at::MemoryFormat::ChannelsLast))
                             : at::Tensor();
  const int64_t nchunks = (B + kChunk - 1) / kChunk;
  const int64_t psz = C * N + 9 * C + 2 * N;
  std::vector<float> part(std::max<int64_t>(nchunks, 1) * psz);
  SEP_DISPATCH(C, N, backward_impl, dy.data_ptr<float>(), x.data_ptr<float>(), z.data_ptr<float>(),
               mean.data_ptr<float>(), rstd.data_ptr<float>(), pr.wdT.data(), pr.wdTf.data(),
               pr.wp.data_ptr<float>(), pr.gamma.data_ptr<float>(), pr.beta.data_ptr<float>(),
               need_dx ? dx.data_ptr<float>() : nullptr, part.data(), B, (int)H, (int)W, (int)C, (int)N,
               (int)groups, residual, act);
  auto [gwd, gwp] = weight_grads(part, nchunks, C, N, opts);
  const float* td = part.data() + C * N + 9 * C;  // chunk 0's gamma / beta partials hold the totals now
  auto ggamma = at::empty({N}, opts), gbeta = at::empty({N}, opts);
  std::memcpy(ggamma.data_ptr<float>(), td, sizeof(float) * N);
  std::memcpy(gbeta.data_ptr<float>(), td + N, sizeof(float) * N);
  return {dx, gwd, gwp, ggamma, gbeta};
}

// BatchNorm layer, forward. training: the batch's statistics, returned as (mean, rstd, biased
// variance) for the running statistics; else the given running mean / variance. Returns
// (y, z, mean, rstd, var); z (pre-norm values, channels_last) is always computed (two passes).
std::vector<at::Tensor> separable_bn_forward(at::Tensor x, at::Tensor wd, at::Tensor wp,
                                                at::Tensor gamma, at::Tensor beta, at::Tensor running_mean,
                                                at::Tensor running_var, double eps, bool residual, bool act,
                                                bool training) {
  check_act(x, "x");
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const int64_t N = wp.size(0);
  TORCH_CHECK(!residual || C == N, "a residual layer keeps the channel count");
  TORCH_CHECK(!training || B * H * W > 1, "BatchNorm needs more than one value per channel when training");
  const Params pr = prepare_params(wd, wp, gamma, beta, C, N, false, true);
  auto opts = x.options();
  auto y = at::empty({B, N, H, W}, opts.memory_format(at::MemoryFormat::ChannelsLast));
  auto z = at::empty({B, N, H, W}, opts.memory_format(at::MemoryFormat::ChannelsLast));
  auto mean = at::empty({N}, opts), rstd = at::empty({N}, opts), var = at::empty({N}, opts);
  if (!training) {
    TORCH_CHECK(running_mean.numel() == N && running_var.numel() == N, "running statistics do not match the layer");
    const auto rm = running_mean.contiguous().to(at::kFloat), rv = running_var.contiguous().to(at::kFloat);
    for (int64_t o = 0; o < N; ++o) {
      mean.data_ptr<float>()[o] = rm.data_ptr<float>()[o];
      var.data_ptr<float>()[o] = rv.data_ptr<float>()[o];
      rstd.data_ptr<float>()[o] = 1.f / std::sqrt(rv.data_ptr<float>()[o] + (float)eps);
    }
  }
  SEP_DISPATCH(C, N, bn_forward_impl, x.data_ptr<float>(), pr.wdT.data(), pr.wpT.data(), pr.gamma.data_ptr<float>(),
               pr.beta.data_ptr<float>(), y.data_ptr<float>(), z.data_ptr<float>(), mean.data_ptr<float>(),
               rstd.data_ptr<float>(), var.data_ptr<float>(), B, (int)H, (int)W, (int)C, (int)N, (float)eps, residual,
               act, training);
  return {y, z, mean, rstd, var};
}

// BatchNorm layer, backward (training: through the batch statistics; else through fixed ones).
// Returns (dx or undefined, d depthwise weight, d pointwise weight, d gamma, d beta).
std::vector<at::Tensor> separable_bn_backward(at::Tensor dy, at::Tensor x, at::Tensor z,
                                                 at::Tensor mean, at::Tensor rstd, at::Tensor wd,
                                                 at::Tensor wp, at::Tensor gamma, at::Tensor beta,
                                                 bool residual, bool act, bool training, bool need_dx) {
  check_act(dy, "grad_output");
  check_act(x, "x");
  check_act(z, "z");
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const int64_t N = wp.size(0);
  TORCH_CHECK(dy.sizes() == z.sizes() && z.size(0) == B && z.size(1) == N && z.size(2) == H && z.size(3) == W,
              "grad_output shape does not match the layer output");
  TORCH_CHECK(mean.is_contiguous() && rstd.is_contiguous() && mean.numel() == N && rstd.numel() == N,
              "bad saved statistics");
  const Params pr = prepare_params(wd, wp, gamma, beta, C, N, true, false);
  auto opts = x.options();
  at::Tensor dx = need_dx ? at::empty({B, C, H, W}, opts.memory_format(at::MemoryFormat::ChannelsLast))
                             : at::Tensor();
  const int64_t nchunks = (B + kChunk - 1) / kChunk;
  const int64_t psz = C * N + 9 * C;
  std::vector<float> part(std::max<int64_t>(nchunks, 1) * psz);
  auto ggamma = at::empty({N}, opts), gbeta = at::empty({N}, opts);
  SEP_DISPATCH(C, N, bn_backward_impl, dy.data_ptr<float>(), x.data_ptr<float>(), z.data_ptr<float>(),
               mean.data_ptr<float>(), rstd.data_ptr<float>(), pr.wdT.data(), pr.wdTf.data(),
               pr.wp.data_ptr<float>(), pr.gamma.data_ptr<float>(), pr.beta.data_ptr<float>(),
               need_dx ? dx.data_ptr<float>() : nullptr, part.data(), ggamma.data_ptr<float>(),
               gbeta.data_ptr<float>(), B, (int)H, (int)W, (int)C, (int)N, residual, act, training);
  auto [gwd, gwp] = weight_grads(part, nchunks, C, N, opts);
  return {dx, gwd, gwp, ggamma, gbeta};
}

// decoder.cpp (same extension)
std::vector<at::Tensor> decoder_forward(at::Tensor x, std::vector<at::Tensor> weights, std::vector<at::Tensor> biases,
                                        bool save);
std::vector<at::Tensor> decoder_backward(at::Tensor dy, at::Tensor x, at::Tensor a1, at::Tensor a2, at::Tensor a3,
                                         std::vector<at::Tensor> weights, bool need_dx);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &separable_forward, "fused separable layer forward");
  m.def("backward", &separable_backward, "fused separable layer backward");
  m.def("bn_forward", &separable_bn_forward, "fused separable layer forward, BatchNorm");
  m.def("bn_backward", &separable_bn_backward, "fused separable layer backward, BatchNorm");
  m.def("decoder_forward", &decoder_forward, "fused decoder forward");
  m.def("decoder_backward", &decoder_backward, "fused decoder backward");
}
