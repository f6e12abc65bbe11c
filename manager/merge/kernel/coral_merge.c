/* CORAL fused restore-and-merge kernel: W[i, :] = cast(W0[i, :] + scale * (L[i, :] @ R)).
 *
 * manager.merge.kernel builds this file for the machine's architecture only (no -march): each
 * SIMD path is compiled with its own target attribute and chosen at run time from CPUID
 * (x86-64) or the architecture (aarch64), so one library runs on every CPU of its architecture:
 *
 *   ISA_AVX2    x86-64 AVX2 + FMA + F16C (Haswell, Zen 1-3 and later)
 *   ISA_AVX512  x86-64 AVX-512 F/BW/VL/DQ (Skylake-SP, Zen 4 and later)
 *   ISA_BF16    with AVX512-BF16: one-instruction bf16 rounding on the AVX-512 paths
 *   ISA_AMX     AMX-TILE + AMX-BF16: bf16-exact factors on tiles (Sapphire Rapids and later)
 *   ISA_NEON    aarch64 Advanced SIMD (every ARMv8-A CPU)
 *
 * Every path computes B @ A in float32 and rounds once into the weight's dtype (to nearest
 * even, as torch does). The AVX2 and NEON paths share one operation order and so give the same
 * bits: d = 0; d = fma(L'[i, k], R[k, j], d) for k = 0 .. r-1; W = cast(d + W0),
 * where the caller folds the scale into L' = scale * L (the job's scale is not read there) and
 * packs R in panels of 16 columns, R'[p][k][0..15] = R[k, 16p .. 16p+15], zero padded (AVX2 with
 * bf16 weights: the even columns of the panel first, then the odd ones). The AVX-512 and AMX
 * paths take R as [r, n] (AMX: bf16 VNNI pairs) and L unscaled: W = cast(fma(sum_k L R, scale, W0)).
 *
 * F_CHECK asks the AVX2 and NEON paths to flag non-finite results (|x| at or above the dtype's
 * overflow threshold before the cast, or NaN); the caller leaves it off when a bound proves that
 * no result can overflow (the AVX-512 paths always check: a mask test costs them nothing).
 * F_NT asks for streaming stores (switches too large for the cache). Each call runs with the
 * default floating-point environment (round to nearest, no flush-to-zero), whatever the caller
 * set (torch.set_flush_denormal), and restores the caller's afterwards.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
  void* w; const void* w0; const void* l; const void* R;
  int64_t m0, m1, n, r;
  float scale; int32_t dtype; int32_t flags; int32_t nonfinite;
} coral_job;

enum { F_AMX = 1, F_NT = 2, F_CHECK = 4 };
enum { ISA_AVX2 = 1, ISA_AVX512 = 2, ISA_BF16 = 4, ISA_AMX = 8, ISA_NEON = 16 };
#define PANEL 16

int coral_abi(void) { return 2; }
int coral_panel(void) { return PANEL; }

/* |x| >= limit (before the cast) becomes Inf: fp32 Inf itself; bf16 0x7F7F8000 (rounds up to
 * Inf); fp16 65520 (half-way between 65504 and 65536, rounds to the even Inf). */
static inline float limit_of(int dt) {
  const uint32_t u = dt == 0 ? 0x7F800000u : dt == 1 ? 0x7F7F8000u : 0x477FF000u;
  float f; memcpy(&f, &u, 4); return f;
}

/* The panel paths run tiles of a few rows x 16 columns; the last columns run the same tile on a
 * zero-padded scratch copy (R' is zero there, so those results are 0 and never flagged), so
 * every element sees the same operations wherever it lies, whatever the split into jobs. */
typedef struct {
  char* w; const char* w0; const float* l; const float* R;
  int64_t es, rb, full; /* element size, row bytes, whole panels per row */
  size_t tail;          /* bytes per row in the last, partial panel (0: none) */
} rowblock;

static inline rowblock rowblock_at(const coral_job* J, int64_t i, int64_t r, int dt) {
  rowblock b;
  b.es = dt == 0 ? 4 : 2; b.rb = J->n * b.es; b.full = J->n / PANEL;
  b.tail = (size_t)((J->n - b.full * PANEL) * b.es);
  b.w = (char*)J->w + i * b.rb; b.w0 = (const char*)J->w0 + i * b.rb;
  b.l = (const float*)J->l + i * r; b.R = (const float*)J->R;
  return b;
}
/* the partial panel's pristine values of `rows` rows into a zeroed scratch (rows of PANEL * 4 bytes), and its results back */
static inline void tail_in(char* in, size_t bytes, const rowblock* b, int rows) {
  memset(in, 0, bytes);
  for (int a = 0; a < rows; a++) memcpy(in + a * PANEL * 4, b->w0 + a * b->rb + b->full * PANEL * b->es, b->tail);
}
static inline void tail_out(const char* out, const rowblock* b, int rows) {
  for (int a = 0; a < rows; a++) memcpy(b->w + a * b->rb + b->full * PANEL * b->es, out + a * PANEL * 4, b->tail);
}

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
/* ============================================================================ x86-64 */
#include <cpuid.h>
#include <immintrin.h>
#if defined(__linux__)
#include <unistd.h>
#include <sys/syscall.h>
#endif

