"""Property tests of pcper.py against the maths of the paper (Algorithm 1) and the safeguards the README lists."""

import math
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule
from hypothesis.extra import numpy as hnp

import pcper
from pcper import (Ladder, ReplayBuffer, adapt_radius, consistency_window, gaussian_kl, l2_drift, policy_drift,
                   sample_indices, td_priority)

settings.register_profile("repo", deadline=None, derandomize=True, max_examples=60)
settings.load_profile("repo")

finite = st.floats(-3, 3, allow_nan=False, width=64)


def chi2_critical(df, z=3.719):
    """Upper critical value of chi-square(df) at p = 1e-4 (Wilson-Hilferty approximation)."""
    return df * (1 - 2 / (9 * df) + z * math.sqrt(2 / (9 * df))) ** 3


def assert_draws_follow(draws, probs):
    """Chi-square goodness of fit of draws (int array) to probs (n,); no draw where probs == 0."""
    counts = np.bincount(draws, minlength=len(probs))
    assert counts[probs == 0].sum() == 0, "a row outside the support was drawn"
    support = probs > 0
    expected = probs[support] * len(draws)
    assert expected.min() >= 5, "test design: too few draws per cell"
    stat = ((counts[support] - expected) ** 2 / expected).sum()
    assert stat < chi2_critical(support.sum() - 1), f"chi-square {stat:.1f} on {support.sum() - 1} df"


# --- the pure functions ----------------------------------------------------------------------

@given(finite, finite, finite, finite)
def test_kl_matches_closed_form_one_dimension(m0, s0, m1, s1):
    closed = math.log(math.exp(s1) / math.exp(s0)) + (math.exp(2 * s0) + (m0 - m1) ** 2) / (2 * math.exp(2 * s1)) - 0.5
    assert gaussian_kl([[m0]], [[s0]], [[m1]], [[s1]])[0] == pytest.approx(closed, rel=1e-9, abs=1e-12)


@given(hnp.arrays(np.float64, (4, 3), elements=finite), hnp.arrays(np.float64, (4, 3), elements=finite),
       hnp.arrays(np.float64, (4, 3), elements=finite), hnp.arrays(np.float64, (4, 3), elements=finite))
def test_kl_sums_dimensions_and_is_nonnegative(m0, s0, m1, s1):
    kl = gaussian_kl(m0, s0, m1, s1)
    assert kl.shape == (4,)
    assert (kl >= 0).all()
    per_dim = [gaussian_kl(m0[:, [d]], s0[:, [d]], m1[:, [d]], s1[:, [d]]) for d in range(3)]
    np.testing.assert_allclose(kl, np.sum(per_dim, axis=0), rtol=1e-12, atol=1e-12)


@given(hnp.arrays(np.float64, (5, 2), elements=finite), hnp.arrays(np.float64, (5, 2), elements=finite))
def test_kl_is_zero_exactly_for_equal_policies(m, s):
    assert (gaussian_kl(m, s, m, s) == 0).all()


@given(hnp.arrays(np.float64, (5, 2), elements=finite), hnp.arrays(np.float64, (5, 2), elements=finite),
       st.floats(1e-3, 1), st.booleans())
def test_kl_is_positive_when_policies_differ(m, s, shift, in_mean):
    m1, s1 = (m + shift, s) if in_mean else (m, s + shift)
    assert (gaussian_kl(m, s, m1, s1) > 0).all()


def test_kl_matches_monte_carlo():
    rng = np.random.default_rng(0)
    m0, s0, m1, s1 = np.array([0.3, -1.0]), np.array([-0.5, 0.2]), np.array([0.0, -0.4]), np.array([0.1, -0.3])
    x = m0 + np.exp(s0) * rng.standard_normal((400_000, 2))
    log_ratio = (-0.5 * ((x - m0) / np.exp(s0)) ** 2 - s0 + 0.5 * ((x - m1) / np.exp(s1)) ** 2 + s1).sum(axis=1)
    standard_error = log_ratio.std() / math.sqrt(len(x))
    assert abs(gaussian_kl(m0[None], s0[None], m1[None], s1[None])[0] - log_ratio.mean()) < 4 * standard_error


@given(hnp.arrays(np.float64, (3, 4), elements=finite), hnp.arrays(np.float64, (3, 4), elements=finite))
def test_l2_drift_is_euclidean_distance(a, b):
    expected = [math.dist(x, y) for x, y in zip(a, b)]
    np.testing.assert_allclose(l2_drift(a, b), expected, rtol=1e-12, atol=1e-12)


def test_policy_drift_is_mean_over_agents():
    rng = np.random.default_rng(1)
    old = [dict(mean=rng.normal(size=(6, d)), log_std=rng.normal(size=(6, d)) * 0.3) for d in (3, 1, 3)]
    new = [dict(mean=rng.normal(size=(6, d)), log_std=rng.normal(size=(6, d)) * 0.3) for d in (3, 1, 3)]
    expected = np.mean([gaussian_kl(o["mean"], o["log_std"], n["mean"], n["log_std"]) for o, n in zip(old, new)], axis=0)
    np.testing.assert_allclose(policy_drift(old, new, "gaussian"), expected)
    mus_old, mus_new = [dict(mu=o["mean"]) for o in old], [dict(mu=n["mean"]) for n in new]
    expected = np.mean([l2_drift(o["mu"], n["mu"]) for o, n in zip(mus_old, mus_new)], axis=0)
    np.testing.assert_allclose(policy_drift(mus_old, mus_new, "deterministic"), expected)
    with pytest.raises(ValueError, match="kind"):
        policy_drift(old, new, "beta")


@given(st.floats(1e-6, 10), st.floats(1e-4, 1), st.floats(1.01, 10), st.floats(0, 100))
def test_controller_three_cases(zeta, target, kappa, median):
    new = adapt_radius(zeta, median, target, kappa)
    if median > 1.5 * target:
        assert new == zeta * kappa
    elif median < 0.5 * target:
        assert new == zeta / kappa
    else:
        assert new == zeta


def test_controller_boundaries_leave_zeta_unchanged():
    assert adapt_radius(0.1, 1.5 * 0.04, 0.04, 3) == 0.1
    assert adapt_radius(0.1, 0.5 * 0.04, 0.04, 3) == 0.1
    assert pcper.consistency_radius(0.1, 1.5 * 0.04, 0.04, 3) == 0.1
    assert pcper.consistency_radius(0.1, 0.5 * 0.04, 0.04, 3) == 0.1
    assert adapt_radius(0.1, float("nan"), 0.04, 3) == 0.1  # no drift measured yet


def test_quantile_radius_counts_a_row_on_a_radius_as_inside():
    zetas = Ladder(0.04, 3.0).zetas
    drift = zetas[[3, 3, 3, 5]].astype(np.float32).astype(np.float64)  # on radii, as float32 caches them
    drift[:3] = zetas[3]
    assert pcper.quantile_radius(drift, 0.75, zetas) == zetas[3]
    assert pcper.quantile_radius(drift, 1.0, zetas) == zetas[5] or drift[3] > zetas[5]


@given(st.floats(1e-6, 10), st.floats(1e-4, 1), st.floats(1.01, 10), st.floats(0, 100))
def test_consistency_controller_three_cases(zeta, target, kappa, window_median):
    new = pcper.consistency_radius(zeta, window_median, target, kappa)
    if window_median > 1.5 * target:
        assert new == zeta / kappa  # the replayed data drifted too far: narrow the window
    elif window_median < 0.5 * target:
        assert new == zeta * kappa
    else:
        assert new == zeta


@given(hnp.arrays(np.float64, st.integers(1, 60), elements=st.floats(0, 50)), st.floats(0.01, 1))
def test_quantile_radius_is_the_smallest_rung_holding_the_fraction(drift, frac):
    zetas = Ladder(0.04, 3.0).zetas
    zeta = pcper.quantile_radius(drift, frac, zetas)
    need = math.ceil(frac * len(drift))
    assert (drift <= zeta).sum() >= need
    below = zetas[zetas < zeta]
    assert not len(below) or (drift <= below[-1]).sum() < need


def test_quantile_controller_window_holds_the_fraction_to_within_one_rung():
    rng = np.random.default_rng(21)
    drift = 10 ** rng.uniform(-4, 1.5, 3000)
    for frac in (0.05, 0.25, 0.5):
        buf = buffer_with(drift, np.ones(3000), controller="quantile", window_frac=frac, min_window=0)
        buf.update_radius()
        held = consistency_window(buf.drift[:3000], buf.zeta).sum()
        assert held >= frac * 3000 > consistency_window(buf.drift[:3000], buf.zeta / 3).sum()
        assert buf.zeta == pytest.approx(pcper.quantile_radius(buf.drift[:3000], frac, buf.ladder.zetas))


@pytest.mark.parametrize("start", [-12, 0, 12])
def test_consistency_controller_settles_within_a_rung_of_its_fixed_point(start):
    rng = np.random.default_rng(22)
    drift = np.exp(rng.normal(0, 2, 4000))  # drift over several decades
    buf = buffer_with(drift, np.ones(4000), controller="consistency", zeta_target=0.5, median_rows=10_000,
                      clamp_zeta=False)
    buf.rung = start
    rungs = []
    for _ in range(80):
        buf.update_radius()
        rungs.append(buf.rung)
    stored = buf.drift[:4000]
    inside_median = {k: np.median(stored[stored <= buf.ladder.zeta(k)]) for k in range(-17, 18)
                     if (stored <= buf.ladder.zeta(k)).any()}
    fixed = [k for k, m in inside_median.items() if 0.25 <= m <= 0.75]
    assert fixed and all(min(fixed) - 1 <= k <= max(fixed) + 1 for k in rungs[-30:])


