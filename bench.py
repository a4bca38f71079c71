"""What PC-PER and the other strategies cost, each figure against a baseline measured in the same run.

    python bench.py            # everything below at full size (about 15 minutes), printed
    python bench.py --quick    # small sizes, few iterations: a smoke run (seconds)
    python bench.py --only cost --out /tmp/cost    # also writes /tmp/cost/cost.md and cost.png
    python bench.py --only one-agent --baseline OLD/pcper.py    # the one-agent step against another pcper.py's
    python bench.py --only one-agent --baseline general         # ... against this one's without its one-row paths

Four parts:
- replay: one buffer iteration (update_radius, sample(128), update(idx, td_error, psi_new)) for
  `pcper` and `per`, and `per`'s sum tree alone (sample(128), update(idx, td_error)), against
  uniform sample(128), at 1e5 and 1e6 Simple Spread-shaped rows;
- masac: the stacked MASAC update against one module per network (oracles.PerAgentMASAC), and
  MATD3's update beside it;
- cost (the paper's Section IV.C): per training update, each strategy's replay side (everything
  training.py's Run.learn does besides the MASAC update, plus the step's add) as a fraction of that update,
  by buffer size and agent count; the drift refresh's cost and the staleness it leaves; and run.py's
  training loop in steps per second per strategy; and the flat index's pcper iteration against
  the ladder's, by buffer size (also alone: --only flat; the replay side's share at 1e6 rows and 3
  agents alone, every strategy's run alive and taking turns: --only share); and the window's violation rate under each drift refresh, read from
  the runs in results/window_checks (also alone: --only fidelity, which with --out DIR --overwrite rewrites only that section of DIR/cost.md);
- checkpoint: the size of run.py's checkpoint files and the time to write and read them, by rows
  stored in a buffer of the paper's capacity."""

import argparse
import importlib.util
import itertools
import math
import os
import subprocess
import sys
import time

import numpy as np
import torch

import report
import run
import training
from masac import MASAC
from matd3 import MATD3
from oracles import PerAgentMASAC, random_rows
import pcper
from pcper import STRATEGIES, ReplayBuffer

AGENTS, OBS, ACT, STATE, BATCH = 3, 18, 5, 54, 128


def fill(buf, seed=0, chunk=100_000, rows=None):
    """Fill buf to `rows` rows (default: its capacity) with random rows whose cached drift spreads over several orders of
    magnitude, and exponential priorities. One random chunk is added again and again: the contents
    do not change what the buffer costs, and generating fresh noise would dominate the fill time."""
    rng = np.random.default_rng(seed)
    n = min(chunk, buf.capacity)
    f = lambda *shape: rng.standard_normal((n, *shape), dtype=np.float32)
    obs, next_obs = [f(o) for o in buf.obs_dims], [f(o) for o in buf.obs_dims]
    act = [np.tanh(f(a)) for a in buf.act_dims]
    rew, state, next_state = f(len(buf.obs_dims)), f(buf.state_dim), f(buf.state_dim)
    psi = [dict(mean=f(a), log_std=f(a) * 0.1 - 1, u=f(a)) for a in buf.act_dims]
    # the current policy's mean moved by a log-uniform amount per row: drift from 1e-5 to 10
    scale = 10 ** rng.uniform(-3, 0.5, (n, 1)).astype(np.float32)
    psi_new = [dict(mean=p["mean"] + scale * f(a) * 0.4, log_std=p["log_std"]) for p, a in zip(psi, buf.act_dims)]
    head = lambda xs, m: [x[:m] for x in xs]
    heads = lambda ps, m: [{k: v[:m] for k, v in p.items()} for p in ps]
    rows = buf.capacity if rows is None else rows
    while buf.size < rows:
        start, m = buf.size, min(n, rows - buf.size)
        buf.add(head(obs, m), head(act, m), rew[:m], head(next_obs, m), state[:m], next_state[:m],
                np.zeros(m, bool), heads(psi, m))
        buf.update_drift(np.arange(start, start + m), heads(psi_new, m))
    buf.update_priorities(np.arange(buf.size), rng.exponential(1.0, buf.size))
    return buf


def filled_buffer(strategy, rows, seed=0, index="ladder"):
    """A full Simple Spread-shaped buffer (3 agents)."""
    return fill(ReplayBuffer([OBS] * AGENTS, [ACT] * AGENTS, STATE, rows, strategy=strategy, index=index,
                             seed=seed), seed)


def time_loop(buf, iters, controller=True, update=True, drift=True):
    """Seconds of each iteration (iters,) and of its phases: update_radius (if controller), sample,
    and update (if update) with the batch's TD error and, if drift, its fresh snapshot (a plain PER
    buffer's update has no snapshot). The total is the sum of the phases, per iteration."""
    rng = np.random.default_rng(1)
    td = rng.exponential(1.0, (16, BATCH))
    noise = rng.standard_normal((16, AGENTS, BATCH, ACT)).astype(np.float32) * 0.05
    phases = {"controller": [], "sample": [], "update": [], "total": []}
    for t in range(iters):
        start = time.perf_counter()
        if controller:
            buf.update_radius()
        sampled = time.perf_counter()
        batch = buf.sample(BATCH)
        seconds = [sampled - start, time.perf_counter() - sampled, 0.0]
        if update:  # update_priorities and update_drift in one call, as a learner makes it
            psi_new = [dict(mean=p["mean"] + noise[t % 16, i], log_std=p["log_std"]) for i, p in enumerate(batch.psi)]
            start = time.perf_counter()
            buf.update(batch.idx, td_error=td[t % 16], psi_new=psi_new if drift else None)
            seconds[2] = time.perf_counter() - start
        for name, s in zip(phases, seconds + [sum(seconds)]):
            phases[name].append(s)
    return {name: np.array(v) for name, v in phases.items()}


def buf_gb(rows):
    """The raw float32 payload of a Simple Spread row, times rows, in GB."""
    width = 2 * AGENTS * OBS + AGENTS * ACT + AGENTS + 2 * STATE + 1 + 3 * AGENTS * ACT
    return rows * width * 4 / 1e9


