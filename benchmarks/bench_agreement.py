"""Sim and lab agree: the same cases in the lab (mock robot, this host's engine) and in
sim, RSS side by side (issue 4: within 15 % for MPC and for PID, under 100/100 ms and under
a 50/250 ms split).

Needs root (the lab part). The lab's engine is whatever ``auto`` picks here (userspace on
this kernel; netem where sch_netem exists). Each lab run is a full ``run_case_lab``: mock
UR through ur-rtde, both nodes in their namespaces, the bridge impaired as the profile says.

What is compared: a lab run's RSS depends on one thing no run controls, the phase of the
mock's and the plant's 500 Hz clocks, which sets how old the robot's state is when the
plant samples it (0-2 ms, fixed for a run); under 50/250 ms the MPC's RSS moves by up to
40 % between phases (sim), more than the tolerance. So each case runs ``LAB_RUNS`` times in
the lab (each a new phase), and the sim side is the mean over the phases (the sim at
state ages spread evenly over one tick). The goal is on the ratio of the two means; each
lab run is printed beside its twin (below).

Loss runs (issue 15, paired randomness): no loss, 5/10/20 % forward, the same backward,
and 100/100 ms + 5 % each way. Each runs ``LAB_RUNS`` times in the lab with seeds 0, 1, 2;
its sim twin has the same seed (so, on the userspace engine, the same loop packets lost:
``nmpc_testbed.network.pairing``) and replays the lab run's own timing
(``labrun.twin_timing``: its robot state age, how long before each mark the plant sampled,
and the hosts' transit each way, as the run measured them). The goal is on the ratio
of the mean lab RSS to the mean of its twins; printed beside each pair: its ratio, and how
many loop packets met the same fate in both (lost or not).

``NMPC_BENCH_AGREEMENT_CASES=delay`` or ``loss``: only those cases (default both).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.goals import Goal
from nmpc_testbed.config.profiles import load_profile
from nmpc_testbed.config.topology import load_topology
from nmpc_testbed.experiments import catalog
from nmpc_testbed.experiments.bed import LabOptions
from nmpc_testbed.experiments.labrun import run_case_lab, twin_timing
from nmpc_testbed.experiments.runner import run_case_sim

CASES = [("paper-100-100", "100/100 ms"), ("split-f050-b250", "50/250 ms")]
LOSS_CASES = [("loss-forward-00", "no loss"), ("loss-forward-05", "5 % forward"),
              ("loss-forward-10", "10 % forward"), ("loss-forward-20", "20 % forward"),
              ("loss-backward-05", "5 % backward"), ("loss-backward-10", "10 % backward"),
              ("loss-backward-20", "20 % backward"),
              ("paper-100-100-loss-05", "100/100 ms + 5 %")]
WHICH = os.environ.get("NMPC_BENCH_AGREEMENT_CASES", "all")
TOLERANCE = 0.15
TESTBED = "nbagr"
LAB_RUNS = 3
# The midpoints of four equal parts of the 2 ms tick: the mean over a uniform phase.
PHASES_S = (0.00025, 0.00075, 0.00125, 0.00175)


def sim_rss(case, state_age_s: float) -> float:
    return run_case_sim(case, None, robot_state_age_s=state_age_s)["rss_rad2"]


def _timing_text(timing: dict) -> str:
    """The twin's replayed timing, in ms."""
    parts = []
    if "robot_state_age_s" in timing:
        parts.append(f"state age {timing['robot_state_age_s'] * 1e3:.2f}")
    if "sample_lead_s" in timing:
        parts.append(f"sample lead {timing['sample_lead_s'] * 1e3:.2f}")
    if "transit_s" in timing:
        f, b = timing["transit_s"]
        parts.append(f"transit {f * 1e3:.2f} fwd / {b * 1e3:.2f} bwd")
    return ", ".join(parts) + " ms" if parts else "nothing measured"


def _same_fates(lab: Path, sim: Path) -> tuple[int, int]:
    """(loop packets both runs offered, of them those with the same fate: lost or not)."""
    from nmpc_testbed.experiments.runfolder import read_csv

    both = same = 0
    for d in ("forward", "backward"):
        try:
            a, b = read_csv(lab / f"fates_{d}.csv"), read_csv(sim / f"fates_{d}.csv")
        except (OSError, ValueError, KeyError):
            continue
        fa = {(int(k), int(i)): c > 0 for k, i, c in zip(a["kind"], a["index"], a["copies"],
                                                          strict=True)}
        fb = {(int(k), int(i)): c > 0 for k, i, c in zip(b["kind"], b["index"], b["copies"],
                                                          strict=True)}
        keys = fa.keys() & fb.keys()
        both += len(keys)
        same += sum(fa[k] == fb[k] for k in keys)
    return both, same


