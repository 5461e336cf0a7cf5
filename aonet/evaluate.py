"""Score generated meshes against a dataset split and aggregate per category, in the layout of the paper tables.

`evaluate(meshes, data_root, split, out)` reads ``<meshes>/meshes/<synset>/<model>.off`` (ours or ONet's
`generate.py` output), scores each shape with `aonet.metrics.eval_mesh` against its ``points.npz`` and
``pointcloud.npz``, appends its row to ``per_shape.csv`` at once (so a rerun resumes after a kill), and at the end
writes ``summary.json`` and ``table.md`` from the whole file. A missing mesh, or one that cannot be used as it is
(unreadable, truncated, bad face indices, non-finite or out-of-range coordinates), counts as an empty prediction
(ONet's worst-case values) and is named in the summary; bad ground truth is an error naming the file, or skipped
and listed. `summarize` and `format_table` do the aggregation for any list of per-shape rows.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from aonet.errors import AonetError, Interrupted
from aonet.evalrows import ROW_FIELDS, RowLog, read_rows, write_rows
from aonet.fileio import atomic_write_json, atomic_write_text
from aonet.meshio import MESH_EXTENSIONS
from aonet.metrics import FSCORE_THRESHOLD, MAX_ABS_COORDINATE, coordinate_problem
from aonet.shards import batch_label, batches, part_dir, task_progress

if TYPE_CHECKING:
    import trimesh

    from aonet.executors import Executor

log = logging.getLogger(__name__)

__all__ = [
    "METRICS",
    "ROW_FIELDS",
    "evaluate",
    "find_mesh",
    "format_table",
    "read_rows",
    "summarize",
    "write_rows",
]

METRICS = ("iou", "chamfer_l1", "chamfer_l1_x10", "normal_consistency", "fscore")
"""Metrics aggregated by `summarize` (all per shape; means over shapes)."""


# --------------------------------------------------------------------------------------------- aggregation
def _bootstrap_means(values: np.ndarray, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(n_resamples,) means of `values` resampled with replacement (NaNs ignored)."""
    values = values[~np.isnan(values)]
    if len(values) == 0:
        return np.full(n_resamples, np.nan)
    index = rng.integers(len(values), size=(n_resamples, len(values)))
    return values[index].mean(axis=1)


def _estimate(point: float, resamples: np.ndarray | None, confidence: float) -> dict[str, Any]:
    out: dict[str, Any] = {"mean": point}
    if resamples is not None and not np.isnan(resamples).all():
        tail = 50.0 * (1.0 - confidence)
        lo, hi = np.nanpercentile(resamples, [tail, 100.0 - tail])
        out["ci"] = [float(lo), float(hi)]
    else:
        out["ci"] = None
    return out


