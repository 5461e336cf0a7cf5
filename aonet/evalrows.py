"""per_shape.csv as a resumable log: one row per scored shape, appended and flushed as soon as it is scored.

Floats are written with Python's shortest round-trip repr, so the rows read back are the numbers that were
computed and a summary made from the file equals one made from memory. The settings that change a row's numbers
are kept beside it in eval_settings.json; a rerun with other settings is refused instead of mixing rows. A last
line torn by a kill is dropped (and its shape scored again); any other malformed line is an error.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from aonet.errors import AonetError
from aonet.fileio import atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

CSV_NAME = "per_shape.csv"
SETTINGS_NAME = "eval_settings.json"

ROW_FIELDS = (
    "synset", "category", "model", "empty", "missing", "unreadable", "problem", "iou", "chamfer_l1",
    "chamfer_l1_x10", "normal_consistency", "fscore", "precision", "recall", "accuracy", "completeness",
    "vertices", "faces", "seconds", "mesh_sha1",
)  # fmt: skip
"""Columns of per_shape.csv. problem: "" or "<kind>: <detail>" for a bad prediction (scored as empty);
mesh_sha1: SHA-1 of the mesh file's bytes ("" when missing, "?" when it could not be read), so that a rerun
scores again a mesh that changed since."""

FLOAT_FIELDS = ("iou", "chamfer_l1", "chamfer_l1_x10", "normal_consistency", "fscore", "precision", "recall",
                "accuracy", "completeness", "seconds")  # fmt: skip
FLAG_FIELDS = ("empty", "missing", "unreadable")

FSYNC_SECONDS = 1.0
"""Rows are flushed to the OS after each shape (a killed process loses none) and fsynced at most this often
(a machine crash loses at most this much work)."""


def _cell(value: Any) -> str:
    if isinstance(value, (float, np.floating)):
        return repr(float(value))  # shortest string that reads back as the same float
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    return str(value)


def format_row(row: dict[str, Any]) -> dict[str, str]:
    """A row -> the strings written to per_shape.csv (floats exactly, as their shortest repr)."""
    return {k: _cell(row.get(k, "")) for k in ROW_FIELDS}


def parse_row(raw: dict[str, Any], where: str = CSV_NAME) -> dict[str, Any]:
    """A per_shape.csv row -> metrics as floats, flags as bools (other columns as strings).

    Raises:
        AonetError naming `where` for a row with missing or extra fields or a metric that is not a number.
    """
    if None in raw or any(raw.get(k) is None for k in ROW_FIELDS if k in raw):
        raise AonetError(f"{where}: malformed row (expected {len(ROW_FIELDS)} fields)")
    row: dict[str, Any] = dict(raw)
    for key in FLOAT_FIELDS:
        if key in row:
            try:
                row[key] = float(row[key])
            except ValueError:
                raise AonetError(f"{where}: {key} is {row[key]!r}, not a number") from None
    for key in FLAG_FIELDS:
        if key in row:
            row[key] = row[key] == "True"
    return row


def write_rows(rows: list[dict[str, Any]], path: str | os.PathLike) -> None:
    """Per-shape rows -> CSV with `ROW_FIELDS` columns, atomically (floats as their shortest exact repr)."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=ROW_FIELDS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(format_row(row))
    atomic_write_text(path, text.getvalue())


def read_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """per_shape.csv -> rows for `summarize` (metrics as floats, flags as bools)."""
    with Path(path).open(newline="", encoding="utf-8") as f:
        return [parse_row(raw, f"{path}, line {i + 2}") for i, raw in enumerate(csv.DictReader(f))]


def _lock(f: Any, path: Path) -> None:
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; concurrent runs into one folder are the user's to avoid
        return
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise AonetError(
            f"{path}: another `aonet eval` is writing this folder; wait for it or choose another --out"
        ) from None


