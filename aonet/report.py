"""Reconstruction reports: per-shape PNG grids (input | ground truth | each model's mesh) and a Markdown + HTML
page with the evaluation tables. Meshes are rendered by ray casting (`aonet.data.render.Renderer`, no GL) from
one fixed three-quarter view in the normalised object frame, so every column of a row is comparable."""

from __future__ import annotations

import html
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: camera of the report renders: 3/4 view from the front right, above the object (normalised frame, Y up)
VIEW_EYE = (1.1, 0.8, 1.5)


def render_mesh(mesh: Any, size: int = 160) -> np.ndarray:
    """Render a mesh (normalised frame, about [-0.55, 0.55]^3) from `VIEW_EYE`.

    Returns:
        (size, size, 3) uint8 RGB on white; an empty mesh gives a white image with a grey cross.
    """
    from aonet.data.render import Renderer, intrinsics, look_at

    if mesh is None or len(getattr(mesh, "faces", [])) == 0:
        image = np.full((size, size, 3), 255, np.uint8)
        idx = np.arange(size)
        image[idx, idx] = image[idx, size - 1 - idx] = 180
        return image
    eye = np.asarray(VIEW_EYE, dtype=np.float64)
    world_mat = look_at(eye * (1.45 / np.linalg.norm(eye)))
    return Renderer(mesh, supersample=2).render(intrinsics(size), world_mat, size)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(image)
    try:  # Pillow >= 10.1 ships a scalable default font (the bitmap fallback drops spaces)
        font = ImageFont.load_default(size=12)
    except TypeError:
        font = ImageFont.load_default()
    ImageDraw.Draw(img).text((4, 2), text, fill=(0, 0, 0), font=font)
    return np.asarray(img)


def shape_grid(columns: Sequence[tuple[str, np.ndarray]], size: int = 160) -> np.ndarray:
    """One row of labelled square tiles (each resized to `size`): (size, n * (size + 4), 3) uint8."""
    from PIL import Image

    tiles = []
    for label, image in columns:
        img = (
            Image.fromarray(np.asarray(image, dtype=np.uint8))
            .convert("RGB")
            .resize((size, size), Image.BILINEAR)
        )
        tile = _label(np.asarray(img), label)
        tiles += [tile, np.full((size, 4, 3), 255, np.uint8)]
    return np.concatenate(tiles[:-1], axis=1)


def write_shape_grids(
    out_dir: str | os.PathLike,
    data_root: str | os.PathLike,
    shapes: Sequence[tuple[str, str]],
    generations: dict[str, str | os.PathLike],
    *,
    size: int = 160,
) -> list[Path]:
    """A PNG per shape: input image (from the first generation's input/) | ground truth (model.off of the
    shape folder) | each model's mesh (`generations`: label -> generate() output folder).

    Returns:
        the PNG paths, out_dir/<synset>_<model>.png.
    """
    import trimesh
    from PIL import Image

    from aonet.generate import mesh_path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for synset, model in shapes:
        columns = []
        first = Path(next(iter(generations.values())))
        inp = first / "input" / synset / f"{model}.png"
        columns.append(
            (
                "input",
                np.asarray(Image.open(inp).convert("RGB"))
                if inp.is_file()
                else np.full((size, size, 3), 255, np.uint8),
            )
        )
        gt_file = Path(data_root) / synset / model / "model.off"
        gt = trimesh.load(gt_file, force="mesh", process=False) if gt_file.is_file() else None
        columns.append(("ground truth", render_mesh(gt, size)))
        for label, gen in generations.items():
            path = mesh_path(gen, synset, model)
            mesh = trimesh.load(path, force="mesh", process=False) if Path(path).is_file() else None
            columns.append((label, render_mesh(mesh, size)))
        target = out / f"{synset}_{model}.png"
        Image.fromarray(shape_grid(columns, size)).save(target)
        paths.append(target)
    return paths


def write_report(
    out_dir: str | os.PathLike,
    *,
    title: str,
    intro: Sequence[str],
    tables: dict[str, str],
    grids: Sequence[str | os.PathLike],
    extra: Sequence[str] = (),
    warnings: Sequence[str] = (),
) -> tuple[Path, Path]:
    """Write report.md and report.html into `out_dir`.

    Args:
        title: page title. intro: paragraphs (Markdown, kept simple: plain text and `code`).
        tables: section title -> a Markdown table (e.g. `aonet.evaluate.format_table` output).
        grids: PNG paths (shown with paths relative to out_dir).
        extra: paragraphs after the tables.
        warnings: paragraphs shown first and marked "Warning" (e.g. a degraded result).

    Returns:
        (report.md, report.html) paths.
    """
    out = Path(out_dir)
    rel = [os.path.relpath(g, out) for g in grids]
    md = [f"# {title}", "", *[f"> **Warning:** {w}\n" for w in warnings], *[p + "\n" for p in intro]]
    for name, table in tables.items():
        md += [f"## {name}", "", table, ""]
    md += [
        *[p + "\n" for p in extra],
        "## Reconstructions",
        "",
        "Each row: input image | ground truth | each model's mesh (same fixed view).",
        "",
    ]
    md += [f"![{Path(r).stem}]({r})" for r in rel]
    (out / "report.md").write_text("\n".join(md) + "\n")

    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}td:first-child{text-align:left}"
        "img{display:block;margin:6px 0}.warning{background:#fff3cd;border:1px solid #e0b000;padding:6px}"
        "</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    parts += [f"<p class='warning'><strong>Warning:</strong> {html.escape(w)}</p>" for w in warnings]
    parts += [f"<p>{html.escape(p)}</p>" for p in intro]
    for name, table in tables.items():
        parts += [f"<h2>{html.escape(name)}</h2>", _md_table_to_html(table)]
    parts += [f"<p>{html.escape(p)}</p>" for p in extra]
    parts += ["<h2>Reconstructions</h2><p>Each row: input image | ground truth | each model's mesh.</p>"]
    parts += [f"<img src='{html.escape(r)}' alt='{html.escape(Path(r).stem)}'>" for r in rel]
    parts.append("</body></html>")
    (out / "report.html").write_text("\n".join(parts) + "\n")
    return out / "report.md", out / "report.html"


def _md_table_to_html(markdown: str) -> str:
    """The pipe tables of a Markdown fragment as HTML tables; other lines become paragraphs."""
    out, rows = [], []

    def flush() -> None:
        if rows:
            head, body = rows[0], rows[1:]
            out.append(
                "<table><tr>"
                + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                + "</tr>"
                + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                + "</table>"
            )
            rows.clear()

    for line in markdown.splitlines():
        s = line.strip()
        if s.startswith("|"):
            cells = [c.strip().replace("**", "") for c in s.strip("|").split("|")]
            if not all(set(c) <= set("-: ") for c in cells):
                rows.append(cells)
            continue
        flush()
        if s and not s.startswith("#"):
            out.append(f"<p>{html.escape(s)}</p>")
    flush()
    return "\n".join(out)
