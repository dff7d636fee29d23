/* The userspace engine's NFQUEUE I/O and release scheduling, in C.
 *
 * The consumer (nmpc_testbed/testbed/engines/userspace.py) spends most of its time on work that is
 * the same for every packet: reading the kernel's packet messages, finding the packet
 * id and arrival stamp, holding the verdict until its release time, writing verdicts.
 * This module does that work; the fate of each packet still comes from the direction's
 * Channel.offer (Python, nmpc_testbed/network/channel.py), which it calls for every packet, so
 * the lab and the sim decide with one piece of code. Anything but a plain single
 * delivery (a duplicate, a corrupted copy) goes to a Python callback, which holds it
 * here with hold().
 *
 * nmpc_testbed/testbed/engines/nfqueue_io.py has PythonIo, the same object in Python: the fallback
 * when this module is not built, and the reference its tests compare this one with.
 * The meaning of every method and attribute is documented there once.
 *
 * Built with the package by setup.py (an optional extension: where it does not compile,
 * the Python path runs), which passes the SHA-256 of this file as NFQIO_SOURCE_SHA256 so
 * a stale build is noticed.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <errno.h>
#include <math.h>
#include <poll.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include <linux/netfilter.h>
#include <linux/netfilter/nfnetlink.h>
#include <linux/netfilter/nfnetlink_queue.h>
#include <linux/netlink.h>

#ifndef NFQIO_SOURCE_SHA256
#define NFQIO_SOURCE_SHA256 "unknown"
#endif

#define MSG_TYPE_PACKET ((NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_PACKET)
#define MSG_TYPE_VERDICT ((NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_VERDICT)
#define HEADERS_LEN 20 /* nlmsghdr + nfgenmsg */
#define VERDICT_LEN 32 /* headers + one 12-byte NFQA_VERDICT_HDR attribute */
#define ETH_HLEN 14
#define MAX_QUEUES 8
#define RECV_VLEN 32
/* A whole copied packet (copy range 0xFFFF) and its attributes fit in one buffer. */
#define RECV_BUF_BYTES (65536 + 1024)
#define BATCH_BYTES 65536
#define DRAIN_MAX 256
/* The wake-up advance follows the median lateness of timed wake-ups, in these steps,
 * and never beyond the cap (a stalled machine must not make releases early forever). */
#define ADVANCE_STEP_NS 500
#define ADVANCE_CAP_NS 200000
/* Spinning, the advance goes up this many steps for one down: it follows the
 * 1 - 1 / (SPIN_UP_STEPS + 1) quantile of the lateness. */
#define SPIN_UP_STEPS 9
/* How late verdicts go out (sent - due), in bins of 10 us from -500 us; the first and
 * the last bin also hold everything beyond. */
#define LATENESS_BIN_NS 10000
#define LATENESS_FROM_NS (-500000)
#define LATENESS_BINS 256
/* add_queue(..., with_head=True): offer also gets the packet's first bytes, enough for
 * the IP and UDP headers and the loop's wire header (pairing). */
#define HEAD_BYTES 128

typedef struct {
    int64_t release; /* CLOCK_MONOTONIC ns */
    uint64_t tick;   /* order of holding: ties release in arrival order */
    int64_t packet_id; /* < 0: a frame to send on port -packet_id */
    PyObject *payload; /* NULL: a plain ACCEPT; else bytes (verdict payload or frame) */
    int queue;
} Entry;

typedef struct {
    int num;
    int with_head;
    PyObject *offer;
    int64_t last_arrival;
    uint64_t sent;
    int64_t held;
} Queue;

typedef struct {
    PyObject_HEAD
    int fd;
    PyObject *special;
    PyObject *inject;
    Queue queues[MAX_QUEUES];
    int nqueues;
    Entry *heap;
    size_t n, cap;
    uint64_t tick;
    unsigned char *batch;
    size_t batch_off;
    unsigned char *rbuf;
    struct mmsghdr msgs[RECV_VLEN];
    struct iovec iov[RECV_VLEN];
    long long lead_ns, quantum_ns, poll_ns, late_ns, real_minus_mono_ns;
    long long wake_advance_ns, not_before, last_read;
    /* > 0: a verdict due within this of a wake-up is sent on the nanosecond, by spinning
     * (not while the quantum batches); the wake-up's advance then follows the p90 of
     * its lateness and stays within this. */
    long long spin_ns;
    /* The mean gap between packets (any queue; each new gap weighs 1/16): the quantum
     * batches releases only while packets come closer together than it. */
    int64_t last_any_arrival, gap_ewma_ns;
    char lazy, adaptive; /* T_BOOL members */
    int busy, more;
    unsigned long long wakeups, late_releases, enobufs, parse_errors, verdict_errors;
    long long max_late_ns;
    int last_verdict_errno;
    unsigned long long lateness[LATENESS_BINS];
} Io;

static PyObject *str_release_s, *str_corrupted;

