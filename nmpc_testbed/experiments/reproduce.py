"""Reproduce the paper in one command: every experiment, in three configurations, one report.

``reproduce(mode, out)`` runs the paper's experiments and judges each of its findings
(``experiments.findings``: a 95 % confidence interval, the rule beside the verdict) in
each configuration:

- ``paper, preview``: the paper taken literally, its MPC with the two newest-timestamp
  buffers and nothing else (``buffers``), the reference over the horizon as it will be;
- ``paper, hold``: the same, with the target of the state's time held over the horizon
  (a controller that does not know the motion ahead; the paper does not say which);
- ``ours``: the MPC moves the state forward by its age (``predict``), preview.

Against each, the paper's PID (its role: plain NCS, no compensation) and ``pid-tuned``
(the same law tuned for the run's delays; with ``predict`` in ``ours``). A PID reads the
first row of the reference only, which is the same in both modes: its runs are shared.

``--mode sim``: the full grids (``SIM_PLAN``), seeds where the profile is random.
``--mode lab``: the full sim grid as well, then reduced lab grids (``LAB_PLAN``, the
points the findings need; seeds at the random points only), each lab run also simulated
as its twin (same case and seed, at the run's measured robot state age), so the report
has the sim's verdict, the lab's, and the twins' beside them. A case that two
experiments share (the multi-step at N = 30 and 100/100 ms is the horizon study's too)
runs once; the other experiment's folder links to it.
"""

from __future__ import annotations

import base64
import html
import json
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from nmpc_testbed.config.profiles import draws_randomly
from nmpc_testbed.core.files import atomic_write_json
from nmpc_testbed.experiments import catalog, findings
from nmpc_testbed.experiments.catalog import Case
from nmpc_testbed.experiments.findings import Finding, Judged, LabNoise, Selection
from nmpc_testbed.experiments.plots import plot_experiment
from nmpc_testbed.experiments.sweep import (
    case_id,
    finished_row,
    read_summary,
    run_points,
    write_summary,
)


@dataclass(frozen=True)
class Configuration:
    name: str
    title: str
    mpc_compensation: str
    reference: str
    pid_tuned_compensation: str

    @property
    def selection(self) -> Selection:
        return Selection((self.mpc_compensation, self.reference),
                         (("pid", "none"), ("pid-tuned", self.pid_tuned_compensation)))


CONFIGURATIONS = (
    Configuration("paper, preview", "the paper literally: MPC with the two buffers, the "
                  "reference previewed", "buffers", "preview", "none"),
    Configuration("paper, hold", "the paper literally, the target of the state's time held",
                  "buffers", "hold", "none"),
    Configuration("ours", "MPC with the state moved forward by its age, preview; pid-tuned "
                  "with it too", "predict", "preview", "predict"),
)
BASELINES = (("pid", "the paper's PID"), ("pid-tuned", "a PID tuned for the delays"))
# (controller, compensation, reference) of the baselines every configuration reads.
PIDS = (("pid", "none", "preview"), ("pid-tuned", "none", "preview"),
        ("pid-tuned", "predict", "preview"))


@dataclass(frozen=True)
class Plan:
    """Which runs of an experiment: the points kept of its grid, the PIDs too or not,
    seeds at a point whose profile is random (one at the others), the motion's length."""

    keep: Callable[[dict[str, Any]], bool] | None = None
    pids: bool = False
    seeds: int = 1
    duration_s: float | None = None