class RowLog:
    """The output folder of one evaluation: per_shape.csv opened for appending, with the rows already in it.

    Args:
        out_dir: the folder (created; its parents too).
        settings: what the rows' numbers depend on (JSON-serialisable); must equal the recorded ones to resume.
        overwrite: discard what is there and start over.

    Raises:
        OSError (with the path) when the folder cannot be created or written, or is a file;
        AonetError when per_shape.csv was written with other settings, by something else, or is corrupt.
    """

    def __init__(self, out_dir: str | os.PathLike, settings: dict[str, Any], *, overwrite: bool = False):
        import errno

        self.dir = Path(out_dir)
        if self.dir.exists() and not self.dir.is_dir():
            raise NotADirectoryError(
                errno.ENOTDIR, "exists and is not a folder (--out must be a folder)", str(self.dir)
            )
        self.dir.mkdir(parents=True, exist_ok=True)
        self.csv_path, self.settings_path = self.dir / CSV_NAME, self.dir / SETTINGS_NAME
        self.rows: dict[tuple[str, str], dict[str, Any]] = {}
        """Rows already in the file, by (synset, model) (the last one of a shape scored twice)."""
        resume = (
            not overwrite and self.csv_path.is_file() and self.csv_path.stat().st_size > 0
        )  # empty: killed at once
        if resume:
            self._check_settings(settings)
        self._file = self.csv_path.open(
            "a+", newline="", encoding="utf-8"
        )  # "w" would truncate before the lock
        try:
            _lock(self._file, self.csv_path)
            if resume:
                self._read_existing()
            else:
                self._file.truncate(0)
                atomic_write_json(self.settings_path, settings)
                self._file.write(",".join(ROW_FIELDS) + "\n")
                self._sync()
        except BaseException:
            self._file.close()
            raise
        self._writer = csv.DictWriter(self._file, fieldnames=ROW_FIELDS, lineterminator="\n")
        self._last_sync = time.monotonic()

    def _check_settings(self, settings: dict[str, Any]) -> None:
        hint = (
            "rerun with the same settings to resume, pass --overwrite to score everything again, "
            "or choose another --out"
        )
        try:
            recorded = json.loads(self.settings_path.read_text())
        except FileNotFoundError:
            raise AonetError(
                f"{self.csv_path}: exists without {SETTINGS_NAME} (written by an older aonet or another "
                "tool), so its rows cannot be checked: pass --overwrite to score again, or choose "
                "another --out"
            ) from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise AonetError(f"{self.settings_path}: corrupt ({exc}); {hint}") from None
        differ = [k for k in sorted(set(recorded) | set(settings)) if recorded.get(k) != settings.get(k)]
        if differ:
            was = ", ".join(f"{k}={recorded.get(k)!r}" for k in differ)
            now = ", ".join(f"{k}={settings.get(k)!r}" for k in differ)
            raise AonetError(f"{self.dir}: its rows were scored with {was}, this run asks {now}; {hint}")

    def _read_existing(self) -> None:
        self._file.seek(0)
        text = self._file.read()
        complete = text[: text.rfind("\n") + 1]
        if complete != text:  # a kill during a write: the partial row is dropped and its shape scored again
            log.warning(f"{self.csv_path}: dropped a partial last line (an interrupted write)")
            self._file.truncate(len(complete.encode()))
            self._sync()
        self._file.seek(0, os.SEEK_END)
        if not complete:  # killed before the header was complete
            self._file.write(",".join(ROW_FIELDS) + "\n")
            self._sync()
            return
        reader = csv.DictReader(io.StringIO(complete))
        if tuple(reader.fieldnames or ()) != ROW_FIELDS:
            raise AonetError(
                f"{self.csv_path}: unexpected columns (written by another version or tool); pass "
                "--overwrite to score again, or choose another --out"
            )
        for i, raw in enumerate(reader):
            row = parse_row(raw, f"{self.csv_path}, line {i + 2}")
            self.rows[(row["synset"], row["model"])] = row

    def _sync(self) -> None:
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:  # write errors (disk full) name no file: name it
            raise OSError(exc.errno, exc.strerror or str(exc), str(self.csv_path)) from exc
        self._last_sync = time.monotonic()

    def append(self, row: dict[str, Any]) -> dict[str, Any]:
        """Write one row now (flushed; fsynced at most every `FSYNC_SECONDS`); returns it as it reads back."""
        cells = format_row(row)
        try:
            self._writer.writerow(cells)
            self._file.flush()
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror or str(exc), str(self.csv_path)) from exc
        if time.monotonic() - self._last_sync >= FSYNC_SECONDS:
            self._sync()
        return parse_row(cells)

    def close(self) -> None:
        if not self._file.closed:
            self._sync()
            self._file.close()

    def finish(self, rows: list[dict[str, Any]]) -> None:
        """Close the log and rewrite per_shape.csv atomically with exactly `rows`, in their order."""
        self.close()
        write_rows(rows, self.csv_path)

    def __enter__(self) -> RowLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
