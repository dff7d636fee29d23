"""Commands: nodes and runs (registered on the app by nmpc_testbed.cli)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    pass
