"""The paper's experiment grid: per category x variant, train -> generate -> evaluate on test; tables; ensemble.

For every category and every variant (none / attn12 / attn34 by default) a model is trained on that category
alone, its test meshes are generated and scored. Per category the variant with the best *validation* score
(the network's IoU at tau on the val points at its best checkpoint, logged by `aonet.training`; never the test
split) joins the ensemble. Optional extra per-category variants (attn1234, adain) and one all-class model per
variant feed the ablation table. Writes, under `out_dir`:

    runs/<category>/<variant>/, runs/all/<variant>/   training runs (aonet.training)
    gen/<cell>/, eval/<cell>/                         aonet.generate / aonet.evaluate outputs on test
    cells/<cell>.json                                 a finished cell's results (finished cells are skipped)
    table1.{md,csv}  ours (ensemble) beside the published 3D-R2N2 / Pix2Mesh / ONet / Salvi et al. numbers
    table2.{md,csv}  category x variant, with the selected variant per category
    table3.{md,csv}  ablations (extra variants, all-class models) against the published ablation numbers
    ensemble.json    manifest {categories: {name: run_dir}} for `aonet.reconstruct` (add a router for >1 class)
    baselines.{md,csv}  with `baselines`: paired differences against retrieval / oracle NN (`aonet.baselines`),
                     whose cells (cells/<category>__retrieval.json, ...) are also rows of Tables II and III
    experiment.json  everything above as data, and the cell counts ("progress", also while running)
Interrupted experiments resume where they stopped (training resumes from its latest checkpoint). Cells are
independent tasks run by an `aonet.executors` executor: in this process one after another (the default), one per
GPU in a process pool (`--gpus`), or on a Ray cluster (`--executor ray`); the tables do not depend on which.
"""

from __future__ import annotations

import csv
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from aonet.errors import AonetError
from aonet.executors import Executor, Progress, Resources

if TYPE_CHECKING:
    from aonet.extract import ExtractOptions

log = logging.getLogger("aonet.experiment")

#: published numbers (paper Tables I-II, ONet's paper and README), shipped with the package
PAPER_TABLES = Path(__file__).resolve().parent / "resources" / "paper_tables.csv"
#: published ablation IoUs (Salvi et al., IJCNN 2020, Table III): mean IoU over the 13 classes
PUBLISHED_ABLATIONS = {
    "adain (per category)": 0.579,
    "all-class attn12": 0.574,
    "all-class attn34": 0.587,
    "all-class attn1234": 0.567,
}
#: paper Table II method names for our variants
TABLE2_METHODS = {
    "none": "per-category no-attn",
    "attn12": "per-category attn 1-2",
    "attn34": "per-category attn 3-4",
}
METRIC_KEYS = ("iou", "chamfer_l1_x10", "chamfer_l1", "normal_consistency", "fscore")