static uint64_t xgetbv0(void) { uint32_t a, d; __asm__ volatile("xgetbv" : "=a"(a), "=d"(d) : "c"(0)); return ((uint64_t)d << 32) | a; }

int coral_isas(void) {
  unsigned a, b, c, d;
  if (!__get_cpuid(1, &a, &b, &c, &d)) return 0;
  const int fma = (c >> 12) & 1, osxsave = (c >> 27) & 1, avx = (c >> 28) & 1, f16c = (c >> 29) & 1;
  if (!osxsave || !avx || __get_cpuid_max(0, 0) < 7) return 0;
  const uint64_t xcr0 = xgetbv0();
  if ((xcr0 & 6) != 6) return 0; /* the OS saves SSE and AVX state */
  __cpuid_count(7, 0, a, b, c, d);
  const unsigned leaves = a;
  const int avx2 = (b >> 5) & 1, f = (b >> 16) & 1, dq = (b >> 17) & 1, bw = (b >> 30) & 1, vl = (b >> 31) & 1;
  const int amx_bf16 = (d >> 22) & 1, amx_tile = (d >> 24) & 1;
  int isas = 0;
  if (avx2 && fma && f16c) isas |= ISA_AVX2;
  if ((isas & ISA_AVX2) && f && dq && bw && vl && (xcr0 & 0xE0) == 0xE0) { /* the OS saves opmask and ZMM state */
    isas |= ISA_AVX512;
    if (leaves >= 1) { __cpuid_count(7, 1, a, b, c, d); if ((a >> 5) & 1) isas |= ISA_BF16; }
#if defined(__linux__)
    if (amx_tile && amx_bf16 && ((xcr0 >> 17) & 3) == 3) isas |= ISA_AMX;
#endif
  }
  return isas;
}

/* ---------------------------------------------------------------- AVX2 panel path
 * Tiles of up to 6 rows x 16 columns: 12 accumulators, 2 loads of R' and 6 broadcasts of L' per
 * k. For bf16 weights R' holds each panel's even columns in its first 8 lanes and the odd ones
 * in the last 8, so that a row of 16 bf16 values loads as one 32-byte word (the even values
 * are its low halves) and stores as one blend. */
#define A2 static inline __attribute__((always_inline, target("avx2,fma,f16c")))
#define A2_ROWS 6

A2 __m256 a2_ld(const char* p, int dt) { /* 8 values, fp32 or fp16 */
  if (dt == 0) return _mm256_loadu_ps((const float*)p);
  return _mm256_cvtph_ps(_mm_loadu_si128((const __m128i*)p));
}
/* f rounded to bf16 (to nearest even, torch's integer rule) in the high half of each lane */
A2 __m256i a2_bf16(__m256 f) {
  const __m256i u = _mm256_castps_si256(f);
  const __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(u, 16), _mm256_set1_epi32(1));
  return _mm256_add_epi32(_mm256_add_epi32(u, _mm256_set1_epi32(0x7FFF)), lsb);
}
A2 __m256 a2_bad(__m256 bad, __m256 f, __m256 lim) { /* |f| >= lim or NaN */
  const __m256 mag = _mm256_and_ps(f, _mm256_castsi256_ps(_mm256_set1_epi32(0x7FFFFFFF)));
  return _mm256_or_ps(bad, _mm256_cmp_ps(mag, lim, _CMP_NLT_UQ));
}

