// Fused CPU kernel for the pretext tasks' upsampling decoder (pipeline.pretext.common.Decoder):
//   ConvTranspose2d(c, c, 4, s2, p1) -> ReLU -> ConvTranspose2d(c, c/2, 4, s2, p1) -> ReLU
//   -> ConvTranspose2d(c/2, c/4, 4, s2, p1) -> ReLU -> Conv2d(c/4, out, 3, p1), all with bias,
// forward and backward, float32, NHWC (channels_last) activations, any c divisible by 4, any h, w.
//
// Why: per sample every map is small (the largest, 32x32x8 floats, is 32 KB), so the whole
// decoder of one sample runs on cache-resident data; samples run in parallel.
//
// Formulation. A stride-2, kernel-4, pad-1 transposed conv is four 2x2 convolutions, one per
// output parity (ry, rx):  out[2m+ry][2n+rx] = b + sum_{a,b in {0,1}} Xp[m+ry+a][n+rx+b] . W[:, :, 3-ry-2a, 3-rx-2b]
// (Xp: the input padded by one zero pixel). Its input gradient is a stride-2 4x4 convolution of
// the (zero-padded) output gradient, and its weight gradient a sum over the input pixels of
// x (x) dYp[2iy+ky][2ix+kx]. All of these, and the final 3x3 conv's input gradient, run through one
// "gather GEMM" (per output pixel: taps x channels of a padded buffer times a packed weight
// matrix, AVX2 tiles vectorised over the output channels, with bias / ReLU / ReLU-mask
// epilogues). The 3x3 conv to 1..4 output channels is vectorised over its input channels instead
// (horizontal sums), as is its weight gradient. Offsets are precomputed tables, so any h, w works.
//
// Saved for backward: the three ReLU outputs in their zero-padded per-sample layout (what the
// next layer and the masks read; the ReLU mask is output > 0, as PyTorch's). Nothing is recomputed.
//
// Determinism: outputs and grad_x are per sample with a fixed arithmetic order. Weight and bias
// gradients are summed per fixed chunk of kChunk samples (independent of the thread count) into
// that chunk's buffer, and the chunk partials are added in chunk order on one thread, so they are
// bit-identical between runs and for any number of threads (as in separable.cpp).

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstring>
#include <memory>
#include <vector>

#ifdef __AVX2__
#include <immintrin.h>
#endif

