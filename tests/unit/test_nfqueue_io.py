"""The consumer's I/O part, in C and in Python: what the kernel would receive from each.

Both implementations run over one end of a datagram socketpair standing in for the
netlink socket: the test writes packet messages laid out as the kernel's, and reads the
verdict datagrams back. The C module is the package's own build (setup.py, in place in
a checkout), and only if it was built from the source as it is now: a stale build
fails these tests rather than testing old code. Where the build could not make it (no
compiler, no netfilter headers) the C cases skip and say why.
"""

from __future__ import annotations

import hashlib
import os
import socket
import struct
import sys
from pathlib import Path

import pytest

from nmpc_testbed.config.profiles import Impairment, RandomLoss
from nmpc_testbed.network.channel import Channel
from nmpc_testbed.testbed.engines import nfqueue as nq
from nmpc_testbed.testbed.engines import nfqueue_io

sys.path.insert(0, str(Path(__file__).parent))
from test_nfqueue import kernel_packet, nla, nlmsghdr  # noqa: E402

IP_PACKET = b"\x45" + b"\0" * 27  # 28 bytes: a 42-byte frame for Channel


@pytest.fixture(scope="session")
def c_module():
    fast, why = nfqueue_io.load_fast()
    if fast is None and "stale" in why:
        pytest.fail(why)
    if fast is None:
        pytest.skip(why)
    return fast


@pytest.fixture(params=["python", "c"])
def kind(request):
    return request.param


class Rig:
    """An Io over a socketpair: ``send`` a datagram as the kernel would, ``verdicts``
    reads back everything the Io sent, as (datagram count, [(queue, id, code, payload)])."""

    def __init__(self, kind: str, c_module, **timing) -> None:
        self.kernel, self.ours = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.kernel.setblocking(False)
        for s in (self.kernel, self.ours):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.specials: list[tuple] = []
        self.on_special = None
        self.injected: list[tuple] = []
        self.inject_ok = True
        timing = {"lead_ns": 0, "quantum_ns": 0, "poll_ns": 500_000, "late_ns": 500_000,
                  **timing}
        cls = c_module.Io if kind == "c" else nfqueue_io.PythonIo
        self.io = cls(self.ours.fileno(), self._special, self._inject, **timing)

    def _special(self, queue, packet_id, deliveries, message):
        self.specials.append((queue, packet_id, list(deliveries), message))
        if self.on_special is not None:
            self.on_special(queue, packet_id, deliveries, message)

    def _inject(self, queue, ifindex, frame):
        self.injected.append((queue, ifindex, frame))
        return self.inject_ok

    def send(self, data: bytes) -> None:
        self.kernel.send(data)

    def datagrams(self) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.kernel.recv(1 << 20))
            except BlockingIOError:
                return out

    def verdicts(self) -> tuple[int, list[tuple[int, int, int, bytes | None]]]:
        grams = self.datagrams()
        out = []
        for data in grams:
            for m in nq.split_messages(data):
                assert m.msg_type == nq.MSG_TYPE_VERDICT and m.flags == nq.NLM_F_REQUEST
                queue = struct.unpack_from(">H", data, m.offset + 18)[0]
                alen, atype = struct.unpack_from("=HH", data, m.offset + 20)
                assert (alen, atype) == (12, nq.NFQA_VERDICT_HDR)
                code, packet_id = struct.unpack_from(">II", data, m.offset + 24)
                payload = None
                if m.length > 32:
                    plen, ptype = struct.unpack_from("=HH", data, m.offset + 32)
                    assert ptype == nq.NFQA_PAYLOAD
                    payload = bytes(data[m.offset + 36:m.offset + 32 + plen])
                out.append((queue, packet_id, code, payload))
        return len(grams), out

    def close(self) -> None:
        del self.io
        self.kernel.close()
        self.ours.close()


