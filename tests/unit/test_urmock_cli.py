"""The ``mock-robot`` command: its errors, and a short real run."""

from __future__ import annotations

import json

import pytest

from nmpc_testbed.cli import main
from nmpc_testbed.robot.urmock import pick_loopback_address


@pytest.mark.parametrize("args, message", [
    (["--address", "localhost-ish"], "is not an IP address"),
    (["--address", "127.0.0.9", "--q0", "1,2,3"], "expected 6 comma-separated joint angles"),
    (["--address", "127.0.0.9", "--q0", "a,b,c,d,e,f"], "expected 6 comma-separated"),
    (["--address", "127.0.0.9", "--q0", "0,0,0,0,0,7"], "within -6.283..6.283 rad"),
    (["--address", "127.0.0.9", "--controller-version", "5.2.0.1"], "use 5.4 or later"),
    (["--address", "127.0.0.9", "--controller-version", "five"], "MAJOR.MINOR.BUGFIX.BUILD"),
    (["--address", "127.0.0.9", "--rt-priority", "100"], "--rt-priority"),
])
def test_bad_options_are_usage_errors(args, message, capsys):
    assert main(["mock-robot", *args]) == 2
    assert message in capsys.readouterr().err


def test_an_address_of_another_host_is_refused_with_the_fix(capsys):
    # 192.0.2.0/24 is TEST-NET-1: never assigned to this machine
    assert main(["mock-robot", "--address", "192.0.2.7", "--duration", "0.1"]) == 1
    err = capsys.readouterr().err
    assert "192.0.2.7:30004" in err and "not assigned to an interface" in err


def test_a_short_run_reports_and_writes_its_files(tmp_path, capsys):
    address = pick_loopback_address()
    stats, trace = tmp_path / "stats.json", tmp_path / "trace.csv"
    code = main(["mock-robot", "--address", address, "--duration", "0.3", "--stats", str(stats),
                 "--trace", str(trace), "--q0", "0.1,0.2,0.3,0.4,0.5,0.6", "--rt-priority", "0"])
    assert code == 0
    out = capsys.readouterr()
    assert out.out.startswith(f"urmock ready address={address} ")
    assert "ticks in" in out.err
    report = json.loads(stats.read_text())
    assert report["final"] and report["address"] == address
    assert report["ticks"]["ticks"] >= 140  # 0.3 s at 500 Hz, however late the host is
    assert report["ticks"]["clock_gaps"] == 0
    lines = trace.read_text().splitlines()
    assert len(lines) == report["ticks"]["ticks"] + 1
    assert lines[1].split(",")[2:8] == ["0.1", "0.2", "0.3", "0.4", "0.5", "0.6"]
