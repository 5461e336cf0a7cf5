"""What every command shares: argparse value types (bounded numbers, ports, comma lists) and option groups
(`--device`, the extraction flags), so that an option means the same in every command that takes it.

A bad value is refused while the command line is parsed, before anything is loaded or written, with argparse's
one-line `aonet CMD: error: argument --OPTION: ...` and exit code 2 (`aonet.errors.EXIT_USAGE`).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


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
            raise argparse.ArgumentTypeError(
                f"must be an integer {_bounds(lo, hi, False, False)}, got {value}"
                + (f" ({why})" if why else "")
            )
        return value

    parse.__name__ = "integer"
    return parse


def float_range(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    why: str = "",
) -> Callable[[str], float]:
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
            raise argparse.ArgumentTypeError(
                f"must be a number {_bounds(lo, hi, lo_open, hi_open)}, got {text}"
                + (f" ({why})" if why else "")
            )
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


def comma_list(
    item: Callable[[str], T] | None = None, *, count: int | None = None, what: str = "names"
) -> Callable[[str], list[T]]:
    """An argparse type: a comma-separated list, the one way every command reads one.

    Args:
        item: parses and checks each item (an argparse type such as `int_range(1)`); None: names, stripped, with
            empty items dropped ("chair,,lamp" -> ["chair", "lamp"]).
        count: the exact number of items (None: any number, at least one).
        what: what the items are, for the error message.

    An empty list ("," or "") is an error, not "all": leave the option out for the default.
    """

    def parse(text: str) -> list[T]:
        parts = [part.strip() for part in text.split(",")]
        if item is None:
            parts = [part for part in parts if part]
        if not parts or parts == [""]:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated list of {what}, got {text!r} (leave the "
                "option out for the default)"
            )
        if count is not None and len(parts) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated {what}, got {text!r}")
        if item is None:
            return parts  # type: ignore[return-value]
        try:
            return [item(part) for part in parts]
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated {what}, got {text!r}: {exc}"
            ) from None

    parse.__name__ = "list"
    return parse


name_list = comma_list()
"""Comma-separated names (categories, synsets, variants): a list of at least one non-empty name."""


MAX_CELLS = 1024
"""Most lattice cells per axis a mesh extraction may use (resolution0 * 2**upsampling_steps, or --dense): MISE
keeps a float32 value, an "evaluated" flag and a side flag for each of the (R+1)^3 lattice points, ~6.5 GB at
R = 1024; every further upsampling step multiplies that by 8 (9 steps from 32 would be 16385^3, ~26 TB)."""

upsampling_steps = int_range(
    0,
    5,
    why=f"resolution0 * 2**steps cells per axis, at most {MAX_CELLS}: 32 * 2**5 = "
    "1024 already needs a 1025^3 lattice of ~6.5 GB, and each step is 8x that",
)
"""MISE subdivision levels, 0..5."""
resolution0 = int_range(
    1, MAX_CELLS, why=f"coarse MISE cells per axis; resolution0 * 2**steps <= {MAX_CELLS}"
)
dense_cells = int_range(1, MAX_CELLS, why=f"a (N+1)^3 float32 grid: {MAX_CELLS} is ~4.3 GB")


def check_lattice(resolution0: int, upsampling_steps: int) -> None:
    """Refuse a MISE lattice finer than MAX_CELLS per axis (see there), naming both options.

    Raises:
        AonetError: resolution0 * 2**upsampling_steps > MAX_CELLS.
    """
    from aonet.errors import AonetError

    cells = resolution0 << upsampling_steps
    if cells > MAX_CELLS:
        raise AonetError(
            f"--resolution0 {resolution0} with --upsampling-steps {upsampling_steps} gives {cells} cells "
            f"per axis, more than {MAX_CELLS} (a {cells + 1}^3 lattice of "
            f"~{6 * (cells + 1) ** 3 / 1e9:.0f} GB); lower one of them"
        )


def foreground_ratio(text: str) -> float:
    """An argparse type for --foreground-ratio: 0 (keep the input's framing) or a number in [0.05, 1]."""
    value = float_range(0.0, 1.0)(text)
    if 0 < value < 0.05:
        raise argparse.ArgumentTypeError(f"must be 0 (keep the framing) or in [0.05, 1], got {text}")
    return value


foreground_ratio.__name__ = "ratio"


def int_list(count: int, lo: int | None = None) -> Callable[[str], list[int]]:
    """An argparse type: exactly `count` comma-separated integers, each >= lo (e.g. "2,2,2,2")."""
    return comma_list(
        int_range(lo), count=count, what="integers" + (f" each >= {lo}" if lo is not None else "")
    )


# ------------------------------------------------------------------------------------------------ option groups

DEVICE_HELP = "auto (cuda > mps > cpu), cpu, cuda, cuda:1, mps"


def add_device(p: argparse.ArgumentParser, *, default: str | None = "auto", extra: str = "") -> None:
    """`--device`: the torch device, chosen as `aonet.device.select_device` does (an unavailable one is an error)."""
    p.add_argument("--device", default=default, help=DEVICE_HELP + (f" ({extra})" if extra else ""))


def add_extract(p: argparse.ArgumentParser, *, bf16: bool | None, refine: bool = True) -> None:
    """The mesh-extraction flags (`aonet.extract.ExtractOptions`), the same in every command that makes meshes.

    Args:
        bf16: this command's default for `--bf16 / --no-bf16`: False (fp32, so that scores do not depend on the
            hardware: generate, experiment) or None (bf16 where it is fast: reconstruct, demo).
        refine: offer `--refine-steps` (not where codes come from `Reconstructor.encode`, which runs in inference
            mode: gradient refinement needs autograd).
    """
    g = p.add_argument_group("mesh extraction (MISE: ONet's multiresolution isosurface extraction)")
    g.add_argument(
        "--resolution0", type=resolution0, default=32, help="MISE coarse cells per axis (ONet: 32)"
    )
    g.add_argument(
        "--upsampling-steps",
        type=upsampling_steps,
        default=2,
        help="MISE subdivision levels (ONet: 2, so 32 -> 128 cells)",
    )
    g.add_argument(
        "--dense", type=dense_cells, help="evaluate a dense grid of this many cells instead of MISE"
    )
    g.add_argument(
        "--threshold",
        type=probability,
        default=None,
        help="occupancy probability of the surface (default: the run's train.threshold, 0.2)",
    )
    g.add_argument(
        "--simplify",
        type=positive_int,
        help="decimate meshes to about this many faces (off for reported numbers)",
    )
    if refine:
        g.add_argument(
            "--refine-steps",
            type=non_negative_int,
            default=0,
            help="ONet-style gradient refinement steps (default off)",
        )
    default = (
        "fp32, so that scores do not depend on the hardware"
        if bf16 is False
        else "on where bf16 is fast: AMX CPUs, CUDA GPUs"
    )
    g.add_argument(
        "--bf16",
        action=argparse.BooleanOptionalAction,
        default=bf16,
        help=f"bfloat16 decoder matmuls, points near the surface re-checked in fp32; --no-bf16: plain fp32 "
        f"(default: {default})",
    )
    g.add_argument(
        "--chunk", type=positive_int, help="points per decoder call (default: 4096 on CPU, 65536 on GPU)"
    )
    g.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the decoder: faster after a slower first mesh (needs a C++ compiler; falls "
        "back to eager with a warning)",
    )


def extract_options(args: argparse.Namespace) -> Any:
    """The `aonet.extract.ExtractOptions` of the flags `add_extract` declared (the lattice checked first)."""
    from aonet.extract import ExtractOptions

    check_lattice(args.resolution0, args.upsampling_steps)
    return ExtractOptions(
        resolution0=args.resolution0,
        upsampling_steps=args.upsampling_steps,
        dense=args.dense,
        threshold=args.threshold,
        simplify=args.simplify,
        refine_steps=getattr(args, "refine_steps", 0),
        bf16=args.bf16,
        chunk=args.chunk,
        compile=args.compile,
    )


EXECUTORS = ("local", "ray")
"""`--executor` choices of build-data, generate and eval."""


def add_executor(
    p: argparse.ArgumentParser,
    tasks: str = "batches of shapes as Ray tasks, on a filesystem every worker sees, merged here into the files "
    "a local run writes",
) -> argparse._ArgumentGroup:
    """`--executor {local,ray}` and `--address ADDR`: where a command's tasks run (`aonet.executors`).

    `tasks` says in the help what runs as a Ray task; the group is returned for command-specific options."""
    g = p.add_argument_group("scaling out (Ray; pip install 'aonet[cluster]')")
    g.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help=f"local: in this process (default); ray: {tasks}",
    )
    g.add_argument(
        "--address",
        metavar="ADDR",
        help="with --executor ray: the Ray cluster to join (auto: the one `ray start` runs on this machine; "
        "host:port or ray://HOST:10001; default: start a Ray instance on this machine, shut down at the end)",
    )
    return g


def executor_from_args(args: argparse.Namespace) -> Any:
    """The `aonet.executors` executor that `add_executor`'s flags ask for: None for local (the command runs as it
    always did), else `aonet.executors.make_executor`'s (Ray imported and joined now, before any work; close it
    when done, e.g. `with executor:`).

    Raises:
        AonetError: --address without --executor ray; Ray asked for but not installed (one line saying how).
    """
    if args.executor == "local" and args.address is None:
        return None
    from aonet.executors import make_executor

    return make_executor(args.executor, address=args.address)