@pytest.fixture
def rig(kind, request):
    made = []

    def make(**timing) -> Rig:
        c_module = request.getfixturevalue("c_module") if kind == "c" else None
        r = Rig(kind, c_module, **timing)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def stamped(queue: int, packet_id: int, t_ns: int, payload: bytes = IP_PACKET, **kw) -> bytes:
    return kernel_packet(queue, packet_id, payload,
                         ts=(t_ns // 10**9, t_ns % 10**9 // 1000), **kw)


# --------------------------------------------------------------------------- fates


def test_fates_and_release_order_are_the_channels(rig):
    imp = Impairment(delay_s=0.01, jitter_s=0.005, distribution="uniform", loss=RandomLoss(0.3))
    r = rig()
    r.io.add_queue(1, Channel(imp, seed=11).offer)
    twin = Channel(imp, seed=11)
    expected = {}
    for i in range(300):
        t_ns = 5_000_000_000 + i * 1_000_000
        r.send(stamped(1, i, t_ns))
        got = twin.offer(t_ns / 1e9, len(IP_PACKET) + 14)
        if got:
            expected[i] = int(got[0].release_s * 1e9)
    r.io.drain()  # at most 256 datagrams a drain (the loop releases in between)
    drops = r.verdicts()[1]
    assert len(r.io.held()) + len(drops) == 256
    r.io.drain()
    drops += r.verdicts()[1]
    held = r.io.held()
    assert {e[3]: e[0] for e in held} == expected
    assert sorted(v[1] for v in drops) == sorted(set(range(300)) - set(expected))
    assert all(v[2] == nq.NF_DROP for v in drops)
    r.io.release(10**15)
    _, accepts = r.verdicts()
    order = sorted(expected, key=lambda i: (expected[i], i))  # jitter reorders; ties by arrival
    assert [v[1] for v in accepts] == order
    assert all(v[:1] == (1,) and v[2] == nq.NF_ACCEPT and v[3] is None for v in accepts)
    assert r.io.queue_stats(1) == {"sent": len(expected), "held": 0,
                                   "last_arrival_ns": 5_000_000_000 + 299 * 1_000_000}


def test_c_and_python_send_the_same_bytes(c_module):
    imp = Impairment(delay_s=0.002, jitter_s=0.001, loss=RandomLoss(0.2))
    sent = {}
    for kind in ("python", "c"):
        r = Rig(kind, c_module)
        r.io.add_queue(1, Channel(imp, seed=5).offer)
        r.io.add_queue(2, Channel(imp, seed=6).offer)
        for i in range(500):
            r.send(stamped(1 + i % 3, 10_000 + i, 10**9 + i * 37_000))  # queue 3 is unknown
        r.io.drain()
        first = r.datagrams()
        r.io.release(10**15)
        sent[kind] = (first, r.datagrams(), r.io.held(), r.io.stats())
        r.close()
    assert sent["c"][:3] == sent["python"][:3]
    c_stats, py_stats = sent["c"][3], sent["python"][3]
    # All were released late (their times are long past); by how much depends on when.
    assert c_stats.pop("max_late_ns") > 0 and py_stats.pop("max_late_ns") > 0
    assert c_stats == py_stats and c_stats["late_releases"] > 0


def test_a_queue_not_added_is_dropped_and_nothing_else_happens(rig):
    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=0.1)).offer)
    r.io.handle(stamped(7, 99, 10**9), 10**9)
    r.io.flush()
    assert r.verdicts() == (1, [(7, 99, nq.NF_DROP, None)])
    assert r.io.held() == [] and r.io.queue_stats(1)["sent"] == 0


def test_many_packets_of_one_wake_up_share_a_datagram_and_none_is_too_big(rig):
    r = rig()
    r.io.add_queue(2, Channel(Impairment(delay_s=0.001), default_limit=10**6).offer)
    n = 5000  # 160,000 bytes of verdicts: three datagrams of at most 64 kB
    for i in range(n):
        r.io.handle(stamped(2, i, 10**9 + i), 10**9 + i)
    r.io.release(10**15)
    grams = r.datagrams()
    assert len(grams) == 3 and all(len(g) <= 1 << 16 for g in grams)
    ids = [struct.unpack_from(">I", g, m.offset + 28)[0] for g in grams
           for m in nq.split_messages(g)]
    assert ids == list(range(n))


# --------------------------------------------------------------------------- arrival time


