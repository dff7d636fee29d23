"""The controller's general-purpose registers: what RTDE clients and the program share.

Clients write input registers through input recipes; the running program reads them
and answers in output registers, which clients read through output recipes. 48 int and
48 double registers per side (24..47 are the "upper range" ur-rtde uses with
FLAG_UPPER_RANGE_REGISTERS), and bit registers 0..127 (0..63 also as two UINT32 words).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from nmpc_testbed.robot.urmock.variables import N_REGISTERS


def _ints() -> list[int]:
    return [0] * N_REGISTERS


def _doubles() -> list[float]:
    return [0.0] * N_REGISTERS


def _bits() -> list[bool]:
    return [False] * 128


@dataclass(slots=True)
class Registers:
    input_int: list[int] = field(default_factory=_ints)
    input_double: list[float] = field(default_factory=_doubles)
    input_bit: list[bool] = field(default_factory=_bits)
    output_int: list[int] = field(default_factory=_ints)
    output_double: list[float] = field(default_factory=_doubles)
    output_bit: list[bool] = field(default_factory=_bits)
    input_generation: int = 0  # counts client writes: "has anything changed since?"


def bits_word(bits: list[bool], first: int) -> int:
    """Bits ``first..first+31`` as one UINT32 (bit ``first`` is the least significant)."""
    word = 0
    for i in range(32):
        if bits[first + i]:
            word |= 1 << i
    return word


def set_bits_word(bits: list[bool], first: int, word: int) -> None:
    for i in range(32):
        bits[first + i] = bool((word >> i) & 1)