/* rows x 16: w/w0 point at the tile's first element, ws/w0s are row strides in bytes, l at L' row 0 */
A2 void a2_tile(const int rows, char* w, int64_t ws, const char* w0, int64_t w0s, const float* l, const int64_t r,
                const float* rp, int dt, int nt, int chk, __m256 lim, __m256* bad) {
  __m256 c0[A2_ROWS], c1[A2_ROWS];
  for (int a = 0; a < rows; a++) { c0[a] = _mm256_setzero_ps(); c1[a] = _mm256_setzero_ps(); }
  for (int64_t k = 0; k < r; k++) {
    const __m256 r0 = _mm256_loadu_ps(rp + k * PANEL), r1 = _mm256_loadu_ps(rp + k * PANEL + 8);
    for (int a = 0; a < rows; a++) {
      const __m256 b = _mm256_broadcast_ss(l + a * r + k);
      c0[a] = _mm256_fmadd_ps(b, r0, c0[a]);
      c1[a] = _mm256_fmadd_ps(b, r1, c1[a]);
    }
  }
  if (dt == 1) {
    for (int a = 0; a < rows; a++) { /* even columns are the low halves of the 32-bit words, odd ones the high halves */
      const __m256i v = _mm256_loadu_si256((const __m256i*)(w0 + a * w0s));
      c0[a] = _mm256_add_ps(c0[a], _mm256_castsi256_ps(_mm256_slli_epi32(v, 16)));
      c1[a] = _mm256_add_ps(c1[a], _mm256_castsi256_ps(_mm256_and_si256(v, _mm256_set1_epi32((int)0xFFFF0000u))));
    }
  } else {
    const int64_t es = dt == 0 ? 4 : 2;
    for (int a = 0; a < rows; a++) {
      c0[a] = _mm256_add_ps(c0[a], a2_ld(w0 + a * w0s, dt));
      c1[a] = _mm256_add_ps(c1[a], a2_ld(w0 + a * w0s + 8 * es, dt));
    }
  }
  if (chk) for (int a = 0; a < rows; a++) { *bad = a2_bad(*bad, c0[a], lim); *bad = a2_bad(*bad, c1[a], lim); }
  for (int a = 0; a < rows; a++) {
    char* p = w + a * ws;
    if (dt == 0) {
      if (nt) { _mm256_stream_ps((float*)p, c0[a]); _mm256_stream_ps((float*)p + 8, c1[a]); }
      else { _mm256_storeu_ps((float*)p, c0[a]); _mm256_storeu_ps((float*)p + 8, c1[a]); }
      continue;
    }
    __m256i h;
    if (dt == 1) h = _mm256_blend_epi16(_mm256_srli_epi32(a2_bf16(c0[a]), 16), a2_bf16(c1[a]), 0xAA);
    else h = _mm256_set_m128i(_mm256_cvtps_ph(c1[a], _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC),
                              _mm256_cvtps_ph(c0[a], _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC));
    if (nt) _mm256_stream_si256((__m256i*)p, h); else _mm256_storeu_si256((__m256i*)p, h);
  }
}

/* `rows` rows from row i on, every column. While it runs, the next `ahead` rows (the next row
 * block, contiguous with this one) are prefetched a few lines per tile: the pristine values for
 * reading and the weights for writing. Six row streams leave the hardware prefetcher short, and
 * a weight line written cold stalls on its read for ownership; on Zen 3 this cut the bf16
 * switch by about a tenth (69 to 62 ms for the 0.8B benchmark's targets), where prefetching
 * within the rows, 256-1024 bytes ahead, did not help. */
A2 void a2_block(const coral_job* J, const int rows, int64_t i, const int64_t r, const int dt, int64_t ahead, int nt,
                 int chk, __m256 lim, __m256* bad) {
  const rowblock b = rowblock_at(J, i, r, dt);
  const char* next0 = b.w0 + rows * b.rb;
  const char* next = b.w + rows * b.rb;
  const int64_t lines = ahead * b.rb / 64;
  int64_t q = 0;
  for (int64_t p = 0; p < b.full; p++) {
    for (const int64_t upto = (p + 1) * lines / b.full; q < upto; q++) {
      _mm_prefetch(next0 + q * 64, _MM_HINT_T0);
      __builtin_prefetch(next + q * 64, 1, 3);
    }
    a2_tile(rows, b.w + p * PANEL * b.es, b.rb, b.w0 + p * PANEL * b.es, b.rb, b.l, r, b.R + p * r * PANEL, dt, nt, chk, lim, bad);
  }
  if (b.tail) {
    char in[A2_ROWS][PANEL * 4] __attribute__((aligned(32))), out[A2_ROWS][PANEL * 4] __attribute__((aligned(32)));
    tail_in(in[0], sizeof in, &b, rows);
    a2_tile(rows, out[0], PANEL * 4, in[0], PANEL * 4, b.l, r, b.R + b.full * r * PANEL, dt, 0, chk, lim, bad);
    tail_out(out[0], &b, rows);
  }
}

A2 int a2_rank(const coral_job* J, const int64_t r, const int dt) {
  const int64_t es = dt == 0 ? 4 : 2;
  /* streaming stores need 32-byte aligned rows */
  const int nt = (J->flags & F_NT) && ((uintptr_t)J->w % 32) == 0 && ((J->n * es) % 32) == 0;
  const int chk = (J->flags & F_CHECK) != 0;
  const __m256 lim = _mm256_set1_ps(limit_of(dt));
  __m256 bad = _mm256_setzero_ps();
  int64_t i = J->m0;
#define A2_AHEAD(rows) (J->m1 - i - (rows) < A2_ROWS ? J->m1 - i - (rows) : A2_ROWS) /* prefetch within this job's rows only */
  for (; i + 6 <= J->m1; i += 6) a2_block(J, 6, i, r, dt, A2_AHEAD(6), nt, chk, lim, &bad);
  if (i + 4 <= J->m1) { a2_block(J, 4, i, r, dt, A2_AHEAD(4), nt, chk, lim, &bad); i += 4; }
  if (i + 2 <= J->m1) { a2_block(J, 2, i, r, dt, A2_AHEAD(2), nt, chk, lim, &bad); i += 2; }
  if (i < J->m1) a2_block(J, 1, i, r, dt, 0, nt, chk, lim, &bad);
#undef A2_AHEAD
  return _mm256_movemask_ps(bad) != 0;
}

