"""argparse value types shared by every command: bounded numbers, ports and non-empty comma lists.

A bad value is refused while the command line is parsed, before anything is loaded or written, with argparse's
one-line `aonet CMD: error: argument --OPTION: ...` and exit code 2 (`aonet.errors.EXIT_USAGE`).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _bounds(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return "a number"


def int_range(lo: int | None = None, hi: int | None = None, why: str = "") -> Callable[[str], int]:
    """An argparse type: an integer in [lo, hi] (either bound may be None). `why` explains a bound in the error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be an integer {_bounds(lo, hi, False, False)}, got {value}"
                                             + (f" ({why})" if why else ""))
        return value

    parse.__name__ = "integer"
    return parse


def float_range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False,
                why: str = "") -> Callable[[str], float]:
    """An argparse type: a finite float in the interval from lo to hi (open ends where lo_open / hi_open)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        bad = not math.isfinite(value)
        bad |= lo is not None and (value <= lo if lo_open else value < lo)
        bad |= hi is not None and (value >= hi if hi_open else value > hi)
        if bad:
            raise argparse.ArgumentTypeError(f"must be a number {_bounds(lo, hi, lo_open, hi_open)}, got {text}"
                                             + (f" ({why})" if why else ""))
        return value

    parse.__name__ = "number"
    return parse


positive_int = int_range(1)
"""An integer >= 1 (counts, sizes, steps)."""
non_negative_int = int_range(0)
"""An integer >= 0 (seeds, optional counts where 0 means none)."""
positive_float = float_range(0.0, lo_open=True)
"""A finite number > 0 (learning rates, seconds, megabytes)."""
probability = float_range(0.0, 1.0, lo_open=True, hi_open=True)
"""A number in (0, 1) (occupancy thresholds)."""
port = int_range(1, 65535, why="a TCP port")
"""A TCP port, 1..65535 (0 would let the system pick one the user cannot know in advance)."""


def comma_list(text: str) -> str:
    """An argparse type: a comma-separated list with at least one non-empty item (returned as given, stripped of
    empty items: "chair,,lamp" -> "chair,lamp"). An empty list (",", "") is an error, not "all"."""
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of names, got {text!r} (leave the option "
                                         "out for the default)")
    return ",".join(items)


comma_list.__name__ = "list"


MAX_CELLS = 1024
"""Most lattice cells per axis a mesh extraction may use (resolution0 * 2**upsampling_steps, or --dense): MISE
keeps a float32 value, an "evaluated" flag and a side flag for each of the (R+1)^3 lattice points, ~6.5 GB at
R = 1024; every further upsampling step multiplies that by 8 (9 steps from 32 would be 16385^3, ~26 TB)."""

upsampling_steps = int_range(0, 5, why=f"resolution0 * 2**steps cells per axis, at most {MAX_CELLS}: 32 * 2**5 = "
                                       "1024 already needs a 1025^3 lattice of ~6.5 GB, and each step is 8x that")
"""MISE subdivision levels, 0..5."""
resolution0 = int_range(1, MAX_CELLS, why=f"coarse MISE cells per axis; resolution0 * 2**steps <= {MAX_CELLS}")
dense_cells = int_range(1, MAX_CELLS, why=f"a (N+1)^3 float32 grid: {MAX_CELLS} is ~4.3 GB")


def check_lattice(resolution0: int, upsampling_steps: int) -> None:
    """Refuse a MISE lattice finer than MAX_CELLS per axis (see there), naming both options.

    Raises:
        AonetError: resolution0 * 2**upsampling_steps > MAX_CELLS.
    """
    from aonet.errors import AonetError

    cells = resolution0 << upsampling_steps
    if cells > MAX_CELLS:
        raise AonetError(f"--resolution0 {resolution0} with --upsampling-steps {upsampling_steps} gives {cells} cells "
                         f"per axis, more than {MAX_CELLS} (a {cells + 1}^3 lattice of "
                         f"~{6 * (cells + 1) ** 3 / 1e9:.0f} GB); lower one of them")


def foreground_ratio(text: str) -> float:
    """An argparse type for --foreground-ratio: 0 (keep the input's framing) or a number in [0.05, 1]."""
    value = float_range(0.0, 1.0)(text)
    if 0 < value < 0.05:
        raise argparse.ArgumentTypeError(f"must be 0 (keep the framing) or in [0.05, 1], got {text}")
    return value


foreground_ratio.__name__ = "ratio"


def int_list(count: int, lo: int | None = None) -> Callable[[str], tuple[int, ...]]:
    """An argparse type: exactly `count` comma-separated integers, each >= lo (e.g. "2,2,2,2")."""

    def parse(text: str) -> tuple[int, ...]:
        try:
            values = tuple(int(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated integers, got {text!r}") from None
        if len(values) != count or (lo is not None and min(values) < lo):
            at_least = f", each >= {lo}" if lo is not None else ""
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated integers{at_least}, got {text!r}")
        return values

    parse.__name__ = "integers"
    return parse