/* --------------------------------------------------------------------- small helpers */

static inline int64_t mono_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static inline uint16_t rd16(const unsigned char *p) { uint16_t v; memcpy(&v, p, 2); return v; }
static inline uint32_t rd32(const unsigned char *p) { uint32_t v; memcpy(&v, p, 4); return v; }
static inline uint32_t rd32be(const unsigned char *p) {
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}
static inline int64_t rd64be(const unsigned char *p) {
    return (int64_t)(((uint64_t)rd32be(p) << 32) | rd32be(p + 4));
}
static inline void wr32be(unsigned char *p, uint32_t v) {
    p[0] = v >> 24; p[1] = v >> 16; p[2] = v >> 8; p[3] = v;
}
static inline size_t align4(size_t n) { return (n + 3) & ~(size_t)3; }

static Queue *find_queue(Io *s, int num) {
    for (int i = 0; i < s->nqueues; i++)
        if (s->queues[i].num == num) return &s->queues[i];
    return NULL;
}

/* ------------------------------------------------------------------------------ heap */

static inline int entry_before(const Entry *a, const Entry *b) {
    return a->release < b->release || (a->release == b->release && a->tick < b->tick);
}

static int heap_push(Io *s, int64_t release, int queue, int64_t packet_id, PyObject *payload) {
    if (s->n == s->cap) {
        size_t cap = s->cap ? s->cap * 2 : 4096;
        Entry *h = PyMem_Realloc(s->heap, cap * sizeof(Entry));
        if (!h) { PyErr_NoMemory(); return -1; }
        s->heap = h;
        s->cap = cap;
    }
    Entry e = {release, ++s->tick, packet_id, payload, queue};
    Py_XINCREF(payload);
    size_t i = s->n++;
    while (i > 0) {
        size_t parent = (i - 1) / 2;
        if (!entry_before(&e, &s->heap[parent])) break;
        s->heap[i] = s->heap[parent];
        i = parent;
    }
    s->heap[i] = e;
    return 0;
}

static Entry heap_pop(Io *s) {
    Entry top = s->heap[0];
    Entry last = s->heap[--s->n];
    size_t i = 0, n = s->n;
    for (;;) {
        size_t child = 2 * i + 1;
        if (child >= n) break;
        if (child + 1 < n && entry_before(&s->heap[child + 1], &s->heap[child])) child++;
        if (!entry_before(&s->heap[child], &last)) break;
        s->heap[i] = s->heap[child];
        i = child;
    }
    if (n) s->heap[i] = last;
    return top;
}

/* -------------------------------------------------------------------------- verdicts */

static void send_now(Io *s, const unsigned char *data, size_t len);

/* Send the batched verdicts in one datagram. A refused send leaves those packets
 * queued in the kernel; it is counted (health shows it), never raised in the loop. */
static void flush(Io *s) {
    if (!s->batch_off) return;
    send_now(s, s->batch, s->batch_off);
    s->batch_off = 0;
}

static void write_headers(unsigned char *p, uint32_t len, int queue) {
    struct nlmsghdr h = {len, MSG_TYPE_VERDICT, NLM_F_REQUEST, 0, 0};
    memcpy(p, &h, sizeof h);
    p[16] = AF_UNSPEC;
    p[17] = NFNETLINK_V0;
    p[18] = (queue >> 8) & 0xFF;
    p[19] = queue & 0xFF;
}

static void write_attr_header(unsigned char *p, uint16_t len, uint16_t type) {
    memcpy(p, &len, 2);
    memcpy(p + 2, &type, 2);
}

static void pack_verdict(Io *s, int queue, uint32_t packet_id, uint32_t code) {
    if (s->batch_off + VERDICT_LEN > BATCH_BYTES) flush(s);
    unsigned char *p = s->batch + s->batch_off;
    write_headers(p, VERDICT_LEN, queue);
    write_attr_header(p + 20, 12, NFQA_VERDICT_HDR);
    wr32be(p + 24, code);
    wr32be(p + 28, packet_id);
    s->batch_off += VERDICT_LEN;
}

static void send_now(Io *s, const unsigned char *data, size_t len) {
    ssize_t r;
    do {
        r = send(s->fd, data, len, 0);
    } while (r < 0 && errno == EINTR);
    if (r < 0) {
        s->verdict_errors++;
        s->last_verdict_errno = errno;
    }
}

