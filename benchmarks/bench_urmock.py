"""The mock UR controller under a real ur-rtde client: tick timing, clock gaps, soak.

One run: a mock (``nmpc-testbed mock-robot``, trace and stats on), a client process with
the unmodified ur-rtde receive and control interfaces that reads the state and sends
speedJ at 500 Hz (15,000 calls, the fact sheet's 30 s soak), and a raw RTDE watcher that
records the controller clock of every package on the wire. Then the latency from a
speedJ to the state change the receive interface shows.

Goals: mock tick interval p99 <= 2.2 ms and p99.9 <= 3 ms (from the mock's own stats),
no gap in the controller clock (stats, trace and wire), 15,000 speedJ calls without a
failure. The host is shared: rerun when it is quiet before quoting numbers. To tell the
host from the mock, a bare 500 Hz sleep loop runs alongside at the same priority and the
CPU time the hypervisor stole is printed.

Run: ``python -m benchmarks bench_urmock`` (or ``python -m benchmarks.bench_urmock``).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.goals import Goal

SOAK_CALLS = 15_000
LATENCY_STEPS = 100


def _client(address: str, calls: int, steps: int) -> dict:
    """Runs in its own process: ur-rtde receive + control, speedJ at 500 Hz."""
    import rtde_control
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(address)
    c = rtde_control.RTDEControlInterface(address)
    c.setWatchdog(10.0)
    fails = 0
    late = 0
    period = 0.002
    t0 = time.monotonic()
    deadline = t0
    for i in range(calls):
        qd = r.getActualQd()
        if len(qd) != 6:
            fails += 1
        # A slow sine in joint speed: the joints swing +-0.1 rad, always inside their range.
        v = 0.3 * math.sin(2 * math.pi * 0.5 * i * period)
        if not c.speedJ([v] * 6, 4.0, period):
            fails += 1
        deadline += period
        pause = deadline - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        else:
            late += 1
    soak_s = time.monotonic() - t0
    connected = r.isConnected() and c.isConnected() and c.isProgramRunning()
    c.speedStop(10.0)
    # The latency polls write nothing: give the watchdog 2 s instead of 100 ms.
    c.setWatchdog(0.5)
    # Latency: step the speed, then poll the receive interface until it shows the step.
    latencies = []
    for k in range(steps):
        target = 0.05 if k % 2 == 0 else 0.0
        c.speedJ([target] * 6, 40.0, period)  # reached within one tick at 40 rad/s^2
        t_sent = time.perf_counter()
        while r.getActualQd()[0] != target:
            if time.perf_counter() - t_sent > 1.0:
                break
        latencies.append(time.perf_counter() - t_sent)
        time.sleep(0.005)
    c.speedStop(10.0)
    c.stopScript()
    return {"calls": calls, "fails": fails, "late_periods": late, "soak_s": soak_s,
            "connected_throughout": bool(connected), "latencies_s": latencies}


def _baseline(seconds: float) -> dict:
    """Runs in its own process next to the mock: the same absolute-deadline 500 Hz sleep
    at the same scheduling, doing nothing else. What it misses, the host took."""
    import os as _os

    with contextlib.suppress(OSError):
        _os.sched_setscheduler(0, _os.SCHED_FIFO, _os.sched_param(10))
    period = 2_000_000
    starts = []
    deadline = time.monotonic_ns() + period
    end = deadline + int(seconds * 1e9)
    while deadline < end:
        while (now := time.monotonic_ns()) < deadline:
            time.sleep((deadline - now) / 1e9)
        starts.append(now)
        deadline += period
    iv = np.diff(starts) / 1e6
    return {"p99_ms": float(np.percentile(iv, 99)), "p999_ms": float(np.percentile(iv, 99.9)),
            "max_ms": float(iv.max()), "n": int(iv.size)}


class _Watcher(threading.Thread):
    def __init__(self, address: str) -> None:
        super().__init__(daemon=True)
        from nmpc_testbed.robot.urmock.rtde_client import RtdeClient

        self.client = RtdeClient(address)
        self.client.negotiate()
        self.client.setup_outputs(["timestamp"])
        self.client.start()
        self.stamps: list[float] = []
        self.done = threading.Event()
        self.error = ""

    def run(self) -> None:
        try:
            while not self.done.is_set():
                self.stamps.append(self.client.receive(timeout_s=2.5)["timestamp"])
        except Exception as e:
            if not self.done.is_set():
                self.error = repr(e)


def _load() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def _cpu_times() -> list[int]:
    """user nice system idle iowait irq softirq steal, all CPUs (from /proc/stat)."""
    with open("/proc/stat") as f:
        return [int(v) for v in f.readline().split()[1:9]]


def _steal_pct(before: list[int], after: list[int]) -> float:
    # Time the hypervisor gave our vCPUs to someone else: no guest process runs then,
    # whatever its priority, so every tick in it is late.
    d = [b - a for a, b in zip(before, after, strict=True)]
    return 100.0 * d[7] / max(1, sum(d))


def main() -> list[Goal]:
    from nmpc_testbed.robot.urmock import MockProcess, pick_loopback_address

    work = Path(tempfile.mkdtemp(prefix="bench-urmock-"))
    mock = MockProcess(pick_loopback_address(), trace_path=work / "trace.csv",
                       stats_path=work / "stats.json", log_path=work / "mock.log")
    print(f"load average before: {_load()}  (work dir {work})")
    cpu_before = _cpu_times()
    mock.start()
    watcher = _Watcher(mock.address)
    watcher.start()
    baseline = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_urmock", "baseline",
                                 str(SOAK_CALLS * 0.002)], stdout=subprocess.PIPE, text=True)
    try:
        out = subprocess.run([sys.executable, "-m", "benchmarks.bench_urmock", "client",
                              mock.address, str(SOAK_CALLS), str(LATENCY_STEPS)],
                             capture_output=True, text=True, timeout=600)
        base = json.loads(baseline.communicate(timeout=120)[0].strip().splitlines()[-1])
    finally:
        if baseline.poll() is None:
            baseline.kill()
            baseline.wait()
        watcher.done.set()
        mock.stop()
        watcher.join(5)
        watcher.client.close()
    if out.returncode != 0:
        print(out.stderr)
        raise RuntimeError(f"benchmark client failed ({out.returncode})")
    client = json.loads(out.stdout.strip().splitlines()[-1])
    stats = json.loads((work / "stats.json").read_text())
    ticks = stats["ticks"]

    with (work / "trace.csv").open() as f:
        rows = list(csv.reader(f))[1:]
    trace_t = np.array([float(r[0]) for r in rows])
    trace_gaps = int(np.sum(np.abs(np.diff(trace_t) - 0.002) > 1e-9))
    wire = np.array(watcher.stamps)
    wire_gaps = int(np.sum(np.abs(np.diff(wire) - 0.002) > 1e-9))
    lat_ms = np.array(client["latencies_s"]) * 1e3

    steal = _steal_pct(cpu_before, _cpu_times())
    print(f"load average after: {_load()}; CPU stolen by the hypervisor during the run: "
          f"{steal:.0f} %; mock notes: {stats['notes']}")
    print(f"mock: {ticks['ticks']} ticks in {stats['wall_time_s']:.1f} s, "
          f"cpu {stats['cpu_fraction'] * 100:.1f} % of a core")
    print(f"  tick interval median {ticks['interval_median_ms']:.3f}  p99 "
          f"{ticks['interval_p99_ms']:.3f}  p99.9 {ticks['interval_p999_ms']:.3f}  max "
          f"{ticks['interval_max_ms']:.3f} ms; late {ticks['late_ticks']}, missed "
          f"{ticks['missed_ticks']}, stalls {ticks['stalls']}")
    print(f"  a bare 500 Hz sleep loop at the same time and priority (the host's share): "
          f"p99 {base['p99_ms']:.3f}  p99.9 {base['p999_ms']:.3f}  max {base['max_ms']:.3f} ms")
    print(f"  work per tick median {ticks['work_median_ms']:.3f}  p99 {ticks['work_p99_ms']:.3f}"
          f"  max {ticks['work_max_ms']:.3f} ms")
    print(f"  commands {stats['commands']}, program ends {stats['program_ends']}, "
          f"clients {stats['clients']}")
    print(f"clock gaps: stats {ticks['clock_gaps']}, trace {trace_gaps} over {len(trace_t)} "
          f"rows, wire {wire_gaps} over {len(wire)} packages{' (' + watcher.error + ')' if watcher.error else ''}")
    print(f"client: {client['calls']} speedJ in {client['soak_s']:.1f} s, {client['fails']} "
          f"failed, {client['late_periods']} late periods, connected throughout: "
          f"{client['connected_throughout']}")
    print(f"speedJ -> visible state change: median {np.median(lat_ms):.2f} ms, p90 "
          f"{np.percentile(lat_ms, 90):.2f} ms, worst {lat_ms.max():.2f} ms "
          f"({len(lat_ms)} steps)")
    gaps = ticks["clock_gaps"] + trace_gaps + wire_gaps + (1 if watcher.error else 0)
    # A watchdog stop during the soak shows as connected_throughout False.
    soak_failures = client["fails"] + (0 if client["connected_throughout"] else 1)
    for p in work.iterdir():
        p.unlink()
    os.rmdir(work)
    return [
        Goal("urmock tick interval p99", ticks["interval_p99_ms"], "<=", 2.2, "ms"),
        Goal("urmock tick interval p99.9", ticks["interval_p999_ms"], "<=", 3.0, "ms"),
        Goal("urmock controller clock gaps", gaps, "<=", 0),
        Goal("urmock speedJ soak calls", client["calls"], ">=", SOAK_CALLS),
        Goal("urmock speedJ soak failures", soak_failures, "<=", 0),
    ]


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "client":
        print(json.dumps(_client(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
    elif len(sys.argv) >= 2 and sys.argv[1] == "baseline":
        print(json.dumps(_baseline(float(sys.argv[2]))))
    else:
        for g in main():
            print(f"{'met ' if g.met else 'MISS'}  {g.name}: {g.measured_text} (goal {g.goal_text})")
