"""Run the speed and accuracy benchmarks: ``python -m benchmarks [NAME ...]``.

Each ``benchmarks/bench_NAME.py`` has ``main() -> list[Goal]``; it prints its own
details, and this runner prints one table of every goal with the measured value and
whether it was met. Exit status 1 if any goal was missed (so ``make bench`` says so).
"""

from __future__ import annotations

import importlib
import json
import pkgutil
import sys
import time
from pathlib import Path

from benchmarks.goals import Goal


def _names() -> list[str]:
    here = Path(__file__).parent
    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules([str(here)])
                  if m.name.startswith("bench_"))


def main(argv: list[str]) -> int:
    names = argv or _names()
    unknown = [n for n in names if n not in _names()]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)} (known: {', '.join(_names())})")
        return 2
    goals: list[Goal] = []
    for name in names:
        print(f"\n=== bench_{name}")
        t0 = time.perf_counter()
        mod = importlib.import_module(f"benchmarks.bench_{name}")
        goals.extend(mod.main())
        print(f"(bench_{name}: {time.perf_counter() - t0:.1f} s)")
    print("\n=== goals")
    width = max((len(g.name) for g in goals), default=10)
    for g in goals:
        print(f"{'met ' if g.met else 'MISS'}  {g.name:<{width}}  {g.measured_text:>14}  goal {g.goal_text}")
    out = Path("benchmarks/results.json")
    out.write_text(json.dumps([g.as_dict() for g in goals], indent=2) + "\n")
    print(f"\nwritten: {out}")
    return 0 if all(g.met for g in goals) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
