"""stats.py against the maths: Holm's step-down rule on a case its per-interval reading gets wrong,
Welch by hand, the coverage of Welch's interval, the IQM, the probability of improvement, the
headline's resampling, and the power of a design against simulated rejections."""

import numpy as np
import pytest
from scipy import optimize, stats as sp

import stats


def test_verdict_at_its_boundaries():
    assert stats.verdict(0.3, 0.0499) == "better" and stats.verdict(-0.3, 0.0499) == "worse"
    assert stats.verdict(0.3, 0.05) == "no detectable difference" == stats.verdict(-5.0, 0.2)


def below(ours, shape, p):
    """shape - c, with c > 0 chosen so that Welch's two-sided p of ours against it is p (shape has
    ours' mean)."""
    c = optimize.brentq(lambda c: sp.ttest_ind(ours, shape - c, equal_var=False).pvalue - p, 1e-6, 100)
    return shape - c


def test_words_follow_holms_step_down_rule_not_each_interval_alone():
    # 5 vs 5 seeds: raw p 0.0258 and 0.034. Holm: 2 x 0.0258 = 0.0516 >= 0.05 stops at the first step,
    # so neither is rejected, although B's own 95 % interval excludes 0
    ours = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    baselines = {"A": below(ours, ours.copy(), 0.0258), "B": below(ours, 2 + 1.1 * (ours - 2), 0.034)}
    out = stats.compare(ours, baselines, np.random.default_rng(0))
    assert out["A"]["p"] == pytest.approx(0.0258) and out["B"]["p"] == pytest.approx(0.034)
    assert out["A"]["p_holm"] == pytest.approx(0.0516) == out["B"]["p_holm"]
    assert stats.welch(ours, baselines["B"], 0.95)[1][0] > 0 > out["B"]["low"]  # its own 95 % excludes 0; Holm's holds it
    assert [out[b]["words"] for b in "AB"] == ["no detectable difference (n = 5 vs 5)"] * 2
    alone = stats.compare(ours, {"B": baselines["B"]}, np.random.default_rng(0))["B"]
    assert alone["words"] == "better (n = 5 vs 5)"  # one comparison: Holm is the plain test


def test_holm_levels_by_hand():
    adjusted, levels = stats.holm_levels(np.array([0.04, 0.01, 0.03]))
    np.testing.assert_allclose(adjusted, [0.06, 0.03, 0.06])  # 3 x 0.01; max(0.03, 2 x 0.03); max(.., 0.04)
    # 0.03 stops the procedure at step 1: 0.04 is read at that step's level, whose interval holds 0
    np.testing.assert_allclose(levels, [1 - 0.05 / 2, 1 - 0.05 / 3, 1 - 0.05 / 2])


def test_holm_intervals_agree_with_the_words_when_the_step_down_stops():
    # p = 0.03 and 0.04: Holm stops at the first step (2 x 0.03 >= 0.05), so neither is rejected; the
    # second's interval must then hold 0 too (at 1 - 0.05 / 1 it would exclude it)
    ours = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    baselines = {"A": below(ours, ours.copy(), 0.03), "B": below(ours, 2 + 1.1 * (ours - 2), 0.04)}
    out = stats.compare(ours, baselines, np.random.default_rng(0))
    for b in "AB":
        assert out[b]["words"].startswith("no detectable difference") and out[b]["low"] < 0 < out[b]["high"]


def test_tied_p_values_get_one_level_whatever_their_order():
    for p in ([0.01, 0.01, 0.2], [0.2, 0.01, 0.01]):
        adjusted, levels = stats.holm_levels(np.array(p))
        tied = [i for i, v in enumerate(p) if v == 0.01]
        assert levels[tied[0]] == levels[tied[1]] == pytest.approx(1 - 0.05 / 3)
        assert adjusted[tied[0]] == adjusted[tied[1]] == pytest.approx(0.03)