/* each dtype gets its own copy of the path (its loads, rounding and stores chosen at compile
 * time), and the common ranks a loop of known length; any other rank runs the general loop */
#define A2_RANKS(dt) \
  switch (J->r) { \
    case 8: return a2_rank(J, 8, dt); \
    case 16: return a2_rank(J, 16, dt); \
    case 32: return a2_rank(J, 32, dt); \
    case 64: return a2_rank(J, 64, dt); \
    default: return a2_rank(J, J->r, dt); \
  }
__attribute__((target("avx2,fma,f16c"))) static int merge_avx2(const coral_job* J) {
  if (J->dtype == 0) A2_RANKS(0)
  if (J->dtype == 1) A2_RANKS(1)
  A2_RANKS(2)
}

/* ---------------------------------------------------------------- AVX-512 paths */
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,f16c"))), apply_to = function)
#else
#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,f16c")
#endif

/* ------------------------------------------ conversions (exactly torch's rounding) */
static inline float ld1(const void* p, int64_t i, int dt) {
  if (dt == 0) return ((const float*)p)[i];
  if (dt == 1) { uint32_t u = (uint32_t)((const uint16_t*)p)[i] << 16; float f; memcpy(&f, &u, 4); return f; }
  return _cvtsh_ss(((const uint16_t*)p)[i]);
}
static inline int st1(void* p, int64_t i, float f, int dt) {
  if (dt == 0) { ((float*)p)[i] = f; uint32_t u; memcpy(&u, &f, 4); return (u & 0x7F800000u) == 0x7F800000u; }
  if (dt == 1) { uint32_t u; memcpy(&u, &f, 4); uint16_t h;
    if ((u & 0x7FFFFFFFu) > 0x7F800000u) h = 0x7FC0; else h = (uint16_t)((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
    ((uint16_t*)p)[i] = h; return (h & 0x7F80) == 0x7F80; }
  uint16_t h = _cvtss_sh(f, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); ((uint16_t*)p)[i] = h; return (h & 0x7C00) == 0x7C00;
}
static inline __m512 ldv(const void* p, int dt) {
  if (dt == 0) return _mm512_loadu_ps(p);
  if (dt == 1) return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i*)p)), 16));
  return _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i*)p));
}
/* stores 16 values, returns a mask of the lanes that are NaN or Inf after the cast; `fast` (a
 * constant: the caller is compiled twice) rounds bf16 with AVX512-BF16's one instruction */
static inline __attribute__((always_inline)) __mmask16 stv(void* p, __m512 f, int dt, int nt, const int fast) {
  if (dt == 0) { if (nt) _mm512_stream_ps((float*)p, f); else _mm512_storeu_ps(p, f); return _mm512_fpclass_ps_mask(f, 0x99); }
  __m256i h;
  if (dt == 1) {
    __mmask16 odd = 0xFFFF;
    h = _mm256_setzero_si256();
    if (fast) {
      /* vcvtneps2bf16 rounds to nearest even; it flushes denormals and quiets NaN unlike torch,
       * so those (rare) lanes are redone with torch's integer rounding below. Written as asm so
       * that the library builds without -mavx512bf16; it only runs where CPUID reports BF16. */
      __asm__ volatile("vcvtneps2bf16 %1, %0" : "=v"(h) : "v"(f));
      odd = _mm512_fpclass_ps_mask(f, 0x20 | 0x01 | 0x80);
    }
    if (__builtin_expect(odd != 0, 0)) {
      __m512i u = _mm512_castps_si512(f);
      __m512i rnd = _mm512_srli_epi32(_mm512_add_epi32(_mm512_add_epi32(u, _mm512_set1_epi32(0x7FFF)),
                                                       _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1))), 16);
      rnd = _mm512_mask_mov_epi32(rnd, _mm512_cmp_ps_mask(f, f, _CMP_UNORD_Q), _mm512_set1_epi32(0x7FC0));
      h = _mm256_mask_mov_epi16(h, odd, _mm512_cvtepi32_epi16(rnd));
    }
    if (nt) _mm256_stream_si256((__m256i*)p, h); else _mm256_storeu_si256((__m256i*)p, h);
    return _mm256_cmpeq_epi16_mask(_mm256_and_si256(h, _mm256_set1_epi16(0x7F80)), _mm256_set1_epi16(0x7F80));
  }
  h = _mm512_cvtps_ph(f, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  if (nt) _mm256_stream_si256((__m256i*)p, h); else _mm256_storeu_si256((__m256i*)p, h);
  return _mm256_cmpeq_epi16_mask(_mm256_and_si256(h, _mm256_set1_epi16(0x7C00)), _mm256_set1_epi16(0x7C00));
}

