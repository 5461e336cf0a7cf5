"""Paired comparison of two predictions over the same test shapes: per-shape differences, their mean, a
stratified bootstrap interval and a sign-flip permutation p-value.

Two variants scored on the same shapes share each shape's difficulty, which dominates the spread of per-shape
scores; overlapping marginal intervals say little about their difference. The difference d_i = a_i - b_i of
each shape removes that shared part: var(mean d) = (var a + var b - 2 cov(a, b)) / n. The statistic is the
mean over categories of the category means of d (ONet's "mean" row, as `aonet.evaluate.summarize`), the
bootstrap resamples shapes within each category (stratified) and the permutation test flips the sign of each
d_i (exchangeable under "no difference"). Both are conditional on the two trained models: they measure
test-set sampling error, not the spread between training runs with other seeds. Pairs with a NaN on either
side (IoU of a shape empty in both prediction and GT, undefined) are dropped. `compare_evaluations` applies it
to two `aonet eval` folders (`aonet compare EVAL_A EVAL_B`).

`difference_over_runs` adds the spread between training runs, for variants trained several times (seeds) and
scored on the same shapes: its interval covers test-shape sampling and training-run variance together.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aonet.errors import AonetError

__all__ = [
    "COMPARED_METRICS",
    "PairedDifference",
    "RunsDifference",
    "compare_evaluation_runs",
    "compare_evaluations",
    "compare_rows",
    "difference_over_runs",
    "evaluation_rows",
    "format_comparison",
    "paired_difference",
    "paired_rows",
    "pooled_run_sd",
    "run_matrix",
    "run_means",
]

COMPARED_METRICS = (("iou", "IoU ↑"), ("chamfer_l1_x10", "Chamfer-L1 ×10 ↓"), ("normal_consistency", "NC ↑"),
                    ("fscore", "F@1% ↑"))  # fmt: skip
"""(per_shape.csv column, label) of the metrics `compare_rows` compares by default."""
SETTINGS_COMPARED = ("data", "split", "n_samples", "fscore_threshold")
"""eval_settings.json entries two compared evaluations must share (the seed may differ)."""


@dataclass(frozen=True)
class PairedDifference:
    """Mean difference a - b with its interval (the units of the metric compared).

    Attributes:
        mean: mean over strata of the stratum means of d = a - b.
        ci: (low, high) percentile bootstrap interval of `mean` at `confidence`.
        p_value: two-sided sign-flip permutation p-value of `mean` != 0, in (0, 1].
        n: pairs used (NaN pairs dropped). n_strata: strata with at least one pair.
        sd: standard deviation of d over all pairs (ddof 1).
        correlation: Pearson correlation of a and b over the pairs (the share of shape variance a pairing removes).
        confidence: interval coverage. n_resamples: bootstrap and permutation draws.
    """

    mean: float
    ci: tuple[float, float]
    p_value: float
    n: int
    n_strata: int
    sd: float
    correlation: float
    confidence: float
    n_resamples: int

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ci": list(self.ci)}


def _strata_of(a: np.ndarray, b: np.ndarray, strata: Sequence[Any] | None) -> list[np.ndarray]:
    """Differences a - b per stratum (sorted stratum order), NaN pairs dropped, empty strata left out."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise AonetError(
            f"paired_difference: a and b must be 1-D of equal length, got {a.shape} and {b.shape}"
        )
    labels = np.zeros(len(a), dtype=np.int64) if strata is None else np.asarray(strata)
    if len(labels) != len(a):
        raise AonetError(f"paired_difference: {len(labels)} strata labels for {len(a)} pairs")
    keep = ~(np.isnan(a) | np.isnan(b))
    groups = [(a - b)[keep & (labels == s)] for s in sorted(set(labels[keep].tolist()))]
    return [g for g in groups if len(g)]


