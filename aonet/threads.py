"""CPU thread and wait policy: aonet's fair share of a CPU that other processes also use.

Cause (measured, BENCHMARKS.md "Contention"): torch's CPU kernels run in libgomp (GNU OpenMP) parallel regions, and
after each region libgomp's worker threads spin for GOMP_SPINCOUNT iterations (default 300,000) before they sleep.
aonet runs thousands of short regions (4,096-point decoder chunks x layers), so while another process holds a core
the spinning workers fight it and every region waits for a descheduled thread. A shorter spin
(GOMP_SPINCOUNT=10,000, OMP_WAIT_POLICY=PASSIVE) helps on a loaded machine but slows every idle path (sleeping
workers are woken through the kernel at every region). So the spin stays at libgomp's own value, pinned
explicitly, and the thread count does the work: with one thread there are no worker threads to spin. Two levers,
acting at different times:

1. `configure_environment()` — before torch loads (libgomp reads its variables once, when it is loaded): sets
   GOMP_SPINCOUNT=300000 unless the user set OMP_WAIT_POLICY, GOMP_SPINCOUNT or KMP_BLOCKTIME (Intel OpenMP)
   themselves. The CLI calls it first thing and `import aonet` calls it when torch is not yet imported; if torch came
   first it is too late and says so (`policy().spin`), and only lever 2 applies.
2. `adapt()` — at operation boundaries (each reconstruction batch, generated mesh, training step, validation batch;
   the CLI takes a first reading at its start so that the first of them can already decide): the torch thread count
   follows the cores other processes left free over the last interval, from /proc/stat (all CPUs' busy time) minus
   this process's own CPU time, divided by the wall time (work of niced processes counts as free when it yields
   the CPU to us: aonet not niced itself and the kernel's session autogroups off; see `niced_work_competes`).
   Lowered at once, raised only after two agreeing samples (hysteresis), sampled at most every 0.25 s (one /proc
   read). Linux only; elsewhere the count is fixed.

Explicit settings always win and freeze the count: `--threads N` / `set_threads(n)`, OMP_NUM_THREADS, a torch thread
count that differs from OpenMP's default when aonet first looks, or a later `torch.set_num_threads` call by the user
(seen as a count different from the one aonet last set). AONET_THREADS=off leaves torch and the environment exactly
as they are (today's behaviour); AONET_THREADS=N is the same as --threads N. DataLoader workers run one thread each
(`worker_init`); DDP ranks on one machine split the cores (`split_cores(LOCAL_WORLD_SIZE)`), as do the demo's
concurrent requests.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("aonet")

SPINCOUNT = "300000"
"""libgomp spin (iterations, its own default) pinned when the user chose no wait policy; see the module docstring."""
WAIT_VARIABLES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
"""Environment variables that mean the user chose a wait policy themselves: aonet then sets none."""
SAMPLE_INTERVAL = 0.25
"""Minimum seconds between two load samples: shorter intervals hold too few clock ticks (10 ms each)."""

IDLE_FRACTION = 0.2
"""A sample interval in which this process used less CPU than this fraction of one core was mostly a wait (a
server between requests, a worker between jobs): it says nothing about the contention while aonet computes, so it
only restarts the measurement and the thread count stays."""


def cpu_count() -> int:
    """CPUs this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _mode(environ: dict[str, str] | os._Environ) -> str | int:
    """AONET_THREADS: "auto" (default), "off", or an explicit count >= 1 (anything else: a warning, then "auto")."""
    value = environ.get("AONET_THREADS", "auto").strip().lower() or "auto"
    if value in ("auto", "off"):
        return value
    if value.isdigit() and int(value) >= 1:
        return int(value)
    log.warning("aonet: ignoring AONET_THREADS=%r (expected auto, off or a thread count >= 1)", value)
    return "auto"


