"""Run one case into one run folder, and score it: the step shared by sim, sweeps and reports."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from nmpc_testbed.config.profiles import profile_to_table
from nmpc_testbed.experiments.catalog import Case
from nmpc_testbed.experiments.metrics import Metrics, Trace, compute_metrics
from nmpc_testbed.experiments.runfolder import RunFolder
from nmpc_testbed.motion.references import MultiStep, Reference, Sine
from nmpc_testbed.nodes.settings import load_reference


def score(trace: Trace, ref: Reference, extra: dict | None = None) -> Metrics:
    if isinstance(ref, Sine):
        return compute_metrics(trace, ref.moving_joints(), sine_period_s=ref.period_s, extra=extra)
    if isinstance(ref, MultiStep):
        return compute_metrics(trace, ref.moving_joints(), step_times_s=ref.step_times_s(),
                               hold_s=ref.hold_s, extra=extra)
    from nmpc_testbed.motion.registry import moving_joints

    return compute_metrics(trace, moving_joints(ref), extra=extra)


def case_meta(case: Case, mode: str) -> dict[str, Any]:
    return {
        "mode": mode,
        "experiment": case.experiment,
        "case": case.name,
        "labels": case.labels,
        "motion": case.motion,
        "duration_s": case.duration_s,
        "seed": case.seed,
        "settings": case.settings.as_dict(),
        "controller": controller_origin(case.settings.controller),
        "motion_origin": motion_origin(case.motion),
        "profile": {"name": case.profile.name, "source": case.profile.source,
                    "table": profile_to_table(case.profile)},
        **({"tuning": case.tuning} if case.tuning is not None else {}),
    }


def motion_origin(spec: str) -> dict[str, Any]:
    """What the motion spec resolved to: built-in, a CSV file or a plug-in (with sha256)."""
    from nmpc_testbed.motion.registry import origin

    return origin(spec)


def controller_origin(spec: str) -> dict[str, Any]:
    """What the controller spec resolved to: built-in, or the plug-in's file or module
    (with the file's sha256)."""
    from nmpc_testbed.control import registry

    return registry.resolve(spec).origin


def write_fates(folder: RunFolder, fates: dict[str, list]) -> None:
    """Each loop packet's fate the network decided, per direction (``fates_forward.csv``,
    ``fates_backward.csv``: ``network.channel.FATE_COLUMNS``; ``copies`` 0 is a lost
    packet; times in seconds from the run's time zero)."""
    import numpy as np

    from nmpc_testbed.network.channel import FATE_COLUMNS

    for direction, rows in fates.items():
        data = np.array(rows, dtype=float).reshape(-1, len(FATE_COLUMNS))
        folder.write_table(f"fates_{direction}", {c: data[:, i] for i, c in enumerate(FATE_COLUMNS)})


def run_case_sim(case: Case, out: Path | None, *, plot: bool = False,
                 robot_state_age_s: float | None = None, sample_lead_s: float = 0.0,
                 transit_s: tuple[float, float] = (0.0, 0.0)) -> dict[str, Any]:
    """Simulate ``case``; with ``out``, write its run folder. Returns the summary row.
    ``robot_state_age_s``: the sim's model of it (default ``ROBOT_STATE_AGE_S``);
    ``sample_lead_s``, ``transit_s``: the hosts' timing a lab run's twin replays (see
    ``simulate.simulate`` and ``labrun.twin_timing``)."""
    from nmpc_testbed.experiments.simulate import ROBOT_STATE_AGE_S, simulate

    if robot_state_age_s is None:
        robot_state_age_s = ROBOT_STATE_AGE_S

    folder = RunFolder.create(out, case_meta(case, "sim"), overwrite=True) if out else None
    ref = load_reference(case.motion)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        result = simulate(ref, case.profile, case.settings, duration_s=case.duration_s,
                          seed=case.seed, robot_state_age_s=robot_state_age_s,
                          sample_lead_s=sample_lead_s, transit_s=transit_s)
    except BaseException:
        if folder:
            folder.finish("partial", error="interrupted or failed during simulation")
        raise
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    metrics = score(result.trace, ref, extra={"sim_cpu_s": cpu, "sim_wall_s": wall,
                                              "robot_state_age_s": robot_state_age_s,
                                              "sample_lead_s": sample_lead_s,
                                              "transit_s": list(transit_s)})
    scores = {**metrics.as_dict(), "counters": result.counters,
              "controller_status": result.status_counts, "clock": result.clock}
    row = summary_row(case_meta(case, "sim"), scores)
    if result.error:
        row.update(status="partial", error=result.error)
    if folder:
        folder.write_table("trace", result.trace.columns())
        folder.write_table("controller", result.controller_columns)
        write_fates(folder, result.fates)
        folder.write_json("metrics", scores)
        if plot:
            from nmpc_testbed.experiments.plots import plot_run

            plot_run(folder.path)
        if result.error:
            folder.finish("partial", error=result.error)
        else:
            folder.finish("complete")
    return row


def guard_row(guard: dict[str, Any]) -> dict[str, Any]:
    """A plug-in's refused steps for the summary row: ``refused`` (all) and one column
    per reason that happened (``refused_over_budget``...)."""
    counts = guard.get("counts", {})
    out: dict[str, Any] = {"refused": sum(v for k, v in counts.items() if k != "accepted")}
    out.update({f"refused_{k.replace('-', '_')}": v for k, v in counts.items()
                if k != "accepted" and v})
    return out


def rtt_of(clock: dict | None) -> dict[str, Any]:
    """The RTT the controller measured from its packets' stamps (the paper measures the
    traffic scenario's delay as RTT)."""
    rtt = (clock or {}).get("rtt_median_s")
    return {"rtt_median_ms": None if rtt is None else rtt * 1e3}


def headline(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The scores a summary row shows, from a run's metrics (as metrics.json holds them)."""
    return {"ise_rad2": metrics["ise_rad2"], "rss_rad2": metrics["rss_rad2"],
            "phase_lag_s": metrics.get("phase_lag_s"),
            "max_overshoot_pct": max((s["overshoot_pct"] for s in metrics.get("steps", ())),
                                     default=None),
            "u_rms_rad_s2": metrics.get("u_rms_rad_s2"),
            "stopped_fraction": metrics.get("stopped_fraction", 0.0)}


def summary_row(meta: Mapping[str, Any], metrics: Mapping[str, Any]) -> dict[str, Any]:
    """One run's row in a summary table, from what its folder holds (meta.json and
    metrics.json): its case and labels, the headline scores, the RTT the controller
    measured and, for a lab run, its status and the loop's own overhead.

    The runners return it, sweeps and experiments tabulate it, and ``report`` rebuilds
    it from a folder alone.
    """
    row: dict[str, Any] = {"case": meta["case"], **meta.get("labels", {}), **headline(metrics)}
    if "clock" in metrics:  # sim: the simulated controller's own report
        clock = metrics["clock"]
    else:  # lab: the controller node's counters
        clock = (metrics.get("counters") or {}).get("controller", {}).get("clock")
    row.update(rtt_of(clock))
    counters = metrics.get("counters") or {}
    guard = counters.get("controller_guard") or (counters.get("controller") or {}).get("guard")
    if guard:  # a plug-in's refused steps
        row.update(guard_row(guard))
    # Joints off their own optimum (the MPC's recovery plans and fallbacks), all joints.
    fallbacks = counters.get("controller_fallbacks")
    if fallbacks is None:
        fallbacks = (counters.get("controller") or {}).get("controller_fallbacks")
    if fallbacks is not None:
        row["joint_fallbacks"] = sum(fallbacks.values())
    if meta.get("mode") == "lab":
        overhead = metrics.get("extra", {}).get("loop", {}).get("overhead_ms", {})
        row.update(status=meta.get("status"), loop_overhead_median_ms=overhead.get("p50"),
                   loop_overhead_p99_ms=overhead.get("p99"))
        if meta.get("error"):
            row["error"] = meta["error"]
    return row