namespace {

constexpr int64_t kChunk = 4;  // samples per weight-gradient partial; fixed (not per thread) for determinism
constexpr int kTablePad = 24;  // offset tables are padded (last entry repeated) to a multiple of every tile size

// ---------------------------------------------------------------------------------------------
// Gather GEMM: for each output pixel q and output channel n,
//   out[out_off[q] + n] = epilogue(bias[n] + sum_t sum_k in[in_off[q] + toff[t] + k] * Wm[(t * K + k) * N + n])
// epilogue: optional ReLU; optional mask (value kept where mask[out_off[q] + n] > 0, else 0).
struct GG {
  std::vector<int> in_off, out_off, toff;
  int P = 0, T = 0, K = 0, N = 0;
  void finish() {
    P = (int)in_off.size();
    const int a = in_off.back(), b = out_off.back();
    while (in_off.size() % kTablePad) in_off.push_back(a), out_off.push_back(b);
    T = (int)toff.size();
  }
};

#ifdef __AVX2__
template <int NV, int PB>
void gg_avx(const GG& g, const float* __restrict in, const float* __restrict Wm, const float* __restrict bias,
            bool relu, const float* __restrict mask, float* __restrict out) {
  const int K = g.K, N = g.N, T = g.T;
  const __m256 zero = _mm256_setzero_ps();
  for (int n0 = 0; n0 < N; n0 += 8 * NV) {
    for (int q0 = 0; q0 < g.P; q0 += PB) {
      const int np = std::min(PB, g.P - q0);
      const float* base[PB];
      for (int i = 0; i < PB; ++i) base[i] = in + g.in_off[q0 + i];
      __m256 acc[PB][NV];
      for (int v = 0; v < NV; ++v) {
        const __m256 b0 = bias ? _mm256_loadu_ps(bias + n0 + 8 * v) : zero;
        for (int i = 0; i < PB; ++i) acc[i][v] = b0;
      }
      for (int t = 0; t < T; ++t) {
        const int to = g.toff[t];
        const float* wt = Wm + (int64_t)t * K * N + n0;
        for (int k = 0; k < K; ++k) {
          __m256 wv[NV];
          for (int v = 0; v < NV; ++v) wv[v] = _mm256_loadu_ps(wt + (int64_t)k * N + 8 * v);
          for (int i = 0; i < PB; ++i) {
            const __m256 a = _mm256_broadcast_ss(base[i] + to + k);
            for (int v = 0; v < NV; ++v) acc[i][v] = _mm256_fmadd_ps(a, wv[v], acc[i][v]);
          }
        }
      }
      // Spill through a buffer: indexing acc with the runtime np would keep acc in memory in the loop above.
      alignas(32) float res[PB * NV * 8];
      for (int i = 0; i < PB; ++i)
        for (int v = 0; v < NV; ++v) _mm256_store_ps(res + (i * NV + v) * 8, acc[i][v]);
      for (int i = 0; i < np; ++i) {
        const int oo = g.out_off[q0 + i] + n0;
        for (int v = 0; v < NV; ++v) {
          __m256 r = _mm256_load_ps(res + (i * NV + v) * 8);
          if (relu) r = _mm256_max_ps(zero, r);  // NaN passes through, as in torch.relu
          if (mask) r = _mm256_and_ps(r, _mm256_cmp_ps(_mm256_loadu_ps(mask + oo + 8 * v), zero, _CMP_GT_OQ));
          _mm256_storeu_ps(out + oo + 8 * v, r);
        }
      }
    }
  }
}
#endif

void gg_scalar(const GG& g, const float* __restrict in, const float* __restrict Wm, const float* __restrict bias,
               bool relu, const float* __restrict mask, float* __restrict out) {
  const int K = g.K, N = g.N, T = g.T;
  for (int q = 0; q < g.P; ++q) {
    const float* b = in + g.in_off[q];
    const int oo = g.out_off[q];
    for (int n = 0; n < N; ++n) {
      float s = bias ? bias[n] : 0.f;
      for (int t = 0; t < T; ++t) {
        const float* r = b + g.toff[t];
        const float* w = Wm + (int64_t)t * K * N + n;
        for (int k = 0; k < K; ++k) s = std::fma(r[k], w[(int64_t)k * N], s);
      }
      if (relu) s = s < 0.f ? 0.f : s;  // NaN passes through, as in torch.relu
      if (mask) s = mask[oo + n] > 0.f ? s : 0.f;
      out[oo + n] = s;
    }
  }
}

void gg(const GG& g, const float* in, const float* Wm, const float* bias, bool relu, const float* mask, float* out) {
#ifdef __AVX2__
  if (g.N % 32 == 0) return gg_avx<4, 3>(g, in, Wm, bias, relu, mask, out);
  if (g.N % 16 == 0) return gg_avx<2, 6>(g, in, Wm, bias, relu, mask, out);
  if (g.N % 8 == 0) return gg_avx<1, 8>(g, in, Wm, bias, relu, mask, out);
#endif
  gg_scalar(g, in, Wm, bias, relu, mask, out);
}

// ---------------------------------------------------------------------------------------------
// Weight-gradient GEMM over pixels: out[k][n] += sum_p A[aoff[p] + k] * B[boff[p] + n] (K x N).
#ifdef __AVX2__
template <int NV, int KB>
void at_avx(const float* __restrict A, const int* aoff, const float* __restrict B, const int* boff, int P, int K,
            int N, float* __restrict out) {
  for (int n0 = 0; n0 < N; n0 += 8 * NV) {
    for (int k0 = 0; k0 < K; k0 += KB) {
      __m256 acc[KB][NV];
      for (int j = 0; j < KB; ++j)
        for (int v = 0; v < NV; ++v) acc[j][v] = _mm256_setzero_ps();
      for (int p = 0; p < P; ++p) {
        const float* b = B + boff[p] + n0;
        const float* a = A + aoff[p] + k0;
        __m256 bv[NV];
        for (int v = 0; v < NV; ++v) bv[v] = _mm256_loadu_ps(b + 8 * v);
        for (int j = 0; j < KB; ++j) {
          const __m256 x = _mm256_broadcast_ss(a + j);
          for (int v = 0; v < NV; ++v) acc[j][v] = _mm256_fmadd_ps(x, bv[v], acc[j][v]);
        }
      }
      for (int j = 0; j < KB; ++j)
        for (int v = 0; v < NV; ++v) {
          float* o = out + (int64_t)(k0 + j) * N + n0 + 8 * v;
          _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[j][v]));
        }
    }
  }
}
#endif

void at_gemm(const float* A, const int* aoff, const float* B, const int* boff, int P, int K, int N, float* out,
             float* tmp /* N floats */) {
#ifdef __AVX2__
  if (N % 16 == 0 && K % 4 == 0) return at_avx<2, 4>(A, aoff, B, boff, P, K, N, out);
  if (N % 8 == 0 && K % 8 == 0) return at_avx<1, 8>(A, aoff, B, boff, P, K, N, out);
  if (N % 8 == 0 && K % 4 == 0) return at_avx<1, 4>(A, aoff, B, boff, P, K, N, out);
#endif
  for (int k = 0; k < K; ++k) {
    for (int n = 0; n < N; ++n) tmp[n] = 0.f;
    for (int p = 0; p < P; ++p) {
      const float a = A[aoff[p] + k];
      const float* b = B + boff[p];
      for (int n = 0; n < N; ++n) tmp[n] = std::fma(a, b[n], tmp[n]);
    }
    for (int n = 0; n < N; ++n) out[(int64_t)k * N + n] += tmp[n];
  }
}

