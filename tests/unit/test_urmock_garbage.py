"""Garbage and misbehaving clients on every port never take the mock down or stall its
stream: a watcher that records every package sees the controller clock advance by
exactly one tick per package throughout, and ur-rtde still connects afterwards."""

from __future__ import annotations

import os
import random
import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import rtde_receive

from nmpc_testbed.robot.urmock import MockProcess, pick_loopback_address
from nmpc_testbed.robot.urmock.rtde_client import RtdeClient, frame
from nmpc_testbed.robot.urmock.wire import PackageType

RTDE, DASHBOARD, SCRIPT = 30004, 29999, 30003
# Far below ur-rtde's 2.5 s read deadline, far above scheduling noise on a busy host.
MAX_STREAM_GAP_S = 0.5


class Watcher(threading.Thread):
    """A client that records the arrival time and controller clock of every package."""

    def __init__(self, address: str) -> None:
        super().__init__(daemon=True)
        self.client = RtdeClient(address)
        assert self.client.negotiate()
        self.client.setup_outputs(["timestamp"])
        assert self.client.start()
        self.stamps: list[float] = []
        self.arrivals: list[float] = []
        self.error: BaseException | None = None
        self._done = threading.Event()

    def run(self) -> None:
        try:
            while not self._done.is_set():
                pkg = self.client.receive(timeout_s=2.5)
                self.arrivals.append(time.monotonic())
                self.stamps.append(pkg["timestamp"])
        except BaseException as e:  # reported by check()
            self.error = e

    def check(self) -> None:
        deadline = time.monotonic() + 3
        while len(self.stamps) <= 50 and self.error is None and time.monotonic() < deadline:
            time.sleep(0.01)  # a stream long enough to say something
        self._done.set()
        self.join(5)
        self.client.close()
        assert self.error is None, f"the stream broke: {self.error!r}"
        assert len(self.stamps) > 50
        steps = np.diff(self.stamps)
        np.testing.assert_allclose(steps, 0.002, atol=1e-9, err_msg="controller clock gap")
        assert max(np.diff(self.arrivals)) < MAX_STREAM_GAP_S


@pytest.fixture
def mock(tmp_path) -> Iterator[MockProcess]:
    m = MockProcess(pick_loopback_address(), log_path=tmp_path / "mock.log")
    m.start()
    yield m
    assert m.running, "the mock died"
    m.stop()


@pytest.fixture
def watcher(mock) -> Iterator[Watcher]:
    w = Watcher(mock.address)
    w.start()
    yield w


def blast(address: str, port: int, data: bytes, *, read: bool = False) -> None:
    with socket.create_connection((address, port), timeout=2) as s:
        try:
            s.sendall(data)
            if read:
                s.settimeout(0.2)
                while s.recv(65536):
                    pass
        except (ConnectionError, TimeoutError, OSError):
            pass  # the mock may close on us: that is allowed


def assert_ur_rtde_still_works(address: str) -> None:
    r = rtde_receive.RTDEReceiveInterface(address)
    try:
        t0 = r.getTimestamp()
        time.sleep(0.05)
        assert r.getTimestamp() > t0
    finally:
        r.disconnect()


def test_random_bytes_on_every_port(mock, watcher):
    rng = random.Random(4)
    for port in (RTDE, DASHBOARD, SCRIPT):
        for _ in range(5):
            blast(mock.address, port, rng.randbytes(rng.randint(1, 70000)))
    time.sleep(0.2)
    watcher.check()
    assert_ur_rtde_still_works(mock.address)


def test_broken_rtde_framing_and_bad_requests(mock, watcher):
    a = mock.address
    blast(a, RTDE, struct.pack(">HB", 2, ord("V")) + b"x" * 100)  # size below the header
    blast(a, RTDE, struct.pack(">HB", 60000, ord("U")) + b"partial")  # never completed
    with RtdeClient(a) as c:
        assert not c.negotiate(version=1)  # only protocol 2
        assert c.negotiate()
        c.send_raw(frame(ord("U"), b"\x09" + b"\x00" * 12))  # no such input recipe
        recipe = c.setup_inputs(["input_int_register_0", "input_double_register_0"])
        c.send_raw(frame(ord("U"), bytes([recipe.recipe_id]) + b"\x00\x01"))  # too short
        c.send_raw(frame(ord("Z"), b"what"))  # unknown package type
        c.send_raw(frame(ord("U"), b""))  # empty data package
        for freq in (0.0, -5.0, float("nan"), 1e6):
            body = c.request(PackageType.SETUP_OUTPUTS, struct.pack(">d", freq) + b"timestamp")
            assert body[0] == 0, freq  # refused
        assert c.request(PackageType.SETUP_OUTPUTS, b"\x01")[0] == 0  # no frequency
        body = c.request(PackageType.SETUP_INPUTS, b"actual_q,input_int_register_0")
        assert body[0] == 0 and body[1:].decode().startswith("NOT_FOUND")
        assert c.request(PackageType.START) == b"\x00"  # no output recipe yet
        assert c.controller_version()[:2] == (5, 11)  # still answering
    time.sleep(0.1)
    watcher.check()
    rtde = mock.query_stats()["rtde"]
    assert rtde["framing_errors"] >= 1
    assert rtde["bad_data_packages"] >= 3
    assert rtde["bad_setups"] >= 6
    assert rtde["unknown_packages"] >= 1
    assert_ur_rtde_still_works(a)


