"""MPC step for six joints, N = 30, dt = 50 ms: time and accuracy of both backends.

States: the controller inputs (predicted state, reference window) of four closed loops of
``benchmarks.tune_control.closed_loop``: the experiments' sine (one joint) and six-joint
multi-step, each without delay and with 100 ms forward + 100 ms backward delay (the
delayed loops oscillate and saturate more). Each backend steps through them in order
with its memory threaded, as in a run, three passes; median and p99 are over every step
of every pass (wall time of ``Mpc.step``).

"Exact" is independent of both backends' condensing and solvers: per joint, the KKT
system of the un-condensed QP (states and inputs as variables, dynamics as equalities,
built here from the paper's definitions) on the active set of a candidate solution,
accepted only if the result is primal feasible and its multipliers have the right signs
(then it is THE optimum: the QP is strictly convex). Candidates: DAQP's solution, then
OSQP's; a state where neither certifies is counted and left out of the error.

The floor is the unconstrained gain clipped to the bounds (what ``fallback-gain`` does).
The "daqp backend" is the default solver: the unconstrained shortcut, then the C
active-set solver warm-started from the memory, then DAQP for any joint it gives up on
(see ``nmpc_testbed.control.mpc``). Nothing but the memory is carried between steps, so
the three passes cost the same.
"""

from __future__ import annotations

import os
import time

import numpy as np

from benchmarks.goals import Goal
from benchmarks.tune_control import closed_loop, motions
from nmpc_testbed.control.model import JointModel, discretize
from nmpc_testbed.control.mpc import Mpc

DT_S = 0.05
HORIZON = 30
PASSES = 3


def benchmark_states() -> tuple[list[tuple[float, np.ndarray, np.ndarray]], dict[str, slice]]:
    """The states in order, and which slice of them each closed loop is."""
    mpc = Mpc.build(JointModel(), DT_S, horizon=HORIZON)
    states: list = []
    loops: dict[str, slice] = {}
    for name, (motion, duration) in motions().items():
        for delay_s in (0.0, 0.1):
            run = closed_loop(mpc, motion, duration, forward_delay_s=delay_s,
                              backward_delay_s=delay_s, keep_states=True)
            label = f"{name}, {'no delay' if delay_s == 0 else '100+100 ms'}"
            loops[label] = slice(len(states), len(states) + len(run.states))
            states.extend(run.states)
    return states, loops


def time_steps(mpc: Mpc, states: list) -> tuple[np.ndarray, np.ndarray, list]:
    """Per-step wall and thread-CPU times [s] over PASSES passes, and the last pass's
    results. The CPU time leaves out what other processes took from this one: on a
    shared machine it shows what the step costs when the machine is quiet."""
    wall, cpu = [], []
    results = []
    for p in range(PASSES):
        memory = None
        for t, x, ref in states:
            c0 = time.thread_time()
            t0 = time.perf_counter()
            st = mpc.step(t, x, ref, memory)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            memory = st.memory
            if p == PASSES - 1:
                results.append(st)
    return np.array(wall), np.array(cpu), results


def time_floor(mpc: Mpc, states: list) -> np.ndarray:
    times = []
    gain = mpc.gain
    for _ in range(PASSES):
        for _t, x, ref in states:
            t0 = time.perf_counter()
            np.clip(gain.sequence(x, ref), -4.0, 4.0)
            times.append(time.perf_counter() - t0)
    return np.array(times)


