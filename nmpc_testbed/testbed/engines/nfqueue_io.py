"""The consumer's NFQUEUE I/O and release scheduling: in C when built, else in Python.

What this part does for the userspace engine's consumer: read the kernel's packet
messages, ask the direction's ``Channel.offer`` what happens to each packet (its fate
always comes from ``nmpc_testbed.network.channel``), hold the verdicts in a heap ordered by
(release time, order of holding), send the due ones batched, and sleep until the next
release. Everything but a plain single delivery (a duplicated or corrupted packet) goes
to the consumer's ``special`` callback, which holds what it wants sent with ``hold``.

Two implementations with one interface: ``_nfqueue_io.Io`` (C, ``_nfqueue_io.c``, built
with the package by setup.py where it compiles; recvmmsg, no Python object per packet besides offer's own) and
``PythonIo`` below, the fallback where the C module is not built or is stale. The
tests feed both the same datagrams and compare every verdict.

``Io(fd, special, inject, *, lead_ns, quantum_ns, poll_ns, late_ns)``:
- ``fd``: the NFQUEUE netlink socket (blocking sends; reads use MSG_DONTWAIT).
- ``special(queue, packet_id, deliveries, message: bytes)``: a packet whose deliveries
  are not one uncorrupted copy; ``message`` is its whole netlink message.
- ``inject(queue, ifindex, frame) -> bool``: send a held frame (a duplicate's copy) on
  a port; False if it could not be sent (then it does not count as sent).
- ``add_queue(queue, offer, with_head=False)``: a queue and its ``Channel.offer``;
  packets of queues not added are dropped. ``with_head``: ``offer`` also gets the
  packet's first 128 bytes (IP and UDP headers and the loop's wire header: pairing).
- ``run(rfds, until_ns) -> list[int]``: the loop. Returns the fds of ``rfds`` that are
  readable, or [] at ``until_ns`` (CLOCK_MONOTONIC) or after a signal.
- ``handle(datagram, recv_ns)``, ``drain()``, ``release(limit_ns)``, ``hold(release_ns,
  queue, packet_id, payload)``, ``verdict(queue, packet_id, code)``, ``flush()``: the
  steps of the loop, also for the consumer's own use (packets read while it waited for
  a config ACK) and for tests. ``hold`` with ``payload`` bytes: a verdict carrying that
  packet (corrupted), or with a negative ``packet_id``, the frame ``inject`` sends on
  port ``-packet_id``.
- ``held()``: the held entries (release_ns, tick, queue, packet_id, payload) in release
  order; ``queue_stats(queue)``: sent, held, last_arrival_ns; ``stats()``: wakeups,
  late_releases, max_late_ns, enobufs, parse_errors, verdict_errors,
  last_verdict_errno, wake_advance_ns, held, lateness_hist (``LATENESS_BINS``).
- Attributes: ``lazy`` (read the socket only with the wake-ups releases need, every
  ``poll_ns`` at the latest: safe while no packet can be due sooner than a few polls),
  ``real_minus_mono_ns`` (to turn the kernel's CLOCK_REALTIME stamps into
  CLOCK_MONOTONIC), ``adaptive``, ``wake_advance_ns`` and ``spin_ns`` (below),
  ``lead_ns``, ``quantum_ns``, ``poll_ns``, ``late_ns``.

How the loop sleeps (the delay error users see comes from here):
- a verdict is due ``lead_ns`` before its release time (the verdict-to-wire time);
- it wakes ``wake_advance_ns`` before the first verdict is due; with ``adaptive`` on,
  that advance follows the median lateness of its timed wake-ups (in 0.5 us steps, at
  most 200 us), so a machine that wakes late is met early by as much;
- with ``spin_ns`` > 0 (and the quantum not batching), a verdict due within ``spin_ns``
  of a wake-up is sent when it is due, to the clock's resolution, by spinning till then,
  and the advance follows the p90 of the lateness instead (nine steps up for one down,
  at most ``spin_ns``): a wake-up is then early nine times in ten, and the spin takes
  up what a sleep cannot do exactly;
- while packets come closer together than ``quantum_ns`` (their mean gap, each new gap
  weighing 1/16), a wake-up sends every verdict due within max(quantum / 2, advance),
  and the next one comes no sooner than ``quantum_ns`` later: at high rates the
  wake-ups (each costs some 10-20 us of CPU in this VM, whatever runs in it) stay
  bounded at 1 / quantum. At lower rates each verdict gets its own wake-up (measured at
  100 pps each way: the p10..p90 of the delay error 180 us wide with batching, 45 us
  without), and a wake-up sends what is due within the advance only;
- arrival times are the kernel's receive stamps, so while lazy the socket is read at
  wake-ups once half a poll has passed, and a wake-up of its own comes only when a
  whole poll passed without one.
"""

