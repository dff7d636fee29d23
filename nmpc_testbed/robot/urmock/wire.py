"""RTDE framing (protocol version 2) and recipes, as the controller side speaks them.

A package is ``>HB`` (uint16 total size including the header, uint8 type) followed by
its payload, big-endian. ``FrameReader`` cuts a byte stream into packages and refuses a
size below the header (the stream cannot be resynchronised after that). Recipes turn
the names a client asks for into one ``struct.Struct`` each, so a data package is one
``pack``/``unpack``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from nmpc_testbed.robot.urmock.variables import STRUCT_CODES, input_type, output_type

HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size
MAX_PACKAGE_SIZE = 0xFFFF
PROTOCOL_VERSION = 2
NOT_FOUND = "NOT_FOUND"


class PackageType(IntEnum):
    REQUEST_PROTOCOL_VERSION = ord("V")
    GET_URCONTROL_VERSION = ord("v")
    TEXT_MESSAGE = ord("M")
    DATA_PACKAGE = ord("U")
    SETUP_OUTPUTS = ord("O")
    SETUP_INPUTS = ord("I")
    START = ord("S")
    PAUSE = ord("P")


class FrameError(ValueError):
    """The byte stream is not RTDE framing (a size smaller than the header)."""


def encode(package_type: int, payload: bytes = b"") -> bytes:
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKAGE_SIZE:
        raise ValueError(f"RTDE package of {size} bytes exceeds {MAX_PACKAGE_SIZE}")
    return HEADER.pack(size, package_type) + payload


class FrameReader:
    """Incremental parser: ``feed`` bytes, then take whole packages with ``next``."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0

    @property
    def buffered(self) -> int:
        return len(self._buf) - self._pos

    def feed(self, data: bytes) -> None:
        if self._pos:
            del self._buf[: self._pos]
            self._pos = 0
        self._buf += data

    def next(self) -> tuple[int, bytes] | None:
        """The next complete package as (type, payload), or None until more bytes come."""
        if len(self._buf) - self._pos < HEADER_SIZE:
            return None
        size, package_type = HEADER.unpack_from(self._buf, self._pos)
        if size < HEADER_SIZE:
            raise FrameError(f"RTDE package size {size} is smaller than its {HEADER_SIZE}-byte header")
        if len(self._buf) - self._pos < size:
            return None
        payload = bytes(self._buf[self._pos + HEADER_SIZE : self._pos + size])
        self._pos += size
        return package_type, payload


def split_names(payload: bytes) -> list[str]:
    """The comma-separated variable names of a setup request (trailing comma allowed)."""
    text = payload.decode("ascii", errors="replace")
    return [name.strip() for name in text.split(",") if name.strip()]


def _struct_for(types: Sequence[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(STRUCT_CODES[t] for t in types))


@dataclass(frozen=True, slots=True)
class Setup:
    """The answer to a setup request: the types (``NOT_FOUND`` where unknown)."""

    names: tuple[str, ...]
    types: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return bool(self.names) and NOT_FOUND not in self.types

    def types_text(self) -> bytes:
        return ",".join(self.types).encode("ascii")


def resolve(names: Sequence[str], lookup: Callable[[str], str | None]) -> Setup:
    return Setup(tuple(names), tuple(lookup(n) or NOT_FOUND for n in names))


def resolve_outputs(names: Sequence[str]) -> Setup:
    return resolve(names, output_type)


def resolve_inputs(names: Sequence[str]) -> Setup:
    return resolve(names, input_type)


@dataclass(frozen=True, slots=True)
class InputRecipe:
    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    layout: struct.Struct

    @classmethod
    def build(cls, recipe_id: int, setup: Setup) -> InputRecipe:
        return cls(recipe_id, setup.names, setup.types, _struct_for(setup.types))

    def decode(self, body: bytes) -> list[tuple[str, Any]]:
        """(name, value) per variable; raises ``struct.error`` on a wrong length."""
        flat = self.layout.unpack(body)
        out: list[tuple[str, Any]] = []
        i = 0
        for name, rtde_type in zip(self.names, self.types, strict=True):
            code = STRUCT_CODES[rtde_type]
            if len(code) > 1:
                n = int(code[:-1])
                out.append((name, flat[i : i + n]))
                i += n
            else:
                out.append((name, flat[i]))
                i += 1
        return out

    def encode(self, values: Sequence[Any]) -> bytes:
        """A client's data package for this recipe (used by tests and tools)."""
        flat: list[Any] = []
        for v in values:
            if isinstance(v, list | tuple):
                flat.extend(v)
            else:
                flat.append(v)
        return encode(PackageType.DATA_PACKAGE, bytes([self.recipe_id]) + self.layout.pack(*flat))


@dataclass(frozen=True, slots=True)
class OutputRecipe:
    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    layout: struct.Struct
    every_n_ticks: int

    @classmethod
    def build(cls, recipe_id: int, setup: Setup, every_n_ticks: int) -> OutputRecipe:
        return cls(recipe_id, setup.names, setup.types, _struct_for(setup.types), every_n_ticks)

    def decode(self, body: bytes) -> dict[str, Any]:
        """name -> value of a data package body (after the recipe id); for clients/tests."""
        flat = self.layout.unpack(body)
        out: dict[str, Any] = {}
        i = 0
        for name, rtde_type in zip(self.names, self.types, strict=True):
            code = STRUCT_CODES[rtde_type]
            n = int(code[:-1]) if len(code) > 1 else 1
            out[name] = flat[i : i + n] if len(code) > 1 else flat[i]
            i += n
        return out
