"""Executors: run independent tasks (experiment cells, dataset shards) in this process, in a local process pool
bound to GPUs, or on a Ray cluster, through one `map(fn, items)` that returns the results in item order.

Design:
- A task is `fn(item)`, `fn` a module-level function (pickled by reference, so workers import it) and `item`
  picklable. Tasks are independent and each caches its own result on disk (the callers' job: an experiment cell
  writes cells/<cell>.json, training resumes from its latest checkpoint), so a rerun after any failure skips what
  finished and a retried task resumes rather than restarts.
- Two kinds of failure. A *system failure* (the worker process died: OOM killer, SIGKILL, a preempted node) is
  retried up to `retries` times. A Python exception raised by `fn` is deterministic, so it is not retried but
  reported — except `aonet.errors.Interrupted` in a worker (the trainer saved its checkpoint on SIGTERM/SIGUSR1,
  i.e. preemption), which is retried like a system failure and resumes from that checkpoint.
- A failed task never stops the others: `map` waits for every task, then raises `AonetError` naming the failed
  labels and the first error's message. The finished tasks' work is on disk.
- `LocalExecutor`: sequential, in this process (aonet's behaviour before executors existed). A signal to this
  process (KeyboardInterrupt, `Interrupted`) stops it at once, as before.
- `PoolExecutor(slots)`: one worker process per slot (multiprocessing "spawn"; one single-worker pool per slot, so
  a slot's dead worker breaks only its own task), at most one task per slot at a time. A CUDA slot "0" sets
  CUDA_VISIBLE_DEVICES to that GPU in the worker before anything initialises CUDA (so "auto" there is cuda:0); a
  "cpu" slot hides every GPU. Torch threads per worker: `aonet.threads.split_cores(len(slots))` (cores // slots,
  at least 1), unless the user fixed a count (--threads / AONET_THREADS / OMP_NUM_THREADS win).
- `RayExecutor(address)`: `ray.init(address=address)` unless Ray is initialised already (None: a new local cluster
  on this machine, "auto": join the running one `ray start` made, "ray://host:10001": a remote one); each task is
  `ray.remote` with its `Resources` (`num_cpus`, `num_gpus`; Ray sets CUDA_VISIBLE_DEVICES and OMP_NUM_THREADS for
  it), `max_retries=retries` for system failures and `retry_exceptions=[Interrupted]`. `close()` shuts down what
  `ray.init` started here (for a joined cluster Ray only disconnects this driver). Workers must import aonet: a
  local cluster inherits this process's environment (PYTHONPATH included); a remote cluster needs aonet installed
  on its nodes (or a Ray `runtime_env`, passed through `init_kwargs`).
"""

from __future__ import annotations

import logging
import os
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from aonet.errors import AonetError, Interrupted

log = logging.getLogger("aonet.executors")

KINDS = ("local", "pool", "ray")
INSTALL_HINT = "--executor ray needs Ray, which is not installed: pip install 'aonet[cluster]'"


@dataclass(frozen=True)
class Resources:
    """What one task needs on a Ray cluster (the pool runs one task per slot; the local executor ignores it).

    cpus: CPU cores (Ray also sets the task's OMP_NUM_THREADS to it). gpus: GPUs (1 = a whole one).
    """

    cpus: float = 1.0
    gpus: float = 0.0


@dataclass
class Progress:
    """Task counts of one `map` call: done + running + failed <= total (the rest wait)."""

    total: int
    done: int = 0
    running: int = 0
    failed: int = 0

    def describe(self) -> str:
        return f"{self.done}/{self.total} done, {self.running} running, {self.failed} failed"


ProgressCallback = Callable[[Progress], None]


class Executor(Protocol):
    """Runs `fn(item)` for every item; see the module docstring for the failure contract."""

    name: str
    """"local", "pool" or "ray"."""

    def map(
        self,
        fn: Callable[[Any], Any],
        items: Iterable[Any],
        *,
        resources: Resources = Resources(),
        labels: Sequence[str] | None = None,
        on_progress: ProgressCallback | None = None,
    ) -> list[Any]:
        """Results of `fn(item)` in item order.

        Args:
            fn: a module-level function of one argument. items: its arguments (picklable for pool / ray).
            resources: what each task needs (Ray). labels: names of the tasks in messages (default: "task <i>").
            on_progress: called with the counts whenever they change (and once at the start).

        Raises:
            AonetError: after every task has ended, if some failed: names them and the first error's message.
        """
        ...

    def close(self) -> None:
        """Release workers / the cluster this executor started (also on `with ... as executor:` exit)."""
        ...


class _Base:
    """Shared bookkeeping: labels, progress reports, the final error."""

    name = "base"

    def __enter__(self):
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        pass