def test_every_holm_interval_excludes_zero_exactly_when_its_words_say_a_difference():
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(300):
        ours = rng.normal(0, 1, 5)
        baselines = {k: rng.normal(rng.uniform(-2.5, 2.5), 1, 5) for k in "ABCD"[:rng.integers(2, 5)]}
        for r in stats.compare(ours, baselines, rng).values():
            different = not r["words"].startswith("no detectable")
            assert different == (r["low"] > 0 or r["high"] < 0)
            checked += different
    assert 50 < checked  # both kinds of case occur


def test_welch_interval_covers_a_known_difference_about_95_percent_of_grids():
    rng = np.random.default_rng(0)
    covered = [low <= 1.0 <= high for low, high in
               (stats.welch(rng.normal(1.0, 1.0, 5), rng.normal(0.0, 2.0, 5), 0.95)[1] for _ in range(200))]
    assert 0.90 <= np.mean(covered) <= 0.99  # 200 grids: the binomial spread around 0.95 is about 0.015


def test_probability_of_improvement_by_hand():
    assert stats.probability_of_improvement([3, 1], [2, 2]) == 0.5
    assert stats.probability_of_improvement([3, 2], [2, 1]) == pytest.approx((1 + 1 + 0.5 + 1) / 4)


def test_improvement_metric_by_hand():
    assert stats.improvement(-8.4, -10.1) == pytest.approx(1.7 / 10.1)
    assert stats.improvement(4900, 4200) == pytest.approx(700 / 4200)
    assert stats.improvement(90, 100) == pytest.approx(-0.1)


def test_the_strongest_baseline_is_chosen_inside_each_resample():
    x = np.array([-20.0, -21.0, -19.0, -22.0, -18.0])
    ours = x + 0.5
    one = stats.headline([(ours, {"a": x})], np.random.default_rng(0))
    two = stats.headline([(ours, {"a": x, "b": x[::-1].copy()})], np.random.default_rng(0))
    assert one[0] == two[0]  # the point estimate: the same means
    # the larger of two resampled baselines is higher on average: the interval moves down
    assert two[1] < one[1] - 0.5 and two[2] < one[2]


def test_iqm_is_the_mean_of_the_middle_half():
    assert stats.iqm(np.array([1.0, 2.0, 3.0, 4.0, 100.0, 200.0, 300.0, 400.0])) == pytest.approx(76.75)


def test_welch_by_hand_with_unequal_sizes_and_variances():
    a, b = np.array([1.0, 2.0, 4.0, 8.0, 9.0, 11.0]), np.array([0.0, 0.5, 0.2])
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    t = (a.mean() - b.mean()) / np.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))  # Welch-Satterthwaite
    p, (low, high) = stats.welch(a, b, 0.9)
    assert p == pytest.approx(2 * sp.t.sf(abs(t), dof))
    half = sp.t.ppf(0.95, dof) * np.sqrt(va + vb)
    assert (low, high) == pytest.approx((a.mean() - b.mean() - half, a.mean() - b.mean() + half))


def test_welch_power_matches_simulated_rejections():
    rng = np.random.default_rng(5)
    for diff in (0.0, 1.0, 1.6):
        a = rng.normal(diff, 1.2, (4000, 10))
        b = rng.normal(0.0, 1.2, (4000, 10))
        rejected = (sp.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05).mean()
        assert stats.welch_power(diff, 1.2, 10, 10) == pytest.approx(rejected, abs=0.03)
    d = stats.detectable(1.2, 10, 10)
    a, b = rng.normal(d, 1.2, (20_000, 10)), rng.normal(0.0, 1.2, (20_000, 10))
    assert (sp.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05).mean() == pytest.approx(0.8, abs=0.01)


def test_welch_power_of_tiny_designs_matches_simulated_rejections():
    # where a noncentral t with one fixed df is furthest off: 0.095 at 2 vs 2 against a true 0.046
    rng = np.random.default_rng(7)
    for n_a, n_b, diff in ((2, 2, 1.0), (2, 10, 1.0), (3, 8, 1.5), (2, 2, 4.0)):
        a, b = rng.normal(diff, 1.0, (100_000, n_a)), rng.normal(0.0, 1.0, (100_000, n_b))
        rejected = (sp.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05).mean()
        assert stats.welch_power(diff, 1.0, n_a, n_b) == pytest.approx(rejected, abs=0.005)


