/* Table-driven check of the merge kernel's panel paths (AVX2, NEON) and its AVX-512 path, in C.
 *
 *   cc -O2 -std=gnu11 kernel_harness.c -o harness -lm && ./harness [isa]    (isa: avx2, avx512, neon; default: all this CPU runs)
 *   aarch64-linux-gnu-gcc -O2 -std=gnu11 -static kernel_harness.c -o harness -lm && qemu-aarch64 ./harness neon
 *
 * Built by tests/manager/test_merge_kernel.py, natively and for aarch64 under qemu-user. For
 * each case (shape, rank, dtype, job split) it checks every element of W against
 *   (1) a scalar model of the path's operation order, bit for bit: the panel paths compute
 *       d = 0; d = fma(L'[i,k], R[k,j], d) for k = 0..r-1; W = cast(d + W0) with L' = scale * L;
 *       the AVX-512 path computes t the same way from L and W = cast(fma(t, scale, W0));
 *   (2) the exact value in float64, x = W0 + scale * L @ R: |W - x| <= ulp(x)/2 + (r + 2) * eps32 *
 *       (|W0| + |scale| * |L| @ |R|), half an ulp of the weight's dtype for the one cast plus
 *       r + 2 float32 roundings (scale * L, r products/sums, the sum with W0) of at most the
 *       magnitude of the terms, each within eps32/2 of exact (a factor 2 of margin);
 *   (3) the non-finite flag: set exactly when some result is NaN or Inf after the cast.
 * Prints one line per failure and "ok <cases> cases" at the end; exits 1 on any failure.
 */
#include "../../manager/merge/kernel/coral_merge.c"

#include <math.h>
#include <stdio.h>

static uint64_t rng = 0x9E3779B97F4A7C15ull;
static double unif(void) { /* [0, 1) */
  rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17;
  return (double)(rng >> 11) / 9007199254740992.0;
}
static float gauss(void) { double u = unif() + 1e-12, v = unif(); return (float)(sqrt(-2 * log(u)) * cos(6.283185307179586 * v)); }