def test_arrival_is_the_kernel_stamp_never_later_than_the_read_nor_before_the_last(rig):
    seen = []
    ch = Channel(Impairment(delay_s=0.05))

    def offer(now_s, size):
        seen.append((round(now_s * 1e9), size))
        return ch.offer(now_s, size)

    r = rig()
    r.io.real_minus_mono_ns = 1_000_000_000  # CLOCK_REALTIME = CLOCK_MONOTONIC + 1 s
    r.io.add_queue(1, offer)
    r.io.handle(stamped(1, 1, 3_000_000_000), 2_500_000_000)  # stamp 2.0 s monotonic
    r.io.handle(stamped(1, 2, 2_900_000_000), 2_500_000_000)  # earlier than the last
    r.io.handle(stamped(1, 3, 9_000_000_000), 2_600_000_000)  # after the read: the read
    r.io.handle(kernel_packet(1, 4, IP_PACKET * 2, ts=None), 2_700_000_000)  # no stamp
    r.io.handle(kernel_packet(1, 5, b"\x45\0\0\0", ts=None, cap_len=1500), 2_800_000_000)
    assert seen == [(2_000_000_000, 42), (2_000_000_000, 42), (2_600_000_000, 42),
                    (2_700_000_000, 70), (2_800_000_000, 1514)]
    twin = Channel(Impairment(delay_s=0.05))
    assert [e[0] for e in r.io.held()] == [int(twin.offer(t / 1e9, size)[0].release_s * 1e9)
                                           for t, size in seen]


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("bad", [
    pytest.param(lambda d: d[:20] + struct.pack("=HH", 200, 1) + d[24:], id="attr-overruns"),
    pytest.param(lambda d: d[:20] + struct.pack("=HH", 2, 1) + d[24:], id="attr-too-short"),
    pytest.param(lambda d: nlmsghdr(28, 0x0300, 0) + struct.pack(">BBH", 0, 0, 1) +
                 nla(10, b"abc"), id="no-packet-id"),
    pytest.param(lambda d: struct.pack("=I", 4000) + d[4:], id="length-beyond-datagram"),
    pytest.param(lambda d: nlmsghdr(18, 0x0300, 0) + b"\0\0", id="no-nfgenmsg"),
])
def test_an_unreadable_message_is_counted_and_the_next_one_served(rig, bad):
    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=0.1)).offer)
    r.send(bad(stamped(1, 5, 10**9)))
    r.send(stamped(1, 6, 10**9))
    r.io.drain()
    assert r.io.stats()["parse_errors"] == 1
    assert [e[3] for e in r.io.held()] == [6]


def test_errors_the_kernel_sends_about_verdicts_are_counted(rig):
    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=0.1)).offer)
    ack = nlmsghdr(36, nq.NLMSG_ERROR, 0, 0) + struct.pack("=i", 0) + nlmsghdr(16, 0x0301, 1)
    refused = nlmsghdr(36, nq.NLMSG_ERROR, 0, 0) + struct.pack("=i", -2) + nlmsghdr(16, 0x0301, 1)
    r.send(ack + refused + stamped(1, 8, 10**9))  # three messages in one datagram
    r.io.drain()
    stats = r.io.stats()
    assert (stats["verdict_errors"], stats["last_verdict_errno"]) == (1, 2)  # ENOENT
    assert [e[3] for e in r.io.held()] == [8]


def test_a_refused_verdict_send_is_counted_not_raised(rig):
    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=0.001)).offer)
    r.io.handle(stamped(1, 1, 10**9), 10**9)
    r.kernel.close()  # the peer is gone: the send fails
    r.io.release(10**15)
    stats = r.io.stats()
    assert stats["verdict_errors"] == 1 and stats["last_verdict_errno"] > 0
    r.kernel = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # for close()


def test_hold_refuses_what_it_cannot_send(rig):
    r = rig()
    r.io.add_queue(1, Channel(Impairment()).offer)
    with pytest.raises(ValueError, match="queue 3"):
        r.io.hold(1, 3, 1, None)
    with pytest.raises(ValueError, match="needs its bytes"):
        r.io.hold(1, 1, -4, None)
    with pytest.raises(TypeError, match="bytes"):
        r.io.hold(1, 1, 1, bytearray(b"x"))
    assert r.io.held() == []


# --------------------------------------------------------------------------- special packets


def test_duplicated_and_corrupted_packets_go_to_the_callback_with_their_message(rig):
    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=0.01, duplicate=1.0), seed=1).offer)
    r.io.add_queue(2, Channel(Impairment(delay_s=0.01, corrupt=1.0), seed=1).offer)
    one, two = stamped(1, 10, 10**9), stamped(2, 20, 10**9)
    r.io.handle(one, 10**9)
    r.io.handle(two, 10**9)
    (q1, id1, d1, m1), (q2, id2, d2, m2) = r.specials
    assert (q1, id1, len(d1), m1) == (1, 10, 2, one)
    assert (q2, id2, len(d2), d2[0].corrupted, m2) == (2, 20, 1, True, two)
    assert r.io.held() == []  # the callback holds what it wants sent; this one did not


