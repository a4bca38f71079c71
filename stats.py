"""The report's statistics as pure functions: the seed is the unit, and a handful of seeds a side.

    iqm, iqm_interval                 the interquartile mean and its bootstrap interval (Agarwal et al. 2021)
    welch, holm_levels, verdict       Welch's test, Holm's step-down correction, the only words used
    compare                           one configuration against several, Holm-corrected across them
    probability_of_improvement        P(a random seed of A beats one of B), and its bootstrap interval
    headline                          the paper's average improvement over the strongest baseline
    welch_power, detectable           what a design can see
    share_interval                    a variance share's interval, from its pooled variance's chi-square
    shared_episodes_se                a final return's evaluation error when its evaluations share episodes
    block_means                       disjoint block means, for an evaluation's own noise
    plateau_step                      where a learning curve stops rising
"""

import functools
import itertools

import numpy as np
from scipy import special, stats

LEVEL = 0.95
RESAMPLES = 40_000  # the headline interval's ends (in %) move by about 0.05 from one bootstrap seed to another
EXACT_BOOTSTRAP_SEEDS = 10  # 92 378 multisets of 10 seeds: enumerated in well under a second
MIN_SEEDS = 5  # fewer seeds a side: means only, no interval or test
POWER_DRAWS = 400_000  # welch_power's simulated designs: Monte-Carlo s.e. at most 0.0008
MIN_IQM_SEEDS = 4  # trim_mean(x, 0.25) trims nothing below 4 seeds: the "IQM" would be the mean


def iqm(x, axis=-1):
    """The interquartile mean (Agarwal et al. 2021), as scipy's trim_mean(x, 0.25): int(0.25 n) values
    are cut from each end, so at n = 5 or 10 the mean of the middle 3 or 6 (not a fractional IQM)."""
    return stats.trim_mean(x, 0.25, axis=axis)


def iqm_interval(x, rng, level=LEVEL):
    """A percentile bootstrap interval of the IQM, resampling seeds (one stratum: one task). Up to
    EXACT_BOOTSTRAP_SEEDS seeds the bootstrap distribution is enumerated (every multiset of n seeds,
    with its multinomial probability), so the interval has no Monte-Carlo error: each end is the
    smallest IQM whose cumulative probability reaches its tail's level. Above, RESAMPLES draws."""
    x = np.sort(np.asarray(x, float))
    n = len(x)
    if n < 2:
        return float("nan"), float("nan")
    if n > EXACT_BOOTSTRAP_SEEDS:
        return tuple(np.quantile(iqm(x[rng.integers(0, n, (RESAMPLES, n))]), [(1 - level) / 2, (1 + level) / 2]))
    picks = np.array(list(itertools.combinations_with_replacement(range(n), n)))  # (M, n), each row ascending
    counts = (picks[:, :, None] == np.arange(n)).sum(axis=1)
    weights = np.exp(special.gammaln(n + 1) - special.gammaln(counts + 1).sum(axis=1) - n * np.log(n))
    cut = int(0.25 * n)  # as iqm: the sorted resample's middle
    values = x[picks][:, cut:n - cut].mean(axis=1)
    order = np.argsort(values, kind="stable")
    cdf = np.cumsum(weights[order])
    low, high = (values[order][min(np.searchsorted(cdf, q * cdf[-1]), len(cdf) - 1)]
                 for q in ((1 - level) / 2, (1 + level) / 2))
    return float(low), float(high)