def test_dashboard_garbage(mock, watcher):
    a = mock.address
    blast(a, DASHBOARD, b"\x00\xff\xfe" * 3000 + b"\n")  # binary line: answered
    blast(a, DASHBOARD, b"A" * 100_000)  # endless line: dropped
    blast(a, DASHBOARD, b"robotmode\n" * 2000, read=True)  # a flood of valid lines
    with socket.create_connection((a, DASHBOARD), timeout=2) as s:
        f = s.makefile("rwb")
        assert f.readline().startswith(b"Connected")
        f.write(b"\xc3\x28 bad utf-8\n")
        f.flush()
        assert f.readline().startswith(b"could not understand")
        f.write(b"robotmode\r\n")  # CRLF as telnet sends it
        f.flush()
        assert f.readline() == b"Robotmode: RUNNING\n"
    watcher.check()
    assert mock.query_stats()["clients"]["dashboard_protocol_error"] >= 1


def test_script_port_garbage_does_not_start_a_program(mock, watcher):
    a = mock.address
    blast(a, SCRIPT, os.urandom(5000))
    blast(a, SCRIPT, b"def half_a_program():\n  textmsg(1)\n")  # no end
    blast(a, SCRIPT, b"movej([0,0,0,0,0,0])\nend\n")  # not a def
    blast(a, SCRIPT, b"x" * (2 << 20))  # larger than any script
    time.sleep(0.2)
    stats = mock.query_stats()
    assert stats["runtime_state"] == 1  # STOPPED: nothing was started
    assert stats["scripts"].get("programs", 0) == 0
    assert stats["scripts"]["incomplete"] == 1
    assert stats["scripts"]["not_a_program"] >= 2
    assert stats["scripts"]["too_large"] == 1
    watcher.check()


def test_a_client_that_stops_reading_is_dropped_without_stalling_others(mock, watcher):
    slow = socket.socket()
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.connect((mock.address, RTDE))
    names = ",".join(["actual_q", "actual_qd", "target_q", "target_qd", "target_qdd",
                      "actual_current", "actual_TCP_pose", "target_TCP_pose"] * 10)
    slow.sendall(frame(ord("V"), struct.pack(">H", 2))
                 + frame(ord("O"), struct.pack(">d", 500.0) + names.encode())
                 + frame(ord("S"), b""))
    # ... and never reads: about 1.9 MB/s piles up until the mock drops it
    deadline = time.monotonic() + 10
    while mock.query_stats()["clients"].get("rtde_dropped_slow", 0) == 0:
        assert time.monotonic() < deadline, "the slow client was never dropped"
        time.sleep(0.1)
    slow.close()
    watcher.check()


def test_more_connections_than_allowed_are_refused(mock, watcher):
    socks = [socket.create_connection((mock.address, DASHBOARD), timeout=2) for _ in range(30)]
    time.sleep(0.2)
    for s in socks:
        s.close()
    watcher.check()
    assert mock.query_stats()["clients"]["dashboard_refused"] >= 30 - 16


def test_oversized_setups_are_refused(mock, watcher):
    with RtdeClient(mock.address) as c:
        assert c.negotiate()
        # 30,000 unknown names: the types answer alone would not fit in a package
        assert c.request(PackageType.SETUP_INPUTS, b",".join([b"x"] * 30000)) == b"\x00"
        # 1,500 6-vectors: 72 kB per data package, more than RTDE can carry
        body = c.request(PackageType.SETUP_OUTPUTS,
                         struct.pack(">d", 500.0) + b",".join([b"actual_q"] * 1500))
        assert body[0] == 0
        assert c.setup_outputs(["timestamp", "actual_q"]).recipe_id == 1  # still serving
    watcher.check()


def test_non_numbers_in_a_speedj_end_the_program(mock, watcher):
    import rtde_control

    c = rtde_control.RTDEControlInterface(mock.address)
    try:
        c.speedJ([float("nan")] * 6, 1.0, 0.002)
        deadline = time.monotonic() + 3
        while mock.query_stats()["runtime_state"] == 2:
            assert time.monotonic() < deadline, "the program kept running"
            time.sleep(0.02)
        ends = mock.query_stats()["program_ends"]
        assert list(ends) == ["speedJ"]
    finally:
        c.disconnect()
    watcher.check()