def configure_environment(
    environ: dict[str, str] | os._Environ | None = None, modules: dict[str, object] | None = None
) -> str:
    """Choose libgomp's wait policy through the environment, if it is not too late; returns what was decided.

    Args:
        environ: the environment to edit (default `os.environ`); modules: `sys.modules` (to see whether torch
            is loaded).

    Returns:
        "bounded spin (GOMP_SPINCOUNT=300000)" when set here; "user's X=..." when the user set a wait variable;
        "off" (AONET_THREADS=off); "too late (torch imported first)" otherwise.
    """
    environ = os.environ if environ is None else environ
    modules = sys.modules if modules is None else modules
    if _mode(environ) == "off":
        return "off"
    for name in WAIT_VARIABLES:
        if name in environ:
            return f"user's {name}={environ[name]}"
    if "torch" in modules:
        return "too late (torch imported first)"
    environ["GOMP_SPINCOUNT"] = SPINCOUNT
    return f"bounded spin (GOMP_SPINCOUNT={SPINCOUNT})"


# ------------------------------------------------------------------------------------------------ load sampling


def parse_cpu_ticks(stat_text: str, count_nice: bool = True) -> tuple[int, int]:
    """(busy, total) clock ticks of all CPUs from /proc/stat text (its first "cpu " line).

    busy = user + nice + system + irq + softirq + steal (steal: taken by the hypervisor, so not free to us);
    total adds idle + iowait. guest time is already inside user. count_nice=False leaves `nice` (time of
    processes with a positive nice value) out of busy and counts it as idle: that work yields the CPU to a
    process of normal priority, so for one it is free.
    """
    for line in stat_text.splitlines():
        if line.startswith("cpu "):
            v = [int(x) for x in line.split()[1:]] + [0] * 8
            user, nice, system, idle, iowait, irq, softirq, steal = v[:8]
            busy = user + nice * count_nice + system + irq + softirq + steal
            return busy, busy + idle + iowait + nice * (not count_nice)
    raise ValueError("no 'cpu ' line in /proc/stat")


AUTOGROUP = Path("/proc/sys/kernel/sched_autogroup_enabled")


def niced_work_competes(autogroup: Path = AUTOGROUP) -> bool:
    """Whether other processes' niced time (/proc/stat's `nice`) is load for this process rather than free cores.

    Nice orders processes only within one scheduling group. It is load when this process is niced itself, and
    when the kernel groups processes by session (sched_autogroup_enabled = 1, the default of several
    distributions): a `nice -n 19` job started from another terminal or by `setsid` is then its own group and gets
    a group's full share beside aonet. Measured (machine B, autogroup on): `aonet generate` beside a niced training
    run of another session took ~4x its idle time per mesh. Not seen: cgroup CPU weights (containers, systemd
    slices), which group processes the same way; niced work there counts as free when autogroup is off.
    """
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) > 0:  # per call: a process can be reniced while it runs
            return True
    except (AttributeError, OSError):
        pass
    return _autogroups_on(autogroup)


@functools.cache
def _autogroups_on(flag: Path) -> bool:
    """The kernel's session-autogroup switch, read once per process (a boot-time setting)."""
    try:
        return flag.read_text().strip() != "0"
    except OSError:  # no autogroup support: nice works across the machine
        return False


def free_cores(
    busy_ticks: float, own_seconds: float, wall_seconds: float, ncpu: int, hz: float = 100.0
) -> float:
    """Cores that other processes left free over an interval, in [0, ncpu].

    Args:
        busy_ticks: increase of all CPUs' busy clock ticks (`parse_cpu_ticks`) over the interval.
        own_seconds: CPU seconds this process used in the interval (all its threads, user + system).
        wall_seconds: length of the interval (> 0); ncpu: CPUs available; hz: clock ticks per second.
    """
    others = max(0.0, busy_ticks / hz - own_seconds) / wall_seconds  # cores busy with other work, on average
    return min(float(ncpu), max(0.0, ncpu - others))


def threads_for(free: float, limit: int) -> int:
    """Thread count for `free` cores: rounded to the nearest core (a core 60% free is worth a thread), in [1, limit]."""
    return max(1, min(limit, int(free + 0.5)))


def _read_stat() -> str | None:
    try:
        with open("/proc/stat") as f:
            return f.read(4096)
    except OSError:
        return None


# ------------------------------------------------------------------------------------------------ the policy


