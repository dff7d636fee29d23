"""The robot as the plant node sees it: one protocol, three implementations.

``rtde`` (a real UR5e, URSim or our mock, through ur-rtde), ``simulated`` (in process,
what ``sim`` mode uses). ur-rtde's camelCase appears only in ``robot/rtde.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from nmpc_testbed.robot.physics import abs_max


@dataclass(frozen=True, slots=True)
class JointState:
    """What the robot reports: its own clock and the six joints."""

    robot_time_s: float
    q_rad: np.ndarray  # (6,)
    qd_rad_s: np.ndarray  # (6,)


class Robot(Protocol):
    def read_state(self) -> JointState: ...

    def command_speed(self, qd_target_rad_s: np.ndarray, accel_rad_s2: float, dt_s: float) -> None:
        """UR speedJ: move every joint toward its target velocity, the leading joint at
        ``accel_rad_s2``, the others scaled so they arrive together, for ``dt_s``."""
        ...

    def stop(self) -> None:
        """Decelerate to standstill (speedStop). Safe to call at any time, repeatedly."""
        ...

    def close(self) -> None: ...


def speed_command_for_acceleration(qd_rad_s: np.ndarray, u_rad_s2: np.ndarray,
                                   dt_s: float) -> tuple[np.ndarray, float]:
    """The speedJ that applies joint acceleration ``u`` for one robot tick.

    speedJ(qd + u dt, a = max|u|, t = dt): valid on a real UR and exact on a double
    integrator that scales each joint's acceleration to arrive together.
    """
    return qd_rad_s + u_rad_s2 * dt_s, abs_max(u_rad_s2)