// ---------------------------------------------------------------------------------------------
// The final 3x3 conv (C3 -> OUT channels, OUT small) forward, vectorised over the input
// channels: out[q * OUT + o] = bias[o] + sum_t sum_c in[in_off[q] + toff[t] + c] * W4f[(o * 9 + t) * C + c].
#ifdef __AVX2__
inline __m128 hsum4(__m256 a, __m256 b, __m256 c, __m256 d) {
  const __m256 abcd = _mm256_hadd_ps(_mm256_hadd_ps(a, b), _mm256_hadd_ps(c, d));
  return _mm_add_ps(_mm256_castps256_ps128(abcd), _mm256_extractf128_ps(abcd, 1));
}

template <int OUT, int PB>  // PB * OUT a multiple of 4
void conv4_fwd_avx(const GG& g, const float* __restrict in, const float* __restrict W4f, const float* __restrict bias,
                   float* __restrict out, int C) {
  constexpr int F = PB * OUT;
  for (int q0 = 0; q0 < g.P; q0 += PB) {
    const int np = std::min(PB, g.P - q0);
    const float* base[PB];
    for (int i = 0; i < PB; ++i) base[i] = in + g.in_off[q0 + i];
    __m256 acc[F];
    for (int f = 0; f < F; ++f) acc[f] = _mm256_setzero_ps();
    for (int t = 0; t < 9; ++t) {
      const int to = g.toff[t];
      for (int c0 = 0; c0 < C; c0 += 8) {
        __m256 x[PB];
        for (int i = 0; i < PB; ++i) x[i] = _mm256_loadu_ps(base[i] + to + c0);
        for (int o = 0; o < OUT; ++o) {
          const __m256 w = _mm256_loadu_ps(W4f + (o * 9 + t) * C + c0);
          for (int i = 0; i < PB; ++i) acc[i * OUT + o] = _mm256_fmadd_ps(x[i], w, acc[i * OUT + o]);
        }
      }
    }
    alignas(32) float r[F];
    for (int f = 0; f < F; f += 4) _mm_storeu_ps(r + f, hsum4(acc[f], acc[f + 1], acc[f + 2], acc[f + 3]));
    float* o = out + (int64_t)q0 * OUT;
    for (int f = 0; f < np * OUT; ++f) o[f] = r[f] + bias[f % OUT];
  }
}

// The same for 8 input channels (c = 32, the model) along rows of PB pixels: constant pixel
// stride, the OUT weight vectors of a tap held in registers, one input load per pixel and tap.
template <int OUT, int PB>  // PB divides the output width (8 w), PB * OUT a multiple of 4
void conv4_fwd_c8(const float* __restrict in, const float* __restrict W4f, const float* __restrict bias,
                  float* __restrict out, int H, int W) {
  constexpr int F = PB * OUT;
  const int Wp = W + 2;
  for (int y = 0; y < H; ++y)
    for (int x0 = 0; x0 < W; x0 += PB) {
      __m256 acc[F];
      for (int f = 0; f < F; ++f) acc[f] = _mm256_setzero_ps();
      for (int ky = 0; ky < 3; ++ky) {
        const float* r = in + ((int64_t)(y + ky) * Wp + x0) * 8;
        for (int kx = 0; kx < 3; ++kx) {
          __m256 w[OUT];
          for (int o = 0; o < OUT; ++o) w[o] = _mm256_loadu_ps(W4f + (o * 9 + ky * 3 + kx) * 8);
          for (int i = 0; i < PB; ++i) {
            const __m256 xv = _mm256_loadu_ps(r + (i + kx) * 8);
            for (int o = 0; o < OUT; ++o) acc[i * OUT + o] = _mm256_fmadd_ps(xv, w[o], acc[i * OUT + o]);
          }
        }
      }
      float* o = out + ((int64_t)y * W + x0) * OUT;
      for (int f = 0; f < F; f += 4) {
        const __m128 b = _mm_setr_ps(bias[f % OUT], bias[(f + 1) % OUT], bias[(f + 2) % OUT], bias[(f + 3) % OUT]);
        _mm_storeu_ps(o + f, _mm_add_ps(hsum4(acc[f], acc[f + 1], acc[f + 2], acc[f + 3]), b));
      }
    }
}

// Weight gradient of the 3x3 conv: G[(o * 9 + t) * C + c] += sum_p dO[p * OUT + o] * A[poff[p] + toff[t] + c],
// TG taps at a time (TG * OUT accumulators).
template <int OUT, int TG>
void conv4_wgrad_avx(const float* __restrict dO, const float* __restrict A, const GG& g, float* __restrict G, int C) {
  for (int t0 = 0; t0 < 9; t0 += TG) {
    for (int c0 = 0; c0 < C; c0 += 8) {
      __m256 acc[TG][OUT];
      for (int j = 0; j < TG; ++j)
        for (int o = 0; o < OUT; ++o) acc[j][o] = _mm256_setzero_ps();
      for (int p = 0; p < g.P; ++p) {
        const float* a = A + g.in_off[p] + c0;
        __m256 d[OUT];
        for (int o = 0; o < OUT; ++o) d[o] = _mm256_broadcast_ss(dO + (int64_t)p * OUT + o);
        for (int j = 0; j < TG; ++j) {
          const __m256 x = _mm256_loadu_ps(a + g.toff[t0 + j]);
          for (int o = 0; o < OUT; ++o) acc[j][o] = _mm256_fmadd_ps(x, d[o], acc[j][o]);
        }
      }
      for (int j = 0; j < TG; ++j)
        for (int o = 0; o < OUT; ++o) {
          float* q = G + (o * 9 + t0 + j) * C + c0;
          _mm256_storeu_ps(q, _mm256_add_ps(_mm256_loadu_ps(q), acc[j][o]));
        }
    }
  }
}
#endif