/* ------------------------------------------ FMA path: L fp32 [M, r], R fp32 [r, n] */
#define RB 4
static inline __attribute__((always_inline)) int merge_fma512(coral_job* J, const int fast) {
  const int dt = J->dtype; const int64_t es = dt == 0 ? 4 : 2, n = J->n, r = J->r;
  const float* L = (const float*)J->l; const float* R = (const float*)J->R;
  const float s = J->scale; const __m512 sv = _mm512_set1_ps(s);
  int bad = 0;
  float* lpad = (float*)calloc((size_t)(RB * r), sizeof(float));
  if (!lpad) return -3;
  for (int64_t i = J->m0; i < J->m1; i += RB) {
    const int rows = (int)((J->m1 - i) < RB ? (J->m1 - i) : RB);
    const float* l = L + i * r;
    if (rows < RB) { memset(lpad, 0, (size_t)(RB * r) * 4); memcpy(lpad, l, (size_t)(rows * r) * 4); l = lpad; }
    char* w = (char*)J->w + i * n * es; const char* w0 = (const char*)J->w0 + i * n * es;
    const int nt = (J->flags & F_NT) && ((uintptr_t)w % 64) == 0 && ((n * es) % 64) == 0;
    int64_t j0 = 0;
    __mmask16 m = 0;
    for (; j0 + 64 <= n; j0 += 64) {
      __m512 c[RB][4];
      for (int a = 0; a < RB; a++) for (int v = 0; v < 4; v++) c[a][v] = _mm512_setzero_ps();
      const float* Rk = R + j0;
      for (int64_t k = 0; k < r; k++, Rk += n) {
        const __m512 r0 = _mm512_loadu_ps(Rk), r1 = _mm512_loadu_ps(Rk + 16), r2 = _mm512_loadu_ps(Rk + 32), r3 = _mm512_loadu_ps(Rk + 48);
        for (int a = 0; a < RB; a++) {
          const __m512 b = _mm512_set1_ps(l[a * r + k]);
          c[a][0] = _mm512_fmadd_ps(b, r0, c[a][0]); c[a][1] = _mm512_fmadd_ps(b, r1, c[a][1]);
          c[a][2] = _mm512_fmadd_ps(b, r2, c[a][2]); c[a][3] = _mm512_fmadd_ps(b, r3, c[a][3]);
        }
      }
      for (int a = 0; a < rows; a++) for (int v = 0; v < 4; v++) {
        const int64_t off = (a * n + j0 + 16 * v) * es;
        m |= stv(w + off, _mm512_fmadd_ps(c[a][v], sv, ldv(w0 + off, dt)), dt, nt, fast);
      }
    }
    for (int a = 0; a < rows; a++) for (int64_t j = j0; j < n; j++) {
      float t = 0.f;
      for (int64_t k = 0; k < r; k++) t = __builtin_fmaf(l[a * r + k], R[k * n + j], t);
      bad |= st1(w + a * n * es, j, __builtin_fmaf(t, s, ld1(w0 + a * n * es, j, dt)), dt);
    }
    bad |= m != 0;
  }
  free(lpad);
  return bad;
}

static int merge_avx512(coral_job* J) { return merge_fma512(J, 0); }
static int merge_avx512_bf16(coral_job* J) { return merge_fma512(J, 1); }

#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif

#if defined(__linux__)
/* ---------------------------------------------------------------- AMX */
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("amx-tile,amx-bf16,avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,f16c"))), apply_to = function)
#else
#pragma GCC push_options
#pragma GCC target("amx-tile,amx-bf16,avx512f,avx512bw,avx512vl,avx512dq,avx2,fma,f16c")
#endif
/* ---------------------------------------------------------------- AMX path: L bf16 [M, kp], R bf16 VNNI [kp/2, n, 2]
 * Products of bf16 values are exact in fp32 and TDPBF16PS accumulates in fp32, so this is the
 * fp32 product of the (bf16-exact) factors; denormal products are flushed to zero. */
