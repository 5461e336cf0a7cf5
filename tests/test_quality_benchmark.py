"""The quality benchmark's difference table (`benchmarks/quality_cpu.py`, `paired_table`) on per-shape rows
written to its run folders: known shifts between variants and runs come back, the run spread is pooled over the
trained variants only, and a baseline adds no run term."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from aonet.evalrows import write_rows

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import quality_cpu  # noqa: E402

SYNSETS = ("02691156", "03001627", "04379243")


def write_variant(out: Path, run: int, variant: str, iou: np.ndarray) -> None:
    """per_shape.csv of `variant` in run `run`: 4 shapes per synset with the given IoU, other metrics derived."""
    rows = [
        {"synset": s, "category": s, "model": f"m{i}", "iou": float(v), "chamfer_l1": 0.1 * (1 - v),
         "chamfer_l1_x10": 1 - float(v), "normal_consistency": 0.5 + float(v) / 2, "fscore": float(v) / 2,
         **dict.fromkeys(("precision", "recall", "accuracy", "completeness", "seconds"), 0.0)}
        for (s, i), v in zip(((s, i) for s in SYNSETS for i in range(4)), iou, strict=True)
    ]  # fmt: skip
    folder = out / f"run{run}" / "eval" / f"all__{variant}"
    folder.mkdir(parents=True)
    write_rows(rows, folder / "per_shape.csv")


def test_difference_table_recovers_known_shifts_and_pools_runs_over_trained_variants(tmp_path):
    rng = np.random.default_rng(3)
    base = rng.uniform(0.2, 0.8, 12)
    offsets = {"none": (0.0, 0.02), "attn34": (0.05, 0.09)}  # each run's shift of every shape
    for variant, shifts in offsets.items():
        for run, shift in enumerate(shifts):
            write_variant(tmp_path, run, variant, base + shift + 0.01 * rng.standard_normal(12))
    write_variant(tmp_path, 0, "retrieval", base - 0.1)

    lines, data = quality_cpu.paired_table(tmp_path, ["retrieval", "none", "attn34"], runs=2)

    attn = data["attn34 - none"]["iou"]
    none_ret = data["none - retrieval"]["iou"]
    values = {
        v: [quality_cpu.per_shape(tmp_path, v, 2)[r] for r in range(1 if v == "retrieval" else 2)]
        for v in ("none", "attn34", "retrieval")
    }

    def run_mean(rows):  # mean of category means, written out here
        return np.mean([np.mean([r["iou"] for r in rows if r["synset"] == s]) for s in SYNSETS])

    means = {v: [run_mean(rows) for rows in runs] for v, runs in values.items()}
    assert attn["mean"] == pytest.approx(np.mean(means["attn34"]) - np.mean(means["none"]))
    assert attn["mean"] == pytest.approx(0.06, abs=0.01)
    # pooled over none and attn34 (one degree of freedom each), not over the retrieval baseline
    squares = sum((m[0] - m[1]) ** 2 / 2 for m in (means["none"], means["attn34"]))
    assert data["run_sd"]["iou"]["df"] == 2
    assert data["run_sd"]["iou"]["sd"] == pytest.approx(np.sqrt(squares / 2))
    assert attn["se_runs"] == pytest.approx(attn["run_sd"] * np.sqrt(1 / 2 + 1 / 2))
    assert none_ret["se_runs"] == pytest.approx(
        none_ret["run_sd"] * np.sqrt(1 / 2)
    )  # the baseline: no run term
    assert none_ret["mean"] == pytest.approx(0.11, abs=0.01) and none_ret["ci"][0] > 0
    assert (attn["runs_a"], attn["runs_b"], none_ret["runs_b"], attn["n"]) == (2, 2, 1, 12)
    assert any(line.startswith("| attn34 − none |") for line in lines)
    assert "2 degrees of freedom" in lines[-1]

    # a variant's own mean: shape part (stratified, by hand) plus the pooled run spread / sqrt(runs)
    own = data["variants"]["attn34"]["iou"]
    per_shape = np.mean([[r["iou"] for r in rows] for rows in values["attn34"]], axis=0)
    synsets = np.array([r["synset"] for r in values["attn34"][0]])
    se_shapes = np.sqrt(sum(per_shape[synsets == s].var(ddof=1) / 4 for s in SYNSETS)) / 3
    assert own["mean"] == pytest.approx(np.mean(means["attn34"]))
    assert own["se_shapes"] == pytest.approx(se_shapes)
    assert own["se_runs"] == pytest.approx(data["run_sd"]["iou"]["sd"] / np.sqrt(2))
    assert own["ci"][0] < own["mean"] < own["ci"][1]
    baseline = data["variants"]["retrieval"]["iou"]
    assert baseline["se_runs"] == 0.0 and baseline["mean"] == pytest.approx(means["retrieval"][0])
    table = quality_cpu.interval_table(data)
    row = next(line for line in table if line.startswith("| attn34 |"))
    assert f"{own['mean']:.3f} [{own['ci'][0]:.3f}, {own['ci'][1]:.3f}]" in row and row.endswith("| 2 |")


def test_difference_table_with_one_run_says_the_interval_covers_shapes_only(tmp_path):
    base = np.linspace(0.2, 0.8, 12)
    write_variant(tmp_path, 0, "none", base)
    write_variant(tmp_path, 0, "attn34", base + 0.03)
    lines, data = quality_cpu.paired_table(tmp_path, ["none", "attn34"], runs=1)
    attn = data["attn34 - none"]["iou"]
    assert attn["mean"] == pytest.approx(0.03) and attn["se_runs"] == 0.0
    assert data["run_sd"]["iou"]["df"] == 0 and "covers test shapes only" in lines[-1]


def test_an_out_folder_made_with_other_settings_is_refused(tmp_path):
    args = quality_cpu.parse_args(["--out", str(tmp_path), "--quick"])
    quality_cpu.check_settings(tmp_path, args)
    quality_cpu.check_settings(
        tmp_path, quality_cpu.parse_args(["--out", str(tmp_path), "--quick", "--runs", "3"])
    )
    with pytest.raises(SystemExit, match=r"other settings \(steps 100 -> 1000\).*another --out"):
        quality_cpu.check_settings(
            tmp_path, quality_cpu.parse_args(["--out", str(tmp_path), "--quick", "--steps", "1000"])
        )