void conv4_fwd(const GG& g, const float* in, const float* W4f, const float* bias, float* out, int C, int OUT, int H,
               int W) {
#ifdef __AVX2__
  if (C == 8 && W % 8 == 0) {
    switch (OUT) {
      case 1: return conv4_fwd_c8<1, 8>(in, W4f, bias, out, H, W);
      case 2: return conv4_fwd_c8<2, 4>(in, W4f, bias, out, H, W);
      case 3: return conv4_fwd_c8<3, 4>(in, W4f, bias, out, H, W);
      case 4: return conv4_fwd_c8<4, 2>(in, W4f, bias, out, H, W);
      default: break;
    }
  }
  if (C % 8 == 0) {
    switch (OUT) {
      case 1: return conv4_fwd_avx<1, 8>(g, in, W4f, bias, out, C);
      case 2: return conv4_fwd_avx<2, 6>(g, in, W4f, bias, out, C);
      case 3: return conv4_fwd_avx<3, 4>(g, in, W4f, bias, out, C);
      case 4: return conv4_fwd_avx<4, 3>(g, in, W4f, bias, out, C);
      default: break;
    }
  }
#endif
  for (int q = 0; q < g.P; ++q)
    for (int o = 0; o < OUT; ++o) {
      float s = 0.f;
      for (int t = 0; t < 9; ++t) {
        const float* r = in + g.in_off[q] + g.toff[t];
        const float* w = W4f + (o * 9 + t) * C;
        for (int c = 0; c < C; ++c) s = std::fma(r[c], w[c], s);
      }
      out[(int64_t)q * OUT + o] = s + bias[o];
    }
}

void conv4_wgrad(const float* dO, const float* A, const GG& g, float* G, int C, int OUT) {
#ifdef __AVX2__
  if (C % 8 == 0) {
    switch (OUT) {
      case 1: return conv4_wgrad_avx<1, 9>(dO, A, g, G, C);
      case 2: return conv4_wgrad_avx<2, 3>(dO, A, g, G, C);
      case 3: return conv4_wgrad_avx<3, 3>(dO, A, g, G, C);
      case 4: return conv4_wgrad_avx<4, 3>(dO, A, g, G, C);
      default: break;
    }
  }
#endif
  for (int o = 0; o < OUT; ++o)
    for (int t = 0; t < 9; ++t)
      for (int c = 0; c < C; ++c) {
        float s = 0.f;
        for (int p = 0; p < g.P; ++p) s = std::fma(dO[(int64_t)p * OUT + o], A[g.in_off[p] + g.toff[t] + c], s);
        G[(o * 9 + t) * C + c] += s;
      }
}

// ---------------------------------------------------------------------------------------------
// Shapes, offset tables and packed weights of one call.
struct Plan {
  int H[4], W[4], C[4], OUT;                 // map l: H[l] x W[l] x C[l] (l = 0: the input)
  int64_t psz[4];                           // padded map sizes (H+2)(W+2)C
  GG fwd[3][4];                             // transposed conv l+1, phase ry*2+rx
  GG f4;                                    // final conv forward (in_off: window corner in A3p; out unused)
  GG bwd[3];                                // input gradient of transposed conv l+1 (stride-2 4x4 conv)
  GG b4;                                    // input gradient of the final conv
  std::vector<int> wa[3], wb[3];            // weight-gradient pixel offsets (A: the layer input, B: its dYp)
  std::vector<int> wtb[3];                  // weight-gradient tap offsets into dYp
  bool swap[3];                             // weight-gradient GEMM with A = dY, B = x ([co][ci] layout)
  std::vector<float> wf[3], wbk[3], w4f, w4b;  // packed weights
  const float* bias[4];
};

inline int64_t padded(int H, int W, int C) { return (int64_t)(H + 2) * (W + 2) * C; }
inline int pix(int y, int x, int Wp, int C) { return (y * Wp + x) * C; }  // offset of padded pixel (y, x)

