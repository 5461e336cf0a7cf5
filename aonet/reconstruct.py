"""Photo to mesh: `Reconstructor` loads a model (or a routed per-category ensemble) once and turns images into meshes.

Each image is decoded and framed like the training renders (`aonet.images`), encoded once into a code c, and the
surface {p : sigmoid(f(p, c)) = threshold} is extracted with MISE + marching cubes (`aonet.extract`). Meshes are in
the normalised object frame of the training data (longest side about 1, inside [-0.55, 0.55]^3). The device is
chosen explicitly (cuda > mps > cpu) and logged; asking for an unavailable device is an error, never a fallback.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
import trimesh

from aonet import threads
from aonet.device import select_device, synchronize
from aonet.errors import AonetError
from aonet.extract import ExtractOptions
from aonet.images import (
    DEFAULT_FOREGROUND_RATIO,
    MAX_PIXELS,
    ImageInfo,
    ImageSource,
    prepare_image,
    to_tensor,
)
from aonet.meshio import export_mesh

log = logging.getLogger(__name__)

SINGLE = "default"
"""Key of the only model of a single-run Reconstructor."""


@dataclass
class ImageOptions:
    """How inputs are framed (see `aonet.images.prepare_image`)."""

    foreground_ratio: float | None = DEFAULT_FOREGROUND_RATIO
    """The object's longest side over the image side after recentring; None or 0: keep the input's framing."""
    background: Literal["auto", "remove", "keep"] = "auto"
    first_frame: bool = False
    max_pixels: int = MAX_PIXELS

    def __post_init__(self) -> None:
        if self.foreground_ratio == 0:
            self.foreground_ratio = None


@dataclass
class Route:
    """Which model reconstructed an image and why."""

    model: str
    """Key of the model used: a category synset, "fallback", or "default" for a single run."""
    reason: Literal["single", "override", "router", "fallback", "low-confidence"]
    top: list[tuple[str, str, float]] = field(default_factory=list)
    """Router's top-3 (synset, name, probability), best first; empty without a router."""

    def describe(self) -> str:
        tops = ", ".join(f"{name} {p:.2f}" for _, name, p in self.top)
        return f"{self.model} ({self.reason}{'; ' + tops if tops else ''})"


@dataclass
class Reconstruction:
    """One image's result: the mesh, what the image went through, the route and per-stage seconds."""

    mesh: trimesh.Trimesh
    image: Any
    """The framed input as the model saw it, (3, S, S) float tensor in [0, 1] on the CPU."""
    info: ImageInfo
    route: Route
    timings: dict[str, float]
    """Seconds: "prepare" (decode + frame), "route", "encode", "extract" (MISE + field + marching cubes +
    simplification), its parts "field", "marching_cubes", "simplify", and "total"."""
    stats: dict[str, Any] = field(default_factory=dict)
    """`extract_mesh` statistics (points evaluated, cells)."""


