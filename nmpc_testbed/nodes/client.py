"""The plant node on a real UDP socket with a real robot (lab, or ``client`` by hand).

A 500 Hz loop on absolute deadlines. Between ticks it waits in ``poll`` for control
datagrams; a new valid control is applied AT ONCE (not at the next tick), so the loop
adds no tick quantisation to the delay the network made. Every tick it reads the
robot, applies the command for the tick (or stops the robot when the watchdog says so)
and, every state period, sends the state. The robot adapter's errors (a lost
connection) mark the state packets faulty and are retried; the loop never dies of them.
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nmpc_testbed.errors import RobotError
from nmpc_testbed.nodes.plant import Command, PlantCore
from nmpc_testbed.nodes.server import RECV_BYTES
from nmpc_testbed.robot.base import JointState, Robot, speed_command_for_acceleration


@dataclass
class PlantLog:
    """Per tick and per application of a new control; columns at the end."""

    ticks: dict[str, list] = field(default_factory=lambda: {k: [] for k in TICK_COLUMNS})
    applied: dict[str, list] = field(default_factory=lambda: {k: [] for k in APPLIED_COLUMNS})
    robot_errors: list[str] = field(default_factory=list)

    def tick(self, t_ns: int, mono_ns: int, state: JointState | None, cmd: Command) -> None:
        r = self.ticks
        r["t_ns"].append(t_ns)
        r["mono_ns"].append(mono_ns)
        r["robot_time_s"].append(state.robot_time_s if state else np.nan)
        r["q_rad"].append(state.q_rad if state else np.full(6, np.nan))
        r["qd_rad_s"].append(state.qd_rad_s if state else np.full(6, np.nan))
        r["u_rad_s2"].append(cmd.u_rad_s2)
        r["stopped"].append(int(cmd.stop))
        r["based_on_ns"].append(cmd.based_on_ns)
        r["index"].append(cmd.index)

    def columns(self, which: str = "ticks") -> dict[str, np.ndarray]:
        rows = self.ticks if which == "ticks" else self.applied
        out: dict[str, np.ndarray] = {}
        for k, v in rows.items():
            a = np.asarray(v)
            if a.ndim == 2:
                for j in range(a.shape[1]):
                    out[f"{k}_{j}"] = a[:, j]
            elif a.size == 0 and k in ("q_rad", "qd_rad_s", "u_rad_s2"):
                for j in range(6):
                    out[f"{k}_{j}"] = np.empty(0)
            else:
                out[k] = a.astype(np.int64) if a.dtype == object else a
        return out


TICK_COLUMNS = ("t_ns", "mono_ns", "robot_time_s", "q_rad", "qd_rad_s", "u_rad_s2", "stopped",
                "based_on_ns", "index")
APPLIED_COLUMNS = ("t_ns", "based_on_ns", "send_time_ns")
_REST = np.zeros(6)


def run_plant(core: PlantCore, robot: Robot, sock: socket.socket, server: tuple[str, int], *,
              until_ns: int | None = None, should_stop: Callable[[], bool] = lambda: False,
              clock_ns: Callable[[], int] = time.time_ns, log: PlantLog | None = None) -> dict:
    """Run the plant loop until ``until_ns`` or ``should_stop()``. The robot is stopped
    when the loop ends, however it ends. A robot error marks the node faulty (state
    packets say so) until a read succeeds again: the adapter reconnects by itself."""
    s = core.settings
    period_ns = round(s.robot_period_s * 1e9)
    every = s.ticks_per_state
    stop_accel = s.stop_accel_rad_s2
    state: JointState | None = None
    k = 0
    late_ticks = 0
    sent = send_errors = 0
    next_tick = time.monotonic_ns()

    def apply(cmd: Command, now_ns: int) -> None:
        if state is None or core.fault:
            return
        try:
            if cmd.stop:
                # A speed command to rest, not speedStop: speedStop blocks until the
                # robot stands still, and the loop must keep listening for a controller
                # that comes back.
                robot.command_speed(_REST, stop_accel, s.robot_period_s)
            else:
                qd_target, a = speed_command_for_acceleration(state.qd_rad_s, cmd.u_rad_s2, s.robot_period_s)
                robot.command_speed(qd_target, a, s.robot_period_s)
        except RobotError as e:
            core.fault = True
            if log is not None:
                log.robot_errors.append(f"{now_ns}: {e}")

    try:
        while not should_stop():
            wait_s = (next_tick - time.monotonic_ns()) / 1e9
            # select takes microseconds (poll only whole milliseconds, rounded up: up
            # to 1 ms late every tick).
            if wait_s > 0 and select.select([sock], [], [], wait_s)[0]:
                while True:
                    try:
                        data, _peer = sock.recvfrom(RECV_BYTES)
                    except (BlockingIOError, OSError):
                        break
                    now = clock_ns()
                    if core.on_datagram(data, now):
                        cmd = core.command(now)
                        # The velocity target is built on the robot's current velocity:
                        # read it now, not at the last tick.
                        with contextlib.suppress(RobotError):
                            state = robot.read_state()
                        apply(cmd, now)
                        if log is not None and not cmd.stop:
                            log.applied["t_ns"].append(clock_ns())
                            log.applied["based_on_ns"].append(cmd.based_on_ns)
                            log.applied["send_time_ns"].append(core.echo_send_ns)
                continue
            # The tick.
            now = clock_ns()
            if until_ns is not None and now >= until_ns:
                break
            if time.monotonic_ns() - next_tick > period_ns:
                late_ticks += 1
            try:
                state = robot.read_state()
                core.fault = False
            except RobotError as e:
                core.fault = True
                if log is not None:
                    log.robot_errors.append(f"{now}: {e}")
            cmd = core.command(now)
            apply(cmd, now)
            if k % every == 0 and state is not None:
                try:
                    sock.sendto(core.state_datagram(now, clock_ns(), state), server)
                    sent += 1
                except OSError:
                    send_errors += 1
            if log is not None:
                log.tick(now, time.monotonic_ns(), state, cmd)
            k += 1
            next_tick += period_ns
            behind = time.monotonic_ns() - next_tick
            if behind > 50 * period_ns:
                # Far behind (the host stalled): skip ahead instead of bursting.
                next_tick = time.monotonic_ns() + period_ns
    finally:
        with contextlib.suppress(RobotError):
            robot.stop()
    return {"ticks": k, "late_ticks": late_ticks, "state_sent": sent, "send_errors": send_errors,
            "watchdog_trips": core.watchdog_trips}