void build_plan(Plan& pl, int H0, int W0, int C0, int OUT, const std::vector<at::Tensor>& w, bool backward) {
  for (int l = 0; l < 4; ++l) {
    pl.H[l] = H0 << l;
    pl.W[l] = W0 << l;
  }
  pl.C[0] = C0, pl.C[1] = C0, pl.C[2] = C0 / 2, pl.C[3] = C0 / 4, pl.OUT = OUT;
  for (int l = 0; l < 4; ++l) pl.psz[l] = padded(pl.H[l], pl.W[l], pl.C[l]);
  for (int l = 0; l < 3; ++l) {
    const int Hi = pl.H[l], Wi = pl.W[l], Ci = pl.C[l], Co = pl.C[l + 1], Wip = Wi + 2, Wop = 2 * Wi + 2;
    const float* wt = w[l].data_ptr<float>();  // [Ci][Co][4][4]
    auto W_ = [&](int ci, int co, int ky, int kx) { return wt[((ci * Co + co) * 4 + ky) * 4 + kx]; };
    pl.wf[l].resize(16 * (size_t)Ci * Co);
    for (int ry = 0; ry < 2; ++ry)
      for (int rx = 0; rx < 2; ++rx) {
        GG& g = pl.fwd[l][ry * 2 + rx];
        g.K = 2 * Ci, g.N = Co;  // one tap per kernel row a: (b, ci) are contiguous in Xp and in wf
        for (int m = 0; m < Hi; ++m)
          for (int n = 0; n < Wi; ++n) {
            g.in_off.push_back(pix(m + ry, n + rx, Wip, Ci));
            g.out_off.push_back(pix(2 * m + ry + 1, 2 * n + rx + 1, Wop, Co));
          }
        for (int a = 0; a < 2; ++a)
          for (int b = 0; b < 2; ++b) {
            if (b == 0) g.toff.push_back(pix(a, 0, Wip, Ci));
            float* d = pl.wf[l].data() + (size_t)((ry * 2 + rx) * 4 + a * 2 + b) * Ci * Co;
            for (int ci = 0; ci < Ci; ++ci)
              for (int co = 0; co < Co; ++co) d[ci * Co + co] = W_(ci, co, 3 - ry - 2 * a, 3 - rx - 2 * b);
          }
        g.finish();
      }
    if (!backward) continue;
    GG& g = pl.bwd[l];
    g.K = 4 * Co, g.N = Ci;  // one tap per kernel row ky: (kx, co) are contiguous in dYp and in wbk
    for (int iy = 0; iy < Hi; ++iy)
      for (int ix = 0; ix < Wi; ++ix) {
        g.in_off.push_back(pix(2 * iy, 2 * ix, Wop, Co));
        g.out_off.push_back(l == 0 ? (iy * Wi + ix) * Ci : pix(iy + 1, ix + 1, Wip, Ci));
        pl.wa[l].push_back(l == 0 ? (iy * Wi + ix) * Ci : pix(iy + 1, ix + 1, Wip, Ci));
        pl.wb[l].push_back(pix(2 * iy, 2 * ix, Wop, Co));
      }
    pl.wbk[l].resize(16 * (size_t)Ci * Co);
    for (int ky = 0; ky < 4; ++ky)
      for (int kx = 0; kx < 4; ++kx) {
        if (kx == 0) g.toff.push_back(pix(ky, 0, Wop, Co));
        pl.wtb[l].push_back(pix(ky, kx, Wop, Co));
        float* d = pl.wbk[l].data() + (size_t)(ky * 4 + kx) * Ci * Co;
        for (int co = 0; co < Co; ++co)
          for (int ci = 0; ci < Ci; ++ci) d[co * Ci + ci] = W_(ci, co, ky, kx);
      }
    g.finish();
    pl.swap[l] = Co % 16 != 0 && Ci % 16 == 0;
  }
  // Final 3x3 conv: W4 [OUT][C3][3][3].
  const int H3 = pl.H[3], W3 = pl.W[3], C3 = pl.C[3], W3p = W3 + 2;
  const float* w4 = w[3].data_ptr<float>();
  GG& f = pl.f4;
  f.K = C3, f.N = OUT;
  for (int y = 0; y < H3; ++y)
    for (int x = 0; x < W3; ++x) {
      f.in_off.push_back(pix(y, x, W3p, C3));
      f.out_off.push_back((y * W3 + x) * OUT);
    }
  for (int ky = 0; ky < 3; ++ky)
    for (int kx = 0; kx < 3; ++kx) f.toff.push_back(pix(ky, kx, W3p, C3));
  f.finish();
  pl.w4f.resize(9 * (size_t)C3 * OUT);
  for (int o = 0; o < OUT; ++o)
    for (int t = 0; t < 9; ++t)
      for (int c = 0; c < C3; ++c) pl.w4f[(o * 9 + t) * C3 + c] = w4[(o * C3 + c) * 9 + t];
  if (!backward) return;
  GG& g = pl.b4;  // dA3[u][v][c] = sum_{t', o} dOp[u + ky'][v + kx'][o] * W4[o][c][2 - ky'][2 - kx']
  g.K = 3 * OUT, g.N = C3;  // one tap per kernel row: (kx, o) are contiguous in dOp and in w4b
  for (int y = 0; y < H3; ++y)
    for (int x = 0; x < W3; ++x) {
      g.in_off.push_back(pix(y, x, W3p, OUT));
      g.out_off.push_back(pix(y + 1, x + 1, W3p, C3));
    }
  pl.w4b.resize(9 * (size_t)C3 * OUT);
  for (int ky = 0; ky < 3; ++ky)
    for (int kx = 0; kx < 3; ++kx) {
      if (kx == 0) g.toff.push_back(pix(ky, 0, W3p, OUT));
      for (int o = 0; o < OUT; ++o)
        for (int c = 0; c < C3; ++c)
          pl.w4b[((ky * 3 + kx) * OUT + o) * C3 + c] = w4[(o * C3 + c) * 9 + (2 - ky) * 3 + (2 - kx)];
    }
  g.finish();
}

