"""Harness for the bad-input corpus (tests/test_bad_inputs*.py): run a command and check it failed cleanly.

`run_cli` runs `aonet.cli.main` in this process (fast; an exception escaping `main` fails the test, as a
traceback would be a failure for a user); `run_cli_subprocess` runs `python -m aonet` for cases that need a
process of their own (signals, servers, exit-time behaviour). `assert_clean_failure` checks the exit code, that
stderr has no traceback and that the error is one line naming the file or option. `tree_hash` pins earlier good
outputs: compare it before and after the failing command.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass
class CliResult:
    code: int
    stdout: str
    stderr: str


def run_cli(argv: list[str], capsys) -> CliResult:
    """`aonet ARGV` in-process through `aonet.cli.main`; capsys is pytest's fixture."""
    from aonet.cli import main

    capsys.readouterr()
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse errors
        code = exc.code if isinstance(exc.code, int) else 2
    out = capsys.readouterr()
    return CliResult(code, out.out, out.err)


def run_cli_subprocess(
    argv: list[str], *, timeout: float = 120, env: dict | None = None, cwd: str | os.PathLike | None = None
) -> CliResult:
    """`python -m aonet ARGV` in a fresh process (this checkout's code first on the path)."""
    full_env = {
        **os.environ,
        "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        **(env or {}),
    }
    proc = subprocess.run(
        [sys.executable, "-m", "aonet", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
        cwd=cwd or REPO,
        stdin=subprocess.DEVNULL,
    )
    return CliResult(proc.returncode, proc.stdout, proc.stderr)


def error_lines(result: CliResult) -> list[str]:
    """The lines of stderr that report an error (`aonet: error: ...` or `aonet: ...: error: ...`)."""
    return [line for line in result.stderr.splitlines() if "error:" in line]


def assert_clean_failure(result: CliResult, code: int, *names: str) -> str:
    """Exit code `code`, no traceback, exactly one error line, naming every string in `names`. Returns the line."""
    assert "Traceback" not in result.stderr, result.stderr
    assert result.code == code, f"exit code {result.code}, expected {code}; stderr:\n{result.stderr}"
    lines = error_lines(result)
    assert len(lines) == 1, f"expected one error line, got {len(lines)}:\n{result.stderr}"
    for name in names:
        assert str(name) in lines[0], f"{name!r} not named in: {lines[0]}"
    return lines[0]


def tree_hash(path: str | os.PathLike) -> dict[str, str]:
    """sha256 of every file under `path` (relative path -> digest); {} if it does not exist."""
    root = Path(path)
    if not root.exists():
        return {}
    if root.is_file():
        return {root.name: hashlib.sha256(root.read_bytes()).hexdigest()}
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }
