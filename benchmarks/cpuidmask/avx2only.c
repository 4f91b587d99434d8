/* Preloaded into a process (LD_PRELOAD), this makes the process see an AVX2-only x86 CPU: no AVX-512, no VNNI,
 * no AMX. onnxruntime and numpy pick their kernels from CPUID, so on a CPU that has those features they then run
 * the kernels an AVX2-only robot CPU runs (onnxruntime's int8 products summed in 16-bit pairs, vpmaddubsw), at this
 * CPU's clock. Linux's CPUID faulting (arch_prctl ARCH_SET_CPUID, the /proc/cpuinfo flag cpuid_fault) turns every
 * CPUID instruction into a SIGSEGV, which this answers with the real CPUID less those bits.
 *
 * Other code may install its own SIGSEGV handler (Python's faulthandler, Ray's failure handler): sigaction() and
 * signal() are wrapped so that such a handler is kept aside and called for every fault that is not a CPUID. */
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <cpuid.h>
#include <dlfcn.h>
#include <signal.h>
#include <stdio.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#define BIT(n) (1u << (n))
/* CPUID leaf 7, sub-leaf 0: EBX AVX512F DQ IFMA PF ER CD BW VL; ECX VBMI VBMI2 GFNI VAES VPCLMULQDQ VNNI BITALG
 * VPOPCNTDQ; EDX 4VNNIW 4FMAPS VP2INTERSECT AMX-BF16 AVX512-FP16 AMX-TILE AMX-INT8.
 * Sub-leaf 1: EAX AVX-VNNI AVX512-BF16 AVX-IFMA; EDX AVX-VNNI-INT8 AVX-NE-CONVERT AVX10. */
static const unsigned LEAF7_EBX = BIT(16) | BIT(17) | BIT(21) | BIT(26) | BIT(27) | BIT(28) | BIT(30) | BIT(31);
static const unsigned LEAF7_ECX = BIT(1) | BIT(6) | BIT(8) | BIT(9) | BIT(10) | BIT(11) | BIT(12) | BIT(14);
static const unsigned LEAF7_EDX = BIT(2) | BIT(3) | BIT(8) | BIT(22) | BIT(23) | BIT(24) | BIT(25);
static const unsigned LEAF7_1_EAX = BIT(4) | BIT(5) | BIT(23);
static const unsigned LEAF7_1_EDX = BIT(4) | BIT(5) | BIT(19);

typedef int (*sigaction_fn)(int, const struct sigaction *, struct sigaction *);
static struct sigaction kept_aside; /* the process's own SIGSEGV disposition; SIG_DFL until it sets one */

static int real_sigaction(int signum, const struct sigaction *action, struct sigaction *old) {
  static sigaction_fn next;
  if (!next) next = (sigaction_fn)dlsym(RTLD_NEXT, "sigaction");
  return next(signum, action, old);
}

static void masked_cpuid(unsigned regs[4]) {
  unsigned leaf = regs[0], sub = regs[2];
  syscall(SYS_arch_prctl, ARCH_SET_CPUID, 1); /* this thread may run CPUID again, for this one */
  __cpuid_count(leaf, sub, regs[0], regs[1], regs[2], regs[3]);
  syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
  if (leaf == 7 && sub == 0) {
    regs[1] &= ~LEAF7_EBX;
    regs[2] &= ~LEAF7_ECX;
    regs[3] &= ~LEAF7_EDX;
  } else if (leaf == 7 && sub == 1) {
    regs[0] &= ~LEAF7_1_EAX;
    regs[3] &= ~LEAF7_1_EDX;
  }
}

static void on_segv(int signum, siginfo_t *info, void *context) {
  greg_t *gregs = ((ucontext_t *)context)->uc_mcontext.gregs;
  const unsigned char *ip = (const unsigned char *)gregs[REG_RIP];
  if (info->si_code == SI_KERNEL && ip[0] == 0x0f && ip[1] == 0xa2) { /* CPUID */
    unsigned regs[4] = {(unsigned)gregs[REG_RAX], 0, (unsigned)gregs[REG_RCX], 0};
    masked_cpuid(regs);
    gregs[REG_RAX] = regs[0];
    gregs[REG_RBX] = regs[1];
    gregs[REG_RCX] = regs[2];
    gregs[REG_RDX] = regs[3];
    gregs[REG_RIP] += 2;
    return;
  }
  /* A real fault: the process's own handler sees it, or it dies of it as it would have. */
  if (kept_aside.sa_flags & SA_SIGINFO) {
    kept_aside.sa_sigaction(signum, info, context);
  } else if (kept_aside.sa_handler != SIG_DFL && kept_aside.sa_handler != SIG_IGN) {
    kept_aside.sa_handler(signum);
  } else {
    struct sigaction fallback;
    memset(&fallback, 0, sizeof fallback);
    fallback.sa_handler = SIG_DFL;
    real_sigaction(SIGSEGV, &fallback, NULL); /* the faulting instruction runs again and ends the process */
  }
}

int sigaction(int signum, const struct sigaction *action, struct sigaction *old) {
  if (signum != SIGSEGV) return real_sigaction(signum, action, old);
  if (old) *old = kept_aside;
  if (action) kept_aside = *action;
  return 0;
}

sighandler_t signal(int signum, sighandler_t handler) {
  if (signum != SIGSEGV) {
    struct sigaction action, old;
    memset(&action, 0, sizeof action);
    action.sa_handler = handler;
    action.sa_flags = SA_RESTART;
    if (real_sigaction(signum, &action, &old) != 0) return SIG_ERR;
    return old.sa_handler;
  }
  /* sa_handler and sa_sigaction share storage: this is the earlier handler either way */
  sighandler_t before = kept_aside.sa_handler;
  memset(&kept_aside, 0, sizeof kept_aside);
  kept_aside.sa_handler = handler;
  return before;
}

__attribute__((constructor)) static void mask_cpuid(void) {
  struct sigaction action;
  memset(&action, 0, sizeof action);
  kept_aside.sa_handler = SIG_DFL;
  action.sa_sigaction = on_segv;
  action.sa_flags = SA_SIGINFO | SA_NODEFER | SA_ONSTACK;
  real_sigaction(SIGSEGV, &action, NULL);
  if (syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0) != 0) {
    perror("cpuidmask: arch_prctl(ARCH_SET_CPUID, 0): this CPU or kernel has no CPUID faulting");
    _exit(97);
  }
}
