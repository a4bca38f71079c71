"""Policy-Consistent Prioritized Experience Replay (PC-PER) for multi-agent off-policy RL.

NumPy and the standard library only: copy this file into any project.

Algorithm 1 of the paper, line by line:

    d_i(tau)                               gaussian_kl (stochastic) or l2_drift (deterministic)
    C(tau) = 1/N sum_i d_i(tau)            policy_drift
    C-bar_t = median C(tau) over B         median_drift
    zeta_{t+1} = kappa zeta_t, zeta_t / kappa or zeta_t       adapt_radius
        (controllers beyond the paper, with a fixed point: quantile_radius, consistency_radius
         on window_median)
    W_t = {tau in B : C(tau) <= zeta_t}    consistency_window
    p(tau) = (delta(tau) + eps)^alpha      td_priority
    P(tau) = p(tau) / sum_{W_t} p          sample_indices

These pure functions are the specification. `ReplayBuffer` runs the loop: it stores each
transition with the snapshot psi of the policy that acted, caches each row's drift C, moves zeta
with the controller, and leaves the window and the draws to a sampling index:

  * `FlatIndex` (index="flat") is Algorithm 1 as written: every sample builds the window with
    consistency_window and draws with sample_indices, and drift comes from policy_drift. It costs
    O(|B|) per sample: the version to read beside the paper.
  * `LadderIndex` (index="ladder", the default) samples from the same distribution in time that
    grows with log(capacity), so that it stays fast at millions of rows.

zeta only ever moves by factors of kappa from zeta_0, so it lives on a ladder of radii zeta_0 kappa^k
(`Ladder`); k is the rung. The ladder index keeps each row in the drift bucket of the lowest rung at
or above its drift, so the window at rung k is the union of buckets <= k. Rows are grouped in blocks
of FAN; it keeps each block's summed priority inside the current window, a FAN-ary hierarchy of
those sums, and per block and bucket the summed priority of the block's rows in that bucket. A write
sums its blocks' window mass afresh from their rows; a draw picks a top node by one small cumsum,
descends, and picks a row inside its block; moving zeta adds up each block's buckets inside the new
window. Rungs off the tabulated ladder (reachable only with the safeguards off) use the reference
functions, exactly.

The file reads in the paper's order: the pure functions, the ladder and the two indexes,
`ReplayBuffer`, and last the checks and packing helpers its public methods call.

Safeguards beyond Algorithm 1 (each can be switched off; the README's "Departures" says why):
  * `clamp_zeta`: zeta is kept within the drift buckets that hold rows, where moving it changes the
    window. The paper's open-loop rule otherwise runs zeta off to 0 or infinity in a few dozen steps.
  * `min_window`: if fewer than `min_window` rows are inside the window, it is widened, rung by rung,
    until it holds at least that many of the lowest-drift rows. The radius used is `zeta_eff`.
  * Drift is cached per row and refreshed for the sampled batch and, every `refresh_every` updates,
    one pass over refresh_rows * refresh_every rows: first the rows whose age passed a power of two
    since the last pass (`age_refresh`, `aged_rows`), then a round-robin sweep (`round_robin_rows`;
    `refresh_rows="all", refresh_every=1` recomputes the whole buffer each update: Algorithm 1
    taken literally).
"""

import bisect
import inspect
import itertools
import json
import math
import os
import zipfile
from dataclasses import dataclass

import numpy as np

# Replay strategies: which rows are eligible (windowed) and whether TD priority weights them.
# `is` and `refer` sample uniformly; their corrections act on the losses and use the stored snapshot.
STRATEGIES = {
    "uniform": dict(prioritized=False, windowed=False),
    "per": dict(prioritized=True, windowed=False),
    "pc": dict(prioritized=False, windowed=True),
    "pcper": dict(prioritized=True, windowed=True),
    "is": dict(prioritized=False, windowed=False),
    "refer": dict(prioritized=False, windowed=False),
}

# The snapshot psi recorded per agent, and what a fresh psi_new must provide to compute drift.
POLICY_KINDS = {
    "gaussian": (("mean", "log_std", "u"), ("mean", "log_std")),
    "deterministic": (("mu",), ("mu",)),
}

# How zeta moves: Algorithm 1's open-loop rule, or one of two controllers with a fixed point
CONTROLLERS = ("paper", "quantile", "consistency")
# the consistency controller's default target: half the median cached drift of Simple Spread buffers
# at 10k steps (2.1 over five MASAC runs); the paper's 0.04 is far below any drift there
CONSISTENCY_TARGET = 1.0

FAN = 32  # rows per block, and children per node of the ladder index's hierarchy
MAX_RUNGS = 1023  # the ladder's size limit: the ladder index keeps a sum per block and rung
TOP = 4096  # the hierarchy stops once a level has at most this many nodes (one cumsum draws there)
REDRAWS = 8  # rounds of redrawing the ladder's rare draws that rounding lands outside the window
SCATTERED = 4 * FAN  # a ladder write of at most this many rows rebuilds its blocks without removing repeats
_TINY, _HUGE = float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max)  # priorities are float32


# ---------------------------------------------------------------------------------------------
# Algorithm 1 as pure functions
# ---------------------------------------------------------------------------------------------

def _twice_kl_terms(m0, s0, m1, s1):
    """Twice the per-dimension KL(N(m0, e^2s0) || N(m1, e^2s1)) in float64, for log-stds s0, s1:
    (sigma0/sigma1)^2 - 1 - 2 log(sigma0/sigma1) + ((m0 - m1)/sigma1)^2.

    expm1 keeps the first three terms accurate where the stds nearly agree; in-place steps, because
    on a batch the cost is the number of NumPy calls, not the arithmetic."""
    d = np.subtract(s0, s1, dtype=np.float64)
    d *= 2.0
    terms = np.expm1(d)
    terms -= d
    z = np.subtract(m0, m1, dtype=np.float64)
    z *= np.exp(np.negative(s1, dtype=np.float64))
    z *= z
    terms += z
    return terms


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new):
    """KL(old || new) of diagonal Gaussians, summed over the last (action) axis.

    Each input: (n, A). Returns (n,) float64. For tanh-Gaussian policies pass the pre-tanh
    Gaussian: tanh is a bijection, so this is the KL of the squashed policies too.
    """
    kl = 0.5 * _twice_kl_terms(mean_old, log_std_old, mean_new, log_std_new).sum(axis=-1)
    return np.maximum(kl, 0.0)  # rounding can leave -1e-17 where the policies agree


def l2_drift(mu_old, mu_new):
    """Euclidean distance between deterministic actions: (n, A), (n, A) -> (n,) float64."""
    diff = np.asarray(mu_old, np.float64) - np.asarray(mu_new, np.float64)
    return np.sqrt(np.sum(diff * diff, axis=-1))


def policy_drift(psi_old, psi_new, kind):
    """C(tau) = 1/N sum_i d_i(tau): the mean over agents of each agent's policy drift.

    psi_old, psi_new: lists over the N agents of dicts of (n, A_i) arrays ("mean", "log_std" for
    kind "gaussian"; "mu" for "deterministic"). Returns (n,) float64.
    """
    if kind not in POLICY_KINDS:
        raise ValueError(f"kind must be one of {list(POLICY_KINDS)}; got {kind!r}")
    if len(psi_old) != len(psi_new):
        raise ValueError(f"psi_old has {len(psi_old)} agents but psi_new has {len(psi_new)}")
    if kind == "gaussian":
        d = [gaussian_kl(o["mean"], o["log_std"], n["mean"], n["log_std"]) for o, n in zip(psi_old, psi_new)]
    else:
        d = [l2_drift(o["mu"], n["mu"]) for o, n in zip(psi_old, psi_new)]
    return np.mean(d, axis=0)


def adapt_radius(zeta, median_drift, zeta_target, kappa):
    """The PPO-style controller: zeta * kappa if median > 1.5 target, / kappa if < 0.5 target
    (unchanged for a nan median: no drift measured yet)."""
    if median_drift > 1.5 * zeta_target:
        return zeta * kappa
    if median_drift < 0.5 * zeta_target:
        return zeta / kappa
    return zeta


