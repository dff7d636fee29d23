"""Six joints under UR motion commands, in discrete ticks: the mock's and the sim's body.

The URSim-free mock controller and the in-process simulated robot both move their joints
with ``JointPhysics.advance``, so a lab run on the mock and a sim run see the same plant.

speedJ semantics (as on a real UR): every joint moves toward its target velocity; the
joint with the largest change accelerates at ``a``, the others proportionally less so
all arrive together; once there, velocities hold until the next command. speedStop
decelerates every joint to rest at ``a``, together. A position target (servoJ/moveJ)
is followed by the motion planner in ``toward_position``. Velocities are clipped to the
joint speed limit and positions to the joint range (a real controller would
protective-stop there; the mock reports it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

N_JOINTS = 6
# UR5e: +-360 degrees per joint, 180 deg/s, and the paper's acceleration bound.
Q_RANGE_RAD = 2 * math.pi
QD_MAX_RAD_S = math.pi
A_MAX_RAD_S2 = 40.0


@dataclass(slots=True)
class JointPhysics:
    q_rad: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    qd_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    qd_target_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    accel_rad_s2: float = 0.0
    limit_hits: int = 0

    def command_speed(self, qd_target_rad_s: np.ndarray, accel_rad_s2: float) -> None:
        target = np.clip(np.asarray(qd_target_rad_s, dtype=float), -QD_MAX_RAD_S, QD_MAX_RAD_S)
        self.qd_target_rad_s = target
        self.accel_rad_s2 = float(min(max(accel_rad_s2, 0.0), A_MAX_RAD_S2))

    def command_stop(self, accel_rad_s2: float) -> None:
        self.command_speed(np.zeros(N_JOINTS), accel_rad_s2)

    def advance(self, dt_s: float) -> None:
        """Move the joints for ``dt_s`` under the current speed command (exact)."""
        delta = self.qd_target_rad_s - self.qd_rad_s
        lead = float(np.max(np.abs(delta)))
        if lead == 0.0:
            self.q_rad = self.q_rad + self.qd_rad_s * dt_s
        elif self.accel_rad_s2 <= 0.0:
            # No acceleration allowed: the target is never reached, velocities hold.
            self.q_rad = self.q_rad + self.qd_rad_s * dt_s
        else:
            t_reach = lead / self.accel_rad_s2
            acc = delta / t_reach  # per joint, so every joint arrives at t_reach
            t1 = min(t_reach, dt_s)
            q = self.q_rad + self.qd_rad_s * t1 + 0.5 * acc * t1 * t1
            qd = self.qd_rad_s + acc * t1
            if t1 < dt_s:
                qd = self.qd_target_rad_s.copy()
                q = q + qd * (dt_s - t1)
            self.q_rad, self.qd_rad_s = q, qd
        over = np.abs(self.q_rad) > Q_RANGE_RAD
        if over.any():
            self.limit_hits += 1
            self.q_rad = np.clip(self.q_rad, -Q_RANGE_RAD, Q_RANGE_RAD)
            self.qd_rad_s = np.where(over, 0.0, self.qd_rad_s)
            self.qd_target_rad_s = np.where(over, 0.0, self.qd_target_rad_s)

    def toward_position(self, q_target_rad: np.ndarray, v_max_rad_s: float, a_rad_s2: float,
                        dt_s: float) -> bool:
        """Set a speed command that brings the joints to ``q_target_rad`` (trapezoid,
        leading joint at ``v_max``/``a``), and return True once they are there."""
        err = np.asarray(q_target_rad, dtype=float) - self.q_rad
        lead = float(np.max(np.abs(err)))
        if lead < 1e-4 and float(np.max(np.abs(self.qd_rad_s))) < 1e-3:
            self.command_speed(np.zeros(N_JOINTS), max(a_rad_s2, 1e-3))
            return True
        a = max(min(a_rad_s2, A_MAX_RAD_S2), 1e-3)
        v = max(min(v_max_rad_s, QD_MAX_RAD_S), 1e-3)
        # Speed of the leading joint that still lets it stop at the target; the others
        # follow in proportion so the motion is a straight line in joint space.
        v_lead = min(v, math.sqrt(2.0 * a * lead), lead / dt_s)
        scale = v_lead / lead if lead > 0 else 0.0
        self.command_speed(err * scale, a)
        return False