/* An ACCEPT whose packet the kernel replaces with ``data`` (a corrupted copy). */
static int pack_verdict_payload(Io *s, int queue, uint32_t packet_id, const char *data,
                                size_t len) {
    size_t attr_len = 4 + len;
    size_t total = VERDICT_LEN + align4(attr_len);
    if (attr_len > 0xFFFF) {
        PyErr_Format(PyExc_ValueError, "a verdict payload of %zu bytes does not fit a "
                     "netlink attribute", len);
        return -1;
    }
    unsigned char *p, *own = NULL;
    if (total > BATCH_BYTES) { /* too big to batch: on its own, after what is batched */
        flush(s);
        own = PyMem_Malloc(total);
        if (!own) { PyErr_NoMemory(); return -1; }
        p = own;
    } else {
        if (s->batch_off + total > BATCH_BYTES) flush(s);
        p = s->batch + s->batch_off;
    }
    write_headers(p, (uint32_t)total, queue);
    write_attr_header(p + 20, 12, NFQA_VERDICT_HDR);
    wr32be(p + 24, NF_ACCEPT);
    wr32be(p + 28, packet_id);
    write_attr_header(p + 32, (uint16_t)attr_len, NFQA_PAYLOAD);
    memcpy(p + 36, data, len);
    memset(p + 36 + len, 0, total - 36 - len);
    if (own) {
        send_now(s, own, total);
        PyMem_Free(own);
    } else {
        s->batch_off += total;
    }
    return 0;
}

/* ---------------------------------------------------------------------------- packets */

/* sec * 1e9 + usec * 1e3, exact, then saturated: an absurd stamp becomes one far in
 * the future (or past), which the arrival clamps then replace, as Python's big ints
 * would be. */
static int64_t stamp_ns(int64_t sec, int64_t usec) {
    const __int128 far = INT64_MAX / 4;
    __int128 t = (__int128)sec * 1000000000 + (__int128)usec * 1000;
    return (int64_t)(t > far ? far : t < -far ? -far : t);
}

/* One NFQNL_MSG_PACKET message in b[start:end]: its fate from Channel.offer.
 * 0 done (a malformed message is counted and skipped: returns 1), -1 a Python error. */
static int packet(Io *s, const unsigned char *b, size_t start, size_t end, int64_t recv_ns) {
    if (end - start < HEADERS_LEN) { s->parse_errors++; return 1; }
    int queue = (b[start + 18] << 8) | b[start + 19];
    int64_t packet_id = -1, ts_ns = 0, cap_len = -1;
    size_t payload_len = 0, payload_at = 0;
    size_t off = start + HEADERS_LEN;
    while (off + 4 <= end) {
        uint16_t alen = rd16(b + off), atype = rd16(b + off + 2) & 0x3FFF;
        if (alen < 4 || off + alen > end) { s->parse_errors++; return 1; }
        if (atype == NFQA_PAYLOAD) {
            payload_len = alen - 4;
            payload_at = off + 4;
        } else if (atype == NFQA_PACKET_HDR && alen >= 4 + 7) {
            packet_id = rd32be(b + off + 4);
        } else if (atype == NFQA_TIMESTAMP && alen >= 4 + 16) {
            ts_ns = stamp_ns(rd64be(b + off + 4), rd64be(b + off + 12));
        } else if (atype == NFQA_CAP_LEN && alen >= 8) {
            cap_len = rd32be(b + off + 4);
        }
        off += align4(alen);
    }
    if (packet_id < 0) { s->parse_errors++; return 1; }
    int64_t original_len = cap_len >= 0 ? cap_len : (int64_t)payload_len;
    Queue *q = find_queue(s, queue);
    if (!q) { /* a queue we did not ask for: not ours to pass */
        pack_verdict(s, queue, (uint32_t)packet_id, NF_DROP);
        return 0;
    }
    int64_t arrival = ts_ns ? ts_ns - s->real_minus_mono_ns : recv_ns;
    if (arrival > recv_ns) arrival = recv_ns;
    if (arrival < q->last_arrival) arrival = q->last_arrival;
    q->last_arrival = arrival;
    if (s->last_any_arrival) {
        int64_t gap = arrival - s->last_any_arrival;
        s->gap_ewma_ns += ((gap > 0 ? gap : 0) - s->gap_ewma_ns) / 16;
    }
    if (arrival > s->last_any_arrival) s->last_any_arrival = arrival;

    PyObject *args[3] = {NULL, NULL, NULL};
    size_t nargs = q->with_head ? 3 : 2;
    args[0] = PyFloat_FromDouble((double)arrival / 1e9);
    args[1] = PyLong_FromLongLong(original_len + ETH_HLEN);
    if (q->with_head)
        args[2] = PyBytes_FromStringAndSize((const char *)b + payload_at,
                                            payload_len < HEAD_BYTES ? payload_len : HEAD_BYTES);
    PyObject *res = NULL;
    if (args[0] && args[1] && (!q->with_head || args[2]))
        res = PyObject_Vectorcall(q->offer, args, nargs, NULL);
    Py_XDECREF(args[0]);
    Py_XDECREF(args[1]);
    Py_XDECREF(args[2]);
    if (!res) return -1;
    PyObject *seq = PySequence_Fast(res, "Channel.offer must return a list");
    if (!seq) { Py_DECREF(res); return -1; }
    Py_ssize_t count = PySequence_Fast_GET_SIZE(seq);
    int rc = 0;
    if (count == 0) {
        pack_verdict(s, queue, (uint32_t)packet_id, NF_DROP);
    } else {
        int plain = 0;
        double release_s = 0.0;
        if (count == 1) {
            PyObject *d = PySequence_Fast_GET_ITEM(seq, 0);
            PyObject *c = PyObject_GetAttr(d, str_corrupted);
            int corrupted = c ? PyObject_IsTrue(c) : -1;
            Py_XDECREF(c);
            if (corrupted < 0) { rc = -1; goto done; }
            if (!corrupted) {
                PyObject *r = PyObject_GetAttr(d, str_release_s);
                if (!r) { rc = -1; goto done; }
                release_s = PyFloat_AsDouble(r);
                Py_DECREF(r);
                if (release_s == -1.0 && PyErr_Occurred()) { rc = -1; goto done; }
                plain = 1;
            }
        }
        if (plain) {
            double ns = release_s * 1e9;
            if (!isfinite(ns) || fabs(ns) > 9.2e18) {
                PyErr_Format(PyExc_ValueError, "Channel.offer gave release_s %R", 
                             PySequence_Fast_GET_ITEM(seq, 0));
                rc = -1;
                goto done;
            }
            if (heap_push(s, (int64_t)ns, queue, packet_id, NULL) < 0) { rc = -1; goto done; }
            q->held++;
        } else {
            PyObject *message = PyBytes_FromStringAndSize((const char *)b + start, end - start);
            if (!message) { rc = -1; goto done; }
            PyObject *r = PyObject_CallFunction(s->special, "iLOO", queue, (long long)packet_id,
                                                seq, message);
            Py_DECREF(message);
            if (!r) { rc = -1; goto done; }
            Py_DECREF(r);
        }
    }
done:
    Py_DECREF(seq);
    Py_DECREF(res);
    return rc;
}