def welch(a, b, level):
    """Welch's t-test of mean(a) = mean(b): the two-sided p-value and the confidence interval of
    mean(a) - mean(b) at `level`. With no spread in either group: p 0 or 1, the interval a point."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if min(len(a), len(b)) < 2:
        raise ValueError(f"Welch's test needs at least 2 values a side; got {len(a)} and {len(b)}")
    scale = max(np.abs(a).max(), np.abs(b).max(), 1.0)
    if np.ptp(a) <= 1e-12 * scale and np.ptp(b) <= 1e-12 * scale:  # no spread beyond rounding
        d = float(np.mean(a) - np.mean(b))
        return (0.0 if abs(d) > 1e-12 * scale else 1.0), (d, d)
    test = stats.ttest_ind(a, b, equal_var=False)
    ci = test.confidence_interval(confidence_level=level)
    return float(test.pvalue), (float(ci.low), float(ci.high))


def probability_of_improvement(a, b):
    """P(A > B) + P(A = B) / 2 for a random seed of each (the Mann-Whitney U over n_a n_b)."""
    a, b = np.asarray(a, float)[:, None], np.asarray(b, float)[None, :]
    return float(((a > b) + 0.5 * (a == b)).mean())


def improvement_interval(a, b, level, rng):
    """A percentile bootstrap interval of P(A > B), each group resampled apart: a resample's P(A > B)
    is c_a W c_b / (n_a n_b), c the resample's count of each seed and W the pairs' wins (1, 1/2, 0)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    wins = (a[:, None] > b[None, :]) + 0.5 * (a[:, None] == b[None, :])
    counts = lambda n: resample_counts(n, rng)
    p = ((counts(len(a)) @ wins) * counts(len(b))).sum(axis=1) / (len(a) * len(b))
    return tuple(np.quantile(p, [(1 - level) / 2, (1 + level) / 2]))


def resample_counts(n, rng):
    """RESAMPLES bootstrap resamples of n values, as how often each value is drawn: (RESAMPLES, n)."""
    draws = rng.integers(0, n, (RESAMPLES, n)) + n * np.arange(RESAMPLES)[:, None]
    return np.bincount(draws.ravel(), minlength=RESAMPLES * n).reshape(RESAMPLES, n)