// Zero the one-pixel border of a padded (H+2) x (W+2) x C map.
void zero_border(float* p, int H, int W, int C) {
  const int Wp = W + 2;
  std::memset(p, 0, sizeof(float) * Wp * C);
  std::memset(p + (int64_t)(H + 1) * Wp * C, 0, sizeof(float) * Wp * C);
  for (int y = 1; y <= H; ++y) {
    std::memset(p + (int64_t)y * Wp * C, 0, sizeof(float) * C);
    std::memset(p + ((int64_t)y * Wp + W + 1) * C, 0, sizeof(float) * C);
  }
}

// Copy an unpadded H x W x C map into the interior of a padded one.
void to_padded(const float* src, float* dst, int H, int W, int C) {
  for (int y = 0; y < H; ++y)
    std::memcpy(dst + ((int64_t)(y + 1) * (W + 2) + 1) * C, src + (int64_t)y * W * C, sizeof(float) * W * C);
}

// Per-channel sums over the interior of a padded map: s[c] += sum over pixels.
void bias_grad(const float* p, int H, int W, int C, float* s, float* tmp) {
  for (int c = 0; c < C; ++c) tmp[c] = 0.f;
  for (int y = 0; y < H; ++y) {
    const float* r = p + ((int64_t)(y + 1) * (W + 2) + 1) * C;
    for (int x = 0; x < W * C; x += C)
      for (int c = 0; c < C; ++c) tmp[c] += r[x + c];
  }
  for (int c = 0; c < C; ++c) s[c] += tmp[c];
}

void forward_sample(const Plan& pl, const float* x, float* A[4], float* y) {
  to_padded(x, A[0], pl.H[0], pl.W[0], pl.C[0]);
  for (int l = 0; l < 3; ++l) {
    const int64_t ws = (int64_t)4 * pl.C[l] * pl.C[l + 1];
    for (int ph = 0; ph < 4; ++ph) gg(pl.fwd[l][ph], A[l], pl.wf[l].data() + ph * ws, pl.bias[l], true, nullptr, A[l + 1]);
  }
  conv4_fwd(pl.f4, A[3], pl.w4f.data(), pl.bias[3], y, pl.C[3], pl.OUT, pl.H[3], pl.W[3]);
}

// Partial-gradient layout: per transposed conv l: G[16][K][N] then bias[Co]; then G4[OUT][9][C3], b4[OUT].
struct PartLayout {
  int64_t w[4], b[4], size;
  explicit PartLayout(const Plan& pl) {
    int64_t o = 0;
    for (int l = 0; l < 3; ++l) {
      w[l] = o, o += 16 * (int64_t)pl.C[l] * pl.C[l + 1];
      b[l] = o, o += pl.C[l + 1];
    }
    w[3] = o, o += 9 * (int64_t)pl.C[3] * pl.OUT;
    b[3] = o, o += pl.OUT;
    size = o;
  }
};

// Backward, one sample: accumulates into the chunk partial pp; writes dx when not null.
// A[1..3]: the saved padded ReLU outputs; x: the unpadded input sample; D[1..3]: padded
// gradient buffers (borders zero); dOp: padded output-gradient buffer (border zero).
void backward_sample(const Plan& pl, const PartLayout& lay, const float* dy, const float* x, const float* const A[4],
                     float* D[4], float* dOp, float* dx, float* pp, float* tmp) {
  const int H3 = pl.H[3], W3 = pl.W[3], C3 = pl.C[3], OUT = pl.OUT;
  to_padded(dy, dOp, H3, W3, OUT);
  bias_grad(dOp, H3, W3, OUT, pp + lay.b[3], tmp);
  conv4_wgrad(dy, A[3], pl.f4, pp + lay.w[3], C3, OUT);
  gg(pl.b4, dOp, pl.w4b.data(), nullptr, false, A[3], D[3]);
  for (int l = 2; l >= 0; --l) {
    const int Hi = pl.H[l], Wi = pl.W[l], Ci = pl.C[l], Co = pl.C[l + 1];
    const float* dY = D[l + 1];
    bias_grad(dY, pl.H[l + 1], pl.W[l + 1], Co, pp + lay.b[l], tmp);
    const float* X = l == 0 ? x : A[l];
    const int P = Hi * Wi;
    float* G = pp + lay.w[l];
    for (int t = 0; t < 16; ++t) {
      float* Gt = G + (int64_t)t * Ci * Co;
      if (pl.swap[l])
        at_gemm(dY + pl.wtb[l][t], pl.wb[l].data(), X, pl.wa[l].data(), P, Co, Ci, Gt, tmp);
      else
        at_gemm(X, pl.wa[l].data(), dY + pl.wtb[l][t], pl.wb[l].data(), P, Ci, Co, Gt, tmp);
    }
    if (l > 0)
      gg(pl.bwd[l], dY, pl.wbk[l].data(), nullptr, false, A[l], D[l]);
    else if (dx)
      gg(pl.bwd[0], dY, pl.wbk[0].data(), nullptr, false, nullptr, dx);
  }
}

