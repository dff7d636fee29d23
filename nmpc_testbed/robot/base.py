"""The robot as the plant node sees it: one protocol, three implementations.

``rtde`` (a real UR5e, URSim or our mock, through ur-rtde), ``simulated`` (in process,
what ``sim`` mode uses). ur-rtde's camelCase appears only in ``robot/rtde.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from nmpc_testbed.robot.physics import QD_MAX_RAD_S, abs_max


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


# A commanded velocity further than this from the measured one means the robot is not
# following the commands (a limit, a stop on the robot): start again from what it does.
RESYNC_RAD_S = 0.05


class SpeedCommander:
    """Joint accelerations into speedJ velocity targets, one per robot tick.

    The target is the commanded velocity integrated tick by tick (v += u dt), not the
    measured velocity plus u dt: a measured velocity one tick old (the robot's state
    stream and the node's tick are not in phase) would make the target what the robot
    already does, and the acceleration would be lost. With a = max|u| each target is
    reachable within its tick, so on a double integrator this is exact. The commanded
    velocity starts from the measured one, and starts again from it after a stop or
    when the robot is seen not to follow.
    """

    def __init__(self) -> None:
        self._v: np.ndarray | None = None
        self._base: np.ndarray | None = None

    @property
    def running(self) -> bool:
        """A tick has been commanded since the last reset (``revise`` has a base)."""
        return self._base is not None

    def reset(self) -> None:
        """Forget the commanded velocity (after a stop): the next tick starts from the measured one."""
        self._v = self._base = None

    def tick(self, qd_measured: np.ndarray, u_rad_s2: np.ndarray, dt_s: float) -> tuple[np.ndarray, float]:
        """The target for a new tick with acceleration ``u``."""
        if self._v is None or abs_max(self._v - qd_measured) > RESYNC_RAD_S:
            self._v = np.asarray(qd_measured, dtype=float)
        self._base = self._v
        return self.revise(u_rad_s2, dt_s)

    def revise(self, u_rad_s2: np.ndarray, dt_s: float) -> tuple[np.ndarray, float]:
        """The target for the current tick again, with a new ``u`` (a control that
        arrived after the tick began)."""
        v = self._base + u_rad_s2 * dt_s
        if abs_max(v) > QD_MAX_RAD_S:
            v = np.minimum(np.maximum(v, -QD_MAX_RAD_S), QD_MAX_RAD_S)
        self._v = v
        return v, abs_max(u_rad_s2)

    def advance(self, u_rad_s2: np.ndarray, ticks: int, dt_s: float) -> None:
        """``ticks`` ticks of ``u`` at once (what ``JointPhysics.accelerate`` moved)."""
        self._v = self._base = self._v + u_rad_s2 * (ticks * dt_s)