SIM_SEEDS = 4
LAB_SEEDS = 3
LAB_SINE_S = 18.0  # three periods: the phase lag is fitted on the last two
# The sim's: the paper's grids, a little thinned where the figure keeps its shape (the
# whole run is to fit in 2 minutes).
SIM_PLAN: dict[str, Plan] = {
    "horizon": Plan(keep=lambda lb: lb["horizon"] in (5, 10, 15, 20, 30, 35, 40, 50)),
    "multistep": Plan(pids=True),
    "sine": Plan(pids=True),
    "delay": Plan(pids=True),
    "split": Plan(),
    "loss": Plan(keep=lambda lb: lb["loss_pct"] in (0, 5, 10, 20), seeds=SIM_SEEDS),
    "delay-loss": Plan(seeds=SIM_SEEDS),
    "compensation": Plan(keep=lambda lb: lb["forward_delay_ms"] in (0, 100, 200, 300)),
    "traffic": Plan(pids=True),
    # Beyond the paper: its MPC and PID over the shipped measured links (sim only).
    "5g": Plan(seeds=SIM_SEEDS),
}
# The lab's: what each finding needs, and no more (a lab run costs ~24 s of the budget).
LAB_PLAN: dict[str, Plan] = {
    "horizon": Plan(keep=lambda lb: lb["horizon"] in (5, 30, 50)),
    "multistep": Plan(),  # the horizon study's N = 30 runs
    "sine": Plan(pids=True, duration_s=LAB_SINE_S),
    "delay": Plan(keep=lambda lb: lb["delay_ms"] in (100, 300), pids=True, duration_s=LAB_SINE_S),
    "split": Plan(keep=lambda lb: lb["forward_delay_ms"] in (0, 150, 300), duration_s=LAB_SINE_S),
    "loss": Plan(keep=lambda lb: lb["loss_pct"] in (0, 20), seeds=LAB_SEEDS, duration_s=LAB_SINE_S),
    "delay-loss": Plan(seeds=LAB_SEEDS, duration_s=LAB_SINE_S),
    "traffic": Plan(pids=True, duration_s=LAB_SINE_S),
}
PLANS = {"sim": SIM_PLAN, "lab": LAB_PLAN}


def plan_cases(name: str, mode: str, *, seed: int = 0, tune: bool = True) -> list[Case]:
    """The cases of one experiment in one mode (``tune=False``: a pid-tuned's gains are
    left to the caller, who tunes every experiment's at once)."""
    exp = catalog.experiment(name)
    plan = PLANS[mode][name]
    if name == "compensation":  # its grid is the compensations (MPC, preview)
        variants = [("mpc", None, "preview")]
    elif name == "5g":  # the paper's MPC and PID as the catalog has them, nothing tuned
        variants = [("mpc", None, "preview"), ("pid", "none", "preview")]
    else:
        variants = [("mpc", c.mpc_compensation, c.reference) for c in CONFIGURATIONS]
        if plan.pids:
            variants += list(PIDS)
    out: list[Case] = []
    for controller, compensation, reference in variants:
        for c in catalog.cases(exp, controllers=(controller,), compensation=compensation,
                               reference=reference, seed=seed, repeats=plan.seeds, tune=False):
            if plan.keep is not None and not plan.keep(c.labels):
                continue
            if c.seed != seed and not draws_randomly(c.profile):
                continue  # seeds would all give the same run
            if plan.seeds == 1 or not draws_randomly(c.profile):
                c = replace(c, name=c.name.removesuffix(f"-seed={c.seed}"))
            if plan.duration_s is not None and exp.motion == "sine":
                c = replace(c, duration_s=plan.duration_s)
            out.append(c)
    return catalog.with_tuned_gains(out) if tune else out


@dataclass
class Section:
    experiment: catalog.Experiment
    mode: str  # "sim", "lab" or "twins"
    folder: Path
    cases: list[Case]
    rows: list[dict[str, Any]]
    seconds: float = 0.0


def _relabel(row: dict[str, Any], case: Case, home: Case) -> dict[str, Any]:
    """The row of ``home``'s run as ``case`` names it (a shared run)."""
    out: dict[str, Any] = {"case": case.name, **case.labels}
    out.update({k: v for k, v in row.items() if k != "case" and k not in home.labels})
    return out


class Runs:
    """Every case of a reproduction run once: a case two experiments share runs in the
    first one's folder, and the other's folder links to it."""

    def __init__(self) -> None:
        self.home: dict[str, tuple[Case, Path]] = {}

    def place(self, case: Case, folder: Path) -> Path:
        """Where ``case`` runs; a link at ``folder`` if it already has a home."""
        key = case_id(case)
        if key not in self.home:
            self.home[key] = (case, folder)
            return folder
        target = self.home[key][1]
        folder.parent.mkdir(parents=True, exist_ok=True)
        if folder.is_symlink() or not folder.exists():
            if folder.is_symlink():
                folder.unlink()
            folder.symlink_to(os.path.relpath(target, folder.parent), target_is_directory=True)
        return target


def _plan_all(names: list[str], mode: str, seed: int) -> dict[str, list[Case]]:
    """Every experiment's cases, a pid-tuned's gains tuned for all of them at once."""
    cases = {n: plan_cases(n, mode, seed=seed, tune=False) for n in names}
    flat = [c for n in names for c in cases[n]]
    tuned = iter(catalog.with_tuned_gains(flat))
    return {n: [next(tuned) for _ in cases[n]] for n in names}


