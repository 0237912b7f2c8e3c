/* LD_PRELOAD shim for User-Mode Linux < 6.13 on hosts with a large XSAVE area (AVX-512, AMX).
 *
 * UML reads and writes its processes' FPU state with ptrace(PTRACE_GETREGSET/SETREGSET,
 * NT_X86_XSTATE) through an 832-byte buffer; where the host's XSAVE area is larger, the kernel
 * refuses the SET ("ptrace set fp regs failed, errno = 14") and UML panics. Here such calls go
 * through a full-size buffer remembered per UML buffer: GET fetches the full state and gives UML
 * its prefix; SET lays UML's prefix over the remembered full state and writes it back whole.
 * Calls with a buffer big enough pass straight through. Build: gcc -shared -fPIC -O2 -o shim.so
 * xsave_shim.c -ldl
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif
#define FULL_SIZE 16384 /* above any x86 XSAVE area so far (AMX: 11008) */
#define SLOTS 256

struct slot {
    void *uml_buffer;
    size_t full_length; /* what the kernel returned; 0 = not fetched yet */
    unsigned char full[FULL_SIZE];
};

static long (*real_ptrace)(int, pid_t, void *, void *);
static struct slot *slots[SLOTS];
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;

static struct slot *slot_for(void *uml_buffer) {
    int free_index = -1;
    for (int i = 0; i < SLOTS; i++) {
        if (slots[i] && slots[i]->uml_buffer == uml_buffer) return slots[i];
        if (!slots[i] && free_index < 0) free_index = i;
    }
    if (free_index < 0) free_index = (int)(((unsigned long)uml_buffer >> 4) % SLOTS); /* recycle */
    if (!slots[free_index]) slots[free_index] = calloc(1, sizeof(struct slot));
    if (!slots[free_index]) return NULL;
    slots[free_index]->uml_buffer = uml_buffer;
    slots[free_index]->full_length = 0;
    return slots[free_index];
}

long ptrace(enum __ptrace_request request, ...) {
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if (!real_ptrace) real_ptrace = (long (*)(int, pid_t, void *, void *))dlsym(RTLD_NEXT, "ptrace");
    if ((request == PTRACE_GETREGSET || request == PTRACE_SETREGSET) && (unsigned long)addr == NT_X86_XSTATE
        && data) {
        struct iovec *iov = data;
        if (iov->iov_len < FULL_SIZE) {
            pthread_mutex_lock(&lock);
            struct slot *s = slot_for(iov->iov_base);
            long result = -1;
            if (s) {
                struct iovec full = {s->full, FULL_SIZE};
                if (request == PTRACE_GETREGSET || s->full_length == 0) {
                    result = real_ptrace(PTRACE_GETREGSET, pid, addr, &full);
                    if (result == 0) s->full_length = full.iov_len;
                }
                if (request == PTRACE_GETREGSET) {
                    if (result == 0) {
                        size_t n = iov->iov_len < s->full_length ? iov->iov_len : s->full_length;
                        memcpy(iov->iov_base, s->full, n);
                        iov->iov_len = n;
                    }
                } else if (s->full_length) {
                    size_t n = iov->iov_len < s->full_length ? iov->iov_len : s->full_length;
                    memcpy(s->full, iov->iov_base, n);
                    full.iov_len = s->full_length;
                    result = real_ptrace(PTRACE_SETREGSET, pid, addr, &full);
                }
            }
            pthread_mutex_unlock(&lock);
            if (s) return result;
        }
    }
    return real_ptrace(request, pid, addr, data);
}
