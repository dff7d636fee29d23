"""Scores of a run, computed from its trace alone (the paper's metrics and a few more).

- ISE (paper, Sec. III-A): (1 / (6 n)) sum_j sum_i (q_j(i) - r_j(i))^2 over all six joints
  and all n samples of the trace [rad^2].
- RSS (paper, Sec. III-B): (1 / n) sum_i (x_1(i) - x_1,ideal(i))^2 over the joints that move
  in the experiment (the sine moves one joint), where the ideal state is the reference
  motion [rad^2]. The paper calls the ideal "the state the system should have"; we take the
  reference itself, so RSS measures tracking and network effects together, and is
  comparable across controllers.
- overshoot and settling time per step (multi-step), phase lag (sine), the RMS input
  (a loop that tracks well in position can still chatter between the acceleration
  bounds; this shows it), and the age of what the actuator acted on.
Samples are the robot's ticks (500 Hz) so both metrics are means, independent of rate.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass(frozen=True, slots=True)
class Trace:
    """The robot's truth at every tick, with what it was asked to do."""

    t_s: np.ndarray  # (n,) run time
    q_rad: np.ndarray  # (n, 6)
    qd_rad_s: np.ndarray  # (n, 6)
    q_ref_rad: np.ndarray  # (n, 6)
    qd_ref_rad_s: np.ndarray  # (n, 6)
    u_rad_s2: np.ndarray  # (n, 6) acceleration the actuator applied
    stopped: np.ndarray  # (n,) bool: the plant node's watchdog held the robot stopped
    control_age_s: np.ndarray  # (n,) now - sample time of the state the applied control is based on (nan: none)

    def columns(self) -> dict[str, np.ndarray]:
        cols: dict[str, np.ndarray] = {"t_s": self.t_s}
        for name, arr in (("q_ref_rad", self.q_ref_rad), ("qd_ref_rad_s", self.qd_ref_rad_s),
                          ("q_rad", self.q_rad), ("qd_rad_s", self.qd_rad_s),
                          ("u_rad_s2", self.u_rad_s2)):
            for j in range(arr.shape[1]):
                cols[f"{name}_{j}"] = arr[:, j]
        cols["stopped"] = self.stopped.astype(int)
        cols["control_age_s"] = self.control_age_s
        return cols

    @classmethod
    def from_columns(cls, cols: dict[str, np.ndarray]) -> Trace:
        def stack(name: str) -> np.ndarray:
            return np.column_stack([cols[f"{name}_{j}"] for j in range(6)])

        return cls(t_s=cols["t_s"], q_rad=stack("q_rad"), qd_rad_s=stack("qd_rad_s"),
                   q_ref_rad=stack("q_ref_rad"), qd_ref_rad_s=stack("qd_ref_rad_s"),
                   u_rad_s2=stack("u_rad_s2"), stopped=cols["stopped"].astype(bool),
                   control_age_s=cols["control_age_s"])


@dataclass(frozen=True, slots=True)
class StepResponse:
    t_step_s: float
    size_rad: float
    overshoot_pct: float
    settling_time_s: float | None  # None: never settled within the hold
    delay_s: float | None  # time to cross half the step


@dataclass(frozen=True, slots=True)
class Metrics:
    ise_rad2: float
    rss_rad2: float
    max_abs_error_rad: float
    phase_lag_s: float | None = None
    steps: tuple[StepResponse, ...] = ()
    control_age_median_s: float | None = None
    control_age_p99_s: float | None = None
    stopped_fraction: float = 0.0
    max_abs_u_rad_s2: float = 0.0
    max_abs_qd_rad_s: float = 0.0
    u_rms_rad_s2: float = 0.0  # RMS input on the moving joints: chatter shows here
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["steps"] = [asdict(s) for s in self.steps]
        return d


def ise(trace: Trace) -> float:
    err = trace.q_rad - trace.q_ref_rad
    return float(np.mean(err * err))