def paired_difference(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    strata: Sequence[Any] | None = None,
    *,
    n_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> PairedDifference:
    """Paired mean difference of `a` - `b` (one value per shape, same order), stratified by `strata`.

    Args:
        a, b: (n,) per-shape scores of two predictions of the same shapes (NaN = undefined, dropped pairwise).
        strata: (n,) labels (e.g. categories); None = one stratum (the instance mean).
        n_resamples: bootstrap resamples and sign-flip draws (memory: n_resamples x largest stratum x 8 bytes).
        confidence: interval coverage in (0, 1).
        seed: seed of both (independent) random streams; the result is deterministic.

    Returns:
        PairedDifference.

    Raises:
        AonetError: mismatched lengths, no pair without NaN, confidence outside (0, 1), n_resamples < 1.
    """
    if not 0 < confidence < 1 or n_resamples < 1:
        raise AonetError(
            f"paired_difference: need 0 < confidence < 1 and n_resamples >= 1, got {confidence}, "
            f"{n_resamples}"
        )
    groups = _strata_of(np.asarray(a), np.asarray(b), strata)
    if not groups:
        raise AonetError("paired_difference: no pair of finite scores to compare")
    boot_rng, flip_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    statistic = float(np.mean([g.mean() for g in groups]))
    boot = np.zeros(n_resamples)
    flips = np.zeros(n_resamples)
    for g in groups:  # each stratum's resampled means, averaged over strata
        boot += g[boot_rng.integers(len(g), size=(n_resamples, len(g)))].mean(axis=1) / len(groups)
    for g in groups:
        signs = 2.0 * flip_rng.integers(0, 2, size=(n_resamples, len(g))) - 1.0
        flips += (signs * g).mean(axis=1) / len(groups)
    tail = 50.0 * (1.0 - confidence)
    low, high = np.percentile(boot, [tail, 100.0 - tail])
    extreme = np.count_nonzero(np.abs(flips) >= abs(statistic) - 1e-12)
    finite = ~(np.isnan(np.asarray(a, dtype=np.float64)) | np.isnan(np.asarray(b, dtype=np.float64)))
    av, bv = np.asarray(a, dtype=np.float64)[finite], np.asarray(b, dtype=np.float64)[finite]
    d = np.concatenate(groups)
    both_vary = len(av) > 1 and av.std() > 0 and bv.std() > 0
    return PairedDifference(
        mean=statistic, ci=(float(low), float(high)), p_value=(1 + extreme) / (1 + n_resamples), n=len(d),
        n_strata=len(groups), sd=float(d.std(ddof=1)) if len(d) > 1 else float("nan"),
        correlation=float(np.corrcoef(av, bv)[0, 1]) if both_vary else float("nan"),
        confidence=confidence, n_resamples=n_resamples,
    )  # fmt: skip


@dataclass(frozen=True)
class RunsDifference:
    """Mean difference a - b of two variants trained several times each (`difference_over_runs`).

    Attributes:
        mean: mean over a's runs minus mean over b's runs of a run's score (its mean of category means).
        ci: (low, high) t interval at `confidence` with `df` degrees of freedom.
        p_value: two-sided t-test p-value of `mean` != 0.
        se_shapes: standard error from test-shape sampling (the paired, stratified spread of the run-averaged
            per-shape differences). se_runs: standard error from training-run spread, run_sd * sqrt(1/K_a + 1/K_b)
            (0 for a side given as fixed, and where run_sd is NaN: not estimated, one run each).
        run_sd: the between-run standard deviation of a variant's score used. df: Welch-Satterthwaite degrees of
            freedom of the combined standard error.
        runs_a, runs_b: runs of each side. n: shapes compared (pairs with a NaN dropped). confidence: coverage.
    """

    mean: float
    ci: tuple[float, float]
    p_value: float
    se_shapes: float
    se_runs: float
    run_sd: float
    df: float
    runs_a: int
    runs_b: int
    n: int
    confidence: float

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ci": list(self.ci)}


def run_means(values: np.ndarray, strata: Sequence[Any]) -> np.ndarray:
    """(K,) score of each run: the mean of category means of its finite per-shape values.

    Args:
        values: (K, n) per-shape scores of K runs on the same n shapes. strata: (n,) category of each shape.
    """
    return np.array(
        [_stratified_mean(np.asarray(v, dtype=np.float64), strata) for v in np.atleast_2d(values)]
    )


def pooled_run_sd(groups: Sequence[Sequence[float]]) -> tuple[float, int]:
    """Between-run standard deviation of a score pooled over variants, assuming one spread for all of them.

    Args:
        groups: per variant, the scores of its runs (`run_means`); variants with one run add nothing.

    Returns:
        (sd, degrees of freedom sum(K_v - 1)); (NaN, 0) when no variant has two runs.
    """
    squares, df = 0.0, 0
    for g in groups:
        g = np.asarray(g, dtype=np.float64)
        if len(g) > 1:
            squares += float(((g - g.mean()) ** 2).sum())
            df += len(g) - 1
    return (float(np.sqrt(squares / df)), df) if df else (float("nan"), 0)


def difference_over_runs(
    a: np.ndarray,
    b: np.ndarray,
    strata: Sequence[Any],
    *,
    run_sd: float,
    run_df: int,
    fixed: tuple[bool, bool] = (False, False),
    confidence: float = 0.95,
) -> RunsDifference:
    """Mean difference a - b over runs and shapes, with an interval for both sources of error.

    The score of a run is its mean of category means; the statistic is mean_r score(a_r) - mean_r score(b_r)
    (computed as the mean of category means of d_i = mean_r a_ri - mean_r b_ri, the same where no score is NaN; a
    shape with a NaN in any run is dropped). Its variance is the test-shape part, the variance of that stratified
    mean of d_i (shapes are shared, so shape difficulty cancels), plus the run part run_sd^2 (1/K_a + 1/K_b).
    run_sd comes from `pooled_run_sd` over all variants of an experiment (two or three runs per variant estimate
    one variant's spread poorly; pooling assumes the variants spread alike), and pairs of runs are treated as
    independent even where they share a seed (conservative if same-seed runs correlate). The interval is
    mean +- t(df) se with Welch-Satterthwaite df from run_df and the shapes' n - strata.

    Args:
        a, b: (K_a, n), (K_b, n) per-shape scores of each run (the same shapes in the same order; `paired_rows`).
        strata: (n,) category of each shape.
        run_sd, run_df: between-run standard deviation of a run's score and its degrees of freedom (NaN, 0:
            not estimated; the interval then covers test shapes only).
        fixed: (a, b) sides that do not vary between runs (a baseline computed once): no run term for them.
        confidence: interval coverage in (0, 1).

    Raises:
        AonetError: shapes that differ in number, no finite pair, confidence outside (0, 1).
    """
    from scipy import stats

    a, b = np.atleast_2d(np.asarray(a, dtype=np.float64)), np.atleast_2d(np.asarray(b, dtype=np.float64))
    if a.shape[1] != b.shape[1] or len(strata) != a.shape[1]:
        raise AonetError(f"difference_over_runs: {a.shape[1]} and {b.shape[1]} shapes, {len(strata)} strata")
    if not 0 < confidence < 1:
        raise AonetError(f"difference_over_runs: need 0 < confidence < 1, got {confidence}")
    groups = _strata_of(a.mean(axis=0), b.mean(axis=0), strata)
    if not groups:
        raise AonetError("difference_over_runs: no pair of finite scores to compare")
    mean = float(np.mean([g.mean() for g in groups]))  # = mean_r score(a_r) - mean_r score(b_r) without NaN
    # var of a mean of S stratum means: sum of var_s / n_s over strata, / S^2 (strata of one shape add 0)
    se_shapes = float(np.sqrt(sum(g.var(ddof=1) / len(g) for g in groups if len(g) > 1)) / len(groups))
    shape_df = sum(len(g) - 1 for g in groups)
    runs = sum(1.0 / len(x) for x, f in ((a, fixed[0]), (b, fixed[1])) if not f)
    se_runs = float(run_sd * np.sqrt(runs)) if run_df > 0 and runs > 0 else 0.0
    se = float(np.hypot(se_shapes, se_runs))
    terms = [(se_runs**4 / run_df) if se_runs > 0 else 0.0, (se_shapes**4 / shape_df) if shape_df else 0.0]
    df = se**4 / sum(terms) if sum(terms) > 0 else float("inf")
    t = float(stats.t.ppf(0.5 + confidence / 2, df))  # df = inf: the normal quantile
    p = float(2 * stats.t.sf(abs(mean) / se, df)) if se > 0 else float(mean == 0)
    return RunsDifference(
        mean=mean, ci=(mean - t * se, mean + t * se), p_value=p, se_shapes=se_shapes, se_runs=se_runs,
        run_sd=run_sd, df=float(df), runs_a=len(a), runs_b=len(b), n=sum(len(g) for g in groups),
        confidence=confidence,
    )  # fmt: skip


def paired_rows(
    rows_a: Sequence[dict[str, Any]], rows_b: Sequence[dict[str, Any]], metric: str
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Match two evaluations' per-shape rows (`aonet.evaluate` per_shape.csv) by (synset, model).

    Returns:
        a (n,), b (n,) float64 values of `metric` and the synset of each pair, in the order of `rows_a`.

    Raises:
        AonetError: the two row sets cover different shapes (a paired comparison needs the same ones), or a row
            lacks `metric`.
    """

    def index(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
        return {(str(r["synset"]), str(r["model"])): r for r in rows}

    first, second = index(rows_a), index(rows_b)
    if set(first) != set(second):
        only = sorted(set(first) ^ set(second))
        raise AonetError(
            f"paired comparison: the evaluations cover different shapes ({len(only)} in one only, "
            f"e.g. {'/'.join(only[0])}); score both on the same split, categories and limit"
        )
    keys = list(first)
    try:
        a = np.array([float(first[k][metric]) for k in keys])
        b = np.array([float(second[k][metric]) for k in keys])
    except KeyError:
        raise AonetError(f"paired comparison: rows have no {metric!r} column") from None
    return a, b, [k[0] for k in keys]


def run_matrix(
    reference: Sequence[dict[str, Any]], runs: Sequence[Sequence[dict[str, Any]]], metric: str
) -> tuple[np.ndarray, list[str]]:
    """(K, n) values of `metric` of K runs' per-shape rows in the shape order of `reference`, and each shape's
    synset (`paired_rows` matches every run to `reference`; it raises where the shapes differ)."""
    strata = paired_rows(reference, reference, metric)[2]
    return np.stack([paired_rows(reference, rows, metric)[1] for rows in runs]), strata


def _stratified_mean(values: np.ndarray, strata: Sequence[Any]) -> float:
    """Mean over strata (sorted) of the stratum means of finite `values` (as `paired_difference`'s statistic)."""
    labels = np.asarray(strata)
    means = [values[(labels == s) & ~np.isnan(values)] for s in sorted(set(labels.tolist()))]
    return float(np.mean([m.mean() for m in means if len(m)])) if any(len(m) for m in means) else float("nan")


def compare_rows(
    rows_a: Sequence[dict[str, Any]],
    rows_b: Sequence[dict[str, Any]],
    *,
    metrics: Sequence[str] = tuple(m for m, _ in COMPARED_METRICS),
    n_resamples: int = 10_000,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """Paired differences a - b of two evaluations' per-shape rows, per metric, stratified by category.

    Returns:
        {metric: {"a": mean of a, "b": mean of b (both: mean of category means over the pairs compared, so
        that a - b = "mean"), **PairedDifference.as_dict()}}.

    Raises:
        AonetError: the rows cover different shapes, lack a metric, or no pair has finite scores.
    """
    result = {}
    for metric in metrics:
        a, b, strata = paired_rows(rows_a, rows_b, metric)
        diff = paired_difference(a, b, strata, n_resamples=n_resamples, seed=seed)
        keep = ~(np.isnan(a) | np.isnan(b))
        kept = [s for s, k in zip(strata, keep, strict=True) if k]
        result[metric] = {
            "a": _stratified_mean(a[keep], kept),
            "b": _stratified_mean(b[keep], kept),
            **diff.as_dict(),
        }
    return result


def evaluation_rows(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The per-shape rows of an `aonet eval` output folder (or of its per_shape.csv itself).

    Raises:
        AonetError: no such path, no per_shape.csv in it, or no scored shape.
    """
    from aonet.evalrows import CSV_NAME, read_rows

    p = Path(path)
    if not p.exists():
        raise AonetError(f"{p}: no such evaluation folder")
    csv_path = p / CSV_NAME if p.is_dir() else p
    if not csv_path.is_file():
        raise AonetError(f"{p}: not an evaluation folder (no {CSV_NAME}; made by `aonet eval`)")
    rows = read_rows(csv_path)
    if not rows:
        raise AonetError(f"{csv_path}: no scored shapes")
    return rows


def _settings(path: Path) -> dict[str, Any] | None:
    from aonet.evalrows import SETTINGS_NAME

    folder = path if path.is_dir() else path.parent
    try:
        recorded = json.loads((folder / SETTINGS_NAME).read_text())
    except (OSError, ValueError):
        return None
    return recorded if isinstance(recorded, dict) else None


def _check_settings(paths: Sequence[str | os.PathLike]) -> None:
    """Refuse evaluations scored with other settings than the first one's (where both record them)."""
    first = _settings(Path(paths[0]))
    for other in paths[1:]:
        settings = _settings(Path(other))
        if first is None or settings is None:
            continue
        differ = [k for k in SETTINGS_COMPARED if first.get(k) != settings.get(k)]
        if differ:
            k = differ[0]
            raise AonetError(
                f"{paths[0]} and {other} were scored with other settings ({k}: {first.get(k)!r} vs "
                f"{settings.get(k)!r}); score both with the same `aonet eval` options"
            )


def compare_evaluations(
    eval_a: str | os.PathLike, eval_b: str | os.PathLike, *, n_resamples: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """Paired comparison of two `aonet eval` folders over the shapes both scored (`compare_rows`).

    The two must cover the same shapes and have been scored with the same data, split, n_samples and F-score
    distance (from their eval_settings.json, where both have one): other numbers would not be comparable.

    Returns:
        {"a": path, "b": path, "n_shapes": int, "n_categories": int, "metrics": `compare_rows` result}.

    Raises:
        AonetError: a folder without rows, different shape sets, different evaluation settings.
    """
    rows_a, rows_b = evaluation_rows(eval_a), evaluation_rows(eval_b)
    _check_settings([eval_a, eval_b])
    metrics = compare_rows(rows_a, rows_b, n_resamples=n_resamples, seed=seed)
    return {
        "a": str(eval_a),
        "b": str(eval_b),
        "n_shapes": len(rows_a),
        "n_categories": len({str(r["synset"]) for r in rows_a}),
        "metrics": metrics,
    }


def compare_evaluation_runs(
    evals_a: Sequence[str | os.PathLike], evals_b: Sequence[str | os.PathLike], *, confidence: float = 0.95
) -> dict[str, Any]:
    """Difference A - B of two variants trained several times each (one `aonet eval` folder per training run),
    over the shapes and the runs (`difference_over_runs`, the run spread pooled over A's and B's runs).

    Every folder must cover the same shapes, scored with the same settings. With one run on both sides the
    interval covers test shapes only (as `compare_evaluations`, but a t interval).

    Returns:
        {"a": [paths], "b": [paths], "n_shapes", "n_categories", "metrics": {metric: {"a": mean over A's runs of
        a run's score, "b": the same for B, "runs_a_scores", "runs_b_scores", **RunsDifference.as_dict()}}}.

    Raises:
        AonetError: a folder without rows, shape sets that differ, other evaluation settings.
    """
    if not evals_a or not evals_b:
        raise AonetError("compare: each side needs at least one evaluation folder")
    rows = [evaluation_rows(path) for path in (*evals_a, *evals_b)]
    _check_settings([*evals_a, *evals_b])
    reference = rows[0]
    metrics: dict[str, Any] = {}
    for metric, _ in COMPARED_METRICS:
        values, strata = run_matrix(reference, rows, metric)
        a, b = values[: len(evals_a)], values[len(evals_a) :]
        scores_a, scores_b = run_means(a, strata), run_means(b, strata)
        sd, df = pooled_run_sd([scores_a, scores_b])
        diff = difference_over_runs(a, b, strata, run_sd=sd, run_df=df, confidence=confidence)
        metrics[metric] = {
            "a": float(scores_a.mean()), "b": float(scores_b.mean()), "runs_a_scores": scores_a.tolist(),
            "runs_b_scores": scores_b.tolist(), **diff.as_dict(),
        }  # fmt: skip
    return {
        "a": [str(p) for p in evals_a],
        "b": [str(p) for p in evals_b],
        "n_shapes": len(reference),
        "n_categories": len({str(r["synset"]) for r in reference}),
        "metrics": metrics,
    }


def format_comparison(result: dict[str, Any], *, label_a: str = "A", label_b: str = "B") -> str:
    """Markdown table of a `compare_evaluations` or `compare_evaluation_runs` result: per metric the two means,
    a - b [interval], p."""
    labels = dict(COMPARED_METRICS)
    first = next(iter(result["metrics"].values()))
    confidence = int(round(100 * first["confidence"]))
    if "runs_a" in first:
        return _format_runs(result, labels, confidence, label_a, label_b)
    lines = [
        f"A = {result['a']}, B = {result['b']}: {result['n_shapes']} shapes in {result['n_categories']} categories",
        "",
        f"| metric | {label_a} | {label_b} | {label_a} − {label_b} [{confidence}%] | p | pairs |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for metric, r in result["metrics"].items():
        lines.append(
            f"| {labels.get(metric, metric)} | {r['a']:.4f} | {r['b']:.4f} | {r['mean']:+.4f} "
            f"[{r['ci'][0]:+.4f}, {r['ci'][1]:+.4f}] | {r['p_value']:.3g} | {r['n']} |"
        )
    lines += [
        "",
        'Means are over categories of the category means (ONet\'s "mean" row) of the pairs compared; the '
        f"difference's interval is a {confidence}% bootstrap resampling shapes within each category "
        f"({first['n_resamples']} resamples), p a two-sided sign-flip permutation test. Shape pairs with an "
        "undefined (NaN) score on either side are left out. Chamfer: lower is better.",
    ]
    return "\n".join(lines) + "\n"


def _format_runs(
    result: dict[str, Any], labels: dict[str, str], confidence: int, label_a: str, label_b: str
) -> str:
    """`format_comparison` of a `compare_evaluation_runs` result."""
    first = next(iter(result["metrics"].values()))
    lines = [
        f"A = {', '.join(result['a'])}",
        f"B = {', '.join(result['b'])}",
        f"{first['runs_a']} / {first['runs_b']} runs, {result['n_shapes']} shapes in {result['n_categories']} "
        "categories",
        "",
        f"| metric | {label_a} | {label_b} | {label_a} − {label_b} [{confidence}%] | p | se shapes / runs | df |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for metric, r in result["metrics"].items():
        lines.append(
            f"| {labels.get(metric, metric)} | {r['a']:.4f} | {r['b']:.4f} | {r['mean']:+.4f} "
            f"[{r['ci'][0]:+.4f}, {r['ci'][1]:+.4f}] | {r['p_value']:.3g} | {r['se_shapes']:.4f} / "
            f"{r['se_runs']:.4f} | {r['df']:.1f} |"
        )
    estimated = first["runs_a"] > 1 or first["runs_b"] > 1
    lines += [
        "",
        "A and B: the mean over their runs of a run's mean of category means. The interval is a t interval over "
        "test shapes (paired: the shapes are shared) and "
        + ("training runs (the between-run spread pooled over A's and B's runs)" if estimated else
           "not over training runs (one run each: their spread is not estimated)")
        + "; `aonet.compare.difference_over_runs`. Chamfer: lower is better.",
    ]  # fmt: skip
    return "\n".join(lines) + "\n"
