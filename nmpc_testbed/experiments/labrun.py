"""A case run in the lab: real namespaces, real UDP across the impaired bridge, real time.

``run_case_lab`` brings the testbed up if it is not (or shapes the named one to the
case's profile), starts the mock UR controller and the plant node in the plant host's
namespace and the controller node in the controller host's, plays the profile's
schedule, waits for the motion to end, stops everything it started (the plant first,
so the robot is stopped before anything else goes), gathers the logs into one run
folder with the same layout as ``sim``, scores it on the robot's own truth (the mock's
500 Hz trace), and leaves the testbed as it found it.

The processes share this host's clocks: packets carry CLOCK_REALTIME stamps, the mock's
trace CLOCK_MONOTONIC; the plant node logs both, which joins them.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from nmpc_testbed.config.profiles import Impairment, impairment_to_table
from nmpc_testbed.core.errors import RunError
from nmpc_testbed.core.stopflag import StopFlag
from nmpc_testbed.experiments.bed import REHEARSE_MS, Bed, BedHost, BedHosts, LabOptions, LocalBed
from nmpc_testbed.experiments.catalog import Case
from nmpc_testbed.experiments.metrics import Trace, percentiles
from nmpc_testbed.experiments.runfolder import RunFolder, read_csv
from nmpc_testbed.experiments.runner import case_meta, score, summary_row, write_fates
from nmpc_testbed.nodes.process import CONTROL_PORT, PLANT_PORT, TAIL_S
from nmpc_testbed.nodes.settings import load_reference

# Once every node is up, the loop runs closed, holding still, this long before the
# motion starts (as the sim's warm-up).
WARMUP_S = 1.0
# How long the nodes may take to come up (imports, ur-rtde's connect and script upload;
# the UML guest is slow).
READY_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 10.0
# The nodes run SCHED_FIFO like the mock and the userspace engine (nmpc_testbed.core.realtime).
RT_PRIORITY = 10

class LabLoop:
    """The three processes of a lab run on a testbed: mock robot, plant node, controller.

    Each starts in its host's namespace, in a session of its own (a Ctrl-C reaches the
    runner only, which then stops them in order), writing its logs into ``logs`` (a
    process started again gets ``logs/<name>-<n>`` so nothing is overwritten). They are
    stopped by PID, the plant first: it stops the robot before anything else goes.
    Tests use ``kill`` and ``start_*`` to fault a running loop.
    """

    def __init__(self, testbed: str, case: Case, logs: Path, key: Path, *, robot: str = "mock",
                 duration_s: float | None = None, robot_watchdog_s: float | None = None,
                 hosts: BedHosts | None = None, rehearse_ms: float = REHEARSE_MS) -> None:
        """``hosts``: where the controller and plant hosts are; default: the testbed's
        state file. Another source serves a bridge this host does not own (e.g. a UML
        guest's)."""
        from nmpc_testbed.testbed.facade import load_state

        self.testbed, self.case, self.logs, self.key = testbed, case, logs, key
        self.state = hosts if hosts is not None else load_state(testbed)
        self.robot = robot
        self.robot_watchdog_s = robot_watchdog_s
        self.rehearse_ms = rehearse_ms
        self.t0_ns: int | None = None  # set by ``go`` once every node is ready
        self.t0_file = logs / "t0"
        self.duration_s = case.duration_s if duration_s is None else duration_s
        self.items: list[tuple[str, subprocess.Popen]] = []
        self.starts: dict[str, int] = {}

    def log_dir(self, name: str, start: int | None = None) -> Path:
        """Where the ``start``-th process of that name logs (default: the latest)."""
        n = self.starts.get(name, 0) if start is None else start
        return self.logs if n <= 1 else self.logs / f"{name}-{n}"

    def _next_dir(self, name: str) -> Path:
        return self.log_dir(name, self.starts.get(name, 0) + 1)

    def _start(self, name: str, host: BedHost, argv: list[str]) -> subprocess.Popen:
        from nmpc_testbed.testbed.netns import run_in_netns

        folder = self._next_dir(name)
        folder.mkdir(parents=True, exist_ok=True)
        self.starts[name] = self.starts.get(name, 0) + 1
        with open(folder / f"{name}.out", "wb") as f:  # the child keeps its own descriptor
            # SIGTERM if the runner dies (even by SIGKILL): nothing it started runs on.
            p = run_in_netns(host.netns, [sys.executable, "-m", "nmpc_testbed", *argv],
                             stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                             parent_death_signal=signal.SIGTERM)
        self.items.append((name, p))
        return p

    def get(self, name: str) -> subprocess.Popen | None:
        """The latest process of that name."""
        return next((p for n, p in reversed(self.items) if n == name), None)

    def _common(self, name: str) -> list[str]:
        s = self.case.settings
        return ["--key", str(self.key), "--t0-file", str(self.t0_file),
                "--ready-file", str(self._next_dir(name) / f"{name}.ready"),
                "--duration", str(self.duration_s), "--dt-ms", str(s.dt_s * 1e3),
                "--compensation", s.compensation, "--json", "--rt-priority", str(RT_PRIORITY),
                "--rehearse-ms", str(self.rehearse_ms)]

    def start_mock(self, wait_s: float = 15.0) -> None:
        plant = self.state.plant
        folder = self._next_dir("mock")
        p = self._start("mock", plant, [
            "mock-robot", "--address", plant.ip, "--trace", str(folder / "robot-trace.csv"),
            "--stats", str(folder / "robot-stats.json")])
        _wait_listening(plant.netns, plant.ip, 30004, wait_s, lambda: p.poll() is None)

    def start_controller(self) -> None:
        s, ctl = self.case.settings, self.state.controller
        from nmpc_testbed.control.registry import format_arg

        args = [a for k, v in s.controller_args for a in ("--controller-arg", format_arg(k, v))]
        if s.step_budget_s is not None:
            args += ["--step-budget-ms", repr(s.step_budget_s * 1e3)]
        self._start("controller", ctl, [
            "serve", "--bind", f"{ctl.ip}:{CONTROL_PORT}", "--controller", s.controller, *args,
            "--horizon", str(s.horizon), "--solver", s.solver, "--motion", self.case.motion,
            "--reference", s.reference,
            "--log", str(self._next_dir("controller")), *self._common("controller")])

    def start_plant(self) -> None:
        s, ctl, plant = self.case.settings, self.state.controller, self.state.plant
        robot = f"ur:{plant.ip}" if self.robot == "mock" else self.robot
        self._start("plant", plant, [
            "client", "--server", f"{ctl.ip}:{CONTROL_PORT}", "--bind", f"{plant.ip}:{PLANT_PORT}",
            "--robot", robot, "--watchdog-ms", str(s.watchdog_s * 1e3),
            *(["--robot-watchdog-ms", str(self.robot_watchdog_s * 1e3)] if self.robot_watchdog_s else []),
            "--log", str(self._next_dir("plant")), *self._common("plant")])

    def start(self, stop: Callable[[], bool] | None = None,
              before_go: Callable[[int], None] | None = None) -> None:
        """Start every process, wait until all are ready, then set the motion going.
        ``stop`` true (a Ctrl-C seen as a flag): KeyboardInterrupt while waiting.
        ``before_go(t0_ns)``: called with the run's time zero before the nodes learn it."""
        if self.robot == "mock":
            self.start_mock()
        self.start_controller()
        self.start_plant()
        self.wait_ready(("controller", "plant"), stop=stop)
        self.go(before_go)

    def wait_ready(self, names: tuple[str, ...], timeout_s: float = READY_TIMEOUT_S,
                   stop: Callable[[], bool] | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        for name in names:
            ready = self.log_dir(name) / f"{name}.ready"
            while not ready.exists():
                if stop is not None and stop():
                    raise KeyboardInterrupt
                p = self.get(name)
                if p is not None and p.poll() is not None:
                    raise RunError(f"the {name} node exited while starting (code {p.returncode}); "
                                   f"see {self.log_dir(name) / (name + '.out')}")
                if time.monotonic() > deadline:
                    raise RunError(f"the {name} node was not ready within {timeout_s:g} s")
                time.sleep(0.05)

    def go(self, before: Callable[[int], None] | None = None) -> int:
        """The motion starts ``WARMUP_S`` from now: tell the nodes (they read the file)."""
        from nmpc_testbed.core.files import atomic_write_bytes

        self.t0_ns = time.time_ns() + round(WARMUP_S * 1e9)
        if before is not None:
            before(self.t0_ns)
        atomic_write_bytes(self.t0_file, f"{self.t0_ns}\n".encode())
        return self.t0_ns

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(sig)
            p.wait()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        order = {"plant": 0, "controller": 1, "mock": 2}
        for name, p in sorted(self.items, key=lambda item: order.get(item[0], 3)):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            codes[name] = p.returncode
        return codes


def _wait_listening(netns: str, address: str, port: int, timeout_s: float,
                    alive: Callable[[], bool]) -> None:
    """Wait until something accepts TCP connections at address:port inside ``netns``."""
    from nmpc_testbed.testbed.netns import call_in_netns

    def probe(addr: str, p: int) -> bool:
        import socket

        with socket.socket() as s:
            s.settimeout(0.2)
            return s.connect_ex((addr, p)) == 0

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive():
            raise RunError(f"the mock robot at {address} exited before it listened")
        if call_in_netns(netns, probe, address, port):
            return
        time.sleep(0.1)
    raise RunError(f"the mock robot at {address}:{port} did not listen within {timeout_s:g} s")


# A lab run writes about 300 kB per second of motion (the plant's log and the robot's
# trace at 500 Hz, their copies and the joined trace: measured, tests/lab/
# test_faults_disk.py). More than that, and 16 MiB, must be free when it starts: a disk
# that fills mid-run loses the run, its meta.json included.
RUN_BYTES_PER_S = 512 * 1024
RUN_BYTES_MIN = 16 * 2**20


def run_bytes(duration_s: float) -> int:
    """The free space a lab run of ``duration_s`` asks for (see RUN_BYTES_PER_S)."""
    return RUN_BYTES_MIN + round(RUN_BYTES_PER_S * (duration_s + TAIL_S))


def run_case_lab(case: Case, out: Path, options: LabOptions | None = None, *,
                 progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Run ``case`` in the lab into the run folder ``out``; return its summary row."""
    opt = options or LabOptions()
    return run_case_on(LocalBed(opt), case, out, robot=opt.robot,
                       robot_watchdog_s=opt.robot_watchdog_s, progress=progress,
                       rehearse_ms=opt.rehearse_ms)


def run_case_on(bed: Bed, case: Case, out: Path, *, robot: str = "mock",
                robot_watchdog_s: float | None = None,
                progress: Callable[[float], None] | None = None,
                rehearse_ms: float | None = None) -> dict[str, Any]:
    """Run ``case`` on a bed (where the bridge is: ``LocalBed``, or another host's, as
    the UML box) into the run folder ``out``; return its summary row."""
    rehearse_ms = REHEARSE_MS if rehearse_ms is None else rehearse_ms
    meta = {**case_meta(case, "lab"), "lab": {**bed.meta(), "rehearse_ms": rehearse_ms}}
    folder = RunFolder.create(out, meta, overwrite=True,
                              min_free_bytes=run_bytes(case.duration_s))
    logs = folder.path / "logs"
    logs.mkdir(exist_ok=True)
    try:
        bed.open(case.profile)
    except BaseException:
        folder.finish("partial", error=f"the bed {bed.name!r} could not be brought up or shaped")
        raise
    try:
        at_open = bed.counters()
    except Exception:  # counted from zero then
        at_open = None
    # In the bed's own folder where there is one: its teardown removes it, even after a
    # runner killed before it could.
    keydir = Path(tempfile.mkdtemp(prefix="nmpc-run-key-", dir=bed.scratch_dir()))
    status = "complete"
    error: str | None = None
    interrupted = False
    codes: dict[str, int | None] = {}
    loop: LabLoop | None = None
    t0_ns = 0
    network: dict[str, Any] = {}
    fates: dict[str, Any] | None = None

    def begin_run(t0_ns: int) -> None:
        # The engine learns the run's clock (pairing, traces' zero) before any packet
        # of the run's motion is sent.
        from nmpc_testbed.network.pairing import RunClock

        clock = RunClock.for_loop(case.seed, t0_ns, case.settings)
        begin = getattr(bed, "begin_run", None)
        network["clock"] = clock.as_dict()
        network.update(begin(clock) if begin is not None else
                       {"paired": False, "why": f"the bed {bed.name!r} takes no run clock"})

    # Ctrl-C (or SIGTERM) from here on is a flag the loop polls, never an exception at a
    # random point: one raised inside Popen.poll() leaks its wait lock, and the plant's
    # stop below would then hang for ever (seen once in CI).
    asked = StopFlag((signal.SIGINT, signal.SIGTERM))
    try:
        from nmpc_testbed import wire

        key = keydir / "key"
        wire.generate_key(key)
        loop = LabLoop(bed.name, case, logs, key, robot=robot, robot_watchdog_s=robot_watchdog_s,
                       hosts=bed.hosts, rehearse_ms=rehearse_ms)
        loop.start(stop=asked, before_go=begin_run)
        t0_ns = loop.t0_ns
        schedule = list(case.profile.schedule)
        end_ns = t0_ns + round((case.duration_s + TAIL_S) * 1e9)
        while True:
            if asked():
                raise KeyboardInterrupt
            now = time.time_ns()
            while schedule and now >= t0_ns + round(schedule[0].at_s * 1e9):
                step = schedule.pop(0)
                bed.apply(step.forward, step.backward,
                          f"{case.profile.source} schedule at {step.at_s:g} s")
            if progress is not None:
                progress(min(1.0, max(0.0, (now - t0_ns) / 1e9 / case.duration_s)))
            for name in ("plant", "controller"):
                p = loop.get(name)
                # The time after the poll: a node that ended on time ended at end_ns or
                # later (a slow host can take long between the `now` above and here).
                if p is not None and p.poll() is not None and time.time_ns() < end_ns:
                    why = _node_error(loop.log_dir(name) / f"{name}.json")
                    raise RunError(f"the {name} node exited early (code {p.returncode})"
                                   f"{': ' + why if why else ''}; see {logs / (name + '.out')}")
            if loop.get("plant").poll() is not None and loop.get("controller").poll() is not None:
                break
            if now > end_ns + round(STOP_TIMEOUT_S * 1e9):
                raise RunError("the nodes did not finish on time")
            time.sleep(0.05)
    except KeyboardInterrupt:
        interrupted = True
        by = "Ctrl-C" if asked.signal in (None, signal.SIGINT) else signal.Signals(asked.signal).name
        status, error = "partial", f"interrupted ({by}): robot stopped first, then the rest"
    except BaseException as e:
        status, error = "partial", f"{type(e).__name__}: {e}"
        if not isinstance(e, Exception):
            raise
    finally:
        try:
            # The plant first: it stops the robot before anything else goes away.
            codes = loop.stop() if loop is not None else {}
            shutil.rmtree(keydir, ignore_errors=True)
            restore_error = None
            try:
                counters = bed.counters()
            except Exception as e:  # the folder must still be written
                counters = {"error": str(e)}
            try:
                fates = bed.fates() if hasattr(bed, "fates") and network else None
            except Exception as e:  # the folder must still be written
                network["fates_error"] = str(e)
            try:
                bed.close()
            except Exception as e:
                restore_error = f"could not restore {bed.name!r}: {e}"
            row = _finish(folder, case, t0_ns, status, error, codes, _since(counters, at_open),
                          restore_error, bed.hosts, bed.traffic_report, network, fates)
        finally:
            asked.restore()
    # A Ctrl-C while the run was being stopped and scored still ends what called it.
    if interrupted or asked():
        raise KeyboardInterrupt
    return row


def _node_error(report: Path) -> str | None:
    """The error a node wrote into its report before it ended (a plug-in that hung)."""
    try:
        return json.loads(report.read_text()).get("error")
    except (OSError, ValueError, AttributeError):
        return None


def _since(now: Any, before: Any) -> Any:
    """The engine's counters for this run: a testbed kept across runs counts them all.
    ``held`` is a level (packets waiting now), not a count: as it is."""
    if not isinstance(now, dict) or not isinstance(before, dict):
        return now
    out: dict[str, Any] = {}
    for direction, counts in now.items():
        old = before.get(direction)
        if not isinstance(counts, dict) or not isinstance(old, dict):
            out[direction] = counts
            continue
        out[direction] = {k: v - old.get(k, 0) if isinstance(v, int) and k != "held" else v
                          for k, v in counts.items()}
    return out


def _finish(folder: RunFolder, case: Case, t0_ns: int, status: str, error: str | None,
            codes: dict, counters: Any, restore_error: str | None, st: BedHosts,
            traffic: dict[str, Any] | None = None, network: dict[str, Any] | None = None,
            fates: dict[str, Any] | None = None) -> dict[str, Any]:
    logs = folder.path / "logs"
    extra: dict[str, Any] = {"exit_codes": codes, "engine": st.engine, "engine_note": st.engine_note,
                             "engine_counters": counters}
    if network:
        extra["network"] = network  # pairing with the sim twin, the traces' zero
    if fates:
        write_fates(folder, {d: fates[d] for d in ("forward", "backward") if d in fates})
    if traffic is not None:
        extra["traffic"] = traffic  # the background traffic's achieved rates
    if restore_error:
        extra["restore_error"] = restore_error
    # A node or the mock that did not end cleanly (a crash, a kill) makes the run partial,
    # whatever the logs look like.
    failed = {n: c for n, c in codes.items() if c not in (0, None)}
    if failed and status == "complete":
        status = "partial"
        error = "exited abnormally: " + ", ".join(f"{n} (code {c})" for n, c in failed.items())
    run_logs = RunLogs(logs)  # read once for the trace and the loop report
    try:
        trace = assemble_trace(run_logs, case, t0_ns)
    except (OSError, ValueError, KeyError) as e:
        folder.finish("partial", error=error or f"no usable trace: {e}", **extra)
        return {"case": case.name, **case.labels, "status": "partial", "error": error or str(e)}
    folder.write_table("trace", trace.columns())
    for name in ("controller.csv", "plant.csv"):
        if (logs / name).exists():
            shutil.copyfile(logs / name, folder.path / name)
    loop = loop_report(run_logs, case, t0_ns)
    ref = load_reference(case.motion)
    metrics = score(trace, ref, extra={"loop": loop})
    scores = {**metrics.as_dict(), "counters": _node_counters(logs), "engine_counters": counters}
    folder.write_json("metrics", scores)
    try:
        from nmpc_testbed.experiments.plots import plot_run

        plot_run(folder.path)
    except Exception as e:  # a figure is not worth losing the run for
        extra["plot_error"] = str(e)
    folder.finish(status, **({"error": error} if error else {}), **extra)
    return summary_row(folder.meta, scores)


def _node_counters(logs: Path) -> dict[str, Any]:
    out = {}
    for name in ("controller", "plant"):
        p = logs / f"{name}.json"
        if p.exists():
            out[name] = json.loads(p.read_text())
    stats = logs / "robot-stats.json"
    if stats.exists():
        out["robot"] = json.loads(stats.read_text())
    return out


class RunLogs:
    """A run's log folder, each CSV in it read once however many reports use it (the
    500 Hz ones are long: an hour's soak writes 1.8 million lines to each)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._tables: dict[str, dict[str, np.ndarray] | None] = {}

    @classmethod
    def of(cls, logs: Path | RunLogs) -> RunLogs:
        return logs if isinstance(logs, RunLogs) else cls(logs)

    def optional(self, name: str) -> dict[str, np.ndarray] | None:
        """The table ``name``, or None if the run has no such file."""
        if name not in self._tables:
            path = self.path / name
            self._tables[name] = read_csv(path) if path.exists() else None
        return self._tables[name]

    def table(self, name: str) -> dict[str, np.ndarray]:
        """The table ``name``; OSError if the run has no such file."""
        found = self.optional(name)
        if found is None:
            raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(self.path / name))
        return found


def assemble_trace(logs: Path | RunLogs, case: Case, t0_ns: int) -> Trace:
    """The robot's truth (the mock's trace, or the plant's own reads of a real robot),
    joined with what the plant applied, on the run's time axis."""
    logs = RunLogs.of(logs)
    plant = logs.table("plant.csv")
    if plant["t_ns"].size == 0:
        raise ValueError("the plant node logged no tick")
    # realtime - monotonic on this host, from the plant's own pairs of stamps.
    offset = float(np.median(plant["t_ns"] - plant["mono_ns"]))
    truth = logs.optional("robot-trace.csv")
    if truth is not None:
        t_real = truth["mono_time_ns"] + offset
        q = np.column_stack([truth[f"q_rad_{j}"] for j in range(6)])
        qd = np.column_stack([truth[f"qd_rad_s_{j}"] for j in range(6)])
    else:
        t_real = plant["t_ns"]
        q = np.column_stack([plant[f"q_rad_{j}"] for j in range(6)])
        qd = np.column_stack([plant[f"qd_rad_s_{j}"] for j in range(6)])
    t = (t_real - t0_ns) / 1e9
    keep = (t >= 0) & (t <= case.duration_s)
    t, q, qd, t_real = t[keep], q[keep], qd[keep], t_real[keep]
    if t.size == 0:
        raise ValueError("no robot sample inside the motion's time span")
    # The command in force at each robot tick: the plant's last one before it.
    idx = np.searchsorted(plant["t_ns"], t_real, side="right") - 1
    idx = np.clip(idx, 0, plant["t_ns"].size - 1)
    u = np.column_stack([plant[f"u_rad_s2_{j}"][idx] for j in range(6)])
    stopped = plant["stopped"][idx].astype(bool)
    based = plant["based_on_ns"][idx]
    age = np.where(stopped | (based == 0), np.nan, (t_real - based) / 1e9)
    ref = load_reference(case.motion).evaluate(t)
    return Trace(t_s=t, q_rad=q, qd_rad_s=qd, q_ref_rad=ref[:, :, 0], qd_ref_rad_s=ref[:, :, 1],
                 u_rad_s2=np.where(stopped[:, None], 0.0, u), stopped=stopped, control_age_s=age)


def robot_state_age_ms(logs: Path | RunLogs) -> np.ndarray | None:
    """How old the robot's state was when the plant sampled it [ms, per tick]: the
    mock's tick that made it (its trace, CLOCK_MONOTONIC) to the plant's sample stamp.
    The robot streams its state once per control cycle (2 ms), so this is 0-2 ms plus
    the stream's transit, on a UR as on the mock; the loop overhead, counted from the
    plant's sample, does not include it. None without the mock's trace."""
    logs = RunLogs.of(logs)
    truth, plant = logs.optional("robot-trace.csv"), logs.optional("plant.csv")
    if truth is None or plant is None:
        return None
    robot_t, made = truth["robot_time_s"], truth["mono_time_ns"]
    read = plant["robot_time_s"]
    ok = np.isfinite(read)
    if robot_t.size < 2 or not ok.any():
        return None
    read, sampled = read[ok], plant["mono_ns"][ok]
    i = np.clip(np.searchsorted(robot_t, read), 0, robot_t.size - 1)
    # The tick whose robot time the plant read (the stream carries it unchanged).
    exact = np.abs(robot_t[i] - read) < 1e-6
    if not exact.any():
        return None
    return (sampled[exact] - made[i[exact]]) / 1e6


def loop_report(logs: Path | RunLogs, case: Case, t0_ns: int | None = None) -> dict[str, Any]:
    """What the loop itself added, and what the network did, from the nodes' stamps.

    overhead = (control applied at the plant) - (sample time of the state it came from)
               - (configured forward delay + configured backward delay)

    With ``t0_ns`` also ``sample_lead_ms``: how long before the next state-period mark of
    the motion's time (t0 + k x period) the states the controller got were sampled.
    """
    logs = RunLogs.of(logs)
    out: dict[str, Any] = {}
    applied = logs.optional("plant-applied.csv") or {}
    configured_s = case.profile.forward.delay_s + case.profile.backward.delay_s
    if applied and applied["t_ns"].size:
        loop_s = (applied["t_ns"] - applied["based_on_ns"]) / 1e9
        out["state_to_applied_ms"] = percentiles(loop_s * 1e3, (1, 50, 99))
        out["overhead_ms"] = percentiles((loop_s - configured_s) * 1e3, (1, 50, 99))
        out["forward_delay_ms"] = percentiles((applied["t_ns"] - applied["send_time_ns"]) / 1e6,
                                              (1, 50, 99))
    age = robot_state_age_ms(logs)
    if age is not None:
        out["robot_state_age_ms"] = percentiles(age, (1, 50, 99))
        # What the sim can model, one age within a tick: where the robot's stream packet
        # of the tick has sometimes not arrived yet the ages are two bunches a tick apart,
        # and their mean within the tick says more than either bunch's median.
        tick_ms = case.settings.robot_period_s * 1e3
        out["robot_state_age_ms"]["mean_in_tick"] = float(np.mean(np.minimum(age, tick_ms)))
    c = logs.optional("controller.csv")
    if c is not None and c["t_recv_ns"].size:
        out["backward_delay_ms"] = percentiles(c["state_age_s"] * 1e3, (1, 50, 99))
        out["solve_time_us"] = percentiles(c["solve_time_us"], (50, 99))
        if t0_ns is not None:
            period_ns = round(case.settings.ticks_per_state * case.settings.robot_period_s * 1e9)
            lead_ns = (t0_ns - c["sample_time_ns"].astype(np.int64)) % period_ns
            out["sample_lead_ms"] = percentiles(lead_ns / 1e6, (1, 50, 99))
    out["configured"] = {"forward": impairment_to_table(case.profile.forward),
                         "backward": impairment_to_table(case.profile.backward)}
    return out


def _constant_delay_s(imp: Impairment) -> float | None:
    """The direction's delay if it is one constant (what a twin's transit is taken from),
    else None."""
    if imp.delay_source is not None or imp.jitter_s > 0:
        return None
    return imp.delay_s


def twin_timing(folder: Path, case: Case) -> dict[str, Any]:
    """What a lab run's sim twin replays of the run's own timing, as keywords of
    ``runner.run_case_sim``, from the run's ``metrics.json`` (its loop report): the robot
    state age (the mean of the ages within one tick; a run before that was logged: the
    median), and medians of the rest: the sample lead (within one state period),
    and per direction the transit beyond the configured delay: backward, the states'
    age on arrival at the controller; forward, the rest of the loop's overhead (the
    controller's time to answer, the stacks, the plant's apply). Unless both directions'
    delays are constants (as the profile starts) there is no transit: a median of random
    delays says nothing of the hosts. Keys the run did not measure are left out (the
    sim's defaults)."""
    try:
        loop = json.loads((folder / "metrics.json").read_text()).get("extra", {}).get("loop", {})
    except (OSError, ValueError):
        return {}

    def p50_s(key: str) -> float | None:
        v = (loop.get(key) or {}).get("p50")
        return None if v is None or not math.isfinite(v) else v / 1e3

    s = case.settings
    period_s = s.ticks_per_state * s.robot_period_s
    out: dict[str, Any] = {}
    age = (loop.get("robot_state_age_ms") or {})
    age_ms = age.get("mean_in_tick", age.get("p50"))
    if age_ms is not None and math.isfinite(age_ms):
        out["robot_state_age_s"] = min(max(age_ms / 1e3, 0.0), s.robot_period_s)
    if (lead := p50_s("sample_lead_ms")) is not None:
        out["sample_lead_s"] = min(max(lead, 0.0), period_s * (1 - 1e-9))
    back, overhead = p50_s("backward_delay_ms"), p50_s("overhead_ms")
    delays = (_constant_delay_s(case.profile.forward), _constant_delay_s(case.profile.backward))
    if back is not None and overhead is not None and None not in delays:
        b = max(back - delays[1], 0.0)  # overhead has both configured delays taken off
        out["transit_s"] = (max(overhead - b, 0.0), b)
    return out
