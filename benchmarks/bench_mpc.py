"""MPC step for six joints, N = 30, dt = 50 ms: time and accuracy of both backends on two
workloads, each timed against the cheapest step there is on the same states.

Workloads (the controller inputs, predicted state and reference window, of closed loops
of ``benchmarks.tune_control.closed_loop``, stepped by the default backend):

- the paper's mix: the experiments' sine (one joint) and six-joint multi-step, each
  without delay and with 100 ms forward + 100 ms backward delay;
- saturating: large steps on every joint (every 3 s the targets flip between +-3..5.5 rad:
  moves of up to 11 rad, velocity-limited), then a sine faster than the bounds allow
  (2.5 rad, 2 s: peak 7.9 rad/s and 25 rad/s^2), without delay, with 100+100 ms delay (the
  loop overshoots the velocity bound: over-speed states whose QP is infeasible), and
  without delay but with pushes (a joint's velocity or angle set beyond what its bounds
  can recover in one step: 3.6 rad/s, 6.2 rad, 5.9 rad at 3.14 rad/s outward, ...).

Timing: each backend steps through a workload in order with its memory threaded, as in a
run; the default backend three passes, OSQP one. Right after each default step the floor,
the unconstrained gain clipped to the input bound (what any step costs at least), is timed
on the same state, so both see the same machine. Medians and p99 are over every step of
every pass (wall time of ``Mpc.step``); the goals are ratios within the run, as times move
with the host.

"Exact" (``benchmarks.mpc_reference``) is independent of the MPC's code: per joint-step
the un-condensed QP from the paper's definitions, an interior-point solve, then the KKT
system on its active set, accepted only where every KKT condition holds; where it is not
certified, a linear program decides whether the hard QP is infeasible. The accuracy goals
are over the certified joint-steps (the hard QP feasible). A recovery plan (hard QP
infeasible) is compared with the exact-penalty soft QP of the reference, on a sample.
"""

from __future__ import annotations

import math
import os
import re
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from benchmarks.goals import Goal
from benchmarks.mpc_reference import exact_hard, problems_from_steps, soft_reference
from benchmarks.tune_control import closed_loop, motions
from nmpc_testbed.control.model import JointModel, propagate
from nmpc_testbed.control.mpc import Mpc

DT_S = 0.05
HORIZON = 30
PASSES = 3
RECOVERY_SAMPLE = 40  # recovery joint-steps per workload checked against the soft QP


@dataclass(frozen=True, slots=True)
class Saturating:
    """Steps on every joint, then a sine faster than the bounds (see the module docstring)."""

    steps_until_s: float = 12.0
    hold_s: float = 3.0
    sine_amplitude_rad: float = 2.5
    sine_period_s: float = 2.0
    name: str = "saturating"

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        sign = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
        amplitude = np.array([5.5, 5.0, 4.5, 4.0, 3.5, 3.0])
        flip = np.where(np.floor(t / self.hold_s) % 2 == 0, 1.0, -1.0)
        stepping = (t < self.steps_until_s)[:, None]
        w = 2 * np.pi / self.sine_period_s
        ts = t - self.steps_until_s
        out = np.zeros((t.size, 6, 2))
        out[:, :, 0] = np.where(stepping, flip[:, None] * amplitude * sign,
                                self.sine_amplitude_rad * np.sin(w * ts)[:, None] * sign)
        out[:, :, 1] = np.where(stepping, 0.0,
                                self.sine_amplitude_rad * w * np.cos(w * ts)[:, None] * sign)
        return out


SATURATING_S = 20.0
# (time, joint, angle or None to keep, velocity or None to keep, velocity factor): states
# no single step can bring back within the bounds.
PUSHES = [
    (1.5, 0, None, 3.6, None),        # over speed
    (3.5, 1, 6.2, 0.0, None),         # beyond the angle bound
    (5.0, 2, 5.9, 3.14, None),        # at the angle bound, full speed outward
    (6.5, 3, None, -3.6, None),
    (8.0, 4, -6.2, 0.0, None),
    (9.5, 5, -5.9, -3.14, None),
    (13.0, None, None, None, 1.5),    # every joint at once: 1.5 times its speed
    (15.5, 0, 6.1, 2.5, None),        # beyond the angle bound, still moving outward
    (17.0, 3, None, 5.0, None),       # far over speed
]