from __future__ import annotations

import errno
import hashlib
import heapq
import select
import socket
import struct
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from nmpc_testbed.core.ethernet import ETHERNET_HEADER_BYTES
from nmpc_testbed.testbed.engines import nfqueue as nq

SOURCE = Path(__file__).resolve().parent / "_nfqueue_io.c"
HEAD_BYTES = 128  # what offer gets of a packet with add_queue(..., with_head=True)
_NLMSG_LEN_TYPE = struct.Struct("=IH")
ADVANCE_STEP_NS = 500
ADVANCE_CAP_NS = 200_000
# Spinning, the advance goes up this many steps for one down: it follows the
# 1 - 1 / (SPIN_UP_STEPS + 1) quantile of the lateness (as in C).
SPIN_UP_STEPS = 9
# stats()["lateness_hist"]: how late verdicts went out (sent - due), in bins of 10 us
# from -500 us; the first and the last bin also hold everything beyond.
LATENESS_BIN_NS = 10_000
LATENESS_FROM_NS = -500_000
LATENESS_BINS = 256


def lateness_quantile_us(hist: Sequence[int], q: float) -> float | None:
    """The ``q`` quantile of a lateness histogram, in us (its bin's upper edge); None
    when it is empty."""
    need, seen = q * sum(hist), 0
    if not need:
        return None
    for i, n in enumerate(hist):
        seen += n
        if seen >= need:
            return (LATENESS_FROM_NS + (i + 1) * LATENESS_BIN_NS) / 1e3
    return None


def load_fast() -> tuple[Any | None, str]:
    """The C module if the package's build made it from the source as it is now, and a
    sentence saying which path the consumer runs and why.

    The module carries the SHA-256 of the source it was compiled from (setup.py). Where
    that source sits beside it (a checkout) they must agree, so a C file edited since the
    last build is never run stale; an installed package without its source trusts the
    module it was built with.
    """
    try:
        from nmpc_testbed.testbed.engines import _nfqueue_io as fast
    except ImportError as e:
        return None, (f"Python I/O path (the fallback): the C fast path is not built ({e}); "
                      "it is built with the package where a C compiler, Python's headers "
                      "and the Linux netfilter headers are present: reinstall with them, or "
                      "`make setup` in a checkout")
    try:
        current = hashlib.sha256(SOURCE.read_bytes()).hexdigest()
    except FileNotFoundError:
        current = fast.source_sha256
    except OSError:
        current = None
    if fast.source_sha256 != current:
        return None, ("Python I/O path (the fallback): the built C fast path is stale (built "
                      "from another version of _nfqueue_io.c); rebuild with `make setup` "
                      "(or `pip install -e .`)")
    return fast, "C I/O path (_nfqueue_io: recvmmsg, batched verdicts, Channel.offer per packet)"


def make_io(fd: int, special: Callable, inject: Callable, *, prefer: str = "auto",
            **timing: int) -> tuple[Any, str, str]:
    """(io, kind, note): the C Io when ``prefer`` is auto and it is usable, else PythonIo.

    ``kind`` is "c" or "python"; ``note`` says why (shown by health).
    """
    if prefer not in ("auto", "c", "python"):
        raise ValueError(f"io = {prefer!r} (allowed: auto, c, python)")
    if prefer == "python":
        return PythonIo(fd, special, inject, **timing), "python", "Python I/O path (asked for)"
    fast, note = load_fast()
    if fast is None:
        if prefer == "c":
            raise RuntimeError(note)
        return PythonIo(fd, special, inject, **timing), "python", note
    return fast.Io(fd, special, inject, **timing), "c", note