def summarize(
    rows: list[dict[str, Any]],
    *,
    category_names: dict[str, str] | None = None,
    bootstrap: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    fscore_threshold: float = FSCORE_THRESHOLD,
) -> dict[str, Any]:
    """Per-category, mean-of-categories and instance means of per-shape metrics, with bootstrap intervals.

    Args:
        rows: one dict per shape with "synset", "model", the `METRICS` keys and optionally "empty" / "missing".
            Empty predictions are included with their worst-case values (never dropped).
        category_names: synset -> short name for display (default: `aonet.data.categories.NAMES`).
        bootstrap: resamples for the percentile confidence intervals (0 = none). A category's interval
            resamples its shapes; the "mean" row resamples within every category (stratified) and averages the
            category means; the instance mean resamples all shapes.
        confidence: interval coverage (0.95 = 95%).
        seed: resampling seed (deterministic summaries).
        fscore_threshold: recorded in the summary (the rows were computed with it).

    Returns:
        {"categories": {synset: {"name", "n", "empty", "missing", metric: {"mean", "ci"}}},
         "mean": {metric: {"mean", "ci"}} (unweighted mean of category means, ONet's "mean" row),
         "instance_mean": {metric: {"mean", "ci"}}, "n_shapes", "n_categories", "n_empty", "n_missing",
         "empty": ["synset/model", ...], "missing": [...], "unreadable": [...] (every bad prediction),
         "bad_predictions": {"synset/model": "<kind>: <detail>"}, "bad_prediction_kinds": {kind: count},
         "units": {...}, "confidence", "bootstrap"}.
    """
    if category_names is None:
        from aonet.data.categories import NAMES

        category_names = dict(NAMES)
    rng = np.random.default_rng(seed)
    by_category: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        by_category.setdefault(str(row["synset"]), []).append(row)
    categories: dict[str, Any] = {}
    category_resamples: dict[str, dict[str, np.ndarray]] = {}
    for synset in sorted(by_category):
        group = by_category[synset]
        entry: dict[str, Any] = {
            "name": category_names.get(synset, synset),
            "n": len(group),
            "empty": sum(bool(r.get("empty")) for r in group),
            "missing": sum(bool(r.get("missing")) for r in group),
        }
        category_resamples[synset] = {}
        for metric in METRICS:
            values = np.array([float(r[metric]) for r in group], dtype=np.float64)
            resamples = _bootstrap_means(values, bootstrap, rng) if bootstrap else None
            category_resamples[synset][metric] = resamples
            point = float(np.nanmean(values)) if (~np.isnan(values)).any() else float("nan")
            entry[metric] = _estimate(point, resamples, confidence)
        categories[synset] = entry
    mean_row: dict[str, Any] = {}
    instance_row: dict[str, Any] = {}
    for metric in METRICS:
        points = [categories[s][metric]["mean"] for s in categories]
        stacked = (
            np.stack([category_resamples[s][metric] for s in categories])
            if bootstrap and categories
            else None
        )
        mean_row[metric] = _estimate(
            float(np.nanmean(points)) if points else float("nan"),
            np.nanmean(stacked, axis=0) if stacked is not None else None,
            confidence,
        )
        values = np.array([float(r[metric]) for r in rows], dtype=np.float64)
        instance_row[metric] = _estimate(
            float(np.nanmean(values)) if len(values) and (~np.isnan(values)).any() else float("nan"),
            _bootstrap_means(values, bootstrap, rng) if bootstrap and len(values) else None,
            confidence,
        )
    bad = {f"{r['synset']}/{r['model']}": str(r["problem"]) for r in rows if r.get("problem")}
    kinds: dict[str, int] = {}
    for problem in bad.values():
        kinds[problem.split(":", 1)[0]] = kinds.get(problem.split(":", 1)[0], 0) + 1
    return {
        "categories": categories,
        "mean": mean_row,
        "instance_mean": instance_row,
        "n_shapes": len(rows),
        "n_categories": len(categories),
        "n_empty": sum(bool(r.get("empty")) for r in rows),
        "n_missing": sum(bool(r.get("missing")) for r in rows),
        "empty": [f"{r['synset']}/{r['model']}" for r in rows if r.get("empty")],
        "missing": [f"{r['synset']}/{r['model']}" for r in rows if r.get("missing")],
        "unreadable": [f"{r['synset']}/{r['model']}" for r in rows if r.get("unreadable")],
        "bad_predictions": bad,
        "bad_prediction_kinds": kinds,
        "confidence": confidence,
        "bootstrap": bootstrap,
        "units": {
            "iou": "volumetric IoU on the GT occupancy points",
            "chamfer_l1": "raw: mean nearest-neighbour Euclidean distance, normalised frame (longest bbox side 1)",
            "chamfer_l1_x10": "chamfer_l1 x 10: the unit of ONet's paper tables",
            "normal_consistency": "mean |cos| between nearest-neighbour normals",
            "fscore": f"F-score at d = {fscore_threshold:g} (1% of the unit cube side when 0.01)",
        },
    }


def _format_cell(estimate: dict[str, Any], digits: int) -> str:
    mean = estimate["mean"]
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    text = f"{mean:.{digits}f}"
    if estimate.get("ci"):
        lo, hi = estimate["ci"]
        text += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    return text


