/* One core's float32 FMA throughput, for the compute bound of the merge kernel's switch.
 *
 * Built and loaded by benchmarks/switch_bench.py (cc -O2 -shared -fPIC). Twelve independent
 * accumulators of 256-bit vfmadd231ps in a loop written in asm, so that the compiler can neither
 * merge the chains nor spill them: twelve chains cover the FMA latency (4 cycles on Zen 3) of
 * two FMA pipes. Returns FMA instructions per second of this thread's CPU time (time the thread
 * spends descheduled on a shared machine does not count). x86-64 only; elsewhere it returns 0.
 */
#include <stdint.h>
#include <time.h>

int coral_fma_lanes(void) { return 8; } /* float32 lanes per instruction */

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
static double thread_seconds(void) {
  struct timespec t;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
  return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

__attribute__((target("avx2,fma"), noinline)) static void fma_loop(int64_t iters) {
  __asm__ volatile(
      "vxorps %%ymm0, %%ymm0, %%ymm0\n\t vxorps %%ymm1, %%ymm1, %%ymm1\n\t vxorps %%ymm2, %%ymm2, %%ymm2\n\t"
      "vxorps %%ymm3, %%ymm3, %%ymm3\n\t vxorps %%ymm4, %%ymm4, %%ymm4\n\t vxorps %%ymm5, %%ymm5, %%ymm5\n\t"
      "vxorps %%ymm6, %%ymm6, %%ymm6\n\t vxorps %%ymm7, %%ymm7, %%ymm7\n\t vxorps %%ymm8, %%ymm8, %%ymm8\n\t"
      "vxorps %%ymm9, %%ymm9, %%ymm9\n\t vxorps %%ymm10, %%ymm10, %%ymm10\n\t vxorps %%ymm11, %%ymm11, %%ymm11\n\t"
      "vxorps %%ymm14, %%ymm14, %%ymm14\n\t vxorps %%ymm15, %%ymm15, %%ymm15\n"
      "1:\n\t"
      "vfmadd231ps %%ymm14, %%ymm15, %%ymm0\n\t vfmadd231ps %%ymm14, %%ymm15, %%ymm1\n\t"
      "vfmadd231ps %%ymm14, %%ymm15, %%ymm2\n\t vfmadd231ps %%ymm14, %%ymm15, %%ymm3\n\t"
      "vfmadd231ps %%ymm14, %%ymm15, %%ymm4\n\t vfmadd231ps %%ymm14, %%ymm15, %%ymm5\n\t"
      "vfmadd231ps %%ymm14, %%ymm15, %%ymm6\n\t vfmadd231ps %%ymm14, %%ymm15, %%ymm7\n\t"
      "vfmadd231ps %%ymm14, %%ymm15, %%ymm8\n\t vfmadd231ps %%ymm14, %%ymm15, %%ymm9\n\t"
      "vfmadd231ps %%ymm14, %%ymm15, %%ymm10\n\t vfmadd231ps %%ymm14, %%ymm15, %%ymm11\n\t"
      "dec %0\n\t jnz 1b\n\t vzeroupper"
      : "+r"(iters)
      :
      : "xmm0", "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", "xmm7", "xmm8", "xmm9", "xmm10", "xmm11",
        "xmm14", "xmm15", "cc");
}

double coral_fma_rate(int64_t iters) {
  if (iters < 1) return 0.0;
  const double t = thread_seconds();
  fma_loop(iters);
  const double dt = thread_seconds() - t;
  return dt > 0 ? 12.0 * (double)iters / dt : 0.0;
}
#else
double coral_fma_rate(int64_t iters) { (void)iters; return 0.0; }
#endif