class KktOracle:
    """The un-condensed QP of one joint and its KKT solve on a given active set."""

    def __init__(self, dt_s: float, horizon: int) -> None:
        dm = discretize(JointModel(), dt_s)
        a, b = dm.a, dm.b[:, 0]
        n = horizon
        self.n, self.a, self.b = n, a, b
        nx, nz = 2 * n, 3 * n
        self.nx, self.nz = nx, nz
        qx = np.diag([13.0, 1.8])
        self.p = np.zeros((nz, nz))
        for i in range(n):
            self.p[2 * i:2 * i + 2, 2 * i:2 * i + 2] = 2 * qx
        self.p[nx:, nx:] = 2 * 0.01 * np.eye(n)
        self.qx = qx
        self.aeq = np.zeros((nx, nz))
        for i in range(n):
            self.aeq[2 * i:2 * i + 2, 2 * i:2 * i + 2] = np.eye(2)
            if i > 0:
                self.aeq[2 * i:2 * i + 2, 2 * (i - 1):2 * i] = -a
            self.aeq[2 * i:2 * i + 2, nx + i] = -b
        self.bound = np.concatenate([np.tile([6.0, 3.14], n), np.full(n, 4.0)])

    def certify(self, x0: np.ndarray, r: np.ndarray, u: np.ndarray) -> np.ndarray | None:
        """The exact u (N,) if the active set of ``u`` is optimal, else None."""
        n, nx, nz = self.n, self.nx, self.nz
        q = np.zeros(nz)
        for i in range(n):
            q[2 * i:2 * i + 2] = -2 * self.qx @ r[2 * i:2 * i + 2]
        beq = np.zeros(nx)
        beq[:2] = self.a @ x0
        x = np.zeros(nx)
        s = x0.copy()
        for i in range(n):
            s = self.a @ s + self.b * u[i]
            x[2 * i:2 * i + 2] = s
        z = np.concatenate([x, u])
        upper = np.flatnonzero(z >= self.bound - 1e-7)
        lower = np.flatnonzero(z <= -self.bound + 1e-7)
        eye = np.eye(nz)
        c = np.vstack([eye[upper], eye[lower]]) if len(upper) + len(lower) else np.zeros((0, nz))
        d = np.concatenate([self.bound[upper], -self.bound[lower]])
        m_eq, m_act = nx, c.shape[0]
        size = nz + m_eq + m_act
        kkt = np.zeros((size, size))
        kkt[:nz, :nz] = self.p
        kkt[:nz, nz:nz + m_eq] = self.aeq.T
        kkt[:nz, nz + m_eq:] = c.T
        kkt[nz:nz + m_eq, :nz] = self.aeq
        kkt[nz + m_eq:, :nz] = c
        sol = np.linalg.solve(kkt, np.concatenate([-q, beq, d]))
        z_kkt, mu = sol[:nz], sol[nz + m_eq:]
        ok = (np.all(mu[:len(upper)] >= -1e-9) and np.all(mu[len(upper):] <= 1e-9)
              and np.all(np.abs(z_kkt) <= self.bound + 1e-9))
        return z_kkt[nx:] if ok else None


def exact_u0(states: list, candidates: list[list]) -> tuple[np.ndarray, int]:
    """(steps, 6) exact u0 per state (NaN where no candidate certifies), and that count."""
    oracle = KktOracle(DT_S, HORIZON)
    out = np.full((len(states), 6), np.nan)
    uncertified = 0
    for i, (_t, x, ref) in enumerate(states):
        r = ref[1:].transpose(1, 0, 2).reshape(6, 2 * HORIZON)
        for j in range(6):
            for results in candidates:
                u = oracle.certify(x[j], r[j], results[i].u_sequence[:, j])
                if u is not None:
                    out[i, j] = u[0]
                    break
            else:
                uncertified += 1
    return out, uncertified


def _detail_count(detail: str, key: str) -> int:
    return int(detail.split(f"{key}=")[1].split()[0])


def _stats(times_s: np.ndarray) -> tuple[float, float, float]:
    us = times_s * 1e6
    return float(np.median(us)), float(np.percentile(us, 99)), float(us.max())