class Reconstructor:
    """Images -> meshes with one model, or a per-category ensemble chosen by a router.

    Args:
        models: {key: OccupancyNetwork}; one key ("default") for a single run, category synsets (and optionally
            "fallback") for an ensemble. Models are moved to `device` and put in eval mode.
        device: "auto"/None (cuda > mps > cpu), or a device string; see `select_device`.
        img_size: input side each model expects ({key: size} or one size for all); default 224.
        router: an `aonet.router.Router` (needed to route between several category models).
        threshold: router confidence below which the "fallback" model is used (if there is one).
        tau: occupancy probability of each model's surface ({key: tau} or one value), used unless
            `extract.threshold` is set; `from_run` / `from_ensemble` read it from each run's config.
        extract: `ExtractOptions` (or keyword arguments of it); image: `ImageOptions` (or keywords).
    """

    def __init__(
        self,
        models: dict[str, torch.nn.Module],
        *,
        device: str | torch.device | None = None,
        img_size: int | dict[str, int] = 224,
        router: Any | None = None,
        threshold: float = 0.5,
        tau: float | dict[str, float] = 0.2,
        extract: ExtractOptions | dict[str, Any] | None = None,
        image: ImageOptions | dict[str, Any] | None = None,
    ):
        if not models:
            raise AonetError("Reconstructor needs at least one model")
        self.device = select_device(device)
        self.models = {key: m.to(self.device).eval() for key, m in models.items()}
        self.img_size = {k: img_size for k in models} if isinstance(img_size, int) else dict(img_size)
        self.router = router.to(self.device).eval() if router is not None else None
        self.threshold = float(threshold)
        self.tau = {k: float(tau) for k in models} if isinstance(tau, (int, float)) else dict(tau)
        self.extract = extract if isinstance(extract, ExtractOptions) else ExtractOptions(**(extract or {}))
        self.image = image if isinstance(image, ImageOptions) else ImageOptions(**(image or {}))
        categories = [k for k in self.models if k not in (SINGLE, "fallback")]
        if len(categories) > 1 and self.router is None:
            raise AonetError("an ensemble with several category models needs a router")
        self._work_size = max([*self.img_size.values(), getattr(self.router, "img_size", 0)])

    # ----------------------------------------------------------------------------------------------- builders

    @classmethod
    def from_run(
        cls, run_dir: str | os.PathLike, device: str | torch.device | None = None, **kwargs: Any
    ) -> Reconstructor:
        """A Reconstructor around one trained run (a folder with model.safetensors + config.json).

        Keyword arguments are those of the constructor (extract=, image=, ...). Loads the weights once.
        """
        from aonet.checkpoint import load_model, read_config

        run_dir = Path(run_dir)
        model = load_model(run_dir)
        cfg = read_config(run_dir)
        return cls(
            {SINGLE: model}, device=device, img_size=cfg.data.img_size, tau=cfg.train.threshold, **kwargs
        )

    @classmethod
    def from_ensemble(
        cls, manifest: str | os.PathLike | dict, device: str | torch.device | None = None, **kwargs: Any
    ) -> Reconstructor:
        """A routed per-category ensemble from a manifest (see `aonet.ensemble.load_manifest`).

        Each distinct run folder is loaded once, even when several categories share it.
        """
        from aonet.checkpoint import load_model, read_config
        from aonet.ensemble import load_manifest
        from aonet.router import load_router

        spec = load_manifest(manifest)
        loaded: dict[Path, tuple[torch.nn.Module, int, float]] = {}

        def get(run: Path) -> tuple[torch.nn.Module, int, float]:
            if run not in loaded:
                cfg = read_config(run)
                loaded[run] = (load_model(run), cfg.data.img_size, cfg.train.threshold)
            return loaded[run]

        models, sizes, taus = {}, {}, {}
        runs = dict(spec.categories)
        if spec.fallback is not None:
            runs["fallback"] = spec.fallback
        for key, run in runs.items():
            models[key], sizes[key], taus[key] = get(run)
        router = load_router(spec.router) if spec.router is not None else None
        if router is not None:
            unknown = [s for s in spec.categories if s not in router.categories]
            if unknown:
                raise AonetError(f"ensemble: the router does not know categories {', '.join(unknown)}")
        return cls(
            models, device=device, img_size=sizes, router=router, threshold=spec.threshold, tau=taus, **kwargs
        )

    # ----------------------------------------------------------------------------------------------- routing

    @property
    def categories(self) -> list[str]:
        """Category synsets that have their own model (empty for a single run)."""
        return [k for k in self.models if k not in (SINGLE, "fallback")]

    def category_name(self, synset: str) -> str:
        names = getattr(self.router, "category_names", {}) or {}
        if synset in names:
            return names[synset]
        from aonet.data.categories import NAMES

        return NAMES.get(synset, synset)

    def _resolve_override(self, category: str) -> str:
        from aonet.data.categories import resolve_category

        if SINGLE in self.models:
            return SINGLE  # a single model reconstructs every category
        synset = resolve_category(category)
        if synset in self.models:
            return synset
        if "fallback" in self.models:
            return "fallback"
        known = ", ".join(f"{self.category_name(s)} ({s})" for s in self.categories)
        raise AonetError(f"category {category!r} has no model in this ensemble (known: {known})")

    def route(self, images: torch.Tensor, categories: Sequence[str | None]) -> list[Route]:
        """Routes for a batch of framed images (B, 3, S, S) in [0, 1] (S = the working size).

        Args:
            categories: per image, an override (name or synset) or None to ask the router.
        """
        routes: list[Route | None] = [None] * len(images)
        ask = []
        for i, category in enumerate(categories):
            if category is not None:
                routes[i] = Route(self._resolve_override(category), "override")
            elif self.router is None:
                key = SINGLE if SINGLE in self.models else (self.categories or ["fallback"])[0]
                routes[i] = Route(key, "single")
            else:
                ask.append(i)
        if ask:
            size = self.router.img_size
            batch = images[ask].to(self.device)
            if batch.shape[-1] != size:
                batch = torch.nn.functional.interpolate(
                    batch, size=(size, size), mode="bilinear", antialias=True, align_corners=False
                )
            probs = self.router.predict(batch).cpu()  # (b, K)
            for row, i in zip(probs, ask, strict=True):
                top_p, top_i = row.topk(min(3, len(row)))
                top = [
                    (self.router.categories[j], self.category_name(self.router.categories[j]), float(p))
                    for p, j in zip(top_p.tolist(), top_i.tolist(), strict=True)
                ]
                best, confidence = top[0][0], top[0][2]
                if SINGLE in self.models:
                    routes[i] = Route(SINGLE, "single", top)
                elif confidence < self.threshold and "fallback" in self.models:
                    routes[i] = Route("fallback", "fallback", top)
                elif best in self.models:
                    routes[i] = Route(
                        best, "router" if confidence >= self.threshold else "low-confidence", top
                    )
                elif "fallback" in self.models:
                    routes[i] = Route("fallback", "fallback", top)
                else:
                    raise AonetError(
                        f"router chose {top[0][1]} ({best}), which has no model and there is no fallback"
                    )
        return routes  # type: ignore[return-value]

    # ----------------------------------------------------------------------------------------------- stages

    def prepare(self, image: ImageSource, *, name: str | None = None) -> tuple[torch.Tensor, ImageInfo]:
        """Decode and frame one input at the working size -> ((3, S, S) float tensor in [0, 1], ImageInfo)."""
        o = self.image
        framed, info = prepare_image(
            image,
            size=self._work_size,
            foreground_ratio=o.foreground_ratio,
            background=o.background,
            name=name,
            max_pixels=o.max_pixels,
            first_frame=o.first_frame,
        )
        return to_tensor(framed), info

    def _model_input(self, images: torch.Tensor, key: str) -> torch.Tensor:
        size = self.img_size[key]
        images = images.to(self.device)
        if images.shape[-1] != size:
            images = torch.nn.functional.interpolate(
                images, size=(size, size), mode="bilinear", antialias=True, align_corners=False
            )
        return images

    @torch.inference_mode()
    def encode(self, images: torch.Tensor, key: str = SINGLE) -> torch.Tensor:
        """Codes (B, c_dim) of framed images (B, 3, S, S) in [0, 1] with model `key`."""
        return self.models[key].encode(self._model_input(images, key))

    def threshold_for(self, key: str = SINGLE) -> float:
        """Occupancy probability of model `key`'s surface (extract.threshold if set, else the run's tau)."""
        return self.extract.threshold if self.extract.threshold is not None else self.tau[key]

    def extract_mesh(self, code: torch.Tensor, key: str = SINGLE) -> tuple[trimesh.Trimesh, dict[str, Any]]:
        """Mesh of one code (c_dim,) with model `key`'s decoder -> (mesh, extract_mesh stats)."""
        return self.extract.extract(self.models[key], code, tau=self.tau[key], device=self.device)

    # ----------------------------------------------------------------------------------------------- public

    def run(
        self, image: ImageSource, *, category: str | None = None, name: str | None = None
    ) -> Reconstruction:
        """Reconstruct one image with full details (route, framed image, per-stage timings).

        Args:
            image: a path, file bytes, PIL image, numpy array (H, W[, C]) or tensor (C, H, W); see
                `aonet.images.open_image`.
            category: force this category's model (name or synset), bypassing the router.
            name: how errors refer to the image.

        Raises:
            AonetError: a bad image (naming it) or an unknown category.
        """
        return self.run_batch([image], categories=[category], names=[name], errors="raise")[0]

    def reconstruct(self, image: ImageSource, *, category: str | None = None) -> trimesh.Trimesh:
        """Reconstruct one image; returns the mesh in the normalised object frame (may be empty)."""
        return self.run(image, category=category).mesh

    def reconstruct_batch(
        self, images: Sequence[ImageSource], *, category: str | None = None
    ) -> list[trimesh.Trimesh]:
        """Reconstruct several images, encoding them in one batch per model. Raises on the first bad image."""
        return [r.mesh for r in self.run_batch(images, categories=[category] * len(images), errors="raise")]

    def run_batch(
        self,
        images: Sequence[ImageSource],
        *,
        categories: Sequence[str | None] | None = None,
        names: Sequence[str | None] | None = None,
        errors: Literal["raise", "return"] = "raise",
    ) -> list[Reconstruction | AonetError]:
        """Reconstruct a batch: prepare each, route all at once, encode once per model, extract each.

        Args:
            images: inputs as in `run`.
            categories: per-image overrides (None entries ask the router).
            names: per-image labels for errors.
            errors: "raise" the first AonetError / FileNotFoundError, or "return" it in that image's slot
                (as an AonetError) and go on with the others.

        Returns:
            one Reconstruction (or, with errors="return", an AonetError) per input, in order.
        """
        if self.device.type == "cpu":
            threads.adapt()  # thread count for the cores other processes leave free now (aonet.threads)
        n = len(images)
        categories = list(categories) if categories is not None else [None] * n
        names = list(names) if names is not None else [None] * n
        results: list[Reconstruction | AonetError | None] = [None] * n
        prepared: dict[int, tuple[torch.Tensor, ImageInfo, float]] = {}
        for i, source in enumerate(images):
            t0 = time.perf_counter()
            try:
                tensor, info = self.prepare(source, name=names[i])
            except (AonetError, FileNotFoundError) as exc:
                if errors == "raise":
                    raise
                results[i] = exc if isinstance(exc, AonetError) else AonetError(str(exc))
                continue
            prepared[i] = (tensor, info, time.perf_counter() - t0)
        if not prepared:
            return results  # type: ignore[return-value]
        order = list(prepared)
        batch = torch.stack([prepared[i][0] for i in order])  # (b, 3, S, S)
        t0 = time.perf_counter()
        try:
            routes = self.route(batch, [categories[i] for i in order])
        except AonetError as exc:
            if errors == "raise":
                raise
            for i in order:
                results[i] = AonetError(f"{prepared[i][1].name}: {exc}")
            return results  # type: ignore[return-value]
        synchronize(self.device)
        route_s = (time.perf_counter() - t0) / len(order)
        for key in dict.fromkeys(r.model for r in routes):
            members = [j for j, r in enumerate(routes) if r.model == key]
            t0 = time.perf_counter()
            codes = self.encode(batch[members], key)
            synchronize(self.device)
            encode_s = (time.perf_counter() - t0) / len(members)
            for j, code in zip(members, codes, strict=True):
                i = order[j]
                tensor, info, prepare_s = prepared[i]
                t0 = time.perf_counter()
                mesh, stats = self.extract_mesh(code, key)
                synchronize(self.device)
                extract_s = time.perf_counter() - t0
                sec = stats.get("seconds", {})
                timings = {
                    "prepare": prepare_s,
                    "route": route_s if self.router is not None else 0.0,
                    "encode": encode_s,
                    "extract": extract_s,
                    "field": sec.get("field", 0.0),
                    "marching_cubes": sec.get("marching_cubes", 0.0),
                    "simplify": sec.get("simplify", 0.0),
                }
                timings["total"] = prepare_s + timings["route"] + encode_s + extract_s
                results[i] = Reconstruction(
                    mesh=mesh, image=tensor, info=info, route=routes[j], timings=timings, stats=stats
                )
        return results  # type: ignore[return-value]


