/* LD_PRELOAD shim for linux.uml (bus_defs): full-size XSTATE buffers for PTRACE_SETREGSET.
 *
 * UML 6.1 saves and restores each guest task's FPU state with PTRACE_{GET,SET}REGSET
 * (NT_X86_XSTATE) and a fixed 2696-byte buffer: x87, SSE, AVX, AVX-512 and PKRU. On a host
 * with AMX the XSAVE area is larger (11008 bytes with the 8 KiB tile data). A short GETREGSET
 * is allowed (the kernel truncates), but SETREGSET demands exactly the full size and fails
 * with EFAULT, so every guest process dies at its first context switch.
 *
 * This shim pads such a SETREGSET to the full size: the task's state as UML knows it, with the
 * components that lie beyond UML's buffer (AMX) marked as being in their init state in the
 * XSAVE header. Guest processes cannot use those components anyway: they need
 * arch_prctl(ARCH_REQ_XCOMP_PERM), which UML does not implement. Full-size calls, and
 * everything else, pass straight through. */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

typedef long (*ptrace_fn)(int, pid_t, void *, void *);
static ptrace_fn real_ptrace;
static int probed;
static size_t full_size;      /* the host's XSTATE regset size; 0 = unknown, pass through */
static uint64_t comp_end[32]; /* end offset of each XSAVE component in the standard format */
static unsigned char *padded;

static long call_real(int req, pid_t pid, void *addr, void *data) {
    if (!real_ptrace) real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace(req, pid, addr, data);
}

static void probe(pid_t pid) {
    static unsigned char buf[1 << 16];
    struct iovec iov = { buf, sizeof buf };
    probed = 1;
    if (call_real(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &iov) != 0) return;
    if (!(padded = malloc(iov.iov_len))) return;
    full_size = iov.iov_len;
    comp_end[0] = comp_end[1] = 512; /* x87 and SSE live in the legacy area */
    for (unsigned i = 2; i < 32; i++) {
        unsigned a = 0, b = 0, c = 0, d = 0;
        __cpuid_count(0xd, i, a, b, c, d);
        comp_end[i] = a ? (uint64_t)b + a : 0;
    }
}

long ptrace(enum __ptrace_request request, ...) {
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if ((int)request == PTRACE_SETREGSET && (uintptr_t)addr == NT_X86_XSTATE && data) {
        struct iovec *user = data;
        if (!probed) probe(pid);
        size_t len = user->iov_len;
        if (full_size && len >= 576 && len < full_size) {
            uint64_t within = 0, bv;
            for (unsigned i = 0; i < 32; i++)
                if (comp_end[i] && comp_end[i] <= len) within |= 1ull << i;
            memset(padded, 0, full_size);
            memcpy(padded, user->iov_base, len);
            memcpy(&bv, padded + 512, 8);
            bv &= within; /* components beyond UML's buffer: init state */
            memcpy(padded + 512, &bv, 8);
            struct iovec iov = { padded, full_size };
            return call_real(PTRACE_SETREGSET, pid, addr, &iov);
        }
    }
    return call_real((int)request, pid, addr, data);
}
