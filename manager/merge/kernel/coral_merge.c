/* CORAL fused restore-and-merge kernel: W[i, :] = cast(W0[i, :] + scale * (L[i, :] @ R)).
 * Built at first use by manager.merge.kernel with the machine's compiler (-O3 -march=native). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__x86_64__) && defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
#define CORAL_AVX512 1
#include <immintrin.h>
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__linux__)
#define CORAL_AMX 1
#include <unistd.h>
#include <sys/syscall.h>
#endif
#endif

typedef struct {
  void* w; const void* w0; const void* l; const void* R;
  int64_t m0, m1, n, r;
  float scale; int32_t dtype; int32_t flags; int32_t nonfinite;
} coral_job;

enum { F_AMX = 1, F_NT = 2 };

int coral_abi(void) { return 1; }

#ifndef CORAL_AVX512
int coral_caps(void) { return 0; }
int coral_amx_init(void) { return -1; }
int coral_merge(coral_job* jobs, int64_t njobs) { (void)jobs; (void)njobs; return -2; }
#else

/* ---------------------------------------------------------------- conversions (exactly torch's rounding) */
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
/* stores 16 values, returns a mask of the lanes that are NaN or Inf after the cast */
static inline __mmask16 stv(void* p, __m512 f, int dt, int nt) {
  if (dt == 0) { if (nt) _mm512_stream_ps((float*)p, f); else _mm512_storeu_ps(p, f); return _mm512_fpclass_ps_mask(f, 0x99); }
  __m256i h;
  if (dt == 1) {
#ifdef __AVX512BF16__
    /* one instruction rounds to nearest even; it flushes denormals and quiets NaN unlike torch,
     * so those (rare) lanes are redone with torch's integer rounding below */
    h = (__m256i)_mm512_cvtneps_pbh(f);
    const __mmask16 odd = _mm512_fpclass_ps_mask(f, 0x20 | 0x01 | 0x80);
#else
    h = _mm256_setzero_si256();
    const __mmask16 odd = 0xFFFF;
#endif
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

/* ---------------------------------------------------------------- FMA path: L fp32 [M, r], R fp32 [r, n] */
#define RB 4
static int merge_fma(coral_job* J) {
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
        m |= stv(w + off, _mm512_fmadd_ps(c[a][v], sv, ldv(w0 + off, dt)), dt, nt);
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

#ifdef CORAL_AMX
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
static int merge_amx(coral_job* J) {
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
        for (int v = 0; v < CW / 16; v++) m |= stv(wr + 16 * v * es, _mm512_fmadd_ps(_mm512_load_ps(C + a * CW + 16 * v), sv, ldv(w0r + 16 * v * es, dt)), dt, nt);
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
#endif

int coral_caps(void) {
#ifdef CORAL_AMX
  return 1 | 2;
#else
  return 1;
#endif
}
#ifndef CORAL_AMX
int coral_amx_init(void) { return -1; }
#endif

int coral_merge(coral_job* jobs, int64_t njobs) {
  int any_nt = 0;
#ifdef CORAL_AMX
  int used_amx = 0;
#endif
  for (int64_t t = 0; t < njobs; t++) {
    coral_job* J = &jobs[t];
    if (J->dtype < 0 || J->dtype > 2 || J->n <= 0 || J->r <= 0 || J->m0 < 0 || J->m1 < J->m0) return -1;
    int rc;
    if (J->flags & F_AMX) {
#ifdef CORAL_AMX
      if (!amx_ok || (J->r % 2) != 0 || (J->r > 32 && (J->r % 32) != 0)) return -1;
      rc = merge_amx(J); used_amx = 1;
#else
      return -1;
#endif
    } else {
      rc = merge_fma(J);
    }
    if (rc < 0) return rc;
    J->nonfinite = rc;
    any_nt |= (J->flags & F_NT) != 0;
  }
  if (any_nt) _mm_sfence();  /* make streaming stores visible before the caller signals other threads */
#ifdef CORAL_AMX
  if (used_amx) _tile_release();
#endif
  return 0;
}
#endif