@dataclass
class FileResult:
    """Outcome of one input of `reconstruct_files`: the written mesh, or the reason it failed."""

    source: str
    output: Path | None = None
    result: Reconstruction | None = None
    error: str | None = None
    os_errno: int | None = None
    """errno when writing the output failed (disk full, read-only folder, ...); None otherwise."""


def reconstruct_files(
    rec: Reconstructor,
    paths: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    file_type: str = "obj",
    category: str | None = None,
    save_input: bool = False,
    progress: bool = True,
    on_result: Callable[[FileResult], Any] | None = None,
) -> list[FileResult]:
    """Reconstruct image files one by one into `out/<stem>.<file_type>`; a bad file, or an output that cannot be
    written (disk full, read-only), never stops the batch.

    Args:
        rec: the Reconstructor; paths: image files (see `expand_inputs` for folders and globs).
        out: output folder (created). Equal stems get _1, _2, ... suffixes.
        file_type: one of `aonet.meshio.MESH_FORMATS`; category: route every image to this category's model.
        save_input: also write the framed network input as `<stem>_input.png`.
        progress: tqdm bar on stderr (for two or more files); on_result: called with each FileResult as it is done.

    Returns:
        one FileResult per path, in order; `error` holds the reason (the file name is not repeated in it).
    """
    import sys

    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    used: set[str] = set()
    outcomes = []
    for path in tqdm([Path(p) for p in paths], desc="reconstruct", unit="image", file=sys.stderr,
                     disable=not progress or len(paths) < 2):  # fmt: skip
        outcome = FileResult(str(path))
        try:
            outcome.result = rec.run(path, category=category, name=str(path))
            stem, n = path.stem, 1
            while stem in used:
                stem, n = f"{path.stem}_{n}", n + 1
            outcome.output = export_mesh(outcome.result.mesh, out / f"{stem}.{file_type}", file_type)
            used.add(stem)
            if save_input:
                from torchvision.utils import save_image

                save_image(outcome.result.image, out / f"{stem}_input.png")
        except (AonetError, FileNotFoundError) as exc:
            outcome.error = str(exc).removeprefix(f"{path}: ")  # messages start with the file name already
        except (
            OSError
        ) as exc:  # writing this output failed (disk full, read-only, ...): go on with the others
            from aonet.errors import describe_os_error

            outcome.error, outcome.os_errno = f"cannot write {describe_os_error(exc)}", exc.errno
        outcomes.append(outcome)
        if on_result is not None:
            on_result(outcome)
    return outcomes


def expand_inputs(items: Sequence[str]) -> tuple[list[Path], list[tuple[str, str]]]:
    """Command-line inputs -> (image paths in order, [(item, reason)] for items that matched nothing).

    A folder contributes its files with an image suffix (`aonet.images.IMAGE_SUFFIXES`, sorted, not recursive);
    a pattern with * ? [ is expanded (``**`` recurses); anything else is taken as a file path as it is, so a
    missing or unreadable file is reported, with its reason, when it is reconstructed. Duplicates are dropped.
    """
    import glob

    from aonet.images import IMAGE_SUFFIXES

    paths: list[Path] = []
    problems: list[tuple[str, str]] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                problems.append((item, "folder holds no image files (" + ", ".join(IMAGE_SUFFIXES) + ")"))
            paths += found
        elif not p.exists() and any(ch in item for ch in "*?["):
            found = sorted(Path(f) for f in glob.glob(item, recursive=True) if Path(f).is_file())
            if not found:
                problems.append((item, "pattern matches no files"))
            paths += found
        else:
            paths.append(p)
    return list(dict.fromkeys(paths)), problems