def pushed_loop(mpc: Mpc, motion: Saturating, duration_s: float) -> list:
    """A no-delay closed loop on the exact plant, with PUSHES applied to its state."""
    states: list = []
    x = np.zeros((6, 2))
    memory = None
    pushes = {round(t / DT_S): (j, q, qd, f) for t, j, q, qd, f in PUSHES}
    for k in range(round(duration_s / DT_S)):
        t = k * DT_S
        if k in pushes:
            j, q, qd, factor = pushes[k]
            joints = range(6) if j is None else [j]
            for jj in joints:
                if q is not None:
                    x[jj, 0] = q
                if qd is not None:
                    x[jj, 1] = qd
                if factor is not None:
                    x[jj, 1] *= factor
        reference = motion.evaluate(t + DT_S * np.arange(mpc.horizon + 1))
        states.append((t, x.copy(), reference))
        step = mpc.step(t, x, reference, memory)
        memory = step.memory
        q_next, qd_next = propagate(x[:, 0], x[:, 1], step.u0, DT_S)
        x = np.column_stack([q_next, qd_next])
    return states


def _loops(mpc: Mpc, runs: list[tuple[str, object, float]]) -> tuple[list, dict[str, slice]]:
    """The states of closed loops of (label, motion, duration), each without delay and with
    100+100 ms, in order, and which slice of them each loop is."""
    states: list = []
    loops: dict[str, slice] = {}
    for name, motion, duration in runs:
        for delay_s in (0.0, 0.1):
            run = closed_loop(mpc, motion, duration, forward_delay_s=delay_s,
                              backward_delay_s=delay_s, keep_states=True)
            label = f"{name}, {'no delay' if delay_s == 0 else '100+100 ms'}"
            loops[label] = slice(len(states), len(states) + len(run.states))
            states.extend(run.states)
    return states, loops


def paper_states(mpc: Mpc) -> tuple[list, dict[str, slice]]:
    return _loops(mpc, [(name, motion, duration)
                        for name, (motion, duration) in motions().items()])


def saturating_states(mpc: Mpc) -> tuple[list, dict[str, slice]]:
    motion = Saturating()
    states, loops = _loops(mpc, [("steps + fast sine", motion, SATURATING_S)])
    pushed = pushed_loop(mpc, motion, SATURATING_S)
    loops["steps + fast sine, pushes"] = slice(len(states), len(states) + len(pushed))
    states.extend(pushed)
    return states, loops