def test_held_payloads_and_frames_go_out_as_asked(rig):
    r = rig()
    r.io.add_queue(1, Channel(Impairment()).offer)
    r.io.hold(100, 1, 7, b"corrupted!")
    r.io.hold(100, 1, -4, b"a whole frame")
    r.io.hold(100, 1, -5, b"another frame")
    r.inject_ok = True
    r.io.release(100)
    assert r.injected == [(1, 4, b"a whole frame"), (1, 5, b"another frame")]
    _, verdicts = r.verdicts()
    assert verdicts == [(1, 7, nq.NF_ACCEPT, b"corrupted!")]
    assert r.io.queue_stats(1)["sent"] == 3
    r.inject_ok = False  # the port refused the copy: not counted as sent
    r.io.hold(200, 1, -4, b"frame")
    r.io.release(200)
    assert r.io.queue_stats(1) == {"sent": 3, "held": 0, "last_arrival_ns": 0}


def test_a_payload_verdict_has_the_layout_nq_verdict_builds(rig):
    r = rig()
    r.io.add_queue(3, Channel(Impairment()).offer)
    payload = bytes(range(37))
    r.io.hold(1, 3, 0xFFFFFFF0, payload)
    r.io.release(1)
    (data,) = r.datagrams()
    assert data == nq.verdict(3, 0xFFFFFFF0, nq.NF_ACCEPT, payload)


def test_a_callback_cannot_reenter_the_loop(rig):
    r = rig()
    r.on_special = lambda *args: r.io.drain()
    r.io.add_queue(1, Channel(Impairment(duplicate=1.0)).offer)
    r.send(stamped(1, 1, 10**9))
    with pytest.raises(RuntimeError, match="re-entered"):
        r.io.drain()


def test_an_exception_in_offer_reaches_the_caller(rig):
    def offer(now_s, size):
        raise ZeroDivisionError("model bug")

    r = rig()
    r.io.add_queue(1, offer)
    r.send(stamped(1, 1, 10**9))
    with pytest.raises(ZeroDivisionError, match="model bug"):
        r.io.drain()


# --------------------------------------------------------------------------- the loop


def test_run_releases_what_falls_due_and_returns_at_until(rig):
    import time

    r = rig(quantum_ns=100_000)
    r.io.add_queue(1, Channel(Impairment(delay_s=0.002)).offer)
    now = time.monotonic_ns()
    r.io.real_minus_mono_ns = time.time_ns() - now
    r.send(stamped(1, 42, time.time_ns()))
    assert r.io.run([], time.monotonic_ns() + 50_000_000) == []
    assert time.monotonic_ns() >= now + 50_000_000
    _, verdicts = r.verdicts()
    assert verdicts == [(1, 42, nq.NF_ACCEPT, None)]
    assert r.io.stats()["wakeups"] >= 2 and r.io.held() == []


def test_run_returns_the_fds_that_became_readable(rig):
    import os
    import time

    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=10.0)).offer)
    a_r, a_w = os.pipe()
    b_r, b_w = os.pipe()
    try:
        os.write(b_w, b"x")
        assert r.io.run([a_r, b_r], time.monotonic_ns() + 5 * 10**9) == [b_r]
        r.io.lazy = True
        r.send(stamped(1, 1, time.time_ns()))
        os.write(a_w, b"x")
        assert sorted(r.io.run([a_r, b_r], time.monotonic_ns() + 5 * 10**9)) == [a_r, b_r]
    finally:
        for fd in (a_r, a_w, b_r, b_w):
            os.close(fd)


def test_the_wake_up_advance_follows_lateness_within_its_cap(rig):
    import time

    r = rig()
    r.io.add_queue(1, Channel(Impairment(delay_s=10.0)).offer)
    r.io.wake_advance_ns = 10**6  # beyond any lateness: it comes down step by step
    r.io.handle(stamped(1, 1, 10**9), time.monotonic_ns())
    r.io.run([], time.monotonic_ns() + 5_000_000)
    assert r.io.wake_advance_ns < 10**6
    r.io.adaptive = False
    r.io.wake_advance_ns = 123
    r.io.run([], time.monotonic_ns() + 2_000_000)
    assert r.io.wake_advance_ns == 123