void check_act(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
  TORCH_CHECK(t.dim() == 4, name, " must be 4-D [N, C, H, W]");
  TORCH_CHECK(t.is_contiguous(at::MemoryFormat::ChannelsLast), name, " must be channels_last contiguous");
}

// Contiguous (NCHW-ordered) copies of the weights, shapes checked against c and out.
std::vector<at::Tensor> check_weights(const std::vector<at::Tensor>& w, int64_t C0, int64_t* out) {
  TORCH_CHECK(w.size() == 4, "expected 4 weights");
  TORCH_CHECK(C0 % 4 == 0 && C0 > 0, "the channel count must be divisible by 4");
  for (const auto& t : w)
    TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == at::kFloat && t.dim() == 4,
                "weights must be 4-D float32 CPU tensors");
  *out = w[3].size(0);
  TORCH_CHECK(w[0].sizes() == at::IntArrayRef({C0, C0, 4, 4}) && w[1].sizes() == at::IntArrayRef({C0, C0 / 2, 4, 4}) &&
                  w[2].sizes() == at::IntArrayRef({C0 / 2, C0 / 4, 4, 4}) &&
                  w[3].sizes() == at::IntArrayRef({*out, C0 / 4, 3, 3}) && *out > 0,
              "weight shapes do not match the decoder");
  std::vector<at::Tensor> r;
  for (const auto& t : w) r.push_back(t.contiguous());
  return r;
}

}  // namespace

// Returns (y, a1, a2, a3): a1..a3 (the padded ReLU outputs, [B, (H_l + 2) * (W_l + 2) * C_l]) are
// empty unless save is true.
std::vector<at::Tensor> decoder_forward(at::Tensor x, std::vector<at::Tensor> weights,
                                           std::vector<at::Tensor> biases, bool save) {
  check_act(x, "x");
  const int64_t B = x.size(0), C0 = x.size(1), H0 = x.size(2), W0 = x.size(3);
  int64_t OUT = 0;
  const auto w = check_weights(weights, C0, &OUT);
  TORCH_CHECK(biases.size() == 4, "expected 4 biases");
  std::vector<at::Tensor> b;
  const int64_t bn[4] = {C0, C0 / 2, C0 / 4, OUT};
  for (int l = 0; l < 4; ++l) {
    TORCH_CHECK(biases[l].device().is_cpu() && biases[l].scalar_type() == at::kFloat && biases[l].numel() == bn[l],
                "bias shapes do not match the decoder");
    b.push_back(biases[l].contiguous());
  }
  Plan pl;
  build_plan(pl, (int)H0, (int)W0, (int)C0, (int)OUT, w, false);
  for (int l = 0; l < 4; ++l) pl.bias[l] = b[l].data_ptr<float>();
  auto opts = x.options();
  auto y = at::empty({B, OUT, H0 * 8, W0 * 8}, opts.memory_format(at::MemoryFormat::ChannelsLast));
  std::vector<at::Tensor> saved(3);
  for (int l = 0; l < 3; ++l) saved[l] = save ? at::empty({B, pl.psz[l + 1]}, opts) : at::Tensor();
  const float* xp = x.data_ptr<float>();
  float* yp = y.data_ptr<float>();
  const int64_t xs = H0 * W0 * C0, ys = pl.H[3] * pl.W[3] * OUT;
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> buf[4];
    float* A[4];
    for (int l = 0; l < 4; ++l) {
      if (l == 0 || !save) {
        buf[l].assign(pl.psz[l], 0.f);  // borders stay zero
        A[l] = buf[l].data();
      }
    }
    for (int64_t s = b0; s < b1; ++s) {
      if (save)
        for (int l = 1; l < 4; ++l) {
          A[l] = saved[l - 1].data_ptr<float>() + s * pl.psz[l];
          zero_border(A[l], pl.H[l], pl.W[l], pl.C[l]);
        }
      forward_sample(pl, xp + s * xs, A, yp + s * ys);
    }
  });
  return {y, saved[0], saved[1], saved[2]};
}

