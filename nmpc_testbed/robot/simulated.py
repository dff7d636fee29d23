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
        p = self.physics
        return JointState(self.robot_time_s, p.q_rad.copy(), p.qd_rad_s.copy())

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