def _run_mode(mode: str, names: list[str], out: Path, *, jobs: int | None, lab: dict[str, Any] | None,
              seed: int, tell: Callable[[str], None]) -> list[Section]:
    """Run one mode's plan into ``out/<mode>/<experiment>/``; its sections (and, for the
    lab, the twins' sections)."""
    planned = _plan_all(names, mode, seed)
    runs = Runs()
    items: list[tuple[Case, Path, str]] = []  # (case, where it runs, its experiment)
    homes: dict[str, list[tuple[Case, Path]]] = {}
    for name in names:
        for c in planned[name]:
            folder = out / mode / name / c.name
            target = runs.place(c, folder)
            homes.setdefault(name, []).append((c, target))
            if target == folder:
                items.append((c, folder, name))
    total = len(items)
    done = [0]

    def step(row: dict[str, Any]) -> None:
        done[0] += 1
        tell(f"{mode} {done[0]}/{total}: {row.get('case', '')}")

    t0 = time.monotonic()
    rows = run_points([(c, f) for c, f, _ in items], mode=mode,
                      jobs=jobs if mode == "sim" else 1, lab=lab, progress=step)
    seconds = time.monotonic() - t0
    by_id = {case_id(c): (c, r) for (c, _, _), r in zip(items, rows, strict=True)}
    sections = []
    for name in names:
        exp = catalog.experiment(name)
        folder = out / mode / name
        section_rows = []
        for c, _ in homes.get(name, []):
            home, row = by_id[case_id(c)]
            section_rows.append(_relabel(row, c, home))
        cs = [c for c, _ in homes.get(name, [])]
        n_own = sum(1 for _, _, e in items if e == name)
        sections.append(Section(exp, mode, folder, cs, section_rows,
                                seconds * n_own / max(total, 1)))
        _summarise(sections[-1])
    if mode == "lab":
        sections += _twins(sections, out, jobs, tell)
    return sections


def _summarise(sec: Section) -> None:
    if not sec.cases:
        return
    c = sec.cases[0]
    s = c.settings
    text = (f"{sec.mode}, {len(sec.rows)} runs; dt = {s.dt_s * 1e3:g} ms, watchdog "
            f"{s.watchdog_s * 1e3:g} ms, solver {s.solver}, {c.duration_s:g} s of motion each")
    write_summary(sec.folder, sec.experiment, sec.rows, mode=sec.mode, settings_text=text)
    plot_experiment(sec.folder)


def _twin(case: Case, folder: str, timing: dict[str, Any]) -> dict[str, Any]:
    from nmpc_testbed.experiments.runner import run_case_sim

    row = run_case_sim(case, Path(folder), **timing)
    atomic_write_json(Path(folder) / "row.json", {"case_id": case_id(case), "row": row})
    return row


def _twins(lab: list[Section], out: Path, jobs: int | None, tell: Callable[[str], None]) -> list[Section]:
    """Each lab run's sim twin, replaying the run's own timing (``labrun.twin_timing``),
    into ``<experiment>/sim-twin``."""
    from nmpc_testbed.experiments.labrun import twin_timing

    sections = []
    with ProcessPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:
        futures = []
        for sec in lab:
            for c in sec.cases:
                folder = sec.folder / "sim-twin" / c.name
                timing = twin_timing(sec.folder / c.name, c)
                done = finished_row(folder, c)
                futures.append(done if done is not None
                               else pool.submit(_twin, c, str(folder), timing))
        rows = iter([f if isinstance(f, dict) else f.result() for f in futures])
        tell("sim twins done")
        for sec in lab:
            twin = Section(sec.experiment, "twins", sec.folder / "sim-twin", sec.cases,
                           [next(rows) for _ in sec.cases])
            _summarise(twin)
            sections.append(twin)
    return sections


# --------------------------------------------------------------------------- findings


def _rows_for_findings(sec: Section) -> list[dict[str, Any]]:
    """The rows with what judging needs beside them: whether the point is random, and a
    multi-step run's steps (from its metrics)."""
    out = []
    for c, r in zip(sec.cases, sec.rows, strict=True):
        row = {**r, "random": draws_randomly(c.profile)}
        if sec.experiment.motion == "multistep":
            try:
                row["steps"] = json.loads((sec.folder / r["case"] / "metrics.json").read_text())["steps"]
            except (OSError, ValueError, KeyError):
                row["steps"] = []
        out.append(row)
    return out