// Returns (dx or undefined, dW1, db1, dW2, db2, dW3, db3, dW4, db4).
std::vector<at::Tensor> decoder_backward(at::Tensor dy, at::Tensor x, at::Tensor a1, at::Tensor a2,
                                            at::Tensor a3, std::vector<at::Tensor> weights, bool need_dx) {
  check_act(dy, "grad_output");
  check_act(x, "x");
  const int64_t B = x.size(0), C0 = x.size(1), H0 = x.size(2), W0 = x.size(3);
  int64_t OUT = 0;
  const auto w = check_weights(weights, C0, &OUT);
  TORCH_CHECK(dy.size(0) == B && dy.size(1) == OUT && dy.size(2) == 8 * H0 && dy.size(3) == 8 * W0,
              "grad_output shape does not match the decoder output");
  Plan pl;
  build_plan(pl, (int)H0, (int)W0, (int)C0, (int)OUT, w, true);
  const at::Tensor* sv[3] = {&a1, &a2, &a3};
  for (int l = 0; l < 3; ++l)
    TORCH_CHECK(sv[l]->is_contiguous() && sv[l]->scalar_type() == at::kFloat && sv[l]->numel() == B * pl.psz[l + 1],
                "bad saved activations");
  const PartLayout lay(pl);
  auto opts = x.options();
  at::Tensor dx = need_dx ? at::empty({B, C0, H0, W0}, opts.memory_format(at::MemoryFormat::ChannelsLast))
                             : at::Tensor();
  const int64_t nchunks = (B + kChunk - 1) / kChunk;
  // Uninitialised: every chunk zeroes its own partial.
  std::unique_ptr<float[]> part(new float[std::max<int64_t>(nchunks, 1) * lay.size]);
  const float* dyp = dy.data_ptr<float>();
  const float* xp = x.data_ptr<float>();
  const float* ap[3] = {a1.data_ptr<float>(), a2.data_ptr<float>(), a3.data_ptr<float>()};
  float* dxp = need_dx ? dx.data_ptr<float>() : nullptr;
  const int64_t xs = H0 * W0 * C0, ys = pl.H[3] * pl.W[3] * OUT;
  at::parallel_for(0, nchunks, 1, [&](int64_t c0, int64_t c1) {
    std::vector<float> dbuf[4], dop(padded(pl.H[3], pl.W[3], (int)OUT), 0.f);
    float* D[4] = {nullptr, nullptr, nullptr, nullptr};
    for (int l = 1; l < 4; ++l) {
      dbuf[l].assign(pl.psz[l], 0.f);  // borders stay zero
      D[l] = dbuf[l].data();
    }
    std::vector<float> tmp(std::max<int64_t>(C0, OUT));
    for (int64_t ch = c0; ch < c1; ++ch) {
      float* pp = part.get() + ch * lay.size;
      std::memset(pp, 0, sizeof(float) * lay.size);
      const int64_t e = std::min(B, (ch + 1) * kChunk);
      for (int64_t s = ch * kChunk; s < e; ++s) {
        const float* A[4] = {nullptr, ap[0] + s * pl.psz[1], ap[1] + s * pl.psz[2], ap[2] + s * pl.psz[3]};
        backward_sample(pl, lay, dyp + s * ys, xp + s * xs, A, D, dop.data(), dxp ? dxp + s * xs : nullptr, pp,
                        tmp.data());
      }
    }
  });
  // Sum the chunk partials in chunk order for every element (threads split the elements, never
  // a sum): the result does not depend on the number of threads.
  std::vector<float> total(lay.size, 0.f);
  at::parallel_for(0, lay.size, 2048, [&](int64_t i0, int64_t i1) {
    float* t = total.data();
    for (int64_t ch = 0; ch < nchunks; ++ch) {
      const float* p = part.get() + ch * lay.size;
      for (int64_t i = i0; i < i1; ++i) t[i] += p[i];
    }
  });
  std::vector<at::Tensor> r{dx};
  for (int l = 0; l < 3; ++l) {
    const int Ci = pl.C[l], Co = pl.C[l + 1];
    auto gw = at::empty({Ci, Co, 4, 4}, opts);
    float* q = gw.data_ptr<float>();
    const float* G = total.data() + lay.w[l];
    for (int t = 0; t < 16; ++t)
      for (int ci = 0; ci < Ci; ++ci)
        for (int co = 0; co < Co; ++co)
          q[(ci * Co + co) * 16 + t] = pl.swap[l] ? G[(t * Co + co) * Ci + ci] : G[(t * Ci + ci) * Co + co];
    auto gb = at::empty({Co}, opts);
    std::memcpy(gb.data_ptr<float>(), total.data() + lay.b[l], sizeof(float) * Co);
    r.push_back(gw);
    r.push_back(gb);
  }
  const int C3 = pl.C[3];
  auto gw4 = at::empty({OUT, C3, 3, 3}, opts);
  float* q = gw4.data_ptr<float>();
  const float* G4 = total.data() + lay.w[3];
  for (int o = 0; o < OUT; ++o)
    for (int t = 0; t < 9; ++t)
      for (int c = 0; c < C3; ++c) q[(o * C3 + c) * 9 + t] = G4[(o * 9 + t) * C3 + c];
  auto gb4 = at::empty({OUT}, opts);
  std::memcpy(gb4.data_ptr<float>(), total.data() + lay.b[3], sizeof(float) * OUT);
  r.push_back(gw4);
  r.push_back(gb4);
  return r;
}