typedef struct { uint8_t palette, start; uint8_t res[14]; uint16_t colsb[16]; uint8_t rows[16]; } tilecfg;
static int amx_ok = 0;
int coral_amx_init(void) {
  if (amx_ok) return 0;
  /* ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA: Linux asks each process to opt in to AMX state. */
  if (syscall(SYS_arch_prctl, 0x1023, 18) != 0) return -1;
  amx_ok = 1; return 0;
}
static void amx_config(int rows, int kc) {
  tilecfg c; memset(&c, 0, sizeof c); c.palette = 1;
  for (int q = 0; q < 4; q++) { c.colsb[q] = 64; c.rows[q] = (uint8_t)rows; }
  c.colsb[4] = (uint16_t)(kc * 2); c.rows[4] = (uint8_t)rows;
  for (int q = 5; q < 8; q++) { c.colsb[q] = 64; c.rows[q] = (uint8_t)(kc / 2); }
  _tile_loadconfig(&c);
}
static inline float vnni_at(const uint16_t* R, int64_t n, int64_t k, int64_t j) {
  uint32_t u = (uint32_t)R[((k / 2) * n + j) * 2 + (k & 1)] << 16; float f; memcpy(&f, &u, 4); return f;
}
static inline float bf_at(const uint16_t* L, int64_t i) { uint32_t u = (uint32_t)L[i] << 16; float f; memcpy(&f, &u, 4); return f; }

/* 64 columns per panel: 4 tiles of 16; prefetch the pristine rows 512 bytes ahead (the 16 row
 * streams are too many for the hardware prefetcher alone). */
#define CW 64
#define PFD 512
static inline __attribute__((always_inline)) int merge_amx(coral_job* J, const int fast) {
  const int dt = J->dtype; const int64_t es = dt == 0 ? 4 : 2, n = J->n, kp = J->r;
  const uint16_t* L = (const uint16_t*)J->l; const uint16_t* R = (const uint16_t*)J->R;
  float C[16 * CW] __attribute__((aligned(64)));
  int cfg_rows = -1; int bad = 0;
  /* streaming stores need aligned rows: a 64-byte aligned base and rows a multiple of 64 bytes */
  const int nt = (J->flags & F_NT) && ((uintptr_t)J->w % 64) == 0 && ((n * es) % 64) == 0;
  const __m512 sv = _mm512_set1_ps(J->scale);
  const int64_t kc = kp < 32 ? kp : 32;
  for (int64_t i = J->m0; i < J->m1; i += 16) {
    const int rows = (int)((J->m1 - i) < 16 ? (J->m1 - i) : 16);
    if (cfg_rows != rows) { amx_config(rows, (int)kc); cfg_rows = rows; }
    const int64_t full = (n / CW) * CW;
    for (int64_t j0 = 0; j0 < full; j0 += CW) {
      for (int64_t t = 0; t < CW / 16; t += 4) {
        _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
        for (int64_t k0 = 0; k0 < kp; k0 += kc) {
          const uint16_t* Rk = R + (k0 / 2) * n * 2 + (j0 + t * 16) * 2;
          _tile_loadd(4, L + i * kp + k0, kp * 2);
          _tile_loadd(5, Rk, n * 4); _tile_dpbf16ps(0, 4, 5);
          _tile_loadd(6, Rk + 32, n * 4); _tile_dpbf16ps(1, 4, 6);
          _tile_loadd(7, Rk + 64, n * 4); _tile_dpbf16ps(2, 4, 7);
          _tile_loadd(5, Rk + 96, n * 4); _tile_dpbf16ps(3, 4, 5);
        }
        _tile_stored(0, C + t * 16, CW * 4); _tile_stored(1, C + t * 16 + 16, CW * 4);
        _tile_stored(2, C + t * 16 + 32, CW * 4); _tile_stored(3, C + t * 16 + 48, CW * 4);
      }
      __mmask16 m = 0;
      for (int a = 0; a < rows; a++) {
        char* wr = (char*)J->w + ((i + a) * n + j0) * es; const char* w0r = (const char*)J->w0 + ((i + a) * n + j0) * es;
        /* near the end of a row, fetch the start of the same row of the next block instead: its
         * 16 streams would otherwise start cold at every block */
        for (int64_t q = 0; q < CW * es; q += 64) {
          const int64_t off = j0 * es + PFD + q;
          if (off < n * es) _mm_prefetch(w0r + PFD + q, _MM_HINT_T0);
          else if (i + a + 16 < J->m1) _mm_prefetch((const char*)J->w0 + (i + a + 16) * n * es + (off - n * es), _MM_HINT_T0);
        }
        for (int v = 0; v < CW / 16; v++) m |= stv(wr + 16 * v * es, _mm512_fmadd_ps(_mm512_load_ps(C + a * CW + 16 * v), sv, ldv(w0r + 16 * v * es, dt)), dt, nt, fast);
      }
      bad |= m != 0;
    }
    if (full < n) {  /* tail columns: scalar from the bf16 factors */
      for (int a = 0; a < rows; a++) for (int64_t j = full; j < n; j++) {
        float acc = 0.f;
        for (int64_t k = 0; k < kp; k++) acc = __builtin_fmaf(bf_at(L, (i + a) * kp + k), vnni_at(R, n, k, j), acc);
        bad |= st1((char*)J->w + (i + a) * n * es, j, __builtin_fmaf(acc, J->scale, ld1((const char*)J->w0 + (i + a) * n * es, j, dt)), dt);
      }
    }
  }
  return bad;
}
static int merge_amx_plain(coral_job* J) { return merge_amx(J, 0); }
static int merge_amx_bf16(coral_job* J) { return merge_amx(J, 1); }
static void amx_release(void) { _tile_release(); }

