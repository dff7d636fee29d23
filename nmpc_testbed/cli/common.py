"""What every command module shares: exit codes, JSON output, one-line errors."""

from __future__ import annotations

import json
import sys
from enum import IntEnum
from typing import Any

import typer

from nmpc_testbed.nodes.rehearsal import DEFAULT_LEAD_S

# The nodes' rehearsal (nodes/rehearsal.py), on serve, client and run.
REHEARSE = typer.Option(DEFAULT_LEAD_S * 1e3, "--rehearse-ms", min=0,
                        help="Rehearse the nodes' packet path this long before each packet is "
                        "due, so it runs on warm caches (0 = never).")


class Exit(IntEnum):
    OK = 0
    ERROR = 1
    USAGE = 2
    NEEDS_ROOT = 3
    NO_NETEM = 4
    INTERRUPTED = 130


def print_json(data: Any) -> None:
    """Machine-readable output of a reporting command (``--json``)."""
    sys.stdout.write(json.dumps(data, indent=2, sort_keys=False, default=str) + "\n")


def fail(message: str, code: Exit = Exit.ERROR) -> typer.Exit:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    return typer.Exit(int(code))