def format_table(summary: dict[str, Any], *, title: str | None = None) -> str:
    """Markdown table of a `summarize` result: one row per category, then "mean" and "instance mean".

    Columns: IoU, Chamfer-L1 x10 (ONet's table unit), Chamfer-L1 raw, NC, F@1%, shapes, empty; cells are
    "mean [low, high]" with the bootstrap interval.
    """
    header = [
        "category",
        "IoU ↑",
        "Chamfer-L1 ×10 ↓",
        "Chamfer-L1 raw ↓",
        "NC ↑",
        "F@1% ↑",
        "shapes",
        "empty",
    ]
    digits = {"iou": 3, "chamfer_l1_x10": 3, "chamfer_l1": 4, "normal_consistency": 3, "fscore": 3}
    order = ("iou", "chamfer_l1_x10", "chamfer_l1", "normal_consistency", "fscore")
    lines = []
    if title:
        lines += [f"## {title}", ""]
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for entry in summary["categories"].values():
        cells = [_format_cell(entry[m], digits[m]) for m in order]
        lines.append(f"| {entry['name']} | " + " | ".join(cells) + f" | {entry['n']} | {entry['empty']} |")
    for label, key in (("**mean**", "mean"), ("instance mean", "instance_mean")):
        cells = [_format_cell(summary[key][m], digits[m]) for m in order]
        lines.append(
            f"| {label} | " + " | ".join(cells) + f" | {summary['n_shapes']} | {summary['n_empty']} |"
        )
    confidence = int(round(100 * summary.get("confidence", 0.95)))
    cells = (f"mean [{confidence}% bootstrap interval, {summary['bootstrap']} resamples of shapes]"
             if summary.get("bootstrap") else "mean")  # fmt: skip
    lines += [
        "",
        f"Cells: {cells}. "
        '**mean** = unweighted mean of the category means (ONet\'s "mean" row; its interval resamples within '
        "each category); instance mean = mean over all shapes.",
        "Chamfer-L1 raw: mean nearest-neighbour Euclidean distance in the normalised frame (longest bounding-box "
        "side 1), ½(accuracy + completeness); ×10 is the unit of ONet's paper tables. "
        f"F@1%: {summary['units']['fscore']}.",
        f"Empty meshes (counted with IoU 0, Chamfer √3, NC −1, F 0): {summary['n_empty']}"
        + (f", of which missing files: {summary['n_missing']}" if summary.get("n_missing") else "")
        + (f", unreadable files: {len(summary['unreadable'])}" if summary.get("unreadable") else "")
        + (
            " (" + ", ".join(f"{k}: {n}" for k, n in sorted(summary["bad_prediction_kinds"].items())) + ")"
            if summary.get("bad_prediction_kinds")
            else ""
        )
        + ".",
    ]
    if summary.get("skipped_bad_gt"):
        lines.append(
            f"Shapes skipped for bad ground truth (--skip-bad-gt; not in any mean): "
            f"{len(summary['skipped_bad_gt'])}."
        )
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------------------- evaluation
def find_mesh(meshes_dir: str | os.PathLike, synset: str, model: str) -> Path | None:
    """The mesh file of one shape: <meshes_dir>/meshes/<synset>/<model>.<ext> or <meshes_dir>/<synset>/<model>.<ext>."""
    root = Path(meshes_dir)
    for base in (root / "meshes", root):
        for ext in MESH_EXTENSIONS:
            path = base / synset / f"{model}{ext}"
            if path.is_file():
                return path
    return None


def _load_prediction(path: Path, data: bytes) -> tuple[trimesh.Trimesh | None, str]:
    """(mesh or None, problem) of a predicted mesh file read strictly (`aonet.meshio.load_mesh`, coordinates
    bounded by `aonet.metrics.MAX_ABS_COORDINATE`): None for a mesh without faces (an empty prediction, no
    problem) and for a file that cannot be used as it is, whose problem is "<kind>: <detail>"."""
    from aonet.meshio import MeshFileError, load_mesh

    try:
        mesh = load_mesh(path, data, max_abs_coordinate=MAX_ABS_COORDINATE)
    except MeshFileError as exc:
        return None, f"{exc.kind}: {exc.detail}"
    return (mesh if len(mesh.faces) else None), ""