def holm_levels(pvalues, level=LEVEL):
    """Holm's step-down correction for m comparisons: each one's adjusted p-value and the confidence
    level of an interval that agrees with it. A comparison the procedure rejects at step r (rank r
    among the p-values, 0 for the smallest) gets 1 - alpha / (m - r), which excludes 0 since its p is
    below alpha / (m - r); every comparison from the step where it stops on gets that step's level,
    1 - alpha / (m - stop), which includes 0 since its p is at least alpha / (m - stop). Tied p-values
    share the level of the first of them, so the order of the input changes nothing."""
    pvalues = np.asarray(pvalues, float)
    m, alpha = len(pvalues), 1 - level
    order = np.argsort(pvalues, kind="stable")
    ranks = np.searchsorted(pvalues[order], pvalues[order], side="left")  # the first rank of each tie
    adjusted, levels, running, stop = np.empty(m), np.empty(m), 0.0, m
    for rank, i in zip(ranks, order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        if stop == m and not running < round(alpha, 12):  # 1 - 0.95 is 0.05 plus rounding
            stop = rank
        adjusted[i], levels[i] = running, 1 - alpha / (m - min(rank, stop))
    return adjusted, levels


def verdict(diff, p_holm, level=LEVEL):
    """The only words the report uses for a difference: better or worse where Holm's step-down rule
    rejects equality (the Holm-adjusted p-value below 1 - level), else no detectable difference."""
    if p_holm < round(1 - level, 12) and diff != 0:  # 1 - 0.95 is 0.05 plus rounding
        return "better" if diff > 0 else "worse"
    return "no detectable difference"


def compare(ours, baselines, rng, level=LEVEL):
    """Final returns of ours against each baseline's: {name: dict(diff, words, and with MIN_SEEDS or
    more a side: low, high (Welch's interval at the Holm level), level, p, p_holm, poi, poi_low,
    poi_high)}, Holm-corrected across the baselines that are tested. Below MIN_SEEDS a side no
    interval or test is made: a bootstrap of so few seeds covers less often than its level says."""
    out = {b: dict(diff=float(np.mean(ours) - np.mean(theirs)),
                   words=f"too few seeds for an interval (n = {len(ours)} vs {len(theirs)})")
           for b, theirs in baselines.items()}
    tested = [b for b, theirs in baselines.items() if min(len(ours), len(theirs)) >= MIN_SEEDS]
    if not tested:
        return out
    pvalues = np.array([welch(ours, baselines[b], level)[0] for b in tested])
    adjusted, levels = holm_levels(pvalues, level)
    for b, p, p_holm, lvl in zip(tested, pvalues, adjusted, levels):
        theirs = baselines[b]
        low, high = welch(ours, theirs, lvl)[1]
        poi_low, poi_high = improvement_interval(ours, theirs, level, rng)
        words = verdict(out[b]["diff"], p_holm, level) + f" (n = {len(ours)} vs {len(theirs)})"
        out[b].update(low=low, high=high, level=lvl, p=p, p_holm=p_holm, poi=probability_of_improvement(ours, theirs),
                      poi_low=poi_low, poi_high=poi_high, words=words)
    return out


def improvement(ours, best):
    """Relative improvement of ours over best, as a fraction of |best| (positive: ours is higher);
    nan where best is 0, for which no relative figure exists."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(best == 0, np.nan, (ours - best) / np.where(best == 0, 1.0, np.abs(best)))


def resampled_means(x, rng):
    """RESAMPLES bootstrap means of x (n,): (RESAMPLES,)."""
    x = np.asarray(x, float)
    return x[rng.integers(0, len(x), (RESAMPLES, len(x)))].mean(1)


def headline(groups, rng, level=LEVEL):
    """The paper's average: the mean over tasks of pcper's % improvement over each task's strongest
    baseline, with a percentile bootstrap interval resampling the seeds of every group; the strongest
    baseline is chosen again inside each resample. groups: [(pcper finals, {baseline: finals})].
    Returns (gain, low, high) in %; no interval below MIN_SEEDS seeds in any group."""
    gain = 100 * np.mean([improvement(np.mean(a), max(np.mean(b) for b in bs.values())) for a, bs in groups])
    if min(min(len(a), *(len(b) for b in bs.values())) for a, bs in groups) < MIN_SEEDS:
        return gain, float("nan"), float("nan")
    draws = []
    for a, bs in groups:
        best = np.max([resampled_means(b, rng) for b in bs.values()], axis=0)
        draws.append(improvement(resampled_means(a, rng), best))
    low, high = np.quantile(100 * np.mean(draws, axis=0), [(1 - level) / 2, (1 + level) / 2])
    return gain, float(low), float(high)


def welch_power(diff, sd, n_a, n_b, level=LEVEL):
    """The power of a two-sided Welch test at 1 - level to detect a true difference `diff` when both
    groups are normal with standard deviation sd, by simulation: Welch's t with its own
    Welch-Satterthwaite degrees of freedom in every simulated design, as the test is run. (A noncentral
    t with one fixed df misstates it for small groups: 0.095 instead of 0.046 at 2 vs 2.) The designs
    come from a fixed seed, so the answer is a deterministic function of its arguments; its Monte-Carlo
    s.e. is at most 0.0008."""
    noise, critical = simulated_welch_designs(n_a, n_b, level)
    return float(np.mean(np.abs(abs(diff) / sd + noise) > critical))


@functools.lru_cache(maxsize=16)
def simulated_welch_designs(n_a, n_b, level):
    """POWER_DRAWS simulated designs of n_a vs n_b normal values of SD 1, as sufficient statistics:
    (the error of the difference of means, the |difference| at which Welch's test rejects), (draws,) each."""
    rng = np.random.default_rng(0)
    noise = rng.standard_normal(POWER_DRAWS) * np.sqrt(1 / n_a + 1 / n_b)
    va = rng.chisquare(n_a - 1, POWER_DRAWS) / (n_a - 1) / n_a  # each mean's estimated variance
    vb = rng.chisquare(n_b - 1, POWER_DRAWS) / (n_b - 1) / n_b
    dof = (va + vb) ** 2 / (va ** 2 / (n_a - 1) + vb ** 2 / (n_b - 1))
    return noise, stats.t.ppf(1 - (1 - level) / 2, dof) * np.sqrt(va + vb)


def detectable(sd, n_a, n_b, level=LEVEL, power=0.8):
    """The smallest true difference a two-sided Welch test detects with the given power (to 1e-4 sd,
    by bisection on welch_power); inf if none does within 1000 standard errors (tiny groups)."""
    se = sd * np.sqrt(1 / n_a + 1 / n_b)
    low, high = 0.0, 8 * se  # power is about 1 by 8 standard errors, unless the groups are tiny
    while welch_power(high, sd, n_a, n_b, level) < power:
        low, high = high, 2 * high
        if high > 1000 * se:
            return float("inf")
    while high - low > 1e-4 * sd:
        mid = (low + high) / 2
        low, high = (low, mid) if welch_power(mid, sd, n_a, n_b, level) >= power else (mid, high)
    return float(high)


def shared_episodes_se(sigma, episodes, k, within_sd):
    """The evaluation standard error of a final return that averages k evaluations of the same
    `episodes` start states (fixed evaluation episodes), from the per-episode std sigma of one
    evaluation and the within-run SD of those k evaluations: (rho, se), rho the implied correlation
    of one episode's return across the k evaluations, 1 - episodes within_sd^2 / sigma^2 clipped to
    [0, 1], and se = sigma sqrt((1 + (k - 1) rho) / (k episodes)): sigma / sqrt(k episodes) when the
    evaluations are independent, sigma / sqrt(episodes) when they repeat one policy.

    The k evaluations are taken as one policy's. Where the policy still changes between them, that
    change adds to within_sd, lowers rho and so se: the se is then a lower bound."""
    rho = float(np.clip(1 - episodes * within_sd ** 2 / sigma ** 2, 0.0, 1.0))
    return rho, float(sigma * np.sqrt((1 + (k - 1) * rho) / (k * episodes)))


def share_interval(share, dof, level=LEVEL):
    """The confidence interval of v / sigma^2, given share = v / s^2 with s^2 a pooled variance of dof
    degrees of freedom (dof s^2 / sigma^2 is chi-square with dof): (low, high)."""
    return tuple(float(share * stats.chi2.ppf(q, dof) / dof) for q in ((1 - level) / 2, (1 + level) / 2))


def block_means(returns, block):
    """returns: (n,) episode returns -> (n // block,) means of disjoint consecutive blocks."""
    k = len(returns) // block
    return np.asarray(returns[:k * block]).reshape(k, block).mean(axis=1)


def plateau_step(steps, values, window, rise):
    """Where a learning curve stops rising: the first step s at which the mean of the `window`
    evaluations ending at s is exceeded by more than `rise` by no later mean of `window` consecutive
    evaluations (single evaluations may exceed it). steps (k,) ascending,
    values (k,) (a mean over seeds, say). None when fewer than `window` evaluations follow that
    step: the curve may still be rising at the end of the run, and the budget cannot tell."""
    if not rise >= 0:
        raise ValueError(f"rise must be >= 0; got {rise}")
    values = np.asarray(values, float)
    if len(values) < window:
        return None
    # window sums, not means, each added in the same order: a tie between two windows of integers
    # stays a tie (a running mean's rounding can break it either way)
    sums = np.lib.stride_tricks.sliding_window_view(values, window).sum(axis=1)  # sums[j] ends at j + window - 1
    later_best = np.maximum.accumulate(sums[::-1])[::-1]  # the highest window sum from j on
    j = int(np.argmax((later_best - sums) / window <= rise))  # the first j that holds (the last one always does)
    if len(sums) - 1 - j < window:
        return None
    return int(steps[j + window - 1])
