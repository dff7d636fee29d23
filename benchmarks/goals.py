"""A benchmark goal: a named number, the bound it must meet, and the verdict."""

from __future__ import annotations

import operator
from dataclasses import dataclass

_OPS = {"<=": operator.le, ">=": operator.ge, "<": operator.lt, ">": operator.gt}


@dataclass(frozen=True)
class Goal:
    name: str
    measured: float
    op: str
    bound: float
    unit: str = ""

    @property
    def met(self) -> bool:
        return _OPS[self.op](self.measured, self.bound)

    @property
    def measured_text(self) -> str:
        return f"{self.measured:.4g} {self.unit}".strip()

    @property
    def goal_text(self) -> str:
        return f"{self.op} {self.bound:g} {self.unit}".strip()

    def as_dict(self) -> dict:
        return {"name": self.name, "measured": self.measured, "op": self.op,
                "bound": self.bound, "unit": self.unit, "met": self.met}