def median_drift(drift, median_rows, rng, measured=None):
    """C-bar_t, the median of the cached drift (n,): over every row while n <= median_rows, else over
    a systematic random subset, every stride-th row from a random offset, an odd number close to
    median_rows. Each row is equally likely to be in it, it spans all ages evenly, and it costs a
    strided read instead of median_rows random gathers. measured: None or (n,) bool, the rows whose
    drift has been computed; the others hold a placeholder and are left out (nan if none is left)."""
    if len(drift) <= median_rows:
        sub = drift if measured is None else drift[measured]
        return float(np.median(sub)) if len(sub) else float("nan")
    stride = len(drift) // median_rows
    start = int(rng.integers(stride))
    sub = drift[start::stride] if measured is None else drift[start::stride][measured[start::stride]]
    if not len(sub):
        return float("nan")
    # an odd count, so the median is one row's drift; a strided read is copied (the mask has copied
    # already), so the read is made once, the partition runs on contiguous memory and drift is kept
    sub = sub[:len(sub) - 1 + len(sub) % 2]
    if measured is None:
        sub = np.array(sub)
    sub.partition(len(sub) // 2)
    return float(sub[len(sub) // 2])


def consistency_radius(zeta, window_median, zeta_target, kappa):
    """The closed-loop controller (a departure): zeta / kappa if the median drift inside the window
    is above 1.5 target, * kappa if below 0.5 target. Its fixed point is a window whose median drift
    is about zeta_target: a trust region on the replayed data, Definition 2's sense."""
    if window_median > 1.5 * zeta_target:
        return zeta / kappa
    if window_median < 0.5 * zeta_target:
        return zeta * kappa
    return zeta


def quantile_radius(drift, window_frac, zetas):
    """The quantile controller (a departure): the smallest radius in zetas (ascending) whose window
    holds at least window_frac of the rows: drift (n,) -> float (the largest radius if none does)."""
    need = math.ceil(window_frac * len(drift))
    # rows with drift <= each radius (a row on a radius is inside, as in consistency_window)
    held = np.searchsorted(np.sort(np.asarray(drift, np.float64)), zetas, side="right")
    return float(zetas[min(int(np.searchsorted(held, need)), len(zetas) - 1)])


def consistency_window(drift, zeta):
    """W_t as a mask: drift (n,) -> (n,) bool, True where C(tau) <= zeta."""
    # np.float64: NumPy 2 would otherwise round a Python float to float32 drift's precision
    return np.asarray(drift) <= np.float64(zeta)


def td_priority(td_error, alpha, eps):
    """p(tau) = (delta(tau) + eps)^alpha for non-negative TD errors delta: (n,) -> (n,) float64."""
    return (np.asarray(td_error, np.float64) + eps) ** alpha


def sample_indices(priority, window, batch_size, rng):
    """batch_size i.i.d. row indices with P(tau) = p(tau) 1[tau in W] / sum_{W} p.

    priority: (n,) >= 0; window: (n,) bool; rng: np.random.Generator. Returns (batch_size,) int64.
    """
    mass = np.cumsum(np.where(window, np.asarray(priority, np.float64), 0.0))
    if not mass.size or mass[-1] <= 0:
        raise ValueError("the window holds no row with positive priority: nothing to sample")
    # side="right": the first row whose cumulative mass exceeds u, so zero-mass rows are never drawn
    return np.searchsorted(mass, rng.random(batch_size) * mass[-1], side="right")


# The refresh schedule and the consistency controller's input (departures; see the module docstring)

def aged_rows(ptr, size, capacity, added):
    """The distinct rows whose age (rows added since) passed 1, 2, 4, 8, ... while the last `added`
    rows were added, the newest just before ptr: about log2(size) rows per row added. A row's drift
    is then measured at no less than half its age, so a new row's placeholder drift 0 lasts one
    pass, and a narrow window is no recency filter. Returns (m,) int64 rows."""
    added = min(added, size)
    powers = 2 ** np.arange(int(math.log2(size)) + 1)
    ages = np.unique((powers[:, None] + np.arange(added)[None, :]).ravel())  # ages in [p, p + added)
    return (ptr - ages[ages <= size]) % capacity


def round_robin_rows(cursor, m, size):
    """The sweep's next m of `size` rows from cursor, wrapping: (rows (m,), the next cursor); every
    row once m >= size."""
    if m >= size:
        return np.arange(size), cursor
    rows = (cursor + np.arange(m)) % size
    return rows, (int(rows[-1] + 1) % size if m else cursor)


def window_median(drift, measured, zeta, median_rows, rng):
    """The median measured drift inside the window at zeta, over a systematic subset of about
    median_rows of the rows (0 for a window without a measured row: it widens). drift (n,);
    measured: (n,) bool, or None when every row is measured."""
    stride = max(1, len(drift) // median_rows)
    start = int(rng.integers(stride)) if stride > 1 else 0
    sub = drift[start::stride]
    inside = consistency_window(sub, zeta)
    if measured is not None:
        inside &= measured[start::stride]
    inside = sub[inside]
    return float(np.median(inside)) if len(inside) else 0.0


# ---------------------------------------------------------------------------------------------
# The radii the controller reaches, and the two sampling indexes
# ---------------------------------------------------------------------------------------------

class Ladder:
    """The radii zeta_0 kappa^(k / steps) the controllers reach; the whole number k is the rung.
    Algorithm 1's controller moves steps rungs at a time (a factor kappa); steps > 1 gives the
    quantile controller a finer ladder.

    Rungs -R..R are tabulated in `zetas`, R = ceil(steps 8 ln 10 / ln kappa): at least zeta_0 1e-8 ..
    zeta_0 1e8 for every kappa > 1 and steps; settings that would need more than MAX_RUNGS rungs
    (kappa very near 1 with many steps) are refused. A row's bucket is the index of the lowest
    tabulated radius at or above its drift. `top`
    is the largest radius as float32: the buffer caches no drift above it, so the top rung's window
    holds every row and the sampler never leaves the table for a row that drifted far.
    """

    def __init__(self, zeta_0, kappa, steps=1):
        self.zeta_0, self.kappa, self.steps = zeta_0, kappa, steps
        self.R = math.ceil(steps * 8 * math.log(10) / math.log(kappa))
        if 2 * self.R + 1 > MAX_RUNGS:
            raise ValueError(f"kappa={kappa} with ladder_steps={steps} needs {2 * self.R + 1} rungs to span "
                             f"zeta_0 1e-8 .. zeta_0 1e8; at most {MAX_RUNGS} are kept: use a larger kappa "
                             "or fewer ladder_steps")
        self.zetas = zeta_0 * kappa ** (np.arange(-self.R, self.R + 1, dtype=np.float64) / steps)
        top = np.float32(self.zetas[-1])
        self.top = top if top <= self.zetas[-1] else np.nextafter(top, np.float32(0))

    def zeta(self, rung):
        i = rung + self.R
        return float(self.zetas[i]) if 0 <= i < len(self.zetas) else self.zeta_0 * self.kappa ** (rung / self.steps)

    def tabulated(self, rung):
        return -self.R <= rung <= self.R

    def rung_at_least(self, d):
        """The lowest rung whose radius is >= d."""
        if d <= 0:
            return -self.R
        k = math.ceil(self.steps * math.log(d / self.zeta_0) / math.log(self.kappa))
        while self.zeta(k) < d:
            k += 1
        while self.zeta(k - 1) >= d:
            k -= 1
        return k

    def bucket(self, drift):
        """drift (m,) -> bucket (m,) int16."""
        return np.searchsorted(self.zetas, drift).astype(np.int16)


class Measured:
    """Which stored rows' cached drift has been measured. A new row holds the placeholder drift 0
    until its first refresh or replay; the clamp safeguard looks past placeholders."""

    def __init__(self, capacity):
        self.flags = np.zeros(capacity, bool)
        self.count = self.size = 0  # stored rows measured, and stored rows

    @property
    def unmeasured(self):
        """Stored rows not measured yet."""
        return self.size - self.count

    def added(self, rows, size):
        """rows (m,) or a slice, distinct, now hold new transitions, and `size` rows are stored. Rows
        never stored are unflagged, so only overwritten measured rows change the count."""
        self.count -= int(np.count_nonzero(self.flags[rows]))
        self.flags[rows] = False
        self.size = size

    def measure(self, rows):
        """rows (m,), distinct, have just had their drift computed."""
        self.count += len(rows) - int(np.count_nonzero(self.flags[rows]))
        self.flags[rows] = True


# Both indexes answer the same questions about the rows stored (n of them), for the window at a rung
# (`ladder` None: the strategy has no window, and every stored row is in it):
#   set(rows, priority)          rows (m,) unique, whose drift the storage has just written
#   set_one(row, priority)       the same for one row (an int): every environment step's add
#   count(rung, n)               rows in the window
#   held(n, measured)            the lowest and highest rungs of the stored rows' buckets, the lowest
#                                among rows whose drift has been measured (see Measured)
#   rung_holding(m, rung, n)     the rung the window is widened to so that it holds m rows
#   quantile_rung(frac, n)       the quantile controller's rung: the lowest whose window holds frac of n
#   sample(rung, n, B, rng)      B i.i.d. rows, P = p / sum of p over the window
#   probabilities(rung, n)       that P per row (n,)
#   min_priority(rung, n)        the window's smallest priority (for PER weights)
#   arrays(n) / restore(f, n)    checkpoints

class FlatIndex:
    """Algorithm 1 as written: every question is answered from the cached drift of all rows."""

    def __init__(self, capacity, ladder, drift, per_weights):
        self.ladder, self.drift = ladder, drift
        self.priority = np.zeros(capacity, np.float32)

    def window(self, rung, n):
        """W_t at the rung's radius: (n,) bool."""
        if self.ladder is None:
            return np.ones(n, bool)
        return consistency_window(self.drift[:n], self.ladder.zeta(rung))

    def set(self, rows, priority):
        self.priority[rows] = priority

    def set_one(self, row, priority):
        self.priority[row] = priority

    def count(self, rung, n):
        return int(np.count_nonzero(self.window(rung, n)))

    def held(self, n, measured):
        drift, ladder = self.drift[:n], self.ladder
        lowest = drift[measured.flags[:n]].min() if measured.unmeasured < n else drift.min()
        low = min(max(ladder.rung_at_least(float(lowest)), -ladder.R), ladder.R + 1)
        return low, max(ladder.rung_at_least(float(drift.max())), -ladder.R)

    def rung_holding(self, m, rung, n):
        if self.count(rung, n) >= m:
            return rung
        return max(rung, self.ladder.rung_at_least(float(np.partition(self.drift[:n], m - 1)[m - 1])))

    def quantile_rung(self, window_frac, n):
        return self.ladder.rung_at_least(quantile_radius(self.drift[:n], window_frac, self.ladder.zetas))

    def sample(self, rung, n, batch_size, rng):
        return sample_indices(self.priority[:n], self.window(rung, n), batch_size, rng)

    def probabilities(self, rung, n):
        weight = np.where(self.window(rung, n), self.priority[:n].astype(np.float64), 0.0)
        return weight / max(weight.sum(), np.finfo(np.float64).tiny)  # all 0 for an empty window

    def min_priority(self, rung, n):
        return self.priority[:n][self.window(rung, n)].min(initial=np.inf)

    def arrays(self, n):
        return dict(priority=self.priority[:n])

    def restore(self, f, n):
        self.priority[:n] = f["priority"]

    def nbytes(self):
        return self.priority.nbytes


_BEFORE = np.triu(np.ones((FAN, FAN)), 1)  # weights @ _BEFORE: the mass of each child's elders


def _distinct(values):
    """The distinct values of an int array (k,), ascending: np.unique's answer at a fraction of its
    cost on the short arrays an update writes."""
    a = np.sort(values)
    return a[np.concatenate(([True], a[1:] != a[:-1]))] if len(a) else a


def _choose(weights, u):
    """One descent step per draw: weights (B, FAN) of the children, u (B,) in [0, their sum).

    Returns the child (B,) whose mass interval [before, before + weight) holds u, and u relative to
    that child (B,). The child is the last one whose elders' mass is <= u: never past FAN - 1, and
    never one of weight 0 unless rounding put u past the end of the mass (the caller redraws those).
    A matmul gives the prefix sums: several times faster than cumsum along a short axis.
    """
    before = weights @ _BEFORE
    # before rises along each row, so the children whose elders' mass is <= u come first and the
    # first one that is not ends the run: argmin finds it. All <= u: argmin gives 0, the child FAN - 1.
    child = ((before <= u[:, None]).argmin(axis=1) - 1) % FAN
    return child, u - before[np.arange(len(u)), child]


def _window_mass(priority, bucket, level):
    """The summed priority of each block's rows inside the window, priority (k, FAN) float32 and
    bucket (k, FAN) -> (k,) float64: one reduction, row order, for every write and one row alike."""
    return (priority.astype(np.float64) * (bucket <= level)).sum(axis=-1)


class LadderIndex:
    """The same answers as FlatIndex from sums kept per drift bucket and block of FAN rows, so that
    a draw costs O(log capacity) instead of O(|B|). Every sum is float64 and summed afresh from the
    rows stored now, never kept by adding deltas: a priority that dwarfed its block-mates leaves no
    residue once it is gone. A write sums its blocks' window mass; their per-bucket sums, which only
    a move of the window reads, wait for the next move. A draw that rounding sends to a row outside
    the window is redrawn, so the distribution stays exact."""

    def __init__(self, capacity, ladder, drift, per_weights):
        self.ladder, self.drift = ladder, drift
        # windowed: one bucket per tabulated rung plus one above them; then one more for empty rows
        self._n_buckets = len(ladder.zetas) + 1 if ladder is not None else 1
        self._zetas = ladder.zetas.tolist() if ladder is not None else None  # for one row's bucket, by bisect
        self._empty = self._n_buckets
        n_blocks = -(-capacity // FAN)
        # window mass per node: level 0 per block, level l per FAN^l blocks, padded to whole parents
        sizes = [n_blocks]
        while sizes[-1] > TOP:
            sizes.append(-(-sizes[-1] // FAN))
        self._mass = [np.zeros(sizes[l + 1] * FAN if l + 1 < len(sizes) else sizes[l]) for l in range(len(sizes))]
        # The rows, padded with zero mass to whole blocks and the blocks to whole parents: a node's
        # mass and the descent's prefix sums over its children round differently, so a draw may step
        # past a node's last real child onto the padding; it must find a row there (of weight 0,
        # redrawn), not the end of the array. float32 halves the memory a draw touches; every sum
        # over rows is float64.
        self.priority = np.zeros(len(self._mass[0]) * FAN, np.float32)
        self.bucket = np.full(len(self.priority), self._empty, np.int16)
        self._count = np.zeros(self._n_buckets + 1, np.int64)
        self._count[self._empty] = capacity
        # (blocks, FAN) views of the rows, and the levels a draw descends through below the top: a
        # node's children are one row of a view
        self._priority_blocks, self._bucket_blocks = self.priority.reshape(-1, FAN), self.bucket.reshape(-1, FAN)
        self._descent = [m.reshape(-1, FAN) for m in self._mass[-2::-1]] + [self._priority_blocks]
        # per block and bucket, the summed priority of the block's rows in that bucket (block-major),
        # for moving the window; a written block's are stale until a move sums them from its rows
        self._bucket_mass = np.zeros((len(self._mass[0]), self._n_buckets + 1))
        self._stale = np.zeros(len(self._mass[0]), bool)
        self._window_level = ladder.R if ladder is not None else 0  # the bucket index the window mass is at
        # PER weights' normaliser needs the window's minimum priority: per bucket and block, exact
        self._block_min = np.full((self._n_buckets + 1, n_blocks), np.inf) if per_weights else None
        self._bucket_min = np.full(self._n_buckets + 1, np.inf) if per_weights else None
        self._used = 0  # blocks that have held rows: past them every sum is 0 and every minimum inf

    def _level(self, rung):
        return rung + self.ladder.R if self.ladder is not None else 0

    def _tabulated(self, level):
        return 0 <= level < len(self.ladder.zetas) if self.ladder is not None else level == 0

    # --- writing --------------------------------------------------------------------------------

    def set(self, rows, priority):
        """Give unique rows (m,) the bucket of their drift and priority (m,), keeping every sum in step."""
        if len(rows) == 1:
            return self.set_one(int(rows[0]), priority[0])
        bucket = self.ladder.bucket(self.drift[rows]) if self.ladder is not None else np.zeros(len(rows), np.int16)
        self._store(rows, bucket, priority.astype(np.float32))

    def set_one(self, row, priority):
        """set() for one row (an int), every environment step's add: its bucket by bisect, and its
        block summed as _rebuild sums it, on slices, without fancy indexing."""
        bucket = bisect.bisect_left(self._zetas, float(self.drift[row])) if self.ladder is not None else 0
        old_bucket, block = int(self.bucket[row]), row // FAN
        self._count[old_bucket] -= 1
        self._count[bucket] += 1
        self.bucket[row], self.priority[row] = bucket, priority
        self._used = max(self._used, block + 1)
        rows = slice(block * FAN, block * FAN + FAN)
        self._mass[0][block] = _window_mass(self.priority[rows], self.bucket[rows], self._window_level)
        self._stale[block] = True
        node = block
        for below, above in zip(self._mass, self._mass[1:]):
            node //= FAN
            above[node] = below[node * FAN:node * FAN + FAN].sum()
        if self._block_min is not None:
            self._refresh_min(np.array([old_bucket, bucket]), np.array([block, block]))

    def _store(self, rows, bucket, priority):
        """Write rows' (m,) buckets and float32 priorities, then rebuild the sums of their blocks."""
        old_bucket, blocks = self.bucket[rows], rows // FAN
        self._count -= np.bincount(old_bucket, minlength=len(self._count))
        self._count += np.bincount(bucket, minlength=len(self._count))
        self.bucket[rows], self.priority[rows] = bucket, priority
        self._used = max(self._used, int(blocks.max()) + 1)
        # a block named twice is summed twice, to the same values: cheaper than removing the repeats
        # from an update's few scattered rows, dearer for a write of many rows in a few blocks
        self._rebuild(blocks if len(rows) <= SCATTERED else _distinct(blocks))
        if self._block_min is not None:
            self._refresh_min(np.concatenate([old_bucket, bucket]), np.concatenate([blocks, blocks]))

    def _rebuild(self, blocks):
        """Sum the window mass of blocks (k,) (a block may repeat) afresh from their FAN stored rows,
        and that of their ancestors from their children; mark the blocks' bucket sums stale. (Sums
        kept by adding deltas lose a small row's share for good once a huge one has passed.)"""
        # take() gathers a block's rows, one row of a (blocks, FAN) view, without 2-D indexing
        self._mass[0][blocks] = _window_mass(self._priority_blocks.take(blocks, axis=0),
                                             self._bucket_blocks.take(blocks, axis=0), self._window_level)
        self._stale[blocks] = True
        for below, above in zip(self._mass, self._mass[1:]):
            blocks = _distinct(blocks // FAN)
            above[blocks] = below.reshape(-1, FAN)[blocks].sum(axis=1)

    def _bucket_sums(self):
        """The per-bucket sums (blocks, buckets + 1), each stale block's summed first from its rows."""
        stale = np.flatnonzero(self._stale[:self._used])
        if len(stale):
            k, width = len(stale), self._bucket_mass.shape[1]
            # one bincount: a block's cells come after the previous block's, and each cell sums at
            # most FAN values, in row order
            cells = self._bucket_blocks[stale] + (np.arange(k) * width)[:, None]
            weight = self._priority_blocks[stale].astype(np.float64)
            self._bucket_mass[stale] = np.bincount(cells.ravel(), weight.ravel(), k * width).reshape(k, width)
            self._stale[stale] = False
        return self._bucket_mass

    def _sum_parents(self):
        """Every level above the blocks summed afresh from its children."""
        for below, above in zip(self._mass, self._mass[1:]):
            n = len(below) // FAN
            above[:n] = below.reshape(n, FAN).sum(axis=1)

    def _refresh_min(self, buckets, blocks):
        """Recompute the minimum priority of the touched (bucket, block) pairs and buckets."""
        rows = blocks[:, None] * FAN + np.arange(FAN)
        inside = self.bucket[rows] == buckets[:, None]
        self._block_min[buckets, blocks] = np.where(inside, self.priority[rows], np.inf).min(axis=1)
        for b in np.unique(buckets):  # the few buckets touched, not rows; only blocks that held rows
            self._bucket_min[b] = self._block_min[b, :self._used].min()

    # --- the window -----------------------------------------------------------------------------

    def count(self, rung, n):
        level = self._level(rung)
        if self.ladder is None:
            return n
        if self._tabulated(level):
            return int(self._count[:level + 1].sum())
        return int(np.count_nonzero(consistency_window(self.drift[:n], self.ladder.zeta(rung))))

    # The bucket counts are a few dozen numbers: read as Python lists, they cost less than array calls.

    def held(self, n, measured):
        counts = self._count[:self._n_buckets].tolist()
        held = [b for b, c in enumerate(counts) if c]
        # placeholders (drift 0, never measured) sit in bucket 0: skip it if they are all it holds
        only_placeholders = 0 < measured.unmeasured == counts[0] and len(held) > 1
        low = int(held[1 if only_placeholders else 0]) - self.ladder.R
        high = (int(held[-1]) - self.ladder.R if held[-1] < len(self.ladder.zetas)
                else self.ladder.rung_at_least(float(self.drift[:n].max())))
        return low, high

    def rung_holding(self, m, rung, n):
        i, zetas = self._level(rung), self.ladder.zetas
        if 0 <= i < len(zetas):
            held = list(itertools.accumulate(self._count[:len(zetas)].tolist()))  # rows in the window at each rung
            if held[i] >= m:
                return rung
            j = bisect.bisect_left(held, m)  # the first rung whose window holds m rows
            if j < len(zetas):
                return j - self.ladder.R
        drift = self.drift[:n]  # off the table: count exactly
        if np.count_nonzero(consistency_window(drift, self.ladder.zeta(rung))) >= m:
            return rung
        return max(rung, self.ladder.rung_at_least(float(np.partition(drift, m - 1)[m - 1])))

    def quantile_rung(self, window_frac, n):
        return self.rung_holding(math.ceil(window_frac * n), -self.ladder.R, n)

    def min_priority(self, rung, n):
        level = self._level(rung)
        if self._tabulated(level):
            return self._bucket_min[:level + 1].min()
        return self.priority[:n][consistency_window(self.drift[:n], self.ladder.zeta(rung))].min(initial=np.inf)

    # --- sampling -------------------------------------------------------------------------------

    def sample(self, rung, n, batch_size, rng):
        level = self._level(rung)
        if self._tabulated(level):
            return self._sample_fast(batch_size, level, rng)
        # a radius off the table (the safeguards off): the reference functions, exactly
        return sample_indices(self.priority[:n], consistency_window(self.drift[:n], self.ladder.zeta(rung)),
                              batch_size, rng)

    def probabilities(self, rung, n):
        """P per row (n,) as a draw sees it: its priority over the window mass at the top."""
        level = self._level(rung)
        if not self._tabulated(level):
            weight = np.where(consistency_window(self.drift[:n], self.ladder.zeta(rung)),
                              self.priority[:n].astype(np.float64), 0.0)
            return weight / max(weight.sum(), np.finfo(np.float64).tiny)
        if self._window_level != level:
            self._move_window(level)
        weight = (self.priority[:n] * (self.bucket[:n] <= level)).astype(np.float64)
        return weight / max(self._mass[-1].sum(), np.finfo(np.float64).tiny)  # all 0 for an empty window

    def _move_window(self, level):
        """Put the window mass at bucket index `level`: each block's sum of its buckets <= level,
        and every parent summed afresh from its children."""
        self._mass[0][:self._used] = self._bucket_sums()[:self._used, :level + 1].sum(axis=1)
        self._sum_parents()
        self._window_level = level

    def _sample_fast(self, batch_size, level, rng):
        """Draw rows with P proportional to priority over buckets <= level, top node to row."""
        if not self._count[:level + 1].any():
            raise ValueError(f"the window at zeta={self.ladder.zeta(level - self.ladder.R):.3g} is empty "
                             "(min_window and clamp_zeta are off): nothing to sample")
        if self._window_level != level:
            self._move_window(level)
        below = np.cumsum(self._mass[-1])
        if not below[-1] > 0:
            raise ValueError("the window holds no row with positive priority: nothing to sample")
        # Rounding can land a draw on a row of weight 0 (outside the window); redrawing those keeps
        # the distribution exact. A few rounds always suffice in practice; should they not, the
        # reference functions draw the rest over the window, exactly.
        idx, hit = self._descend(batch_size, level, below, rng)
        if hit.all():
            return idx
        todo = np.flatnonzero(~hit)
        for _ in range(REDRAWS):
            drawn, hit = self._descend(len(todo), level, below, rng)
            idx[todo[hit]] = drawn[hit]
            todo = todo[~hit]
            if not len(todo):
                return idx
        idx[todo] = sample_indices(self.priority, self.bucket <= level, len(todo), rng)
        return idx

    def _descend(self, batch_size, level, below, rng):
        """batch_size draws, each from the top level's cumulative mass `below` down to a row: the rows
        (B,) and whether each landed on a row of positive weight (B,) bool.

        What the descent relies on: every level below the top, and the rows, are padded with zero
        mass to whole parents, so every child index it can form exists. A node's mass (summed when
        written) and the prefix sums of its children (summed here) round differently, so u may pass
        a node's last real child and land on a child of weight 0, in the padding or outside the
        window: the flag reports it and the caller redraws. Subtracting the elders' mass may leave u
        a hair below 0; it is clamped there."""
        u = rng.random(batch_size) * below[-1]
        top = self._mass[-1]
        node = np.minimum(np.searchsorted(below, u, side="right"), len(top) - 1)
        u -= below[node] - top[node]
        last = len(self._descent) - 1  # the rows' level
        for depth, mass in enumerate(self._descent):  # a node's children: one take
            weights = mass.take(node, axis=0)  # the rows' float32: the matmul casts to float64
            if depth == last and self._count[level + 1:self._empty].any():
                weights *= self._bucket_blocks.take(node, axis=0) <= level  # rows outside the window
            child, u = _choose(weights, np.maximum(u, 0.0))
            node = node * FAN + child
        return node, weights[np.arange(batch_size), child] > 0

    # --- checkpoints ----------------------------------------------------------------------------

    def arrays(self, n):
        """What a checkpoint needs: the stored rows' priorities and buckets, the blocks' window mass
        (summed by a write or by a move of the window, whose roundings differ in the last bit) and the
        minima; its size follows the rows stored, not the capacity."""
        used = -(-n // FAN)
        out = dict(priority=self.priority[:n], bucket=self.bucket[:n], count=self._count,
                   window_level=np.int64(self._window_level), window_mass=self._mass[0][:used])
        if self._block_min is not None:
            out.update(block_min=self._block_min[:, :used], bucket_min=self._bucket_min)
        return out

    def restore(self, f, n):
        """The rows' priorities, buckets and blocks' window mass from a checkpoint, every other sum
        summed again from them, so that sampling goes on to the bit. A file without window_mass (an
        earlier version's) has every block's window mass summed again from its rows."""
        self.priority[:n], self.bucket[:n], self._count[:] = f["priority"], f["bucket"], f["count"]
        if self._block_min is not None:
            block_min = f["block_min"]
            self._block_min[:, :block_min.shape[1]], self._bucket_min[:] = block_min, f["bucket_min"]
        self._window_level, self._used = int(f["window_level"]), -(-n // FAN)
        self._stale[:self._used] = True
        if "window_mass" in f:
            self._mass[0][:self._used] = f["window_mass"]
            self._sum_parents()
        elif self._used:
            self._rebuild(np.arange(self._used))

    def nbytes(self):
        arrays = [self.priority, self.bucket, self._count, self._bucket_mass, self._stale, *self._mass]
        return sum(a.nbytes for a in arrays + ([self._block_min] if self._block_min is not None else []))


INDEXES = {"flat": FlatIndex, "ladder": LadderIndex}


# ---------------------------------------------------------------------------------------------
# Storage
# ---------------------------------------------------------------------------------------------

@dataclass
class Batch:
    """A sampled minibatch. Per-agent lists hold (B, dim_i) float32 arrays.

    rew: (B, N); state, next_state: (B, state_dim), None without a state; terminated: (B,) (1.0 =
    terminal; truncation is never stored as terminal); horizon: (B,) the environment steps each row
    spans (1 but for n-step rows, whose bootstrap the learner discounts by gamma ** horizon); psi:
    per agent a dict of (B, A_i) arrays, the snapshot recorded when the row was collected; idx: (B,)
    row indices for update; weights: (B,) loss weights (ones unless PER weights are on). One agent (sizes given as ints): obs, act,
    next_obs are (B, dim) arrays, rew (B,) and psi one dict.
    """
    obs: list
    act: list
    rew: np.ndarray
    next_obs: list
    state: np.ndarray
    next_state: np.ndarray
    terminated: np.ndarray
    horizon: np.ndarray
    psi: list
    idx: np.ndarray
    weights: np.ndarray


class ReplayBuffer:
    """A FIFO replay buffer for N agents that implements every strategy's sampling.

    obs_dims, act_dims: per-agent sizes (lists of N ints); state_dim: global state size.
    kind: "gaussian" (snapshot: pre-tanh mean, log_std and sample u) or "deterministic" (mu).
    strategy: one of STRATEGIES. zeta_target, kappa: the paper's controller (0.04, 3), with
    zeta_0 = zeta_target. alpha, eps: priority exponent and offset. beta0: PER importance weights
    (None = off, the paper's setting), annealed linearly to 1 over beta_steps samples.
    min_window: the smallest window (None = each sample call's batch size, 0 = off).
    clamp_zeta: keep zeta where it changes the window. refresh_rows, refresh_every: `refresh_drift`
    recomputes the drift of refresh_rows * refresh_every round-robin rows on every refresh_every-th
    call (refresh_rows per call on average; "all": every row): one larger pass every few updates
    costs far less than many small ones and bounds staleness the same way. median_rows: the random
    subset the controller takes the median over. index: "ladder" (fast) or "flat" (Algorithm 1 as
    written, O(|B|) per sample); both sample from the same distribution. controller: "paper"
    (adapt_radius), "quantile" (quantile_radius with window_frac) or "consistency"
    (consistency_radius). age_refresh: the pass re-measures each row at ages 1, 2, 4, ... first
    (see aged_rows), the sweep fills the rest. ladder_steps: rungs per factor kappa (see Ladder;
    None: 4 for the quantile controller, else 1). seed: int, None or np.random.Generator.

    Per learner update: update_radius; sample; update (the batch's TD error and fresh snapshot);
    refresh_drift.

    Relation to Definition 1: a sampled row's *cached* drift is <= zeta_eff, but the cache may be
    stale by up to one refresh sweep. `consistent(idx, psi_new)` recomputes the batch's drift from
    the learner's fresh snapshot and says which rows are zeta_eff-consistent now; giving the others
    zero weight replays an exactly consistent batch. With both safeguards off, zeta_eff = zeta_t.
    """

    def __init__(self, obs_dims, act_dims, state_dim, capacity, kind="gaussian", strategy="pcper",
                 zeta_target=0.04, kappa=3.0, alpha=0.6, eps=1e-6, beta0=None, beta_steps=1_000_000,
                 min_window=None, clamp_zeta=True, refresh_rows=32, refresh_every=32, median_rows=4096,
                 index="ladder", controller="paper", window_frac=0.25, age_refresh=True, ladder_steps=None,
                 seed=None):
        # one agent given as ints: plain arrays in and out, no per-agent lists (see _one_agent)
        self.single = isinstance(obs_dims, (int, np.integer)) and isinstance(act_dims, (int, np.integer))
        obs_dims, act_dims = _agent_sizes("obs_dims", obs_dims), _agent_sizes("act_dims", act_dims)
        _check_settings(strategy, kind, obs_dims, act_dims, zeta_target, kappa, alpha, eps, beta0, refresh_rows, index,
                        controller, window_frac)
        # the quantile controller's window comes within about a tenth of window_frac on 4 rungs per factor
        ladder_steps = (4 if controller == "quantile" else 1) if ladder_steps is None else ladder_steps
        self.capacity, self.ladder_steps, self.beta_steps, self.refresh_every, self.median_rows = (
            _check_int(name, value, 1) for name, value in (("capacity", capacity), ("ladder_steps", ladder_steps),
            ("beta_steps", beta_steps), ("refresh_every", refresh_every), ("median_rows", median_rows)))
        self.state_dim = None if state_dim is None else _check_int("state_dim (or None: no state)", state_dim, 1)
        self.min_window = None if min_window is None else _check_int("min_window", min_window, 0)
        self.obs_dims, self.act_dims, self.n_agents = obs_dims, act_dims, len(obs_dims)
        self.kind, self.strategy, self.index_kind, self.controller = kind, strategy, index, controller
        self.prioritized, self.windowed = STRATEGIES[strategy]["prioritized"], STRATEGIES[strategy]["windowed"]
        self.zeta_target, self.kappa, self.alpha, self.eps = float(zeta_target), float(kappa), float(alpha), float(eps)
        self.beta0, self.window_frac, self.age_refresh = beta0, float(window_frac), bool(age_refresh)
        self.clamp_zeta, self.refresh_rows = bool(clamp_zeta), refresh_rows
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

        # One float32 record per row, so a batch is one gather.
        self._field, self._agent_slices, width = _layout(self.obs_dims, self.act_dims, self.state_dim, kind)
        self.record = np.zeros((self.capacity, width), np.float32)
        self._psi_columns, self._psi_in_columns = _snapshot_columns(self._field, kind)
        self._act_starts = np.cumsum([0] + self.act_dims[:-1])
        self._one_row_sizes = _one_row_sizes(self._field, self.obs_dims, self.act_dims)
        self._one_row_bound = _one_row_bound(self._field, width)
        self.drift = np.zeros(self.capacity, np.float32)  # the cached C(tau) per row
        # per row: insertion count (for replay age) and update count when its drift was computed
        # (staleness), side by side so a batch's logging figures cost one gather
        self._stamps = np.zeros((self.capacity, 2), np.int64)
        self.added_at, self.drift_at = self._stamps[:, 0], self._stamps[:, 1]
        self._slot = np.zeros(self.capacity, np.int32)  # scratch for de-duplicating a batch, see _last_draws
        self.measured = Measured(self.capacity)
        self.ladder = Ladder(self.zeta_target, self.kappa, self.ladder_steps)
        self.index = INDEXES[index](self.capacity, self.ladder if self.windowed else None, self.drift,
                                    beta0 is not None)
        # ReF-ER's far-policy flag per row and agent, refreshed when the row is sampled (new rows
        # are near-policy), so the buffer-wide far fraction is a count, not a pass over the buffer.
        # Choice: a flag keeps the c_max of its row's last sampling; it is not re-judged as c_max shrinks.
        self.far = np.zeros((self.capacity, self.n_agents), bool) if strategy == "refer" else None
        self._far_count = np.zeros(self.n_agents, np.int64)

        self.size = self.ptr = self.n_added = self.n_updates = 0
        self.max_priority = 1.0
        self.rung = 0  # zeta_t = zeta_0 kappa^rung
        self._refresh_cursor, self._refresh_calls, self._added_since_pass = 0, 0, 0
        self._batch_size = 1  # the last sample's, for the clamp
        self._last = dict(median_drift=float("nan"), rung_eff=0, clamped=False,
                          sample_age=float("nan"), sample_staleness=float("nan"))

    def __len__(self):
        """The number of rows stored."""
        return self.size

    @property
    def priority(self):
        """Each row's TD priority p(tau), float32 (rows past `size` hold 0)."""
        return self.index.priority

    @property
    def zeta(self):
        """The trust-region radius zeta_t (after the clamp safeguard, if on)."""
        return self.ladder.zeta(self.rung)

    @property
    def zeta_eff(self):
        """The radius the last sample's window used: zeta_t, widened by the min_window safeguard."""
        return self.ladder.zeta(self._last["rung_eff"]) if self.windowed else float("inf")

    # --- writing --------------------------------------------------------------------------------

    def add(self, obs, act, rew, next_obs, state=None, next_state=None, terminated=False, psi=None, horizon=1):
        """Store one transition or a batch of n.

        N agents (sizes given as lists): obs, next_obs: per-agent lists of (n, obs_dim_i); act:
        per-agent (n, act_dim_i) in [-1, 1]; rew: (n, N); state, next_state: (n, state_dim), or None
        with state_dim=None; terminated: (n,) bool; psi: per-agent list of dicts of (n, act_dim_i),
        the policy that acted ("mean", "log_std", "u" for kind gaussian; "mu" for deterministic).
        One agent (sizes given as ints): obs, next_obs (n, obs_dim); act (n, act_dim); rew (n,);
        psi one dict of (n, act_dim). One transition may drop the leading n everywhere: obs (obs_dim,),
        rew a scalar, terminated a bool. horizon: (n,) or one whole number >= 1, the environment steps
        a row spans: an n-step row holds the discounted sum of its k rewards in rew and the state k
        steps on in next_obs, and its drift is that of its first action (psi). Everything is checked
        before anything is written. New rows get drift 0 and the running maximum priority. Returns
        the (n,) row indices written.
        """
        row = _pack_add(self, dict(obs=obs, act=act, rew=rew, next_obs=next_obs, state=state,
                                   next_state=next_state, terminated=terminated, horizon=horizon, psi=psi))
        n, start = len(row), self.ptr
        if start + n <= self.capacity:
            rows, at = np.arange(start, start + n), slice(start, start + n)  # a slice writes faster
        else:
            rows = at = (start + np.arange(n)) % self.capacity
        self.record[at] = row
        if self.far is not None:
            self._far_count -= self.far[at].sum(axis=0)
            self.far[at] = False
        self.drift[at] = 0.0
        self.measured.added(at, min(self.size + n, self.capacity))
        priority = self.max_priority if self.prioritized else 1.0
        if n == 1:  # every environment step's add
            self.index.set_one(start, priority)
        else:
            self.index.set(rows, np.full(n, priority))
        self.drift_at[at] = self.n_updates
        self.added_at[at] = np.arange(self.n_added, self.n_added + n)
        self.n_added += n
        self._added_since_pass += n
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        return rows

    def update(self, idx, td_error=None, psi_new=None):
        """After a learner update on the sampled rows idx (B,): set their TD priority from
        td_error (B,) >= 0, the joint |delta|, and their drift against psi_new, the current
        policy's snapshot of them (per-agent dicts of (B, A_i): mean and log_std, or mu).
        Either may be None; with one agent (sizes given as ints) psi_new is one dict of (B, A).
        Returns the fresh drift (B,) float32 as cached (capped at the ladder's top radius, where the
        window holds every row), or None without psi_new. Only pc and pcper read drift: for the other
        strategies psi_new is ignored, as are update_radius and refresh_drift, so that one training
        loop serves every strategy at the cost of the strategy it runs.
        """
        idx = _check_idx(idx, self.size)
        td = None if td_error is None else _check_td(td_error, idx)
        if not len(idx):  # nothing to write
            return np.zeros(0, np.float32) if psi_new is not None and self.windowed else None
        drift = self._fresh_drift(idx, psi_new) if psi_new is not None and self.windowed else None
        new_priority = td is not None and self.prioritized
        if not new_priority and drift is None:  # nothing the sampler reads has changed
            return drift
        # idx may repeat (a row drawn twice); rows are its distinct rows, where the last draw of each
        rows, where = _last_draws(idx, self._slot)
        priority = self.priority[rows]
        if new_priority:  # a row drawn twice keeps its last TD error
            priority = td_priority(td[where], self.alpha, self.eps)
            self.max_priority = max(self.max_priority, _largest_priority(priority, td, self.alpha))
        if drift is not None:  # a row drawn twice gets the same drift (same snapshot, same policy)
            self.drift[idx] = drift
            self.drift_at[idx] = self.n_updates
            self.measured.measure(rows)
        self.index.set(rows, priority)  # their priority and drift bucket, in one write
        return drift

    def _fresh_drift(self, idx, psi_new):
        """The drift (B,) float32 of rows idx against psi_new, capped at the ladder's top radius (where
        the window holds every row, so that the top rung's window holds every row); refused with
        NaN or inf anywhere, before anything is written."""
        new = _fresh_snapshot(psi_new, self.act_dims, len(idx), self.kind, self.single)
        with np.errstate(invalid="ignore", over="ignore"):  # bad input is reported just below
            drift = self._drift(idx, new).astype(np.float32)
        # NaN or inf anywhere in psi_new makes its rows' drift NaN or inf: one check on (B,), not on
        # every input; finite inputs so extreme that the KL overflows are caught here as well
        if not np.isfinite(drift).all():
            raise ValueError("psi_new contains NaN or inf (or values so extreme that the KL "
                             "overflows): no drift was written")
        return np.minimum(drift, self.ladder.top, out=drift)

    def update_priorities(self, idx, td_error):
        """update(idx, td_error=td_error): idx (B,) rows sampled, td_error (B,) >= 0 their |delta|."""
        self.update(idx, td_error=td_error)

    def update_drift(self, idx, psi_new):
        """update(idx, psi_new=psi_new): recompute rows' drift; returns the fresh drift (B,)."""
        return self.update(idx, psi_new=psi_new)

    def _drift(self, idx, new):
        """C(tau) of rows idx against new {key: (n, sum act_dims)}: (n,) float64."""
        if self.index_kind == "flat":  # Algorithm 1 as written: per agent, then the mean over agents
            keys, cuts = POLICY_KINDS[self.kind][1], self._act_starts[1:]
            old = [{k: self.record[idx, self._agent_slices[k][i]] for k in keys} for i in range(self.n_agents)]
            new = [dict(zip(keys, parts)) for parts in zip(*(np.split(new[k], cuts, axis=1) for k in keys))]
            return policy_drift(old, new, self.kind)
        # all agents in one pass, only the snapshot columns (float32: the arithmetic casts to float64)
        old = self.record[idx, self._psi_columns]
        return _drift_side_by_side(old, self._psi_in_columns, new, self.kind, self._act_starts)

    def set_far(self, idx, far):
        """ReF-ER: store rows' far-policy flags far (B, N) bool, as classified when sampled."""
        if self.far is None:
            raise ValueError(f"set_far is for strategy 'refer'; this buffer's is {self.strategy!r}")
        idx = _check_idx(idx, self.size)
        far = np.asarray(far, bool)
        if far.shape != (len(idx), self.n_agents):
            raise ValueError(f"far must have shape ({len(idx)}, {self.n_agents}); got {far.shape}")
        rows, where = _last_draws(idx, self._slot)
        far = far[where]
        self._far_count += far.sum(axis=0) - self.far[rows].sum(axis=0)
        self.far[rows] = far

    def far_fraction(self):
        """ReF-ER: the fraction of stored rows that are far-policy, per agent: (N,)."""
        return self._far_count / max(self.size, 1)

    def consistent(self, idx, psi_new):
        """The strict form of Definition 1: refresh rows idx from psi_new and return (B,) bool,
        True where the row is zeta_eff-consistent now (zeta_eff of the last sample call). A strategy
        without a window (uniform, per, is, refer) replays every row: all True."""
        if not self.windowed:
            return np.ones(len(_check_idx(idx, self.size)), bool)
        return consistency_window(self.update_drift(idx, psi_new), self.zeta_eff)

    def refresh_drift(self, psi_fn, rows=None, joint=False):
        """Recompute cached drift from the current policy.

        psi_fn(agent, obs (m, obs_dim)) -> psi dict, called once per agent; or, with joint=True,
        psi_fn(per-agent list of obs) -> per-agent list of psi dicts, called once for all agents
        (a learner whose actors are stacked makes one pass instead of N). One agent (sizes given as
        ints): psi_fn(obs (m, obs_dim)) -> psi dict.
        rows: which rows, now (default: on every refresh_every-th call, the next round-robin chunk of
        refresh_rows * refresh_every rows, or all of them, and with age_refresh the rows whose age
        has passed a power of two since the last such call; nothing on the other calls).
        """
        if not self.windowed:  # only pc and pcper read the cached drift
            return
        if rows is None:
            self._refresh_calls += 1
            if not self.size or self._refresh_calls % self.refresh_every:
                return
            aged = (aged_rows(self.ptr, self.size, self.capacity, self._added_since_pass) if self.age_refresh
                    else np.zeros(0, np.int64))
            self._added_since_pass = 0
            m = self.size if self.refresh_rows == "all" else max(0, self.refresh_rows * self.refresh_every - len(aged))
            sweep, self._refresh_cursor = round_robin_rows(self._refresh_cursor, m, self.size)
            rows = np.concatenate([aged, sweep])
            if not len(rows):
                return
        rows = _check_idx(rows, self.size)
        call = _refresh_call(psi_fn, joint, self.single, self.n_agents)
        for start in range(0, len(rows), 65536):  # chunks bound the policy's memory on huge buffers
            chunk = rows[start:start + 65536]
            self.update_drift(chunk, call([self.record[chunk, sl] for sl in self._agent_slices["obs"]]))

    # --- the controller -------------------------------------------------------------------------

    def update_radius(self):
        """One controller step (adapt_radius on median_drift of the cached drift, or the quantile or
        consistency controller), then the clamp safeguard. Returns zeta_t."""
        if not self.size or not self.windowed:  # only pc and pcper have a radius to move
            return self.zeta
        # placeholders (new rows' drift 0, never measured) would pull the median towards widening
        median = median_drift(self.drift[:self.size], self.median_rows, self.rng, self._measured_flags())
        self._last["median_drift"] = median
        moved = self._CONTROLLER_RUNG[self.controller](self, median)
        self.rung = self._clamped(moved) if self.clamp_zeta else moved
        self._last["clamped"] = self.rung != moved
        return self.zeta

    # Each controller's next rung, from the median cached drift.

    def _paper_rung(self, median):
        """Algorithm 1: zeta moves by one factor of kappa when the median drift leaves [0.5, 1.5] zeta_target."""
        return self._rung_towards(adapt_radius(self.zeta, median, self.zeta_target, self.kappa))

    def _consistency_rung(self, median):
        """The same move, driven by the median drift of the rows inside the window."""
        inside = window_median(self.drift[:self.size], self._measured_flags(), self.zeta, self.median_rows, self.rng)
        return self._rung_towards(consistency_radius(self.zeta, inside, self.zeta_target, self.kappa))

    def _quantile_rung(self, median):
        """The lowest rung whose window holds window_frac of the rows."""
        return self.index.quantile_rung(self.window_frac, self.size)

    _CONTROLLER_RUNG = {"paper": _paper_rung, "consistency": _consistency_rung, "quantile": _quantile_rung}

    def _rung_towards(self, moved):
        """The rung one factor of kappa (ladder_steps rungs) from now, in the direction zeta moved."""
        return self.rung + self.ladder_steps * ((moved > self.zeta) - (moved < self.zeta))

    def _measured_flags(self):
        """Which stored rows have a measured drift, or None when all have."""
        return self.measured.flags[:self.size] if self.measured.unmeasured else None

    def _clamped(self, rung):
        """The clamp safeguard: rung kept between the rungs of the drift buckets that hold rows, and not
        below the rung whose window holds min_window rows (below it, moving zeta would not change the
        window the sampler uses: min_window widens it back)."""
        low, high = self.index.held(self.size, self.measured)
        m = min(self._batch_size if self.min_window is None else self.min_window, self.size)
        if m:
            low = min(max(low, self.index.rung_holding(m, -self.ladder.R, self.size)), high)
        return min(max(rung, low), high)

    # --- sampling -------------------------------------------------------------------------------

    def sample(self, batch_size):
        """Draw batch_size rows i.i.d. by the strategy's distribution; counts one learner update."""
        batch_size = _check_int("batch_size", batch_size, 1)
        if batch_size > self.size:
            raise ValueError(f"cannot sample batch_size={batch_size} rows: the buffer holds {self.size}")
        self.n_updates += 1
        self._batch_size = batch_size
        weights = np.ones(batch_size, np.float32)
        if not self.prioritized and not self.windowed:
            idx = self.rng.integers(0, self.size, batch_size)
        else:
            if self.windowed:  # the min_window safeguard widens the window to hold that many rows
                m = min(batch_size if self.min_window is None else self.min_window, self.size)
                self._last["rung_eff"] = self.index.rung_holding(m, self.rung, self.size) if m else self.rung
            rung = self._last["rung_eff"]
            idx = self.index.sample(rung, self.size, batch_size, self.rng)
            if self.beta0 is not None:  # w = (N P)^-beta / max w = (p_min / p)^beta over the window
                p_min = self.index.min_priority(rung, self.size)
                weights = ((p_min / self.priority[idx]) ** self.beta()).astype(np.float32)
        # what the window saw: how old the batch is, and how stale the drift it was chosen by
        added_at, drift_at = self._stamps.take(idx, axis=0).sum(axis=0).tolist()
        self._last["sample_age"] = self.n_added - added_at / batch_size
        self._last["sample_staleness"] = self.n_updates - drift_at / batch_size if self.windowed else float("nan")
        return _batch(self.record.take(idx, axis=0), self._field, self._agent_slices, self.kind,
                      self.state_dim is not None, self.single, idx, weights)

    def beta(self):
        """The PER exponent now: beta0 annealed linearly to 1 over beta_steps samples."""
        return self.beta0 + (1.0 - self.beta0) * min(1.0, self.n_updates / self.beta_steps)

    # --- logging and checkpoints ----------------------------------------------------------------

    def stats(self):
        """A dict for logging: the controller, the window, drift, replay age, drift staleness."""
        nan = float("nan")
        window = self.index.count(self._last["rung_eff"], self.size) if self.windowed else self.size
        stale = self.n_updates - self.drift_at[:self.size]
        out = dict(size=self.size, zeta=self.zeta if self.windowed else nan,
                   zeta_eff=self.zeta_eff if self.windowed else nan,
                   window_size=window, window_frac=window / self.size if self.size else nan,
                   median_drift=self._last["median_drift"], sample_age=self._last["sample_age"],
                   sample_drift_staleness=self._last["sample_staleness"],
                   drift_staleness_mean=float(stale.mean()) if self.size else nan,
                   drift_staleness_max=int(stale.max()) if self.size else 0)
        if self.windowed:
            out.update(clamp_zeta=self.clamp_zeta, clamped=self._last["clamped"], min_window=self.min_window,
                       widened=self._last["rung_eff"] != self.rung)
        return out

    _SCALARS = ("size", "ptr", "n_added", "n_updates", "max_priority", "rung", "_refresh_cursor", "_refresh_calls",
                "_added_since_pass", "_batch_size")

    def save(self, path):
        """Write the whole state to one .npz, atomically: a crash mid-write leaves the old file."""
        _save(self, path)

    @classmethod
    def load(cls, path):
        """Rebuild a buffer written by save(); sampling continues exactly where it stopped. A file
        that is not one (damaged, foreign, or another version's) raises ValueError naming it."""
        try:
            return _load(cls, path)
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
            text = str(e).strip().splitlines()
            if text and text[0].startswith(str(path)):
                raise ValueError(text[0]) from None
            raise ValueError(f"{path} is not a buffer written by ReplayBuffer.save ({type(e).__name__}"
                             f"{': ' + text[0] if text else ''})") from None

    def nbytes(self):
        """Bytes held by the buffer's arrays (the float32 `record` is the raw payload)."""
        arrays = [self.record, self.drift, self._stamps, self._slot, self._far_count]
        return sum(a.nbytes for a in arrays) + self.index.nbytes() + (self.far.nbytes if self.far is not None else 0)


# ---------------------------------------------------------------------------------------------
# Checks and packing: what ReplayBuffer's public methods call to validate and lay out their input
# ---------------------------------------------------------------------------------------------

def _check_int(name, value, low):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}; got {value!r}")
    return int(value)


def _agent_sizes(name, dims):
    """obs_dims or act_dims as a list of ints >= 1: one int (one agent) or a list of them."""
    if isinstance(dims, (int, np.integer)) and not isinstance(dims, bool):
        dims = [dims]
    if not isinstance(dims, (list, tuple)) or not all(
            isinstance(d, (int, np.integer)) and not isinstance(d, bool) and d >= 1 for d in dims):
        raise ValueError(f"{name} must be an int >= 1 (one agent) or a list of them (one per agent); got {dims!r}")
    return [int(d) for d in dims]


def _check_settings(strategy, kind, obs_dims, act_dims, zeta_target, kappa, alpha, eps, beta0, refresh_rows, index,
                    controller, window_frac):
    """ReplayBuffer's settings that are not plain counts; a ValueError names the first bad one."""
    for name, value, allowed in (("strategy", strategy, STRATEGIES), ("kind", kind, POLICY_KINDS),
                                 ("index", index, INDEXES), ("controller", controller, CONTROLLERS)):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {list(allowed)}; got {value!r}")
    if not (isinstance(window_frac, (int, float)) and 0 < window_frac <= 1):
        raise ValueError(f"window_frac must be in (0, 1]; got {window_frac!r}")
    if controller != "paper" and not STRATEGIES[strategy]["windowed"]:
        raise ValueError(f"controller={controller!r} moves a consistency window, which strategy={strategy!r} has "
                         "none of: it applies to pc and pcper")
    if len(obs_dims) != len(act_dims) or not len(obs_dims):
        raise ValueError(f"obs_dims and act_dims must list the same N >= 1 agents; "
                         f"got {len(obs_dims)} and {len(act_dims)}")
    for name, value, ok, rule in (("kappa", kappa, lambda v: v > 1, "> 1"),
                                  ("zeta_target", zeta_target, lambda v: v > 0, "> 0"),
                                  ("alpha", alpha, lambda v: v >= 0, ">= 0"),
                                  ("eps", eps, lambda v: v > 0, "> 0")):
        if not isinstance(value, (int, float, np.number)) or not np.isfinite(value) or not ok(value):
            raise ValueError(f"{name} must be a finite number {rule}; got {value!r}")
    if beta0 is not None and not (isinstance(beta0, (int, float)) and 0 <= beta0 <= 1):
        raise ValueError(f"beta0 must be None (off) or in [0, 1]; got {beta0!r}")
    if refresh_rows != "all":
        _check_int("refresh_rows (or 'all')", refresh_rows, 0)
    if STRATEGIES[strategy]["prioritized"] and np.float32(eps) ** np.float32(alpha) < _TINY:
        # a row with zero TD error would get priority 0 in float32: it could never be drawn
        raise ValueError(f"alpha={alpha} and eps={eps} give the smallest priority eps**alpha = "
                         f"{eps ** alpha:.3g}, below float32's smallest normal number ({_TINY:.3g}); "
                         "use a larger eps or a smaller alpha")


def _layout(obs_dims, act_dims, state_dim, kind):
    """Where each field sits in a row's float32 record: {field: columns}, and per-agent columns of
    each per-agent field {field: [slice per agent]}. Each field holds all agents side by side
    (obs_0 | obs_1 | ...), so drift over all agents is one vectorised pass; the snapshot fields come
    last, side by side."""
    n = len(obs_dims)
    per_agent = {"obs": obs_dims, "next_obs": obs_dims, "act": act_dims}
    per_agent.update({key: act_dims for key in POLICY_KINDS[kind][0]})
    widths = dict(obs=sum(obs_dims), next_obs=sum(obs_dims), act=sum(act_dims), rew=n, state=state_dim or 0,
                  next_state=state_dim or 0, terminated=1, horizon=1)
    widths.update({key: sum(act_dims) for key in POLICY_KINDS[kind][0]})
    field, start = {}, 0
    for name, width in widths.items():
        field[name] = slice(start, start + width)
        start += width
    agents = {}
    for name, dims in per_agent.items():
        edges = field[name].start + np.cumsum([0] + list(dims))
        agents[name] = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
    return field, agents, start


def _snapshot_columns(field, kind):
    """The snapshot fields' columns in the record, side by side (one slice), and each field's
    columns inside that slice {key: slice}."""
    keys = POLICY_KINDS[kind][0]
    columns = slice(field[keys[0]].start, field[keys[-1]].stop)
    return columns, {k: slice(field[k].start - columns.start, field[k].stop - columns.start) for k in keys}


def _array(name, x):
    """x as a NumPy array; a tensor that still carries a graph is refused by name, not by torch."""
    if getattr(x, "requires_grad", False):
        raise ValueError(f"{name} is a tensor that requires grad: pass it .detach() (the buffer stores values)")
    try:
        return np.asarray(x)
    except ValueError as e:  # a ragged list: NumPy's words, with the argument named
        raise ValueError(f"{name} is not a rectangular array ({e})") from None


def _rows(name, x, width, n):
    """x as an (n, width) array, its shape checked; one row may come as (width,)."""
    a = _array(name, x)
    if a.shape != (n, width) and not (n == 1 and a.shape == (width,)):
        shape = f"({width},) for one row" if n == 1 else f"({n}, {width})"
        raise ValueError(f"{name} must have shape {shape}; got {a.shape}")
    return a.reshape(n, width)


def _per_agent(name, xs, dims, n):
    """A per-agent list of arrays, their shapes checked: the list of (n, dims[i]) arrays (one row
    may come as (dims[i],))."""
    if not isinstance(xs, (list, tuple)) or len(xs) != len(dims):
        got = f"{type(xs).__name__} of length {len(xs)}" if hasattr(xs, "__len__") else type(xs).__name__
        raise ValueError(f"{name} must be a list of {len(dims)} per-agent arrays; got {got}")
    return [_rows(f"{name}[{i}]", x, d, n) for i, (x, d) in enumerate(zip(xs, dims))]


def _snapshot(name, psi, act_dims, n, keys, kind):
    """A per-agent list of snapshot dicts, checked: {key: per-agent list of (n, A_i) arrays}."""
    if not isinstance(psi, (list, tuple)) or len(psi) != len(act_dims):
        raise ValueError(f"{name} must be a list of {len(act_dims)} per-agent dicts")
    for i, p in enumerate(psi):
        missing = [k for k in keys if not isinstance(p, dict) or k not in p]
        if missing:
            raise ValueError(f"{name}[{i}] must be a dict with keys {list(keys)} for kind {kind!r}; "
                             f"missing {missing}")
    return {k: _per_agent(f"{name}[.][{k!r}]", [p[k] for p in psi], act_dims, n) for k in keys}


def _drift_side_by_side(old, columns, new, kind, act_starts):
    """policy_drift with every agent's snapshot side by side: old (n, width) holds the snapshot
    fields at `columns`; new {key: (n, sum A_i)}. Returns C(tau) (n,) float64, computed in float64
    whatever the inputs' float type."""
    n_agents = len(act_starts)
    if kind == "gaussian":
        # every term is one action dimension's KL (times 2), >= 0 but for rounding: clipped there, a
        # row's sum over all agents' dimensions is 2N C(tau), with no per-agent pass
        terms = _twice_kl_terms(old[:, columns["mean"]], old[:, columns["log_std"]], new["mean"], new["log_std"])
        return np.maximum(terms, 0.0, out=terms).sum(axis=1) * (0.5 / n_agents)
    diff = np.subtract(old[:, columns["mu"]], new["mu"], dtype=np.float64)
    per_agent = np.sqrt(np.add.reduceat(diff * diff, act_starts, axis=1))
    return per_agent.sum(axis=1) * (1.0 / n_agents)


def _pack(field, obs_dims, act_dims, state_dim, kind, t):
    """Transitions t (add's arguments, by name) checked and packed into float32 records
    (n, record width)."""
    term = _array("terminated", t["terminated"])
    if term.ndim > 1 or not ((term == 0) | (term == 1)).all():
        raise ValueError(f"terminated must be a boolean (0/1) or (n,) of them; got {term!r:.80}")
    n = 1 if term.ndim == 0 else len(term)
    if n < 1:
        raise ValueError("add needs at least one transition; terminated is empty")
    sizes = (("rew", len(obs_dims)),) + ((("state", state_dim), ("next_state", state_dim)) if state_dim else ())
    for name in ("state", "next_state"):
        if not state_dim and t[name] is not None:
            raise ValueError(f"{name} must be None: this buffer was made with state_dim=None (no state)")
    parts = {name: [_rows(name, t[name], size, n)] for name, size in sizes}
    parts.update({name: [] for name in ("state", "next_state") if not state_dim})
    parts["terminated"] = [term.reshape(n, 1)]
    horizon = _array("horizon", t["horizon"])
    if horizon.shape not in ((), (n,)) or horizon.dtype.kind not in "iu" or not (horizon >= 1).all():
        raise ValueError(f"horizon must be a whole number >= 1 or ({n},) of them; got {horizon!r:.80}")
    parts["horizon"] = [np.broadcast_to(horizon, (n,)).reshape(n, 1)]
    parts.update({name: _per_agent(name, t[name], dims, n)
                  for name, dims in (("obs", obs_dims), ("next_obs", obs_dims), ("act", act_dims))})
    parts.update(_snapshot("psi", t["psi"], act_dims, n, POLICY_KINDS[kind][0], kind))
    # one copy in the record's field order, then one pass over the packed rows (values beyond
    # float32's range are inf here too); only a bad batch pays for finding the field to name
    try:
        row = np.concatenate([x for name in field for x in parts[name]], axis=1, dtype=np.float32)
    except (TypeError, ValueError) as e:  # a field of strings or objects
        raise ValueError(f"every field of a transition must be numeric: {e}") from None
    if not np.isfinite(row).all():
        bad = next(name for name, cols in field.items() if not np.isfinite(row[:, cols]).all())
        raise ValueError(f"{'psi[.][' + repr(bad) + ']' if bad in POLICY_KINDS[kind][0] else bad} contains NaN or inf")
    act = row[:, field["act"]]
    if act.min() < -1 or act.max() > 1:
        raise ValueError(f"act must lie in [-1, 1], the actor's range (rescale to the env's box outside the "
                         f"buffer); got values in [{act.min():.3g}, {act.max():.3g}]")
    return row


def _refresh_call(psi_fn, joint, single, n_agents):
    """refresh_drift's psi_fn as obs (per-agent list) -> what update takes as psi_new (a per-agent
    list of psi dicts, or one dict for a one-agent buffer), its output checked, so that a wrong
    function is named as refresh_drift's psi_fn."""
    params = inspect.signature(psi_fn).parameters.values()
    takes = sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params)
    varargs = any(p.kind == p.VAR_POSITIONAL for p in params)
    wanted = 1 if (single or joint) else 2
    if not varargs and takes != wanted:
        forms = ("psi_fn(obs) for one agent" if single else
                 "psi_fn(per-agent list of obs) with joint=True, or psi_fn(agent, obs) without")
        raise ValueError(f"refresh_drift: psi_fn takes {takes} argument(s); it must be {forms}")

    def returned(out, what):
        if single or not joint:
            if not isinstance(out, dict):
                raise ValueError(f"refresh_drift: psi_fn{what} must return a psi dict; got {type(out).__name__}")
            return out
        if not isinstance(out, (list, tuple)) or len(out) != n_agents:
            raise ValueError(f"refresh_drift: psi_fn(obs) with joint=True must return a list of {n_agents} "
                             f"per-agent psi dicts; got {type(out).__name__}")
        return out
    if single:  # one dict, as update takes it from a one-agent buffer
        return lambda obs: returned(psi_fn(obs[0]), "(obs)")
    if joint:
        return lambda obs: returned(psi_fn(obs), "")
    return lambda obs: [returned(psi_fn(i, o), "(agent, obs)") for i, o in enumerate(obs)]


def _one_row_pieces(field, kind, t, single):
    """The pieces of one transition t in the record's field order (per-agent fields agent by agent;
    a one-agent buffer's are the arrays themselves)."""
    wrap = (lambda x: [x]) if single else (lambda x: x)
    per_agent = {"obs": wrap(t["obs"]), "next_obs": wrap(t["next_obs"]), "act": wrap(t["act"])}
    psi = wrap(t["psi"])
    pieces = []
    for name in field:
        if name in per_agent:
            pieces += per_agent[name]
        elif name in POLICY_KINDS[kind][0]:
            pieces += [p[name] for p in psi]
        elif t[name] is not None:
            pieces.append(t[name])
    return pieces


def _one_row_sizes(field, obs_dims, act_dims):
    """The size of each piece _one_row_pieces gives, for the record's layout: per agent for the
    per-agent fields and the snapshot, one piece for each other field that has columns."""
    per_agent = {"obs": obs_dims, "next_obs": obs_dims, "act": act_dims}
    out = []
    for name, cols in field.items():
        if name in per_agent:
            out += per_agent[name]
        elif name not in ("rew", "state", "next_state", "terminated", "horizon"):  # a snapshot field
            out += act_dims
        elif cols.stop > cols.start:
            out.append(cols.stop - cols.start)
    return out


def _pack_add(buf, t):
    """add's transitions t (its arguments, by name) as float32 records (n, record width), checked."""
    # one transition (every environment step's add): a quick pack; anything it cannot vouch for
    # goes through _pack, which names what is wrong
    row = _pack_one(buf._field, buf._one_row_sizes, buf._one_row_bound, buf.kind, buf.single, t)
    if row is None:
        if not buf.single:
            row = _pack(buf._field, buf.obs_dims, buf.act_dims, buf.state_dim, buf.kind, t)
        else:  # _pack reads per-agent lists; its messages then name one agent's fields as the caller gave them
            t = dict(t, obs=[t["obs"]], act=[t["act"]], next_obs=[t["next_obs"]],
                     psi=_one_agent("psi", t["psi"], True, buf.kind), rew=np.reshape(_array("rew", t["rew"]), (-1, 1)))
            try:
                row = _pack(buf._field, buf.obs_dims, buf.act_dims, buf.state_dim, buf.kind, t)
            except ValueError as e:
                raise ValueError(str(e).replace("[0]", "").replace("[.]", "")) from None
    if len(row) > buf.capacity:
        raise ValueError(f"cannot add {len(row)} rows to a buffer of capacity {buf.capacity}")
    return row


def _one_row_bound(field, width):
    """Per record column, the largest |value| one row may hold: 1 for the actions, float32's
    largest elsewhere, so that one comparison finds non-finite values and actions out of range."""
    bound = np.full(width, np.finfo(np.float32).max, np.float32)
    bound[field["act"]] = 1.0
    return bound


def _pack_one(field, sizes, bound, kind, single, t):
    """One transition packed into a (1, record width) float32 record, or None when it is not plainly
    one well-formed row (then _pack checks it and names the problem)."""
    term, horizon = t["terminated"], t["horizon"]
    if not isinstance(term, (bool, np.bool_)) and not (isinstance(term, (int, np.integer)) and term in (0, 1)):
        return None
    if isinstance(horizon, (bool, np.bool_)) or not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
        return None
    try:
        pieces = _one_row_pieces(field, kind, t, single)
        if [x.size if isinstance(x, np.ndarray) else math.prod(np.shape(x)) for x in pieces] != sizes:
            return None
        row = np.concatenate(pieces, axis=None, dtype=np.float32)
    # missing keys (KeyError), a psi that is no dict (IndexError, TypeError), ragged lists or strings
    # (ValueError, TypeError), tensors with a graph (RuntimeError): _pack says which
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError):
        return None
    if not (np.abs(row) <= bound).all():  # NaN compares false
        return None
    return row[None, :]


def _check_idx(idx, size):
    idx = np.asarray(idx)
    if idx.ndim != 1 or not (idx.dtype.kind in "iu" or idx.size == 0):
        raise ValueError(f"idx must be a 1-d integer array; got {idx.dtype} of shape {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= size):
        raise ValueError(f"idx must lie in [0, {size}) (the rows stored); got values in [{idx.min()}, {idx.max()}]")
    return idx.astype(np.int64, copy=False)


def _batch(rec, field, agent_slices, kind, stateful, single, idx, weights):
    """sample's Batch from the drawn records rec (B, record width): views into one gathered array."""
    agents = lambda name: [rec[:, sl] for sl in agent_slices[name]]
    keys = POLICY_KINDS[kind][0]
    psi = [{k: rec[:, agent_slices[k][i]] for k in keys} for i in range(len(agent_slices["obs"]))]
    one = (lambda x: x[0]) if single else (lambda x: x)
    return Batch(obs=one(agents("obs")), act=one(agents("act")),
                 rew=rec[:, field["rew"].start] if single else rec[:, field["rew"]], next_obs=one(agents("next_obs")),
                 state=rec[:, field["state"]] if stateful else None,
                 next_state=rec[:, field["next_state"]] if stateful else None,
                 terminated=rec[:, field["terminated"].start], horizon=rec[:, field["horizon"].start], psi=one(psi),
                 idx=idx, weights=weights)


def _last_draws(idx, slot):
    """For rows drawn more than once, keep the last draw: the distinct rows (m,) of idx (B,) and
    where in idx their last draw is (m,). slot: (capacity,) int32 scratch. Each draw writes its
    position into its row's slot; NumPy assigns repeated indices in order, so a row's slot ends up
    holding its last draw."""
    draw = np.arange(len(idx), dtype=np.int32)
    slot[idx] = draw
    last = slot[idx] == draw
    return idx[last], draw[last]


def _check_td(td_error, idx):
    """update's td_error as (B,) float64 like idx, finite and non-negative."""
    td = _array("td_error", td_error).astype(np.float64, copy=False)
    if td.shape != idx.shape:
        raise ValueError(f"td_error must have shape {idx.shape} like idx; got {td.shape}")
    # one pass each way: min is NaN if any entry is, and NaN fails every comparison
    if td.size and not (td.min() >= 0 and td.max() < np.inf):
        raise ValueError("td_error must be finite and non-negative (pass |delta|); "
                         "it contains NaN, inf or a negative value")
    return td


def _largest_priority(priority, td, alpha):
    """The largest of update's new priorities (m,), refused before anything is written where float32
    cannot hold it."""
    largest = float(priority.max())
    if largest > _HUGE:
        raise ValueError(f"td_error up to {td.max():.3g} with alpha={alpha} gives a priority "
                         "beyond float32's range: nothing was written")
    return largest


def _one_agent(name, psi, single, kind):
    """A snapshot argument as the per-agent list the checks read: one agent's dict is wrapped."""
    if not single:
        return psi
    if not isinstance(psi, dict):
        raise ValueError(f"{name} must be a dict of (B, act_dim) arrays with keys {list(POLICY_KINDS[kind][1])} "
                         f"(one agent); got {type(psi).__name__}")
    return [psi]


def _fresh_snapshot(psi_new, act_dims, n, kind, single):
    """update's psi_new, checked, with every agent side by side: {key: (n, sum A_i)} of floats."""
    keys = POLICY_KINDS[kind][1]
    if single and isinstance(psi_new, dict):  # one agent's float arrays of the right shape pass as they are
        new = {k: psi_new.get(k) for k in keys}
        if all(isinstance(x, np.ndarray) and x.dtype.kind == "f" and x.shape == (n, act_dims[0]) for x in new.values()):
            return new
    return {k: np.concatenate(parts, axis=1, dtype=np.float64)
            for k, parts in _snapshot("psi_new", _one_agent("psi_new", psi_new, single, kind), act_dims, n, keys,
                                      kind).items()}


# ReplayBuffer's checkpoint: one .npz of the stored rows and every sum and scalar

def _save(buf, path):
    """ReplayBuffer.save: the stored rows, the index's sums, the scalars and the generator's state."""
    n = buf.size
    arrays = dict(record=buf.record[:n], drift=buf.drift[:n], added_at=buf.added_at[:n],
                  drift_at=buf.drift_at[:n], measured=buf.measured.flags[:n], **buf.index.arrays(n))
    if buf.far is not None:
        arrays.update(far=buf.far[:n], far_count=buf._far_count)
    settings = [p for p in inspect.signature(ReplayBuffer).parameters if p != "seed"]
    config = {k: getattr(buf, "index_kind" if k == "index" else k) for k in settings}
    if buf.single:  # reloaded in the one-agent form
        config.update(obs_dims=buf.obs_dims[0], act_dims=buf.act_dims[0])
    meta = dict(config=config,
                scalars={k: getattr(buf, k) for k in buf._SCALARS},
                last=buf._last, bit_generator=type(buf.rng.bit_generator).__name__,
                rng=buf.rng.bit_generator.state)
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
    except BaseException:  # a full disk: no half file left to fill it further
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _load(cls, path):
    """ReplayBuffer.load: a buffer of the saved settings, its state put back."""
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["meta"]))
        missing = {p for p in inspect.signature(cls).parameters if p != "seed"} - set(meta["config"])
        if missing:
            raise ValueError(f"{path} was written by another version of pcper.py: its settings lack "
                             f"{sorted(missing)}")
        rng = np.random.Generator(getattr(np.random, meta["bit_generator"])())
        rng.bit_generator.state = meta["rng"]
        buf = cls(**meta["config"], seed=rng)
        n = meta["scalars"]["size"]
        if f["record"].shape[1:] != buf.record.shape[1:]:
            raise ValueError(f"{path} was written by another version of pcper.py: its rows have "
                             f"{f['record'].shape[-1]} columns, this version's {buf.record.shape[1]}")
        for name in ("record", "drift", "added_at", "drift_at"):
            getattr(buf, name)[:n] = f[name]
        buf.measured.flags[:n] = f["measured"]
        buf.measured.count, buf.measured.size = int(buf.measured.flags[:n].sum()), n
        buf.index.restore(f, n)
        if buf.far is not None:
            buf.far[:n], buf._far_count[:] = f["far"], f["far_count"]
    for k, v in meta["scalars"].items():
        setattr(buf, k, v)
    buf._last = meta["last"]
    return buf
