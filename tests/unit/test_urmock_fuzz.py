"""Random RTDE, dashboard and script input against the mock's handlers, in process.

The server has a last-resort guard that drops a connection on an internal error; these
tests make sure garbage never needs it: every input is handled by design (answered,
counted, or the connection closed for bad framing), and the controller keeps ticking
and streaming afterwards.
"""

from __future__ import annotations

import io
import os
import random
import socket
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nmpc_testbed.robot.urmock.server import MockConfig, MockServer, _Conn
from nmpc_testbed.robot.urmock.variables import INPUT_TYPES, OUTPUT_TYPES

NAMES = sorted(OUTPUT_TYPES) + sorted(INPUT_TYPES) + [
    "input_int_register_0", "input_double_register_5", "input_bit_register_64",
    "output_int_register_24", "input_int_register_99", "nonsense", "", " ", "a" * 300]
TYPES = [ord(c) for c in "VvOISPUM"] + [0, 255, ord("Z")]


INPUTS = sorted(INPUT_TYPES) + [f"input_int_register_{i}" for i in (0, 1, 24)] + [
    f"input_double_register_{i}" for i in (0, 6, 47)] + ["input_bit_register_64"]


def frame_strategy() -> st.SearchStrategy[bytes]:
    names = st.one_of(
        st.lists(st.sampled_from(NAMES), max_size=30),
        st.lists(st.sampled_from(INPUTS), min_size=1, max_size=12),  # setups that succeed
    ).map(lambda ns: ",".join(ns).encode())
    freq = st.sampled_from([500.0, 125.0, 1.0, 0.0, -1.0, 1e9, float("nan"), float("inf")])
    payload = st.one_of(
        st.binary(max_size=200),
        names,
        st.tuples(freq, names).map(lambda t: struct.pack(">d", t[0]) + t[1]),
        st.tuples(st.integers(0, 255), st.binary(max_size=120)).map(lambda t: bytes([t[0]]) + t[1]),
        # data packages for the first recipes, of any length
        st.tuples(st.integers(1, 3), st.binary(max_size=160)).map(lambda t: bytes([t[0]]) + t[1]),
        st.integers(0, 0xFFFF).map(lambda v: struct.pack(">H", v)),
    )
    return st.tuples(st.sampled_from(TYPES), payload).map(
        lambda t: struct.pack(">HB", 3 + len(t[1]), t[0]) + t[1])


def _server() -> MockServer:
    # A log that needs no closing: an open /dev/null left to the collector warns later,
    # inside whatever test happens to run then.
    return MockServer(MockConfig(address="127.0.0.1"), log=io.StringIO())


def _conn(server: MockServer, kind: str) -> tuple[_Conn, socket.socket]:
    mine, theirs = socket.socketpair()
    mine.setblocking(False)
    conn = _Conn(mine, kind, "fuzz")
    server._conns[mine.fileno()] = conn
    server._sel.register(mine, 1, ("conn", kind))
    return conn, theirs


def _feed(server: MockServer, conn: _Conn, data: bytes) -> None:
    if conn.kind == "rtde":
        conn.reader.feed(data)
    else:
        conn.text += data
    server._handle_input(conn)
    while conn.pending and not conn.closed:
        server._handle_input(conn)


def _no_internal_errors(server: MockServer) -> None:
    errors = {k: v for k, v in server.clients.items() if "internal" in k}
    assert not errors, errors


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frame_strategy(), max_size=25), st.integers(1, 5))
def test_rtde_handler_takes_any_package_sequence(frames, ticks_between):
    server = _server()
    conn, peer = _conn(server, "rtde")
    try:
        for f in frames:
            _feed(server, conn, f)
            for _ in range(ticks_between):
                server._tick(0, 0)
            if conn.closed:
                break
        _no_internal_errors(server)
        server._tick(0, 0)  # the controller still ticks
    finally:
        peer.close()
        server.close()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.binary(max_size=300),
                          st.sampled_from([b"stop\n", b"play\n", b"pause\n", b"quit\n",
                                           b"urmock stats\n", b"PolyscopeVersion\r\n",
                                           b"\n", b"\xff\xfe\n"])), max_size=20))
def test_dashboard_handler_takes_any_bytes(chunks):
    server = _server()
    conn, peer = _conn(server, "dashboard")
    try:
        for c in chunks:
            _feed(server, conn, c)
            if conn.closed:
                break
        _no_internal_errors(server)
    finally:
        peer.close()
        server.close()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.binary(max_size=400),
    st.sampled_from([b"def rtde_control():\n", b"# int register offset\n", b"24", b"7",
                     b"end\n", b"sec s():\n", b"def p():\n", b"\nend", b"  end\n"])),
    max_size=20))
def test_script_handler_takes_any_bytes(chunks):
    server = _server()
    conn, peer = _conn(server, "script")
    try:
        for c in chunks:
            _feed(server, conn, c)
            server._tick(0, 0)
        server._end_of_stream(conn)
        server._tick(0, 0)
        _no_internal_errors(server)
    finally:
        peer.close()
        server.close()


def _fuzz_cases() -> int:
    return int(os.environ.get("NMPC_FUZZ_CASES", "2000"))


@pytest.mark.fuzz
def test_rtde_handler_long_random_streams():
    """Seeded, so a failure reproduces: NMPC_FUZZ_CASES random byte streams, cut at
    random points, each against a fresh server."""
    rng = random.Random(20240601)
    for case in range(_fuzz_cases()):
        server = _server()
        conn, peer = _conn(server, "rtde")
        try:
            data = rng.randbytes(rng.randint(0, 4000))
            pos = 0
            while pos < len(data) and not conn.closed:
                step = rng.randint(1, 300)
                _feed(server, conn, data[pos:pos + step])
                server._tick(0, 0)
                pos += step
            _no_internal_errors(server)
        except AssertionError as e:
            raise AssertionError(f"case {case}: {e}") from e
        finally:
            peer.close()
            server.close()