@given(hnp.arrays(np.float32, 50, elements=st.floats(0, 5, width=32)), st.floats(0, 5))
def test_window_is_exact_threshold(drift, zeta):
    window = consistency_window(drift, zeta)
    assert [bool(w) for w in window] == [float(d) <= zeta for d in drift]
    assert consistency_window(np.array([0.5], np.float32), 0.5)[0]  # C = zeta is inside


@given(hnp.arrays(np.float64, 20, elements=st.floats(0, 100)), st.floats(0, 2), st.floats(1e-8, 1))
def test_td_priority_formula(td, alpha, eps):
    np.testing.assert_allclose(td_priority(td, alpha, eps), [(d + eps) ** alpha for d in td], rtol=1e-12)


def test_sampling_matches_priorities_chi_square():
    rng = np.random.default_rng(2)
    priority, window = rng.uniform(0.1, 3, 40), rng.random(40) < 0.6
    draws = sample_indices(priority, window, 100_000, rng)
    assert_draws_follow(draws, np.where(window, priority, 0) / priority[window].sum())


def test_sampling_empty_window_raises():
    with pytest.raises(ValueError, match="window"):
        sample_indices(np.ones(5), np.zeros(5, bool), 3, np.random.default_rng(0))


# --- the buffer ------------------------------------------------------------------------------

def transitions(n, obs_dims=(4, 2), act_dims=(2, 1), state_dim=5, rng=None, kind="gaussian", mu=None):
    """n random transitions for add(), as keyword arguments."""
    rng = rng or np.random.default_rng(0)
    f = lambda *shape: rng.standard_normal((n, *shape)).astype(np.float32)
    if kind == "gaussian":
        psi = [dict(mean=f(d) if mu is None else np.full((n, d), mu, np.float32),
                    log_std=f(d) * 0.1 - 1, u=f(d)) for d in act_dims]
    else:
        psi = [dict(mu=f(d) if mu is None else np.full((n, d), mu, np.float32)) for d in act_dims]
    return dict(obs=[f(d) for d in obs_dims], act=[np.tanh(f(d)) for d in act_dims], rew=f(len(obs_dims)),
                next_obs=[f(d) for d in obs_dims], state=f(state_dim), next_state=f(state_dim),
                terminated=rng.random(n) < 0.1, psi=psi)


def buffer_with(drift, td, strategy="pcper", capacity=None, **kw):
    """A one-agent deterministic buffer whose rows have exactly the given drift and TD error."""
    n = len(drift)
    buf = ReplayBuffer([3], [1], 2, capacity or n, kind="deterministic", strategy=strategy, seed=0, **kw)
    buf.add(**transitions(n, (3,), (1,), 2, kind="deterministic", mu=0.0))
    buf.update(np.arange(n), td_error=td, psi_new=[dict(mu=np.asarray(drift, np.float32)[:, None])])
    return buf


def window_probs(buf):
    """P(row) by the paper's formula, from the buffer's stored drift, priority and radius."""
    n = buf.size
    window = consistency_window(buf.drift[:n], buf.zeta_eff) if buf.windowed else np.ones(n, bool)
    weight = np.where(window, buf.priority[:n].astype(np.float64), 0.0)
    return weight / weight.sum()


def draw_many(buf, batches, batch_size=128):
    return np.concatenate([buf.sample(batch_size).idx for _ in range(batches)])


@pytest.mark.parametrize("strategy", ["pcper", "pc", "per"])
def test_fast_sampler_matches_sample_indices_distribution(strategy):
    # 40,000 rows: the sampler's hierarchy has two levels. The window holds ~300 scattered rows.
    rng = np.random.default_rng(3)
    n = 40_000
    drift = np.where(rng.random(n) < 0.0075, rng.uniform(0, 0.1, n), rng.uniform(1, 9, n))
    td = rng.uniform(0.2, 3.0, n)  # priorities within 5x of each other: every cell gets draws
    buf = buffer_with(drift, td, strategy, zeta_target=0.04, min_window=0, clamp_zeta=False)
    if strategy == "per":
        # the whole buffer is eligible: 50 cells of consecutive rows, of equal expected mass
        draws = draw_many(buf, 400)
        probs = window_probs(buf)
        cell = np.minimum((np.cumsum(probs) * 50).astype(int), 49)
        counts = np.bincount(cell[draws], minlength=50)
        expected = np.bincount(cell, weights=probs, minlength=50) * len(draws)
        assert ((counts - expected) ** 2 / expected).sum() < chi2_critical(49)
        return
    buf.rung = 1  # zeta = 0.12: the window is the rows with drift <= 0.12
    draws = draw_many(buf, 800)
    probs = window_probs(buf)
    assert buf.zeta_eff == pytest.approx(0.12) and (probs > 0).sum() == (drift <= buf.zeta_eff).sum()
    assert_draws_follow(draws, probs)
    if strategy == "pc":  # uniform inside the window
        assert np.allclose(probs[probs > 0], 1 / (probs > 0).sum())


def test_fast_sampler_stays_exact_as_zeta_moves_and_rows_change():
    rng = np.random.default_rng(4)
    n = 40_000
    # 2% of rows with drift in [1e-4, 0.1], the rest in [1, 10]
    drift = np.where(rng.random(n) < 0.02, 10 ** rng.uniform(-4, -1, n), 10 ** rng.uniform(0, 1, n))
    buf = buffer_with(drift, rng.exponential(1.0, n), zeta_target=0.04, min_window=0, clamp_zeta=False)
    for rung in (3, -4, 0, 2, -1):  # move the window up and down the ladder, updating rows between
        buf.rung = rung
        batch = buf.sample(128)
        buf.update(batch.idx, td_error=rng.exponential(1.0, 128),
                   psi_new=[dict(mu=(batch.psi[0]["mu"] + rng.uniform(-0.05, 0.05, (128, 1))).astype(np.float32))])
    buf.rung = -3  # zeta = 0.04 / 27: a few hundred rows
    draws = draw_many(buf, 300)
    probs = window_probs(buf)  # after sampling: zeta_eff is the radius the last sample used
    assert 100 < (probs > 0).sum() < 1500
    # aggregate the window into 20 cells of equal expected mass so the test has power
    order = np.argsort(np.where(probs > 0, np.cumsum(probs), np.inf))
    support = order[:(probs > 0).sum()]
    cell = np.zeros(n, int)
    cell[support] = np.minimum((np.cumsum(probs[support]) * 20).astype(int), 19)
    assert (probs[draws] > 0).all(), "a row outside the window was drawn"
    counts = np.bincount(cell[draws], minlength=20)
    expected = np.bincount(cell[support], weights=probs[support], minlength=20) * len(draws)
    assert ((counts - expected) ** 2 / expected).sum() < chi2_critical(19)


def test_off_ladder_radius_uses_reference_path():
    drift = np.array([0.0, 1e-30, 1e-25, 5.0, 7.0], np.float32)
    buf = buffer_with(drift, np.ones(5), min_window=0, clamp_zeta=False)
    buf.rung = -60  # zeta ~ 1e-30: far below the ladder
    draws = draw_many(buf, 20, 4)
    assert set(draws) <= {0, 1}


def test_radius_controller_follows_median():
    buf = buffer_with(np.full(101, 0.1), np.ones(101), zeta_target=0.04)  # median 0.1 > 1.5 * 0.04
    assert buf.update_radius() == pytest.approx(0.12)
    buf = buffer_with(np.full(101, 0.04), np.ones(101), zeta_target=0.04)
    assert buf.update_radius() == pytest.approx(0.04)
    # skewed: median 0.001 < 0.5 target shrinks zeta, though the mean (about 0.5) is far above 1.5 target
    skewed = np.where(np.arange(101) < 60, 0.001, 1.25)
    buf = buffer_with(skewed, np.ones(101), zeta_target=0.04, clamp_zeta=False)
    assert buf.update_radius() == pytest.approx(0.04 / 3)
    assert buf.stats()["median_drift"] == pytest.approx(0.001)
    # median 1.0 > 1.5 target grows zeta; the mean, 0.59, lies between 0.5 and 1.5 target
    skewed = np.where(np.arange(101) < 60, 1.0, 0.001)
    buf = buffer_with(skewed, np.ones(101), zeta_target=0.6, clamp_zeta=False)
    assert buf.update_radius() == pytest.approx(0.6 * 3)