def lab_noise(sections: list[Section]) -> LabNoise | None:
    """The lab's own noise, from each lab run of a point without seeds and its twin."""
    lab = {s.experiment.name: s for s in sections if s.mode == "lab"}
    twins = {s.experiment.name: s for s in sections if s.mode == "twins"}
    pairs = []
    for name, sec in lab.items():
        tw = twins.get(name)
        if tw is None:
            continue
        for c, r, t in zip(sec.cases, sec.rows, tw.rows, strict=True):
            if not draws_randomly(c.profile) and r.get("status", "complete") == "complete":
                pairs.append(({**r, "_metric": sec.experiment.metric}, t))
    if not pairs:
        return None
    return LabNoise.of(pairs, metric_of=lambda r: r["_metric"])


def evaluate(sections: list[Section]) -> list[Finding]:
    """Every finding of the paper in every configuration, judged in each mode run."""
    by_mode: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for s in sections:
        by_mode.setdefault(s.mode, {})[s.experiment.name] = _rows_for_findings(s)
    noise = lab_noise(sections)
    out = []
    for claim in findings.claims(BASELINES):
        for conf in CONFIGURATIONS:
            f = Finding(claim.claim, claim.figure, conf.name, claim.rule)
            for mode, rows in by_mode.items():
                if claim.experiment in rows:
                    f.judged[mode] = claim.judge(rows[claim.experiment], conf.selection,
                                                 noise if mode == "lab" else None)
            out.append(f)
    out += _beyond(by_mode, sections, noise)
    return out


def _beyond(by_mode, sections: list[Section], noise: LabNoise | None) -> list[Finding]:
    """What is reported, not judged: compensation modes (sim) and how lab and sim agree."""
    out = []
    rows = by_mode.get("sim", {}).get("compensation")
    if rows:
        fs = sorted({r["forward_delay_ms"] for r in rows})
        modes = [m for m in ("none", "buffers", "predict", "sequence")
                 if any(r["compensation"] == m for r in rows)]
        parts = []
        for f in fs:
            vals = {m: next((r["rss_rad2"] for r in rows if r["compensation"] == m
                             and r["forward_delay_ms"] == f), None) for m in modes}
            parts.append(f"{f} ms: " + ", ".join(f"{m} {v:.3g}" for m, v in vals.items() if v is not None))
        f = Finding("(beyond the paper) MPC RSS by compensation mode, forward delay "
                    "swept at 100 ms backward", "-", "-", "reported, not judged")
        f.judged["sim"] = Judged(findings.REPORTED, "; ".join(parts))
        out.append(f)
    rows = by_mode.get("sim", {}).get("5g")
    if rows:
        out.append(_measured_links(rows))
    lab = [s for s in sections if s.mode == "lab"]
    twins = {s.experiment.name: s for s in sections if s.mode == "twins"}
    if lab:
        ratios = []
        for sec in lab:
            tw = twins.get(sec.experiment.name)
            for c, r, t in zip(sec.cases, sec.rows, tw.rows if tw else [], strict=False):
                m = sec.experiment.metric
                if r.get(m) and t.get(m):
                    ratios.append((sec.experiment.name, draws_randomly(c.profile), r[m] / t[m]))
        parts = []
        for random in (False, True):
            rs = sorted(x for _, rnd, x in ratios if rnd == random)
            if rs:
                within = sum(1 for x in rs if 0.85 <= x <= 1.15)
                parts.append(f"{'random points (loss)' if random else 'delays only'}: {within} "
                             f"of {len(rs)} within 15 %, median {rs[len(rs) // 2]:.3g}, "
                             f"range {rs[0]:.3g}-{rs[-1]:.3g}")
        if noise is not None:
            parts.append(f"lab noise (sd of log(lab/twin), delays only): {noise.log_sd:.3g} "
                         f"({noise.n} runs); of the lag {noise.lag_sd * 1e3:.3g} ms")
        f = Finding("(this tool) A lab run and its sim twin agree", "-", "-",
                    "the experiment's metric, lab over twin (reported, not judged)")
        f.judged["lab"] = Judged(findings.REPORTED, "; ".join(parts))
        out.append(f)
    return out