@dataclass
class Decision:
    """What the policy decided for this process (logged once)."""

    threads: int
    source: str
    """"auto" (adaptive), "--threads/AONET_THREADS", "OMP_NUM_THREADS", "torch.set_num_threads", "off",
    "dataloader worker"."""
    spin: str
    """The wait policy (`configure_environment`'s answer)."""

    def describe(self) -> str:
        how = "adaptive, at most" if self.source == "auto" else f"fixed by {self.source}:"
        return f"aonet: {how} {self.threads} thread{'s' * (self.threads != 1)}, {self.spin}"


class ThreadPolicy:
    """The process's torch thread count: explicit settings win; otherwise adapted to the free cores.

    Args:
        limit: most threads to use (default: all CPUs of the affinity mask).
        read_stat: returns /proc/stat text or None (tests pass fakes); clock: wall seconds; cpu_time: this
            process's CPU seconds; hz: clock ticks per second of /proc/stat; nice_competes: whether other
            processes' niced work is load (`niced_work_competes`); otherwise it counts as free cores.
    """

    def __init__(
        self,
        *,
        limit: int | None = None,
        read_stat=_read_stat,
        clock=time.monotonic,
        cpu_time=time.process_time,
        hz: float | None = None,
        spin: str = "not configured",
        nice_competes=niced_work_competes,
    ):
        self.ncpu = cpu_count()
        self.limit = max(1, limit or self.ncpu)
        self.spin = spin
        self.source = "auto"
        self._read_stat, self._clock, self._cpu_time = read_stat, clock, cpu_time
        self._nice_competes = nice_competes
        self._hz = hz or (float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0)
        self._lock = threading.Lock()
        self._last: tuple[float, float, int] | None = None  # (wall, own cpu, busy ticks) at the last sample
        self._set: int | None = None  # the count aonet last set (None: not yet looked at torch)
        self._pending: int | None = None  # a higher count seen once (raised on the second agreeing sample)
        self._ours: set[int] = set()  # every count aonet has set (see adapt: threads that missed a change)
        self._logged = False

    # ---- explicit settings

    def fix(self, threads: int, source: str) -> None:
        """Use exactly `threads` from now on (an explicit setting); adapt() then changes nothing."""
        import torch

        with self._lock:
            self.source = source
            self._set = max(1, int(threads))
            self._apply(torch)
            self._log_once()

    def _log_once(self) -> None:
        if not self._logged:
            self._logged = True
            log.info(self.describe())

    def cap(self, limit: int) -> None:
        """At most `limit` threads (cores shared by DDP ranks or concurrent requests); an explicit count stays."""
        import torch

        with self._lock:
            self.limit = max(1, int(limit))
            if self.source == "auto" and (self._set is None or self._set > self.limit):
                self._set = self.limit
                self._apply(torch)

    def _apply(self, torch) -> None:
        self._ours.add(self._set)
        torch.set_num_threads(self._set)

    def _first_look(self, torch_threads: int, environ: dict[str, str] | os._Environ) -> None:
        """Work out the source of the count torch has now (called once, under the lock)."""
        mode = _mode(environ)
        if mode == "off":
            self.source = "off"
        elif isinstance(mode, int):
            self.source, torch_threads = "--threads/AONET_THREADS", mode
        elif environ.get("OMP_NUM_THREADS"):
            self.source = "OMP_NUM_THREADS"
        elif torch_threads != self.ncpu:  # not OpenMP's default (one per CPU): someone set it
            self.source = "torch.set_num_threads"
        else:
            torch_threads = min(torch_threads, self.limit)
        self._set = torch_threads

    # ---- the adaptive part

    def adapt(self, environ: dict[str, str] | os._Environ | None = None, *, log_choice: bool = True) -> int:
        """Call at an operation boundary; returns the thread count for the next operation (and sets it).
        log_choice=False: the choice is not logged yet (a process start that may end in an error line)."""
        import torch

        environ = os.environ if environ is None else environ
        with self._lock:
            current = torch.get_num_threads()
            if self._set is None:
                self._first_look(current, environ)
                if self._set != current and self.source != "off":
                    self._apply(torch)  # AONET_THREADS=N, or auto capped by `limit`
                    current = self._set
            elif current != self._set and self.source != "off":
                # torch's count is per calling thread (OpenMP), so a count aonet set before is a thread that missed
                # a later change; any other count was set by someone else since: theirs wins from now on
                if not (self.source == "auto" and current in self._ours):
                    self.source, self._set = "torch.set_num_threads", current
            if self.source == "auto":
                self._sample()
                if self._set != current:
                    self._apply(torch)
            if log_choice:
                self._log_once()
            return current if self.source == "off" else self._set

    def _sample(self) -> None:
        now = self._clock()
        if self._last is not None and now - self._last[0] < SAMPLE_INTERVAL:
            return
        text = self._read_stat()
        if text is None:
            return
        try:
            busy, _ = parse_cpu_ticks(text, count_nice=self._nice_competes())
        except ValueError:
            return
        own = self._cpu_time()
        last, self._last = self._last, (now, own, busy)
        if last is None:
            return
        if own - last[1] < IDLE_FRACTION * (now - last[0]):
            self._pending = None
            return
        free = free_cores(busy - last[2], own - last[1], now - last[0], self.ncpu, self._hz)
        target = threads_for(free, self.limit)
        if target < self._set:
            self._set, self._pending = target, None
            log.debug("aonet: %.1f cores free -> %d threads", free, target)
        elif target > self._set:
            if (
                self._pending is not None
            ):  # the second sample in a row with more free cores: raise, to the lower
                self._set, self._pending = min(self._pending, target), None
                log.debug("aonet: %.1f cores free -> %d threads", free, self._set)
            else:
                self._pending = target
        else:
            self._pending = None

    def describe(self) -> str:
        n = self._set if self._set is not None else self.limit
        return Decision(n, self.source, self.spin).describe()


