"""The lab commands as a user runs them: real `nmpc-testbed` processes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nmpc_testbed.lab import topology
from nmpc_testbed.profiles import dumps_toml, load_profile, load_topology
from tests.lab.conftest import nmpc
from tests.lab.helpers import owned_objects


def test_up_status_shape_exec_down(testbed_name: str, any_engine: str, tmp_path: Path) -> None:
    r = nmpc("up", "--name", testbed_name, "--engine", any_engine, "--profile", "paper-100-100")
    assert r.returncode == 0, r.stderr
    try:
        assert f"testbed {testbed_name} is up" in r.stdout
        assert "delay_ms = 100.0" in r.stdout  # the read-back, in the profile's shape

        r = nmpc("status", "--name", testbed_name, "--json")
        assert r.returncode == 0, r.stderr
        s = json.loads(r.stdout)
        assert s["engine"] == any_engine and s["health"]["ok"]
        assert [h["address"] for h in s["hosts"]] == ["10.77.0.1/24", "10.77.0.2/24"]

        # status output is valid --profile input: change the delay and shape with it.
        table = {"forward": dict(s["in_force"]["forward"], delay_ms=25.0),
                 "backward": s["in_force"]["backward"]}
        edited = tmp_path / "edited.toml"
        edited.write_text(dumps_toml(table))
        r = nmpc("shape", "--name", testbed_name, "--profile", str(edited))
        assert r.returncode == 0, r.stderr
        assert "delay_ms = 25.0" in r.stdout
        r = nmpc("shape", "--name", testbed_name, "--profile", "split-f050-b250", "--dry-run")
        assert r.returncode == 0 and "nothing changed" in r.stdout
        again = json.loads(nmpc("status", "--name", testbed_name, "--json").stdout)
        assert again["in_force"]["forward"]["delay_ms"] == pytest.approx(25.0)

        # exec: runs inside the host's namespace; its exit status passes through.
        r = nmpc("exec", "--name", testbed_name, "plant", "--", "python3", "-c",
                 "import socket,sys; s=socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
                 "s.bind(('10.77.0.2', 0)); sys.exit(7)")
        assert r.returncode == 7, r.stderr
        r = nmpc("exec", "--name", testbed_name, "controller", "--", "python3", "-c",
                 "import socket; socket.socket().bind(('10.77.0.2', 0))")
        assert r.returncode == 1 and "Cannot assign requested address" in r.stderr
        r = nmpc("exec", "--name", testbed_name, "robot", "--", "true")
        assert r.returncode != 0 and "has no host 'robot'" in r.stderr
    finally:
        r = nmpc("down", "--name", testbed_name)
    assert r.returncode == 0, r.stderr
    assert f"testbed {testbed_name}: removed engine {any_engine}" in r.stdout
    assert owned_objects(testbed_name) == []
    r = nmpc("down", "--name", testbed_name)
    assert r.returncode == 0 and "already gone" in r.stdout


def test_status_of_an_interrupted_up_says_so(testbed_name: str, any_engine: str) -> None:
    r = nmpc("up", "--name", testbed_name, "--engine", any_engine,
             env={topology.CRASH_ENV: "6"})
    assert r.returncode < 0
    r = nmpc("status", "--name", testbed_name)
    assert r.returncode == 1 and "did not finish" in r.stdout
    assert nmpc("down", "--name", testbed_name).returncode == 0
    assert owned_objects(testbed_name) == []


def test_down_all_takes_down_every_testbed_of_a_state_dir(testbed_name: str, any_engine: str,
                                                          tmp_path: Path) -> None:
    # A state folder of its own, so other sessions' testbeds are out of reach.
    from tests.conftest import new_testbed_name

    names = [testbed_name, new_testbed_name()]
    for n in names:
        topology.build(load_topology("two-host"), load_profile("none"), n, any_engine,
                       state_dir=tmp_path)
    assert topology.list_testbeds(tmp_path) == sorted(names)
    reports = topology.teardown_all(tmp_path)
    assert sorted(r.name for r in reports) == sorted(names)
    assert all(r.warnings == () for r in reports)
    assert list(tmp_path.iterdir()) == []
    for n in names:
        assert owned_objects(n) == []


def test_doctor_reports_what_the_engines_report() -> None:
    r = nmpc("doctor", "--json")
    checks = {c["name"]: c for c in json.loads(r.stdout)}
    assert checks["root"]["ok"] and checks["namespaces"]["ok"]
    assert checks["veth + bridge"]["ok"]
    assert checks["sch_netem"]["ok"] == checks["engine netem"]["ok"]
    from nmpc_testbed.lab.netem import probe_netem

    assert checks["sch_netem"]["ok"] == probe_netem()[0]
    if not checks["sch_netem"]["ok"]:
        assert "--engine userspace" in checks["sch_netem"]["fix"]
    for name in ("ur-rtde", "clock source", "CPU count", "timer resolution", "IFB",
                 "br_netfilter", "NFQUEUE (iptables-nft, physdev)"):
        assert name in checks and checks[name]["detail"]
    assert r.returncode == (0 if any(checks[f"engine {e}"]["ok"] for e in ("netem", "userspace"))
                            else 1)