def test_median_over_large_buffer_uses_systematic_subset():
    # drift j^2 for row j: the median of any subset is one row's drift, a perfect square, while the
    # whole buffer's median (the mean of its two middle rows) and any mean are not
    n, median_rows = 3000, 101
    buf = buffer_with(np.arange(n, dtype=np.float64) ** 2, np.ones(n), median_rows=median_rows)
    stride = n // median_rows  # 29: rows offset, offset + 29, ... (103 of them, an odd count)
    for _ in range(5):
        buf.update_radius()
        median = buf.stats()["median_drift"]
        row = math.isqrt(int(median))
        assert row * row == median, "not one row's drift: not the median of an odd subset"
        offset = row - (103 // 2) * stride  # the subset's middle row is its 52nd
        assert 0 <= offset < stride
        assert median == np.median(buf.drift[offset:n:stride][:103])
    assert median != np.median(buf.drift[:n])


def test_clamp_keeps_zeta_where_it_changes_the_window():
    drift = np.linspace(0.3, 0.5, 51)  # median 0.4 > 1.5 * target: the bare rule grows zeta forever
    buf = buffer_with(drift, np.ones(51), zeta_target=0.04)
    for _ in range(20):
        buf.update_radius()
    top = buf.ladder.zetas[np.searchsorted(buf.ladder.zetas, drift.max())]  # the rung that just holds every row
    assert buf.zeta == pytest.approx(top) and buf.stats()["clamped"]
    bare = buffer_with(drift, np.ones(51), zeta_target=0.04, clamp_zeta=False)
    for _ in range(20):
        bare.update_radius()
    assert bare.zeta == pytest.approx(0.04 * 3 ** 20)
    assert draw_many(bare, 5, 10).max() < 51  # off the ladder, still sampling all 51 rows


def test_min_window_widens_to_lowest_drift_rows():
    drift = np.arange(1, 201) / 100.0  # 0.01 .. 2.0
    buf = buffer_with(drift, np.ones(200), zeta_target=0.04, min_window=30, clamp_zeta=False)
    buf.rung = -2  # zeta = 0.0044: no row inside
    draws = draw_many(buf, 20)
    s = buf.stats()
    assert s["widened"] and s["window_size"] >= 30 and s["zeta_eff"] > buf.zeta
    # the widened window is the lowest-drift rows, and the lowest rung that holds 30 of them
    stored = buf.drift[:200]
    assert s["window_size"] == consistency_window(stored, s["zeta_eff"]).sum()
    assert consistency_window(stored, s["zeta_eff"] / 3).sum() < 30
    assert consistency_window(stored[draws], s["zeta_eff"]).all()
    bare = buffer_with(drift, np.ones(200), zeta_target=0.04, min_window=0, clamp_zeta=False)
    bare.rung = -2
    with pytest.raises(ValueError, match="window"):
        bare.sample(8)


def test_ring_overwrite_and_new_row_priority():
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=5, strategy="pcper", seed=0)
    first = transitions(5)
    buf.add(**first)
    buf.update(np.arange(5), td_error=np.array([0.5, 3.0, 1.0, 0.0, 0.2]))
    assert buf.max_priority == pytest.approx((3.0 + 1e-6) ** 0.6, rel=1e-6)
    second = transitions(2, rng=np.random.default_rng(9))
    rows = buf.add(**second)
    assert list(rows) == [0, 1] and buf.size == 5 and buf.ptr == 2
    np.testing.assert_array_equal(buf.record[0, buf._field["state"]], second["state"][0])
    np.testing.assert_array_equal(buf.record[2, buf._field["state"]], first["state"][2])
    assert buf.priority[0] == pytest.approx(buf.max_priority) and buf.drift[0] == 0


def test_batch_holds_what_was_added():
    data = transitions(7, rng=np.random.default_rng(10))
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=10, strategy="uniform", seed=0)
    buf.add(**data)
    b = buf.sample(7)
    for j, row in enumerate(b.idx):
        for i in range(2):
            np.testing.assert_array_equal(b.obs[i][j], data["obs"][i][row])
            np.testing.assert_array_equal(b.next_obs[i][j], data["next_obs"][i][row])
            np.testing.assert_array_equal(b.act[i][j], data["act"][i][row])
            for k in ("mean", "log_std", "u"):
                np.testing.assert_array_equal(b.psi[i][k][j], data["psi"][i][k][row])
        np.testing.assert_array_equal(b.rew[j], data["rew"][row])
        np.testing.assert_array_equal(b.state[j], data["state"][row])
        assert b.terminated[j] == data["terminated"][row]
    assert (b.weights == 1).all()


def test_single_transition_add():
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=10, seed=0)
    one = {k: ([x[0] for x in v] if isinstance(v, list) and not isinstance(v[0], dict) else v)
           for k, v in transitions(1).items()}
    one["psi"] = [{k: x[0] for k, x in p.items()} for p in one["psi"]]
    one.update(rew=one["rew"][0], state=one["state"][0], next_state=one["next_state"][0],
               terminated=bool(one["terminated"][0]))
    assert list(buf.add(**one)) == [0] and buf.size == 1


def test_vectorised_drift_equals_policy_drift_with_unequal_action_sizes():
    rng = np.random.default_rng(11)
    buf = ReplayBuffer([4, 2, 3], [3, 1, 3], 5, capacity=50, seed=0)
    data = transitions(50, (4, 2, 3), (3, 1, 3), rng=rng)
    buf.add(**data)
    idx = rng.integers(0, 50, 20)
    new = [dict(mean=rng.normal(size=(20, d)), log_std=rng.normal(size=(20, d)) * 0.2) for d in (3, 1, 3)]
    old = [{k: p[k][idx] for k in ("mean", "log_std")} for p in data["psi"]]
    np.testing.assert_allclose(buf.update_drift(idx, new), policy_drift(old, new, "gaussian"), rtol=1e-5)


def test_strict_window_flags_rows_that_drifted_out():
    buf = buffer_with(np.zeros(40), np.ones(40), zeta_target=0.04, min_window=0)
    batch = buf.sample(40)
    fresh = np.where(np.arange(40) % 2 == 0, 0.01, 0.5).astype(np.float32)[batch.idx]
    ok = buf.consistent(batch.idx, [dict(mu=fresh[:, None])])
    np.testing.assert_array_equal(ok, fresh <= buf.zeta_eff)
    np.testing.assert_allclose(buf.drift[batch.idx], fresh)  # the cache is refreshed


def test_strict_window_judges_by_the_widened_radius():
    drift = np.arange(1, 41) / 100.0  # 0.01 .. 0.40
    buf = buffer_with(drift, np.ones(40), zeta_target=0.04, min_window=20, clamp_zeta=False)
    buf.rung = -3  # zeta = 0.0015: no row inside; min_window widens it to hold 20 rows
    batch = buf.sample(16)
    assert buf.zeta_eff > 0.2 > buf.zeta
    fresh = np.full(16, 0.1, np.float32)  # above zeta, below zeta_eff
    assert buf.consistent(batch.idx, [dict(mu=fresh[:, None])]).all()
    assert not buf.consistent(batch.idx, [dict(mu=np.full((16, 1), 1.0, np.float32))]).any()


def test_refresh_drift_round_robin_and_all():
    buf = buffer_with(np.zeros(10), np.ones(10), refresh_rows=4, refresh_every=1, age_refresh=False)
    psi_fn = lambda agent, obs: dict(mu=np.full((len(obs), 1), 0.25, np.float32))
    buf.refresh_drift(psi_fn)
    assert (buf.drift[:4] == 0.25).all() and (buf.drift[4:] == 0).all()
    buf.refresh_drift(psi_fn)
    buf.refresh_drift(psi_fn)  # wraps: rows 8, 9, 0, 1
    assert (buf.drift == 0.25).all()
    buf.refresh_rows = "all"
    buf.refresh_drift(lambda agent, obs: dict(mu=np.full((len(obs), 1), 0.5, np.float32)))
    assert (buf.drift == 0.5).all() and buf.stats()["drift_staleness_max"] == 0


def test_refresh_every_k_calls_refreshes_k_chunks_at_once_and_survives_save(tmp_path):
    buf = buffer_with(np.zeros(10), np.ones(10), refresh_rows=2, refresh_every=3, age_refresh=False)
    psi_fn = lambda value: lambda agent, obs: dict(mu=np.full((len(obs), 1), value, np.float32))
    buf.refresh_drift(psi_fn(0.25))
    buf.refresh_drift(psi_fn(0.25))
    assert (buf.drift == 0).all()  # calls 1 and 2: nothing
    buf.refresh_drift(psi_fn(0.25))  # call 3: 2 x 3 rows
    assert (buf.drift[:6] == 0.25).all() and (buf.drift[6:] == 0).all()
    buf.refresh_drift(psi_fn(0.5))  # call 4, then a checkpoint mid-cycle
    buf.save(tmp_path / "b.npz")
    buf = ReplayBuffer.load(tmp_path / "b.npz")
    buf.refresh_drift(psi_fn(0.5))
    assert (buf.drift[6:] == 0).all()
    buf.refresh_drift(psi_fn(0.5))  # call 6: rows 6-9, then 0-1 (round robin)
    np.testing.assert_array_equal(buf.drift, [0.5, 0.5] + [0.25] * 4 + [0.5] * 4)


def test_refresh_drift_joint_call_equals_per_agent_calls():
    bufs = [ReplayBuffer([3, 2], [2, 1], 5, 50, strategy="pcper", refresh_rows=7, refresh_every=1,
                         age_refresh=False, seed=0)
            for _ in range(2)]
    for buf in bufs:
        buf.add(**transitions(30, (3, 2), (2, 1), 5))
    shift = {0: 0.3, 1: -0.2}
    per_agent = lambda agent, obs: dict(mean=obs[:, :bufs[0].act_dims[agent]] + shift[agent],
                                        log_std=np.full((len(obs), bufs[0].act_dims[agent]), -0.5))
    calls = []
    joint = lambda obs: calls.append(len(obs)) or [per_agent(i, o) for i, o in enumerate(obs)]
    for _ in range(3):
        bufs[0].refresh_drift(per_agent)
        bufs[1].refresh_drift(joint, joint=True)
    assert calls == [2, 2, 2]  # one call per refresh, with both agents' observations
    np.testing.assert_array_equal(bufs[0].drift, bufs[1].drift)
    assert (bufs[0].drift[:21] > 0).all() and (bufs[0].drift[21:30] == 0).all()


def test_age_refresh_measures_rows_as_their_age_passes_each_power_of_two():
    buf = ReplayBuffer([3], [1], 2, 100, kind="deterministic", strategy="pcper", refresh_rows=0,
                       refresh_every=1, seed=0)
    policy = lambda agent, obs: dict(mu=np.zeros((len(obs), 1)))
    for step in range(80):  # one row added per update, as in training
        buf.add(**transitions(1, (3,), (1,), 2, kind="deterministic", rng=np.random.default_rng(step)))
        before = buf.drift_at[:buf.size].copy()
        buf.n_updates += 1
        buf.refresh_drift(policy)
        measured = np.flatnonzero(buf.drift_at[:buf.size] != before)
        ages = buf.n_added - buf.added_at[measured]  # 1 for the row just added
        expected = {a for a in (1, 2, 4, 8, 16, 32, 64) if a <= buf.size}
        assert set(ages.tolist()) == expected
    assert buf.measured.unmeasured == 0  # every row measured at age 1: no placeholder lasts an update


