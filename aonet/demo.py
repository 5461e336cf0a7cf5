"""Gradio demo: photo -> mesh in a 3D viewer, "no attention vs attention" side by side, the router's choice,
per-stage timing, an attention-map overlay, and the paper's pairwise user study with votes appended to a CSV.

`build_demo(reconstructor, compare=None, ...)` returns a `gr.Blocks`; models are loaded by the caller, once. The
page only lays out components and wires them to plain objects that work without Gradio: `Reconstructions` (photo ->
meshes, framed input, attention overlay, details) and `UserStudy` (the per-session pairs and votes).
Nothing heavy happens at import (gradio is imported inside the functions). Requests go through Gradio's queue
with a bounded concurrency; errors are shown in the page (and raised to API clients) and the app keeps serving.
Disk use is bounded: each result's files are handed to Gradio's cache and only the newest `keep_results` are kept
(after a grace period, `ResultFiles`); everything is removed at shutdown (`close_demo`, or when
`launch(block=True)` returns) and when the server fails to start.
API endpoints (gradio_client): "/reconstruct" (image path -> viewer mesh, download, compare mesh, compare
download, framed input, attention overlay, details markdown), "/next_pair", "/vote_left", "/vote_right".
"""

from __future__ import annotations

import atexit
import collections
import csv
import errno
import functools
import logging
import os
import random
import shutil
import socket
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aonet.errors import AonetError

log = logging.getLogger(__name__)

QUESTION = "Which mesh is the more accurate 3D representation of the image?"
VOTE_FIELDS = ["time", "session", "pair", "left", "right", "choice"]


# ------------------------------------------------------------------------------------------------- helpers


