"""Sim and lab agree: the same cases in the lab (mock robot, this host's engine) and in
sim, RSS side by side (issue 4: within 15 % for MPC and for PID, under 100/100 ms and under
a 50/250 ms split).

Needs root (the lab part). The lab's engine is whatever ``auto`` picks here (userspace on
this kernel; netem where sch_netem exists). Each lab run is a full ``run_case_lab``: mock
UR through ur-rtde, both nodes in their namespaces, the bridge impaired as the profile says.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

from benchmarks.goals import Goal
from nmpc_testbed.experiments import catalog
from nmpc_testbed.experiments.lab import LabOptions, run_case_lab
from nmpc_testbed.experiments.runner import run_case_sim
from nmpc_testbed.profiles import apply_overrides, load_profile, load_topology

CASES = [("paper-100-100", "100/100 ms"), ("split-f050-b250", "50/250 ms")]
TOLERANCE = 0.15
TESTBED = "nbagr"


def _with_measured_delays(case, folder: Path, lab: dict) -> None:
    """Not a goal, a diagnosis: the sim again with the delays the lab run measured (its
    medians: state age at the controller; state -> control applied minus that), then
    also with the robot state's age at the plant's sample (the phase of the mock's and
    the plant's 500 Hz ticks, fixed for a run) on the forward side, where, as there, no
    compensation sees it. Shows how much of the gap the lab's own timing explains."""
    loop = json.loads((folder / "metrics.json").read_text()).get("extra", {}).get("loop", {})
    try:
        backward = loop["backward_delay_ms"]["p50"]
        forward = loop["state_to_applied_ms"]["p50"] - backward
    except (KeyError, TypeError):
        return
    age = (loop.get("robot_state_age_ms") or {}).get("p50")
    tries = [(0.0, "")] + ([(age, f" + robot state age {age:.2f}")] if age else [])
    for extra, what in tries:
        measured = apply_overrides(case.profile, {"forward.delay_ms": round(forward + extra, 3),
                                                  "backward.delay_ms": round(backward, 3)})
        sim = run_case_sim(replace(case, profile=measured), None)
        print(f"    sim at the lab's measured medians (forward {forward:.2f}{what}, backward "
              f"{backward:.2f} ms): RSS {sim['rss_rad2']:.4g}, "
              f"lab/sim {lab['rss_rad2'] / sim['rss_rad2']:.3f}")


def main() -> list[Goal]:
    if os.geteuid() != 0:
        print("needs root for the lab runs: skipped")
        return []
    from nmpc_testbed.lab import topology

    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    exp = catalog.experiment("sine")
    goals: list[Goal] = []
    out = Path(tempfile.mkdtemp(prefix="bench-agreement-"))
    topology.build(load_topology("two-host"), load_profile("none"), TESTBED, "auto")
    try:
        engine = topology.load_state(TESTBED).engine
        print(f"lab engine: {engine}")
        for profile_name, label in CASES:
            profile = load_profile(profile_name)
            for case in catalog.cases(exp, base_profile=profile, duration_s=30.0,
                                      controllers=("mpc", "pid")):
                lab = run_case_lab(case, out / f"lab-{profile_name}-{case.name}",
                                   LabOptions(testbed=TESTBED))
                sim = run_case_sim(case, None)
                ratio = lab["rss_rad2"] / sim["rss_rad2"] if lab.get("rss_rad2") else float("nan")
                ctl = case.settings.controller.upper()
                print(f"{ctl} {label}: lab RSS {lab.get('rss_rad2', float('nan')):.4g} "
                      f"(status {lab.get('status')}, stopped {lab.get('stopped_fraction', 0):.1%}, "
                      f"loop overhead median {lab.get('loop_overhead_median_ms')} ms), "
                      f"sim RSS {sim['rss_rad2']:.4g}, lab/sim {ratio:.3f}")
                goals.append(Goal(f"agreement: {ctl} {label}, |lab/sim - 1|", abs(ratio - 1), "<=",
                                  TOLERANCE))
                _with_measured_delays(case, out / f"lab-{profile_name}-{case.name}", lab)
    finally:
        topology.teardown(TESTBED)
        shutil.rmtree(out, ignore_errors=True)
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    return goals