def bench_replay(sizes, iters, rounds=5):
    """The replay side per learner iteration, against uniform sample(128) in the same run. The
    cases take turns, rounds times, so a drift in the machine's speed touches all of them alike."""
    cases = {"uniform sample(128)": ("uniform", dict(controller=False, update=False)),
             "per sample + priorities": ("per", dict(controller=False, drift=False)),  # the sum tree alone
             "per iteration": ("per", {}), "pcper iteration": ("pcper", {}),
             "pcper, 1 % drift > top rung": ("pcper far", {})}
    print(f"{'rows':>9} {'case':<28} {'median us':>10} {'x uniform':>10}")
    for rows in sizes:
        bufs = {strategy: filled_buffer(strategy, rows) for strategy in ("uniform", "per", "pcper")}
        # rows whose drift is beyond the ladder's top radius: cached at the top, the sampler stays fast
        bufs["pcper far"] = far = filled_buffer("pcper", rows)
        idx = np.arange(0, rows, 100)
        far.update_drift(idx, [dict(mean=far.record[idx, sl] + 1e6, log_std=far.record[idx, ls])
                               for sl, ls in zip(far._agent_slices["mean"], far._agent_slices["log_std"])])
        for strategy, flags in cases.values():  # warm caches and let zeta settle
            time_loop(bufs[strategy], iters // 10, **flags)
        times = {case: [] for case in cases}
        for _ in range(rounds):
            for case, (strategy, flags) in cases.items():
                times[case].append(time_loop(bufs[strategy], max(1, iters // rounds), **flags))
        median = {case: {k: float(np.median(np.concatenate([t[k] for t in ts]))) for k in ts[0]}
                  for case, ts in times.items()}
        uniform = median["uniform sample(128)"]["total"]
        for case, m in median.items():
            print(f"{rows:>9} {case:<28} {m['total'] * 1e6:>10.1f} {m['total'] / uniform:>10.2f}")
        parts = ", ".join(f"{k} {median['pcper iteration'][k] * 1e6:.0f}" for k in ("controller", "sample", "update"))
        print(f"{rows:>9} pcper phases (median us): {parts}")
        s, memory = bufs["pcper"].stats(), bufs["pcper"].nbytes() / bufs["pcper"].record.nbytes
        print(f"{rows:>9} pcper: zeta={s['zeta']:.3g} window={s['window_frac']:.2f} "
              f"memory={memory:.3f}x the float32 payload ({buf_gb(rows):.2f} GB)")
        del bufs


def bench_flat(sizes, iters, rounds=5):
    """A pcper iteration with the flat index (Algorithm 1 as written) against the ladder index and
    uniform sample(128), by buffer size; the cases take turns. Returns markdown lines."""
    lines = ["## The flat index: Algorithm 1 as written", "",
             "One `pcper` iteration (update_radius, sample(128), update with TD error and fresh snapshot) "
             "per index, median µs, Simple Spread-shaped rows:", "",
             "| rows | uniform sample(128) | ladder iteration | flat iteration | flat / ladder |",
             "|---:|---:|---:|---:|---:|"]
    for rows in sizes:
        bufs = {"uniform": filled_buffer("uniform", rows), "ladder": filled_buffer("pcper", rows),
                "flat": filled_buffer("pcper", rows, index="flat")}
        flags = {"uniform": dict(controller=False, update=False), "ladder": {}, "flat": {}}
        n = max(rounds, min(iters, 2 * 10 ** 7 // rows))  # fewer iterations where one takes milliseconds
        for name, buf in bufs.items():  # warm caches and let zeta settle
            time_loop(buf, max(1, n // 10), **flags[name])
        times = {name: [] for name in bufs}
        for _ in range(rounds):
            for name, buf in bufs.items():
                times[name].append(time_loop(buf, n // rounds, **flags[name])["total"])
        us = {name: float(np.median(np.concatenate(t))) * 1e6 for name, t in times.items()}
        lines.append(f"| {rows:.0e} | {us['uniform']:.0f} | {us['ladder']:.0f} ({us['ladder'] / us['uniform']:.1f}x) "
                     f"| {us['flat']:.0f} ({us['flat'] / us['uniform']:.1f}x) | {us['flat'] / us['ladder']:.1f} |")
        del bufs
    print("\n" + "\n".join(lines), flush=True)
    return lines


# --- one agent: a training step's buffer calls against a plain NumPy ring buffer ----------------

class PlainRing:
    """The reference: a plain NumPy ring buffer of (obs, act, rew, next_obs, done), uniform sample."""

    def __init__(self, capacity, obs_dim, act_dim, seed=0):
        self.obs, self.next_obs = np.zeros((capacity, obs_dim), np.float32), np.zeros((capacity, obs_dim), np.float32)
        self.act, self.rew = np.zeros((capacity, act_dim), np.float32), np.zeros(capacity, np.float32)
        self.done, self.capacity, self.ptr, self.size = np.zeros(capacity, np.float32), capacity, 0, 0
        self.rng = np.random.default_rng(seed)

    def add(self, obs, act, rew, next_obs, done):
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = obs, act, rew, next_obs, done
        self.ptr, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, batch_size):
        i = self.rng.integers(0, self.size, batch_size)
        return self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i]


def one_agent_step_cases(rows, baseline=None, obs_dim=3, act_dim=1):
    """{name: step()} for a Pendulum-shaped agent: each step adds one row and does what a learner's
    update does with the buffer (uniform sample for the plain ring; for pcper.py, update_radius,
    sample, update with TD error and psi_new, refresh_drift, as the README says for every strategy).
    baseline: another pcper.py module (see load_pcper), whose pcper step is one more case."""
    rng = np.random.default_rng(0)
    row = lambda: (rng.standard_normal(obs_dim).astype(np.float32), np.tanh(rng.standard_normal(act_dim)).astype(np.float32),
                   float(rng.standard_normal()), rng.standard_normal(obs_dim).astype(np.float32))
    plain = PlainRing(rows, obs_dim, act_dim)
    for _ in range(rows):
        plain.add(*row(), False)

    def plain_step():
        plain.add(*row(), False)
        plain.sample(BATCH)
    cases = {"plain NumPy ring": plain_step}
    for strategy in ("uniform", "per", "pcper"):
        cases[f"pcper.py {strategy}"] = one_agent_step(ReplayBuffer, strategy, rows, row, rng, obs_dim, act_dim)
    cases["pcper.py pcper, its core calls alone"] = one_agent_core_step(rows, rng, obs_dim, act_dim)
    if baseline is not None:
        cases["baseline pcper.py pcper"] = one_agent_step(baseline.ReplayBuffer, "pcper", rows, row, rng, obs_dim,
                                                          act_dim)
    return cases


def one_agent_buffer(buffer, strategy, rows, rng, obs_dim, act_dim):
    """A buffer of class `buffer` holding `rows` random rows, and whether it took one agent's sizes as
    ints. A pcper.py without that form is used as one agent was before it: one-element lists, a
    reward of shape (1, 1), and the observation stored again as the state."""
    f = lambda *shape: rng.standard_normal((rows, *shape)).astype(np.float32)
    fill = dict(mean=f(act_dim), log_std=f(act_dim) * 0.1 - 1, u=f(act_dim))
    try:
        buf = buffer(obs_dim, act_dim, None, rows, strategy=strategy, seed=0)
    except TypeError:  # sizes must be lists there
        buf = buffer([obs_dim], [act_dim], obs_dim, rows, strategy=strategy, seed=0)
        obs = f(obs_dim)
        buf.add([obs], [np.tanh(f(act_dim))], f(1), [f(obs_dim)], obs, f(obs_dim), np.zeros(rows, bool), [fill])
        return buf, False
    buf.add(f(obs_dim), np.tanh(f(act_dim)), f(), f(obs_dim), terminated=np.zeros(rows, bool), psi=fill)
    return buf, True


def _fresh_psi(m, act_dim):
    return dict(mean=np.zeros((m, act_dim), np.float32), log_std=np.full((m, act_dim), -0.5, np.float32))


def one_agent_step(buffer, strategy, rows, row, rng, obs_dim, act_dim):
    """A step() for a one_agent_buffer, new rows from row()."""
    buf, ints = one_agent_buffer(buffer, strategy, rows, rng, obs_dim, act_dim)
    psi = lambda m: _fresh_psi(m, act_dim)
    acted = lambda a: dict(mean=a, log_std=np.zeros_like(a), u=a)
    if ints:
        def step():
            o, a, r, o2 = row()
            buf.add(o, a, r, o2, terminated=False, psi=acted(a))
            buf.update_radius()
            batch = buf.sample(BATCH)
            buf.update(batch.idx, td_error=np.abs(batch.rew), psi_new=psi(BATCH))
            buf.refresh_drift(lambda obs: psi(len(obs)))
        return step

    def step():
        o, a, r, o2 = row()
        o, a, o2 = o[None], a[None], o2[None]
        buf.add([o], [a], np.float32([[r]]), [o2], o, o2, np.zeros(1, bool), [acted(a)])
        buf.update_radius()
        batch = buf.sample(BATCH)
        buf.update(batch.idx, td_error=np.abs(batch.rew).sum(axis=1), psi_new=[psi(BATCH)])
        buf.refresh_drift(lambda agent, obs: psi(len(obs)))
    return step


def one_agent_core_step(rows, rng, obs_dim, act_dim, refresh=1024, every=32):
    """A step() of only the calls PC-PER's algorithm needs, on a pcper buffer's own arrays: one row
    written with its sums; the median over the controller's subset; the draw and the batch's gather;
    for the distinct rows drawn (and every `every` steps `refresh` more) the KL and their new bucket
    and priority sums. No input checks, batch views, statistics or controller bookkeeping: the whole
    step cannot cost less than this."""
    buf, _ = one_agent_buffer(ReplayBuffer, "pcper", rows, rng, obs_dim, act_dim)
    steps = itertools.count(1)

    def remeasure(which):  # the KL against a fresh snapshot, then the rows' buckets and priorities
        drift = pcper._drift_side_by_side(buf.record[which, buf._psi_columns], buf._psi_in_columns,
                                          _fresh_psi(len(which), act_dim), "gaussian", buf._act_starts)
        buf.drift[which] = drift
        buf.index.set(which, pcper.td_priority(drift, buf.alpha, buf.eps))

    def step():
        r = buf.ptr
        buf.record[r], buf.drift[r] = 0.5, 0.0
        buf.index.set_one(r, 1.0)
        buf.ptr = (r + 1) % rows
        pcper.median_drift(buf.drift, buf.median_rows, buf.rng, buf.measured.flags)
        idx = buf.index.sample(buf.rung, rows, BATCH, buf.rng)
        buf.record.take(idx, axis=0)
        remeasure(pcper._last_draws(idx, buf._slot)[0])
        if next(steps) % every == 0:
            remeasure((buf.ptr + np.arange(refresh) * 97) % rows)
    return step


def general_pcper():
    """This pcper.py as a module of its own with its one-row paths off: every add is packed by the
    general _pack and every one-row index write goes through LadderIndex.set's general _store, so
    that the one-agent step shows what the one-row paths buy."""
    module = load_pcper(os.path.join(os.path.dirname(os.path.abspath(__file__)), "pcper.py"))
    module._pack_one = lambda *args: None  # _pack_add then packs through _pack

    def set_one(index, row, priority):
        rows = np.array([row])
        bucket = index.ladder.bucket(index.drift[rows]) if index.ladder is not None else np.zeros(1, np.int16)
        index._store(rows, bucket, np.array([priority], np.float32))
    module.LadderIndex.set_one = set_one
    module.__file__ = "this pcper.py with its one-row paths off"
    return module


def load_pcper(path):
    """Another copy of pcper.py (say, an older checkout's) as a module of its own."""
    spec = importlib.util.spec_from_file_location("pcper_baseline", path)
    if spec is None or not os.path.isfile(path):
        raise FileNotFoundError(f"no file {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "ReplayBuffer"):
        raise AttributeError("it has no ReplayBuffer")
    return module


def bench_one_agent(rows, blocks, rounds, block=32, baseline=None):
    """A training step's buffer calls per case, timed in blocks of `block` steps (a whole refresh
    period, so that refresh_drift's pass every 32nd call is counted), the cases taking turns
    `rounds` times after one untimed block each (the first pass measures the rows added at once);
    the median block per step, and its ratio to the plain ring buffer measured in the same run
    (with a baseline pcper.py module, also this pcper step's ratio to the baseline's)."""
    cases = one_agent_step_cases(rows, baseline)
    times = {name: [] for name in cases}
    for step in cases.values():
        for _ in range(block):
            step()
    for _ in range(rounds):
        for name, step in cases.items():
            for _ in range(blocks):
                start = time.perf_counter()
                for _ in range(block):
                    step()
                times[name].append((time.perf_counter() - start) / block)
    med = {name: float(np.median(t)) for name, t in times.items()}
    base = med["plain NumPy ring"]
    lines = [f"## One agent: a training step's buffer calls, {rows:.0e} rows, batch {BATCH}", "",
             f"Pendulum-shaped (obs 3, act 1, no state), {rounds} rounds of {blocks} blocks of {block} steps per "
             "case, the cases taking turns; the median block, per step:", "", "| buffer | per step | x plain |", "|---|---:|---:|"]
    lines += [f"| {name} | {1e6 * t:.0f} µs | {t / base:.2f} |" for name, t in med.items()]
    if baseline is not None:
        old = med["baseline pcper.py pcper"]
        lines += ["", f"The baseline is {baseline.__file__}; pcper.py pcper / the baseline's: "
                  f"{med['pcper.py pcper'] / old:.3f}; its core calls alone / the baseline's: "
                  f"{med['pcper.py pcper, its core calls alone'] / old:.3f}"]
    print("\n" + "\n".join(lines), flush=True)
    return lines


# --- MASAC: the stacked learner against one module per network --------------------------------

def update_flops(obs_dims, act_dims, state_dim, hidden, batch):
    """Model FLOPs of one MASAC update, matmuls only (2 per multiply-add): critics' target pass,
    forward and backward (2 forwards), the actor loss's critic forward and input-only backward, and
    the actors' two forwards and backward."""
    n, critic_in = len(obs_dims), state_dim + sum(act_dims)
    critic = 2 * n * (critic_in * hidden + hidden * hidden + hidden)
    actor = sum(o * hidden + hidden * hidden + hidden * 2 * a for o, a in zip(obs_dims, act_dims))
    return 2 * batch * (critic * (1 + 1 + 2 + 1 + 1) + actor * (2 + 2))


def update_times(learner, buf, iters):
    """Seconds of each of iters updates (iters,), after a warm-up."""
    for _ in range(max(2, iters // 10)):
        learner.update(buf.sample(BATCH))
    times = []
    for _ in range(iters):
        batch = buf.sample(BATCH)
        start = time.perf_counter()
        learner.update(batch)
        times.append(time.perf_counter() - start)
    return np.array(times)


def time_updates(learner, buf, iters):
    return float(np.median(update_times(learner, buf, iters)))


def time_matd3(learner, buf, iters):
    """MATD3's critic-only and critic + actor updates, median seconds each, and their mean per update
    (one actor step every policy_delay updates)."""
    times = update_times(learner, buf, max(iters, 2 * learner.policy_delay))
    # which timed updates ran the actor step: the k-th of them was update number n_updates - len + k + 1
    actor = (np.arange(len(times)) + int(learner.n_updates) - len(times) + 1) % learner.policy_delay == 0
    critic_only, both = float(np.median(times[~actor])), float(np.median(times[actor]))
    return critic_only, both, ((learner.policy_delay - 1) * critic_only + both) / learner.policy_delay


def matmul_gflops(size=2048, iters=5):
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    start = time.perf_counter()
    for _ in range(iters):
        a @ b
    return 2 * size ** 3 * iters / (time.perf_counter() - start) / 1e9


MATMULS = ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm")


def matmul_seconds(learner, buf, iters):
    """Seconds per update spent inside matmul kernels, by torch.profiler's self time. The profiler
    slows the many small ops, not the long matmuls, so this is close to their unprofiled time."""
    from torch.profiler import ProfilerActivity, profile
    batches = [buf.sample(BATCH) for _ in range(iters)]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches:
            learner.update(batch)
    return sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in MATMULS) / 1e6 / iters


def bench_masac(iters, hidden):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tasks = {"3 agents (Simple Spread)": ([18] * 3, [5] * 3, 54),
             "6 agents (HalfCheetah 6x1)": ([9, 9, 8, 9, 9, 8], [1] * 6, 17)}
    print(f"\nMASAC and MATD3 updates, batch {BATCH}, hidden {hidden}x{hidden}, 1 torch thread (median of {iters})")
    stacked_ms, all_flops = [], []
    for name, (obs_dims, act_dims, state_dim) in tasks.items():
        buf = random_rows(obs_dims, act_dims, state_dim, 4096)
        flops = update_flops(obs_dims, act_dims, state_dim, hidden, BATCH)
        learner = MASAC(obs_dims, act_dims, state_dim, hidden=hidden)
        stacked = time_updates(learner, buf, iters)
        per_agent = time_updates(PerAgentMASAC(obs_dims, act_dims, state_dim, hidden=hidden), buf, iters)
        in_matmuls = matmul_seconds(learner, buf, max(5, iters // 5))
        stacked_ms.append(stacked)
        all_flops.append(flops)
        print(f"  {name:<27} stacked {stacked * 1e3:6.2f} ms ({flops / stacked / 1e9:5.1f} GFLOP/s)  "
              f"per-agent modules {per_agent * 1e3:6.2f} ms ({flops / per_agent / 1e9:5.1f} GFLOP/s)  "
              f"stacked / per-agent {stacked / per_agent:.2f}")
        print(f"  {'':<27} stacked: {in_matmuls * 1e3:.2f} ms of it inside matmul kernels "
              f"({flops / in_matmuls / 1e9:.1f} GFLOP/s there)")
        critic_only, both, mean = time_matd3(MATD3(obs_dims, act_dims, state_dim, hidden=hidden), buf, iters)
        print(f"  {'':<27} MATD3: critic-only update {critic_only * 1e3:.2f} ms, critic + actor {both * 1e3:.2f} ms, "
              f"{mean * 1e3:.2f} ms per update on average = {mean / stacked:.2f} x MASAC's")
    print(f"  6-agent / 3-agent stacked update: {stacked_ms[1] / stacked_ms[0]:.2f} "
          f"(their matmul FLOPs: {all_flops[1] / all_flops[0]:.2f})")
    print(f"  one 2048x2048 fp32 matmul, 1 thread: {matmul_gflops():.1f} GFLOP/s")


# --- Section IV.C: what each strategy costs a training run ----------------------------------

def make_run(strategy, agents, rows, hidden, refresh_rows=None, refresh_every=None, threads=1):
    """A training.Run on Simple Spread with `agents` agents and the paper's settings, learning from step 1,
    its buffer filled to `rows` rows, on `threads` torch threads (None: run.py's default). It never
    evaluates, logs or checkpoints."""
    never = str(run.MAX_COUNT)  # the largest count a flag takes: never reached
    parser = run.build_parser()
    refresh = [] if refresh_rows is None else ["--refresh-rows", str(refresh_rows)]  # None: run.py's default
    refresh += [] if refresh_every is None else ["--refresh-every", str(refresh_every)]
    refresh += [] if threads is None else ["--threads", str(threads)]
    args = parser.parse_args(["--env", "spread", "--env-option", f"N={agents}", "--replay", strategy,
                              "--buffer-size", str(rows), "--hidden", str(hidden), *refresh,
                              "--steps", never, "--eval-every", never,
                              "--log-every", never, "--checkpoint-every", never, "--no-progress"])
    args.replay = args.replay[0]
    run.check_args(parser, args)
    args.learning_starts = 0  # the buffer is filled below, so training may start at step 1
    r = training.Run(args, run_dir=None)
    r.save = lambda: None  # nothing is written
    fill(r.buffer)
    return r


def timed(fn, spent):
    """fn, appending the seconds of each call to spent."""
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        spent.append(time.perf_counter() - start)
        return out
    return wrapper


def one_transition(r):
    """A transition of r's env, to add once per update as training does."""
    obs, state = r.env.reset(seed=0)
    actions, psi = r.learner.act(obs)
    next_obs, next_state, rew, terminated, _ = r.env.step(actions)
    return obs, actions, rew, next_obs, state, next_state, terminated, psi


def learn_times(r, iters, warm):
    """Seconds of the replay side (one add, then everything Run.learn does besides the MASAC update:
    controller, sample, priority and drift updates, ReF-ER's flags, the drift refresh) and of the
    MASAC update, per training update: (iters,) each, after `warm` untimed updates."""
    spent, totals = [], []
    update = r.learner.update
    r.learner.update = timed(update, spent)
    transition = one_transition(r)
    for _ in range(warm + iters):
        start = time.perf_counter()
        r.buffer.add(*transition)
        r.learn()
        totals.append(time.perf_counter() - start)
    r.learner.update = update
    totals, spent = np.array(totals[warm:]), np.array(spent[warm:])
    return totals - spent, spent


def time_learn(r, iters):
    """The replay side per training update as a mean (the refresh runs only every refresh_every
    updates, and the mean is what it costs per update), and the MASAC update as a median, from the
    same calls."""
    replay, update = learn_times(r, iters, max(2, iters // 5))
    return float(np.mean(replay)), float(np.median(update))


def bench_share(rows, iters, rounds, hidden):
    """The replay side's share of the MASAC update at `rows` rows and 3 agents, every strategy's run
    alive at once and the strategies taking turns `rounds` times, so that a drift in the machine's
    speed touches them alike. Each share is against the median MASAC update over every strategy's
    calls (the same network on the same batch shapes) and, in brackets, over its own calls."""
    runs = {s: make_run(s, AGENTS, rows, hidden) for s in STRATEGIES}
    for r in runs.values():
        learn_times(r, 0, max(2, iters // 5))
    times = {s: ([], []) for s in STRATEGIES}
    for _ in range(rounds):
        for s, r in runs.items():
            replay, update = learn_times(r, max(1, iters // rounds), 0)
            times[s][0].append(replay)
            times[s][1].append(update)
    update = float(np.median(np.concatenate([u for _, us in times.values() for u in us])))
    print(f"\nReplay side per training update at {rows:.0e} rows, 3 agents, batch {BATCH}, {hidden}x{hidden}, "
          f"1 torch thread: mean over {rounds} x {max(1, iters // rounds)} updates per strategy, strategies "
          f"taking turns; MASAC update median over all of them {update * 1e3:.2f} ms")
    for s, (replays, updates) in times.items():
        replay, own = float(np.mean(np.concatenate(replays))), float(np.median(np.concatenate(updates)))
        print(f"  {s:<8} {replay * 1e3:6.3f} ms = {100 * replay / update:5.1f} % of the update "
              f"({100 * replay / own:5.1f} % of its own calls' {own * 1e3:.2f} ms)")


def memory_available():
    """Bytes the OS says a new allocation can get (Linux), or None."""
    try:
        with open("/proc/meminfo") as f:
            return 1024 * int(next(line for line in f if line.startswith("MemAvailable")).split()[1])
    except (OSError, StopIteration):
        return None


def bench_overhead(sizes, agent_counts, iters, hidden):
    """Replay-side cost per update of every strategy as a fraction of the MASAC update measured in
    the same calls, per buffer size and agent count; also the literal Algorithm 1 (drift of every row
    recomputed each update). Returns (markdown lines, {agents: {strategy: [(rows, ratio)]}}, update s)."""
    rows_avg, every = (run.build_parser().get_default(k) for k in ("refresh_rows", "refresh_every"))
    lines = ["## Replay side per training update, against the MASAC update",
             "",
             f"Simple Spread rows, batch {BATCH}, {hidden}x{hidden} networks, 1 torch thread, run.py's default "
             f"drift refresh for pc and pcper ({rows_avg} rows per update on average: {rows_avg * every} rows "
             f"every {every} updates); the replay side is the "
             f"mean over {iters} updates, the MASAC update their median, and each cell's percentage is "
             "against the MASAC updates of the same calls. Replay side = one `add` + everything "
             "`Run.learn` does besides `MASAC.update`. Literal = recomputing every row's drift once "
             "(Algorithm 1 taken literally pays this every update).",
             "",
             "| agents | rows | memory (pcper) | MASAC update | " + " | ".join(STRATEGIES) + " | literal refresh |",
             "|---:|---:|---:|---:|" + "---:|" * len(STRATEGIES) + "---:|"]
    print("\n" + "\n".join(lines), flush=True)
    curves, update_s = {}, {}
    for agents in agent_counts:
        curves[agents] = {s: [] for s in STRATEGIES}
        per_row = None
        for rows in sizes:
            free = memory_available()
            if per_row is not None and free is not None and per_row * rows > 0.6 * free:
                need = per_row * rows / 1e9
                lines.append(f"| {agents} | {rows:.0e} | {need:.1f} GB needed | skipped: more than 60 % of "
                             f"the {free / 1e9:.1f} GB available | " + " | " * len(STRATEGIES))
                print(lines[-1], flush=True)
                continue
            cells, updates = [], []
            for strategy in STRATEGIES:
                r = make_run(strategy, agents, rows, hidden)
                replay, update = time_learn(r, iters)
                curves[agents][strategy].append((rows, replay / update))
                cells.append(f"{replay * 1e3:.2f} ms ({100 * replay / update:.1f} %)")
                updates.append(update)
                if strategy == "pcper":
                    memory, per_row = r.buffer.nbytes(), r.buffer.nbytes() / rows
                    start = time.perf_counter()
                    r.buffer.refresh_drift(r.learner.snapshots, rows=np.arange(rows), joint=True)
                    literal = time.perf_counter() - start
                del r
            update = float(np.median(updates))
            update_s.setdefault(agents, update)
            lines.append(f"| {agents} | {rows:.0e} | {memory / 1e9:.2f} GB | {update * 1e3:.1f} ms | "
                         + " | ".join(cells) + f" | {literal:.3g} s ({literal / update:.0f}x) |")
            print(lines[-1], flush=True)
    return lines, curves, update_s


def bench_refresh(rows, settings, cap, iters, hidden, update_s):
    """Cost per update of the drift refresh and the staleness it leaves, per (refresh_rows,
    refresh_every) setting, on a pcper run of `rows` rows. The cost is timed inside real training
    updates (caches as cold as training leaves them) and averaged per update; then, for the staleness,
    the policy is frozen (the MASAC update replaced by one actor pass for the batch's fresh snapshot)
    and the run goes on until the round robin has swept the buffer twice (or `cap` updates)."""
    lines = ["## Drift refresh: cost and staleness",
             "",
             f"pcper, 3 agents, {rows:.0e} rows, from no refresh to all rows every update (Algorithm 1 "
             "taken literally). Refresh rows are per update on average, done as refresh rows x every rows "
             "on every every-th update. Cost: mean per update inside training updates, against the "
             f"{update_s * 1e3:.1f} ms MASAC update measured above. Staleness: updates since each row's "
             "cached drift was computed, over every row (the window is built from all of them), after the "
             "updates shown; sampled rows are refreshed for free by the learner's pass.",
             "",
             "| refresh rows | every | updates run | refresh cost per update | / MASAC update | staleness mean | staleness max |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    print("\n" + "\n".join(lines), flush=True)
    rng = np.random.default_rng(0)
    for size, every in settings:
        r = make_run("pcper", 3, rows, hidden, refresh_rows=size, refresh_every=every)
        spent = []
        r.buffer.refresh_drift = timed(r.buffer.refresh_drift, spent)
        timed_updates = 2 if size == "all" else iters
        time_learn(r, timed_updates)
        cost = float(np.mean(spent[-timed_updates:]))
        learner = r.learner

        def frozen(batch, **_):
            _, psi = learner.act(batch.obs, deterministic=True)
            return dict(td_error=rng.exponential(1.0, len(batch.idx)), psi_new=psi,
                        critic_loss=[0.0], actor_loss=[0.0], alpha=[1.0])
        r.learner.update = frozen
        n = 0 if size == "all" else cap if size == 0 else min(cap, 2 * math.ceil(rows / size) + 50)
        for _ in range(n):
            r.learn()
        s = r.buffer.stats()
        lines.append(f"| {size} | {every} | {r.buffer.n_updates} | {cost * 1e3:.3g} ms | {cost / update_s:.3g} | "
                     f"{s['drift_staleness_mean']:.0f} | {s['drift_staleness_max']} |")
        print(lines[-1], flush=True)
        del r
    return lines


def bench_end_to_end(rows, steps, rounds, hidden):
    """run.py's training loop (act, env step, add, update, refresh) in steps per second for every
    strategy, each run's buffer holding `rows` rows; rounds alternate between strategies so that the
    machine's drift in speed hits all alike."""
    runs = {s: make_run(s, 3, rows, hidden) for s in STRATEGIES}
    seconds = {s: 0.0 for s in STRATEGIES}
    for _ in range(rounds):
        for strategy, r in runs.items():
            r.args.stop_at = r.step + steps
            start = time.perf_counter()
            r.train()
            seconds[strategy] += time.perf_counter() - start
    rate = {s: rounds * steps / t for s, t in seconds.items()}
    lines = ["## End to end: run.py's training loop",
             "",
             f"Simple Spread, 3 agents, paper settings, buffers of {rows:.0e} rows, {rounds} alternating "
             f"rounds of {steps} steps per strategy, one update per step:",
             "",
             "| | " + " | ".join(STRATEGIES) + " |",
             "|---|" + "---:|" * len(STRATEGIES),
             "| steps/s | " + " | ".join(f"{rate[s]:.1f}" for s in STRATEGIES) + " |",
             "| x uniform | " + " | ".join(f"{rate[s] / rate['uniform']:.3f}" for s in STRATEGIES) + " |"]
    print("\n" + "\n".join(lines), flush=True)
    return lines


# the other work on the machine while bench_threads measures: none, one core spinning, or one core
# spinning and idling by turns every `FLIP` seconds (a load that comes and goes, as a second run's
# evaluations and updates do)
FLIP = 5.0
LOADS = {"quiet": None, "busy": "while True: pass",
         "flipping": f"import time\nwhile True:\n    t = time.time() + {FLIP}\n    while time.time() < t: pass\n"
                     f"    time.sleep({FLIP})"}


def bench_threads(rows, steps, rounds, hidden):
    """A lone run's steps per second on one torch thread against run.py's default (--threads auto),
    on a quiet machine, while a second process keeps one core busy, and while it keeps it busy by
    turns (LOADS); the six cases take turns, round by round. Torch's thread count is per process: the --threads 1 run sets its own, the auto
    run's chooser sets its count at every update it changes. The chooser needs about a hundred
    updates to follow a change of load, so rounds much shorter than a thousand steps measure how
    fast it adapts rather than what it chose."""
    runs = {"--threads 1": make_run("pcper", 3, rows, hidden, threads=1),
            "auto": make_run("pcper", 3, rows, hidden, threads=None)}
    seconds = {(load, name): [] for load in LOADS for name in runs}
    for _ in range(rounds):
        for load, work in LOADS.items():
            busy = subprocess.Popen([sys.executable, "-c", work]) if work else None
            try:
                for name, r in runs.items():
                    if r.chooser is None:
                        torch.set_num_threads(r.args.threads)
                    r.args.stop_at = r.step + steps
                    start = time.perf_counter()
                    r.train()
                    seconds[load, name].append(time.perf_counter() - start)
            finally:
                if busy is not None:
                    busy.kill()
                    busy.wait()
    rate = {case: steps / float(np.median(t)) for case, t in seconds.items()}
    chosen = runs["auto"].chooser.chosen
    lines = [f"## A lone run's threads: Simple Spread, MASAC + pcper, {rows:.0e} rows, {os.cpu_count()} cores",
             "",
             f"{rounds} rounds of {steps} learning steps each (act, env step, add, update, refresh), the six "
             "cases taking turns; busy: a second process spins on one core meanwhile; flipping: it spins and "
             f"sleeps by turns, {FLIP:g} s each. steps/s from the median "
             f"round; auto tries 1 and {runs['auto'].chooser.most} threads (it ended on {chosen}):",
             "",
             "| machine | threads | steps/s | x --threads 1 | each round's steps/s |",
             "|---|---|---:|---:|---|"]
    lines += [f"| {load} | {name} | {rate[load, name]:.1f} | {rate[load, name] / rate[load, '--threads 1']:.3f} | "
              + ", ".join(f"{steps / t:.1f}" for t in seconds[load, name]) + " |" for load, name in seconds]
    print("\n" + "\n".join(lines), flush=True)
    return lines


def plot_overhead(curves, path):
    """The replay side's share of the MASAC update against buffer rows, a panel per agent count
    (curves: {agents: {strategy: [(rows, share)]}}); every measured size has its tick, and one legend
    below the panels serves both."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import report
    fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 4.4), sharey=True, squeeze=False)
    for ax, (agents, by_strategy) in zip(axes[0], curves.items()):
        sizes = sorted({x for points in by_strategy.values() for x, _ in points})
        for strategy, points in by_strategy.items():
            if points:
                x, y = zip(*points)
                ax.plot(x, 100 * np.array(y), marker="o", label=strategy, color=report.colour(strategy, STRATEGIES))
        ax.set(xscale="log", xlabel="buffer rows", title=f"Simple Spread, {agents} agents")
        ax.set_xticks(sizes, [f"{x:.0e}".replace("e+0", "e") for x in sizes])
        ax.minorticks_off()
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("replay side / MASAC update (%)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def overhead_curves(markdown):
    """plot_overhead's curves from the first table of a cost.md (its percentages), so that the figure
    can be drawn again from the committed numbers without timing anything."""
    lines = [l for l in markdown.splitlines() if l.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    curves = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) != len(header) or not cells[0].isdigit():
            break  # the end of the first table
        by_strategy = curves.setdefault(int(cells[0]), {s: [] for s in STRATEGIES})
        for s in STRATEGIES:
            share = cells[header.index(s)].partition("(")[2].partition(" %")[0]
            if share:
                by_strategy[s].append((float(cells[1]), float(share) / 100))
    return curves


def bench_cost(quick, out):
    """Section IV.C of the paper, measured; writes out/cost.md and out/cost.png when out is given."""
    hidden = 64 if quick else 256
    torch.set_num_threads(1)
    overhead, curves, update_s = bench_overhead([10_000] if quick else [10_000, 100_000, 1_000_000, 5_000_000],
                                                [3] if quick else [3, 6], 32 if quick else 208, hidden)
    default = tuple(run.build_parser().get_default(k) for k in ("refresh_rows", "refresh_every"))
    settings = [(0, 1), default, ("all", 1)] if quick else \
        [(0, 1), (16, 1), (32, 1), default, (64, 1), (64, 16), (256, 1), (1024, 1), ("all", 1)]
    refresh = bench_refresh(10_000 if quick else 100_000, settings, 200 if quick else 4000,
                            32 if quick else 64, hidden, update_s[3])
    end_to_end = bench_end_to_end(10_000 if quick else 1_000_000, 20 if quick else 150, 2 if quick else 3, hidden)
    flat = bench_flat([10_000] if quick else [10_000, 100_000, 1_000_000], 50 if quick else 2000)
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "cost.md"), "w") as f:
            f.write("# What PC-PER costs (`python bench.py`)\n\nOne run on this project's 2-core machine; "
                    "compare figures only within it.\n\n")
            f.write("\n".join(overhead + [""] + refresh + [""] + end_to_end + [""] + flat + [""] + bench_fidelity())
                    + "\n")
        plot_overhead(curves, os.path.join(out, "cost.png"))
        print(f"wrote {out}/cost.md and {out}/cost.png")


# --- the window's fidelity, from measured runs --------------------------------------------------

FIDELITY_RUNS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "window_checks", "runs")


def bench_fidelity(runs_dir=FIDELITY_RUNS):
    """The consistency window's Definition-1 violation rate under each drift refresh, read from the
    quantile-controller training runs under runs_dir (nothing is timed). Returns markdown lines."""
    runs = sorted((r for r in report.load_runs(runs_dir) if "quantile" in r["replay"]),
                  key=lambda r: r["replay"])
    lines = ["## Window fidelity: the drift refresh",
             "",
             "From the training runs in `results/window_checks/runs/` (their commands are in "
             "`results/README.md`), learning rows only: `window_violation` is the fraction of replayed rows "
             "whose drift against the policy at replay time exceeds the ζ_eff they were sampled under; "
             "`drift_lag` is the median of cached over fresh drift on the batch (1: the cache is current).",
             "",
             "| run | refresh | steps | learning rows | window fraction (mean) | window_violation mean | max "
             "| drift_lag (median of rows) |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in runs:
        rows = [x for x in r["rows"] if int(x["step"]) > r["learning_starts"] and x.get("window_violation")]
        if not rows:
            continue
        column = lambda name: np.array([float(x[name]) for x in rows])
        refresh = "round-robin sweep only" if r["replay"].endswith("round-robin refresh") else "ages 1, 2, 4, ... + sweep"
        lines.append(f"| {r['replay']}, seed {r['seed']} | {refresh} | {r['reached']} | {len(rows)} "
                     f"| {column('window_frac').mean():.3f} | {column('window_violation').mean():.3f} "
                     f"| {column('window_violation').max():.3f} | {np.median(column('drift_lag')):.3f} |")
    if len(lines) == 6:
        lines.append(f"| no quantile runs with fidelity columns under {runs_dir} | | | | | | | |")
    return lines


def bench_eval_share(runs_dir, without_dir, warmup_rows=4):
    """The evaluation's share of a run's wall time, read from timing.csv (nothing timed here): the
    warm-up rows (no updates) of finished runs in runs_dir, each holding one evaluation, against the
    warm-up rows of runs in without_dir that evaluated at none of them, both made two at a time; a
    run of runs_dir has a row per evaluation (Spread's defaults)."""
    def rows(d):
        with open(os.path.join(d, "timing.csv")) as f:
            return [(int(step), float(seconds)) for step, seconds, _ in (line.split(",") for line in f.readlines()[1:])]
    def finished(d):
        config = training.read_config(os.path.join(d, "config.json"))
        return rows(d) and rows(d)[-1][0] == config["steps"]
    runs = [os.path.join(runs_dir, d) for d in sorted(os.listdir(runs_dir)) if "__" in d]
    runs = [d for d in runs if os.path.isfile(os.path.join(d, "timing.csv")) and finished(d)]
    base = [os.path.join(without_dir, d) for d in sorted(os.listdir(without_dir)) if "__" in d]
    with_eval = [t for d in runs for _, t in rows(d)[:warmup_rows]]
    without = [t for d in base for _, t in rows(d)[:warmup_rows]]
    one = float(np.median(with_eval) - np.median(without))
    run_s = float(np.median([sum(t for _, t in rows(d)) for d in runs]))
    evals = len(rows(runs[0]))
    line = (f"{len(runs)} finished runs in {runs_dir}: a warm-up row takes {np.median(with_eval):.2f} s with an "
            f"evaluation and {np.median(without):.2f} s without ({without_dir}), so one evaluation {one:.2f} s; a run "
            f"{run_s:.0f} s, its {evals} evaluations {evals * one:.0f} s = {100 * evals * one / run_s:.1f} % of it")
    print(line)
    return line


def write_section(path, lines):
    """Replace the section of the markdown file at path that starts with lines[0] (up to the next
    '## ' heading) by lines, or append it."""
    text = open(path).read().split("\n") if os.path.isfile(path) else []
    start = text.index(lines[0]) if lines[0] in text else len(text)
    end = next((i for i in range(start + 1, len(text)) if text[i].startswith("## ")), len(text))
    body = text[:start] + lines + ([""] + text[end:] if end < len(text) else [""])
    with open(path, "w") as f:
        f.write("\n".join(body))


# --- checkpoints -----------------------------------------------------------------------------------

def bench_checkpoint(sizes, capacity, repeats):
    """run.py's checkpoint of a pcper run (checkpoint.pt and buffer-<step>.npz) whose buffer has
    `capacity` rows of room and holds `rows`: the files' sizes, and the seconds to write and to read
    them (medians over `repeats`)."""
    import tempfile
    lines = ["## Checkpoints", "",
             f"run.py's checkpoint of a Simple Spread `pcper` run, paper settings, buffer capacity {capacity:.0e}:",
             "", "| rows stored | buffer file | checkpoint.pt | write | read |", "|---:|---:|---:|---:|---:|"]
    parser = run.build_parser()
    for rows in sizes:
        args = parser.parse_args(["--buffer-size", str(capacity), "--no-progress"])
        args.replay = args.replay[0]
        run.check_args(parser, args)
        with tempfile.TemporaryDirectory() as folder:
            r = training.Run(args, folder)
            fill(r.buffer, rows=rows)
            writes, reads = [], []
            for _ in range(repeats):
                start = time.perf_counter()
                r.save()
                writes.append(time.perf_counter() - start)
                start = time.perf_counter()
                r.load()
                reads.append(time.perf_counter() - start)
            sizes_mb = [os.path.getsize(os.path.join(folder, name)) / 1e6 for name in ("buffer-0.npz", "checkpoint.pt")]
        lines.append(f"| {rows:.0e} | {sizes_mb[0]:.1f} MB | {sizes_mb[1]:.1f} MB | {np.median(writes):.2f} s "
                     f"| {np.median(reads):.2f} s |")
        del r
    print("\n" + "\n".join(lines), flush=True)
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes and few iterations (smoke run)")
    parser.add_argument("--iters", type=int, default=3000, help="timed iterations per replay case")
    parser.add_argument("--out", default=None, help="also write cost.md and cost.png to this folder (default: print "
                        "only); an existing cost.md there is kept unless --overwrite")
    parser.add_argument("--overwrite", action="store_true", help="replace (or, with --only fidelity, update) the "
                        "cost.md in --out")
    parser.add_argument("--baseline", metavar="PCPER_PY", default=None,
                        help="with --only one-agent: also time this other copy of pcper.py (say, an older checkout's) "
                        "as a case, and this pcper step's ratio to it; 'general': this pcper.py with its one-row "
                        "paths off")
    parser.add_argument("--only", choices=["replay", "masac", "cost", "share", "flat", "fidelity", "checkpoint",
                                           "threads", "one-agent", "eval-share", "cost-figure"],
                        default=None,
                        help="run one section")
    args = parser.parse_args()
    if args.baseline is not None and args.only != "one-agent":
        parser.error("--baseline needs --only one-agent")
    baseline = None
    if args.baseline is not None:
        try:
            baseline = general_pcper() if args.baseline == "general" else load_pcper(args.baseline)
        except Exception as e:  # a missing file, or one that is not a pcper.py
            parser.error(f"--baseline {args.baseline} does not load as a pcper.py ({type(e).__name__}: {e})")
    out = args.out
    writes = args.only in (None, "cost", "fidelity")
    if out and writes and os.path.exists(os.path.join(out, "cost.md")) and not args.overwrite:
        parser.exit(2, f"bench.py: error: --out {out} holds a cost.md already (it may be a committed result): "
                       "give another --out, or --overwrite\n")
    if args.only in (None, "replay"):
        bench_replay(*(([10_000], 200) if args.quick else ([100_000, 1_000_000], args.iters)))
    if args.only in (None, "masac"):
        bench_masac(*((5, 64) if args.quick else (100, 256)))
    if args.only in (None, "cost"):
        bench_cost(args.quick, out)
    if args.only == "share":  # the first table of cost at 1e6 rows and 3 agents, the strategies taking turns
        torch.set_num_threads(1)
        bench_share(*((10_000, 32, 2, 64) if args.quick else (1_000_000, 1200, 6, 256)))
    if args.only == "flat":  # also part of cost
        bench_flat([10_000] if args.quick else [10_000, 100_000, 1_000_000], 50 if args.quick else 2000)
    if args.only == "fidelity":  # also part of cost; read from runs, nothing timed
        lines = bench_fidelity()
        print("\n".join(lines))
        if out:
            write_section(os.path.join(out, "cost.md"), lines)
            print(f"updated that section of {out}/cost.md")
    if args.only == "cost-figure":  # cost.png again from --out's cost.md; nothing timed
        if not out or not os.path.isfile(os.path.join(out, "cost.md")):
            parser.exit(2, "bench.py: error: --only cost-figure needs --out naming a folder that holds a cost.md\n")
        with open(os.path.join(out, "cost.md")) as f:
            plot_overhead(overhead_curves(f.read()), os.path.join(out, "cost.png"))
        print(f"drew {out}/cost.png from {out}/cost.md")
    if args.only == "eval-share":  # read from runs, nothing timed
        bench_eval_share("results/spread_confirm/runs", "results/eval_noise/runs")
    if args.only in (None, "one-agent"):
        bench_one_agent(*((2_000, 2, 2) if args.quick else (100_000, 12, 7)), baseline=baseline)
    if args.only in (None, "threads"):
        bench_threads(*((2_000, 20, 2, 64) if args.quick else (10_000, 1000, 3, 256)))
    if args.only in (None, "checkpoint"):
        bench_checkpoint(*(([100, 10_000], 100_000, 1) if args.quick else ([100, 100_000, 1_000_000], 5_000_000, 3)))


if __name__ == "__main__":
    main()