def example_images(
    folder: str | os.PathLike,
    categories: tuple[str, ...] = ("chair", "airplane", "lamp", "car"),
    img_size: int = 137,
) -> list[Path]:
    """Write one Choy-style render per category of the synthetic set (white background) and return the paths.

    Deterministic; reuses files already there.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, name in enumerate(categories):
        path = folder / f"{name}.png"
        if not path.is_file():
            from PIL import Image

            from aonet.data.render import choy_cameras, render_views
            from aonet.data.synthetic import generate_shape
            from aonet.geometry import normalize_mesh

            mesh, _, _ = normalize_mesh(generate_shape(name, 0))
            radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
            cams, worlds = choy_cameras(1, radius, np.random.default_rng([7, i]), img_size=img_size)
            Image.fromarray(render_views(mesh, cams, worlds, img_size=img_size)[0]).save(path)
        paths.append(path)
    return paths


def heat_overlay(image: np.ndarray, heat: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """Blend a heat map over an image.

    Args:
        image: (H, W, 3) float in [0, 1].
        heat: (H, W) float in [0, 1].

    Returns:
        (H, W, 3) uint8: the image blended with a black-red-yellow-white colour ramp of `heat`.
    """
    ramp = np.stack(
        [np.clip(3 * heat, 0, 1), np.clip(3 * heat - 1, 0, 1), np.clip(3 * heat - 2, 0, 1)], axis=-1
    )
    weight = alpha * (0.35 + 0.65 * heat[..., None])
    return (255 * np.clip((1 - weight) * image + weight * ramp, 0, 1) + 0.5).astype(np.uint8)


def attention_overlay(model: Any, image: Any) -> np.ndarray | None:
    """Attention received per position, for each attention block of the model's encoder, over the input.

    For block k with input z (1, C, H, W), A = attention_map(z) is (1, N, N) with rows summing to 1 (row i: where
    position i looks); the mean over rows is the attention each position *receives*. It is normalised to [0, 1],
    upsampled to the image and shown as a heat map; one panel per block, left to right in layer order.

    Args:
        model: an OccupancyNetwork in eval mode.
        image: (3, S, S) float tensor in [0, 1], the framed input the model sees.

    Returns:
        (S, S * n_blocks, 3) uint8, or None when the model has no attention.
    """
    import torch

    encoder = model.encoder
    if len(encoder.attention) == 0:
        return None
    captured: dict[str, torch.Tensor] = {}
    hooks = [
        block.register_forward_pre_hook(lambda _m, args, key=key: captured.__setitem__(key, args[0]))
        for key, block in encoder.attention.items()
    ]
    device = next(model.parameters()).device
    try:
        with torch.inference_mode():
            encoder.feature_maps(image[None].to(device))
            panels = []
            for key, block in encoder.attention.items():
                z = captured[key]
                received = block.attention_map(z)[0].mean(dim=0)  # (N,)
                h, w = z.shape[-2:]
                heat = received.view(1, 1, h, w).float()
                heat = torch.nn.functional.interpolate(
                    heat, size=image.shape[-2:], mode="bilinear", align_corners=False
                )
                heat = heat[0, 0]
                heat = (heat - heat.min()) / (heat.max() - heat.min() + 1e-12)
                panels.append(heat_overlay(image.permute(1, 2, 0).cpu().numpy(), heat.cpu().numpy()))
    finally:
        for hook in hooks:
            hook.remove()
    return np.concatenate(panels, axis=1)


def details_markdown(result: Any, label: str, rec: Any) -> str:
    """Route, timings and mesh size of one Reconstruction, as Markdown."""
    lines = [f"**{label}**: {len(result.mesh.faces):,} faces, {len(result.mesh.vertices):,} vertices"]
    route = result.route
    if route.top:
        tops = ", ".join(f"{name} {p:.0%}" for _, name, p in route.top)
        chosen = rec.category_name(route.model) if route.model not in ("default", "fallback") else route.model
        lines.append(f"- router: {tops} → **{chosen}** model ({route.reason})")
    elif route.reason == "override":
        lines.append(f"- category chosen by hand: {rec.category_name(route.model)}")
    t = result.timings
    stages = " · ".join(
        f"{k} {t[k] * 1000:.0f} ms"
        for k in ("prepare", "route", "encode", "field", "marching_cubes", "simplify")
        if t.get(k)
    )
    lines.append(f"- time {t['total']:.2f} s: {stages}")
    lines.append(
        f"- points evaluated: {result.stats.get('points_evaluated', 0):,}; framing: {result.info.background}"
        + "".join(f"; {n}" for n in result.info.notes)
    )
    return "\n".join(lines)


@dataclass
class VoteBook:
    """Append-only CSV of user-study votes, with a lock so concurrent requests do not interleave rows."""

    path: Path

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.lock = threading.Lock()

    def append(self, session: str, pair: str, left: str, right: str, choice: str) -> None:
        with self.lock:
            new = not self.path.is_file() or self.path.stat().st_size == 0
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a", newline="") as f:
                writer = csv.writer(f)
                if new:
                    writer.writerow(VOTE_FIELDS)
                writer.writerow([time.strftime("%Y-%m-%dT%H:%M:%S"), session, pair, left, right, choice])
                f.flush()
                os.fsync(f.fileno())

    def tally(self) -> dict[str, int]:
        """Votes won per model label."""
        counts: dict[str, int] = {}
        with self.lock:
            if not self.path.is_file():
                return counts
            with open(self.path, newline="") as f:
                for row in csv.DictReader(f):
                    counts[row["choice"]] = counts.get(row["choice"], 0) + 1
        return counts

    def tally_markdown(self) -> str:
        counts = self.tally()
        total = sum(counts.values())
        if not total:
            return "No votes yet."
        rows = "\n".join(f"| {label} | {n} | {n / total:.0%} |" for label, n in sorted(counts.items()))
        return f"| model | votes | share |\n|---|---|---|\n{rows}\n\n{total} vote(s) in `{self.path}`"


class ResultFiles:
    """The files a demo writes for its visitors (meshes, framed inputs, overlays), with bounded disk use.

    A result's files are written to `folder`, then handed to `publish` (Gradio's cache: the copy the browser
    fetches) and the copy in `folder` is deleted at once. The published files of the newest `keep` results are
    kept, and older ones are deleted once they are `keep_seconds` old: Gradio offers no server-side "response
    delivered" hook (chained `.then` events are run by the browser, not by API clients), a client fetches a
    result's files right after the response, and under load more than `keep` results can complete before a slow
    client gets to fetch its own, hence the grace period. Disk use is bounded by keep + (results per second x
    keep_seconds) results (~1.3 MB each for ONet-sized meshes). Pinned results (the user study's meshes, one per
    example and model, reused by every session) are kept until `close`, which deletes every file, the empty
    folders Gradio's cache kept them in and, if the folder was created here, the folder. Thread-safe.
    """

    def __init__(self, folder: Path, keep: int, *, keep_seconds: float = 60.0, own_folder: bool):
        if keep < 1 or keep_seconds < 0:
            raise ValueError(f"need keep >= 1 and keep_seconds >= 0, got {keep}, {keep_seconds}")
        self.folder, self.keep, self.keep_seconds, self.own_folder = (
            Path(folder),
            keep,
            keep_seconds,
            own_folder,
        )
        self.folder.mkdir(parents=True, exist_ok=True)
        self.publish: Callable[[Path], Path] = lambda path: path
        self._lock = threading.Lock()
        self._results: collections.deque[tuple[float, list[Path]]] = (
            collections.deque()
        )  # (time, files), oldest 1st
        self._pinned: list[Path] = []

    def path(self, tag: str, suffix: str) -> Path:
        """A new unique file path in the folder."""
        return self.folder / f"{uuid.uuid4().hex[:12]}-{tag}{suffix}"

    def add(self, files: list[Path | None], *, pinned: bool = False) -> list[str | None]:
        """Publish one result's files (None entries pass through); returns the paths to hand to Gradio."""
        served: list[Path | None] = []
        try:
            for path in files:
                served.append(None if path is None else self._publish_one(path))
        except BaseException:
            self._delete([*[p for p in files if p is not None], *[p for p in served if p is not None]])
            raise
        kept = [p for p in served if p is not None]
        old: list[Path] = []
        with self._lock:
            if pinned:
                self._pinned += kept
            else:
                now = time.monotonic()
                self._results.append((now, kept))
                while len(self._results) > self.keep and now - self._results[0][0] >= self.keep_seconds:
                    old += self._results.popleft()[1]
        self._delete(old)
        return [None if p is None else str(p) for p in served]

    def _publish_one(self, path: Path) -> Path:
        published = Path(self.publish(path))
        if published.resolve() != path.resolve():
            path.unlink(missing_ok=True)
        return published

    def close(self) -> None:
        """Delete every file (and the folder, when it was created here). Idempotent."""
        with self._lock:
            held = [p for _, result in self._results for p in result] + self._pinned
            self._results.clear()
            self._pinned = []
        self._delete(held, prune=True)
        if self.own_folder:
            shutil.rmtree(self.folder, ignore_errors=True)

    def _delete(self, paths: list[Path], prune: bool = False) -> None:
        """Delete files; with prune (at shutdown only: while serving, Gradio may be writing into the same folder
        of its cache, named by content) also their folders in Gradio's cache once empty."""
        for path in paths:
            try:
                path.unlink(missing_ok=True)
                if prune and path.parent != self.folder and not any(path.parent.iterdir()):
                    path.parent.rmdir()
            except OSError as exc:  # never fail a request over cleanup
                log.debug("could not delete %s: %s", path, exc)