def _labels(labels: Sequence[str] | None, n: int) -> list[str]:
    if labels is None:
        return [f"task {i}" for i in range(n)]
    labels = [str(label) for label in labels]
    if len(labels) != n:
        raise ValueError(f"{len(labels)} labels for {n} items")
    return labels


def _describe_error(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _raise_failures(labels: list[str], errors: dict[int, BaseException]) -> None:
    """AonetError naming every failed task (in item order) and the first one's error, if any failed."""
    if not errors:
        return
    failed = sorted(errors)
    names = ", ".join(labels[i] for i in failed)
    first = errors[failed[0]]
    raise AonetError(
        f"{len(failed)} of {len(labels)} tasks failed: {names} (first error, {labels[failed[0]]}: "
        f"{_describe_error(first)}); finished tasks are kept, run again to retry the failed ones"
    ) from first


class _Reporter:
    """Calls on_progress when the counts change."""

    def __init__(self, total: int, on_progress: ProgressCallback | None):
        self.progress = Progress(total=total)
        self._callback = on_progress
        self._last: tuple[int, int, int] | None = None

    def update(self, *, done: int, running: int, failed: int) -> None:
        self.progress.done, self.progress.running, self.progress.failed = done, running, failed
        key = (done, running, failed)
        if self._callback is not None and key != self._last:
            self._last = key
            self._callback(Progress(self.progress.total, done, running, failed))


# ------------------------------------------------------------------------------------------------ local


class LocalExecutor(_Base):
    """Every task in this process, one after another."""

    name = "local"

    def map(self, fn, items, *, resources=Resources(), labels=None, on_progress=None) -> list[Any]:
        items = list(items)
        labels = _labels(labels, len(items))
        reporter = _Reporter(len(items), on_progress)
        results: list[Any] = [None] * len(items)
        errors: dict[int, BaseException] = {}
        for i, item in enumerate(items):
            reporter.update(done=i - len(errors), running=1, failed=len(errors))
            try:
                results[i] = fn(item)
            except Interrupted:
                raise  # this process was signalled: stop now (its work is saved)
            except Exception as exc:
                log.error(f"{labels[i]} failed: {_describe_error(exc)}")
                errors[i] = exc
        reporter.update(done=len(items) - len(errors), running=0, failed=len(errors))
        _raise_failures(labels, errors)
        return results


# ------------------------------------------------------------------------------------------------ pool

Slot = str
"""A pool slot: a CUDA device index ("0", "1", ...) or "cpu"."""


def parse_slots(spec: str | Sequence[str], option: str = "--gpus") -> list[Slot]:
    """Slots from "0,1,2,3" / "cpu,cpu" / a list; each a CUDA index (>= 0) or "cpu" (listing one twice runs two
    tasks on it at once).

    Raises:
        AonetError: an empty list or an entry that is neither (the message names `option`).
    """
    entries = spec.split(",") if isinstance(spec, str) else list(spec)
    slots = [str(e).strip().lower() for e in entries if str(e).strip()]
    if not slots:
        raise AonetError(f"{option}: no devices given (e.g. {option} 0,1,2,3)")
    for s in slots:
        if s != "cpu" and not s.isdigit():
            raise AonetError(f"{option} {','.join(slots)}: {s!r} is neither a CUDA device index nor 'cpu'")
    return slots


def _visible_device(slot: Slot, parent: str | None) -> str:
    """CUDA_VISIBLE_DEVICES for a worker on `slot`: the slot's GPU counted within the parent's own visible list."""
    if slot == "cpu":
        return ""
    if parent:
        visible = [d.strip() for d in parent.split(",") if d.strip()]
        if int(slot) < len(visible):
            return visible[int(slot)]
    return slot


def _bind_slot(slot: Slot, n_slots: int, parent_visible: str | None, log_level: int | None) -> None:
    """Pool worker initializer: this process's GPU (before CUDA is initialised here) and its share of the cores."""
    os.environ["CUDA_VISIBLE_DEVICES"] = _visible_device(slot, parent_visible)
    if log_level is not None:
        from aonet.log import setup_logging

        setup_logging(log_level)
    from aonet import threads

    threads.configure_process()
    threads.policy().adapt()  # the first look: an explicit count (AONET_THREADS, OMP_NUM_THREADS) stays
    threads.split_cores(n_slots)
    log.debug(f"pool slot {slot}: pid {os.getpid()}, {threads.policy().describe()}")


def _check_cuda_slots(slots: list[Slot]) -> None:
    cuda = sorted({int(s) for s in slots if s != "cpu"})
    if not cuda:
        return
    import torch

    count = torch.cuda.device_count()
    if cuda[-1] >= count:
        raise AonetError(
            f"--gpus {','.join(slots)}: CUDA device {cuda[-1]} requested but {count} CUDA device(s) are visible"
            + (" (use 'cpu' slots on a machine without GPUs)" if count == 0 else "")
        )


class PoolExecutor(_Base):
    """One worker process per slot, one task per slot at a time (see the module docstring).

    Args:
        slots: CUDA device indices and/or "cpu" (`parse_slots`). retries: how often a task whose worker process
            died is run again (in a fresh worker on the same slot).
    """

    name = "pool"

    def __init__(self, slots: Sequence[Slot], *, retries: int = 3):
        self.slots = parse_slots(slots)
        _check_cuda_slots(self.slots)
        self.retries = max(0, int(retries))
        self._pools: list[Any] = [None] * len(self.slots)  # a single-worker ProcessPoolExecutor per slot

    def close(self) -> None:
        """Stop the workers (they are kept between `map` calls: each started once, torch imported once)."""
        for s, pool in enumerate(self._pools):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
                self._pools[s] = None

    def _pool(self, slot: Slot):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        logger = logging.getLogger("aonet")
        level = logger.getEffectiveLevel() if logger.handlers else None
        return ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_bind_slot,
            initargs=(slot, len(self.slots), os.environ.get("CUDA_VISIBLE_DEVICES"), level),
        )

    def map(self, fn, items, *, resources=Resources(), labels=None, on_progress=None) -> list[Any]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        items = list(items)
        labels = _labels(labels, len(items))
        reporter = _Reporter(len(items), on_progress)
        results: list[Any] = [None] * len(items)
        errors: dict[int, BaseException] = {}
        attempts = [0] * len(items)
        waiting = deque(range(len(items)))
        pools = self._pools
        free = deque(range(len(self.slots)))
        running: dict[Any, tuple[int, int]] = {}  # future -> (item index, slot index)
        done = 0
        try:
            while waiting or running:
                while waiting and free:
                    s, i = free.popleft(), waiting.popleft()
                    if pools[s] is None:
                        pools[s] = self._pool(self.slots[s])
                    attempts[i] += 1
                    running[pools[s].submit(fn, items[i])] = (i, s)
                reporter.update(done=done, running=len(running), failed=len(errors))
                finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for future in finished:
                    i, s = running.pop(future)
                    free.append(s)
                    try:
                        results[i] = future.result()
                        done += 1
                    except (BrokenProcessPool, Interrupted) as exc:
                        if isinstance(exc, BrokenProcessPool):  # the worker died: a fresh one for this slot
                            pools[s].shutdown(wait=True)
                            pools[s] = None
                        why = "its worker process died" if isinstance(exc, BrokenProcessPool) else str(exc)
                        if attempts[i] <= self.retries:
                            log.warning(f"{labels[i]}: {why}; retrying ({attempts[i]} of {self.retries})")
                            waiting.appendleft(i)
                        else:
                            log.error(f"{labels[i]} failed: {why}, after {self.retries} retries")
                            errors[i] = exc
                    except Exception as exc:
                        log.error(f"{labels[i]} failed: {_describe_error(exc)}")
                        errors[i] = exc
        except BaseException:  # KeyboardInterrupt in this process: stop the workers, keep nothing running
            self.close()
            raise
        reporter.update(done=done, running=0, failed=len(errors))
        _raise_failures(labels, errors)
        return results