def test_plateau_step_on_curves_whose_flat_point_is_known():
    steps = np.arange(1, 101) * 1000
    ramp = np.minimum(np.arange(100), 40) * 0.25  # rises by 0.25 an evaluation to step 41k, then flat
    # the 10-evaluation mean ending at s is within 0.5 of the flat 10.0 once it reaches 9.5: the mean of
    # evaluations 35..44 (0-based) is 0.25 (35 + ... + 39 + 5 x 40) / 10 = 9.625, of 34..43 9.475: s = 45k
    at = stats.plateau_step(steps, ramp, 10, 0.5)
    smooth = np.convolve(ramp, np.ones(10) / 10, mode="valid")
    assert at == steps[9 + int(np.argmax(smooth >= 10.0 - 0.5))] == 45_000
    assert stats.plateau_step(steps, ramp + 123.4, 10, 0.5) == at  # a shift changes nothing
    assert stats.plateau_step(steps, np.full(100, -3.0), 10, 0.5) == 10_000  # flat from the first full window
    assert stats.plateau_step(steps, np.arange(100) * 0.1, 10, 0.5) is None  # still rising at the end
    # a dip and a recovery (the narrow windows near 10k): flat only after the recovery
    dip = np.concatenate([np.linspace(0, -5, 20), np.linspace(-5, 2, 20), np.full(60, 2.0)])
    assert stats.plateau_step(steps, dip, 10, 0.5) > 40_000
    assert stats.plateau_step(steps[:5], ramp[:5], 10, 0.5) is None  # fewer evaluations than the window


def test_a_plateau_with_exactly_a_window_of_evaluations_after_it_counts():
    steps = np.arange(1, 21) * 1000
    assert stats.plateau_step(steps, np.zeros(20), 10, 0.5) == 10_000  # smooth[0]; evaluations 10..19 follow it


def test_no_rise_allowed_means_a_rising_curve_never_plateaus():
    steps = np.arange(1, 101) * 1000
    assert stats.plateau_step(steps, np.arange(100) * 0.01, 10, 0.0) is None


def test_welch_power_with_unequal_groups_matches_simulated_rejections():
    rng = np.random.default_rng(6)
    a, b = rng.normal(1.5, 1.0, (20_000, 3)), rng.normal(0.0, 1.0, (20_000, 8))
    rejected = (sp.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05).mean()
    assert stats.welch_power(1.5, 1.0, 3, 8) == pytest.approx(rejected, abs=0.05)


def test_the_statistics_edge_cases_give_answers_not_errors():
    assert 0 < stats.detectable(1.0, 2, 10) < np.inf and 0 < stats.detectable(1.0, 2, 2) < np.inf
    p, (low, high) = stats.welch(np.array([1.0, 1.0 + 1e-15, 1.0]), np.array([2.0, 2.0, 2.0 - 1e-15]), 0.95)
    assert p == 0.0 and low == high == pytest.approx(-1.0)  # a spread of rounding is no spread
    with pytest.raises(ValueError, match="at least 2 values a side"):
        stats.welch(np.array([1.0]), np.array([1.0, 2.0]), 0.95)
    assert stats.verdict(0.0, 0.01) == "no detectable difference"
    assert np.isnan(stats.improvement(1.0, 0.0)) and stats.improvement(-9.0, -10.0) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="rise must be >= 0"):
        stats.plateau_step(np.arange(30), np.zeros(30), 10, -0.1)


