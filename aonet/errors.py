"""User-facing errors and the command line's exit codes.

`AonetError` is raised for bad input and printed by the CLI as one line without a traceback. `Interrupted` is
raised by long-running commands that stopped on a signal after saving their work; the CLI exits with its code.
"""

from __future__ import annotations

EXIT_OK = 0
"""Everything asked for was done."""
EXIT_PARTIAL = 1
"""The command finished, but some inputs failed (each named in its summary)."""
EXIT_USAGE = 2
"""Bad input or option: the message names the file or option and the problem; nothing was changed."""
EXIT_OS = 3
"""An operating-system error: disk full, read-only or unwritable path, a file where a folder is needed, a busy
port. The message names the path or port."""
EXIT_REQUEUE = 75
"""Stopped by SIGUSR1 (e.g. SLURM's warning before a time limit) after saving a resumable checkpoint: requeue the
job and run the same command with --resume (75 is EX_TEMPFAIL of sysexits.h)."""
EXIT_SIGINT = 130
"""Interrupted by SIGINT (Ctrl-C) after saving what can be resumed."""
EXIT_SIGTERM = 143
"""Stopped by SIGTERM (preemption, `timeout`, Kubernetes) after saving what can be resumed."""

EXIT_CODES_HELP = f"""exit codes:
  {EXIT_OK}    success
  {EXIT_PARTIAL}    finished, but some inputs failed (named in the summary)
  {EXIT_USAGE}    bad input or option (the message names it)
  {EXIT_OS}    operating-system error: disk full, read-only or unwritable path, busy port (the message names it)
  {EXIT_REQUEUE}   stopped by SIGUSR1 after saving a checkpoint: requeue and rerun with --resume
  {EXIT_SIGINT}  interrupted by SIGINT after saving what can be resumed
  {EXIT_SIGTERM}  stopped by SIGTERM after saving what can be resumed"""


class AonetError(ValueError):
    """A problem with the user's input (a file, a flag, a tensor); the message says what and where."""


class Interrupted(Exception):
    """A command stopped on a signal after saving its work; `exit_code` is what the CLI returns."""

    def __init__(self, message: str, exit_code: int = EXIT_SIGINT):
        super().__init__(message)
        self.exit_code = exit_code


_OS_CAUSES = {
    "ENOSPC": "no space left on device (disk full)",
    "EDQUOT": "disk quota exceeded",
    "EROFS": "read-only file system",
    "EACCES": "permission denied",
    "EPERM": "operation not permitted",
    "EEXIST": "already exists",
    "ENOTDIR": "a part of the path is a file, not a folder",
    "EISDIR": "is a folder, but a file is needed here",
    "ENOENT": "no such file or directory",
    "EADDRINUSE": "address already in use (another program serves this port; pick another with --port)",
    "EADDRNOTAVAIL": "cannot listen on this address (not an address of this machine)",
}


def describe_os_error(exc: OSError) -> str:
    """One line for an OSError: the path (or host:port) it concerns and the cause in words, e.g.
    "out/meshes/a.obj: no space left on device (disk full)". Errors without a path keep their own message."""
    import errno as errno_names
    import os

    name = errno_names.errorcode.get(exc.errno or -1, "")
    if exc.filename is None:
        return str(exc) if exc.errno is None or not exc.strerror else f"{_OS_CAUSES.get(name, exc.strerror)}"
    cause = _OS_CAUSES.get(name, exc.strerror or str(exc))
    if name == "EEXIST" and os.path.isfile(exc.filename):
        cause = "already exists as a file, but a folder is needed here"
    where = (
        os.fsdecode(exc.filename)
        if isinstance(exc.filename, (str, bytes, os.PathLike))
        else str(exc.filename)
    )
    if exc.filename2 is not None:
        where += f" -> {os.fsdecode(exc.filename2)}"
    return f"{where}: {cause}"