def test_with_spin_no_verdict_leaves_before_it_is_due(rig):
    """Woken 300 us ahead of each verdict: with spin_ns each waits for its time (lateness
    never negative); without, the same wake-ups send them early."""
    import time

    def early_share(spin_ns: int) -> float:
        r = rig()
        r.io.add_queue(1, Channel(Impairment(delay_s=0.003)).offer)
        r.io.adaptive = False
        r.io.wake_advance_ns = 300_000
        r.io.spin_ns = spin_ns
        r.io.real_minus_mono_ns = time.time_ns() - time.monotonic_ns()
        for i in range(20):
            r.send(stamped(1, i, time.time_ns()))
            r.io.run([], time.monotonic_ns() + 4_000_000)
        hist = r.io.stats()["lateness_hist"]
        assert sum(hist) == 20
        assert len(r.verdicts()[1]) == 20
        return sum(hist[:50]) / 20  # bins below 50: released before due

    assert early_share(400_000) == 0.0
    assert early_share(0) >= 0.5


# --------------------------------------------------------------------------- building


def test_a_stale_build_is_noticed(tmp_path, monkeypatch, c_module):
    # The built module names the source it came from; a source edited since is refused.
    source = tmp_path / "_nfqueue_io.c"
    source.write_bytes(nfqueue_io.SOURCE.read_bytes())
    assert c_module.source_sha256 == hashlib.sha256(source.read_bytes()).hexdigest()
    monkeypatch.setattr(nfqueue_io, "SOURCE", source)
    assert nfqueue_io.load_fast()[0] is c_module
    source.write_bytes(source.read_bytes() + b"\n/* changed */\n")
    fast, why = nfqueue_io.load_fast()
    assert fast is None and why.startswith("Python I/O path (the fallback)") and "stale" in why
    # An installed package without its C source trusts the module it was built with.
    monkeypatch.setattr(nfqueue_io, "SOURCE", tmp_path / "not-installed.c")
    assert nfqueue_io.load_fast()[0] is c_module