def loss_goals(exp, out: Path) -> list[Goal]:
    """The paired loss cases: 3 seeds each, lab against its sim twin, which replays the
    run's own timing (``labrun.twin_timing``)."""
    goals = []
    for profile_name, label in LOSS_CASES:
        profile = load_profile(profile_name)
        for ctl_case in catalog.cases(exp, base_profile=profile, duration_s=30.0,
                                      controllers=("mpc", "pid")):
            ctl = ctl_case.settings.controller.upper()
            labs, sims = [], []
            for seed in range(LAB_RUNS):
                case = replace(ctl_case, seed=seed, labels={**ctl_case.labels, "seed": seed})
                folder = out / f"lab-{profile_name}-{case.name}-{seed}"
                lab = run_case_lab(case, folder, LabOptions(testbed=TESTBED))
                timing = twin_timing(folder, case)
                twin = out / f"sim-{profile_name}-{case.name}-{seed}"
                sim = run_case_sim(case, twin, **timing)
                labs.append(lab.get("rss_rad2", float("nan")))
                sims.append(sim["rss_rad2"])
                both, same = _same_fates(folder, twin)
                paired = json.loads((folder / "meta.json").read_text()).get("network", {})
                print(f"  {ctl} {label}, seed {seed}: lab RSS {labs[-1]:.4g} (status "
                      f"{lab.get('status')}, stopped {lab.get('stopped_fraction', 0):.1%}), sim "
                      f"twin {sims[-1]:.4g} ({_timing_text(timing)}): lab/sim "
                      f"{labs[-1] / sims[-1]:.3f}; same fate {same}/{both} loop packets"
                      f" (paired: {paired.get('paired')})")
            ratio = float(np.mean(labs) / np.mean(sims))
            print(f"  {ctl} {label}: lab mean {np.mean(labs):.4g}, sim mean {np.mean(sims):.4g}, "
                  f"lab/sim {ratio:.3f}")
            goals.append(Goal(f"agreement (paired): {ctl} {label}, |lab/sim - 1| (means of "
                              f"{LAB_RUNS})", abs(ratio - 1), "<=", TOLERANCE))
    return goals


def main() -> list[Goal]:
    if os.geteuid() != 0:
        print("needs root for the lab runs: skipped")
        return []
    from nmpc_testbed.testbed import facade

    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    exp = catalog.experiment("sine")
    goals: list[Goal] = []
    out = Path(tempfile.mkdtemp(prefix="bench-agreement-"))
    facade.build(load_topology("two-host"), load_profile("none"), TESTBED, "auto")
    try:
        engine = facade.load_state(TESTBED).engine
        print(f"lab engine: {engine}; {LAB_RUNS} lab runs per case; sim over state ages "
              + ", ".join(f"{a * 1e3:g}" for a in PHASES_S) + " ms")
        for profile_name, label in (CASES if WHICH in ("all", "delay") else ()):
            profile = load_profile(profile_name)
            for case in catalog.cases(exp, base_profile=profile, duration_s=30.0,
                                      controllers=("mpc", "pid")):
                ctl = case.settings.controller.upper()
                sims = [sim_rss(case, a) for a in PHASES_S]
                print(f"{ctl} {label}: sim RSS over the phases "
                      + " ".join(f"{r:.4g}" for r in sims) + f", mean {np.mean(sims):.4g}")
                labs = []
                for i in range(LAB_RUNS):
                    folder = out / f"lab-{profile_name}-{case.name}-{i}"
                    lab = run_case_lab(case, folder, LabOptions(testbed=TESTBED))
                    labs.append(lab.get("rss_rad2", float("nan")))
                    timing = twin_timing(folder, case)
                    own = (f"its twin ({_timing_text(timing)}): RSS "
                           f"{run_case_sim(case, None, **timing)['rss_rad2']:.4g}")
                    overhead = lab.get("loop_overhead_median_ms")
                    print(f"  lab run {i + 1}: RSS {labs[-1]:.4g} (status {lab.get('status')}, "
                          f"stopped {lab.get('stopped_fraction', 0):.1%}, loop overhead median "
                          f"{'-' if overhead is None else f'{overhead:.3f}'} ms); {own}")
                ratio = float(np.mean(labs) / np.mean(sims))
                spread = (max(labs) - min(labs)) / np.mean(labs)
                print(f"  lab mean {np.mean(labs):.4g} (runs spread {spread:.0%} of it), "
                      f"lab/sim {ratio:.3f}")
                goals.append(Goal(f"agreement: {ctl} {label}, |lab/sim - 1| (means)",
                                  abs(ratio - 1), "<=", TOLERANCE))
        if WHICH in ("all", "loss"):
            goals += loss_goals(exp, out)
    finally:
        facade.teardown(TESTBED)
        shutil.rmtree(out, ignore_errors=True)
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    return goals
