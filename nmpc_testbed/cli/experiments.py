"""Commands: sim, report (registered on the app by nmpc_testbed.cli)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from nmpc_testbed.cli.common import print_json

EXPERIMENT_HELP = ("horizon (Fig. 4), multistep (Fig. 5), sine (Fig. 6), delay (Fig. 7), "
                   "split (Fig. 8), loss (Fig. 9), delay-loss (Fig. 10), compensation")


def sim(
    experiment: str = typer.Argument(..., help=f"One of: {EXPERIMENT_HELP}."),
    controller: list[str] = typer.Option(None, "--controller", "-c",
                                         help="mpc or pid (repeat for both; default: the experiment's)."),
    profile: str = typer.Option(None, "--profile", "-p",
                                help="Base profile (file or name in profiles/); the experiment's grid is set on top."),
    horizon: int = typer.Option(None, "--horizon", "-N", help="MPC horizon (default 30)."),
    compensation: str = typer.Option(None, "--compensation",
                                     help="paper, sequence or none (default: paper for MPC, none for PID)."),
    solver: str = typer.Option("daqp", "--solver", help="MPC solver: daqp or osqp."),
    dt_ms: float = typer.Option(50.0, "--dt-ms", help="Controller period and MPC step [ms]."),
    watchdog_ms: float = typer.Option(100.0, "--watchdog-ms", help="Plant watchdog [ms]."),
    seed: int = typer.Option(0, "--seed", help="Seed of the modelled channels."),
    repeats: int = typer.Option(None, "--repeats", help="Seeds per point (default: the experiment's)."),
    duration: float = typer.Option(None, "--duration", help="Seconds of motion (default: the motion's)."),
    out: Path = typer.Option(None, "--out", "-o", help="Output folder (default runs/<experiment>-<time>)."),
    jobs: int = typer.Option(None, "--jobs", "-j", help="Parallel processes (default: CPU count)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> int:
    """Run an experiment in simulation: real controller, nodes and packets; modelled plant and network."""
    from dataclasses import replace

    from nmpc_testbed.experiments import catalog
    from nmpc_testbed.experiments.plots import plot_experiment
    from nmpc_testbed.experiments.runner import run_case_sim
    from nmpc_testbed.experiments.sweep import run_cases, write_summary
    from nmpc_testbed.nodes.settings import LoopSettings
    from nmpc_testbed.profiles import load_profile

    exp = catalog.experiment(experiment)
    base_profile = load_profile(profile) if profile else None
    base = LoopSettings(dt_s=dt_ms / 1e3, state_period_s=dt_ms / 1e3, watchdog_s=watchdog_ms / 1e3,
                        solver=solver)
    if horizon is not None:
        base = replace(base, horizon=horizon)
    cases = catalog.cases(exp, base_profile=base_profile,
                          controllers=tuple(controller) if controller else None, base=base,
                          compensation=compensation, horizon=horizon, seed=seed, repeats=repeats,
                          duration_s=duration)
    out = out or Path("runs") / f"{experiment}-{time.strftime('%Y%m%d-%H%M%S')}"
    single = len(cases) == 1
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task(f"sim {experiment}", total=len(cases))
        if single:
            rows = [run_case_sim(cases[0], out, plot=True)]
            bar.advance(task)
        else:
            rows = run_cases(cases, out, jobs=jobs, progress=lambda _r: bar.advance(task))
    if not single:
        write_summary(out, exp, rows, mode="sim", settings_text=_settings_text(cases))
        figure = plot_experiment(out)
    else:
        figure = out / "response.png"
    if as_json:
        print_json({"out": str(out), "figure": str(figure), "rows": rows})
    else:
        print_rows(rows, exp.metric, title=f"sim {experiment} ({exp.figure})")
        typer.echo(f"run folder{'s' if not single else ''}: {out}\nfigure: {figure}")
    return 0


def _settings_text(cases) -> str:
    s = cases[0].settings
    return f"dt = {s.dt_s * 1e3:g} ms, watchdog {s.watchdog_s * 1e3:g} ms, solver {s.solver}, {cases[0].duration_s:g} s"


def print_rows(rows: list[dict], metric: str, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    if not rows:
        return
    skip = {"case", "seed"}
    keys = [k for k in rows[0] if k not in skip and k not in ("ise_rad2", "rss_rad2", "phase_lag_s",
                                                            "max_overshoot_pct", "stopped_fraction")]
    table = Table(title=title)
    for k in keys:
        table.add_column(k)
    for k, head in (("ise_rad2", "ISE [rad²]"), ("rss_rad2", "RSS [rad²]"),
                    ("phase_lag_s", "lag [ms]"), ("max_overshoot_pct", "overshoot [%]"),
                    ("stopped_fraction", "stopped")):
        table.add_column(head, justify="right", style="bold" if k == metric else None)
    for r in rows:
        lag = r.get("phase_lag_s")
        ov = r.get("max_overshoot_pct")
        table.add_row(*[str(r.get(k)) for k in keys],
                      f"{r['ise_rad2']:.4g}", f"{r['rss_rad2']:.4g}",
                      "" if lag is None else f"{lag * 1e3:.0f}",
                      "" if ov is None else f"{ov:.1f}", f"{r.get('stopped_fraction', 0):.1%}")
    Console().print(table)


def report(
    folders: list[Path] = typer.Argument(..., help="Run folders or experiment folders."),
    as_json: bool = typer.Option(False, "--json", help="Print the table as JSON."),
) -> int:
    """Redraw the plots of run or experiment folders and print their comparison table."""
    import json

    from nmpc_testbed.errors import RunError
    from nmpc_testbed.experiments.plots import plot_experiment, plot_run
    from nmpc_testbed.experiments.runfolder import read_meta

    rows = []
    figures = []
    metric = "rss_rad2"
    for f in folders:
        if (f / "summary.json").exists():
            summary = json.loads((f / "summary.json").read_text())
            rows += summary["rows"]
            metric = summary["experiment"]["metric"]
            figures.append(plot_experiment(f))
        elif (f / "meta.json").exists():
            meta = read_meta(f)
            try:
                m = json.loads((f / "metrics.json").read_text())
            except FileNotFoundError:
                raise RunError(f"{f}: no metrics.json (status {meta.get('status')!r})") from None
            rows.append({"case": meta.get("case"), "run": str(f), "mode": meta.get("mode"),
                         "status": meta.get("status"), **{k: v for k, v in meta.get("labels", {}).items()
                                                         if k != "seed"},
                         "ise_rad2": m["ise_rad2"], "rss_rad2": m["rss_rad2"],
                         "phase_lag_s": m.get("phase_lag_s"),
                         "max_overshoot_pct": max((s["overshoot_pct"] for s in m.get("steps", [])),
                                                  default=None),
                         "stopped_fraction": m.get("stopped_fraction", 0.0)})
            figures.append(plot_run(f))
        else:
            raise RunError(f"{f}: neither a run folder (meta.json) nor an experiment folder (summary.json)")
    if as_json:
        print_json({"rows": rows, "figures": [str(p) for p in figures]})
    else:
        print_rows(rows, metric, title="report")
        for p in figures:
            typer.echo(f"figure: {p}")
    return 0


def register(app: typer.Typer) -> None:
    app.command()(sim)
    app.command()(report)