def test_without_the_fast_path_the_fallback_is_named(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_fast_path(name, globals=None, locals=None, fromlist=(), level=0):
        if fromlist and "_nfqueue_io" in fromlist:
            raise ImportError("cannot import name '_nfqueue_io' (not built)")
        return real_import(name, globals, locals, fromlist, level)

    monkeypatch.setattr(builtins, "__import__", no_fast_path)
    fast, why = nfqueue_io.load_fast()
    assert fast is None
    assert why.startswith("Python I/O path (the fallback): the C fast path is not built"), why


def test_make_io_says_which_path_and_why(monkeypatch, c_module):
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        def nothing(*args):
            return True

        io, kind, note = nfqueue_io.make_io(a.fileno(), nothing, nothing, prefer="python")
        assert (kind, type(io)) == ("python", nfqueue_io.PythonIo) and "asked" in note
        monkeypatch.setattr(nfqueue_io, "load_fast", lambda: (None, "not built (test)"))
        io, kind, note = nfqueue_io.make_io(a.fileno(), nothing, nothing)
        assert (kind, note) == ("python", "not built (test)")
        with pytest.raises(RuntimeError, match="not built"):
            nfqueue_io.make_io(a.fileno(), nothing, nothing, prefer="c")
        monkeypatch.setattr(nfqueue_io, "load_fast", lambda: (c_module, "C (test)"))
        io, kind, note = nfqueue_io.make_io(a.fileno(), nothing, nothing)
        assert (kind, type(io)) == ("c", c_module.Io)
        with pytest.raises(ValueError, match="allowed"):
            nfqueue_io.make_io(a.fileno(), nothing, nothing, prefer="fast")
    finally:
        a.close()
        b.close()


def test_release_lateness_lands_in_its_bin(rig):
    import time

    r = rig(lead_ns=20_000)
    r.io.add_queue(1, Channel(Impairment()).offer)
    now = time.monotonic_ns()
    # Due (release - lead) 1 ms, 105 us and 0 us before now, and 3 ms after (early).
    for release in (now - 980_000, now - 85_000, now + 20_000, now + 3_020_000):
        r.io.hold(release, 1, 1, None)
    r.io.release(now + 10**10)
    slack = (time.monotonic_ns() - now) // 10_000 + 1  # bins: it was released that late
    hist = r.io.stats()["lateness_hist"]
    assert len(hist) == nfqueue_io.LATENESS_BINS and sum(hist) == 4
    early, on_time, late_105us, late_1ms = [i for i, n in enumerate(hist) for _ in range(n)]
    assert early == 0  # and everything earlier than -500 us
    assert 50 <= on_time <= 50 + slack  # bin 50 starts at 0 us
    assert 60 <= late_105us <= 60 + slack
    assert 150 <= late_1ms <= 150 + slack
    assert nfqueue_io.lateness_quantile_us(hist, 0.5) == (on_time + 1) * 10 - 500
    assert nfqueue_io.lateness_quantile_us([0] * 256, 0.5) is None


def _packet_messages():
    from hypothesis import strategies as st

    stamp = st.none() | st.tuples(st.integers(-2**63, 2**63 - 1), st.integers(-2**63, 2**63 - 1)) \
        | st.tuples(st.integers(0, 3), st.integers(0, 999_999))
    good = st.builds(lambda q, i, p, ts, cap, last: kernel_packet(q, i, p, ts=ts, cap_len=cap,
                                                                   payload_last=last),
                     st.sampled_from([1, 2, 9]), st.integers(0, 2**32 - 1),
                     st.binary(max_size=64), stamp, st.none() | st.integers(0, 70000),
                     st.booleans())
    # Damaged: cut anywhere, a byte changed anywhere, or a few messages in one datagram.
    cut = st.tuples(good, st.integers(0, 200)).map(lambda t: t[0][:t[1]])
    flipped = st.tuples(good, st.integers(0, 10**6), st.integers(0, 255)).map(
        lambda t: t[0][:t[1] % len(t[0])] + bytes([t[2]]) + t[0][t[1] % len(t[0]) + 1:])
    joined = st.lists(good, min_size=2, max_size=3).map(
        lambda ms: b"".join(m + b"\0" * (-len(m) % 4) for m in ms))
    return st.lists(st.one_of(good, cut, flipped, joined), min_size=1, max_size=12)


def test_c_and_python_agree_on_any_datagram(c_module):
    _agree(c_module, 300)


@pytest.mark.fuzz
def test_c_and_python_agree_on_any_datagram_long(c_module):
    if "NMPC_FUZZ_CASES" not in os.environ:
        pytest.skip("the long run is `make fuzz` (NMPC_FUZZ_CASES); 300 cases above")
    _agree(c_module, int(os.environ["NMPC_FUZZ_CASES"]))


def _agree(c_module, cases: int) -> None:
    """The same datagrams, good and damaged, into both: the same offers, holds, verdicts,
    counters and callbacks."""
    from hypothesis import given, settings

    @settings(max_examples=cases, deadline=None)
    @given(datagrams=_packet_messages())
    def check(datagrams):
        seen = {}
        for kind in ("python", "c"):
            r = Rig(kind, c_module)
            offers = []
            for q in (1, 2):
                ch = Channel(Impairment(delay_s=0.01, loss=RandomLoss(0.2), duplicate=0.1,
                                        corrupt=0.1), seed=q)

                def offer(now_s, size, ch=ch, q=q, offers=offers):
                    offers.append((q, now_s, size))
                    return ch.offer(now_s, size)

                r.io.add_queue(q, offer)
            r.io.real_minus_mono_ns = 1_000
            for i, data in enumerate(datagrams):
                r.io.handle(data, 5_000_000_000 + i)
            r.io.flush()
            stats = r.io.stats()
            seen[kind] = (offers, r.io.held(), r.datagrams(), stats,
                          [len(x) for x in r.specials], [x[3] for x in r.specials])
            r.close()
        assert seen["c"] == seen["python"]

    check()


# --------------------------------------------------------------------------- heads


def test_with_head_offer_gets_the_packets_first_bytes(rig):
    """``add_queue(..., with_head=True)``: offer gets the packet's first 128 bytes (the
    consumer keys loop packets by them), in C as in Python."""
    r = rig()
    got: list[bytes] = []

    def offer(now_s, size, head):
        got.append(head)
        return []

    r.io.add_queue(1, offer, with_head=True)
    long_packet = bytes(range(200))
    for i, payload in enumerate((IP_PACKET, long_packet)):
        r.io.handle(stamped(1, i + 1, 10**18, payload), 10**18)
    assert got == [IP_PACKET, long_packet[:nfqueue_io.HEAD_BYTES]]
    r.io.add_queue(1, lambda now_s, size: [], with_head=False)  # and off again
    r.io.handle(stamped(1, 3, 10**18), 10**18)