def test_toy_policy_drift_window_holds_closest_rows():
    """A policy whose mean moves steadily: the window keeps the rows collected most recently."""
    buf = ReplayBuffer([2], [1], 2, capacity=500, kind="gaussian", strategy="pcper", zeta_target=0.04,
                       refresh_rows="all", refresh_every=1, seed=0)
    theta = lambda t: 0.0005 * t  # the policy mean at step t; log_std fixed at 0: KL = (dtheta)^2 / 2
    for t in range(500):
        one = transitions(1, (2,), (1,), 2, rng=np.random.default_rng(t))
        one["psi"] = [dict(mean=np.full((1, 1), theta(t), np.float32), log_std=np.zeros((1, 1), np.float32),
                           u=np.zeros((1, 1), np.float32))]
        buf.add(**one)
    now = theta(500)
    buf.refresh_drift(lambda agent, obs: dict(mean=np.full((len(obs), 1), now), log_std=np.zeros((len(obs), 1))))
    for _ in range(30):
        buf.update_radius()
        draws = buf.sample(64).idx
    closeness = np.abs(theta(np.arange(500)) - now)
    inside = consistency_window(buf.drift[:500], buf.zeta_eff)
    assert 0 < inside.sum() < 500
    assert closeness[inside].max() < closeness[~inside].min()  # the window is the closest rows
    assert inside[draws].all()


def test_checkpoint_round_trip_continues_exactly(tmp_path):
    rng = np.random.default_rng(12)
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=3000, strategy="pcper", beta0=0.4, seed=7)
    buf.add(**transitions(2500, rng=rng))

    def step(b, r):
        b.update_radius()
        batch = b.sample(32)
        b.update(batch.idx, td_error=r.exponential(1, 32),
                 psi_new=[dict(mean=p["mean"] + r.normal(0, 0.1, p["mean"].shape), log_std=p["log_std"]) for p in batch.psi])
        return batch

    for _ in range(20):
        step(buf, rng)
    buf.save(tmp_path / "buf.npz")
    loaded = ReplayBuffer.load(tmp_path / "buf.npz")
    r1, r2 = np.random.default_rng(13), np.random.default_rng(13)
    for _ in range(10):
        a, b = step(buf, r1), step(loaded, r2)
        np.testing.assert_array_equal(a.idx, b.idx)
        np.testing.assert_array_equal(a.weights, b.weights)
    assert buf.stats() == loaded.stats()
    assert not (tmp_path / "buf.npz.tmp").exists()


def test_checkpoint_size_follows_rows_stored_not_capacity(tmp_path):
    small = ReplayBuffer([4, 2], [2, 1], 5, capacity=200, strategy="pcper", beta0=0.4, seed=7)
    huge = ReplayBuffer([4, 2], [2, 1], 5, capacity=5_000_000, strategy="pcper", beta0=0.4, seed=7)
    data = transitions(150, rng=np.random.default_rng(12))
    for buf in (small, huge):
        buf.add(**data)
        buf.update(np.arange(150), td_error=np.linspace(0, 2, 150))
        buf.save(tmp_path / f"{buf.capacity}.npz")
    sizes = [os.path.getsize(tmp_path / f"{c}.npz") for c in (200, 5_000_000)]
    assert sizes[1] < 1.2 * sizes[0] < 100_000  # the capacity's 48 MB of block sums are not written
    loaded = ReplayBuffer.load(tmp_path / "5000000.npz")
    for a, b in ((huge.index._bucket_sums(), loaded.index._bucket_sums()), (huge.index._block_min, loaded.index._block_min),
                 *zip(huge.index._mass, loaded.index._mass)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(huge.sample(64).idx, loaded.sample(64).idx)


def test_len_is_rows_stored():
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=10, seed=0)
    assert len(buf) == 0
    buf.add(**transitions(7))
    assert len(buf) == 7
    buf.add(**transitions(7))
    assert len(buf) == 10


def test_priority_beyond_float32_is_rejected_and_nothing_written():
    buf = buffer_with(np.zeros(10), np.ones(10), alpha=4.0)
    before = buf.priority.copy()
    with pytest.raises(ValueError, match="beyond float32"):
        buf.update(np.arange(3), td_error=np.array([1.0, 1e12, 2.0]))
    np.testing.assert_array_equal(buf.priority, before)


def test_fast_sampler_with_no_positive_priority_raises_like_the_reference():
    buf = buffer_with(np.zeros(10), np.ones(10), strategy="per")
    buf.priority[:] = 0.0  # what an underflowing priority would leave: no mass anywhere
    buf.index._mass[-1][:] = 0.0
    with pytest.raises(ValueError, match="no row with positive priority"):
        buf.sample(4)


def test_per_weights_match_formula_on_window():
    rng = np.random.default_rng(14)
    drift = np.where(np.arange(300) < 150, 0.01, 2.0)
    buf = buffer_with(drift, rng.exponential(1.0, 300), zeta_target=0.04, beta0=0.4, beta_steps=100)
    batch = buf.sample(64)
    beta = 0.4 + 0.6 * 1 / 100  # one sample call so far
    probs = window_probs(buf)
    inside = probs > 0
    w = (inside.sum() * probs[inside]) ** -beta
    expected = (inside.sum() * probs[batch.idx]) ** -beta / w.max()
    np.testing.assert_allclose(batch.weights, expected, rtol=1e-5)
    per = buffer_with(drift, rng.exponential(1.0, 300), strategy="per", beta0=0.4, beta_steps=100)
    batch = per.sample(64)
    probs = window_probs(per)
    w = (300 * probs) ** -beta
    np.testing.assert_allclose(batch.weights, w[batch.idx] / w.max(), rtol=1e-5)


def test_duplicate_rows_keep_last_td_error():
    buf = buffer_with(np.zeros(4), np.ones(4))
    buf.update_priorities(np.array([2, 1, 2]), np.array([5.0, 1.0, 0.25]))
    assert buf.priority[2] == pytest.approx((0.25 + 1e-6) ** 0.6, rel=1e-6)
    probs = window_probs(buf)
    assert_draws_follow(draw_many(buf, 3000, 4), probs)


def test_stats_report_window_and_ages():
    buf = buffer_with(np.array([0.01] * 60 + [1.0] * 40), np.ones(100), zeta_target=0.04, min_window=0)
    buf.sample(10)
    s = buf.stats()
    assert s["window_size"] == 60 and s["window_frac"] == pytest.approx(0.6)
    assert s["zeta"] == s["zeta_eff"] == pytest.approx(0.04)
    assert s["sample_age"] > 0 and s["drift_staleness_max"] == 1
    assert s["sample_drift_staleness"] == 1  # drift set at update 0, sampled at update 1
    for key in ("median_drift", "sample_drift_staleness", "drift_staleness_mean", "clamped", "widened"):
        assert key in s


def test_memory_stays_near_payload():
    buf = ReplayBuffer([18] * 3, [5] * 3, 54, capacity=100_000)
    assert buf.nbytes() / buf.record.nbytes < 1.3


# --- bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(strategy="prioritized"), "strategy must be one of"),
    (dict(kind="beta"), "kind must be one of"),
    (dict(kappa=1.0), "kappa"),
    (dict(kappa=0.5), "kappa"),
    (dict(alpha=-0.1), "alpha"),
    (dict(eps=0.0), "eps"),
    (dict(zeta_target=-1.0), "zeta_target"),
    (dict(capacity=0), "capacity"),
    (dict(beta0=1.5), "beta0"),
    (dict(refresh_rows="some"), "refresh_rows"),
    (dict(refresh_every=0), "refresh_every"),
    (dict(min_window=-1), "min_window"),
    (dict(alpha=8.0), "below float32's smallest normal"),  # eps**alpha = 1e-48: zero TD error, zero priority
])
def test_bad_constructor_arguments(kwargs, match):
    args = dict(obs_dims=[4, 2], act_dims=[2, 1], state_dim=5, capacity=10) | kwargs
    with pytest.raises(ValueError, match=match):
        ReplayBuffer(**args)


def test_agent_count_mismatch_in_sizes():
    with pytest.raises(ValueError, match="obs_dims and act_dims"):
        ReplayBuffer([4, 2], [2], 5, 10)


@pytest.mark.parametrize("field, bad, match", [
    ("obs", lambda d: d["obs"][:1], r"obs must be a list of 2"),
    ("obs", lambda d: [d["obs"][0][:, :3], d["obs"][1]], r"obs\[0\] must have shape \(6, 4\)"),
    ("act", lambda d: [d["act"][0], d["act"][1][:5]], r"act\[1\] must have shape"),
    ("rew", lambda d: np.where(np.arange(2) == 1, np.nan, d["rew"]), "rew contains NaN"),
    ("rew", lambda d: d["rew"][:, :1], r"rew must have shape \(6, 2\)"),
    ("state", lambda d: d["state"][:, :, None], "state must have shape"),
    ("next_state", lambda d: np.full_like(d["next_state"], np.inf), "next_state contains NaN or inf"),
    ("terminated", lambda d: np.full(6, 0.5), "terminated"),
    ("rew", lambda d: d["rew"].astype(str), "must be numeric"),
    ("psi", lambda d: [dict(mean=d["psi"][0]["mean"], log_std=d["psi"][0]["log_std"]), d["psi"][1]], "missing"),
    ("psi", lambda d: [dict(d["psi"][0], u=d["psi"][0]["u"] * np.nan), d["psi"][1]], "psi.*contains NaN"),
])
def test_add_rejects_bad_batch_and_writes_nothing(field, bad, match):
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=10, seed=0)
    buf.add(**transitions(3))
    before = (buf.record.copy(), buf.size, buf.ptr, buf.priority.copy(), buf.index._count.copy())
    data = transitions(6, rng=np.random.default_rng(1))
    data[field] = bad(data)
    with pytest.raises(ValueError, match=match):
        buf.add(**data)
    after = (buf.record, buf.size, buf.ptr, buf.priority, buf.index._count)
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)