class PythonIo:
    """The C ``Io`` in Python: the same methods, attributes and verdict bytes."""

    BATCH_BYTES = 1 << 16
    DRAIN_MAX = 256  # datagrams a drain() reads at most
    READ_BATCH = 32  # and the loop between two looks at what is due

    def __init__(self, fd: int, special: Callable, inject: Callable, *, lead_ns: int = 0,
                 quantum_ns: int = 0, poll_ns: int = 500_000, late_ns: int = 500_000) -> None:
        self.fd = fd
        # A socket object over the same fd (not owning it) for recv_into and send.
        self._sock = socket.socket(fileno=fd)
        self.special = special
        self.inject = inject
        self.lead_ns, self.quantum_ns, self.poll_ns, self.late_ns = (lead_ns, quantum_ns,
                                                                     poll_ns, late_ns)
        self.lazy = False
        self.adaptive = True
        self.wake_advance_ns = 0
        self.spin_ns = 0
        self.real_minus_mono_ns = 0
        self.offers: dict[int, Callable] = {}
        self.with_head: set[int] = set()
        self._queues: dict[int, list[int]] = {}  # queue -> [sent, held, last_arrival_ns]
        self.heap: list[tuple[int, int, int, int, bytes | None]] = []
        self.tick = 0
        self.batch = bytearray(self.BATCH_BYTES)
        self.batch_off = 0
        self.buf = bytearray(1 << 17)
        self.parser = nq.PacketParser()
        self.not_before = self.last_read = time.monotonic_ns()
        self.last_any_arrival = 0
        self.gap_ewma_ns = 1_000_000_000
        self.wakeups = self.late_releases = self.max_late_ns = 0
        self.enobufs = self.parse_errors = self.verdict_errors = self.last_verdict_errno = 0
        self.lateness = [0] * LATENESS_BINS
        self._busy = False
        self.more = False

    def __del__(self) -> None:
        # The fd belongs to the caller's socket: let go of it without closing it.
        sock = getattr(self, "_sock", None)
        if sock is not None:
            sock.detach()

    # -- configuration, inspection ------------------------------------------------------

    def add_queue(self, queue: int, offer: Callable, with_head: bool = False) -> None:
        if not 0 <= queue <= 0xFFFF:
            raise ValueError(f"queue {queue}")
        self.offers[queue] = offer
        if with_head:
            self.with_head.add(queue)
        else:
            self.with_head.discard(queue)
        self._queues.setdefault(queue, [0, 0, 0])

    def held(self) -> list[tuple[int, int, int, int, bytes | None]]:
        return sorted(self.heap, key=lambda e: (e[0], e[1]))

    def queue_stats(self, queue: int) -> dict[str, int]:
        sent, held, last = self._queues[queue]
        return {"sent": sent, "held": held, "last_arrival_ns": last}

    def stats(self) -> dict[str, int]:
        return {"wakeups": self.wakeups, "late_releases": self.late_releases,
                "max_late_ns": self.max_late_ns, "enobufs": self.enobufs,
                "parse_errors": self.parse_errors, "verdict_errors": self.verdict_errors,
                "last_verdict_errno": self.last_verdict_errno,
                "wake_advance_ns": self.wake_advance_ns, "held": len(self.heap),
                "lateness_hist": list(self.lateness)}

    # -- verdicts -----------------------------------------------------------------------

    def verdict(self, queue: int, packet_id: int, code: int) -> None:
        if self.batch_off + nq.VERDICT_LEN > self.BATCH_BYTES:
            self.flush()
        self.batch_off = nq.pack_verdict_into(self.batch, self.batch_off, queue, packet_id, code)

    def _verdict_bytes(self, data: bytes) -> None:
        if len(data) > self.BATCH_BYTES:  # too big to batch: on its own, after the batch
            self.flush()
            self._send(data)
            return
        if self.batch_off + len(data) > self.BATCH_BYTES:
            self.flush()
        self.batch[self.batch_off:self.batch_off + len(data)] = data
        self.batch_off += len(data)

    def _send(self, data) -> None:
        try:
            self._sock.send(data)
        except OSError as e:
            # Those packets stay queued in the kernel; health shows the count.
            self.verdict_errors += 1
            self.last_verdict_errno = e.errno or 0

    def flush(self) -> None:
        if self.batch_off:
            self._send(memoryview(self.batch)[:self.batch_off])
            self.batch_off = 0

    def hold(self, release_ns: int, queue: int, packet_id: int, payload: bytes | None) -> None:
        if queue not in self._queues:
            raise ValueError(f"hold on queue {queue}, which was not added")
        if payload is None and packet_id < 0:
            raise ValueError(f"a frame (packet id {packet_id}) needs its bytes")
        if payload is not None and not isinstance(payload, bytes):
            raise TypeError(f"payload must be bytes or None, not {type(payload).__name__}")
        self.tick += 1
        self._queues[queue][1] += 1
        heapq.heappush(self.heap, (release_ns, self.tick, queue, packet_id, payload))

    def release(self, limit_ns: int) -> None:
        heap = self.heap
        pop = heapq.heappop
        queues = self._queues
        batch = self.batch
        pack = nq.pack_verdict_into
        accept = nq.NF_ACCEPT
        full = self.BATCH_BYTES - nq.VERDICT_LEN
        now = time.monotonic_ns()
        late_after = now - self.late_ns
        lateness = self.lateness
        top = LATENESS_BINS - 1
        base = now + self.lead_ns - LATENESS_FROM_NS
        while heap and heap[0][0] <= limit_ns:
            release, _, queue, packet_id, payload = pop(heap)
            b = (base - release) // LATENESS_BIN_NS  # below 0: bin 0 anyway, as in C
            lateness[0 if b < 0 else top if b > top else b] += 1
            if release < late_after:
                self.late_releases += 1
                self.max_late_ns = max(self.max_late_ns, late_after - release)
            q = queues[queue]
            q[1] -= 1
            if payload is None:  # the usual: a plain verdict, packed in place
                q[0] += 1
                if self.batch_off > full:
                    self.flush()
                self.batch_off = pack(batch, self.batch_off, queue, packet_id, accept)
            elif packet_id < 0:
                if self.inject(queue, -packet_id, payload):
                    q[0] += 1
            else:
                q[0] += 1
                self._verdict_bytes(nq.verdict(queue, packet_id, accept, payload))
        self.flush()

    # -- packets ------------------------------------------------------------------------

    def _packet(self, buf, start: int, end: int, recv_ns: int) -> None:
        queue, packet_id, ts_ns, payload_at, payload_len, original_len = self.parser.fields(
            buf, start, end)
        offer = self.offers.get(queue)
        if offer is None:  # a queue we did not ask for: not ours to pass
            self.verdict(queue, packet_id, nq.NF_DROP)
            return
        q = self._queues[queue]
        arrival = ts_ns - self.real_minus_mono_ns if ts_ns else recv_ns
        if arrival > recv_ns:
            arrival = recv_ns
        if arrival < q[2]:
            arrival = q[2]
        q[2] = arrival
        if self.last_any_arrival:
            step = max(arrival - self.last_any_arrival, 0) - self.gap_ewma_ns
            self.gap_ewma_ns += step // 16 if step >= 0 else -(-step // 16)  # as C divides
        if arrival > self.last_any_arrival:
            self.last_any_arrival = arrival
        if queue in self.with_head:
            head = bytes(buf[payload_at:payload_at + min(payload_len, HEAD_BYTES)])
            deliveries = offer(arrival / 1e9, original_len + ETHERNET_HEADER_BYTES, head)
        else:
            deliveries = offer(arrival / 1e9, original_len + ETHERNET_HEADER_BYTES)
        if not deliveries:
            self.verdict(queue, packet_id, nq.NF_DROP)
        elif len(deliveries) == 1 and not deliveries[0].corrupted:
            self.tick += 1
            q[1] += 1
            heapq.heappush(self.heap, (int(deliveries[0].release_s * 1e9), self.tick, queue,
                                       packet_id, None))
        else:
            self.special(queue, packet_id, deliveries, bytes(buf[start:end]))

    def handle(self, data, recv_ns: int) -> None:
        """One datagram: packet messages, or errors about our verdicts. The first
        unreadable message ends it (counted); so do bytes left over that make no whole
        message."""
        n = len(data)
        try:
            if n < nq.NLMSG_HDR.size:
                raise ValueError(f"a {n}-byte datagram holds no netlink message")
            length, msg_type = _NLMSG_LEN_TYPE.unpack_from(data, 0)
            if msg_type == nq.MSG_TYPE_PACKET and length == n:  # the usual: one packet
                self._packet(data, 0, n, recv_ns)
                return
            end = 0
            for msg in nq.split_messages(data, n):
                if msg.msg_type == nq.MSG_TYPE_PACKET:
                    self._packet(data, msg.offset, msg.offset + msg.length, recv_ns)
                elif msg.msg_type == nq.NLMSG_ERROR:
                    code = nq.error_code(data, msg)
                    if code:
                        self.verdict_errors += 1
                        self.last_verdict_errno = code
                end = msg.offset + ((msg.length + 3) & ~3)
            if end < n:
                raise ValueError(f"{n - end} bytes after the last whole message")
        except (ValueError, struct.error):
            # The kernel sent something we cannot read: count it, keep serving the rest.
            self.parse_errors += 1

    def drain(self) -> None:
        if self._busy:
            raise RuntimeError("PythonIo re-entered from one of its callbacks")
        self._busy = True
        try:
            self._drain(self.DRAIN_MAX)
        finally:
            self._busy = False
        self.last_read = time.monotonic_ns()

    def _drain(self, limit: int) -> None:
        """Read and handle up to ``limit`` datagrams; ``more`` says if more may wait."""
        recv_into = self._sock.recv_into
        buf = self.buf
        view = memoryview(buf)
        dontwait = socket.MSG_DONTWAIT
        header = _NLMSG_LEN_TYPE.unpack_from
        packet_type = nq.MSG_TYPE_PACKET
        mono = time.monotonic_ns
        self.more = False
        for _ in range(limit):
            try:
                n = recv_into(buf, 0, dontwait)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            except OSError as e:
                if e.errno == errno.ENOBUFS:
                    # The kernel could not hand us packets; it dropped them (and counts
                    # them as user_dropped per queue).
                    self.enobufs += 1
                    continue
                self.flush()
                raise
            try:
                length, msg_type = header(buf, 0)
                if msg_type == packet_type and length == n:  # the usual: one packet
                    self._packet(buf, 0, n, mono())
                    continue
            except (ValueError, struct.error):
                self.parse_errors += 1
                continue
            self.handle(view[:n], mono())
        else:
            self.more = True
        self.flush()

    # -- the loop -----------------------------------------------------------------------

    def run(self, rfds: Sequence[int], until_ns: int) -> list[int]:
        if self._busy:
            raise RuntimeError("PythonIo re-entered from one of its callbacks")
        self._busy = True
        try:
            return self._run(list(rfds), until_ns)
        finally:
            self._busy = False

    def _run(self, rfds: list[int], until_ns: int) -> list[int]:
        heap = self.heap
        mono = time.monotonic_ns
        sel = select.select
        fd = self.fd
        with_nl = [fd, *rfds]
        while True:
            now = mono()
            advance = self.wake_advance_ns
            quantum = self.quantum_ns if self.gap_ewma_ns < self.quantum_ns else 0
            ahead = self.lead_ns + max(quantum // 2, advance)
            if heap and heap[0][0] <= now + ahead:
                limit = now + ahead
                if self.spin_ns > 0 and not quantum:
                    due = heap[0][0] - self.lead_ns
                    while now < due and due - now <= self.spin_ns:
                        now = mono()
                    limit = now + self.lead_ns
                self.release(limit)
                self.not_before = now + quantum
            lazy = self.lazy and heap
            if (lazy and now >= self.last_read + self.poll_ns // 2) or self.more:
                # A bounded batch, then back to releasing: reading never holds up a
                # release for longer than one batch takes.
                self._drain(self.READ_BATCH)
                now = self.last_read = mono()
                if self.more:
                    continue
            if now >= until_ns:
                return []
            wait = until_ns - now
            if heap:
                wait = min(wait, max(heap[0][0] - self.lead_ns - advance, self.not_before) - now)
                if lazy:
                    wait = min(wait, self.last_read + self.poll_ns - now)
            wait = max(wait, 0)
            self.wakeups += 1
            try:
                ready = sel(rfds if lazy else with_nl, (), (), wait / 1e9)[0]
            except InterruptedError:
                return []
            if not ready:
                if wait > 0 and self.adaptive:
                    late = mono() - (now + wait)
                    if late > self.wake_advance_ns:
                        up = ADVANCE_STEP_NS * (SPIN_UP_STEPS if self.spin_ns > 0 else 1)
                        self.wake_advance_ns = min(self.wake_advance_ns + up, ADVANCE_CAP_NS)
                    elif self.wake_advance_ns >= ADVANCE_STEP_NS:
                        self.wake_advance_ns -= ADVANCE_STEP_NS
                    if self.spin_ns > 0:
                        self.wake_advance_ns = min(self.wake_advance_ns, self.spin_ns)
                continue
            out = []
            for r in ready:
                if r == fd:
                    self._drain(self.READ_BATCH)
                    self.last_read = mono()
                else:
                    out.append(r)
            if out:
                return out