# ------------------------------------------------------------------------------------------------ ray


def require_ray():
    """The `ray` module, or AonetError with the one-line install hint when Ray is not installed."""
    try:
        import ray
    except ImportError:
        raise AonetError(INSTALL_HINT) from None
    return ray


def _ray_task(fn: Callable[[Any], Any], item: Any, log_level: int | None) -> Any:
    """What a Ray worker runs: the driver's log level for aonet's records (Ray forwards them), then `fn(item)`."""
    if log_level is not None:
        from aonet.log import setup_logging

        setup_logging(log_level)
    return fn(item)


@dataclass
class RayExecutor(_Base):
    """Tasks on a Ray cluster (see the module docstring).

    Args:
        address: None (a new local cluster), "auto" (the running one), or a cluster address.
        retries: Ray's `max_retries` (system failures and `Interrupted`). poll_s: seconds between progress checks.
        init_kwargs: more `ray.init` keywords (e.g. num_cpus, runtime_env) when this executor initialises Ray.
    """

    address: str | None = None
    retries: int = 3
    poll_s: float = 1.0
    init_kwargs: dict[str, Any] = field(default_factory=dict)
    name: str = field(default="ray", init=False)
    started: bool = field(default=False, init=False)
    """Whether `ray.init` was called here (then `close()` calls `ray.shutdown()`)."""

    def __post_init__(self) -> None:
        ray = require_ray()
        if ray.is_initialized():
            return
        kwargs = {"include_dashboard": False, **self.init_kwargs}
        try:
            ray.init(address=self.address, **kwargs)
        except Exception as exc:  # ConnectionError, a bad address: one line naming it
            where = f"--address {self.address}" if self.address else "a local Ray cluster"
            raise AonetError(f"{where}: Ray could not start or connect: {_describe_error(exc)}") from None
        self.started = True

    def close(self) -> None:
        if self.started:
            import ray

            ray.shutdown()
            self.started = False

    def cluster_gpus(self) -> float:
        """GPUs in the cluster (0 on a CPU-only one)."""
        import ray

        return float(ray.cluster_resources().get("GPU", 0.0))

    def _capacity(self, resources: Resources) -> float:
        """How many such tasks the cluster fits at once (the "running" count is at most this)."""
        import ray

        total = ray.cluster_resources()
        fits = [float("inf")]
        if resources.cpus > 0:
            fits.append(total.get("CPU", 0.0) // resources.cpus)
        if resources.gpus > 0:
            fits.append(total.get("GPU", 0.0) // resources.gpus)
        return max(1.0, min(fits))

    def map(self, fn, items, *, resources=Resources(), labels=None, on_progress=None) -> list[Any]:
        import ray

        items = list(items)
        labels = _labels(labels, len(items))
        reporter = _Reporter(len(items), on_progress)
        logger = logging.getLogger("aonet")
        level = logger.getEffectiveLevel() if logger.handlers else None
        task = ray.remote(_ray_task)
        options = dict(
            num_cpus=resources.cpus,
            num_gpus=resources.gpus,
            max_retries=self.retries,
            retry_exceptions=[Interrupted],
        )
        pending = {
            task.options(name=label, **options).remote(fn, item, level): i
            for i, (item, label) in enumerate(zip(items, labels, strict=True))
        }
        capacity = self._capacity(resources)
        results: list[Any] = [None] * len(items)
        errors: dict[int, BaseException] = {}
        done = 0
        while pending:
            reporter.update(done=done, running=int(min(len(pending), capacity)), failed=len(errors))
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=self.poll_s)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    results[i] = ray.get(ref)
                    done += 1
                except ray.exceptions.RayTaskError as exc:  # fn raised: its own exception
                    cause = getattr(exc, "cause", None) or exc
                    log.error(f"{labels[i]} failed: {_describe_error(cause)}")
                    errors[i] = cause
                except ray.exceptions.RayError as exc:  # the worker died more often than retries allow, ...
                    log.error(f"{labels[i]} failed: {_describe_error(exc)}")
                    errors[i] = exc
        reporter.update(done=done, running=0, failed=len(errors))
        _raise_failures(labels, errors)
        return results


# ------------------------------------------------------------------------------------------------ choice


def make_executor(
    kind: Literal["local", "pool", "ray"] = "local",
    *,
    address: str | None = None,
    gpus: str | Sequence[str] | None = None,
    retries: int = 3,
) -> LocalExecutor | PoolExecutor | RayExecutor:
    """The executor for `--executor KIND [--address ADDR] [--gpus 0,1]`.

    `gpus` selects the process pool (kind "local" or "pool"); with kind "ray" it is refused (the cluster assigns
    GPUs itself: `num_gpus` per task). `address` is only for Ray.

    Raises:
        AonetError: an unknown kind, a combination above, Ray missing or unreachable, a bad slot list.
    """
    if kind not in KINDS:
        raise AonetError(
            f"--executor {kind}: unknown executor; choose from local, ray (or --gpus for a pool)"
        )
    if address is not None and kind != "ray":
        raise AonetError(f"--address {address}: only for --executor ray")
    if kind == "ray":
        if gpus is not None:
            raise AonetError(
                "--gpus with --executor ray: Ray assigns the GPUs itself (one per training cell); drop --gpus "
                "(--gpus alone runs a process pool on this machine)"
            )
        return RayExecutor(address, retries=retries)
    if gpus is not None:
        return PoolExecutor(parse_slots(gpus), retries=retries)
    if kind == "pool":
        raise AonetError("--executor pool needs --gpus (e.g. --gpus 0,1,2,3 or --gpus cpu,cpu)")
    return LocalExecutor()


__all__ = [
    "Executor",
    "LocalExecutor",
    "PoolExecutor",
    "Progress",
    "RayExecutor",
    "Resources",
    "make_executor",
    "parse_slots",
    "require_ray",
]
