/* Run-time ISA detection for the kernel dispatch (every variant is linked into every binary). */
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <cpuid.h>
#endif

#include "pwfsrec_kernels.h"

int pwfsrec_cpu_has_avx512(void)
{
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
           __builtin_cpu_supports("avx512vl");
#else
    return 0;
#endif
}

int pwfsrec_cpu_has_avx512_bf16(void)
{
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
    if (!pwfsrec_cpu_has_avx512()) return 0;
    /* CPUID.(EAX=7, ECX=1):EAX bit 5, read directly as not every compiler's table names it */
    unsigned a, b, c, d;
    if (__get_cpuid_max(0, NULL) < 7) return 0;
    __cpuid_count(7, 1, a, b, c, d);
    return (a >> 5) & 1u;
#else
    return 0;
#endif
}

int pwfsrec_cpu_has_avx2(void)
{
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
    /* avx2 and fma through the compiler's table (it also checks that the OS saves ymm state);
     * F16C (CPUID.1:ECX bit 29) directly, as not every compiler's table names it */
    __builtin_cpu_init();
    if (!__builtin_cpu_supports("avx2") || !__builtin_cpu_supports("fma")) return 0;
    unsigned a, b, c, d;
    if (!__get_cpuid(1, &a, &b, &c, &d)) return 0;
    return (c >> 29) & 1u;
#else
    return 0;
#endif
}