_POLICY: ThreadPolicy | None = None
_SPIN: str = "not configured"


def policy() -> ThreadPolicy:
    """The process-wide policy (created on first use; a forked child gets a fresh one)."""
    global _POLICY, _PID
    if _POLICY is None or _PID != os.getpid():
        spin = _SPIN if _SPIN != "not configured" else configure_environment()
        _POLICY, _PID = ThreadPolicy(spin=spin), os.getpid()
    return _POLICY


_PID = os.getpid()


def configure_process(threads: int | None = None) -> str:
    """Process start (the CLI, before anything imports torch): set the wait policy, and `threads` if given.

    Idempotent (`import aonet` already calls it when torch is not loaded). Returns the wait policy decided (see
    `configure_environment`). An explicit `threads` (>= 1) is then used (`set_threads`, which loads torch) and
    also exported as AONET_THREADS, so that child processes (DDP ranks, subprocess workers) inherit it.
    """
    global _SPIN
    if _SPIN == "not configured":
        _SPIN = configure_environment()
    if threads is not None:
        os.environ["AONET_THREADS"] = str(max(1, int(threads)))
        set_threads(threads)
    return _SPIN


def set_threads(threads: int) -> None:
    """Use exactly `threads` torch threads from now on (what `--threads N` does)."""
    policy().fix(threads, "--threads/AONET_THREADS")


def adapt() -> int:
    """`policy().adapt()`: call at operation boundaries (cheap: at most one /proc read per 0.25 s)."""
    return policy().adapt()


def split_cores(processes: int) -> None:
    """Cap the thread count at this process's share of the CPUs when `processes` share them (DDP ranks on one
    machine: LOCAL_WORLD_SIZE; the demo: concurrent requests)."""
    if processes > 1:
        policy().cap(max(1, cpu_count() // processes))


@contextlib.contextmanager
def capped(limit: int) -> Iterator[None]:
    """Within the block, at most `limit` torch threads (adaptive counts are lowered; an explicit count stays);
    the previous limit is restored after it (the count follows at the next `adapt()`)."""
    current = policy()
    current.adapt()  # the first look: an explicit or AONET_THREADS=off setting is seen before capping
    previous = current.limit
    current.cap(min(limit, previous))
    try:
        yield
    finally:
        with current._lock:
            current.limit = previous


def worker_init(worker_id: int) -> None:
    """DataLoader `worker_init_fn`: one torch thread per worker (its share), fixed; the wait policy is inherited.
    Not logged (the main process already said what it chose)."""
    worker_policy = policy()
    worker_policy._logged = True
    worker_policy.fix(1, "dataloader worker")
