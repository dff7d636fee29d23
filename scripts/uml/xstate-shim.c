/*
 * LD_PRELOAD shim for Debian's user-mode-linux 6.1 on hosts whose CPUs have AMX.
 *
 * UML saves and restores the FPU state of its guest processes with
 * PTRACE_GETREGSET/SETREGSET(NT_X86_XSTATE) into a fixed-size buffer. The host kernel
 * refuses a SETREGSET whose buffer is not the full XSAVE size (EFAULT), and with AMX
 * tile data that size is larger than UML 6.1's buffer, so the guest's init dies at
 * once ("ptrace set fp regs failed, errno = 14"; fixed in later UML kernels, which
 * size the buffer from CPUID). This shim completes such a request: it reads the
 * process's current full state, lays UML's (shorter) buffer over its start, and
 * writes the full size back. UML's buffer holds the legacy area, the XSAVE header and
 * the AVX parts; only the components past its end (AMX, which guests do not enable)
 * come from the current state. Every other ptrace request passes through untouched.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <stdarg.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static unsigned char full_state[65536] __attribute__((aligned(64)));

long ptrace(enum __ptrace_request request, ...)
{
    static ptrace_fn real;
    va_list ap;
    pid_t pid;
    void *addr, *data;

    va_start(ap, request);
    pid = va_arg(ap, pid_t);
    addr = va_arg(ap, void *);
    data = va_arg(ap, void *);
    va_end(ap);
    if (!real)
        real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");

    if (request == PTRACE_SETREGSET && (unsigned long)addr == NT_X86_XSTATE && data) {
        struct iovec *want = data;
        struct iovec full = { full_state, sizeof(full_state) };
        if (real(PTRACE_GETREGSET, pid, addr, &full) == 0 && full.iov_len > want->iov_len) {
            memcpy(full_state, want->iov_base, want->iov_len);
            return real(PTRACE_SETREGSET, pid, addr, &full);
        }
    }
    return real(request, pid, addr, data);
}
