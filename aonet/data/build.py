"""Mesh folder -> ONet's preprocessed ShapeNet layout, pip-only.

The layout is ONet's released data (read by im2mesh `data/core.py` and `data/fields.py`).

Per shape: normalise (bbox centre to the origin, longest extent to 1), write ``model.off``; ``points.npz``
(uniform points in [-0.55, 0.55]^3 labelled by a fast-winding-number inside test, which is right for open and
self-intersecting meshes); ``pointcloud.npz`` (area-weighted surface samples with face normals);
``img_choy2016/`` (Choy-style renders + ``cameras.npz``, whose world_mat acts on the input mesh's frame as in
ONet's release; see `write_shape`). Each shape folder is built in a temporary folder and
renamed into place, so an interrupted run resumes by skipping the folders that exist; ``shard=(i, n)`` takes
every n-th shape so a cluster can split a collection by hand, and an executor (`aonet.executors`, e.g. Ray) sends
the shapes out as batched tasks into a folder every worker sees. Bad meshes are reported in the summary, never
fatal.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import time
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import trimesh
from PIL import Image

from aonet.data.categories import NAMES, SYNSETS, resolve_category
from aonet.data.render import IMAGE_DIR, Renderer, choy_cameras, input_frame_world_mat
from aonet.data.splits import format_split_list
from aonet.errors import AonetError
from aonet.fileio import atomic_write_text
from aonet.geometry import inside, normalize_mesh, sample_surface
from aonet.meshio import MESH_EXTENSIONS, MeshFileError, load_mesh

if TYPE_CHECKING:
    from aonet.executors import Executor

#: preferred file names when a model folder holds several meshes (ShapeNetCore v2, v1)
_PREFERRED_NAMES = ("model_normalized", "model")


class MeshError(AonetError):
    """A mesh that cannot be built: unreadable, empty, zero-area, non-finite. The message is the reason."""


@dataclass(frozen=True)
class BuildSettings:
    """What to write per shape.

    Attributes:
        n_points: uniform occupancy points in the padded box (ONet: 100000).
        n_surface: surface samples with normals (ONet: 100000).
        n_views: rendered views (Choy: 24).
        img_size: image width = height in pixels (Choy: 137).
        padding: the box is [-(1 + padding) / 2, (1 + padding) / 2]^3 (ONet: 0.1, i.e. [-0.55, 0.55]^3).
        supersample: rays per pixel along each axis when rendering (anti-aliasing).
        seed: base seed; each shape's randomness comes from (seed, category, model id).
        up: the input meshes' up axis; "z" meshes are rotated so that +z becomes +y (ShapeNet's up).
    """

    n_points: int = 100_000
    n_surface: int = 100_000
    n_views: int = 24
    img_size: int = 137
    padding: float = 0.1
    supersample: int = 2
    seed: int = 0
    up: Literal["y", "z"] = "y"


@dataclass
class BuildSummary:
    """Outcome of one build run (this shard only).

    Attributes:
        out: dataset root. total: shapes in this shard. built: shapes built now. skipped: shapes already built
        (resumed). failed: (source, reason) per failed shape. ignored: (path, reason) per entry of the mesh
        folder that is not a mesh (e.g. a folder named x.obj with no mesh inside). seconds: wall time of the
        run. shape_seconds: build time of each shape attempted (in its worker process).
    """

    out: Path
    total: int = 0
    built: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    ignored: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    shape_seconds: list[float] = field(default_factory=list)

    def report(self) -> str:
        """A human-readable multi-line summary naming every failed mesh and why."""
        lines = [
            f"built {self.built}, already done {self.skipped}, failed {len(self.failed)} of {self.total} shapes "
            f"in {self.seconds:.1f} s -> {self.out}"
        ]
        lines += [f"  FAILED {source}: {reason}" for source, reason in self.failed]
        if self.ignored:
            lines.append(f"ignored {len(self.ignored)} entries of the mesh folder that are not meshes:")
            lines += [f"  IGNORED {path}: {reason}" for path, reason in self.ignored[:20]]
            if len(self.ignored) > 20:
                lines.append(f"  ... and {len(self.ignored) - 20} more")
        return "\n".join(lines)


@dataclass(frozen=True)
class _Job:
    category: str  # folder name under the root (a synset id when the category is known)
    model: str  # model id (folder name)
    source: str  # mesh path, or "synthetic:<name>:<index>"

    @property
    def label(self) -> str:
        return self.source if not self.source.startswith("synthetic:") else f"{self.category}/{self.model}"


# --------------------------------------------------------------------------------------------------- meshes
def check_mesh(mesh: trimesh.Trimesh) -> None:
    """Raise MeshError unless `mesh` has faces, finite vertices and a positive surface area."""
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"empty ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces)")
    vertices = np.asarray(mesh.vertices)
    if not np.isfinite(vertices).all():
        raise MeshError(
            f"non-finite vertex coordinates ({int((~np.isfinite(vertices)).any(axis=1).sum())} vertices)"
        )
    extent = float(np.ptp(vertices[np.unique(mesh.faces)], axis=0).max())
    if extent <= 0 or not mesh.area > 1e-12 * extent**2:
        raise MeshError(f"zero surface area (area {mesh.area:.3g}, extent {extent:.3g})")


# --------------------------------------------------------------------------------------------------- one shape
def _shape_rngs(settings: BuildSettings, category: str, model: str) -> list[np.random.Generator]:
    """Independent streams (points, surface, cameras) from (seed, category/model)."""
    key = zlib.crc32(f"{category}/{model}".encode())
    return [np.random.default_rng(s) for s in np.random.SeedSequence([settings.seed, key]).spawn(3)]


def write_shape(
    mesh: trimesh.Trimesh, out_dir: Path, settings: BuildSettings, rngs: Sequence[np.random.Generator]
) -> None:
    """Normalise `mesh` (in place) and write one ONet sample folder into `out_dir` (which must exist).

    Files: model.off, points.npz {points (P,3) f16, occupancies packbits uint8 (ceil(P/8),), loc (3,) f32,
    scale () f32}, pointcloud.npz {points (S,3) f16, normals (S,3) f16, loc, scale}, img_choy2016/{000..}.jpg
    and cameras.npz {camera_mat_i (3,3), world_mat_i (3,4)} float64 (convention: `aonet.data.render`).

    As in ONet's release, world_mat = [R | t] (R a rotation) acts on the *input* frame of the mesh (after the
    up-axis rotation), not on the normalised frame of points.npz; `normalized_world_mat(world_mat, loc, scale)`
    gives the camera for normalised points, and is what `ShapeNetDataset(with_camera=True)` returns.
    """
    rng_points, rng_surface, rng_cameras = rngs
    mesh, loc, scale = normalize_mesh(mesh)
    mesh.export(out_dir / "model.off")

    half = (1.0 + settings.padding) / 2.0
    points = rng_points.uniform(-half, half, (settings.n_points, 3)).astype(np.float16)
    # ground truth: the labels of the stored (rounded) points, in float64, every point tested (no grid shortcut)
    occ = inside(mesh.vertices, mesh.faces, points.astype(np.float64), dtype="float64", fast=False)
    transform = {"loc": loc.astype(np.float32), "scale": np.float32(scale)}  # stored, float32
    np.savez(out_dir / "points.npz", points=points, occupancies=np.packbits(occ), **transform)

    surface, normals = sample_surface(mesh, settings.n_surface, seed=rng_surface)
    np.savez(
        out_dir / "pointcloud.npz",
        points=surface.astype(np.float16),
        normals=normals.astype(np.float16),
        **transform,
    )

    image_dir = out_dir / IMAGE_DIR
    image_dir.mkdir()
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    camera_mats, world_mats = choy_cameras(settings.n_views, radius, rng_cameras, img_size=settings.img_size)
    renderer = Renderer(mesh, supersample=settings.supersample)
    cameras = {}
    for i, (k, rt) in enumerate(zip(camera_mats, world_mats, strict=True)):
        Image.fromarray(renderer.render(k, rt, settings.img_size)).save(
            image_dir / f"{i:03d}.jpg", quality=95
        )
        cameras[f"camera_mat_{i}"] = k
        cameras[f"world_mat_{i}"] = input_frame_world_mat(rt, transform["loc"], float(transform["scale"]))
    np.savez(image_dir / "cameras.npz", **cameras)


def _make_mesh(job: _Job, settings: BuildSettings) -> trimesh.Trimesh:
    if job.source.startswith("synthetic:"):
        from aonet.data.synthetic import generate_shape

        _, name, index = job.source.split(":")
        mesh = generate_shape(name, int(index), seed=settings.seed)
    else:
        mesh = load_mesh(job.source, up=settings.up)
    check_mesh(mesh)
    return mesh


def _build_job(args: tuple[_Job, Path, BuildSettings]) -> tuple[_Job, str | None, float]:
    """Worker: build one shape atomically. Returns (job, failure reason or None, seconds)."""
    job, out, settings = args
    start = time.perf_counter()
    final = out / job.category / job.model
    tmp = out / job.category / f".tmp-{job.model}-{os.getpid()}"
    try:
        mesh = _make_mesh(job, settings)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        write_shape(mesh, tmp, settings, _shape_rngs(settings, job.category, job.model))
        if final.exists():  # built meanwhile by another run: keep that one
            shutil.rmtree(tmp)
        else:
            os.replace(tmp, final)
        return job, None, time.perf_counter() - start
    except Exception as exc:  # one bad mesh must never stop the run
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, MeshFileError):
            reason = exc.reason  # the summary names the file
        else:
            reason = str(exc) if isinstance(exc, MeshError) else f"{type(exc).__name__}: {exc}"
        return job, reason, time.perf_counter() - start


# --------------------------------------------------------------------------------------------------- collections
def _category_id(folder_name: str) -> str:
    """Folder name -> category folder in the output: a synset id for the 13 known names, else unchanged."""
    try:
        return resolve_category(folder_name)
    except AonetError:
        return folder_name


def _is_mesh(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in MESH_EXTENSIONS


def _pick_mesh(model_dir: Path) -> Path | None:
    """The mesh file of a model folder: model_normalized.* / model.* first, else the first in sorted order."""
    found = sorted(p for p in model_dir.rglob("*") if _is_mesh(p))
    for name in _PREFERRED_NAMES:
        for p in found:
            if p.stem == name:
                return p
    return found[0] if found else None


def _not_a_mesh(path: Path) -> str:
    """Why a non-hidden entry of a mesh folder is not taken as a model."""
    if path.is_dir():
        kind = "a folder named like a mesh file" if path.suffix.lower() in MESH_EXTENSIONS else "a folder"
        return f"{kind}, with no mesh file ({', '.join(MESH_EXTENSIONS)}) inside"
    return f"not a mesh file ({', '.join(MESH_EXTENSIONS)})"


def _collect_folder(
    source: Path, category: str | None, skip: list[tuple[str, str]]
) -> list[tuple[str, str, Path]]:
    """`collect_meshes` for a folder: loose mesh files go to `category` (default: the folder's name), each
    subfolder is a category (`_collect_category`); other entries are appended to `skip`."""
    entries: list[tuple[str, str, Path]] = []
    loose = category or source.name
    for entry in sorted(source.iterdir()):
        if _is_mesh(entry):
            entries.append((_category_id(loose), entry.stem, entry))
        elif entry.name.startswith("."):
            continue
        elif entry.is_dir():
            entries += _collect_category(entry, skip)
        else:
            skip.append((str(entry), _not_a_mesh(entry)))
    return entries


def _collect_category(folder: Path, skip: list[tuple[str, str]]) -> list[tuple[str, str, Path]]:
    """The models of one category folder: its mesh files (named by stem) and model subfolders (named by the
    subfolder, mesh found by `_pick_mesh`); other entries, or an empty folder, are appended to `skip`."""
    cat = _category_id(folder.name)
    items = [item for item in sorted(folder.iterdir()) if not item.name.startswith(".")]
    if not items:
        skip.append((str(folder), _not_a_mesh(folder)))
    entries: list[tuple[str, str, Path]] = []
    for item in items:
        if _is_mesh(item):
            entries.append((cat, item.stem, item))
        elif item.is_dir() and (mesh := _pick_mesh(item)):
            entries.append((cat, item.name, mesh))
        else:
            skip.append((str(item), _not_a_mesh(item)))
    return entries


def _collect_list(source: Path, category: str | None) -> list[tuple[str, str, Path]]:
    """`collect_meshes` for a list file: ``PATH`` or ``CATEGORY<TAB>PATH`` per line, '#' comments."""
    entries: list[tuple[str, str, Path]] = []
    for lineno, line in enumerate(source.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cat, _, path = line.rpartition("\t")
        path = Path(path.strip())
        if not path.is_absolute():
            path = source.parent / path
        if path.suffix.lower() not in MESH_EXTENSIONS:
            raise AonetError(f"{source}:{lineno}: {path} is not a mesh file ({', '.join(MESH_EXTENSIONS)})")
        cat = cat.strip() or category or "meshes"
        entries.append((_category_id(cat), path.stem, path))
    return entries


def _check_unique(entries: list[tuple[str, str, Path]]) -> None:
    """Refuse a (category, model id) that two meshes would both be built into."""
    seen: dict[tuple[str, str], Path] = {}
    for cat, model, path in entries:
        if (cat, model) in seen:
            raise AonetError(f"model id {cat}/{model} used twice: {seen[cat, model]} and {path}")
        seen[cat, model] = path


def collect_meshes(
    source: str | os.PathLike, category: str | None = None, ignored: list[tuple[str, str]] | None = None
) -> list[tuple[str, str, Path]]:
    """List the (category id, model id, mesh path) of a mesh collection.

    `source` is either a folder or a list file:
    - folder: each subfolder is a category (known names like "chair" map to their synset id; other names are
      kept). Inside a category, a mesh file is a model named by its stem, and a subfolder is a model named by
      the subfolder (its mesh found recursively: ShapeNetCore's ``<id>/models/model_normalized.obj``).
      Mesh files directly in `source` go to `category` (default: the folder's name). Other entries (not
      hidden) are appended to `ignored` as (path, reason), e.g. a folder named x.obj with no mesh inside.
    - list file (any other file): one mesh per line, ``PATH`` or ``CATEGORY<TAB>PATH``; relative paths are
      relative to the list file; the model id is the file stem; lines starting with '#' are ignored.

    Raises:
        FileNotFoundError: `source` does not exist. AonetError: nothing found, or a model id used twice.
    """
    source = Path(source)
    if not source.exists():
        raise FileNotFoundError(f"{source}: no such mesh folder or list file")
    skip = ignored if ignored is not None else []
    entries = _collect_folder(source, category, skip) if source.is_dir() else _collect_list(source, category)
    if not entries:
        extra = (
            f"; ignored {', '.join(f'{p} ({why})' for p, why in skip[:3])}"
            if source.is_dir() and skip
            else ""
        )
        raise AonetError(f"{source}: no mesh files ({', '.join(MESH_EXTENSIONS)}) found{extra}")
    _check_unique(entries)
    return entries


def split_models(
    models: Iterable[str], seed: int, fractions: Sequence[float] = (0.7, 0.1, 0.2)
) -> dict[str, list[str]]:
    """Seeded split of model ids into train/val/test.

    The assignment depends only on the set of ids and the seed (sorted, then shuffled), so every shard of a
    run computes the same split. With 3 or more models each split with a positive fraction gets at least one.

    Returns:
        {"train": [...], "val": [...], "test": [...]} sorted ids.
    """
    models = sorted(set(models))
    if len(fractions) != 3 or min(fractions) < 0 or sum(fractions) <= 0:
        raise AonetError(f"split fractions must be three non-negative numbers, got {tuple(fractions)}")
    order = np.random.default_rng([seed, 0x5EED]).permutation(len(models))
    n = len(models)
    total = float(sum(fractions))
    n_val = round(fractions[1] / total * n)
    n_test = round(fractions[2] / total * n)
    if n >= 3:
        n_val = max(n_val, 1) if fractions[1] > 0 else 0
        n_test = max(n_test, 1) if fractions[2] > 0 else 0
    n_train = max(n - n_val - n_test, 0)
    picked = [models[i] for i in order]
    return {
        "train": sorted(picked[:n_train]),
        "val": sorted(picked[n_train : n_train + n_val]),
        "test": sorted(picked[n_train + n_val :]),
    }


def _update_metadata(out: Path, names: dict[str, str]) -> None:
    """Merge {category folder: name} into <out>/metadata.yaml ({id: {id, name}}, ONet's format)."""
    import yaml

    path = out / "metadata.yaml"
    meta = {}
    if path.exists():
        meta = yaml.safe_load(path.read_text()) or {}
    for cat, name in names.items():
        meta.setdefault(cat, {"id": cat, "name": name})
    atomic_write_text(path, yaml.safe_dump(meta, sort_keys=True))


def _write_splits(out: Path, jobs: Sequence[_Job], seed: int, fractions: Sequence[float]) -> None:
    """Write <cat>/{train,val,test}.lst for every category of `jobs`, listing only shapes built so far."""
    by_cat: dict[str, list[str]] = {}
    for job in jobs:
        by_cat.setdefault(job.category, []).append(job.model)
    for cat, models in by_cat.items():
        folder = out / cat
        folder.mkdir(parents=True, exist_ok=True)
        for split, ids in split_models(models, seed, fractions).items():
            done = [m for m in ids if (folder / m).is_dir()]
            atomic_write_text(
                folder / f"{split}.lst", format_split_list(done)
            )  # ONet-parsable: no final newline


def parse_shard(text: str) -> tuple[int, int]:
    """ "i/n" -> (i, n) with 0 <= i < n; raises AonetError otherwise."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise AonetError(f"--shard must look like i/n (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise AonetError(f"--shard {text}: need 0 <= i < n")
    return i, n


def run_jobs(
    jobs: Sequence[_Job],
    out: str | os.PathLike,
    settings: BuildSettings,
    *,
    names: dict[str, str],
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    splits: Sequence[float] = (0.7, 0.1, 0.2),
    progress: bool = True,
    executor: Executor | None = None,
) -> BuildSummary:
    """Build this shard's unfinished jobs with `workers` processes, or as batches of `executor` tasks, then rewrite
    metadata and split lists."""
    from tqdm import tqdm

    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _update_metadata(out, names)
    index, count = shard
    mine = sorted(jobs, key=lambda j: (j.category, j.model))[index::count]
    todo = [j for j in mine if not (out / j.category / j.model).is_dir()]
    _remove_debris(out, todo)
    summary = BuildSummary(out=out, total=len(mine), skipped=len(mine) - len(todo))
    if executor is not None and executor.name != "local":
        try:
            _build_sharded(executor, todo, out, settings, summary, progress)
        finally:
            _write_splits(out, jobs, settings.seed, splits)
            summary.seconds = time.perf_counter() - start
        return summary
    tasks = [(job, out, settings) for job in todo]
    bar = tqdm(total=len(tasks), desc="build-data", unit="shape", disable=not progress, dynamic_ncols=True)
    try:
        if workers > 1 and len(tasks) > 1:
            with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
                results = pool.imap_unordered(_build_job, tasks)
                _collect(results, summary, bar)
        else:
            _collect(map(_build_job, tasks), summary, bar)
    finally:
        bar.close()
        _write_splits(out, jobs, settings.seed, splits)
        summary.seconds = time.perf_counter() - start
    return summary


def _build_batch(task: tuple[list[_Job], Path, BuildSettings]) -> list[tuple[_Job, str | None, float]]:
    """Executor task: `_build_job` for each job of a batch, in order."""
    jobs, out, settings = task
    return [_build_job((job, out, settings)) for job in jobs]


def _build_sharded(
    executor: Executor,
    todo: Sequence[_Job],
    out: Path,
    settings: BuildSettings,
    summary: BuildSummary,
    progress: bool,
) -> None:
    """Build `todo` in batches (`aonet.shards.batches`) as executor tasks writing into `out` (a filesystem every
    worker sees); their outcomes are added to `summary` in the order of a sequential run."""
    from tqdm import tqdm

    from aonet.executors import Resources
    from aonet.shards import batch_label, batches, task_progress

    groups = batches(list(todo))
    out = out.absolute()  # the same folder in tasks of any working directory
    bar = tqdm(total=len(groups), desc=f"build-data ({executor.name})", unit="task", disable=not progress,
               dynamic_ncols=True)  # fmt: skip
    try:
        results = executor.map(
            _build_batch, [(group, out, settings) for group in groups], resources=Resources(cpus=1),
            labels=[batch_label(group, lambda job: job.label) for group in groups], on_progress=task_progress(bar),
        ) if groups else []  # fmt: skip
    finally:
        bar.close()
    _collect((outcome for result in results for outcome in result), summary, None)


def _remove_debris(out: Path, jobs: Sequence[_Job]) -> None:
    """Delete ``.tmp-<model>-<pid>`` folders that killed runs left for the shapes about to be built."""
    by_cat: dict[str, set[str]] = {}
    for job in jobs:
        by_cat.setdefault(job.category, set()).add(job.model)
    for cat, models in by_cat.items():
        folder = out / cat
        if not folder.is_dir():
            continue
        for entry in os.scandir(folder):
            if entry.name.startswith(".tmp-") and entry.name[5:].rpartition("-")[0] in models:
                shutil.rmtree(entry.path, ignore_errors=True)


def _collect(results, summary: BuildSummary, bar) -> None:
    for job, reason, seconds in results:
        summary.shape_seconds.append(seconds)
        if reason is None:
            summary.built += 1
        else:
            summary.failed.append((job.label, reason))
            if bar is not None:
                bar.set_postfix(failed=len(summary.failed))
        if bar is not None:
            bar.update()


def build_dataset(
    meshes: str | os.PathLike,
    out: str | os.PathLike,
    settings: BuildSettings | None = None,
    *,
    category: str | None = None,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    splits: Sequence[float] = (0.7, 0.1, 0.2),
    progress: bool = True,
    executor: Executor | None = None,
) -> BuildSummary:
    """Build ONet's layout at `out` from a folder or list file of meshes (see `collect_meshes`).

    Resumable (existing shape folders are skipped) and shardable (`shard=(i, n)` builds every n-th shape);
    the split lists are rewritten at the end of every run from the shapes built so far, so the last shard to
    finish (or a rerun without a shard, which skips everything) writes the complete lists.

    Args:
        meshes: mesh folder or list file. out: dataset root.
        settings: what to write per shape, and the input meshes' up axis (default: ONet's, `BuildSettings()`).
        category: category of mesh files lying directly in a `meshes` folder or of list lines without one.
        workers: processes. shard: (i, n). splits: train/val/test fractions. progress: show a progress bar.
        executor: None or a "local" `aonet.executors` executor: `workers` processes here; another (Ray): the
            shapes in batches as its tasks (one CPU each), on a filesystem every worker sees. The shape folders
            are the same bytes either way; metadata and split lists are written here, at the start and the end.

    Returns:
        BuildSummary (failed meshes named with their reasons).
    """
    settings = settings or BuildSettings()
    _check_settings(settings)
    ignored: list[tuple[str, str]] = []
    entries = collect_meshes(meshes, category, ignored)
    jobs = [_Job(cat, model, str(path)) for cat, model, path in entries]
    names = {cat: NAMES.get(cat, cat) for cat, _, _ in entries}
    summary = run_jobs(jobs, out, settings, names=names, workers=workers, shard=shard, splits=splits,
                       progress=progress, executor=executor)  # fmt: skip
    summary.ignored = ignored
    return summary


def build_synthetic(
    out: str | os.PathLike,
    categories: Sequence[str] | None = None,
    shapes_per_category: int = 50,
    settings: BuildSettings | None = None,
    *,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    splits: Sequence[float] = (0.7, 0.1, 0.2),
    progress: bool = True,
    executor: Executor | None = None,
) -> BuildSummary:
    """Build the procedural 13-category set (`aonet.data.synthetic`) into ONet's layout at `out`.

    Deterministic: shape j of category c depends only on (settings.seed, c, j); every file is a function of the
    arguments. Model ids are ``<name>_<jjjj>``, category folders the synset ids.

    Args:
        categories: names or synset ids (default: all 13). shapes_per_category: shapes per category.
        settings: what to write per shape (default: ONet's, `BuildSettings()`; `up` is not used: the shapes are
            made y-up). The rest as in `build_dataset`.
    """
    from aonet.data.synthetic import FAMILIES

    settings = settings or BuildSettings()
    _check_settings(settings)
    categories = list(categories) if categories else list(SYNSETS)
    names: dict[str, str] = {}
    jobs = []
    for cat in categories:
        synset = resolve_category(cat)
        name = NAMES.get(synset)
        if name not in FAMILIES:
            raise AonetError(f"no synthetic family for category {cat!r}: choose from {', '.join(FAMILIES)}")
        names[synset] = name
        jobs += [_Job(synset, f"{name}_{j:04d}", f"synthetic:{name}:{j}") for j in range(shapes_per_category)]
    return run_jobs(jobs, out, settings, names=names, workers=workers, shard=shard, splits=splits,
                    progress=progress, executor=executor)  # fmt: skip


def _check_settings(settings: BuildSettings) -> None:
    for name in ("n_points", "n_surface", "img_size", "supersample"):
        if getattr(settings, name) < 1:
            raise AonetError(f"{name} must be at least 1, got {getattr(settings, name)}")
    if settings.n_views < 0:
        raise AonetError(f"n_views must be non-negative, got {settings.n_views}")
    if settings.up not in ("y", "z"):
        raise AonetError(f"up axis must be 'y' or 'z', got {settings.up!r}")


__all__ = [
    "BuildSettings",
    "BuildSummary",
    "MeshError",
    "build_dataset",
    "build_synthetic",
    "check_mesh",
    "collect_meshes",
    "parse_shard",
    "split_models",
    "write_shape",
]