def test_add_more_rows_than_capacity():
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=4)
    with pytest.raises(ValueError, match="capacity 4"):
        buf.add(**transitions(5))


def test_bad_sample_and_update_arguments():
    buf = buffer_with(np.zeros(10), np.ones(10))
    with pytest.raises(ValueError, match="batch_size=11 rows: the buffer holds 10"):
        buf.sample(11)
    with pytest.raises(ValueError, match="batch_size"):
        buf.sample(0)
    for bad in (np.nan, np.inf, -1.0):
        with pytest.raises(ValueError, match="td_error must be finite and non-negative"):
            buf.update_priorities(np.arange(3), np.array([1.0, bad, 1.0]))
    with pytest.raises(ValueError, match="td_error must have shape"):
        buf.update_priorities(np.arange(3), np.ones(4))
    with pytest.raises(ValueError, match=r"idx must lie in \[0, 10\)"):
        buf.update_priorities(np.array([3, 10]), np.ones(2))
    with pytest.raises(ValueError, match="idx must be a 1-d integer array"):
        buf.update_priorities(np.array([0.5]), np.ones(1))
    with pytest.raises(ValueError, match=r"psi_new.*contains NaN"):
        buf.update_drift(np.arange(2), [dict(mu=np.array([[np.nan], [0.0]]))])
    with pytest.raises(ValueError, match=r"psi_new\[0\] must be a dict with keys \['mu'\]"):
        buf.update_drift(np.arange(2), [dict(mean=np.zeros((2, 1)))])
    assert buf.size == 10 and not np.isnan(buf.drift).any()


@pytest.mark.parametrize("key, value", [("mean", np.nan), ("mean", np.inf), ("mean", -np.inf),
                                        ("log_std", np.nan), ("log_std", np.inf), ("log_std", -np.inf)])
def test_non_finite_gaussian_psi_new_is_rejected_and_nothing_written(key, value):
    """update checks psi_new through the drift it gives: every NaN or inf must make that non-finite."""
    buf = ReplayBuffer([4, 2], [2, 1], 5, capacity=8, strategy="pcper", seed=0)
    buf.add(**transitions(6))
    before = (buf.drift.copy(), buf.priority.copy(), buf.index.bucket.copy())
    psi_new = [dict(mean=np.zeros((6, d)), log_std=np.full((6, d), -1.0)) for d in (2, 1)]
    psi_new[1][key][4, 0] = value
    with pytest.raises(ValueError, match="psi_new contains NaN or inf"):
        buf.update(np.arange(6), td_error=np.ones(6), psi_new=psi_new)
    for a, b in zip(before, (buf.drift, buf.priority, buf.index.bucket)):
        np.testing.assert_array_equal(a, b)


def test_module_imports_only_numpy_and_stdlib():
    import ast
    import sys
    tree = ast.parse(open(pcper.__file__).read())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert names - {"numpy"} <= set(sys.stdlib_module_names), names


# --- every cached sum against a brute-force recount, under random operations ----------------------

