"""`aonet` command line: discovers one module per command group in this package.

Each module defines `register(subparsers)`, which adds its subcommands and sets `func(args) -> int`.
Heavy imports (torch, trimesh) happen inside the command functions so `aonet --help` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import signal
import sys
from collections.abc import Iterator


def build_parser() -> argparse.ArgumentParser:
    from aonet.cli.args import positive_int
    from aonet.errors import EXIT_CODES_HELP

    parser = argparse.ArgumentParser(
        prog="aonet",
        description="Attention-based Occupancy Networks: single-image 3D reconstruction.",
        epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="show full tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(module, "register"):
            module.register(subparsers)
    for command in subparsers.choices.values():  # options every command takes
        command.add_argument(
            "--threads",
            type=positive_int,
            help="torch CPU threads per process (default: adapted to the cores other processes "
            "leave free; see aonet.threads)",
        )
    return parser


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGTERM / SIGUSR1 end a command like Ctrl-C does (`Interrupted`: exit 143 / 75), not silently.

    Every long command keeps its finished work on disk (meshes, rows, shapes, cells) and goes on where it stopped
    when run again, so a cluster job that requeues on exit 75 (SLURM's `--signal=USR1@...`) resumes. Training
    takes the two signals over while it runs (`aonet.training.signals.StopSignals`: finish the step, save, exit);
    its handlers put these back. Only signals still at their default action are taken (main thread only); the
    previous handlers are restored on exit, so in-process callers (tests) keep theirs.
    """
    from aonet.errors import EXIT_REQUEUE, EXIT_SIGTERM, Interrupted

    codes = {"SIGTERM": EXIT_SIGTERM, "SIGUSR1": EXIT_REQUEUE}

    def stop(signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        raise Interrupted(
            f"stopped by {name}; finished work is kept, run the same command to go on", codes[name]
        )

    previous = {}
    for name in codes:
        sig = getattr(signal, name, None)  # no SIGUSR1 on Windows
        if sig is not None and signal.getsignal(sig) is signal.SIG_DFL:
            with contextlib.suppress(ValueError):  # not the main thread
                previous[sig] = signal.signal(sig, stop)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


TORCH_FREE = frozenset({"compare"})
"""Commands that never load torch: `entry` does not import it for them."""


def _import_torch_uncollected() -> None:
    """Import torch with the cyclic garbage collector paused, then freeze everything loaded so far (see `entry`)."""
    import gc

    gc.disable()
    try:
        import torch  # noqa: F401
    finally:
        gc.freeze()
        gc.enable()


def entry() -> int:
    """The `aonet` program (console script and `python -m aonet`): `main` in a process that ends after it.

    Two costs of a short command belong to Python's cyclic garbage collector, not to aonet: importing torch makes
    hundreds of thousands of objects that the collector scans again and again while they load, and once more at
    interpreter exit (~1 s of a cold one-image reconstruct on machine B; BENCHMARKS.md "Cold start"). So torch is
    imported with the collector paused (after the thread policy is in the environment), and everything alive when
    the command returns is frozen (`gc.freeze`: moved out of the collector's view; reference counting still frees
    it), so the interpreter's exit does not scan it. Only here: tests call `main` in-process, where freezing would
    keep their cyclic garbage for the rest of the session.
    """
    return main(own_process=True)


def main(argv: list[str] | None = None, *, own_process: bool = False) -> int:
    """Parse `argv` (default: sys.argv[1:]) and run the command; returns the exit status (aonet.errors.EXIT_*).

    own_process: the process ends after this call (`entry`): torch is imported with the collector paused and
    the heap frozen at the end."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from aonet.errors import EXIT_OS, EXIT_SIGINT, EXIT_USAGE, AonetError, Interrupted, describe_os_error
    from aonet.log import setup_logging

    setup_logging()
    from aonet import threads  # thread and wait policy: before anything loads torch (libgomp reads it once)

    threads.configure_process(args.threads)
    if own_process and args.command not in TORCH_FREE:
        _import_torch_uncollected()
        threads.policy().adapt(log_choice=False)  # first look and load reading: the first adapt() can decide
    try:
        with stop_on_signals():
            return int(args.func(args) or 0)
    except (AonetError, FileNotFoundError) as exc:  # bad input; a missing input file is one too
        if args.verbose:
            raise
        print(f"aonet: error: {describe_os_error(exc) if isinstance(exc, OSError) else exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # disk full, read-only, permissions, a file where a folder is needed, a busy port
        if args.verbose:
            raise
        print(f"aonet: error: {describe_os_error(exc)}", file=sys.stderr)
        return EXIT_OS
    except Interrupted as exc:
        print(f"aonet: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("aonet: interrupted", file=sys.stderr)
        return EXIT_SIGINT
    finally:
        if own_process:
            import gc

            gc.freeze()


if __name__ == "__main__":
    sys.exit(entry())
