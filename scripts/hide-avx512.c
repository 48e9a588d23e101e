// LD_PRELOAD shim: the process sees a CPU without AVX-512, for timing the AVX2 + FMA code
// paths of rocp-gpu and of PyTorch side by side on an AVX-512 machine (scripts/vs_torch.py
// --isa avx2). It turns on Linux's CPUID faulting (arch_prctl ARCH_SET_CPUID; the CPU or
// hypervisor must offer it: `cpuid_fault` in /proc/cpuinfo) and answers each CPUID itself,
// with the AVX-512 feature bits of leaf 7 cleared. Rust's feature detection, gemm, oneDNN and
// MKL all ask CPUID, so each picks its AVX2 kernels. Children inherit LD_PRELOAD (the setting
// itself is reset by execve, and the constructor sets it again). glibc's own string functions
// were chosen before this runs and may still use AVX-512, in both programs alike. A program
// that installs its own SIGSEGV handler (rustc does) crashes at its next CPUID: preload this
// into the processes being measured only (cargo: a `runner`, as in .ci/run).
//
// Build: cc -O2 -shared -fPIC -o hide-avx512.so scripts/hide-avx512.c
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <cpuid.h>
#include <signal.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

static void on_segv(int sig, siginfo_t *si, void *ctx) {
    (void)sig;
    (void)si;
    greg_t *g = ((ucontext_t *)ctx)->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)g[REG_RIP];
    if (ip[0] != 0x0f || ip[1] != 0xa2) {
        // not a CPUID: a real fault, which happens again once returned to, unhandled
        signal(SIGSEGV, SIG_DFL);
        return;
    }
    unsigned leaf = (unsigned)g[REG_RAX], sub = (unsigned)g[REG_RCX], a, b, c, d;
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 1);
    __cpuid_count(leaf, sub, a, b, c, d);
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
    if (leaf == 7 && sub == 0) {
        // EBX: AVX512F 16, DQ 17, IFMA 21, PF 26, ER 27, CD 28, BW 30, VL 31
        b &= ~((1u << 16) | (1u << 17) | (1u << 21) | (1u << 26) | (1u << 27) | (1u << 28) | (1u << 30) | (1u << 31));
        // ECX: VBMI 1, VBMI2 6, VNNI 11, BITALG 12, VPOPCNTDQ 14
        c &= ~((1u << 1) | (1u << 6) | (1u << 11) | (1u << 12) | (1u << 14));
        // EDX: 4VNNIW 2, 4FMAPS 3, VP2INTERSECT 8, FP16 23
        d &= ~((1u << 2) | (1u << 3) | (1u << 8) | (1u << 23));
    }
    if (leaf == 7 && sub == 1) {
        a &= ~(1u << 5); // AVX512_BF16
    }
    g[REG_RAX] = a;
    g[REG_RBX] = b;
    g[REG_RCX] = c;
    g[REG_RDX] = d;
    g[REG_RIP] += 2; // past the CPUID
}

__attribute__((constructor)) static void hide_avx512(void) {
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_segv;
    sa.sa_flags = SA_SIGINFO;
    if (sigaction(SIGSEGV, &sa, 0) != 0 || syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0) != 0) {
        static const char msg[] = "hide-avx512: this CPU or kernel has no CPUID faulting (cpuid_fault)\n";
        (void)!write(2, msg, sizeof msg - 1);
        _exit(70);
    }
}
