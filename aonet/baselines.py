"""The retrieval baselines as cells of the experiment grid: predictions, scores, table rows and paired differences.

A baseline cell is scored like a model cell of `aonet.experiment` (same test shapes, same `limit`, same
evaluation) into ``gen/<cell>/`` and ``eval/<cell>/``, and cached in ``cells/<cell>.json``; it is never selected
into the ensemble. Kinds (`aonet.retrieval`):

- ``retrieval``: each test image gets the mesh of the training shape whose image is nearest in the code space of
  a trained model's encoder. Which encoder: the ``none`` variant's (the paper's plain ResNet-18, no attention),
  unless another is asked for; if ``none`` is not trained, the category's selected variant. A fixed encoder keeps
  the baseline the same whichever variant wins on validation, and "none - retrieval" then measures what the
  decoder adds over a lookup with the very features that condition it (Tatarchenko et al., CVPR 2019).
- ``retrieval-router``: the same with the router's backbone (`train-router`, trained from scratch as a category
  classifier: an ImageNet-free embedding that never saw a 3-D target); run when a router is given.
- ``oracle``: the training shape with the best IoU against each test shape's GT (`aonet.retrieval.oracle_nn`),
  an upper bound for any retrieval; the ``retrieval`` picks are always among its candidates, so oracle >=
  retrieval on every shape.

Per category the pool is that category's training split; for the all-class cells every category's.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from aonet.errors import AonetError

log = logging.getLogger("aonet.baselines")

__all__ = [
    "BASELINES",
    "baseline_label",
    "check_baselines",
    "run_baseline_cell",
    "run_baselines",
    "table2_mean_rows",
    "table2_rows",
    "table3_rows",
    "write_paired_table",
]

BASELINES = ("retrieval", "retrieval-router", "oracle")
"""Baseline kinds, in the order they run (the oracle includes the retrieval's picks)."""
DEFAULT_ENCODER = "none"
"""The variant whose encoder embeds the images for ``retrieval`` (see the module docstring)."""


def check_baselines(
    baselines: Sequence[str],
    *,
    router: str | os.PathLike | None,
    variants: Sequence[str],
    retrieval_encoder: str | None = None,
) -> list[str]:
    """The baseline kinds to run, in `BASELINES` order; ``retrieval`` with a router adds ``retrieval-router``.

    Checked before any cell runs. Raises:
        AonetError: an unknown kind, ``retrieval-router`` without a router (or a router folder without
            router.json), a `retrieval_encoder` that is not among the trained `variants`.
    """
    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise AonetError(f"--baselines: unknown {unknown[0]!r}; choose from {', '.join(BASELINES)}")
    wanted = set(baselines)
    if router is not None and "retrieval" in wanted:
        wanted.add("retrieval-router")
    if "retrieval-router" in wanted:
        if router is None:
            raise AonetError("--baselines retrieval-router: needs --router (a `train-router` folder)")
        if not (Path(router) / "router.json").is_file():
            raise AonetError(
                f"--router {router}: not a router folder (no router.json; made by `aonet train-router`)"
            )
    if retrieval_encoder is not None and retrieval_encoder not in variants:
        raise AonetError(
            f"--retrieval-encoder {retrieval_encoder!r}: not a trained variant (choose from {', '.join(variants)})"
        )
    return [b for b in BASELINES if b in wanted]


def baseline_label(cell: dict[str, Any]) -> str:
    """How tables name a baseline cell, e.g. "retrieval (baseline; encoder: none)"."""
    kind = cell["variant"]
    if kind == "oracle":
        return "oracle NN (baseline; upper bound of retrieval)"
    if kind == "retrieval-router":
        return "retrieval (baseline; router features)"
    return f"retrieval (baseline; encoder: {cell.get('embedder_variant')})"


# ------------------------------------------------------------------------------------------------ cells


def run_baseline_cell(
    *,
    out_dir: Path,
    data_root: str,
    category: str,
    kind: str,
    train_categories: Sequence[str],
    eval_categories: Sequence[str],
    embedder: str | None,
    embedder_variant: str | None = None,
    limit: int | None,
    n_samples: int = 100_000,
    progress: bool = True,
) -> dict[str, Any]:
    """Write one baseline's test predictions into gen/<cell>/ and score them into eval/<cell>/ (`aonet.evaluate`,
    as `aonet.experiment.run_cell` scores a model); cached in cells/<cell>.json, recomputed only when the embedder,
    `limit`, `n_samples` or (oracle) the retrieval picks it includes differ from the cached ones (eval/<cell>/
    rows are kept where the meshes did not change, as `aonet.evaluate` resumes). Arguments are plain values, so an
    executor can ship them.

    Args:
        out_dir: the experiment folder. data_root: the dataset. category: the cell's row name ("all" for the
            all-class cells). kind: one of `BASELINES`.
        train_categories: synsets of the training pool; eval_categories: synsets of the test shapes.
        embedder: "model:RUN" / "router:ROUTER" (`aonet.retrieval.embedder_from_spec`) for the retrievals; None for
            the oracle, which includes the picks of gen/<category>__retrieval when they are there.
        embedder_variant: the variant whose run `embedder` names (recorded for the tables).
        limit: test shapes per category (the cells' limit). n_samples: evaluation samples per mesh.

    Returns:
        {"cell", "category", "variant": kind, "baseline": True, "embedder", "embedder_variant", "settings",
        "val_iou": NaN, "test": per-category estimates, "test_mean", "n_train_shapes"}.
    """
    from aonet.evaluate import evaluate
    from aonet.fileio import atomic_write_json
    from aonet.retrieval import embedder_from_spec, oracle_nn, retrieve

    if kind not in BASELINES:
        raise AonetError(f"unknown baseline {kind!r}; choose from {', '.join(BASELINES)}")
    name = f"{category}__{kind}"
    cell_file = out_dir / "cells" / f"{name}.json"
    include = None
    picks = out_dir / "gen" / f"{category}__retrieval" / "retrieval.json"
    if kind == "oracle" and picks.is_file():
        include = {tuple(t): tuple(r) for t, r in json.loads(picks.read_text())["pairs"]}
    included = hashlib.sha1(repr(sorted(include.items())).encode()).hexdigest() if include else None
    settings = {"embedder": embedder, "limit": limit, "n_samples": n_samples, "include": included}
    rescore = False
    if cell_file.is_file():
        cached = json.loads(cell_file.read_text())
        if cached.get("settings") == settings:
            return cached
        log.info(f"[{name}] cached with other settings ({cached.get('settings')}): computing it again")
        recorded = cached.get("settings") or {}
        rescore = bool(recorded) and (recorded.get("limit"), recorded.get("n_samples")) != (limit, n_samples)
    gen, scores = out_dir / "gen" / name, out_dir / "eval" / name
    common = dict(categories=list(eval_categories), train_categories=list(train_categories), limit=limit)
    if kind == "oracle":
        log.info(f"[{name}] oracle nearest neighbour on the training split -> {gen}")
        picked = oracle_nn(data_root, gen, include=include, **common)
    else:
        assert embedder is not None, "a retrieval needs an embedder"
        log.info(f"[{name}] retrieval with {embedder} -> {gen}")
        picked = retrieve(embedder_from_spec(embedder), data_root, gen, **common)
    summary = evaluate(
        gen, data_root, "test", scores, categories=list(eval_categories), n_samples=n_samples, limit=limit,
        overwrite=rescore, progress=progress,
    )  # fmt: skip
    result = {
        "cell": name, "category": category, "variant": kind, "baseline": True, "embedder": embedder,
        "embedder_variant": embedder_variant, "settings": settings, "val_iou": float("nan"),
        "test": summary["categories"], "test_mean": summary["mean"], "n_train_shapes": picked["n_train_shapes"],
    }  # fmt: skip
    atomic_write_json(cell_file, result)
    return result


def _encoder_cell(
    cells: Sequence[dict[str, Any]], wanted: str | None, fallback: dict[str, Any]
) -> dict[str, Any]:
    """The cell whose run embeds the images: variant `wanted` (default `DEFAULT_ENCODER`) if trained, else
    `fallback` (the category's selected cell)."""
    variant = wanted or DEFAULT_ENCODER
    return next((c for c in cells if c["variant"] == variant), fallback)


def run_baselines(
    out_dir: Path,
    data_root: str,
    synsets: Sequence[str],
    names: dict[str, str],
    *,
    baselines: Sequence[str],
    cells: Sequence[dict[str, Any]],
    all_cells: Sequence[dict[str, Any]],
    selected: dict[str, dict[str, Any]],
    router: str | os.PathLike | None,
    retrieval_encoder: str | None,
    limit: int | None,
    progress: bool,
) -> list[dict[str, Any]]:
    """Every baseline cell of an experiment (checked `baselines`, `check_baselines`): per category, then all-class
    when the experiment has all-class cells. Runs them in this process, one after another."""
    done = []
    scopes = [(names[s], [s], [c for c in cells if c["category"] == names[s]], selected[s]) for s in synsets]
    if all_cells:
        scopes.append(("all", list(synsets), list(all_cells), all_cells[0]))
    for category, pool, scope_cells, fallback in scopes:
        encoder = _encoder_cell(scope_cells, retrieval_encoder, fallback)
        for kind in baselines:
            spec, variant = {
                "retrieval": (f"model:{encoder['run_dir']}", encoder["variant"]),
                "retrieval-router": (f"router:{router}", None),
                "oracle": (None, None),
            }[kind]
            done.append(
                run_baseline_cell(
                    out_dir=out_dir,
                    data_root=data_root,
                    category=category,
                    kind=kind,
                    train_categories=pool,
                    eval_categories=pool,
                    embedder=spec,
                    embedder_variant=variant,
                    limit=limit,
                    progress=progress,
                )
            )
    return done


# ------------------------------------------------------------------------------------------------ tables


def table2_rows(
    baseline_cells: Sequence[dict[str, Any]], synset: str, name: str
) -> tuple[list[list[str]], list[list[Any]]]:
    """Markdown and CSV rows of `aonet.experiment`'s Table II for one category's baselines (variant column
    "<label>" in Markdown, "baseline:<kind>" in CSV; no validation score, never selected)."""
    from aonet.experiment import METRIC_KEYS, _cell

    rows, csv_rows = [], []
    for c in baseline_cells:
        if c["category"] != name:
            continue
        est = c["test"].get(synset, {})
        rows.append(
            [name, baseline_label(c), "–"]
            + [_cell(est.get(k)) for k in ("iou", "chamfer_l1_x10", "normal_consistency", "fscore")]
            + ["–"]
        )
        csv_rows.append(
            [name, f"baseline:{c['variant']}", False, None]
            + [est.get(k, {}).get("mean") for k in METRIC_KEYS]
            + [est.get(k, {}).get("ci") for k in METRIC_KEYS]
            + [None]
        )
    return rows, csv_rows


def table2_mean_rows(
    baseline_cells: Sequence[dict[str, Any]], synsets: Sequence[str], names: dict[str, str]
) -> list[list[str]]:
    """The "mean" rows of Table II for the per-category baselines: mean test IoU over categories."""
    from aonet.experiment import _mean

    rows = []
    for kind in BASELINES:
        mine = [c for c in baseline_cells if c["variant"] == kind and c["category"] != "all"]
        if mine:
            ious = [c["test"].get(s, {}).get("iou", {}).get("mean", float("nan")) for s in synsets for c in mine
                    if c["category"] == names[s]]  # fmt: skip
            label = {
                "retrieval": "retrieval",
                "retrieval-router": "retrieval, router",
                "oracle": "oracle NN",
            }[kind]
            label += " (baseline)"
            rows.append(["**mean**", label, "", f"{_mean(ious):.3f}", "", "", "", "–"])
    return rows


def table3_rows(
    baseline_cells: Sequence[dict[str, Any]], synsets: Sequence[str], names: dict[str, str]
) -> list[tuple[str, list[dict[str, Any]]]]:
    """(label, per-category estimates) of Table III's baseline rows: each kind per category, then all-class."""
    rows = []
    for kind in BASELINES:
        mine = {c["category"]: c for c in baseline_cells if c["variant"] == kind}
        per_category = [mine[names[s]]["test"].get(s, {}) for s in synsets if names[s] in mine]
        if per_category:
            first = next(c for category, c in mine.items() if category != "all")
            rows.append((f"{baseline_label(first)}, per category", per_category))
        if "all" in mine:
            everywhere = [mine["all"]["test"].get(s, {}) for s in synsets]
            rows.append((f"all-class {baseline_label(mine['all'])}", everywhere))
    return rows


def _rows(out_dir: Path, cells: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The per-shape rows of cells (their eval/<cell>/per_shape.csv files, concatenated)."""
    from aonet.evalrows import CSV_NAME, read_rows

    return [row for c in cells for row in read_rows(out_dir / "eval" / c["cell"] / CSV_NAME)]


def _comparisons(
    synsets: Sequence[str],
    names: dict[str, str],
    cells: Sequence[dict[str, Any]],
    all_cells: Sequence[dict[str, Any]],
    selected: dict[str, dict[str, Any]],
    baseline_cells: Sequence[dict[str, Any]],
    variants: Sequence[str],
) -> list[tuple[str, list[dict[str, Any]], list[dict[str, Any]]]]:
    """(label "a − b", cells of a, cells of b): per category (cells of every category together), then all-class."""
    per_category = {
        "ensemble (selected on val)": [selected[s] for s in synsets],
        **{
            v: [c for s in synsets for c in cells if c["category"] == names[s] and c["variant"] == v]
            for v in variants
        },
    }
    pairs = []
    for kind in BASELINES:
        mine = [
            c for s in synsets for c in baseline_cells if c["category"] == names[s] and c["variant"] == kind
        ]
        everywhere = [c for c in baseline_cells if c["category"] == "all" and c["variant"] == kind]
        if mine and kind == "oracle":
            pairs.append(
                ("oracle NN − ensemble (selected on val)", mine, per_category["ensemble (selected on val)"])
            )
        elif mine:
            pairs += [(f"{a} − {kind}", a_cells, mine) for a, a_cells in per_category.items()]
        if everywhere and all_cells and kind == "oracle":
            pairs.append(
                (f"all-class oracle NN − all-class {all_cells[0]['variant']}", everywhere, [all_cells[0]])
            )
        elif everywhere:
            pairs += [(f"all-class {c['variant']} − all-class {kind}", [c], everywhere) for c in all_cells]
    return pairs


def write_paired_table(
    out_dir: Path,
    synsets: Sequence[str],
    names: dict[str, str],
    *,
    cells: Sequence[dict[str, Any]],
    all_cells: Sequence[dict[str, Any]],
    selected: dict[str, dict[str, Any]],
    baseline_cells: Sequence[dict[str, Any]],
    variants: Sequence[str],
    n_resamples: int = 10_000,
) -> dict[str, str]:
    """baselines.{md,csv}: paired differences a − b over the same test shapes (`aonet.compare.compare_rows`):
    the ensemble and every variant against each retrieval, the oracle against the ensemble; all-class likewise.

    Returns:
        {"md": path, "csv": path}.
    """
    import csv

    from aonet.compare import COMPARED_METRICS, compare_rows

    header = ["a − b", *[f"Δ {label} [95%] (p)" for _, label in COMPARED_METRICS], "shapes"]
    md = [
        "## Baselines — paired differences over the same test shapes",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|",
    ]
    csv_rows: list[list[Any]] = []
    for label, a_cells, b_cells in _comparisons(
        synsets, names, cells, all_cells, selected, baseline_cells, variants
    ):
        result = compare_rows(_rows(out_dir, a_cells), _rows(out_dir, b_cells), n_resamples=n_resamples)
        texts = []
        for metric, _ in COMPARED_METRICS:
            r = result[metric]
            low, high = r["ci"]
            texts.append(
                "–"
                if math.isnan(r["mean"])
                else f"{r['mean']:+.3f} [{low:+.3f}, {high:+.3f}] ({r['p_value']:.3g})"
            )
            csv_rows.append([label, metric, r["a"], r["b"], r["mean"], *r["ci"], r["p_value"], r["n"]])
        md.append(f"| {label} | " + " | ".join(texts) + f" | {result['iou']['n']} |")
    md += [
        "",
        "Δ = mean over categories of the category means of per-shape differences a − b, on the same test shapes "
        f"(same --limit); [95% bootstrap interval resampling shapes within each category, {n_resamples} "
        "resamples], (two-sided sign-flip permutation p-value). Chamfer: lower is better, so a negative Δ favours "
        "a. The intervals cover test-shape sampling only, not the spread between training seeds.",
        "Baselines (`aonet.baselines`): retrieval = the mesh of the training shape whose image is nearest in a "
        "fixed encoder's code space; oracle NN = the training shape of best IoU against each test shape's GT "
        "(an upper bound for any retrieval). They are never selected into the ensemble.",
    ]
    (out_dir / "baselines.md").write_text("\n".join(md) + "\n")
    with (out_dir / "baselines.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["comparison", "metric", "a", "b", "mean_difference", "ci_low", "ci_high", "p_value", "pairs"]
        )
        writer.writerows(csv_rows)
    return {"md": str(out_dir / "baselines.md"), "csv": str(out_dir / "baselines.csv")}