def rss(trace: Trace, joints: list[int]) -> float:
    err = trace.q_rad[:, joints] - trace.q_ref_rad[:, joints]
    return float(np.mean(err * err))


def phase_lag_s(t_s: np.ndarray, q: np.ndarray, q_ref: np.ndarray, period_s: float,
                skip_s: float | None = None) -> float:
    """The lag of ``q`` behind ``q_ref`` at the reference frequency, by a least-squares fit
    of a sine and cosine (steady state: the first period is skipped)."""
    w = 2 * np.pi / period_s
    keep = t_s >= (period_s if skip_s is None else skip_s)
    t = t_s[keep]
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])

    def phase(y: np.ndarray) -> float:
        a, b, _ = np.linalg.lstsq(basis, y[keep], rcond=None)[0]
        return float(np.arctan2(b, a))

    d = phase(q_ref) - phase(q)
    d = (d + np.pi) % (2 * np.pi) - np.pi
    return float(d / w)


def step_responses(trace: Trace, step_times_s: list[float], hold_s: float,
                   joint: int = 0, band: float = 0.02) -> tuple[StepResponse, ...]:
    out = []
    t = trace.t_s
    for ts in step_times_s:
        before = t < ts
        window = (t >= ts) & (t < ts + hold_s)
        if not before.any() or not window.any():
            continue
        start = float(trace.q_ref_rad[before, joint][-1])
        target = float(trace.q_ref_rad[window, joint][0])
        size = target - start
        if abs(size) < 1e-9:
            continue
        y = (trace.q_rad[window, joint] - start) / size  # 0 -> 1 normalised
        tw = t[window]
        overshoot = max(0.0, float(np.max(y)) - 1.0) * 100.0
        outside = np.abs(y - 1.0) > band
        if not outside.any():
            settle: float | None = 0.0
        elif outside[-1]:
            settle = None
        else:
            settle = float(tw[np.nonzero(outside)[0][-1] + 1] - ts)
        crossed = np.nonzero(y >= 0.5)[0]
        delay = float(tw[crossed[0]] - ts) if crossed.size else None
        out.append(StepResponse(ts, size, overshoot, settle, delay))
    return tuple(out)


def compute_metrics(trace: Trace, moving_joints: list[int], *, sine_period_s: float | None = None,
                    step_times_s: list[float] | None = None, hold_s: float | None = None,
                    extra: dict | None = None) -> Metrics:
    err = np.abs(trace.q_rad - trace.q_ref_rad)
    ages = trace.control_age_s[np.isfinite(trace.control_age_s)]
    lag = None
    if sine_period_s is not None and trace.t_s[-1] > 2 * sine_period_s:
        j = moving_joints[0]
        lag = phase_lag_s(trace.t_s, trace.q_rad[:, j], trace.q_ref_rad[:, j], sine_period_s)
    steps: tuple[StepResponse, ...] = ()
    if step_times_s and hold_s:
        steps = step_responses(trace, step_times_s, hold_s, joint=moving_joints[0])
    return Metrics(
        ise_rad2=ise(trace),
        rss_rad2=rss(trace, moving_joints),
        max_abs_error_rad=float(err.max()),
        phase_lag_s=lag,
        steps=steps,
        control_age_median_s=float(np.median(ages)) if ages.size else None,
        control_age_p99_s=float(np.percentile(ages, 99)) if ages.size else None,
        stopped_fraction=float(np.mean(trace.stopped)),
        max_abs_u_rad_s2=float(np.max(np.abs(trace.u_rad_s2))),
        max_abs_qd_rad_s=float(np.max(np.abs(trace.qd_rad_s))),
        u_rms_rad_s2=float(np.sqrt(np.mean(trace.u_rad_s2[:, moving_joints] ** 2))),
        extra=dict(extra or {}),
    )


def percentiles(values: np.ndarray | list[float], qs: tuple[float, ...] = (50, 99)) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {}
    out = {f"p{q:g}": float(np.percentile(a, q)) for q in qs}
    out["max"] = float(a.max())
    out["n"] = int(a.size)
    return out