def _save_png(array: np.ndarray, path: Path) -> Path:
    from PIL import Image

    Image.fromarray(array).save(path)
    return path


# ------------------------------------------------------------------------------------------------- request handlers


def _check_upload_size(image: str, max_upload_mb: float) -> None:
    """Raise AonetError naming the file when it is larger than the upload limit."""
    if os.path.getsize(image) > int(max_upload_mb * 1e6):
        raise AonetError(f"{Path(image).name}: larger than the {max_upload_mb:g} MB upload limit")


def demo_labels(labels: tuple[str | None, str | None], compare: Any | None) -> tuple[str, str | None]:
    """Display names of (reconstructor, compare): "model A" / "model B" by default, None for a missing compare
    model, prefixed "A: " / "B: " when both are the same."""
    label_a = labels[0] or "model A"
    label_b = (labels[1] or "model B") if compare is not None else None
    if label_a == label_b:
        label_a, label_b = f"A: {label_a}", f"B: {label_b}"
    return label_a, label_b


class Reconstructions:
    """The demo's reconstruction requests, without Gradio: photo -> files for the page, user errors as AonetError.

    Args:
        reconstructor: the main `Reconstructor`; compare: the second one (or None).
        labels: display names of (reconstructor, compare), see `demo_labels`.
        results: where the files a request writes are published (see `ResultFiles`).
        max_upload_mb: uploads larger than this are refused.
    """

    def __init__(
        self,
        reconstructor: Any,
        compare: Any | None,
        labels: tuple[str, str | None],
        results: ResultFiles,
        *,
        max_upload_mb: float,
    ):
        self.reconstructor, self.compare, self.labels = reconstructor, compare, labels
        self.results, self.max_upload_mb = results, max_upload_mb
        self.lock = (
            threading.Lock()
        )  # one reconstruction per model at a time (torch threads are shared anyway)

    def run_one(self, rec: Any, image: str, category: str | None, tag: str) -> tuple[Any, Path, Path]:
        """Reconstruct and write the viewer (.glb) and download (.obj) meshes into the work folder."""
        from aonet.meshio import export_mesh

        with self.lock:
            result = rec.run(image, category=category, name=Path(image).name)
        if len(result.mesh.faces) == 0:
            raise AonetError(
                f"{tag}: the predicted mesh is empty at threshold {rec.threshold_for(result.route.model)}"
            )
        view = export_mesh(result.mesh, self.results.path(tag, ".glb"))
        try:
            download = export_mesh(result.mesh, self.results.path(tag, ".obj"))
        except BaseException:
            view.unlink(missing_ok=True)
            raise
        return result, view, download

    def reconstruct(self, image: str | None, category: str = "auto") -> tuple:
        """Image file -> (viewer mesh, download, compare viewer mesh, compare download, framed input, attention
        overlay, details markdown); the files are published, their paths returned (None: not made).

        Raises:
            AonetError: no image, a bad or too large file, an empty mesh, or (logged with its traceback) any
                unexpected failure, as "reconstruction failed: ...". A failed request leaves no files.
        """
        if not image:
            raise AonetError("Upload an image or pick an example first.")
        written: list[Path] = []  # this request's files, deleted if it fails
        try:
            _check_upload_size(image, self.max_upload_mb)
            cat = None if not category or category == "auto" else category.rsplit("(", 1)[-1].rstrip(")")
            files, text = self._reconstruct_files(image, cat, written)
            served = self.results.add(files)
            written = []
            return (*served, text)
        except AonetError:
            raise
        except FileNotFoundError as exc:
            raise AonetError(str(exc)) from None
        except Exception as exc:  # unexpected: log it, tell the user, keep serving
            log.exception("reconstruction failed")
            raise AonetError(f"reconstruction failed: {type(exc).__name__}: {exc}") from None
        finally:
            for path in written:
                path.unlink(missing_ok=True)

    def _reconstruct_files(
        self, image: str, category: str | None, written: list[Path]
    ) -> tuple[list[Path | None], str]:
        """Run both models; returns the six result files (see `reconstruct`) and the details markdown. Every file
        written is appended to `written` at once (the caller deletes them if the request fails)."""
        label_a, label_b = self.labels
        result, view, download = self.run_one(self.reconstructor, image, category, "a")
        written += [view, download]
        text = [details_markdown(result, label_a, self.reconstructor)]
        overlay = attention_overlay(self.reconstructor.models[result.route.model], result.image)
        c_view = c_download = None
        if self.compare is not None:
            c_result, c_view, c_download = self.run_one(self.compare, image, None, "b")
            written += [c_view, c_download]
            text.append(details_markdown(c_result, label_b, self.compare))
            if overlay is None:
                overlay = attention_overlay(next(iter(self.compare.models.values())), c_result.image)
        framed = (result.image.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        framed_png = _save_png(framed, self.results.path("framed", ".png"))
        written.append(framed_png)
        overlay_png = None
        if overlay is None:
            text.append("_No attention blocks in these models, so no attention map._")
        else:
            overlay_png = _save_png(overlay, self.results.path("attention", ".png"))
            written.append(overlay_png)
        return [view, download, c_view, c_download, framed_png, overlay_png], "\n\n".join(text)

    def show_upload(self, image: str | None) -> np.ndarray | None:
        """Uploaded file -> the upright image as decoded by aonet, at most 512 px (AonetError: why it cannot be
        used)."""
        from aonet.images import open_image

        if not image:
            return None
        try:
            _check_upload_size(image, self.max_upload_mb)
            rgba, _, _ = open_image(
                image, name=Path(image).name, first_frame=self.reconstructor.image.first_frame
            )
        except FileNotFoundError as exc:
            raise AonetError(str(exc)) from None
        rgba.thumbnail((512, 512))
        return np.asarray(rgba)

    def study_mesh(self, label: str, image: str) -> str:
        """The published viewer mesh of the model named `label` for `image`, pinned (reused by every session)."""
        rec = self.reconstructor if label == self.labels[0] else self.compare
        _, view, download = self.run_one(rec, image, None, "s")
        download.unlink(missing_ok=True)
        return self.results.add([view], pinned=True)[0]


class UserStudy:
    """The paper's pairwise user study, without Gradio: a state machine over one browser session's state.

    The state is a plain dict (Gradio keeps one per session in a `gr.State`): "session" (a random id), "voted"
    (the pairs voted on), "current" (the pair shown, or None), "left" / "right" (the model labels shown on each
    side). Every method takes the state and returns a new one; the pair a session sees next is drawn from the pairs
    it has not voted on, with left and right shuffled, reproducibly from its session id and vote count.

    Args:
        pairs: the images to compare the two models on.
        labels: the two models' labels; the second None when there is one model (no study then).
        votes: where votes are appended.
        mesh: (label, image) -> the viewer mesh of that model for that image; called once per pair, then cached.
    """

    def __init__(
        self,
        pairs: list[str],
        labels: tuple[str, str | None],
        votes: VoteBook,
        mesh: Callable[[str, str], str],
    ):
        self.pairs, self.labels, self.votes, self._make_mesh = list(pairs), labels, votes, mesh
        self._meshes: dict[tuple[str, str], str] = {}

    def mesh(self, label: str, image: str) -> str:
        """The viewer mesh of model `label` for `image` (made on first use)."""
        key = (label, image)
        if key not in self._meshes:
            self._meshes[key] = self._make_mesh(label, image)
        return self._meshes[key]

    def next_pair(self, state: dict | None) -> tuple[str | None, str | None, str | None, str, dict]:
        """-> (image, left mesh, right mesh, status, state). Picks a pair this session has not voted on.

        Raises:
            AonetError: a mesh could not be made.
        """
        state = dict(state or {})
        state.setdefault("session", uuid.uuid4().hex[:12])
        voted = set(state.get("voted", []))
        remaining = [p for p in self.pairs if p not in voted]
        if self.labels[1] is None:
            return (
                None,
                None,
                None,
                "The user study needs two models: start the demo with `--compare RUN`.",
                state,
            )
        if not remaining:
            state["current"] = None
            return None, None, None, f"You have voted on all {len(self.pairs)} pairs — thank you!", state
        rng = random.Random(f"{state['session']}-{len(voted)}")
        pair = rng.choice(remaining)
        label_a, label_b = self.labels
        left, right = (label_a, label_b) if rng.random() < 0.5 else (label_b, label_a)
        left_mesh, right_mesh = self.mesh(left, pair), self.mesh(right, pair)
        state.update(current=pair, left=left, right=right)
        status = f"Pair {len(voted) + 1} of {len(self.pairs)}. {QUESTION}"
        return pair, left_mesh, right_mesh, status, state

    def vote(
        self, side: str, state: dict | None
    ) -> tuple[str | None, str | None, str | None, str, dict, str]:
        """Record a vote for "left" or "right" on the current pair; -> `next_pair`'s outputs and the tally.

        Raises:
            AonetError: a bad side, no current pair, or a pair this session already voted on (one vote per pair).
        """
        state = dict(state or {})
        pair = state.get("current")
        if side not in ("left", "right"):
            raise AonetError("vote must be 'left' or 'right'")
        if not pair:
            raise AonetError("No pair to vote on: press 'Next pair'.")
        voted = list(state.get("voted", []))
        if pair in voted:
            raise AonetError("You already voted on this pair.")
        choice = state["left"] if side == "left" else state["right"]
        self.votes.append(state["session"], Path(pair).name, state["left"], state["right"], choice)
        state["voted"] = voted + [pair]
        state["current"] = None
        return (*self.next_pair(state), self.votes.tally_markdown())

    def vote_left(self, state: dict | None) -> tuple:
        return self.vote("left", state)

    def vote_right(self, state: dict | None) -> tuple:
        return self.vote("right", state)


# ------------------------------------------------------------------------------------------------- the app


def build_demo(
    reconstructor: Any,
    *,
    compare: Any | None = None,
    labels: tuple[str | None, str | None] = (None, None),
    examples: str | os.PathLike | list | None = None,
    votes_path: str | os.PathLike = "votes.csv",
    concurrency: int = 1,
    max_upload_mb: float = 20.0,
    work_dir: str | os.PathLike | None = None,
    keep_results: int = 32,
    keep_seconds: float = 60.0,
    cache_max_age_s: int = 3600,
):
    """Build the Gradio app.

    Args:
        reconstructor: an `aonet.reconstruct.Reconstructor` (single run or ensemble), already loaded.
        compare: a second Reconstructor shown side by side and used for the user study (e.g. the model without
            attention next to the one with it).
        labels: display names of (reconstructor, compare); default "model A" / "model B".
        examples: a folder of images, a list of paths, or None to render synthetic examples.
        votes_path: CSV the user-study votes are appended to.
        concurrency: reconstructions running at once (Gradio queue concurrency limit), >= 1.
        max_upload_mb: uploads larger than this are refused (also pass it to `launch`).
        work_dir: where meshes for the viewer are written before Gradio serves them (default: a new temporary
            folder, deleted at shutdown; a given folder is kept, only the files written there are deleted).
        keep_results, keep_seconds: the newest `keep_results` results stay downloadable; older ones are deleted once
            they are `keep_seconds` old (see ResultFiles).
        cache_max_age_s: Gradio deletes the uploads and other files of its cache older than this (checked every
            tenth of it) and all of them at shutdown.

    Returns:
        gr.Blocks (not launched; see `launch`; `close_demo` stops it and deletes its files).
    """
    from aonet.images import IMAGE_SUFFIXES

    if concurrency < 1:
        raise AonetError(f"concurrency must be at least 1, got {concurrency}")
    if keep_results < 1:
        raise AonetError(f"keep_results must be at least 1, got {keep_results}")
    if examples is not None and not isinstance(
        examples, (list, tuple)
    ):  # a bad folder fails before any is made
        examples = sorted(p for p in Path(examples).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    work = Path(work_dir) if work_dir is not None else Path(tempfile.mkdtemp(prefix="aonet-demo-"))
    results = ResultFiles(work, keep_results, keep_seconds=keep_seconds, own_folder=work_dir is None)
    if work_dir is None:
        atexit.register(results.close)  # if the process ends without close_demo
    try:
        demo = _build_app(
            reconstructor,
            compare=compare,
            labels=labels,
            examples=examples,
            votes_path=votes_path,
            concurrency=concurrency,
            max_upload_mb=max_upload_mb,
            work=work,
            results=results,
            cache_max_age_s=cache_max_age_s,
        )
    except BaseException:
        results.close()
        raise
    demo.aonet_work_dir = work  # for tests and cleanup
    demo.aonet_results = results
    return demo


def _user_error(message: str) -> Exception:
    """A message for the page; the server log gets no traceback for it (bad input is not a server fault)."""
    import gradio as gr

    try:
        return gr.Error(message, print_exception=False)
    except TypeError:  # Gradio versions without print_exception
        return gr.Error(message)


def _page_errors(handler: Callable) -> Callable:
    """`handler` with its AonetErrors shown in the page (as gr.Error); same name and signature for Gradio."""

    @functools.wraps(handler)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        try:
            return handler(*args, **kwargs)
        except AonetError as exc:
            raise _user_error(str(exc)) from None

    return wrapped


def _example_paths(examples: list | None, work: Path) -> list[Path]:
    """The example images: the given ones, or synthetic renders in the work folder (none if rendering fails)."""
    if examples is not None:
        return [Path(p) for p in examples]
    try:
        return example_images(work / "examples")
    except Exception as exc:  # examples are a convenience; never block the demo
        log.warning("could not render example images: %s", exc)
        return []


def _warm_up(recs: tuple[Any, ...], example_paths: list[Path]) -> None:
    """With --compile, compile now (on the first example) rather than on the first visitor's image."""
    for rec in recs:
        if rec is not None and rec.extract.compile and example_paths:
            log.info("warming up (torch.compile) on %s", example_paths[0].name)
            try:
                rec.run(example_paths[0])
            except AonetError as exc:
                log.warning("warm-up on %s failed: %s", example_paths[0].name, exc)


def _build_app(
    reconstructor: Any,
    *,
    compare: Any | None,
    labels: tuple[str | None, str | None],
    examples: list | None,
    votes_path: str | os.PathLike,
    concurrency: int,
    max_upload_mb: float,
    work: Path,
    results: ResultFiles,
    cache_max_age_s: int,
):
    """The body of `build_demo` (see there), once the arguments are checked and the work folder exists: the
    page's components and their callbacks (the handlers are `Reconstructions` and `UserStudy`)."""
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    import gradio as gr

    from aonet import threads

    threads.split_cores(
        concurrency
    )  # concurrent requests share the cores (each runs torch's intra-op threads)
    names = demo_labels(labels, compare)
    example_paths = _example_paths(examples, work)
    _warm_up((reconstructor, compare), example_paths)
    handlers = Reconstructions(reconstructor, compare, names, results, max_upload_mb=max_upload_mb)
    votes = VoteBook(Path(votes_path))
    study = UserStudy([str(p) for p in example_paths], names, votes, handlers.study_mesh)
    with gr.Blocks(
        title="aonet: attention Occupancy Networks",
        analytics_enabled=False,
        delete_cache=(max(1, cache_max_age_s // 10), cache_max_age_s),
    ) as demo:
        gr.Markdown(
            "## aonet — single-image 3D reconstruction (attention-based Occupancy Networks)\n"
            "Upload a photo of one object (ideally on a plain background) or pick an example."
        )
        with gr.Tab("Reconstruct"):
            view_a = _reconstruct_tab(gr, handlers, example_paths, concurrency)
        with gr.Tab("User study"):
            _study_tab(gr, study)
    move = getattr(
        view_a, "move_resource_to_block_cache", None
    )  # Gradio's own copy step, done here so that the
    if move is not None:  # work folder's copy can be deleted at once
        results.publish = lambda path: Path(move(str(path)) or path)
    demo.queue(default_concurrency_limit=concurrency, max_size=64)
    return demo


def _reconstruct_tab(gr: Any, handlers: Reconstructions, example_paths: list[Path], concurrency: int) -> Any:
    """The "Reconstruct" tab's components and callbacks; returns the main 3D viewer."""
    rec, compare = handlers.reconstructor, handlers.compare
    label_a, label_b = handlers.labels
    category_choices = ["auto"] + [f"{rec.category_name(s)} ({s})" for s in rec.categories]
    with gr.Row():
        with gr.Column(scale=1):
            # a File, not an Image, input: every upload reaches aonet.images unmodified, so broken files get
            # aonet's per-file message instead of a Pillow traceback inside Gradio's preprocessing
            image = gr.File(
                label="Photo (PNG, JPEG, WebP, TIFF, GIF, BMP)",
                file_types=["image"],
                type="filepath",
                height=90,
            )
            preview = gr.Image(label="Upload", interactive=False, height=220)
            category = gr.Dropdown(
                category_choices,
                value="auto",
                label="Category (router when auto)",
                visible=len(category_choices) > 1,
            )
            button = gr.Button("Reconstruct", variant="primary")
            if example_paths:
                gr.Examples([[str(p)] for p in example_paths], inputs=[image], label="Examples")
            framed = gr.Image(label="What the model sees (framed)", interactive=False, height=200)
            overlay = gr.Image(label="Attention received per position", interactive=False, height=200)
        with gr.Column(scale=2):
            with gr.Row():
                view_a = gr.Model3D(label=label_a, height=380, clear_color=(1, 1, 1, 1))
                view_b = gr.Model3D(
                    label=label_b or "", height=380, clear_color=(1, 1, 1, 1), visible=compare is not None
                )
            with gr.Row():
                file_a = gr.File(label=f"Download ({label_a})")
                file_b = gr.File(label=f"Download ({label_b})", visible=compare is not None)
            details = gr.Markdown()
    image.change(_page_errors(handlers.show_upload), inputs=[image], outputs=[preview], api_name="preview")
    button.click(
        _page_errors(handlers.reconstruct),
        inputs=[image, category],
        outputs=[view_a, file_a, view_b, file_b, framed, overlay, details],
        api_name="reconstruct",
        concurrency_limit=concurrency,
        concurrency_id="reconstruct",
    )
    return view_a


def _study_tab(gr: Any, study: UserStudy) -> None:
    """The "User study" tab's components and callbacks."""
    gr.Markdown(f"### {QUESTION}\nLeft and right are shuffled for every pair; one vote per pair.")
    state = gr.State({})
    with gr.Row():
        study_image = gr.Image(label="Image", interactive=False, height=260)
        left = gr.Model3D(label="Left", height=320, clear_color=(1, 1, 1, 1))
        right = gr.Model3D(label="Right", height=320, clear_color=(1, 1, 1, 1))
    status = gr.Markdown("Press **Next pair** to start.")
    with gr.Row():
        next_button = gr.Button("Next pair")
        left_button = gr.Button("Left is more accurate", variant="primary")
        right_button = gr.Button("Right is more accurate", variant="primary")
    tally = gr.Markdown(study.votes.tally_markdown())
    pair_outputs = [study_image, left, right, status, state]
    next_button.click(
        _page_errors(study.next_pair),
        inputs=[state],
        outputs=pair_outputs,
        api_name="next_pair",
        concurrency_id="reconstruct",
    )
    for btn, fn in ((left_button, study.vote_left), (right_button, study.vote_right)):
        btn.click(
            _page_errors(fn),
            inputs=[state],
            outputs=[*pair_outputs, tally],
            concurrency_id="reconstruct",
            api_name=fn.__name__,
        )


def close_demo(demo: Any) -> None:
    """Stop a demo served with `launch(block=False)` and delete every file it wrote (see `ResultFiles`).

    Gradio deletes the uploads and other files of its cache when its server shuts down."""
    try:
        demo.close()
    finally:
        results = getattr(demo, "aonet_results", None)
        if results is not None:
            results.close()


def _check_port(host: str, port: int) -> None:
    """Raise OSError naming host:port when this process could not listen there (busy, not an address here)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise OSError(errno.EADDRNOTAVAIL, f"unknown host ({exc})", f"{host}:{port}") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(
            socket.SOL_SOCKET, socket.SO_REUSEADDR, 1
        )  # as the server will: TIME_WAIT is no problem
        try:
            probe.bind(address)
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, f"{host}:{port}") from None


def launch(
    demo: Any,
    *,
    host: str = "127.0.0.1",
    port: int | None = 7860,
    share: bool = False,
    max_upload_mb: float = 20.0,
    block: bool = True,
) -> str:
    """Serve a demo from `build_demo`; returns the local URL (when block=False, the server runs in a thread).

    With block=True it serves until Ctrl-C or SIGTERM, then deletes the demo's files. If the server cannot start
    the demo's files are deleted too.

    Raises:
        OSError: the port is busy or the host is not an address of this machine (filename "host:port").
    """
    results = getattr(demo, "aonet_results", None)
    try:
        if port is not None:
            _check_port(host, port)
        try:
            _, url, _ = demo.launch(
                server_name=host,
                server_port=port,
                share=share,
                max_file_size=f"{max_upload_mb:g}mb",
                show_error=True,
                prevent_thread_lock=True,
                quiet=not block,
                allowed_paths=[str(getattr(demo, "aonet_work_dir", tempfile.gettempdir()))],
            )
        except OSError as exc:
            if exc.errno is None:  # Gradio's "Cannot find empty port in range": someone took it meanwhile
                raise OSError(errno.EADDRINUSE, "address already in use", f"{host}:{port}") from exc
            raise
    except BaseException:
        if results is not None:
            results.close()
        raise
    if block:
        _serve_until_stopped(demo)
    return url


def _serve_until_stopped(demo: Any) -> None:
    """Block until Ctrl-C or SIGTERM, then stop the server and delete the demo's files."""
    import signal

    def stop(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    previous = (
        signal.signal(signal.SIGTERM, stop) if threading.current_thread() is threading.main_thread() else None
    )
    try:
        while demo.is_running:
            time.sleep(0.2)
    except KeyboardInterrupt:
        log.info("stopping the demo")
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        close_demo(demo)