def read_published(path: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """Rows of the published-numbers table (source, method, category, iou, chamfer_l1, chamfer_unit,
    normal_consistency): `aonet/resources/paper_tables.csv` unless another file is given."""
    p = Path(path) if path else PAPER_TABLES
    if not p.is_file():
        raise FileNotFoundError(f"{p}: published-numbers table not found")
    with p.open(newline="") as f:
        return list(csv.DictReader(f))


def _cell_name(category: str, variant: str) -> str:
    return f"{category}__{variant}"


def _val_score(run_dir: Path) -> float:
    """The network's val IoU at the run's best checkpoint (the selection criterion)."""
    from aonet.training import read_log

    summary = json.loads((run_dir / "summary.json").read_text())
    vals = [e for e in read_log(run_dir, "val") if e["step"] == summary["best_step"]]
    return float(vals[-1]["val_iou"]) if vals else float("nan")


def run_cell(
    *,
    out_dir: Path,
    data_root: str,
    category: str,
    train_categories: Sequence[str],
    eval_categories: Sequence[str],
    variant: str,
    preset: str,
    overrides: Sequence[str],
    max_steps: int | None,
    generate_options: ExtractOptions | None,
    limit: int | None,
    progress: bool,
) -> dict[str, Any]:
    """Train (or resume), generate on test and evaluate one cell (`aonet.variant.run_variant`); cached in
    cells/<cell>.json, so a finished cell is not run again."""
    from aonet.config import apply_overrides, get_config
    from aonet.fileio import atomic_write_json
    from aonet.variant import VariantDirs, run_variant

    name = _cell_name(category, variant)
    cell_file = out_dir / "cells" / f"{name}.json"
    cached = _cached_cell(out_dir, name)
    if cached is not None:
        return cached
    cfg = apply_overrides(get_config(f"{preset}+{variant}"), overrides)
    cfg.data.root = str(data_root)
    cfg.data.categories = tuple(train_categories)
    if max_steps is not None:
        cfg.train.max_steps = max_steps
    dirs = VariantDirs(
        run=out_dir / "runs" / category / variant, gen=out_dir / "gen" / name, eval=out_dir / "eval" / name
    )
    done = run_variant(
        cfg,
        dirs,
        split="test",
        categories=list(eval_categories),
        extract=generate_options,
        limit=limit,
        progress=progress,
        label=name,
    )
    result = {
        "cell": name,
        "category": category,
        "variant": variant,
        "run_dir": str(dirs.run),
        "val_iou": _val_score(dirs.run),
        "test": done.evaluation["categories"],
        "test_mean": done.evaluation["mean"],
    }
    atomic_write_json(cell_file, result)
    return result


def _cached_cell(out_dir: Path, name: str) -> dict[str, Any] | None:
    """A finished cell's results (cells/<cell>.json), or None."""
    cell_file = out_dir / "cells" / f"{name}.json"
    return json.loads(cell_file.read_text()) if cell_file.is_file() else None


def run_cell_task(spec: dict[str, Any]) -> dict[str, Any]:
    """`run_cell(**spec)`: the task an executor runs for one cell (module-level, so workers import it)."""
    return run_cell(**spec)


def cell_resources(executor: Executor, device: str) -> Resources:
    """What a cell asks of a Ray cluster: one GPU (and one CPU) when the cluster has GPUs and the cells' device
    (`train.device`) may use one, otherwise one CPU (Ray then sets OMP_NUM_THREADS=1: one cell per core). The
    local executor and the pool ignore it (a pool runs one cell per slot)."""
    gpus = getattr(executor, "cluster_gpus", lambda: 0.0)()
    if gpus > 0 and device.split(":")[0] in ("auto", "cuda"):
        return Resources(cpus=1.0, gpus=1.0)
    return Resources(cpus=1.0)


def _write_progress(out: Path, executor: Executor, cached: int, progress: Progress) -> dict[str, Any]:
    """Log the cell counts and record them in experiment.json (atomically; other keys of an earlier run kept)."""
    from aonet.fileio import atomic_write_json

    counts = {
        "executor": executor.name,
        "total": cached + progress.total,
        "done": cached + progress.done,
        "running": progress.running,
        "failed": progress.failed,
        "cached": cached,
    }
    log.info(
        f"experiment ({executor.name}): cells {counts['done']}/{counts['total']} done "
        f"({cached} cached), {progress.running} running, {progress.failed} failed"
    )
    path = out / "experiment.json"
    try:
        previous = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError, UnicodeDecodeError):
        previous = {}
    atomic_write_json(path, {**(previous if isinstance(previous, dict) else {}), "progress": counts})
    return counts


