"""`nmpc-testbed run` end to end: real testbed, mock UR through ur-rtde, both nodes.

``NMPC_LAB_ROBOT=sim`` (what the UML guest's run sets: one emulated CPU cannot keep the
mock's 500 Hz and ur-rtde's deadlines) runs the same with the plant node's in-process
simulated robot; everything else (namespaces, bridge, netem, UDP, both nodes) is real.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nmpc_testbed.experiments.runfolder import read_csv
from nmpc_testbed.testbed import facade
from tests.lab.conftest import PROJECT, nmpc

DURATION_S = 6.0
ROBOT = os.environ.get("NMPC_LAB_ROBOT", "mock")
SLACK_MS = 10 if ROBOT == "mock" else 50
PROCESSES = {"plant": 0, "controller": 0, **({"mock": 0} if ROBOT == "mock" else {})}


# The UML guest's one emulated CPU sometimes cannot keep the plant's 500 Hz (a loaded
# host stalls the guest); such a run is still checked for everything but how well the
# arm tracked and how late the packets were. Normal guest runs here have 1-4 % of their
# ticks late. (Once in CI a guest MPC run lost the sine, RSS 0.21; its logs are gone.)
GUEST_UNTIMELY = 0.10


def _untimely(meta: dict, metrics: dict) -> str | None:
    """Why a guest run's timing is not judged (the plant missed its clock), or None."""
    plant = metrics["counters"]["plant"]
    tick_ns = meta["settings"]["robot_period_s"] * 1e9
    expected = (plant["ended_ns"] - plant["started_ns"]) / tick_ns
    off = (plant["late_ticks"] + max(0.0, expected - plant["ticks"])) / max(expected, 1.0)
    if ROBOT != "sim" or off <= GUEST_UNTIMELY:
        return None
    return (f"the guest could not keep the plant's 500 Hz ({100 * off:.0f} % of "
            f"{expected:.0f} ticks late or missed): tracking and delays not judged")


def _check_run_folder(folder, controller: str) -> dict:
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["status"] == "complete", meta.get("error")
    assert meta["mode"] == "lab" and meta["settings"]["controller"] == controller
    assert meta["exit_codes"] == PROCESSES
    metrics = json.loads((folder / "metrics.json").read_text())
    trace = read_csv(folder / "trace.csv")
    # The robot's own truth at 500 Hz over the motion (the mock's trace); with the plant's
    # own simulated robot, its reads (fewer, where the guest is too slow for 500 Hz).
    if ROBOT == "mock":
        assert len(trace["t_s"]) == pytest.approx(DURATION_S * 500, rel=0.05)
    else:
        assert len(trace["t_s"]) > 0.3 * DURATION_S * 500
    assert np.all(np.abs(trace["u_rad_s2_0"]) <= 4.0)
    assert np.all(np.abs(trace["qd_rad_s_0"]) <= np.pi + 1e-9)
    ctl = read_csv(folder / "controller.csv")
    assert len(ctl["t_recv_ns"]) > 0.9 * DURATION_S / 0.05  # states kept arriving
    loop = metrics["extra"]["loop"]
    untimely = _untimely(meta, metrics)
    # What crossed the bridge was delayed as the profile says (100 ms each way): never
    # early, and late only by what the nodes add (the UML guest adds a lot).
    for d in ("forward_delay_ms", "backward_delay_ms"):
        assert loop[d]["p1"] >= 99.0, loop[d]
        assert untimely or loop[d]["p50"] < 100 + SLACK_MS, loop[d]
    rejected = metrics["counters"]["plant"]["rejected"]
    assert all(v == 0 for k, v in rejected.items() if not k.startswith("accepted"))
    # Both nodes rehearsed their packet path before most packets (the default). Not in the
    # UML guest: there the packets' intervals vary by more than half the lead (its one
    # slow CPU), and the forecast declines, as it should (measured: 47 of 150).
    assert meta["lab"]["rehearse_ms"] == 1.0
    if ROBOT == "mock":
        for node in ("controller", "plant"):
            assert metrics["counters"][node]["rehearsals"] > 0.5 * DURATION_S / 0.05, (
                node, metrics["counters"][node]["rehearsals"])
    assert (folder / "response.png").stat().st_size > 10_000
    return {"metrics": metrics, "trace": trace, "untimely": untimely}