def _measured_links(rows: list[dict[str, Any]]) -> Finding:
    """MPC against PID over each shipped measured link: the RSS (mean over the seeds,
    their range), the MPC's over the PID's, and what the loop met (its RTT)."""
    parts = []
    for network in catalog.MEASURED_5G:
        def of(ctl: str, net: str = network) -> list[dict[str, Any]]:
            return [r for r in rows if r.get("network") == net and r.get("controller") == ctl
                    and r.get("rss_rad2") is not None]

        mpc, pid = of("mpc"), of("pid")
        if not mpc or not pid:
            continue
        m = [r["rss_rad2"] for r in mpc]
        p = [r["rss_rad2"] for r in pid]
        rtt = [r["rtt_median_ms"] for r in mpc if r.get("rtt_median_ms") is not None]
        mean_m, mean_p = sum(m) / len(m), sum(p) / len(p)
        parts.append(f"{network}: MPC {mean_m:.3g} ({min(m):.3g}-{max(m):.3g}, {len(m)} "
                     f"run{'s' if len(m) > 1 else ''}), PID {mean_p:.3g} ({min(p):.3g}-{max(p):.3g}), MPC/PID "
                     f"{mean_m / mean_p:.3g}"
                     + (f", loop RTT median {sorted(rtt)[len(rtt) // 2]:.3g} ms" if rtt else ""))
    f = Finding("(beyond the paper) MPC vs PID over measured 5G links (sine RSS)", "-", "-",
                "reported, not judged: no finding of the paper to judge")
    f.judged["sim"] = Judged(findings.REPORTED, "; ".join(parts) or "no complete runs")
    return f


# --------------------------------------------------------------------------- the run


def reproduce(mode: str, out: Path, *, jobs: int | None = None, lab: dict[str, Any] | None = None,
              only: tuple[str, ...] | None = None, seed: int = 0,
              progress: Callable[[str], None] | None = None) -> Path:
    """Run the reproduction (sim: the sim plan; lab: the sim plan, then the lab plan and
    its twins) into ``out``; returns ``out/report.md``."""
    if mode not in PLANS:
        raise ValueError(f"mode: sim or lab, not {mode!r}")
    tell = progress or (lambda _what: None)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    sections: list[Section] = []
    timings: dict[str, float] = {}
    for m in (["sim", "lab"] if mode == "lab" else ["sim"]):
        names = [n for n in PLANS[m] if not only or n in only]
        t = time.monotonic()
        sections += _run_mode(m, names, out, jobs=jobs, lab=lab, seed=seed, tell=tell)
        timings[m] = time.monotonic() - t
    found = evaluate(sections)
    timings["total"] = time.monotonic() - t0
    return write_report(out, mode, sections, found, timings)


# --------------------------------------------------------------------------- the report


def _verdict_md(j: Judged | None) -> str:
    if j is None:
        return "not run"
    return j.verdict if j.verdict == findings.REPORTED else f"**{j.verdict}**"


def _table_md(rows: list[dict[str, Any]]) -> list[str]:
    if not rows:
        return []
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys and k != "resumed"]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r.get(k)) for k in keys) + " |")
    return lines


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


MODES_SHOWN = (("sim", "sim"), ("lab", "lab"), ("twins", "sim twins of the lab runs"))


