"""The ladder index's sums and descent against the maths: the inverse CDF of the window's priorities
in row order, at hierarchies of one, two and three levels, and sums that are exact after any
sequence of priorities."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pcper
from pcper import FAN, TOP, FlatIndex, Ladder, LadderIndex

TWO_LEVELS = (TOP + 1) * FAN + 7  # TOP + 2 blocks: one level below the top
THREE_LEVELS = (TOP * FAN + 1) * FAN  # TOP * FAN + 1 blocks: two levels below the top


class FixedUniforms:
    """A stand-in for a NumPy Generator whose random(k) returns given numbers in [0, 1)."""

    def __init__(self, values):
        self.values = np.asarray(values, np.float64)

    def random(self, k):
        out, self.values = self.values[:k], self.values[k:]
        return out.copy()


def levels(index):
    return len(index._mass)


def scattered(capacity, rows, seed):
    """`rows` distinct rows over the whole capacity, some in neighbouring blocks, with priorities
    from 1e-3 to 1e6 (float32: beyond float16's range at both ends' products)."""
    rng = np.random.default_rng(seed)
    spread = rng.choice(capacity, rows // 2, replace=False)
    near = np.unique(np.clip(spread[:8, None] + np.arange(0, 8 * FAN, FAN // 2), 0, capacity - 1))
    idx = np.unique(np.concatenate([spread, near]))
    return idx, (10.0 ** rng.uniform(-3, 6, len(idx))).astype(np.float32)


def midpoint_check(index, rows, priority, level=0):
    """Every row of positive weight is the one drawn at the midpoint of its mass interval."""
    order = np.argsort(rows)
    rows, mass = rows[order], priority[order].astype(np.float64)
    ends = np.cumsum(mass)
    mid = ends - mass / 2
    drawn = index._sample_fast(len(rows), level, FixedUniforms(mid / ends[-1]))
    np.testing.assert_array_equal(drawn, rows)


@pytest.mark.parametrize("capacity, depth", [(FAN * 1000, 1), (TWO_LEVELS, 2), (THREE_LEVELS, 3)])
def test_descent_is_the_inverse_cdf_at_every_depth(capacity, depth):
    index = LadderIndex(capacity, None, None, per_weights=False)
    assert levels(index) == depth
    rows, priority = scattered(capacity, 300, seed=depth)
    index.set(rows, priority)
    midpoint_check(index, rows, priority)
    # and after half of them change: the blocks touched, and their ancestors, are summed again
    half = rows[::2]
    new = (priority[::2] * np.float32(7.5)).astype(np.float32)
    index.set(half, new)
    priority = priority.copy()
    priority[::2] = new
    midpoint_check(index, rows, priority)
    flat = np.zeros(capacity)
    flat[rows] = priority
    np.testing.assert_allclose(index.probabilities(0, capacity), flat / flat.sum(), rtol=1e-12)


@pytest.mark.parametrize("windowed", [False, True])
def test_one_row_writes_keep_every_level_in_step(windowed):
    ladder = Ladder(0.04, 3.0) if windowed else None
    drift = np.random.default_rng(4).uniform(0, 0.5, THREE_LEVELS).astype(np.float32) if windowed else None
    index = LadderIndex(THREE_LEVELS, ladder, drift, per_weights=False)
    rows, priority = scattered(THREE_LEVELS, 60, seed=5)
    for r, p in zip(rows, priority):  # one add at a time, as every environment step does
        index.set_one(int(r), p)
    if not windowed:
        midpoint_check(index, rows, priority)
    other = LadderIndex(THREE_LEVELS, ladder, drift, per_weights=False)
    other.set(rows, priority)  # one write of every row: the same sums to the last bit
    np.testing.assert_array_equal(index._bucket_sums(), other._bucket_sums())
    for mine, theirs in zip(index._mass, other._mass):
        np.testing.assert_array_equal(mine, theirs)


def fresh_sums(index, capacity, drift, ladder, rows_written):
    """A new index, its window where index's is, given the same stored rows in one write: the sums
    the maths implies."""
    other = LadderIndex(capacity, ladder, drift, per_weights=False)
    other._move_window(index._window_level)
    rows = np.flatnonzero(rows_written)
    other.set(rows, index.priority[rows])
    return other


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.lists(st.tuples(st.integers(0, 3), st.booleans()), min_size=1, max_size=12))
def test_sums_are_exact_after_spikes_and_their_return(seed, steps):
    capacity = 40 * FAN
    rng = np.random.default_rng(seed)
    ladder = Ladder(0.04, 3.0)
    drift = rng.uniform(0, 0.5, capacity).astype(np.float32)
    index = LadderIndex(capacity, ladder, drift, per_weights=False)
    written = np.zeros(capacity, bool)
    base = rng.uniform(0.5, 2.0, capacity).astype(np.float32)
    index.set(np.arange(capacity), base)
    written[:] = True
    for level_step, spike in steps:
        rows = rng.choice(capacity, 16, replace=False)
        value = np.float32(1e30) if spike else np.float32(1.0)
        index.set(rows, np.full(16, value, np.float32))
        index._move_window(ladder.R - 2 + level_step)  # the window moves between writes, as zeta does
    index.set(np.arange(capacity), base)  # every spike has gone
    other = fresh_sums(index, capacity, drift, ladder, written)
    np.testing.assert_array_equal(index._bucket_sums(), other._bucket_sums())
    for mine, theirs in zip(index._mass, other._mass):
        np.testing.assert_array_equal(mine, theirs)
    level = index._window_level
    flat = FlatIndex(capacity, ladder, drift, False)
    flat.set(np.arange(capacity), base)
    np.testing.assert_allclose(index.probabilities(level - ladder.R, capacity),
                               flat.probabilities(level - ladder.R, capacity), rtol=1e-12, atol=0)


def test_a_checkpoint_brings_back_the_window_mass_a_move_summed():
    # a move sums a block's buckets, a write its rows: with priorities over 24 decades the two round
    # differently (over a few, float64 holds both exactly), and a restore that summed rows again
    # would sample differently from the run that never stopped
    capacity = 200 * FAN
    rng = np.random.default_rng(8)
    ladder = Ladder(0.04, 3.0)
    drift = rng.uniform(0, 0.5, capacity).astype(np.float32)
    index = LadderIndex(capacity, ladder, drift, per_weights=False)
    index.set(np.arange(capacity), (10.0 ** rng.uniform(-12, 12, capacity)).astype(np.float32))
    index._move_window(ladder.R + 1)
    moved = index._mass[0].copy()
    resummed = LadderIndex(capacity, ladder, drift, per_weights=False)
    resummed._move_window(ladder.R + 1)
    resummed.set(np.arange(capacity), index.priority.copy())
    assert (resummed._mass[0] != moved).any()  # the two roundings differ here
    restored = LadderIndex(capacity, ladder, drift, per_weights=False)
    restored.restore(index.arrays(capacity), capacity)
    for mine, theirs in zip(index._mass, restored._mass):
        np.testing.assert_array_equal(mine, theirs)
    np.testing.assert_array_equal(index.sample(1, capacity, 4096, np.random.default_rng(0)),
                                  restored.sample(1, capacity, 4096, np.random.default_rng(0)))


def test_a_spike_that_falls_back_leaves_its_block_mates_their_share():
    # the reproduction: a priority 2^53 times its block-mates' wipes their share in delta sums
    index = LadderIndex(2 * FAN, None, None, per_weights=False)
    index.set(np.arange(2 * FAN), np.ones(2 * FAN, np.float32))
    index.set(np.array([0]), np.array([1e18], np.float32))
    index.set(np.array([0]), np.array([1.0], np.float32))
    draws = index._sample_fast(20_000, 0, np.random.default_rng(0))
    assert 0.47 < np.mean(draws < FAN) < 0.53  # rows 0-31 hold half the mass


def test_an_empty_window_raises_even_with_mass_left_in_its_sums():
    ladder = Ladder(0.04, 3.0)
    drift = np.full(FAN, 1.0, np.float32)  # every row far above the bottom rung
    index = LadderIndex(FAN, ladder, drift, per_weights=False)
    index.set(np.arange(FAN), np.ones(FAN, np.float32))
    index._move_window(0)
    index._mass[-1][0] = 1e-300  # a residue the sums should never hold, planted
    with pytest.raises(ValueError, match="is empty"):
        index._sample_fast(4, 0, np.random.default_rng(0))


def test_draws_that_keep_missing_fall_back_to_the_reference_sampler(monkeypatch):
    ladder = Ladder(0.04, 3.0)
    drift = np.where(np.arange(4 * FAN) % 3 == 0, 0.01, 5.0).astype(np.float32)
    index = LadderIndex(4 * FAN, ladder, drift, per_weights=False)
    index.set(np.arange(4 * FAN), np.ones(4 * FAN, np.float32))
    level = int(ladder.bucket(np.array([0.01]))[0])
    # every descent lands outside the window: the sampler must neither recurse nor loop for ever
    monkeypatch.setattr(index, "_descend", lambda k, *a: (np.full(k, 1), np.zeros(k, bool)))
    draws = index._sample_fast(500, level, np.random.default_rng(0))
    assert (drift[draws] == np.float32(0.01)).all() and len(np.unique(draws)) > 20


def test_a_draw_on_a_top_level_boundary_lands_on_the_next_nodes_first_row():
    # two blocks whose float64 masses a, b round so that (a + b) - b > a: a draw at exactly a starts
    # block 1, and u relative to it comes out a hair below 0
    rng = np.random.default_rng(1)
    for _ in range(10_000):
        priority = (10.0 ** rng.uniform(-8, 6, 2 * FAN)).astype(np.float32)  # sums that round in float64
        index = LadderIndex(2 * FAN, None, None, per_weights=False)
        index.set(np.arange(2 * FAN), priority)
        (a, b), total = index._mass[-1], np.cumsum(index._mass[-1])[-1]
        r = a / total
        if (total - b) > a and r * total == a:
            break
    else:
        pytest.fail("no such pair found")
    assert index._sample_fast(1, 0, FixedUniforms([r])).tolist() == [FAN]  # the flat index's row at u = a


def test_a_row_exactly_on_a_radius_is_inside_that_rungs_window():
    ladder = Ladder(1.0, 2.0)  # radii 2^k: a float32 drift of 2.0 lies exactly on one
    for rows in (np.array([3]), np.arange(3, 7)):  # one row (an add) and several
        drift = np.full(FAN, 10.0, np.float32)
        drift[rows] = 2.0
        index = LadderIndex(FAN, ladder, drift, per_weights=False)
        if len(rows) == 1:
            index.set_one(int(rows[0]), 1.0)
        else:
            index.set(rows, np.ones(len(rows), np.float32))
        rung = ladder.rung_at_least(2.0)
        assert ladder.zeta(rung) == 2.0
        assert index.count(rung, FAN) == len(rows) == FlatIndex(FAN, ladder, drift, False).count(rung, FAN)


def test_descent_after_the_window_moves_is_the_inverse_cdf_of_the_window():
    ladder = Ladder(0.04, 3.0)
    rows, priority = scattered(TWO_LEVELS, 300, seed=9)
    drift = np.zeros(TWO_LEVELS, np.float32)
    drift[rows] = 10.0 ** np.random.default_rng(9).uniform(-3, 1, len(rows))
    index = LadderIndex(TWO_LEVELS, ladder, drift, per_weights=False)
    index.set(rows, priority)
    for rung in (-3, 2, -1, 0):  # wider, narrower and back: the window's block sums and their parents
        level = rung + ladder.R
        inside = drift[rows] <= ladder.zeta(rung)
        assert inside.any() and not inside.all()
        index._move_window(level)
        midpoint_check(index, rows[inside], priority[inside], level)


def test_an_add_that_straddles_the_end_by_one_row_wraps():
    buf = pcper.ReplayBuffer(2, 1, None, 10, strategy="uniform", seed=0)
    for k in range(5):
        buf.add(np.full(2, k, np.float32), np.zeros(1, np.float32), 0.0, np.zeros(2, np.float32),
                psi=dict(mean=np.zeros(1), log_std=np.zeros(1), u=np.zeros(1)))
    obs = np.arange(5, 11, dtype=np.float32)[:, None].repeat(2, 1)  # six rows: 5 + 6 = capacity + 1
    buf.add(obs, np.zeros((6, 1), np.float32), np.zeros(6), np.zeros((6, 2), np.float32),
            terminated=np.zeros(6, bool), psi=dict(mean=np.zeros((6, 1)), log_std=np.zeros((6, 1)), u=np.zeros((6, 1))))
    stored = np.concatenate([buf.sample(10).obs[:, 0] for _ in range(40)])
    assert len(buf) == 10 and set(stored.tolist()) == set(range(1, 11))  # row 0 overwritten by 10


@pytest.mark.parametrize("capacity", [200_000, (TOP + 10) * FAN + 7, 5_000_000])  # 5e6: the default, three levels
def test_a_draw_rounded_past_the_last_real_block_is_redrawn_not_an_index_error(capacity):
    # The last top node holds fewer than FAN real blocks. Its mass sums its children pairwise (2^53 +
    # (1 + 1)), the descent's prefix sums one by one ((2^53 + 1) + 1 rounds to 2^53), so u = 1 - 2^-53
    # of the mass lands past every real child, on the padding, which must hold blocks of zero mass
    index = LadderIndex(capacity, None, np.zeros(capacity, np.float32), False)
    blocks = -(-capacity // FAN)
    assert levels(index) >= 2 and blocks % FAN
    first = (blocks - 1) // FAN * FAN * FAN  # the first row of the last node above the blocks
    priority = np.zeros(capacity, np.float32)
    priority[[first, first + FAN, first + 9 * FAN]] = [2.0 ** 53, 1.0, 1.0]
    index.set(np.arange(capacity), priority)
    rows = index.sample(0, capacity, 1, FixedUniforms([1 - 2 ** -53] + [0.25] * 40))
    assert rows.tolist() == [first]  # the redraw at u = 0.25 lands on the 2^53 row


def test_rows_one_rung_above_the_window_are_never_drawn_when_none_sit_higher():
    # every other row just above the window (bucket level + 1) and no row higher: the rows' level must
    # still mask them, inside blocks whose window mass comes from their in-window neighbours
    ladder = Ladder(1.0, 2.0)
    drift = np.tile(np.float32([0.5, 1.5]), 2 * FAN)
    index = LadderIndex(len(drift), ladder, drift, False)
    index.set(np.arange(len(drift)), np.ones(len(drift), np.float32))
    rows = index.sample(0, len(drift), 2000, np.random.default_rng(0))
    assert (drift[rows] <= 1.0).all()


def test_one_row_and_many_rows_put_a_drift_exactly_on_a_rung_in_its_bucket():
    # a row's bucket is the lowest rung at or above its drift: a drift equal to a rung's radius is in it
    ladder = Ladder(1.0, 3.0)
    drift = np.float32(ladder.zetas[ladder.R + np.array([-2, 0, 1, 3])]).astype(np.float32)
    drift = np.float32([d for d in drift if np.float64(d) in set(ladder.zetas)])  # radii exact in float32
    assert len(drift) >= 2
    one, many = (LadderIndex(len(drift), ladder, drift, False) for _ in range(2))
    for row in range(len(drift)):
        one.set_one(row, 1.0)
    many.set(np.arange(len(drift)), np.ones(len(drift), np.float32))
    np.testing.assert_array_equal(one.bucket[:len(drift)], many.bucket[:len(drift)])
    np.testing.assert_array_equal(ladder.zetas[many.bucket[:len(drift)]], drift)
