"""The nodes' logs: one row per event, in memory (sim) or streamed to CSV (lab).

A lab node runs for minutes or hours at 500 Hz, so its log cannot grow in memory:
with a file, rows are written out every ``chunk_rows`` in one ``write`` of whole lines
(a killed node leaves a readable prefix) and memory stays bounded. Without a file the
rows stay in memory and ``columns()`` gives them as arrays (what ``sim`` keeps).

Columns are declared once: a name, and its width (6 for a joint vector, else 1), and
whether it holds integers (nanosecond stamps must not pass through a float).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class Log:
    def __init__(self, columns: list[tuple[str, int, bool]], path: Path | None = None,
                 chunk_rows: int = 500) -> None:
        self.spec = columns
        self.names: list[str] = []
        kinds: list[bool] = []
        for name, width, is_int in columns:
            if width == 1:
                self.names.append(name)
                kinds.append(is_int)
            else:
                self.names += [f"{name}_{j}" for j in range(width)]
                kinds += [is_int] * width
        self._line = ",".join("%d" if k else "%.9g" for k in kinds) + "\n"
        self._ints = kinds
        self.rows: list[tuple] = []
        self.count = 0
        self.chunk_rows = chunk_rows
        self.path = Path(path) if path is not None else None
        self._fd: int | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.write(self._fd, (",".join(self.names) + "\n").encode())

    def append(self, *values) -> None:
        """One row: scalars, and 6-vectors (arrays or sequences) where declared wide."""
        flat: list = []
        for (_, width, _), v in zip(self.spec, values, strict=True):
            if width == 1:
                flat.append(v)
            else:
                flat.extend(v.tolist() if isinstance(v, np.ndarray) else v)
        self.rows.append(tuple(flat))
        self.count += 1
        if self._fd is not None and len(self.rows) >= self.chunk_rows:
            self.flush()

    def flush(self) -> None:
        if self._fd is None or not self.rows:
            return
        data = (self._line * len(self.rows)) % tuple(v for row in self.rows for v in row)
        os.write(self._fd, data.encode())
        self.rows.clear()

    def close(self) -> None:
        if self._fd is None:
            return
        self.flush()
        os.fsync(self._fd)
        os.close(self._fd)
        self._fd = None

    def columns(self) -> dict[str, np.ndarray]:
        """The rows kept in memory, as columns (a log without a file)."""
        if self._fd is not None or self.path is not None:
            raise RuntimeError("this log streams to a file; read the file")
        if not self.rows:
            return {n: np.empty(0, dtype=np.int64 if k else float)
                    for n, k in zip(self.names, self._ints, strict=True)}
        arr = list(zip(*self.rows, strict=True))
        return {n: np.asarray(col, dtype=np.int64 if k else float)
                for n, col, k in zip(self.names, arr, self._ints, strict=True)}

    def __len__(self) -> int:
        return self.count