def _run_cells(
    out: Path, specs: list[dict[str, Any]], executor: Executor, resources: Resources | None
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every cell's results in `specs` order: finished cells read from cells/, the others run by `executor`
    (progress bars only in-process); the final progress counts. Raises the executor's AonetError naming the
    cells that failed (after the others finished)."""
    names = [_cell_name(spec["category"], spec["variant"]) for spec in specs]
    results = [_cached_cell(out, name) for name in names]
    todo = [i for i, r in enumerate(results) if r is None]
    if executor.name != "local":
        specs = [{**spec, "progress": False} for spec in specs]
    if resources is None:
        device = _train_device(specs[0]) if specs else "cpu"
        resources = cell_resources(executor, device)
    final: dict[str, Any] = {}

    def report(progress: Progress) -> None:
        final.update(_write_progress(out, executor, len(specs) - len(todo), progress))

    report(Progress(total=len(todo)))
    ran = executor.map(
        run_cell_task,
        [specs[i] for i in todo],
        resources=resources,
        labels=[names[i] for i in todo],
        on_progress=report,
    )
    for i, result in zip(todo, ran, strict=True):
        results[i] = result
    return results, final


def _train_device(spec: dict[str, Any]) -> str:
    """The cells' train.device (their preset with the overrides)."""
    from aonet.config import apply_overrides, get_config

    return apply_overrides(get_config(spec["preset"]), spec["overrides"]).train.device


def run_experiment(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    categories: Sequence[str] | None = None,
    variants: Sequence[str] = ("none", "attn12", "attn34"),
    extra_variants: Sequence[str] = (),
    all_class: bool = False,
    preset: str = "onet",
    overrides: Sequence[str] = (),
    max_steps: int | None = None,
    generate_options: ExtractOptions | None = None,
    limit: int | None = None,
    baselines: Sequence[str] = (),
    retrieval_encoder: str | None = None,
    router: str | os.PathLike | None = None,
    progress: bool = True,
    executor: Executor | Literal["local", "ray"] = "local",
    resources: Resources | None = None,
) -> dict[str, Any]:
    """Run (or resume) the grid and write the tables and the ensemble manifest (layout in the module docstring).

    Args:
        data_root: dataset in ONet's layout with train/val/test lists.
        out_dir: experiment folder.
        categories: names or synsets (default: every category of the dataset).
        variants: model variants the ensemble chooses from (presets composed as f"{preset}+{variant}").
        extra_variants: per-category ablation variants (e.g. attn1234, adain), never selected.
        all_class: also train one model per variant on all categories (the "specialisation" ablation).
        preset: training preset (onet, paper, tiny, ...). overrides: `section.field=value` strings.
        max_steps: override train.max_steps of every run.
        generate_options: `aonet.extract.ExtractOptions` (default: ONet's, fp32).
        limit: test shapes per category (None = all).
        baselines: baseline kinds of `aonet.baselines` ("retrieval", "oracle"; "retrieval" with a `router` adds
            "retrieval-router"), scored on the same test shapes after the cells; rows of Tables II-III, never
            selected. retrieval_encoder: the variant whose encoder retrieval uses (default: none).
        router: a trained router run folder to put in the manifest (needed by the reconstructor for >1 class).
        executor: runs the cells (`aonet.executors`): "local" (one after another in this process, the default),
            "ray" (a new local Ray cluster, shut down after), or an executor the caller made and closes
            (`make_executor(...)`: a Ray cluster to join, a GPU pool). Every executor gives the same cells, tables
            and ensemble.json; finished cells are read from cells/ and not dispatched again.
        resources: what each cell asks of a Ray cluster (default `cell_resources`: one GPU per cell on a GPU
            cluster, else one CPU).

    Progress: the cell counts (done / running / failed, "cached" = finished before this call) are logged and
    written to experiment.json's "progress" whenever they change, while the grid runs.

    Returns:
        {"cells": [...], "selected": {category: variant}, "ensemble": {...}, "tables": {...paths},
        "progress": {...}}.

    Raises:
        AonetError: bad arguments; cells that failed (after every other cell finished; named in the message).
    """
    from aonet.config import VARIANTS
    from aonet.data import ShapeNetDataset

    data_root = str(data_root)
    out = Path(out_dir)
    for v in (*variants, *extra_variants):
        if v not in VARIANTS:
            raise AonetError(f"unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    if not variants:
        raise AonetError("no variants to compare")
    from aonet.config import apply_overrides, get_config

    for v in (*variants, *extra_variants):  # bad overrides are refused here, before any cell is dispatched
        apply_overrides(get_config(f"{preset}+{v}"), overrides)
    from aonet.baselines import check_baselines

    baselines = check_baselines(
        baselines, router=router, variants=(*variants, *extra_variants), retrieval_encoder=retrieval_encoder
    )
    probe = ShapeNetDataset(data_root, "test", list(categories) if categories else None, n_points=1)
    synsets = probe.categories
    names = probe.category_names
    out.mkdir(parents=True, exist_ok=True)
    common = dict(
        out_dir=out,
        data_root=data_root,
        preset=preset,
        overrides=list(overrides),
        max_steps=max_steps,
        generate_options=generate_options,
        limit=limit,
        progress=progress,
    )
    specs = [
        dict(category=names[synset], train_categories=[synset], eval_categories=[synset], variant=variant)
        for synset in synsets
        for variant in (*variants, *extra_variants)
    ]
    n_grid = len(specs)
    if all_class:
        for variant in variants if "attn1234" not in extra_variants else (*variants, "attn1234"):
            specs.append(
                dict(category="all", train_categories=synsets, eval_categories=synsets, variant=variant)
            )
    if isinstance(executor, str):
        from aonet.executors import make_executor

        with make_executor(executor) as made:  # type: ignore[arg-type]
            finished, progress_counts = _run_cells(out, [{**common, **s} for s in specs], made, resources)
    else:
        finished, progress_counts = _run_cells(out, [{**common, **s} for s in specs], executor, resources)
    cells, all_cells = finished[:n_grid], finished[n_grid:]

    # ---- selection on validation, per category
    selected: dict[str, dict[str, Any]] = {}
    for synset in synsets:
        options = [c for c in cells if c["category"] == names[synset] and c["variant"] in variants]
        best = max(options, key=lambda c: c["val_iou"] if c["val_iou"] == c["val_iou"] else -1.0)
        selected[synset] = best
    from aonet.baselines import run_baselines

    baseline_cells = run_baselines(
        out, data_root, synsets, names, baselines=baselines, cells=cells, all_cells=all_cells, selected=selected,
        router=router, retrieval_encoder=retrieval_encoder, limit=limit, progress=progress,
    )  # fmt: skip
    from aonet.ensemble import write_manifest

    manifest = write_manifest(
        out / "ensemble.json",
        {s: os.path.relpath(c["run_dir"], out) for s, c in selected.items()},
        router=os.path.relpath(router, out) if router else None,
        fallback=os.path.relpath(all_cells[0]["run_dir"], out) if all_cells else None,
    )
    published = read_published()
    tables = {
        "table1": _write_table1(out, synsets, names, selected, published),
        "table2": _write_table2(out, synsets, names, cells, variants, selected, published, baseline_cells),
        "table3": _write_table3(
            out, synsets, names, cells, all_cells, selected, extra_variants, baseline_cells
        ),
    }
    if baseline_cells:
        from aonet.baselines import write_paired_table

        tables["baselines"] = write_paired_table(
            out, synsets, names, cells=cells, all_cells=all_cells, selected=selected,
            baseline_cells=baseline_cells, variants=variants,
        )  # fmt: skip
    result = {
        "cells": cells,
        "all_class": all_cells,
        "selected": {names[s]: c["variant"] for s, c in selected.items()},
        "baselines": baseline_cells,
        "ensemble": str(manifest),
        "tables": tables,
        "progress": progress_counts,
    }
    from aonet.fileio import atomic_write_json

    atomic_write_json(out / "experiment.json", result)
    return result


# ------------------------------------------------------------------------------------------------ tables


def _cell(estimate: dict[str, Any] | None, digits: int = 3) -> str:
    if not estimate or estimate.get("mean") is None or estimate["mean"] != estimate["mean"]:
        return "–"
    text = f"{estimate['mean']:.{digits}f}"
    if estimate.get("ci"):
        text += f" [{estimate['ci'][0]:.{digits}f}, {estimate['ci'][1]:.{digits}f}]"
    return text


def _mean(values: list[float]) -> float:
    values = [v for v in values if v == v]
    return sum(values) / len(values) if values else float("nan")


def _write(
    out: Path,
    stem: str,
    title: str,
    header: list[str],
    rows: list[list[str]],
    notes: list[str],
    csv_header: list[str],
    csv_rows: list[list[Any]],
) -> dict[str, str]:
    md = [
        f"## {title}",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|",
    ]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", *notes]
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")
    with (out / f"{stem}.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(csv_header)
        w.writerows(csv_rows)
    return {"md": str(out / f"{stem}.md"), "csv": str(out / f"{stem}.csv")}


_UNITS = (
    "Ours: IoU of the extracted mesh on the GT occupancy points; Chamfer-L1 ×10 (ONet's table unit: "
    "10 × mean nearest-neighbour distance, normalised frame with longest bbox side 1); NC = normal "
    "consistency; F@1% = F-score at 1% of the unit cube side. Cells: mean [95% bootstrap interval]."
)


_BASELINE_NOTE = (
    "Baselines (labelled, never selected; `aonet.baselines`): retrieval = the mesh of the training shape whose "
    "image is nearest in a fixed encoder's code space; oracle NN = the training shape of best IoU against each "
    "test shape's GT (an upper bound for any retrieval); same test shapes; paired differences in baselines.md."
)


def _write_table1(out, synsets, names, selected, published) -> dict[str, str]:
    methods = ["3D-R2N2", "Pix2Mesh", "ONet", "Salvi2020-ensemble"]
    pub = {(r["method"], r["category"]): r for r in published if r["source"] == "paper Table I"}
    header = (
        ["category"]
        + [f"{m} IoU / CD / NC (published, not re-run)" for m in methods]
        + ["ours: variant", "ours IoU", "ours Chamfer-L1 ×10", "ours NC", "ours F@1%"]
    )
    rows, csv_rows = [], []
    ours_means: dict[str, list[float]] = {k: [] for k in METRIC_KEYS}
    for s in [*synsets, "mean"]:
        label = names.get(s, s)
        row = [label if s != "mean" else "**mean**"]
        for m in methods:
            r = pub.get((m, label))
            row.append(
                f"{float(r['iou']):.3f} / {float(r['chamfer_l1']):.3f} / {float(r['normal_consistency']):.3f}"
                if r
                else "–"
            )
        if s == "mean":
            est = {k: {"mean": _mean(v)} for k, v in ours_means.items()}
            variant = ""
        else:
            cell = selected[s]
            est = cell["test"].get(s, {})
            variant = cell["variant"]
            for k in METRIC_KEYS:
                ours_means[k].append(est.get(k, {}).get("mean", float("nan")))
        row += [variant] + [
            _cell(est.get(k)) for k in ("iou", "chamfer_l1_x10", "normal_consistency", "fscore")
        ]
        rows.append(row)
        csv_rows.append(
            [label, variant]
            + [est.get(k, {}).get("mean") for k in METRIC_KEYS]
            + [est.get(k, {}).get("ci") for k in METRIC_KEYS]
            + [
                pub.get((m, label), {}).get(f)
                for m in methods
                for f in ("iou", "chamfer_l1", "normal_consistency")
            ]
        )
    notes = [
        "Published columns are copied from the papers (paper Table I; `aonet/resources/paper_tables.csv`): "
        "**published, not re-run**, on real ShapeNet. Their Chamfer-L1 is ×10 for 3D-R2N2 / Pix2Mesh / ONet; "
        "the Salvi et al. column is as printed in their paper (unit unclear, apparently raw).",
        "Ours: the per-category variant chosen on the validation split, evaluated on this dataset's test split "
        "(if it is synthetic, the numbers are not comparable with the published ones).",
        _UNITS,
    ]
    csv_header = [
        "category",
        "variant",
        *[f"ours_{k}" for k in METRIC_KEYS],
        *[f"ours_{k}_ci" for k in METRIC_KEYS],
        *[f"published_{m}_{f}" for m in methods for f in ("iou", "chamfer_l1", "nc")],
    ]
    return _write(
        out,
        "table1",
        "Table I — single-image reconstruction, ours vs published",
        header,
        rows,
        notes,
        csv_header,
        csv_rows,
    )


def _write_table2(
    out, synsets, names, cells, variants, selected, published, baseline_cells=()
) -> dict[str, str]:
    from aonet.baselines import table2_mean_rows, table2_rows

    pub = {(r["method"], r["category"]): r for r in published if r["source"] == "paper Table II"}
    header = [
        "category",
        "variant",
        "val IoU (selection)",
        "test IoU",
        "Chamfer-L1 ×10",
        "NC",
        "F@1%",
        "published IoU (paper Table II, not re-run)",
    ]
    rows, csv_rows = [], []
    for s in synsets:
        for c in cells:
            if c["category"] != names[s] or c["variant"] not in variants:
                continue
            est = c["test"].get(s, {})
            chosen = selected[s]["cell"] == c["cell"]
            p = pub.get((TABLE2_METHODS.get(c["variant"], ""), names[s]))
            rows.append(
                [names[s], c["variant"] + (" ✓" if chosen else ""), f"{c['val_iou']:.3f}"]
                + [_cell(est.get(k)) for k in ("iou", "chamfer_l1_x10", "normal_consistency", "fscore")]
                + [f"{float(p['iou']):.3f}" if p else "–"]
            )
            csv_rows.append(
                [names[s], c["variant"], chosen, c["val_iou"]]
                + [est.get(k, {}).get("mean") for k in METRIC_KEYS]
                + [est.get(k, {}).get("ci") for k in METRIC_KEYS]
                + [p["iou"] if p else None]
            )
        extra, extra_csv = table2_rows(baseline_cells, s, names[s])
        rows, csv_rows = rows + extra, csv_rows + extra_csv
    for v in variants:
        vals = [
            c["test"].get(s, {}).get("iou", {}).get("mean", float("nan"))
            for s in synsets
            for c in cells
            if c["category"] == names[s] and c["variant"] == v
        ]
        p = pub.get((TABLE2_METHODS.get(v, ""), "mean"))
        rows.append(
            ["**mean**", v, "", f"{_mean(vals):.3f}", "", "", "", f"{float(p['iou']):.3f}" if p else "–"]
        )
    rows += table2_mean_rows(baseline_cells, synsets, names)
    notes = ["✓ = chosen for the ensemble by the validation IoU (never by test).", _UNITS]
    if baseline_cells:
        notes.insert(1, _BASELINE_NOTE)
    csv_header = [
        "category",
        "variant",
        "selected",
        "val_iou",
        *METRIC_KEYS,
        *[f"{k}_ci" for k in METRIC_KEYS],
        "published_iou",
    ]
    return _write(
        out, "table2", "Table II — per-category models by variant", header, rows, notes, csv_header, csv_rows
    )


def _write_table3(
    out, synsets, names, cells, all_cells, selected, extra_variants, baseline_cells=()
) -> dict[str, str]:
    from aonet.baselines import table3_rows

    header = [
        "model",
        "mean IoU",
        "mean Chamfer-L1 ×10",
        "mean NC",
        "published IoU (paper Table III, not re-run)",
    ]
    rows, csv_rows = [], []

    def add(label: str, ests: list[dict[str, Any]], published: float | None) -> None:
        means = {k: _mean([e.get(k, {}).get("mean", float("nan")) for e in ests]) for k in METRIC_KEYS}
        rows.append(
            [
                label,
                f"{means['iou']:.3f}",
                f"{means['chamfer_l1_x10']:.3f}",
                f"{means['normal_consistency']:.3f}",
                f"{published:.3f}" if published is not None else "–",
            ]
        )
        csv_rows.append([label, *[means[k] for k in METRIC_KEYS], published])

    add("per-category ensemble (selected on val)", [selected[s]["test"].get(s, {}) for s in synsets], 0.600)
    for v in extra_variants:
        ests = [
            c["test"].get(s, {})
            for s in synsets
            for c in cells
            if c["category"] == names[s] and c["variant"] == v
        ]
        add(f"{v} (per category)", ests, PUBLISHED_ABLATIONS.get(f"{v} (per category)"))
    for c in all_cells:
        add(
            f"all-class {c['variant']}",
            [c["test"].get(s, {}) for s in synsets],
            PUBLISHED_ABLATIONS.get(f"all-class {c['variant']}"),
        )
    for label, ests in table3_rows(baseline_cells, synsets, names):
        add(label, ests, None)
    notes = [
        "Means are unweighted over categories. Published: Salvi et al. Table III (ensemble: Table I), "
        "real ShapeNet, not re-run.",
        _UNITS,
    ]
    if baseline_cells:
        notes.insert(1, _BASELINE_NOTE)
    return _write(
        out,
        "table3",
        "Table III — ablations",
        header,
        rows,
        notes,
        ["model", *[f"mean_{k}" for k in METRIC_KEYS], "published_iou"],
        csv_rows,
    )