#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif
#else
int coral_amx_init(void) { return -1; }
#endif /* __linux__ */

static int run_job(coral_job* J, int isa, int* used_amx) {
  if (isa == ISA_AVX2) return merge_avx2(J);
  if (J->flags & F_AMX) {
#if defined(__linux__)
    if (!(isa & ISA_AMX) || !amx_ok || (J->r % 2) != 0 || (J->r > 32 && (J->r % 32) != 0)) return -1;
    *used_amx = 1;
    return (isa & ISA_BF16) ? merge_amx_bf16(J) : merge_amx_plain(J);
#else
    (void)used_amx;
    return -1;
#endif
  }
  return (isa & ISA_BF16) ? merge_avx512_bf16(J) : merge_avx512(J);
}

static int isa_ok(int isa) {
  static int have = -1;
  if (have < 0) have = coral_isas();
  const int known = isa == ISA_AVX2 || (isa & ~(ISA_BF16 | ISA_AMX)) == ISA_AVX512;
  return known && (isa & ~have) == 0;
}

int coral_merge(coral_job* jobs, int64_t njobs, int isa) {
  if (!isa_ok(isa)) return -4;
  for (int64_t t = 0; t < njobs; t++) {
    const coral_job* J = &jobs[t];
    if (J->dtype < 0 || J->dtype > 2 || J->n <= 0 || J->r <= 0 || J->m0 < 0 || J->m1 < J->m0) return -1;
  }
  const unsigned csr = _mm_getcsr();
  _mm_setcsr(0x1F80); /* all exceptions masked, round to nearest, no flush-to-zero or denormals-are-zero */
  int any_nt = 0, used_amx = 0, rc = 0;
  for (int64_t t = 0; t < njobs && rc >= 0; t++) {
    coral_job* J = &jobs[t];
    rc = run_job(J, isa, &used_amx);
    if (rc >= 0) J->nonfinite = rc;
    any_nt |= (J->flags & F_NT) != 0;
  }
  if (any_nt) _mm_sfence(); /* streaming stores visible before the caller signals other threads */
#if defined(__linux__)
  if (used_amx) amx_release();
#endif
  _mm_setcsr(csr);
  return rc < 0 ? rc : 0;
}

#elif defined(__aarch64__)
/* ============================================================================ aarch64 */
#include <arm_neon.h>

/* Tiles of up to 4 rows x 16 columns (16 accumulators of the 32 registers). */
#define N_ROWS 4

int coral_isas(void) { return ISA_NEON; } /* Advanced SIMD is part of every ARMv8-A Linux system */
int coral_amx_init(void) { return -1; }

static inline float32x4_t n_ld(const char* p, int dt) {
  if (dt == 0) return vld1q_f32((const float*)p);
  if (dt == 1) return vreinterpretq_f32_u32(vshll_n_u16(vld1_u16((const uint16_t*)p), 16));
  return vcvt_f32_f16(vreinterpret_f16_u16(vld1_u16((const uint16_t*)p)));
}
static inline void n_st(char* p, float32x4_t f, int dt) {
  if (dt == 0) { vst1q_f32((float*)p, f); return; }
  if (dt == 1) { /* to nearest even, by torch's integer rule */
    const uint32x4_t u = vreinterpretq_u32_f32(f);
    const uint32x4_t lsb = vandq_u32(vshrq_n_u32(u, 16), vdupq_n_u32(1));
    vst1_u16((uint16_t*)p, vshrn_n_u32(vaddq_u32(vaddq_u32(u, vdupq_n_u32(0x7FFF)), lsb), 16));
    return;
  }
  vst1_u16((uint16_t*)p, vreinterpret_u16_f16(vcvt_f16_f32(f))); /* FPCR is round-to-nearest-even here */
}
static inline uint32x4_t n_bad(uint32x4_t bad, float32x4_t f, float32x4_t lim) { /* |f| >= lim or NaN */
  return vorrq_u32(bad, vmvnq_u32(vcaltq_f32(f, lim)));
}