def time_default(mpc: Mpc, states: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Per-step wall and thread-CPU times of the step and wall times of the floor on the
    same state [s], over PASSES passes; the last pass's results."""
    wall, cpu, floor, results = [], [], [], []
    gain, u_max = mpc.gain, mpc.qp.u_max
    for p in range(PASSES):
        memory = None
        for t, x, ref in states:
            c0 = time.thread_time()
            t0 = time.perf_counter()
            st = mpc.step(t, x, ref, memory)
            t1 = time.perf_counter()
            cpu.append(time.thread_time() - c0)
            wall.append(t1 - t0)
            t0 = time.perf_counter()
            np.clip(gain.sequence(x, ref), -u_max, u_max)
            floor.append(time.perf_counter() - t0)
            memory = st.memory
            if p == PASSES - 1:
                results.append(st)
    return np.array(wall), np.array(cpu), np.array(floor), results


def time_osqp(mpc: Mpc, states: list) -> tuple[np.ndarray, np.ndarray, list, np.ndarray]:
    """One pass: wall and thread-CPU times [s], results, and OSQP's own u0 (before its
    certification) per step (6,) (NaN where it had none)."""
    wall, cpu, results, raw = [], [], [], []
    memory = None
    backend = mpc._backend
    for t, x, ref in states:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        st = mpc.step(t, x, ref, memory)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        memory = st.memory
        results.append(st)
        raw.append(backend.raw_u[0].copy())
    return np.array(wall), np.array(cpu), results, np.array(raw)


def _us(times_s: np.ndarray) -> tuple[float, float, float]:
    us = times_s * 1e6
    return float(np.median(us)), float(np.percentile(us, 99)), float(us.max())


def _velocity_envelope_excess(mpc: Mpc, states: list, results: list) -> float:
    """Largest amount by which any plan's predicted |qd_i| exceeds max(qd_max,
    |qd_0| - u_max dt i): beyond the bound by more than decelerating from the start
    leaves it (0 if none)."""
    lim = mpc.model.limits
    i = np.arange(1, mpc.horizon + 1)[:, None]
    worst = 0.0
    for (_t, x, _r), st in zip(states, results, strict=True):
        qd = mpc.predict(x, st.u_sequence)[:, :, 1]
        envelope = np.maximum(lim.qd_max_rad_s, np.abs(x[:, 1])[None, :] - lim.u_max_rad_s2 * DT_S * i)
        worst = max(worst, float(np.max(np.abs(qd) - envelope)))
    return max(worst, 0.0)


@dataclass
class Workload:
    name: str
    states: list
    loops: dict[str, slice]
    wall: np.ndarray
    cpu: np.ndarray
    floor: np.ndarray
    results: list
    osqp_wall: np.ndarray
    osqp_cpu: np.ndarray
    osqp_results: list
    osqp_raw_u0: np.ndarray


def _detail(st: object, key: str) -> int:
    m = re.search(rf"{key}=(\d+)", st.detail)
    return int(m.group(1)) if m else 0


def report(w: Workload, mpc: Mpc, osqp_max_iter: int) -> dict[str, float]:
    """Print the workload's tables; returns the numbers the goals use."""
    n_steps = len(w.states)
    med, p99, mx = _us(w.wall)
    fmed, fp99, fmx = _us(w.floor)
    omed, op99, omx = _us(w.osqp_wall)
    print(f"\n--- {w.name}: {n_steps} steps ({', '.join(w.loops)}), default x{PASSES}, OSQP x1")
    print(f"{'wall time':<26}{'median us':>10}{'p99 us':>10}{'max us':>10}")
    for label, (a, b, c) in (("default backend", (med, p99, mx)), ("OSQP backend", (omed, op99, omx)),
                             ("clipped gain (floor)", (fmed, fp99, fmx))):
        print(f"{label:<26}{a:10.1f}{b:10.1f}{c:10.1f}")
    print("thread CPU time (what the step costs without other processes):")
    for label, t in (("default backend", w.cpu), ("OSQP backend", w.osqp_cpu)):
        a, b, c = _us(t)
        print(f"{label:<26}{a:10.1f}{b:10.1f}{c:10.1f}")
    cmed, cp99, _ = _us(w.cpu)
    print(f"default / floor: median {med / fmed:.2f}x, p99 {p99 / fmed:.2f}x (of the floor's "
          f"median; in thread CPU time {cmed / fmed:.2f}x, {cp99 / fmed:.2f}x); OSQP / default "
          f"median: {omed / med:.1f}x")
    # Each state's quickest of the passes, for the step and the floor: what a step costs
    # when nothing else took the core meanwhile (not the goal's statistic; shown because a
    # shared host preempts and slows single steps by milliseconds).
    best = w.wall.reshape(PASSES, n_steps).min(axis=0)
    best_floor = w.floor.reshape(PASSES, n_steps).min(axis=0)
    bmed, bp99, _ = _us(best)
    bfmed, _, _ = _us(best_floor)
    print(f"each state's best of {PASSES} passes: default median {bmed:.1f} us, p99 {bp99:.1f} us; "
          f"floor median {bfmed:.1f} us: {bmed / bfmed:.2f}x, {bp99 / bfmed:.2f}x")
    print("default backend per closed loop (all passes):")
    for label, part in w.loops.items():
        t = np.concatenate([w.wall[p * n_steps:(p + 1) * n_steps][part] for p in range(PASSES)])
        a, b, c = _us(t)
        f = np.concatenate([w.floor[p * n_steps:(p + 1) * n_steps][part] for p in range(PASSES)])
        print(f"  {label:<30} median {a:7.1f} us  p99 {b:7.1f} us  max {c:8.1f} us  "
              f"(floor median {np.median(f) * 1e6:5.1f} us)")
    # where the time goes (last pass)
    last = w.wall[-n_steps:]
    groups: dict[str, list[float]] = {}
    pdas = dual = dual_joints = 0
    for st, t in zip(w.results, last, strict=True):
        if st.detail == "unconstrained optimum":
            key = "no joint constrained"
        else:
            dj = _detail(st, "dual joints")
            key = f"{_detail(st, 'joints')} constrained" + (", dual method" if dj else "")
            pdas += _detail(st, "pdas")
            dual += _detail(st, "dual")
            dual_joints += dj
        groups.setdefault(key, []).append(t * 1e6)
    print("default backend step time by case (last pass):")
    for key in sorted(groups):
        v = groups[key]
        print(f"  {key:<34} {len(v):5d} steps  median {np.median(v):7.1f} us  max {max(v):8.1f} us")
    print(f"C solver, last pass: {pdas} PDAS iterations, {dual} dual-method iterations on "
          f"{dual_joints} joint-steps (PDAS did not settle)")
    # paths and fallbacks per joint and reason
    statuses = Counter(st.status for st in w.results)
    fallbacks = Counter((j, path, why) for st in w.results for j, path, why in st.fallbacks)
    print(f"step statuses (default, last pass): {dict(statuses)}")
    for (j, path, why), count in sorted(fallbacks.items()):
        print(f"  joint {j} {path}: {why}: {count}")
    o_statuses = Counter(st.status for st in w.osqp_results)
    o_fallbacks = Counter((path, why) for st in w.osqp_results for _j, path, why in st.fallbacks)
    print(f"step statuses (OSQP): {dict(o_statuses)}; max step {omx / 1e3:.2f} ms wall, "
          f"{w.osqp_cpu.max() * 1e3:.2f} ms CPU (period {DT_S * 1e3:g} ms); OSQP max_iter "
          f"{osqp_max_iter} per joint")
    for (path, why), count in sorted(o_fallbacks.items()):
        print(f"  {path}: {why}: {count} joint-steps")

    # accuracy against the reference
    problem, where = problems_from_steps(w.states, DT_S)
    t0 = time.perf_counter()
    exact = exact_hard(problem)
    ok = exact.certified
    u0 = np.array([w.results[i].u0[j] for i, j in where])
    u0_o = np.array([w.osqp_results[i].u0[j] for i, j in where])
    raw = np.array([w.osqp_raw_u0[i, j] for i, j in where])
    o_path = np.array([all(jj != j for jj, _p, _w in w.osqp_results[i].fallbacks) for i, j in where])
    err = float(np.max(np.abs(u0[ok] - exact.u0[ok]))) if ok.any() else math.inf
    err_o = float(np.max(np.abs(u0_o[ok & o_path] - exact.u0[ok & o_path]))) if (ok & o_path).any() else math.inf
    def worst(mask: np.ndarray, values: np.ndarray) -> float:
        return float(np.max(np.abs(values[mask] - exact.u0[mask]))) if mask.any() else math.nan

    raw_ok = ok & np.isfinite(raw)
    err_raw = worst(raw_ok & o_path, raw)  # OSQP's own answer where it was certified
    err_raw_rest = worst(raw_ok & ~o_path, raw)  # and where it was not (the step fell back)
    uncertain = int((~ok & ~exact.infeasible).sum())
    print(f"reference ({time.perf_counter() - t0:.1f} s): {int(ok.sum())} joint-steps certified, "
          f"{int(exact.infeasible.sum())} infeasible (LP), {uncertain} neither; interior point "
          f"alone within {exact.ipm_error.max():.1e} of the certified optimum")
    print(f"|u0 - exact| max over certified joint-steps: default {err:.2e}; OSQP backend "
          f"{err_o:.2e} (the joint-steps it certified, {int((ok & o_path).sum())}); OSQP's own "
          f"u0 before the check: {err_raw:.2e} where it certified, {err_raw_rest:.2e} where it "
          f"did not ({int((raw_ok & ~o_path).sum())}, fell back)")
    # joint-steps the default backend handled as recovery vs the hard QP's feasibility
    recovery = np.array([any(jj == j and p == "recovery" for jj, p, _w in w.results[i].fallbacks)
                         for i, j in where])
    print(f"recovery plans: {int(recovery.sum())} joint-steps, of them infeasible by the LP: "
          f"{int((recovery & exact.infeasible).sum())}; infeasible joint-steps not on a recovery "
          f"plan: {int((exact.infeasible & ~recovery).sum())}")
    soft_err = 0.0
    picks = np.flatnonzero(recovery)
    if picks.size:
        picks = picks[np.linspace(0, picks.size - 1, min(RECOVERY_SAMPLE, picks.size)).astype(int)]
        for k in picks:
            i, j = where[k]
            _t, x, ref = w.states[i]
            soft = soft_reference(x[j], ref[1:, j, :], DT_S)
            soft_err = max(soft_err, float(np.max(np.abs(soft - w.results[i].u_sequence[:, j]))))
        print(f"recovery plans vs the exact-penalty soft QP ({picks.size} sampled): max |u - soft| "
              f"{soft_err:.2e} over whole plans")
    excess = _velocity_envelope_excess(mpc, w.states, w.results)
    print(f"plans beyond the velocity bound by more than decelerating at 4 rad/s^2 from the "
          f"start leaves: max excess {excess:.2e} rad/s")
    return {"median_x": med / fmed, "p99_x": p99 / fmed, "osqp_x": omed / med, "err": err,
            "err_osqp": err_o, "osqp_max_s": omx / 1e6, "uncertain": uncertain}


def host_interruptions(seconds: float = 1.0, gap_s: float = 5e-6) -> tuple[float, float]:
    """(per second, median length [us]) of the gaps over ``gap_s`` a busy loop sees: the
    time the host takes a running thread away (its timer tick, a hypervisor's exits). A
    step of length T meets one with a chance of about T x rate, so where T x rate nears
    1 %, the p99 of any step is its own time plus such a gap, whatever the solver does."""
    clock = time.perf_counter
    gaps = []
    last = clock()
    end = last + seconds
    while last < end:
        now = clock()
        if now - last > gap_s:
            gaps.append(now - last)
        last = now
    return len(gaps) / seconds, float(np.median(gaps)) * 1e6 if gaps else 0.0


def main() -> list[Goal]:
    load = os.getloadavg()
    print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores)")
    rate, gap_us = host_interruptions()
    print(f"this host took a busy thread away {rate:.0f} times a second (median {gap_us:.1f} us; "
          f"gaps over 5 us in a 1 s busy loop)")
    print(f"dt = {DT_S * 1e3:g} ms, N = {HORIZON}")
    default = Mpc.build(JointModel(), DT_S, horizon=HORIZON, solver="daqp")
    osqp = Mpc.build(JointModel(), DT_S, horizon=HORIZON, solver="osqp")
    goals: list[Goal] = []
    numbers = {}
    for name, make in (("paper's mix", paper_states), ("saturating", saturating_states)):
        states, loops = make(default)
        wall, cpu, floor, results = time_default(default, states)
        o_wall, o_cpu, o_results, raw = time_osqp(osqp, states)
        w = Workload(name, states, loops, wall, cpu, floor, results, o_wall, o_cpu, o_results, raw)
        numbers[name] = report(w, default, osqp._backend.max_iter)
        step_s = float(np.median(wall))
        print(f"a step of the median {step_s * 1e6:.1f} us meets one of the host's gaps with a "
              f"chance of about {rate * step_s:.1%}")
    for name, key in (("paper's mix", "paper"), ("saturating", "saturating")):
        v = numbers[name]
        goals += [
            Goal(f"mpc_{key}_median_vs_floor", v["median_x"], "<=", 3.0, "x"),
            Goal(f"mpc_{key}_p99_vs_floor", v["p99_x"], "<=", 5.0, "x"),
            Goal(f"mpc_{key}_osqp_over_default", v["osqp_x"], ">=", 20.0, "x"),
            Goal(f"mpc_{key}_u0_error", v["err"], "<=", 1e-9),
            Goal(f"mpc_{key}_osqp_u0_error", v["err_osqp"], "<=", 1e-9),
            Goal(f"mpc_{key}_osqp_max_step", v["osqp_max_s"] * 1e3, "<=", DT_S * 1e3, "ms"),
        ]
    return goals


if __name__ == "__main__":
    for goal in main():
        print(goal.as_dict())
