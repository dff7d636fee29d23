"""The robot in process: the mock's joint physics, advanced by the caller's clock.

What ``sim`` mode drives. The plant node talks to it through the same Robot protocol as
to a UR over ur-rtde; ``advance`` is the simulator's, standing in for real time.
"""

from __future__ import annotations

import numpy as np

from nmpc_testbed.robot.base import JointState
from nmpc_testbed.robot.physics import JointPhysics

STOP_ACCEL_RAD_S2 = 4.0


class SimulatedRobot:
    def __init__(self, q0_rad: np.ndarray | None = None) -> None:
        self.physics = JointPhysics()
        if q0_rad is not None:
            self.physics.q_rad = np.asarray(q0_rad, dtype=float).copy()
        self.robot_time_s = 0.0
        self.stops = 0

    def read_state(self) -> JointState:
        # JointPhysics replaces its arrays on every move and never writes into them,
        # so handing them out needs no copy.
        p = self.physics
        return JointState(self.robot_time_s, p.q_rad, p.qd_rad_s)

    def command_speed(self, qd_target_rad_s: np.ndarray, accel_rad_s2: float, dt_s: float) -> None:
        self.physics.command_speed(qd_target_rad_s, accel_rad_s2)

    def stop(self, accel_rad_s2: float = STOP_ACCEL_RAD_S2) -> None:
        self.stops += 1
        self.physics.command_stop(accel_rad_s2)

    def close(self) -> None:
        self.stop()

    def advance(self, dt_s: float) -> None:
        self.physics.advance(dt_s)
        self.robot_time_s += dt_s

    def accelerate(self, u_rad_s2: np.ndarray, ticks: int, dt_s: float):
        """``ticks`` ticks of the acceleration command at once (JointPhysics.accelerate)."""
        out = self.physics.accelerate(u_rad_s2, ticks, dt_s)
        if out is not None:
            self.robot_time_s += ticks * dt_s
        return out


class RealtimeSimulatedRobot(SimulatedRobot):
    """The simulated robot on the wall clock, for ``client --robot sim``: every read
    advances the joints to now, in the robot's own 2 ms ticks."""

    def __init__(self, q0_rad: np.ndarray | None = None, tick_s: float = 0.002) -> None:
        import time

        super().__init__(q0_rad)
        self._time = time.monotonic
        self._tick_s = tick_s
        self._last = self._time()

    def read_state(self) -> JointState:
        now = self._time()
        while now - self._last >= self._tick_s:
            self.advance(self._tick_s)
            self._last += self._tick_s
        return super().read_state()