static inline __attribute__((always_inline)) void n_tile(const int rows, char* w, int64_t ws, const char* w0, int64_t w0s,
                                                         const float* l, const int64_t r, const float* rp, int dt, int64_t es,
                                                         int chk, float32x4_t lim, uint32x4_t* bad) {
  float32x4_t c[N_ROWS][4];
  for (int a = 0; a < rows; a++) for (int v = 0; v < 4; v++) c[a][v] = vdupq_n_f32(0.f);
  for (int64_t k = 0; k < r; k++) {
    const float32x4_t r0 = vld1q_f32(rp + k * PANEL), r1 = vld1q_f32(rp + k * PANEL + 4);
    const float32x4_t r2 = vld1q_f32(rp + k * PANEL + 8), r3 = vld1q_f32(rp + k * PANEL + 12);
    for (int a = 0; a < rows; a++) {
      const float32x4_t b = vdupq_n_f32(l[a * r + k]);
      c[a][0] = vfmaq_f32(c[a][0], b, r0); c[a][1] = vfmaq_f32(c[a][1], b, r1);
      c[a][2] = vfmaq_f32(c[a][2], b, r2); c[a][3] = vfmaq_f32(c[a][3], b, r3);
    }
  }
  for (int a = 0; a < rows; a++) for (int v = 0; v < 4; v++) c[a][v] = vaddq_f32(c[a][v], n_ld(w0 + a * w0s + 4 * v * es, dt));
  if (chk) for (int a = 0; a < rows; a++) for (int v = 0; v < 4; v++) *bad = n_bad(*bad, c[a][v], lim);
  for (int a = 0; a < rows; a++) for (int v = 0; v < 4; v++) n_st(w + a * ws + 4 * v * es, c[a][v], dt);
}

static inline __attribute__((always_inline)) void n_block(const coral_job* J, const int rows, int64_t i, const int64_t r,
                                                          int chk, float32x4_t lim, uint32x4_t* bad) {
  const int dt = J->dtype;
  const rowblock b = rowblock_at(J, i, r, dt);
  for (int64_t p = 0; p < b.full; p++)
    n_tile(rows, b.w + p * PANEL * b.es, b.rb, b.w0 + p * PANEL * b.es, b.rb, b.l, r, b.R + p * r * PANEL, dt, b.es, chk, lim, bad);
  if (b.tail) {
    char in[N_ROWS][PANEL * 4] __attribute__((aligned(16))), out[N_ROWS][PANEL * 4] __attribute__((aligned(16)));
    tail_in(in[0], sizeof in, &b, rows);
    n_tile(rows, out[0], PANEL * 4, in[0], PANEL * 4, b.l, r, b.R + b.full * r * PANEL, dt, b.es, chk, lim, bad);
    tail_out(out[0], &b, rows);
  }
}

static inline __attribute__((always_inline)) int n_rank(const coral_job* J, const int64_t r) {
  const int chk = (J->flags & F_CHECK) != 0;
  const float32x4_t lim = vdupq_n_f32(limit_of(J->dtype));
  uint32x4_t bad = vdupq_n_u32(0);
  int64_t i = J->m0;
  for (; i + 4 <= J->m1; i += 4) n_block(J, 4, i, r, chk, lim, &bad);
  if (i + 2 <= J->m1) { n_block(J, 2, i, r, chk, lim, &bad); i += 2; }
  if (i < J->m1) n_block(J, 1, i, r, chk, lim, &bad);
  return vmaxvq_u32(bad) != 0;
}

static int merge_neon(const coral_job* J) {
  switch (J->r) {
    case 8: return n_rank(J, 8);
    case 16: return n_rank(J, 16);
    case 32: return n_rank(J, 32);
    case 64: return n_rank(J, 64);
    default: return n_rank(J, J->r);
  }
}

int coral_merge(coral_job* jobs, int64_t njobs, int isa) {
  if (isa != ISA_NEON) return -4;
  for (int64_t t = 0; t < njobs; t++) {
    const coral_job* J = &jobs[t];
    if (J->dtype < 0 || J->dtype > 2 || J->n <= 0 || J->r <= 0 || J->m0 < 0 || J->m1 < J->m0 || (J->flags & F_AMX)) return -1;
  }
  uint64_t fpcr;
  __asm__ volatile("mrs %0, fpcr" : "=r"(fpcr));
  __asm__ volatile("msr fpcr, %0" : : "r"((uint64_t)0)); /* round to nearest even, no flush-to-zero */
  for (int64_t t = 0; t < njobs; t++) jobs[t].nonfinite = merge_neon(&jobs[t]);
  __asm__ volatile("msr fpcr, %0" : : "r"(fpcr));
  return 0;
}

#else
/* ============================================================================ elsewhere: the torch path runs */
int coral_isas(void) { return 0; }
int coral_amx_init(void) { return -1; }
int coral_merge(coral_job* jobs, int64_t njobs, int isa) { (void)jobs; (void)njobs; (void)isa; return -4; }
#endif