def check_options(n_samples: int, fscore_threshold: float) -> None:
    """Refuse settings that would give numbers without meaning (naming the `aonet eval` option).

    Raises:
        AonetError: n_samples < 1 (every mesh would score as empty) or fscore_threshold not a positive distance.
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise AonetError(
            f"--n-samples {n_samples}: must be an integer >= 1 (points sampled on each predicted mesh; "
            "ONet: 100000)"
        )
    if not (
        isinstance(fscore_threshold, (int, float, np.floating))
        and math.isfinite(fscore_threshold)
        and fscore_threshold > 0
    ):
        raise AonetError(
            f"--fscore-threshold {fscore_threshold}: must be a distance > 0 (default 0.01 = 1% of the "
            "unit cube side)"
        )


def _check_ground_truth(gt: dict[str, np.ndarray], model_dir: Path) -> None:
    """AonetError naming points.npz / pointcloud.npz when GT points, normals or the surface are unusable."""
    for name, key in (
        ("points.npz", "points"),
        ("pointcloud.npz", "pointcloud"),
        ("pointcloud.npz", "normals"),
    ):
        problem = coordinate_problem(gt[key])
        if problem:
            raise AonetError(f"{model_dir / name}: {key} has {problem}")
    if len(gt["pointcloud"]) == 0:
        raise AonetError(f"{model_dir / 'pointcloud.npz'}: no surface points")


def _read_prediction(path: Path | None) -> tuple[bytes | None, str, str]:
    """(bytes or None, SHA-1 ("" missing, "?" unreadable), problem ("" or "unreadable: ...")) of a mesh file."""
    if path is None:
        return None, "", ""
    try:
        data = path.read_bytes()
    except OSError as exc:
        return None, "?", f"unreadable: {exc.strerror or exc}"
    return data, hashlib.sha1(data).hexdigest(), ""


def evaluation_settings(
    data_root: str | os.PathLike, split: str, *, n_samples: int, seed: int, fscore_threshold: float
) -> dict[str, Any]:
    """What an evaluation's rows depend on, as `evaluate` records it in OUT/eval_settings.json (a rerun with other
    settings is refused unless it overwrites)."""
    return {
        "data": str(Path(data_root).resolve()),
        "split": split,
        "n_samples": int(n_samples),
        "seed": int(seed),
        "fscore_threshold": float(fscore_threshold),
    }


@dataclass(frozen=True)
class _ScoreJob:
    """What scoring one shape needs besides the shape (picklable: sent to executor tasks)."""

    meshes_dir: str
    data_root: str
    out: str
    settings: dict[str, Any]  # `evaluation_settings`
    n_samples: int
    seed: int
    fscore_threshold: float
    skip_bad_gt: bool


def _score_shape(
    job: _ScoreJob,
    synset: str,
    category: str,
    model: str,
    path: Path | None,
    data: bytes | None,
    digest: str,
    problem: str,
    t0: float,
) -> tuple[dict[str, Any] | None, str]:
    """(row, "") of one shape whose prediction was read (`_read_prediction`) at time t0, or (None, reason) when
    its ground truth is bad and `job.skip_bad_gt`.

    Raises:
        AonetError: bad ground truth, without `job.skip_bad_gt`.
    """
    from aonet.data import load_sample_dir
    from aonet.metrics import eval_mesh

    model_dir = Path(job.data_root) / synset / model
    try:
        gt = load_sample_dir(model_dir)
        _check_ground_truth(gt, model_dir)
    except (AonetError, FileNotFoundError) as exc:
        if not job.skip_bad_gt:
            raise AonetError(f"bad ground truth: {exc} (--skip-bad-gt skips and lists such shapes)") from exc
        return None, str(exc)
    mesh = None
    if data is not None:
        mesh, problem = _load_prediction(path, data)
    scores = eval_mesh(
        mesh,
        gt["pointcloud"],
        gt["normals"],
        gt["points"],
        gt["occupancies"],
        n_samples=job.n_samples,
        seed=job.seed,
        fscore_threshold=job.fscore_threshold,
        check_inputs=False,
    )  # fmt: skip  (checked above: _check_ground_truth, _load_prediction)
    return {
        "synset": synset, "category": category, "model": model,
        "missing": path is None, "unreadable": bool(problem), "problem": " ".join(problem.split())[:300],
        **scores, "vertices": 0 if mesh is None else len(mesh.vertices),
        "faces": 0 if mesh is None else len(mesh.faces), "seconds": time.perf_counter() - t0,
        "mesh_sha1": digest,
    }, ""  # fmt: skip


def _score_here(
    job: _ScoreJob,
    shapes: list[tuple[str, str]],
    category_names: dict[str, str],
    row_log: RowLog,
    rows: dict[tuple[str, str], dict[str, Any]],
    skipped: dict[str, str],
    progress: bool,
) -> int:
    """Score `shapes` one by one in this process, each row appended to `row_log` at once and put in `rows`
    (shapes with bad ground truth in `skipped`); a shape whose row is in `row_log` for the same mesh file is
    taken as it is. Returns how many were taken so (resumed)."""
    from tqdm import tqdm

    resumed, iou_sum = 0, 0.0
    bar = tqdm(shapes, desc="eval", unit="shape", disable=not progress, dynamic_ncols=True)
    for synset, model in bar:
        t0 = time.perf_counter()
        path = find_mesh(job.meshes_dir, synset, model)
        data, digest, problem = _read_prediction(path)
        previous = row_log.rows.get((synset, model))
        if previous is not None and previous.get("mesh_sha1") == digest:
            rows[(synset, model)] = previous  # scored before, the same mesh
            resumed += 1
            iou_sum += previous["iou"]
            continue
        category = category_names.get(synset, synset)
        row, reason = _score_shape(job, synset, category, model, path, data, digest, problem, t0)
        if row is None:
            skipped[f"{synset}/{model}"] = reason
            continue
        rows[(synset, model)] = row_log.append(row)
        iou_sum += rows[(synset, model)]["iou"]
        bar.set_postfix(iou=f"{iou_sum / len(rows):.3f}")
    return resumed


def _score_batch(task: tuple[_ScoreJob, int, list[tuple[str, str, str]]]) -> dict[str, Any]:
    """Executor task: score a batch of (synset, category, model), each row appended to the task's own
    OUT/.parts/<index>/per_shape.csv at once (a retried task resumes it).

    Returns:
        {"skipped": {"synset/model": reason}, "error": None or the bad-ground-truth message that stopped it}.
    """
    job, index, shapes = task
    skipped: dict[str, str] = {}
    with RowLog(part_dir(job.out, index), job.settings) as part:
        for synset, category, model in shapes:
            t0 = time.perf_counter()
            path = find_mesh(job.meshes_dir, synset, model)
            data, digest, problem = _read_prediction(path)
            previous = part.rows.get((synset, model))
            if previous is not None and previous.get("mesh_sha1") == digest:
                continue  # scored by an earlier attempt of this task
            try:
                row, reason = _score_shape(job, synset, category, model, path, data, digest, problem, t0)
            except AonetError as exc:  # returned, so that the driver raises it as a local run does
                return {"skipped": skipped, "error": str(exc)}
            if row is None:
                skipped[f"{synset}/{model}"] = reason
            else:
                part.append(row)
    return {"skipped": skipped, "error": None}


def _absorb_parts(
    out: Path,
    row_log: RowLog,
    settings: dict[str, Any],
    keep: set[tuple[str, str]],
    *,
    discard: bool = False,
) -> dict[tuple[str, str], dict[str, Any]]:
    """Move the rows that executor tasks left in OUT/.parts into `row_log` (appended, and in `row_log.rows`),
    those of shapes in `keep` only, then delete the parts. `discard`: delete them unread (an overwrite).

    Returns:
        the rows moved, by (synset, model).
    """
    root = part_dir(out)
    moved: dict[tuple[str, str], dict[str, Any]] = {}
    if not root.is_dir():
        return moved
    for folder in sorted(p for p in root.iterdir() if p.is_dir()) if not discard else ():
        try:
            with RowLog(folder, settings) as part:
                found = part.rows
        except AonetError as exc:  # other settings (an overwrite since), or corrupt: scored again
            log.warning(f"{folder}: discarded ({exc})")
            found = {}
        for key, row in found.items():
            if key in keep:
                moved[key] = row_log.rows[key] = row_log.append(row)
        shutil.rmtree(folder, ignore_errors=True)
    shutil.rmtree(root, ignore_errors=True)
    return moved


def _score_sharded(
    executor: Executor,
    job: _ScoreJob,
    shapes: list[tuple[str, str]],
    category_names: dict[str, str],
    row_log: RowLog,
    rows: dict[tuple[str, str], dict[str, Any]],
    skipped: dict[str, str],
    progress: bool,
) -> int:
    """`_score_here` with the executor's tasks (`_score_batch`) scoring batches of the shapes not resumed: their
    rows are moved into `row_log` and `rows` at the end (also when a task failed), bad ground truth into `skipped`
    (or raised, the first one in the order of a local run). Returns how many shapes were resumed."""
    from tqdm import tqdm

    from aonet.executors import Resources

    todo = []
    for synset, model in shapes:
        previous = row_log.rows.get((synset, model))
        if previous is not None:  # only these meshes are read here: the tasks read the others
            digest = _read_prediction(find_mesh(job.meshes_dir, synset, model))[1]
            if previous.get("mesh_sha1") == digest:
                rows[(synset, model)] = previous
                continue
        todo.append((synset, model))
    groups = batches([(synset, category_names.get(synset, synset), model) for synset, model in todo])
    labels = [batch_label(group, lambda shape: f"{shape[0]}/{shape[2]}") for group in groups]
    bar = tqdm(total=len(groups), desc=f"eval ({executor.name})", unit="task", disable=not progress,
               dynamic_ncols=True)  # fmt: skip
    try:
        results = executor.map(_score_batch, [(job, i, group) for i, group in enumerate(groups)],
                               resources=Resources(cpus=1), labels=labels,
                               on_progress=task_progress(bar)) if groups else []  # fmt: skip
    finally:
        bar.close()
        moved = _absorb_parts(Path(job.out), row_log, job.settings, set(todo))  # also when some task failed
    for result in results:
        if result["error"]:
            raise AonetError(result["error"])
        skipped.update(result["skipped"])
    lost = [f"{s}/{m}" for s, m in todo if (s, m) not in moved and f"{s}/{m}" not in skipped]
    if lost:  # e.g. a part that could not be read back (its warning above): never a summary missing shapes
        raise AonetError(
            f"{len(lost)} shapes scored by no task (e.g. {lost[0]}); rerun the same command to score them"
        )
    rows.update(moved)
    return len(shapes) - len(todo)


def evaluate(
    meshes_dir: str | os.PathLike,
    data_root: str | os.PathLike,
    split: str = "test",
    out_dir: str | os.PathLike = "evaluation",
    *,
    categories: list[str] | str | None = None,
    n_samples: int = 100_000,
    seed: int = 0,
    fscore_threshold: float = FSCORE_THRESHOLD,
    bootstrap: int = 1000,
    limit: int | None = None,
    overwrite: bool = False,
    skip_bad_gt: bool = False,
    progress: bool = True,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """Score the meshes of a split into `out_dir`: per_shape.csv (row by row), then summary.json and table.md.

    Resumable: each shape's row is appended to per_shape.csv (flushed) as soon as it is scored, so a rerun of the
    same command after a kill scores only the remaining shapes (and any whose mesh file changed since, by its
    SHA-1); the summary is made from the whole file and equals an uninterrupted run's. The settings that change
    the numbers (data, split, n_samples, seed, fscore_threshold) are recorded in eval_settings.json, and a rerun
    with other ones is refused rather than mixing rows (`overwrite` starts over). Every shape uses the same
    sampling seed, so a row does not depend on which shapes were scored before it.

    Args:
        meshes_dir: folder holding ``meshes/<synset>/<model>.off`` (or the ``meshes`` folder itself); ONet's
            `generate.py` output works as is. Meshes must be in the data's normalised object frame.
        data_root: dataset in ONet's layout (``points.npz`` and ``pointcloud.npz`` per shape).
        split: which ``<split>.lst`` lists the shapes to score.
        out_dir: output folder (created, and checked writable, before the first shape).
        categories: names or synsets to restrict to (default: all categories of the dataset).
        n_samples: points sampled on each predicted mesh, >= 1 (ONet: 100,000); seed: sampling seed.
        fscore_threshold: F-score distance, > 0 (default 0.01: 1% of the unit cube side).
        bootstrap: resamples for the confidence intervals.
        limit: only the first `limit` shapes of each category (match `generate(limit=...)`).
        overwrite: discard the rows already in `out_dir` and score everything again.
        skip_bad_gt: skip shapes whose ground truth is missing, corrupt or non-finite (listed in the summary under
            "skipped_bad_gt", in no mean) instead of stopping with an error.
        progress: show a progress bar.
        executor: where the shapes are scored (`aonet.executors`): None or a "local" one: here, one by one; another
            (Ray): batches of shapes as tasks (`aonet.shards`) on a shared filesystem, each appending its rows to
            OUT/.parts/<task>/per_shape.csv, merged here into one per_shape.csv in the order of a local run. Rows,
            summary.json and table.md equal a local run's but for the timings ("seconds", "seconds_per_shape");
            the tasks get the paths made absolute, so messages naming a file name it so.

    Returns:
        the `summarize` dict, plus "meshes", "data", "split", "n_samples", "skipped_bad_gt" ({"synset/model":
        reason}), "n_skipped_bad_gt" and "seconds_per_shape" (the mean of the rows' times, the only entry that
        differs between a resumed and an uninterrupted run).

    Raises:
        AonetError: bad options, bad ground truth (without `skip_bad_gt`), rows in `out_dir` from other settings.
        OSError: `out_dir` cannot be created or written (raised before any shape is scored).
        Interrupted: on Ctrl-C, after the rows scored so far were saved (rerun to resume).
    """
    from aonet.data import ShapeNetDataset

    check_options(n_samples, fscore_threshold)
    if not Path(meshes_dir).is_dir():
        raise FileNotFoundError(f"{meshes_dir}: no such meshes folder")
    dataset = ShapeNetDataset(data_root, split, categories, n_points=1, random_view=False)
    shapes = [dataset.models[i] for i in dataset.first_per_category(limit)]
    if not shapes:
        raise AonetError(f"{data_root}: split {split!r} has no shapes")
    settings = evaluation_settings(
        data_root, split, n_samples=n_samples, seed=seed, fscore_threshold=fscore_threshold
    )
    out = Path(out_dir)
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    skipped: dict[str, str] = {}
    with RowLog(out, settings, overwrite=overwrite) as row_log:
        selected = set(shapes)
        foreign = [f"{s}/{m}" for s, m in row_log.rows if (s, m) not in selected]
        if foreign:
            raise AonetError(
                f"{row_log.csv_path}: has {len(foreign)} shapes outside this selection (e.g. {foreign[0]}); "
                "rerun with the same --categories / --limit / --split to resume, pass --overwrite to "
                "start over, or choose another --out"
            )
        _absorb_parts(out, row_log, settings, selected, discard=overwrite)  # left by a killed sharded run
        here = executor is None or executor.name == "local"
        paths = [
            str(p if here else Path(p).absolute()) for p in (meshes_dir, data_root, out)
        ]  # tasks: any cwd
        job = _ScoreJob(*paths, settings, n_samples, seed, fscore_threshold, skip_bad_gt)
        try:
            if here:
                resumed = _score_here(job, shapes, dataset.category_names, row_log, rows, skipped, progress)
            else:
                resumed = _score_sharded(executor, job, shapes, dataset.category_names, row_log, rows, skipped,
                                         progress)  # fmt: skip
        except KeyboardInterrupt:
            raise Interrupted(
                f"eval interrupted: {len(rows)} of {len(shapes)} shapes are in {row_log.csv_path}; "
                "rerun the same command to score the rest"
            ) from None
        final = [rows[key] for key in shapes if key in rows]  # the order of an uninterrupted run
        row_log.finish(final)
    if resumed:
        log.info(f"resumed: {resumed} of {len(shapes)} shapes were already scored in {out}")

    summary = summarize(
        final,
        category_names=dataset.category_names,
        bootstrap=bootstrap,
        seed=seed,
        fscore_threshold=fscore_threshold,
    )
    summary.update({
        "meshes": str(meshes_dir), "data": str(data_root), "split": split, "n_samples": n_samples,
        "skipped_bad_gt": skipped, "n_skipped_bad_gt": len(skipped),
        "seconds_per_shape": float(np.mean([r["seconds"] for r in final])) if final else float("nan"),
    })  # fmt: skip
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "table.md", format_table(summary, title=f"{Path(meshes_dir).name} on {split}"))
    return summary