/* ------------------------------------------------ conversions, in software (independent of the kernel's) */
static float bits_f(uint32_t u) { float f; memcpy(&f, &u, 4); return f; }
static uint32_t f_bits(float f) { uint32_t u; memcpy(&u, &f, 4); return u; }
static float bf16_f(uint16_t h) { return bits_f((uint32_t)h << 16); }
static uint16_t f_bf16(float f) { /* to nearest even (NaN: any NaN pattern; the flag decides) */
  uint32_t u = f_bits(f);
  return (uint16_t)((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
}
static float half_f(uint16_t h) {
  const uint32_t s = (uint32_t)(h >> 15) << 31, e = (h >> 10) & 31, m = h & 1023;
  if (e == 0) return bits_f(s) + (s ? -1.f : 1.f) * ldexpf((float)m, -24);
  if (e == 31) return bits_f(s | 0x7F800000u | (m << 13));
  return bits_f(s | ((e + 112) << 23) | (m << 13));
}
static uint16_t f_half(float f) { /* to nearest even, exactly as IEEE */
  const uint32_t u = f_bits(f), s = (u >> 16) & 0x8000u;
  const float a = fabsf(f);
  if (isnan(f)) return (uint16_t)(s | 0x7E00u);
  if (a >= 65520.f) return (uint16_t)(s | 0x7C00u);
  if (a < ldexpf(1.f, -14)) { /* subnormal: multiples of 2^-24 */
    const float q = a * 16777216.f; float fl = floorf(q); const float rem = q - fl;
    if (rem > 0.5f || (rem == 0.5f && fmodf(fl, 2.f) == 1.f)) fl += 1.f;
    return (uint16_t)(s | (uint32_t)fl);
  }
  int e; const float m = frexpf(a, &e); /* a = m 2^e, m in [0.5, 1) */
  float q = ldexpf(m, 11); float fl = floorf(q); const float rem = q - fl; /* 11 significant bits */
  if (rem > 0.5f || (rem == 0.5f && fmodf(fl, 2.f) == 1.f)) fl += 1.f;
  if (fl >= 2048.f) { fl /= 2; e += 1; }
  if (e + 14 >= 31) return (uint16_t)(s | 0x7C00u);
  return (uint16_t)(s | ((uint32_t)(e + 14) << 10) | ((uint32_t)fl - 1024u));
}
static float load_el(const void* p, int64_t i, int dt) {
  return dt == 0 ? ((const float*)p)[i] : dt == 1 ? bf16_f(((const uint16_t*)p)[i]) : half_f(((const uint16_t*)p)[i]);
}
static int nonfinite_el(const void* p, int64_t i, int dt) {
  if (dt == 0) return !isfinite(((const float*)p)[i]);
  const uint16_t h = ((const uint16_t*)p)[i];
  return dt == 1 ? (h & 0x7F80) == 0x7F80 : (h & 0x7C00) == 0x7C00;
}
static void store_el(void* p, int64_t i, float f, int dt) {
  if (dt == 0) ((float*)p)[i] = f; else if (dt == 1) ((uint16_t*)p)[i] = f_bf16(f); else ((uint16_t*)p)[i] = f_half(f);
}
static const char* DT[3] = {"fp32", "bf16", "fp16"};

/* ------------------------------------------------ one case */
static int failures = 0, cases = 0;

static void fail(const char* isa, const char* what, int64_t m, int64_t n, int64_t r, int dt, int64_t i, int64_t j, double got, double want) {
  if (failures++ < 40)
    printf("FAIL %s %s: m=%lld n=%lld r=%lld %s at (%lld,%lld): got %.9g want %.9g\n", isa, what, (long long)m, (long long)n,
           (long long)r, DT[dt], (long long)i, (long long)j, got, want);
}

/* isa: an ISA bit; big: factors so large that results overflow in every dtype (the flag test) */
static void run_case(int isa, const char* name, int64_t m, int64_t n, int64_t r, int dt, int splits, int big) {
  const int panels = isa == ISA_AVX2 || isa == ISA_NEON;
  const int es = dt == 0 ? 4 : 2;
  const float scale = (float)(2.0 / (double)r) * (big ? ldexpf(1.f, 124) : 1.f);
  void* w0 = malloc((size_t)(m * n * es)); void* w = malloc((size_t)(m * n * es)); void* want = malloc((size_t)(m * n * es));
  float* L = malloc((size_t)(m * r) * 4); float* Ls = malloc((size_t)(m * r) * 4); float* R = malloc((size_t)(r * n) * 4);
  const int64_t np = (n + PANEL - 1) / PANEL;
  float* Rp = calloc((size_t)(np * r * PANEL), 4);
  for (int64_t q = 0; q < m * n; q++) store_el(w0, q, gauss() * (q % 7 == 0 ? 3.f : 0.5f), dt);
  if (m * n > 3) store_el(w0, 1, dt == 2 ? 1e-7f : 1e-40f, dt); /* a subnormal of the dtype */
  for (int64_t q = 0; q < m * r; q++) L[q] = gauss() * 0.05f;
  for (int64_t q = 0; q < r * n; q++) R[q] = gauss() * (big ? 1e4f : 0.1f);
  for (int64_t q = 0; q < m * r; q++) Ls[q] = scale * L[q];
  const int interleave = isa == ISA_AVX2 && dt == 1;
  for (int64_t p = 0; p < np; p++) for (int64_t k = 0; k < r; k++) for (int c = 0; c < PANEL; c++) {
    const int64_t j = p * PANEL + c;
    const int slot = interleave ? (c % 2 == 0 ? c / 2 : 8 + c / 2) : c;
    Rp[(p * r + k) * PANEL + slot] = j < n ? R[k * n + j] : 0.f;
  }
  memset(w, 0xA5, (size_t)(m * n * es));
  /* the scalar model */
  int want_bad = 0;
  for (int64_t i = 0; i < m; i++) for (int64_t j = 0; j < n; j++) {
    float d = 0.f, x;
    if (panels) { for (int64_t k = 0; k < r; k++) d = fmaf(Ls[i * r + k], R[k * n + j], d); x = d + load_el(w0, i * n + j, dt); }
    else { for (int64_t k = 0; k < r; k++) d = fmaf(L[i * r + k], R[k * n + j], d); x = fmaf(d, scale, load_el(w0, i * n + j, dt)); }
    store_el(want, i * n + j, x, dt);
    want_bad |= nonfinite_el(want, i * n + j, dt);
  }
  /* the kernel, over `splits` jobs of consecutive rows */
  coral_job jobs[8];
  int njobs = 0;
  for (int s = 0; s < splits; s++) {
    const int64_t a = m * s / splits, b = m * (s + 1) / splits;
    if (b <= a) continue;
    coral_job J = {w, w0, panels ? (const void*)Ls : (const void*)L, panels ? (const void*)Rp : (const void*)R,
                   a, b, n, r, panels ? 1.f : scale, dt, F_CHECK, 0};
    jobs[njobs++] = J;
  }
  const int rc = coral_merge(jobs, njobs, isa);
  cases++;
  if (rc != 0) { fail(name, "rc", m, n, r, dt, 0, 0, rc, 0); goto out; }
  int got_bad = 0;
  for (int q = 0; q < njobs; q++) got_bad |= jobs[q].nonfinite;
  if (got_bad != want_bad) fail(name, "non-finite flag", m, n, r, dt, 0, 0, got_bad, want_bad);
  if (big) goto out;
  const double eps32 = ldexp(1, -24) * 2, eps = dt == 0 ? eps32 : dt == 1 ? ldexp(1, -7) : ldexp(1, -10);
  const double tiny = dt == 0 ? ldexp(1, -149) : dt == 1 ? ldexp(1, -133) : ldexp(1, -24);
  for (int64_t i = 0; i < m; i++) for (int64_t j = 0; j < n; j++) {
    const int64_t q = i * n + j;
    const double g = load_el(w, q, dt), wv = load_el(want, q, dt);
    if (memcmp((const char*)w + q * es, (const char*)want + q * es, (size_t)es) != 0) { fail(name, "bits vs scalar model", m, n, r, dt, i, j, g, wv); continue; }
    double x = load_el(w0, q, dt), mag = fabs(x);
    for (int64_t k = 0; k < r; k++) { x += (double)scale * L[i * r + k] * R[k * n + j]; mag += fabs((double)scale * L[i * r + k] * R[k * n + j]); }
    const double ulp = fmax(eps * fabs(x), tiny);
    const double bound = ulp / 2 + (double)(r + 2) * eps32 * mag;
    if (fabs(g - x) > bound) fail(name, "vs float64", m, n, r, dt, i, j, g, x);
  }
out:
  free(w0); free(w); free(want); free(L); free(Ls); free(R); free(Rp);
}

int main(int argc, char** argv) {
  const int have = coral_isas();
  const struct { const char* name; int bit; } all[] = {{"avx2", ISA_AVX2}, {"avx512", ISA_AVX512}, {"neon", ISA_NEON}};
  const int64_t shapes[][2] = {{1, 1}, {1, 513}, {2, 17}, {3, 16}, {5, 3}, {6, 16}, {7, 31}, {13, 48}, {37, 100}, {100, 17},
                               {129, 200}, {64, 64}, {72, 24}};
  const int64_t ranks[] = {1, 2, 3, 7, 8, 16, 31, 32, 40, 64};
  int ran = 0;
  for (size_t t = 0; t < sizeof all / sizeof all[0]; t++) {
    if (argc > 1 && strcmp(argv[1], all[t].name) != 0) continue;
    if (!(have & all[t].bit)) { printf("skip %s: this CPU does not run it\n", all[t].name); continue; }
    ran++;
    for (size_t s = 0; s < sizeof shapes / sizeof shapes[0]; s++)
      for (size_t k = 0; k < sizeof ranks / sizeof ranks[0]; k++)
        for (int dt = 0; dt < 3; dt++) {
          const int splits = 1 + (int)((s + k + (size_t)dt) % 3); /* 1-3 jobs: results must not depend on the split */
          run_case(all[t].bit, all[t].name, shapes[s][0], shapes[s][1], ranks[k], dt, splits, 0);
        }
    for (int dt = 0; dt < 3; dt++) run_case(all[t].bit, all[t].name, 9, 40, 4, dt, 2, 1); /* overflow: flagged */
  }
  if (!ran) { printf("no ISA to check\n"); return 2; }
  if (failures) { printf("%d failures in %d cases\n", failures, cases); return 1; }
  printf("ok %d cases\n", cases);
  return 0;
}