def test_a_final_returns_error_when_its_evaluations_share_episodes():
    # one episode's return at evaluation k: its start state's part a_e (the same at every evaluation)
    # plus the policy's change n_ke; the final return averages k evaluations of the same episodes
    rng = np.random.default_rng(0)
    k, episodes, sd_a, sd_n = 3, 100, 3.0, 2.0
    sigma = np.hypot(sd_a, sd_n)  # one evaluation's per-episode std
    within_sd = sd_n / np.sqrt(episodes)  # the SD of the k evaluation means inside one run
    rho, se = stats.shared_episodes_se(sigma, episodes, k, within_sd)
    assert rho == pytest.approx(sd_a ** 2 / sigma ** 2)
    assert se == pytest.approx(np.sqrt(sd_a ** 2 / episodes + sd_n ** 2 / (k * episodes)))
    draws = [(rng.normal(0, sd_a, episodes) + rng.normal(0, sd_n, (k, episodes))).mean() for _ in range(20_000)]
    assert np.std(draws) == pytest.approx(se, rel=0.03)  # the simulated final return's spread
    assert stats.shared_episodes_se(sigma, episodes, k, sigma / np.sqrt(episodes))[1] == pytest.approx(
        sigma / np.sqrt(k * episodes))  # independent evaluations
    # evaluations that differ more than independent ones would (a moving policy) imply a negative
    # correlation, clipped to 0: the independent evaluations' error, never below it
    assert stats.shared_episodes_se(sigma, episodes, k, 3 * sigma / np.sqrt(episodes)) == pytest.approx(
        (0.0, sigma / np.sqrt(k * episodes)))


def test_plateau_step_on_tied_integer_curves_agrees_with_exact_arithmetic():
    from fractions import Fraction
    rng = np.random.default_rng(3)
    for _ in range(1000):
        values, window, rise = rng.integers(-20, 3, 30), int(rng.choice([3, 10])), float(rng.choice([0.0, 0.25, 0.5]))
        means = [Fraction(int(values[j:j + window].sum()), window) for j in range(len(values) - window + 1)]
        j = next(j for j in range(len(means)) if max(means[j:]) - means[j] <= Fraction(rise))
        expected = None if len(means) - 1 - j < window else (j + window - 1) * 1000
        assert stats.plateau_step(np.arange(30) * 1000, values, window, rise) == expected


def test_the_bootstrap_interval_of_the_iqm_is_the_exact_bootstrap_distributions():
    # every one of the n^n ordered resamples of 5 seeds, each with probability n^-n
    x = np.array([-18.1, -17.2, -17.9, -16.4, -17.6])
    resamples = np.array(list(__import__("itertools").product(x, repeat=5)))
    values = np.sort(stats.iqm(resamples))
    low, high = stats.iqm_interval(x, np.random.default_rng(0))
    assert low == values[int(np.ceil(0.025 * len(values))) - 1] and high == values[int(np.ceil(0.975 * len(values))) - 1]
    assert stats.iqm_interval(x, np.random.default_rng(1)) == (low, high)  # no Monte-Carlo error


def test_the_probability_of_improvements_interval_by_direct_resampling():
    rng = np.random.default_rng(4)
    a, b = rng.normal(0, 1, 6), rng.normal(0.5, 1, 7)
    ra, rb = a[rng.integers(0, 6, (200_000, 6))], b[rng.integers(0, 7, (200_000, 7))]
    p = ((ra[:, :, None] > rb[:, None, :]) + 0.5 * (ra[:, :, None] == rb[:, None, :])).mean(axis=(1, 2))
    expected = np.quantile(p, [0.025, 0.975])
    assert stats.improvement_interval(a, b, 0.95, np.random.default_rng(5)) == pytest.approx(expected, abs=0.025)


def test_a_variance_shares_interval_covers_the_true_share():
    rng = np.random.default_rng(8)
    covered = []
    for _ in range(2000):
        s2 = rng.chisquare(30) / 30  # a pooled variance of 30 dof, true variance 1
        low, high = stats.share_interval(0.5 / s2, 30)
        covered.append(low <= 0.5 <= high)
    assert np.mean(covered) == pytest.approx(0.95, abs=0.015)


def test_a_headline_over_a_zero_baseline_is_nan_without_a_warning():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gain, low, high = stats.headline([(np.ones(5), {"a": np.zeros(5)})], np.random.default_rng(0))
    assert np.isnan([gain, low, high]).all()
