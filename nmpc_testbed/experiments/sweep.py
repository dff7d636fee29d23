"""Run many cases: in parallel local processes, one run folder each, one summary."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

from nmpc_testbed.experiments.catalog import Case, Experiment
from nmpc_testbed.experiments.runfolder import atomic_write_bytes, atomic_write_json, columns_to_csv
from nmpc_testbed.experiments.runner import run_case_sim


def _run_one(args: tuple[Case, str | None, bool]) -> dict[str, Any]:
    case, out, plot = args
    return run_case_sim(case, Path(out) if out else None, plot=plot)


def run_cases(cases: list[Case], out_dir: Path | None, *, jobs: int | None = None,
              plot_runs: bool = False,
              progress: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Simulate every case (each into ``out_dir/<case.name>``), in order of ``cases``."""
    jobs = jobs or os.cpu_count() or 1
    work = [(c, str(out_dir / c.name) if out_dir else None, plot_runs) for c in cases]
    if jobs == 1 or len(work) == 1:
        rows = []
        for w in work:
            rows.append(_run_one(w))
            if progress:
                progress(rows[-1])
        return rows
    with ProcessPoolExecutor(max_workers=min(jobs, len(work))) as pool:
        rows = []
        for row in pool.map(_run_one, work):
            rows.append(row)
            if progress:
                progress(row)
        return rows


def experiment_info(exp: Experiment) -> dict[str, Any]:
    d = asdict(exp)
    d.pop("grid")
    return d


def write_summary(out_dir: Path, exp: Experiment, rows: Iterable[dict[str, Any]], *,
                  mode: str, settings_text: str = "") -> Path:
    rows = list(rows)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {"experiment": experiment_info(exp), "mode": mode, "settings_text": settings_text,
               "rows": rows}
    atomic_write_json(out_dir / "summary.json", summary)
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    cols = {k: _column([r.get(k) for r in rows]) for k in keys}
    atomic_write_bytes(out_dir / "summary.csv", _summary_csv(keys, cols))
    return out_dir / "summary.json"


def _column(values: list[Any]) -> list[str]:
    return ["" if v is None else (f"{v:.9g}" if isinstance(v, float) else str(v)) for v in values]


def _summary_csv(keys: list[str], cols: dict[str, list[str]]) -> bytes:
    n = len(next(iter(cols.values()))) if cols else 0
    lines = [",".join(keys)] + [",".join(cols[k][i] for k in keys) for i in range(n)]
    return ("\n".join(lines) + "\n").encode()


def read_summary(exp_dir: Path) -> dict[str, Any]:
    return json.loads((Path(exp_dir) / "summary.json").read_text())


__all__ = ["run_cases", "write_summary", "read_summary", "columns_to_csv"]