class BufferMachine(RuleBasedStateMachine):
    """add (with ring wrap-around), update, refresh_drift, update_radius and sample in any order; after
    each, every sum the sampler keeps is recomputed from the stored drift and priority."""

    CAPACITY = 150  # five blocks, the last one partial

    @initialize(strategy=st.sampled_from(["pcper", "pc", "per", "uniform"]), per_weights=st.booleans(),
                seed=st.integers(0, 2 ** 16))
    def start(self, strategy, per_weights, seed):
        self.rng = np.random.default_rng(seed)
        self.buf = ReplayBuffer([3], [1], 2, self.CAPACITY, kind="deterministic", strategy=strategy,
                                beta0=0.4 if per_weights else None, min_window=8, refresh_rows=20,
                                refresh_every=1, median_rows=31, seed=seed)

    @rule(n=st.integers(1, 70))
    def add(self, n):
        self.buf.add(**transitions(n, (3,), (1,), 2, rng=self.rng, kind="deterministic"))

    @rule()
    def add_one(self):  # a single row takes the index's scalar path
        self.add(1)

    @precondition(lambda self: self.buf.size > 0)
    @rule(k=st.integers(1, 40), scale=st.sampled_from([0.0, 1e-3, 0.05, 1.0, 30.0]))
    def update(self, k, scale):
        idx = self.rng.integers(0, self.buf.size, k)  # duplicates included
        old = self.buf.record[idx, self.buf._field["mu"]]
        self.buf.update(idx, td_error=self.rng.exponential(1.0, k) * scale,
                        psi_new=[dict(mu=old + self.rng.normal(0, scale + 1e-9, (k, 1)))])

    @precondition(lambda self: self.buf.size > 0)
    @rule(scale=st.sampled_from([0.0, 0.01, 0.3, 5.0]))
    def refresh_drift(self, scale):
        self.buf.refresh_drift(lambda agent, obs: dict(mu=scale * obs[:, :1]))

    @rule()
    def update_radius(self):
        self.buf.update_radius()

    @precondition(lambda self: self.buf.size >= 8)
    @rule(k=st.integers(1, 8))
    def sample(self, k):
        batch = self.buf.sample(k)
        if self.buf.windowed:  # every draw is inside the window the sample used
            assert consistency_window(self.buf.drift[batch.idx], self.buf.zeta_eff).all()

    @invariant()
    def sums_match_brute_force(self):
        buf = self.buf
        n, cap = buf.size, buf.capacity
        drift, priority = buf.drift[:n].astype(np.float64), buf.priority[:n].astype(np.float64)
        expected_bucket = np.searchsorted(buf.ladder.zetas, buf.drift[:n]) if buf.windowed else np.zeros(n, int)
        np.testing.assert_array_equal(buf.index.bucket[:n], expected_bucket)
        assert (buf.index.bucket[n:] == buf.index._empty).all() and (buf.priority[n:] == 0).all()
        assert len(buf) == n
        np.testing.assert_array_equal(buf.index._count, np.bincount(buf.index.bucket[:cap], minlength=buf.index._empty + 1))
        rows = np.arange(n)
        mass = np.zeros_like(buf.index._bucket_mass)
        np.add.at(mass, (rows // pcper.FAN, expected_bucket), priority)
        summed = ~buf.index._stale  # a written block's bucket sums wait for the window's next move
        np.testing.assert_allclose(buf.index._bucket_mass[summed], mass[summed], rtol=1e-9, atol=1e-9)
        inside = expected_bucket <= buf.index._window_level
        window_mass = np.zeros_like(buf.index._mass[0])
        np.add.at(window_mass, rows[inside] // pcper.FAN, priority[inside])
        np.testing.assert_allclose(buf.index._mass[0], window_mass, rtol=1e-9, atol=1e-9)
        for below, above in zip(buf.index._mass, buf.index._mass[1:]):
            np.testing.assert_allclose(above[:len(below) // pcper.FAN], below.reshape(-1, pcper.FAN).sum(1), rtol=1e-9)
        if buf.index._block_min is not None:
            block_min = np.full_like(buf.index._block_min, np.inf)
            np.minimum.at(block_min, (expected_bucket, rows // pcper.FAN), priority)
            e = buf.index._empty  # the unstored rows' bucket is never in a window: its minimum is not read
            np.testing.assert_array_equal(buf.index._block_min[:e], block_min[:e])
            np.testing.assert_array_equal(buf.index._bucket_min[:e], block_min[:e].min(axis=1))
        assert buf.measured.unmeasured == n - buf.measured.flags[:n].sum() and not buf.measured.flags[n:].any()
        if buf.windowed and n:
            s = buf.stats()
            assert s["window_size"] == consistency_window(drift, s["zeta_eff"]).sum()
            assert s["zeta"] == buf.ladder.zetas[buf.rung + buf.ladder.R] or not buf.clamp_zeta


BufferMachine.TestCase.settings = settings(max_examples=40, stateful_step_count=30, deadline=None,
                                           derandomize=True)
test_buffer_sums_under_random_operations = BufferMachine.TestCase


class FlatAgainstLadder(RuleBasedStateMachine):
    """The same operations on a flat-index and a ladder-index buffer: after each, the same window,
    the same per-row sampling probabilities (computed from each index, not sampled) and the same
    stats(). Two agents with one action dimension each, so that both drift computations agree to
    the last bit; rows to update are drawn by the test, so both buffers see the same ones."""

    @initialize(strategy=st.sampled_from(["pcper", "pc", "per"]), per_weights=st.booleans(),
                min_window=st.sampled_from([0, 8]), clamp=st.booleans(), seed=st.integers(0, 2 ** 16),
                controller=st.sampled_from(list(pcper.CONTROLLERS)), steps=st.sampled_from([1, 4]),
                frac=st.sampled_from([0.05, 0.3, 1.0]))
    def start(self, strategy, per_weights, min_window, clamp, seed, controller, steps, frac):
        self.rng = np.random.default_rng(seed)
        controller = controller if pcper.STRATEGIES[strategy]["windowed"] else "paper"  # per has no window to move
        make = lambda index: ReplayBuffer([3, 2], [1, 1], 2, 150, kind="deterministic", strategy=strategy,
                                          beta0=0.4 if per_weights else None, min_window=min_window,
                                          clamp_zeta=clamp, refresh_rows=20, refresh_every=1, median_rows=1000,
                                          index=index, controller=controller, window_frac=frac,
                                          ladder_steps=steps, seed=seed)
        self.bufs = [make("flat"), make("ladder")]

    @rule(n=st.integers(1, 70), scale=st.sampled_from([0.0, 1e-3, 0.1, 3.0]))
    def add(self, n, scale):  # then drift of about `scale` for the new rows, as a refresh would give
        data = transitions(n, (3, 2), (1, 1), 2, rng=self.rng, kind="deterministic")
        moved = [dict(mu=p["mu"] + self.rng.normal(0, scale, (n, 1))) for p in data["psi"]]
        for buf in self.bufs:
            rows = buf.add(**data)
            buf.update(rows, psi_new=moved)

    @rule(scale=st.sampled_from([0.0, 1e-3, 3.0]))
    def add_one(self, scale):  # one row: the ladder index's scalar path, for the add and the update
        self.add(1, scale)

    @precondition(lambda self: self.bufs[0].size > 0)
    @rule(k=st.integers(1, 40), scale=st.sampled_from([0.0, 1e-3, 0.05, 1.0, 30.0]))
    def update(self, k, scale):
        idx = self.rng.integers(0, self.bufs[0].size, k)
        td = self.rng.exponential(1.0, k) * scale
        psi_new = [dict(mu=self.bufs[0].record[idx, sl] + self.rng.normal(0, scale + 1e-9, (k, 1)))
                   for sl in self.bufs[0]._agent_slices["mu"]]
        for buf in self.bufs:
            buf.update(idx, td_error=td, psi_new=psi_new)

    @precondition(lambda self: self.bufs[0].size > 0)
    @rule(scale=st.sampled_from([0.0, 0.01, 0.3, 5.0]))
    def refresh_drift(self, scale):
        for buf in self.bufs:
            buf.refresh_drift(lambda agent, obs: dict(mu=scale * obs[:, :1]))

    @rule()
    def update_radius(self):
        zetas = [buf.update_radius() for buf in self.bufs]
        assert zetas[0] == zetas[1] and self.bufs[0].rung == self.bufs[1].rung

    @rule(rung=st.integers(-40, 40))
    def move_zeta(self, rung):  # anywhere on the ladder or off it, as with the safeguards off
        for buf in self.bufs:
            buf.rung = rung

    @precondition(lambda self: self.bufs[0].size >= 8)
    @rule(k=st.integers(1, 8))
    def sample(self, k):
        outcomes = []
        for buf in self.bufs:
            try:
                idx = buf.sample(k).idx
                outcomes.append(None)
                assert (buf.index.probabilities(buf._last["rung_eff"], buf.size)[idx] > 0).all()
            except ValueError as e:  # an empty window (min_window 0, clamp off): both must refuse
                outcomes.append(str(e).split(":")[0])
        assert (outcomes[0] is None) == (outcomes[1] is None), outcomes

    @invariant()
    def same_window_probabilities_and_stats(self):
        flat, ladder = self.bufs
        n = flat.size
        np.testing.assert_array_equal(flat.drift[:n], ladder.drift[:n])
        np.testing.assert_array_equal(flat.priority[:n], ladder.priority[:n])
        if not n:
            return
        rung = flat._last["rung_eff"]
        assert ladder._last["rung_eff"] == rung
        assert flat.index.count(rung, n) == ladder.index.count(rung, n)
        np.testing.assert_allclose(flat.index.probabilities(rung, n), ladder.index.probabilities(rung, n),
                                   rtol=1e-9, atol=1e-15)
        if flat.beta0 is not None:
            assert flat.index.min_priority(rung, n) == ladder.index.min_priority(rung, n)
        drawn = ("sample_age", "sample_drift_staleness")  # which rows were drawn differs, by design
        a, b = ({k: v for k, v in buf.stats().items() if k not in drawn} for buf in self.bufs)
        assert a.keys() == b.keys() and all(a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in a), (a, b)


FlatAgainstLadder.TestCase.settings = settings(max_examples=150, stateful_step_count=50, deadline=None,
                                               derandomize=True)
test_flat_and_ladder_index_agree = FlatAgainstLadder.TestCase


def test_lower_clamp_looks_past_placeholder_drift():
    # 50 rows measured at drift 1.0, then 50 new rows whose drift 0 is only a placeholder
    buf = buffer_with(np.ones(50), np.ones(50), capacity=100, zeta_target=40.0)  # median 1 < 0.5 target
    buf.add(**transitions(50, (3,), (1,), 2, kind="deterministic", mu=0.0))
    for _ in range(60):
        buf.update_radius()
    assert buf.zeta >= 1.0 and buf.zeta == buf.ladder.zeta(buf.ladder.rung_at_least(1.0))
    assert buf.measured.unmeasured == 50


def test_placeholder_count_follows_overwrites_and_measures():
    # an independent model: the set of stored rows whose drift has been measured
    rng = np.random.default_rng(3)
    buf = ReplayBuffer([3], [1], 2, 40, kind="deterministic", strategy="pcper", seed=0)
    measured = set()
    for step in range(30):
        n = int(rng.integers(1, 15))
        rows = buf.add(**transitions(n, (3,), (1,), 2, rng=rng, kind="deterministic"))
        measured -= set(rows.tolist())
        idx = np.unique(rng.integers(0, buf.size, int(rng.integers(1, 10))))
        buf.update(idx, psi_new=[dict(mu=np.zeros((len(idx), 1)))])
        measured |= set(idx.tolist())
        assert buf.measured.unmeasured == buf.size - len(measured), step


def test_lower_clamp_stops_where_the_window_still_holds_min_window_rows():
    # the newest rows measured just after they entered: tiny drift; the median far below the target
    drift = np.concatenate([10 ** np.linspace(-12, -9, 20), np.linspace(0.5, 1.0, 180)])
    buf = buffer_with(drift, np.ones(200), zeta_target=40.0, min_window=50)
    for _ in range(60):
        buf.update_radius()
    held = consistency_window(buf.drift[:200], buf.zeta).sum()
    assert held >= 50 > consistency_window(buf.drift[:200], buf.zeta / 3).sum() and buf.zeta > 1e-6


def test_drift_beyond_the_ladder_is_cached_at_its_top():
    buf = buffer_with(np.array([0.01, 1e12, 1e12, 1e12]), np.ones(4), zeta_target=0.04)
    assert (buf.drift[1:] == buf.ladder.top).all() and buf.ladder.top <= buf.ladder.zetas[-1]
    for _ in range(100):  # the median is far above the target: zeta climbs, and stops at the top rung
        buf.update_radius()
    buf.sample(4)
    assert buf.rung == buf.ladder.R and buf.stats()["window_size"] == 4


def test_a_finer_ladder_keeps_the_controllers_factor():
    fine = Ladder(0.04, 3.0, steps=4)
    np.testing.assert_allclose(fine.zetas[4::4] / fine.zetas[:-4:4], 3.0)
    assert fine.zeta(4) == pytest.approx(0.12) and fine.rung_at_least(0.12) == 4
    buf = buffer_with(np.full(101, 0.1), np.ones(101), zeta_target=0.04, ladder_steps=4)
    assert buf.update_radius() == pytest.approx(0.12)  # one factor kappa, as Algorithm 1 says


def test_ladder_span_is_as_documented():
    assert Ladder(0.04, 3.0).zetas[[0, -1]] == pytest.approx([0.04 / 3 ** 17, 0.04 * 3 ** 17])
    assert 0.04 * 3 ** 17 >= 0.04 * 1e8


@pytest.mark.parametrize("kappa", [1.01, 1.05, 1.1, 1.36, 1.5, 2.0, 3.0, 10.0, 1e4])
@pytest.mark.parametrize("steps", [1, 2, 4, 8])
def test_ladder_spans_ten_to_the_eight_either_way_or_refuses(kappa, steps):
    need = 2 * math.ceil(steps * 8 * math.log(10) / math.log(kappa)) + 1
    if need > pcper.MAX_RUNGS:
        with pytest.raises(ValueError, match=f"kappa={kappa} with ladder_steps={steps} needs {need} rungs"):
            Ladder(0.04, kappa, steps)
        return
    ladder = Ladder(0.04, kappa, steps)
    assert ladder.zetas[0] <= 0.04 * 1e-8 * (1 + 1e-12) and ladder.zetas[-1] >= 0.04 * 1e8 * (1 - 1e-12)
    # a row 1e7 zeta_0 away is below the top: a window below the top rung leaves it out
    buf = buffer_with(np.array([0.04, 0.04 * 1e7]), np.ones(2), zeta_target=0.04, kappa=kappa, ladder_steps=steps,
                      min_window=0, clamp_zeta=False)
    below = ladder.rung_at_least(0.04 * 1e7) - 1
    assert buf.drift[1] == np.float32(0.04 * 1e7) and ladder.tabulated(below + 1) and buf.index.count(below, 2) == 1


def window_median_of(buf):
    """window_median as update_radius calls it for the consistency controller."""
    n = buf.size
    return pcper.window_median(buf.drift[:n], buf.measured.flags[:n] if buf.measured.unmeasured else None,
                               buf.zeta, buf.median_rows, buf.rng)


def test_controller_medians_leave_placeholder_rows_out():
    # 50 rows measured at drift 1.0, then 50 new rows whose drift 0 is a placeholder
    buf = buffer_with(np.ones(50), np.ones(50), capacity=100, zeta_target=0.5, clamp_zeta=False, min_window=0)
    buf.add(**transitions(50, (3,), (1,), 2, kind="deterministic", mu=0.0))
    before = buf.zeta
    buf.update_radius()  # measured median 1.0 > 1.5 target: wider (with the zeros it would be 0.5: unchanged)
    assert buf.stats()["median_drift"] == 1.0 and buf.zeta == pytest.approx(3 * before)
    assert pcper.median_drift(np.zeros(5, np.float32), 10, None, np.zeros(5, bool)) != \
        pcper.median_drift(np.zeros(5, np.float32), 10, None, np.zeros(5, bool))  # nan: nothing measured
    c = buffer_with(np.full(50, 0.1), np.ones(50), capacity=100, controller="consistency", zeta_target=0.1,
                    clamp_zeta=False, min_window=0)
    c.add(**transitions(50, (3,), (1,), 2, kind="deterministic", mu=0.0))
    c.rung = 1  # zeta 0.3: every row inside
    assert window_median_of(c) == np.float32(0.1)  # the 50 placeholders inside the window are not counted


def test_consistency_controller_reads_the_window_at_zeta():
    drift = np.concatenate([np.full(50, 0.01), np.full(100, 0.1)])
    buf = buffer_with(drift, np.ones(150), controller="consistency", zeta_target=0.04, clamp_zeta=False,
                      min_window=0)
    buf.rung = 0  # zeta 0.04: the window holds the 0.01 rows only, median 0.01 < 0.5 target
    assert window_median_of(buf) == np.float32(0.01)
    buf.update_radius()
    assert buf.zeta == pytest.approx(0.12)  # widened; the window at 0.12 (median 0.1) would narrow it


@pytest.mark.parametrize("per_update", [1, 3])
def test_age_refresh_counts_every_row_added_since_the_last_pass(per_update):
    buf = ReplayBuffer([3], [1], 2, 400, kind="deterministic", strategy="pcper", refresh_rows=0,
                       refresh_every=4, seed=0)
    policy = lambda agent, obs: dict(mu=np.zeros((len(obs), 1)))
    rng, since = np.random.default_rng(0), 0
    for step in range(60):
        buf.add(**transitions(per_update, (3,), (1,), 2, kind="deterministic", rng=rng))
        since += per_update
        before = buf.drift_at[:buf.size].copy()
        buf.n_updates += 1
        buf.refresh_drift(policy)
        if (step + 1) % 4:
            assert (buf.drift_at[:buf.size] == before).all()
            continue
        age = buf.n_added - buf.added_at[:buf.size]  # 1 for the row just added
        powers = 2 ** np.arange(12)
        crossed = ((age[:, None] - since < powers) & (powers <= age[:, None])).any(axis=1)
        np.testing.assert_array_equal(buf.drift_at[:buf.size] != before, crossed)
        since = 0

def test_fresh_drift_beyond_the_top_is_returned_as_cached():
    far = np.array([0.01, 1e12, 1e12, 1e12])
    buf = buffer_with(far, np.ones(4), zeta_target=0.04)
    for _ in range(100):  # zeta climbs to the top rung, whose window holds every row
        buf.update_radius()
    buf.sample(4)
    psi_new = [dict(mu=far.astype(np.float32)[:, None])]
    fresh = buf.update(np.arange(4), psi_new=psi_new)
    assert (fresh == buf.drift[:4]).all() and fresh.max() == buf.ladder.top
    assert not (fresh > buf.zeta_eff).any() and buf.consistent(np.arange(4), psi_new).all()


# --- one agent: plain arrays in and out, the same buffer underneath ------------------------------

def one_agent_rows(n, rng):
    f = lambda *shape: rng.standard_normal((n, *shape)).astype(np.float32)
    return dict(obs=f(3), act=np.tanh(f(1)), rew=f(), next_obs=f(3), terminated=rng.random(n) < 0.1,
                psi=dict(mean=f(1), log_std=f(1) * 0.1 - 1, u=f(1)))


@pytest.mark.parametrize("strategy", ["uniform", "per", "pcper"])
def test_one_agent_form_is_the_multi_agent_buffer_without_its_scaffolding(strategy):
    rng = np.random.default_rng(0)
    single = ReplayBuffer(3, 1, None, 500, strategy=strategy, seed=1)
    lists = ReplayBuffer([3], [1], None, 500, strategy=strategy, seed=1)
    data = one_agent_rows(300, rng)
    single.add(**data)
    lists.add(obs=[data["obs"]], act=[data["act"]], rew=data["rew"][:, None], next_obs=[data["next_obs"]],
              terminated=data["terminated"], psi=[data["psi"]])
    one = {k: (v[0] if k not in ("rew", "terminated", "psi") else v[0] if k != "psi" else
               {q: x[0] for q, x in v.items()}) for k, v in data.items()}
    single.add(obs=one["obs"], act=one["act"], rew=float(one["rew"]), next_obs=one["next_obs"],
               terminated=bool(one["terminated"]), psi=one["psi"])  # one row: a scalar reward, no n
    lists.add(obs=[one["obs"]], act=[one["act"]], rew=np.array([[one["rew"]]]), next_obs=[one["next_obs"]],
              terminated=bool(one["terminated"]), psi=[one["psi"]])
    for _ in range(5):
        single.update_radius(), lists.update_radius()
        a, b = single.sample(64), lists.sample(64)
        np.testing.assert_array_equal(a.idx, b.idx)
        assert a.obs.shape == (64, 3) and a.act.shape == (64, 1) and a.rew.shape == (64,) and a.state is None
        np.testing.assert_array_equal(a.obs, b.obs[0])
        np.testing.assert_array_equal(a.rew, b.rew[:, 0])
        np.testing.assert_array_equal(a.psi["mean"], b.psi[0]["mean"])
        psi_new = dict(mean=a.psi["mean"] + 0.1, log_std=a.psi["log_std"])
        td = np.abs(a.rew)
        fa, fb = single.update(a.idx, td_error=td, psi_new=psi_new), lists.update(b.idx, td_error=td, psi_new=[psi_new])
        assert (fa is None) == (fb is None) and (fa is None or np.array_equal(fa, fb))
        single.refresh_drift(lambda obs: dict(mean=obs[:, :1], log_std=np.zeros((len(obs), 1))))
        lists.refresh_drift(lambda agent, obs: dict(mean=obs[:, :1], log_std=np.zeros((len(obs), 1))))
    np.testing.assert_array_equal(single.drift, lists.drift)
    np.testing.assert_array_equal(single.priority, lists.priority)


def test_one_agent_buffer_saves_and_loads_in_its_form(tmp_path):
    buf = ReplayBuffer(3, 1, None, 100, seed=0)
    buf.add(**one_agent_rows(20, np.random.default_rng(0)))
    buf.save(str(tmp_path / "b.npz"))
    again = ReplayBuffer.load(str(tmp_path / "b.npz"))
    assert again.single and again.state_dim is None and again.sample(4).obs.shape == (4, 3)


def test_a_buffer_without_state_stores_none():
    buf = ReplayBuffer([3, 2], [1, 1], None, 50, kind="deterministic", seed=0)
    buf.add(**{**transitions(10, (3, 2), (1, 1), 2, kind="deterministic"), "state": None, "next_state": None})
    batch = buf.sample(4)
    assert batch.state is None and batch.next_state is None
    with pytest.raises(ValueError, match="state must be None: this buffer was made with state_dim=None"):
        buf.add(**transitions(1, (3, 2), (1, 1), 2, kind="deterministic"))


# --- errors that name what the caller did ------------------------------------------------------

def one_line_error(fn, match):
    with pytest.raises(ValueError, match=match) as e:
        fn()
    assert len(str(e.value).splitlines()) == 1


def test_errors_name_the_argument_and_what_it_allows():
    import types
    one_line_error(lambda: ReplayBuffer("3", 1, None, 10), r"obs_dims must be an int >= 1 \(one agent\) or a list")
    one_line_error(lambda: ReplayBuffer([3, 2.5], [1, 1], 2, 10), "obs_dims must be an int >= 1")
    one_line_error(lambda: ReplayBuffer(3, 1, None, 10, controller="quantle"), r"controller must be one of \['paper'")
    one_line_error(lambda: ReplayBuffer(3, 1, None, 10, window_frac=2), r"window_frac must be in \(0, 1\]; got 2")
    buf = ReplayBuffer([3], [1], 2, 50, kind="deterministic", seed=0)
    buf.add(**transitions(10, (3,), (1,), 2, kind="deterministic"))
    one_line_error(lambda: buf.refresh_drift(lambda obs: dict(mu=obs[0][:, :1]), rows=np.arange(3), joint=True),
                   "refresh_drift: psi_fn.obs. with joint=True must return a list of 1 per-agent psi dicts; got dict")
    one_line_error(lambda: buf.refresh_drift(lambda obs: [dict(mu=obs[0][:, :1])], rows=np.arange(3)),
                   r"refresh_drift: psi_fn takes 1 argument\(s\); it must be psi_fn\(per-agent list of obs\) with joint=True")
    fake = types.SimpleNamespace(requires_grad=True)
    one_line_error(lambda: buf.update(np.arange(2), td_error=fake), "td_error is a tensor that requires grad: pass it .detach")
    bad = transitions(1, (3,), (1,), 2, kind="deterministic")
    bad["act"] = [np.array([[1.5]], np.float32)]
    one_line_error(lambda: buf.add(**bad), r"act must lie in \[-1, 1\], the actor's range")
    single = ReplayBuffer(3, 1, None, 50, seed=0)
    single.add(**one_agent_rows(10, np.random.default_rng(0)))
    one_line_error(lambda: single.update(np.arange(2), psi_new=[dict(mean=np.zeros((2, 1)), log_std=np.zeros((2, 1)))]),
                   r"psi_new must be a dict of \(B, act_dim\) arrays")
    one_line_error(lambda: single.refresh_drift(lambda obs: [dict(mean=obs[:, :1])], rows=np.arange(3)),
                   r"refresh_drift: psi_fn\(obs\) must return a psi dict; got list")


def test_a_tensor_that_requires_grad_is_named_by_the_buffer():
    torch = pytest.importorskip("torch")
    single = ReplayBuffer(3, 1, None, 50, seed=0)
    single.add(**one_agent_rows(10, np.random.default_rng(0)))
    mean = torch.zeros(2, 1, requires_grad=True)
    one_line_error(lambda: single.update(np.arange(2), psi_new=dict(mean=mean, log_std=torch.zeros(2, 1))),
                   r"psi_new\[.\]\['mean'\]\[0\] is a tensor that requires grad")


def test_a_bad_single_transition_is_named_whatever_makes_it_bad():
    # each kind of bad input the quick one-row pack gives up on reaches the checked path and its message
    torch = pytest.importorskip("torch")
    single = ReplayBuffer(3, 1, None, 50, strategy="pcper", seed=0)
    ok = dict(obs=np.zeros(3, np.float32), act=np.zeros(1, np.float32), rew=0.0, next_obs=np.zeros(3, np.float32),
              terminated=False, psi=dict(mean=np.zeros(1), log_std=np.zeros(1), u=np.zeros(1)))
    single.add(**ok)
    for field, bad, words in [("obs", "abc", r"obs must have shape \(3,\)"),
                              ("obs", [1.0, [2.0, 3.0], 4.0], r"obs is not a rectangular array"),
                              ("psi", [1, 2], r"psi must be a dict"), ("psi", np.zeros(3), r"psi must be a dict"),
                              ("psi", dict(mean=np.zeros(1)), r"missing \['log_std', 'u'\]"),
                              ("next_obs", torch.ones(3, requires_grad=True), r"next_obs is a tensor that requires grad")]:
        one_line_error(lambda: single.add(**dict(ok, **{field: bad})), words)
    assert len(single) == 1  # nothing half-added


@pytest.mark.parametrize("kind, obs_dims, act_dims, state_dim", [("gaussian", (4, 2), (2, 1), 5),
                                                                ("deterministic", (3,), (1,), None),
                                                                ("gaussian", (3, 3, 3), (3, 1, 3), 7)])
def test_one_transition_packs_as_the_general_path_does(kind, obs_dims, act_dims, state_dim):
    rng = np.random.default_rng(4)
    buf = ReplayBuffer(list(obs_dims), list(act_dims), state_dim, 10, kind=kind, seed=0)
    for k in range(20):
        t = transitions(1, obs_dims, act_dims, state_dim or 1, rng=rng, kind=kind)
        t = {key: ([x[0] for x in v] if key in ("obs", "next_obs", "act") else
                   [{q: x[0].astype(np.float64) for q, x in p.items()} for p in v] if key == "psi" else
                   None if key in ("state", "next_state") and state_dim is None else
                   bool(v[0]) if key == "terminated" else v[0]) for key, v in t.items()}
        t["horizon"] = int(rng.integers(1, 6))
        quick = pack_one(buf, t)
        assert quick is not None and quick.dtype == np.float32
        np.testing.assert_array_equal(quick, pcper._pack(buf._field, buf.obs_dims, buf.act_dims, state_dim, kind, t))
    # out of range, not finite, the wrong size: left to _pack, which names it
    for key, bad in (("act", [np.full(d, 2.0) for d in act_dims]), ("act", [np.full(d, np.nan) for d in act_dims]),
                     ("obs", [np.full(d, np.inf) for d in obs_dims]), ("obs", [np.ones(d + 1) for d in obs_dims]),
                     ("rew", np.ones(len(obs_dims) + 1)), ("horizon", 0), ("horizon", 1.5), ("horizon", True)):
        assert pack_one(buf, dict(t, **{key: bad})) is None, key


def pack_one(buf, t):
    return pcper._pack_one(buf._field, buf._one_row_sizes, buf._one_row_bound, buf.kind, buf.single, t)


def test_one_agents_psi_new_of_the_wrong_shape_is_refused():
    buf = ReplayBuffer(3, 2, None, 50, strategy="pcper", seed=0)
    for _ in range(20):
        buf.add(np.zeros(3, np.float32), np.zeros(2, np.float32), 0.0, np.zeros(3, np.float32),
                psi=dict(mean=np.zeros(2), log_std=np.zeros(2), u=np.zeros(2)))
    batch = buf.sample(8)
    for shape in [(8,), (8, 1), (1, 2), (8, 2, 1)]:  # (8, 2) is right; these would broadcast or misalign
        with pytest.raises(ValueError, match="psi_new"):
            buf.update(batch.idx, td_error=np.ones(8), psi_new=dict(mean=np.zeros(shape), log_std=np.zeros(shape)))


def test_the_median_of_a_large_buffer_leaves_the_cached_drift_as_it_was():
    drift = np.random.default_rng(0).random(50_000).astype(np.float32)
    before = drift.copy()
    pcper.median_drift(drift, 4096, np.random.default_rng(1))
    np.testing.assert_array_equal(drift, before)


def test_every_method_can_be_called_for_every_strategy():
    for strategy in pcper.STRATEGIES:
        buf = ReplayBuffer(3, 1, None, 50, strategy=strategy, seed=0)
        for _ in range(20):
            buf.add(np.zeros(3, np.float32), np.zeros(1, np.float32), 0.0, np.zeros(3, np.float32),
                    psi=dict(mean=np.zeros(1), log_std=np.zeros(1), u=np.zeros(1)))
        buf.update_radius()
        batch = buf.sample(8)
        psi_new = dict(mean=np.full((8, 1), 0.5), log_std=np.zeros((8, 1)))
        consistent = buf.consistent(batch.idx, psi_new)
        assert consistent.shape == (8,) and consistent.dtype == bool
        if not buf.windowed:
            assert consistent.all()  # no window: every row is replayed


def test_a_controller_without_a_window_is_refused():
    with pytest.raises(ValueError, match="controller='quantile' moves a consistency window"):
        ReplayBuffer(3, 1, None, 50, strategy="per", controller="quantile")


def test_loading_a_file_that_is_not_a_buffer_names_it(tmp_path):
    for name, data in (("garbage.npz", b"\x00\x01not a zip"), ("foreign.npz", None)):
        path = tmp_path / name
        if data is None:
            np.savez(path, x=np.zeros(3))
        else:
            path.write_bytes(data)
        with pytest.raises(ValueError, match=f"{name} is not a buffer written by ReplayBuffer.save"):
            ReplayBuffer.load(str(path))


def test_one_agents_shape_errors_name_the_fields_as_given():
    buf = ReplayBuffer(3, 1, None, 10)
    good = dict(obs=np.zeros(3), act=np.zeros(1), rew=0.0, next_obs=np.zeros(3),
                psi=dict(mean=np.zeros(1), log_std=np.zeros(1), u=np.zeros(1)))
    with pytest.raises(ValueError, match=r"^obs must have shape \(3,\) for one row; got \(4,\)$"):
        buf.add(**dict(good, obs=np.zeros(4)))
    with pytest.raises(ValueError, match=r"^psi\['mean'\] must have shape \(1,\) for one row; got \(2,\)$"):
        buf.add(**dict(good, psi=dict(good["psi"], mean=np.zeros(2))))


@pytest.mark.parametrize("strategy", list(pcper.STRATEGIES))
def test_an_update_of_no_rows_changes_nothing(strategy):
    buf = ReplayBuffer(3, 1, None, 50, strategy=strategy, seed=0)
    for k in range(20):
        buf.add(np.full(3, k, np.float32), np.zeros(1, np.float32), 0.0, np.zeros(3, np.float32),
                psi=dict(mean=np.zeros(1), log_std=np.zeros(1), u=np.zeros(1)))
    before = (buf.priority.copy(), buf.drift.copy(), buf.max_priority)
    out = buf.update(np.array([], np.int64), td_error=np.array([]),
                     psi_new=dict(mean=np.zeros((0, 1)), log_std=np.zeros((0, 1))))
    assert out is None if not buf.windowed else out.shape == (0,)
    np.testing.assert_array_equal(buf.priority, before[0])
    np.testing.assert_array_equal(buf.drift, before[1])
    assert buf.max_priority == before[2]


@pytest.mark.parametrize("controller", ["paper", "consistency"])
def test_a_controller_step_moves_zeta_by_kappa_whatever_the_rungs_per_factor(controller):
    # Algorithm 1's step is one factor of kappa: ladder_steps rungs of a finer ladder
    for steps in (1, 4):
        buf = ReplayBuffer(3, 1, None, 64, strategy="pcper", controller=controller, ladder_steps=steps,
                           zeta_target=0.04, kappa=3.0, clamp_zeta=False, min_window=0, seed=0)
        for _ in range(64):
            buf.add(np.zeros(3, np.float32), np.zeros(1, np.float32), 0.0, np.zeros(3, np.float32),
                    psi=dict(mean=np.zeros(1), log_std=np.zeros(1), u=np.zeros(1)))
        buf.refresh_drift(lambda obs: dict(mean=np.full((len(obs), 1), 3.0), log_std=np.zeros((len(obs), 1))),
                          rows=np.arange(64))  # every row's drift 4.5: far above 1.5 zeta_target
        assert buf.update_radius() == pytest.approx(0.04 * 3.0)