/* One datagram from the netlink socket: packet messages, or errors about our verdicts.
 * 0 done (the first malformed message ends it, counted; so do bytes left over that
 * make no whole message), -1 a Python error. */
static int datagram(Io *s, const unsigned char *b, size_t n, int64_t recv_ns) {
    size_t off = 0;
    if (n < sizeof(struct nlmsghdr)) { s->parse_errors++; return 0; }
    while (off + sizeof(struct nlmsghdr) <= n) {
        uint32_t len = rd32(b + off);
        uint16_t type = rd16(b + off + 4);
        if (len < sizeof(struct nlmsghdr) || off + len > n) { s->parse_errors++; return 0; }
        if (type == MSG_TYPE_PACKET) {
            int r = packet(s, b, off, off + len, recv_ns);
            if (r < 0) return -1;
            if (r > 0) return 0;
        } else if (type == NLMSG_ERROR) {
            if (len < sizeof(struct nlmsghdr) + 4) { s->parse_errors++; return 0; }
            int32_t code;
            memcpy(&code, b + off + 16, 4);
            if (code) {
                s->verdict_errors++;
                s->last_verdict_errno = -code;
            }
        }
        off += align4(len);
    }
    if (off < n) s->parse_errors++; /* bytes left over that are no whole message */
    return 0;
}

/* Read and handle up to ``max`` datagrams; s->more says whether more may be waiting. */
static int drain(Io *s, int max) {
    int total = 0;
    s->more = 0;
    while (total < max) {
        for (int i = 0; i < RECV_VLEN; i++) s->msgs[i].msg_hdr.msg_flags = 0;
        int got = recvmmsg(s->fd, s->msgs, RECV_VLEN, MSG_DONTWAIT, NULL);
        if (got < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK) break;
            if (errno == EINTR) continue;
            if (errno == ENOBUFS) {
                /* The kernel could not hand us packets and dropped them (it counts them
                 * per queue as user_dropped). */
                s->enobufs++;
                total++;
                continue;
            }
            flush(s);
            PyErr_SetFromErrno(PyExc_OSError);
            return -1;
        }
        int64_t now = mono_ns();
        for (int i = 0; i < got; i++) {
            if (s->msgs[i].msg_hdr.msg_flags & MSG_TRUNC) { s->parse_errors++; continue; }
            if (datagram(s, s->rbuf + (size_t)i * RECV_BUF_BYTES, s->msgs[i].msg_len, now) < 0) {
                flush(s);
                return -1;
            }
        }
        total += got;
        if (got < RECV_VLEN) break;
        s->more = total >= max;
    }
    flush(s);
    return 0;
}

