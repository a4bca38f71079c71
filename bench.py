"""Replay-side cost of PC-PER: median microseconds per learner iteration, against uniform sampling.

    python bench.py            # buffers of 1e5 and 1e6 Simple Spread-shaped rows
    python bench.py --quick    # 1e4 rows, few iterations: a smoke run

One `pcper` (or `per`) iteration is what a learner pays per update: the controller step,
sample(128), and update(idx, td_error, psi_new) (update_priorities and update_drift in one call) on
the 128 sampled rows. `uniform` is sample(128) alone.
"""

import argparse
import time

import numpy as np

from pcper import ReplayBuffer

AGENTS, OBS, ACT, STATE, BATCH = 3, 18, 5, 54, 128


def filled_buffer(strategy, rows, seed=0):
    """A full buffer whose rows carry drift spread over several orders of magnitude."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer([OBS] * AGENTS, [ACT] * AGENTS, STATE, rows, strategy=strategy, seed=seed)
    chunk = min(rows, 100_000)
    for start in range(0, rows, chunk):
        n = min(chunk, rows - start)
        f = lambda *shape: rng.standard_normal((n, *shape), dtype=np.float32)
        psi = [dict(mean=f(ACT), log_std=f(ACT) * 0.1 - 1, u=f(ACT)) for _ in range(AGENTS)]
        buf.add([f(OBS) for _ in range(AGENTS)], [np.tanh(f(ACT)) for _ in range(AGENTS)], f(AGENTS),
                [f(OBS) for _ in range(AGENTS)], f(STATE), f(STATE), np.zeros(n, bool), psi)
        # the current policy's mean moved by a log-uniform amount per row: drift from 1e-5 to 10
        scale = 10 ** rng.uniform(-3, 0.5, (n, 1)).astype(np.float32)
        idx = np.arange(start, start + n)
        buf.update_drift(idx, [dict(mean=p["mean"] + scale * f(ACT) * 0.4, log_std=p["log_std"]) for p in psi])
    buf.update_priorities(np.arange(rows), rng.exponential(1.0, rows))
    return buf


def time_loop(buf, iters, full):
    """Median seconds of one iteration, and of its phases (full: controller + sample + update)."""
    rng = np.random.default_rng(1)
    td = rng.exponential(1.0, (16, BATCH))
    noise = rng.standard_normal((16, AGENTS, BATCH, ACT)).astype(np.float32) * 0.05
    phases = {"controller": [], "sample": [], "update": [], "total": []}
    for t in range(iters):
        start = time.perf_counter()
        if full:
            buf.update_radius()
        sampled = time.perf_counter()
        batch = buf.sample(BATCH)
        updated = time.perf_counter()
        if full:  # update_priorities and update_drift in one call, as a learner makes it
            psi_new = [dict(mean=p["mean"] + noise[t % 16, i], log_std=p["log_std"]) for i, p in enumerate(batch.psi)]
            updated = time.perf_counter()
            buf.update(batch.idx, td_error=td[t % 16], psi_new=psi_new)
        end = time.perf_counter()
        for name, seconds in zip(phases, (sampled - start, updated - sampled, end - updated, end - start)):
            phases[name].append(seconds)
    return {name: float(np.median(v)) for name, v in phases.items()}


def buf_gb(rows):
    """The raw float32 payload of a Simple Spread row, times rows, in GB."""
    width = 2 * AGENTS * OBS + AGENTS * ACT + AGENTS + 2 * STATE + 1 + 3 * AGENTS * ACT
    return rows * width * 4 / 1e9


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="1e4 rows, 200 iterations (smoke run)")
    parser.add_argument("--iters", type=int, default=3000, help="timed iterations per case")
    args = parser.parse_args()
    sizes, iters = ([10_000], 200) if args.quick else ([100_000, 1_000_000], args.iters)
    print(f"{'rows':>9} {'case':<28} {'median us':>10} {'x uniform':>10}")
    for rows in sizes:
        results = {}
        for strategy, full in (("uniform", False), ("per", True), ("pcper", True)):
            buf = filled_buffer(strategy, rows)
            time_loop(buf, iters // 10, full)  # warm caches and let zeta settle
            results[strategy] = time_loop(buf, iters, full)
            if strategy == "pcper":
                s = buf.stats()
                memory = buf.nbytes() / buf.record.nbytes
            del buf
        for strategy, label in (("uniform", "uniform sample(128)"), ("per", "per iteration"),
                                ("pcper", "pcper iteration")):
            total = results[strategy]["total"]
            print(f"{rows:>9} {label:<28} {total * 1e6:>10.1f} {total / results['uniform']['total']:>10.2f}")
        parts = ", ".join(f"{k} {results['pcper'][k] * 1e6:.0f}" for k in ("controller", "sample", "update"))
        print(f"{rows:>9} pcper phases (median us): {parts}")
        print(f"{rows:>9} pcper: zeta={s['zeta']:.3g} window={s['window_frac']:.2f} "
              f"memory={memory:.3f}x the float32 payload ({buf_gb(rows):.2f} GB)")

if __name__ == "__main__":
    main()
