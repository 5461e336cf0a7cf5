"""Paired comparison (`aonet.compare`) against a naive loop implementation, exact enumeration and normal theory;
a known shift is found where marginal intervals overlap; independent noise gives an interval around 0. The
interval over training runs (`difference_over_runs`) is checked by its coverage on simulated experiments whose
run and shape spreads are known."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from aonet.compare import difference_over_runs, paired_difference, paired_rows, pooled_run_sd, run_means
from aonet.errors import AonetError


def naive_paired(a, b, strata, n_resamples, confidence, seed):
    """One resample at a time, with the same two random streams as `paired_difference`."""
    boot_rng, flip_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    groups = {}
    for x, y, s in zip(a, b, strata, strict=True):
        if not (np.isnan(x) or np.isnan(y)):
            groups.setdefault(s, []).append(x - y)
    groups = [np.array(groups[s]) for s in sorted(groups)]
    statistic = sum(g.mean() for g in groups) / len(groups)
    boot = np.zeros((len(groups), n_resamples))
    for k, g in enumerate(groups):
        for r in range(n_resamples):
            boot[k, r] = g[boot_rng.integers(len(g), size=len(g))].mean()
    flips = np.zeros((len(groups), n_resamples))
    for k, g in enumerate(groups):
        for r in range(n_resamples):
            flips[k, r] = ((2.0 * flip_rng.integers(0, 2, size=len(g)) - 1.0) * g).mean()
    boot, flips = boot.mean(axis=0), flips.mean(axis=0)
    tail = 50 * (1 - confidence)
    extreme = sum(abs(f) >= abs(statistic) - 1e-12 for f in flips)
    return statistic, tuple(np.percentile(boot, [tail, 100 - tail])), (1 + extreme) / (1 + n_resamples)


def shapes(n_per, n_strata, seed):
    """Per-shape scores with a large shape effect shared by both variants (sd 0.15, as the quality benchmark's)."""
    rng = np.random.default_rng(seed)
    strata = np.repeat(np.arange(n_strata), n_per)
    difficulty = np.clip(
        0.5 + 0.1 * rng.normal(size=n_strata)[strata] + 0.15 * rng.normal(size=len(strata)), 0, 1
    )
    return difficulty, strata, rng


def test_matches_a_naive_loop_implementation():
    x, strata, rng = shapes(7, 3, seed=1)
    a, b = x + 0.03 * rng.normal(size=len(x)), x + 0.03 * rng.normal(size=len(x))
    a[4] = np.nan  # dropped pairwise
    got = paired_difference(a, b, strata, n_resamples=300, confidence=0.9, seed=5)
    mean, ci, p = naive_paired(a, b, strata, 300, 0.9, 5)
    assert got.mean == pytest.approx(mean, abs=1e-15)
    assert got.ci == pytest.approx(ci, abs=1e-12) and got.p_value == pytest.approx(p)
    assert got.n == len(x) - 1 and got.n_strata == 3


def test_a_known_shift_is_found_where_marginal_intervals_overlap():
    x, strata, rng = shapes(20, 13, seed=2)  # 260 test shapes, 13 categories (today's quality benchmark)
    a, b = x + 0.02 + 0.02 * rng.normal(size=len(x)), x.copy()
    result = paired_difference(a, b, strata, n_resamples=4000)
    assert result.ci[0] < 0.02 < result.ci[1] and result.ci[0] > 0
    assert result.p_value < 0.001 and result.correlation > 0.9

    def marginal(v):  # unpaired 95% interval of one variant's mean (normal approximation)
        return v.mean() - 1.96 * v.std(ddof=1) / np.sqrt(len(v)), v.mean() + 1.96 * v.std(ddof=1) / np.sqrt(
            len(v)
        )

    assert marginal(a)[0] < marginal(b)[1]  # the marginal intervals overlap: they could not tell


def test_independent_noise_gives_an_interval_around_zero():
    x, strata, rng = shapes(20, 13, seed=3)
    a, b = x + 0.05 * rng.normal(size=len(x)), x + 0.05 * rng.normal(size=len(x))
    result = paired_difference(a, b, strata, n_resamples=4000)
    assert result.ci[0] < 0 < result.ci[1] and result.p_value > 0.05
    assert (
        result.ci[1] - result.ci[0] < 0.03
    )  # sd of d = 0.05 * sqrt(2) ~ 0.07: half-width 1.96 * 0.07 / sqrt(260)


def test_interval_width_follows_normal_theory():
    rng = np.random.default_rng(4)
    d = rng.normal(0.01, 0.08, size=400)
    result = paired_difference(d, np.zeros_like(d), n_resamples=20_000)
    half = 1.96 * d.std(ddof=1) / np.sqrt(len(d))
    assert (result.ci[1] - result.ci[0]) / 2 == pytest.approx(half, rel=0.08)
    assert result.mean == pytest.approx(d.mean()) and result.sd == pytest.approx(d.std(ddof=1))


def test_permutation_p_value_matches_exact_enumeration():
    d = np.array([0.12, -0.03, 0.08, 0.05, -0.01, 0.09, 0.02, 0.11, -0.04, 0.06])
    flips = np.array([np.mean(np.array(s) * d) for s in itertools.product((-1.0, 1.0), repeat=len(d))])
    exact = np.mean(np.abs(flips) >= abs(d.mean()) - 1e-12)
    result = paired_difference(d, np.zeros_like(d), n_resamples=40_000)
    assert result.p_value == pytest.approx(exact, abs=0.006)  # Monte Carlo sd ~ 0.0015 at exact ~ 0.1


def test_bad_inputs_are_refused():
    with pytest.raises(AonetError, match="equal length"):
        paired_difference([0.1, 0.2], [0.1])
    with pytest.raises(AonetError, match="no pair"):
        paired_difference([np.nan], [0.3])
    rows_a = [{"synset": "s", "model": "m0", "iou": 0.5}, {"synset": "s", "model": "m1", "iou": 0.7}]
    rows_b = [{"synset": "s", "model": "m1", "iou": 0.6}, {"synset": "s", "model": "m0", "iou": 0.4}]
    a, b, strata = paired_rows(rows_a, rows_b, "iou")
    assert a.tolist() == [0.5, 0.7] and b.tolist() == [0.4, 0.6] and strata == ["s", "s"]  # matched by shape
    with pytest.raises(AonetError, match="different shapes"):
        paired_rows(rows_a, rows_b[:1], "iou")
    with pytest.raises(AonetError, match="no 'fscore' column"):
        paired_rows(rows_a, rows_b, "fscore")


def simulated_runs(rng, runs, shift, run_sd, strata):
    """(runs, n) scores of two variants on shared shapes: shape difficulty (sd 0.15, shared), an offset per run
    (sd run_sd, the training-run spread) and per-shape noise of each run (sd 0.05); b = a's model + shift."""
    difficulty = 0.5 + 0.15 * rng.standard_normal(len(strata))

    def variant(delta):
        offsets = run_sd * rng.standard_normal((runs, 1))
        return difficulty + delta + offsets + 0.05 * rng.standard_normal((runs, len(strata)))

    return variant(shift), variant(0.0)


def test_pooled_run_sd_and_run_means_known_values():
    sd, df = pooled_run_sd(
        [[1.0, 3.0], [2.0, 2.0, 5.0], [7.0]]
    )  # squares 2 + 6, df 1 + 2; one run adds nothing
    assert df == 3 and sd == pytest.approx(np.sqrt(8 / 3))
    assert pooled_run_sd([[1.0], [2.0]]) == (pytest.approx(np.nan, nan_ok=True), 0)
    values = np.array([[1.0, 3.0, 10.0], [0.0, 0.0, 4.0]])
    np.testing.assert_allclose(run_means(values, ["x", "x", "y"]), [(2.0 + 10.0) / 2, (0.0 + 4.0) / 2])


def test_difference_over_runs_known_answer_and_terms():
    strata = ["x", "x", "x", "y", "y"]
    a = np.array([[0.5, 0.6, 0.7, 0.2, 0.4], [0.6, 0.7, 0.8, 0.3, 0.5]])
    b = np.array([[0.4, 0.6, 0.5, 0.1, 0.4]])
    result = difference_over_runs(a, b, strata, run_sd=0.03, run_df=4)
    assert result.mean == pytest.approx(run_means(a, strata).mean() - run_means(b, strata).mean())
    d = a.mean(axis=0) - b[0]
    se_shapes = np.sqrt(d[:3].var(ddof=1) / 3 + d[3:].var(ddof=1) / 2) / 2
    assert result.se_shapes == pytest.approx(se_shapes)
    assert result.se_runs == pytest.approx(0.03 * np.sqrt(1 / 2 + 1 / 1))
    assert result.ci[0] < result.mean < result.ci[1] and (result.runs_a, result.runs_b, result.n) == (2, 1, 5)
    fixed_b = difference_over_runs(a, b, strata, run_sd=0.03, run_df=4, fixed=(False, True))
    assert fixed_b.se_runs == pytest.approx(0.03 * np.sqrt(1 / 2))
    shapes_only = difference_over_runs(a, b, strata, run_sd=float("nan"), run_df=0)
    assert shapes_only.se_runs == 0.0 and shapes_only.ci[1] - shapes_only.ci[0] < result.ci[1] - result.ci[0]
    with pytest.raises(AonetError, match="shapes"):
        difference_over_runs(a, b[:, :4], strata[:4], run_sd=0.03, run_df=4)


def test_interval_over_runs_covers_the_truth_and_the_shapes_only_one_does_not():
    """Simulated experiments (3 runs a side, 13 x 20 shapes, run sd 0.02 as large as the effects): the 95%
    interval with the pooled run spread covers the true shift in ~95% of them; the interval over shapes alone,
    blind to run spread, covers it far less often."""
    rng = np.random.default_rng(0)
    strata = np.repeat(np.arange(13), 20)
    covered = covered_shapes_only = 0
    trials = 600
    for _ in range(trials):
        a, b = simulated_runs(rng, 3, 0.02, 0.02, strata)
        sd, df = pooled_run_sd([run_means(a, strata), run_means(b, strata)])
        full = difference_over_runs(a, b, strata, run_sd=sd, run_df=df)
        shapes_only = difference_over_runs(a, b, strata, run_sd=float("nan"), run_df=0)
        covered += full.ci[0] <= 0.02 <= full.ci[1]
        covered_shapes_only += shapes_only.ci[0] <= 0.02 <= shapes_only.ci[1]
    assert 0.92 <= covered / trials <= 0.98
    assert covered_shapes_only / trials < 0.7