def test_run_mpc_and_pid_on_the_mock(testbed_name, any_engine, tmp_path):
    out = tmp_path / "run"
    r = nmpc("run", "sine", "-c", "mpc", "-c", "pid", "-p", "paper-100-100",
             "--duration", str(DURATION_S), "--name", testbed_name, "--engine", any_engine,
             "--robot", ROBOT, "--out", str(out), "--json", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = json.loads(r.stdout)["rows"]
    assert [row["controller"] for row in rows] == ["mpc", "pid"]
    mpc = _check_run_folder(out / rows[0]["case"], "mpc")
    _check_run_folder(out / rows[1]["case"], "pid")
    assert (out / "summary.json").exists() and (out / "sine.png").exists()
    # The run brought the testbed up, so it took it down.
    assert not facade.state_path(testbed_name).exists()
    if mpc["untimely"]:
        pytest.skip(mpc["untimely"])
    # The loop closed: the base joint followed the 1 rad sine.
    q0 = mpc["trace"]["q_rad_0"]
    assert q0.max() > 0.8 and q0.min() < -0.8
    assert mpc["metrics"]["rss_rad2"] < 0.05


def test_run_leaves_a_testbed_it_found_as_it_was(testbed_name, any_engine, tmp_path):
    up = nmpc("up", "--name", testbed_name, "--profile", "none", "--engine", any_engine)
    assert up.returncode == 0, up.stderr
    try:
        before = facade.status(testbed_name)["in_force"]
        r = nmpc("run", "sine", "-c", "mpc", "-p", "paper-100-100", "--duration", "3",
                 "--compensation", "predict", "--reference", "hold",
                 "--name", testbed_name, "--robot", ROBOT, "--out", str(tmp_path / "run"),
                 "--json", timeout=180)
        assert r.returncode == 0, r.stdout + r.stderr
        assert facade.status(testbed_name)["in_force"] == before
        # The modes reached the controller node, and the run's folder names them.
        folder = tmp_path / "run"
        node = json.loads((folder / "metrics.json").read_text())["counters"]["controller"]
        assert (node["settings"]["compensation"], node["settings"]["reference"]) == ("predict", "hold")
        assert json.loads(r.stdout)["rows"][0]["case"].startswith("mpc-predict-hold-")
    finally:
        facade.teardown(testbed_name)


def test_a_cases_background_traffic_runs_with_it_on_a_testbed_found_up(testbed_name, any_engine,
                                                                       tmp_path):
    """The traffic experiment (Fig. 7c) on a testbed that is up already (reproduce and a
    multi-case `run` keep one for all their cases, shaping it per case): the case starts
    its own generators, the loop's packets queue behind their bursts at the 10 Mbit/s cap
    (the RTT is queueing, far above the bridge's own), the run folder holds the traffic's
    achieved rates, and no generator is left when the run ends."""
    # The shipped profile's shape at a fifth of its rates: the UML guest's one slow CPU
    # cannot always send 15 Mbit/s each way, and below the cap nothing queues.
    shipped = (PROJECT / "nmpc_testbed/data/profiles/traffic-both-sides.toml").read_text()
    slow = tmp_path / "traffic-slow.toml"
    slowed = shipped.replace("rate_mbit = 10", "rate_mbit = 2").replace("rate_mbit = 15",
                                                                        "rate_mbit = 3")
    assert slowed.count("rate_mbit = 2") == 2 and slowed.count("rate_mbit = 3") == 2, shipped
    slow.write_text(slowed)
    up = nmpc("up", "--name", testbed_name, "--profile", "none", "--engine", any_engine)
    assert up.returncode == 0, up.stderr
    out = tmp_path / "run"
    try:
        r = nmpc("run", "traffic", "-c", "mpc", "--duration", "4", "--name", testbed_name,
                 "-p", str(slow), "--robot", ROBOT, "--out", str(out), "--json", timeout=240)
        assert r.returncode == 0, r.stdout + r.stderr
        left = facade.status(testbed_name)["traffic"]
        assert all(t["stopped"] and not t["leftover_pids"] for t in left.values()), left
    finally:
        facade.teardown(testbed_name)
    row = json.loads(r.stdout)["rows"][0]
    assert row["rtt_median_ms"] > 20, row
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "complete", meta.get("error")
    traffic = meta["traffic"]
    assert traffic["stopped"] and not traffic["leftover_pids"]
    assert sorted(g["name"] for g in traffic["generators"]) == ["controller-side", "plant-side"]
    # 375 datagrams a second half the time, for the 4 s and the run's tail
    assert all(g["sent_packets"] > 500 for g in traffic["generators"]), traffic


def test_ctrl_c_stops_the_robot_first_and_leaves_a_partial_folder(testbed_name, any_engine, tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "nmpc_testbed", "run", "sine", "-c", "mpc",
                          "-p", "paper-100-100", "--duration", "30", "--name", testbed_name,
                          "--engine", any_engine, "--robot", ROBOT, "--out", str(out)],
                         cwd=PROJECT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Wait until the robot moves, then interrupt as a user would.
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out / "logs" / "plant-applied.csv").exists():
        time.sleep(0.2)
    time.sleep(5.5)
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        p.kill()  # not left for the suite's leak check to find
        _, err = p.communicate()
        pytest.fail(f"`run` did not end within 120 s of Ctrl-C; it printed: {err[-3000:]}")
    assert p.returncode == 130, err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "partial" and "interrupted" in meta["error"]
    assert meta["exit_codes"]["plant"] == 0  # it stopped the robot and wrote its logs
    for name in ("trace.csv", "metrics.json", "controller.csv", "plant.csv"):
        assert (out / name).stat().st_size > 0, name
    if ROBOT == "mock":
        truth = read_csv(out / "logs" / "robot-trace.csv")
        qd = np.column_stack([truth[f"qd_rad_s_{j}"] for j in range(6)])
        assert np.abs(qd[-1]).max() < 1e-6  # at rest when the mock went down
        assert np.abs(qd).max() > 0.3  # and it had been moving
    assert not facade.state_path(testbed_name).exists()