def main() -> list[Goal]:
    load = os.getloadavg()
    states, loops = benchmark_states()
    print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores)")
    print(f"{len(states)} controller steps from 4 closed loops (sine, six-joint multistep; "
          f"no delay and 100+100 ms), {PASSES} passes, dt = {DT_S * 1e3:g} ms, N = {HORIZON}")
    daqp = Mpc.build(JointModel(), DT_S, horizon=HORIZON, solver="daqp")
    osqp = Mpc.build(JointModel(), DT_S, horizon=HORIZON, solver="osqp")
    t_daqp, c_daqp, r_daqp = time_steps(daqp, states)
    t_osqp, c_osqp, r_osqp = time_steps(osqp, states)
    t_floor = time_floor(daqp, states)
    exact, uncertified = exact_u0(states, [r_daqp, r_osqp])
    ok = ~np.isnan(exact)
    per_pass = len(states)
    err_daqp = float(np.max(np.abs(np.array([s.u0 for s in r_daqp])[ok] - exact[ok])))
    err_osqp = float(np.max(np.abs(np.array([s.u0 for s in r_osqp])[ok] - exact[ok])))

    label_d = "daqp backend"
    print(f"{'wall time':<22}{'median us':>10}{'p99 us':>10}{'max us':>10}")
    for label, t in ((label_d, t_daqp), ("OSQP", t_osqp), ("clipped gain (floor)", t_floor)):
        med, p99, mx = _stats(t)
        print(f"{label:<22}{med:10.1f}{p99:10.1f}{mx:10.1f}")
    print("thread CPU time (what the step costs without other processes):")
    for label, t in ((label_d, c_daqp), ("OSQP", c_osqp)):
        med, p99, mx = _stats(t)
        print(f"{label:<22}{med:10.1f}{p99:10.1f}{mx:10.1f}")
    print(f"|u0 - exact| max: daqp backend {err_daqp:.2e}, OSQP {err_osqp:.2e} "
          f"({ok.sum()} joint-steps certified, {uncertified} not)")
    # Where the time goes: steps by how many joints were constrained, and how many of
    # those the active-set solver handed to DAQP.
    groups: dict[str, list[float]] = {}
    iterations: list[int] = []
    by_daqp = 0
    last = t_daqp[-per_pass:]
    for st, t in zip(r_daqp, last, strict=True):
        if st.detail == "unconstrained optimum":
            key = "no joint constrained"
        elif "daqp=" in st.detail:
            n_daqp = _detail_count(st.detail, "daqp")
            by_daqp += n_daqp
            iterations.append(_detail_count(st.detail, "iterations"))
            key = f"{_detail_count(st.detail, 'joints')} constrained, {n_daqp} by DAQP"
        else:
            key = st.status
        groups.setdefault(key, []).append(t * 1e6)
    print("daqp backend wall time per closed loop (all passes):")
    for label, part in loops.items():
        t = np.concatenate([t_daqp[p * per_pass:(p + 1) * per_pass][part] for p in range(PASSES)])
        med, p99, mx = _stats(t)
        print(f"  {label:<24} median {med:7.1f} us  p99 {p99:7.1f} us  max {mx:7.1f} us")
    print("daqp backend step time by case (last pass):")
    for key in sorted(groups):
        v = groups[key]
        print(f"  {key:<28} {len(v):5d} steps  median {np.median(v):7.1f} us  max {max(v):7.1f} us")
    if iterations:
        it = np.array(iterations)
        print(f"active-set iterations per constrained step (all joints, last pass): median "
              f"{np.median(it):.0f}, p99 {np.percentile(it, 99):.0f}, max {it.max()}; "
              f"joints handed to DAQP: {by_daqp}")
    statuses: dict[str, int] = {}
    for st in r_daqp + r_osqp:
        statuses[st.status] = statuses.get(st.status, 0) + 1
    print(f"statuses (both backends, last pass): {statuses}")

    med_d, p99_d, _ = _stats(t_daqp)
    med_o, p99_o, _ = _stats(t_osqp)
    med_f, _, _ = _stats(t_floor)
    print(f"OSQP / DAQP median: {med_o / med_d:.1f}x; floor {med_f:.1f} us")
    return [
        Goal("mpc_daqp_step_median", med_d, "<=", 30.0, "us"),
        Goal("mpc_daqp_step_p99", p99_d, "<=", 60.0, "us"),
        Goal("mpc_daqp_u0_error", err_daqp, "<=", 1e-6),
        Goal("mpc_osqp_u0_error", err_osqp, "<=", 1e-6),
    ]


if __name__ == "__main__":
    for goal in main():
        print(goal.as_dict())