/* Release everything due at or before ``limit`` (CLOCK_MONOTONIC ns). */
static int release(Io *s, int64_t limit) {
    int64_t now = mono_ns();
    int64_t late_after = now - s->late_ns;
    int rc = 0;
    while (s->n && s->heap[0].release <= limit) {
        Entry e = heap_pop(s);
        int64_t bin = (now - (e.release - s->lead_ns) - LATENESS_FROM_NS) / LATENESS_BIN_NS;
        s->lateness[bin < 0 ? 0 : bin >= LATENESS_BINS ? LATENESS_BINS - 1 : bin]++;
        if (e.release < late_after) {
            s->late_releases++;
            if (late_after - e.release > s->max_late_ns) s->max_late_ns = late_after - e.release;
        }
        Queue *q = find_queue(s, e.queue);
        if (q) q->held--;
        if (!e.payload) {
            if (q) q->sent++;
            pack_verdict(s, e.queue, (uint32_t)e.packet_id, NF_ACCEPT);
        } else if (e.packet_id < 0) {
            PyObject *r = rc ? NULL : PyObject_CallFunction(s->inject, "iLO", e.queue,
                                                             (long long)-e.packet_id,
                                                             e.payload);
            if (!r) {
                rc = -1;
            } else {
                int sent = PyObject_IsTrue(r);
                Py_DECREF(r);
                if (sent < 0) rc = -1;
                else if (sent && q) q->sent++;
            }
        } else {
            char *data;
            Py_ssize_t len;
            if (PyBytes_AsStringAndSize(e.payload, &data, &len) < 0 ||
                pack_verdict_payload(s, e.queue, (uint32_t)e.packet_id, data, (size_t)len) < 0)
                rc = -1;
            else if (q)
                q->sent++;
        }
        Py_XDECREF(e.payload);
        if (rc) break;
    }
    flush(s);
    return rc;
}

/* ------------------------------------------------------------------------ the object */

static int Io_init(Io *s, PyObject *args, PyObject *kw) {
    static char *names[] = {"fd", "special", "inject", "lead_ns", "quantum_ns", "poll_ns",
                            "late_ns", NULL};
    int fd;
    PyObject *special, *inject;
    long long lead = 0, quantum = 0, poll = 500000, late = 500000;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "iOO|$LLLL", names, &fd, &special, &inject,
                                     &lead, &quantum, &poll, &late))
        return -1;
    if (!PyCallable_Check(special) || !PyCallable_Check(inject)) {
        PyErr_SetString(PyExc_TypeError, "special and inject must be callable");
        return -1;
    }
    if (s->batch) {
        PyErr_SetString(PyExc_RuntimeError, "Io is initialised once");
        return -1;
    }
    s->batch = PyMem_Malloc(BATCH_BYTES);
    s->rbuf = PyMem_Malloc((size_t)RECV_VLEN * RECV_BUF_BYTES);
    if (!s->batch || !s->rbuf) { PyErr_NoMemory(); return -1; }
    for (int i = 0; i < RECV_VLEN; i++) {
        s->iov[i].iov_base = s->rbuf + (size_t)i * RECV_BUF_BYTES;
        s->iov[i].iov_len = RECV_BUF_BYTES;
        memset(&s->msgs[i], 0, sizeof s->msgs[i]);
        s->msgs[i].msg_hdr.msg_iov = &s->iov[i];
        s->msgs[i].msg_hdr.msg_iovlen = 1;
    }
    s->fd = fd;
    Py_INCREF(special);
    s->special = special;
    Py_INCREF(inject);
    s->inject = inject;
    s->lead_ns = lead;
    s->quantum_ns = quantum;
    s->poll_ns = poll;
    s->late_ns = late;
    s->adaptive = 1;
    s->not_before = s->last_read = mono_ns();
    s->gap_ewma_ns = 1000000000LL;
    return 0;
}

static int Io_traverse(Io *s, visitproc visit, void *arg) {
    Py_VISIT(s->special);
    Py_VISIT(s->inject);
    for (int i = 0; i < s->nqueues; i++) Py_VISIT(s->queues[i].offer);
    for (size_t i = 0; i < s->n; i++) Py_VISIT(s->heap[i].payload);
    return 0;
}

static int Io_clear(Io *s) {
    Py_CLEAR(s->special);
    Py_CLEAR(s->inject);
    for (int i = 0; i < s->nqueues; i++) Py_CLEAR(s->queues[i].offer);
    s->nqueues = 0;
    for (size_t i = 0; i < s->n; i++) Py_CLEAR(s->heap[i].payload);
    s->n = 0;
    return 0;
}

static void Io_dealloc(Io *s) {
    PyObject_GC_UnTrack(s);
    Io_clear(s);
    PyMem_Free(s->heap);
    PyMem_Free(s->batch);
    PyMem_Free(s->rbuf);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static int enter(Io *s) {
    if (!s->batch) {
        PyErr_SetString(PyExc_RuntimeError, "Io was not initialised");
        return -1;
    }
    if (s->busy) {
        PyErr_SetString(PyExc_RuntimeError, "Io re-entered from one of its callbacks");
        return -1;
    }
    s->busy = 1;
    return 0;
}

static PyObject *Io_add_queue(Io *s, PyObject *args, PyObject *kwargs) {
    static char *kwlist[] = {"queue", "offer", "with_head", NULL};
    int num, with_head = 0;
    PyObject *offer;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "iO|p", kwlist, &num, &offer, &with_head))
        return NULL;
    if (num < 0 || num > 0xFFFF) return PyErr_Format(PyExc_ValueError, "queue %d", num);
    if (!PyCallable_Check(offer)) return PyErr_Format(PyExc_TypeError, "offer not callable");
    Queue *q = find_queue(s, num);
    if (!q) {
        if (s->nqueues == MAX_QUEUES)
            return PyErr_Format(PyExc_ValueError, "at most %d queues", MAX_QUEUES);
        q = &s->queues[s->nqueues++];
        memset(q, 0, sizeof *q);
        q->num = num;
    }
    Py_INCREF(offer);
    Py_XSETREF(q->offer, offer);
    q->with_head = with_head;
    Py_RETURN_NONE;
}