def findings_table_md(found: list[Finding], mode: str) -> list[str]:
    modes = [(m, t) for m, t in MODES_SHOWN if mode == "lab" or m == "sim"]
    head = ["finding", "configuration", "rule"] + [f"{t}: verdict" for _, t in modes] + [
        f"{t}: numbers" for m, t in modes if m != "twins"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for f in found:
        cells = [f"{f.claim} ({f.figure})" if f.figure != "-" else f.claim, f.configuration, f.rule]
        cells += [_verdict_md(f.judged.get(m)) for m, _ in modes]
        cells += [(f.judged[m].numbers if m in f.judged else "") for m, _ in modes if m != "twins"]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return lines


def write_report(out: Path, mode: str, sections: list[Section], found: list[Finding],
                 timings: dict[str, float]) -> Path:
    md: list[str] = [f"# Reproducing the paper ({mode})", "",
                     "Noroozi and Wang, *Implementation and Evaluation of Networked Model Predictive "
                     "Control System on Universal Robot*: every figure of Sec. III, regenerated by "
                     f"`nmpc-testbed reproduce --mode {mode}` in {timings['total'] / 60:.1f} min "
                     f"({', '.join(f'{k} {v / 60:.1f} min' for k, v in timings.items() if k != 'total')}).",
                     "", "Configurations:", ""]
    md += [f"- **{c.name}**: {c.title} (MPC `{c.mpc_compensation}`, reference `{c.reference}`; "
           f"baselines `pid` with `none`, `pid-tuned` with `{c.pid_tuned_compensation}`)"
           for c in CONFIGURATIONS]
    md += ["", "A verdict is judged on a 95 % confidence interval (docs/fidelity.md): "
           "*reproduced* when every comparison the rule needs lies on the claimed side, "
           "*not reproduced* when one lies wholly on the other, *inconclusive* otherwise. "
           "Ratios are shown with their interval in brackets.", "",
           "## Findings", ""] + findings_table_md(found, mode) + [""]
    for s in sections:
        e = s.experiment
        if not s.rows:
            continue
        rel = s.folder.relative_to(out)
        md += [f"## {e.figure}: {e.title} ({s.mode})", "",
               f"Settings: {read_summary(s.folder).get('settings_text', '')}.", "",
               f"![{e.figure} {s.mode}]({rel}/{e.name}.png)", ""]
        md += _table_md(s.rows) + [""]
    (out / "report.md").write_text("\n".join(md))
    (out / "report.html").write_text(_html(out, mode, sections, found))
    atomic_write_json(out / "findings.json", {
        "mode": mode, "timings_s": timings,
        "configurations": [asdict(c) for c in CONFIGURATIONS],
        "findings": [asdict(f) for f in found],
        "experiments": {f"{s.mode}/{s.experiment.name}": {"runs": len(s.rows)} for s in sections}})
    return out / "report.md"


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img src="data:image/png;base64,{data}" style="max-width:100%">'


def _html(out: Path, mode: str, sections: list[Section], found: list[Finding]) -> str:
    esc = html.escape
    parts = [f"<!doctype html><meta charset='utf-8'><title>Reproducing the paper ({mode})</title>",
             "<style>body{font:14px sans-serif;max-width:1300px;margin:auto}table{border-collapse:"
             "collapse;font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px;vertical-align:top}"
             ".no{color:#b00;font-weight:bold}.yes{color:#070;font-weight:bold}"
             ".maybe{color:#a60;font-weight:bold}</style>",
             f"<h1>Reproducing the paper ({esc(mode)})</h1><ul>"]
    parts += [f"<li><b>{esc(c.name)}</b>: {esc(c.title)}</li>" for c in CONFIGURATIONS]
    parts.append("</ul><h2>Findings</h2><table>")
    modes = [(m, t) for m, t in MODES_SHOWN if mode == "lab" or m == "sim"]
    parts.append("<tr><th>finding</th><th>configuration</th><th>rule</th>"
                 + "".join(f"<th>{esc(t)}</th>" for _, t in modes) + "</tr>")
    cls = {findings.REPRODUCED: "yes", findings.NOT_REPRODUCED: "no", findings.INCONCLUSIVE: "maybe"}
    for f in found:
        cells = []
        for m, _ in modes:
            j = f.judged.get(m)
            if j is None:
                cells.append("<td>not run</td>")
            else:
                cells.append(f"<td><span class='{cls.get(j.verdict, '')}'>{esc(j.verdict)}</span>"
                             f"<br>{esc(j.numbers)}</td>")
        parts.append(f"<tr><td>{esc(f.claim)} ({esc(f.figure)})</td><td>{esc(f.configuration)}</td>"
                     f"<td>{esc(f.rule)}</td>{''.join(cells)}</tr>")
    parts.append("</table>")
    for s in sections:
        e = s.experiment
        if not s.rows:
            continue
        parts.append(f"<h2>{esc(e.figure)}: {esc(e.title)} ({esc(s.mode)})</h2>"
                     f"<p>{esc(read_summary(s.folder).get('settings_text', ''))}</p>")
        parts.append(_img(s.folder / f"{e.name}.png"))
        keys: list[str] = []
        for r in s.rows:
            keys += [k for k in r if k not in keys and k != "resumed"]
        parts.append("<table><tr>" + "".join(f"<th>{esc(k)}</th>" for k in keys) + "</tr>"
                     + "".join("<tr>" + "".join(f"<td>{esc(_cell(r.get(k)))}</td>" for k in keys)
                               + "</tr>" for r in s.rows) + "</table>")
    return "\n".join(parts)