static PyObject *Io_handle(Io *s, PyObject *args) {
    Py_buffer data;
    long long recv_ns;
    if (!PyArg_ParseTuple(args, "y*L", &data, &recv_ns)) return NULL;
    if (enter(s) < 0) { PyBuffer_Release(&data); return NULL; }
    int r = datagram(s, data.buf, (size_t)data.len, recv_ns);
    s->busy = 0;
    PyBuffer_Release(&data);
    if (r < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Io_drain(Io *s, PyObject *unused) {
    if (enter(s) < 0) return NULL;
    int r = drain(s, DRAIN_MAX);
    s->last_read = mono_ns();
    s->busy = 0;
    if (r < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Io_release(Io *s, PyObject *args) {
    long long limit;
    if (!PyArg_ParseTuple(args, "L", &limit)) return NULL;
    if (enter(s) < 0) return NULL;
    int r = release(s, limit);
    s->busy = 0;
    if (r < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Io_hold(Io *s, PyObject *args) {
    long long release_ns, packet_id;
    int queue;
    PyObject *payload;
    if (!PyArg_ParseTuple(args, "LiLO", &release_ns, &queue, &packet_id, &payload)) return NULL;
    Queue *q = find_queue(s, queue);
    if (!q) return PyErr_Format(PyExc_ValueError, "hold on queue %d, which was not added", queue);
    if (payload == Py_None) {
        payload = NULL;
        if (packet_id < 0)
            return PyErr_Format(PyExc_ValueError, "a frame (packet id %lld) needs its bytes",
                                packet_id);
    } else if (!PyBytes_Check(payload)) {
        return PyErr_Format(PyExc_TypeError, "payload must be bytes or None, not %.80s",
                            Py_TYPE(payload)->tp_name);
    }
    if (packet_id > 0xFFFFFFFFLL)
        return PyErr_Format(PyExc_ValueError, "packet id %lld beyond 32 bits", packet_id);
    if (heap_push(s, release_ns, queue, packet_id, payload) < 0) return NULL;
    q->held++;
    Py_RETURN_NONE;
}

static PyObject *Io_verdict(Io *s, PyObject *args) {
    int queue;
    unsigned int packet_id, code;
    if (!PyArg_ParseTuple(args, "iII", &queue, &packet_id, &code)) return NULL;
    pack_verdict(s, queue, packet_id, code);
    Py_RETURN_NONE;
}

static PyObject *Io_flush(Io *s, PyObject *unused) {
    flush(s);
    Py_RETURN_NONE;
}

static int cmp_entries(const void *a, const void *b) {
    const Entry *x = a, *y = b;
    return entry_before(x, y) ? -1 : entry_before(y, x) ? 1 : 0;
}

static PyObject *Io_held(Io *s, PyObject *unused) {
    Entry *copy = PyMem_Malloc((s->n ? s->n : 1) * sizeof(Entry));
    if (!copy) return PyErr_NoMemory();
    memcpy(copy, s->heap, s->n * sizeof(Entry));
    qsort(copy, s->n, sizeof(Entry), cmp_entries);
    PyObject *out = PyList_New((Py_ssize_t)s->n);
    for (size_t i = 0; out && i < s->n; i++) {
        PyObject *t = Py_BuildValue("LKiLO", (long long)copy[i].release,
                                    (unsigned long long)copy[i].tick, copy[i].queue,
                                    (long long)copy[i].packet_id,
                                    copy[i].payload ? copy[i].payload : Py_None);
        if (!t) { Py_CLEAR(out); break; }
        PyList_SET_ITEM(out, (Py_ssize_t)i, t);
    }
    PyMem_Free(copy);
    return out;
}

static PyObject *Io_queue_stats(Io *s, PyObject *args) {
    int num;
    if (!PyArg_ParseTuple(args, "i", &num)) return NULL;
    Queue *q = find_queue(s, num);
    if (!q) return PyErr_Format(PyExc_KeyError, "queue %d was not added", num);
    return Py_BuildValue("{sKsLsL}", "sent", (unsigned long long)q->sent, "held",
                         (long long)q->held, "last_arrival_ns", (long long)q->last_arrival);
}

static PyObject *Io_stats(Io *s, PyObject *unused) {
    PyObject *hist = PyList_New(LATENESS_BINS);
    for (int i = 0; hist && i < LATENESS_BINS; i++) {
        PyObject *v = PyLong_FromUnsignedLongLong(s->lateness[i]);
        if (!v) { Py_CLEAR(hist); break; }
        PyList_SET_ITEM(hist, i, v);
    }
    if (!hist) return NULL;
    return Py_BuildValue("{sKsKsLsKsKsKsisLsLsN}", "wakeups", s->wakeups, "late_releases",
                         s->late_releases, "max_late_ns", s->max_late_ns, "enobufs", s->enobufs,
                         "parse_errors", s->parse_errors, "verdict_errors", s->verdict_errors,
                         "last_verdict_errno", s->last_verdict_errno, "wake_advance_ns",
                         s->wake_advance_ns, "held", (long long)s->n, "lateness_hist", hist);
}

/* The loop: release, read, sleep until the next release, read or ``until_ns``; return
 * the fds of ``rfds`` that became readable (an empty list at ``until_ns`` or a signal). */
static PyObject *Io_run(Io *s, PyObject *args) {
    PyObject *rfds;
    long long until;
    if (!PyArg_ParseTuple(args, "OL", &rfds, &until)) return NULL;
    PyObject *fast = PySequence_Fast(rfds, "rfds must be a sequence of file descriptors");
    if (!fast) return NULL;
    Py_ssize_t nr = PySequence_Fast_GET_SIZE(fast);
    struct pollfd *pfd = PyMem_Malloc((size_t)(nr + 1) * sizeof *pfd);
    if (!pfd) { Py_DECREF(fast); return PyErr_NoMemory(); }
    for (Py_ssize_t i = 0; i < nr; i++) {
        int fd = PyObject_AsFileDescriptor(PySequence_Fast_GET_ITEM(fast, i));
        if (fd < 0) { PyMem_Free(pfd); Py_DECREF(fast); return NULL; }
        pfd[i + 1].fd = fd;
        pfd[i + 1].events = POLLIN;
    }
    Py_DECREF(fast);
    if (enter(s) < 0) { PyMem_Free(pfd); return NULL; }
    pfd[0].events = POLLIN;
    PyObject *out = NULL;
    for (;;) {
        int64_t now = mono_ns();
        int64_t advance = s->wake_advance_ns;
        int64_t quantum = s->gap_ewma_ns < s->quantum_ns ? s->quantum_ns : 0;
        int64_t ahead = s->lead_ns + (quantum / 2 > advance ? quantum / 2 : advance);
        if (s->n && s->heap[0].release <= now + ahead) {
            int64_t limit = now + ahead;
            if (s->spin_ns > 0 && !quantum) {
                const int64_t due = s->heap[0].release - s->lead_ns;
                while (now < due && due - now <= s->spin_ns)
                    now = mono_ns();
                limit = now + s->lead_ns;
            }
            if (release(s, limit) < 0) break;
            s->not_before = now + quantum;
        }
        int lazy = s->lazy && s->n;
        /* Arrival times are the kernel's stamps: packets may wait in the socket (far less
         * than any delay while lazy), so reads go with the wake-ups releases need. */
        if ((lazy && now >= s->last_read + s->poll_ns / 2) || s->more) {
            /* A bounded batch, then back to releasing: reading never holds up a release
             * for longer than one batch takes. */
            if (drain(s, RECV_VLEN) < 0) break;
            now = s->last_read = mono_ns();
            if (s->more) continue;
        }
        if (now >= until) { out = PyList_New(0); break; }
        int64_t wait = until - now;
        if (s->n) {
            int64_t at = s->heap[0].release - s->lead_ns - advance;
            if (at < s->not_before) at = s->not_before;
            if (at - now < wait) wait = at - now;
            if (lazy && s->last_read + s->poll_ns - now < wait) wait = s->last_read + s->poll_ns - now;
        }
        if (wait < 0) wait = 0;
        pfd[0].fd = lazy ? -1 : s->fd;
        struct timespec ts = {wait / 1000000000LL, wait % 1000000000LL};
        s->wakeups++;
        int r = ppoll(pfd, (nfds_t)(nr + 1), &ts, NULL);
        if (r < 0) {
            if (errno != EINTR) { PyErr_SetFromErrno(PyExc_OSError); break; }
            if (PyErr_CheckSignals() < 0) break;
            out = PyList_New(0); /* let the caller look at what the handler changed */
            break;
        }
        if (r == 0 && wait > 0 && s->adaptive) {
            /* Follow the median lateness of timed wake-ups (spinning, its p90): that much
             * earlier, next time. */
            int64_t late = mono_ns() - (now + wait);
            /* spinning, up SPIN_UP_STEPS for one down: most wake-ups come early */
            if (late > s->wake_advance_ns)
                s->wake_advance_ns += ADVANCE_STEP_NS * (s->spin_ns > 0 ? SPIN_UP_STEPS : 1);
            else if (s->wake_advance_ns >= ADVANCE_STEP_NS) s->wake_advance_ns -= ADVANCE_STEP_NS;
            const long long cap =
                s->spin_ns > 0 && s->spin_ns < ADVANCE_CAP_NS ? s->spin_ns : ADVANCE_CAP_NS;
            if (s->wake_advance_ns > cap) s->wake_advance_ns = cap;
        }
        if (r == 0) continue;
        if (pfd[0].fd >= 0 && pfd[0].revents) {
            if (drain(s, RECV_VLEN) < 0) break;
            s->last_read = mono_ns();
        }
        int any = 0;
        for (Py_ssize_t i = 1; i <= nr; i++) any |= pfd[i].revents != 0;
        if (any) {
            out = PyList_New(0);
            for (Py_ssize_t i = 1; out && i <= nr; i++) {
                if (!pfd[i].revents) continue;
                PyObject *fd = PyLong_FromLong(pfd[i].fd);
                if (!fd || PyList_Append(out, fd) < 0) Py_CLEAR(out);
                Py_XDECREF(fd);
            }
            break;
        }
    }
    s->busy = 0;
    PyMem_Free(pfd);
    return out;
}

static PyMethodDef Io_methods[] = {
    {"add_queue", (PyCFunction)(void (*)(void))Io_add_queue, METH_VARARGS | METH_KEYWORDS,
     "add_queue(queue, offer, with_head=False)"},
    {"run", (PyCFunction)Io_run, METH_VARARGS, "run(rfds, until_ns) -> ready fds"},
    {"handle", (PyCFunction)Io_handle, METH_VARARGS, "handle(datagram, recv_ns)"},
    {"drain", (PyCFunction)Io_drain, METH_NOARGS, "drain()"},
    {"release", (PyCFunction)Io_release, METH_VARARGS, "release(limit_ns)"},
    {"hold", (PyCFunction)Io_hold, METH_VARARGS, "hold(release_ns, queue, packet_id, payload)"},
    {"verdict", (PyCFunction)Io_verdict, METH_VARARGS, "verdict(queue, packet_id, code)"},
    {"flush", (PyCFunction)Io_flush, METH_NOARGS, "flush()"},
    {"held", (PyCFunction)Io_held, METH_NOARGS, "held() -> [(release, tick, queue, id, payload)]"},
    {"queue_stats", (PyCFunction)Io_queue_stats, METH_VARARGS, "queue_stats(queue) -> dict"},
    {"stats", (PyCFunction)Io_stats, METH_NOARGS, "stats() -> dict"},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef Io_members[] = {
    {"lead_ns", T_LONGLONG, offsetof(Io, lead_ns), 0, NULL},
    {"quantum_ns", T_LONGLONG, offsetof(Io, quantum_ns), 0, NULL},
    {"poll_ns", T_LONGLONG, offsetof(Io, poll_ns), 0, NULL},
    {"late_ns", T_LONGLONG, offsetof(Io, late_ns), 0, NULL},
    {"real_minus_mono_ns", T_LONGLONG, offsetof(Io, real_minus_mono_ns), 0, NULL},
    {"wake_advance_ns", T_LONGLONG, offsetof(Io, wake_advance_ns), 0, NULL},
    {"spin_ns", T_LONGLONG, offsetof(Io, spin_ns), 0, NULL},
    {"lazy", T_BOOL, offsetof(Io, lazy), 0, NULL},
    {"adaptive", T_BOOL, offsetof(Io, adaptive), 0, NULL},
    {"fd", T_INT, offsetof(Io, fd), READONLY, NULL},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject IoType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "nmpc_testbed.testbed.engines._nfqueue_io.Io",
    .tp_basicsize = sizeof(Io),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "NFQUEUE I/O and release scheduling (see nfqueue_io.PythonIo)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Io_init,
    .tp_dealloc = (destructor)Io_dealloc,
    .tp_traverse = (traverseproc)Io_traverse,
    .tp_clear = (inquiry)Io_clear,
    .tp_methods = Io_methods,
    .tp_members = Io_members,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_nfqueue_io",
    "The userspace engine's NFQUEUE I/O in C (see nmpc_testbed/testbed/engines/nfqueue_io.py).", -1, NULL,
};

PyMODINIT_FUNC PyInit__nfqueue_io(void) {
    str_release_s = PyUnicode_InternFromString("release_s");
    str_corrupted = PyUnicode_InternFromString("corrupted");
    if (!str_release_s || !str_corrupted || PyType_Ready(&IoType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&IoType);
    if (PyModule_AddObject(m, "Io", (PyObject *)&IoType) < 0 ||
        PyModule_AddStringConstant(m, "source_sha256", NFQIO_SOURCE_SHA256) < 0 ||
        PyModule_AddIntConstant(m, "BATCH_BYTES", BATCH_BYTES) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
