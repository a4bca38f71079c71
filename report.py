"""Table I, Fig. 2, Fig. 3 and PC-PER's diagnostics from measured runs.

    python report.py RUNS_DIR --out DIR        # or: python run.py report RUNS_DIR --out DIR

Reads every run folder (config.json and progress.csv) under RUNS_DIR, at any depth, and writes
table.md, curves.png, ablation.png and diagnostics.png (one of each per task, with the task's name
as a suffix, when RUNS_DIR holds several).
"""

import argparse
import csv
import json
import os
import sys

import numpy as np

from pcper import STRATEGIES

# Table I of the paper (MASAC base; mean ± std over seeds)
PAPER = {
    "pusher": {"pcper": "-30.4 ± 5.5", "refer": "-34.9 ± 6.1", "is": "-35.6 ± 6", "uniform": "43 ± 9.1 (sign missing)"},
    "halfcheetah": {"pcper": "4900 ± 711", "refer": "4200 ± 809", "is": "3600 ± 721", "uniform": "2750 ± 783"},
    "hopper": {"pcper": "882 ± 130", "refer": "742 ± 300", "is": "695 ± 200", "uniform": "390 ± 250"},
    "spread": {"pcper": "-8.4 ± 2.1", "refer": "-10.1 ± 2.4", "is": "-12.3 ± 2.3", "uniform": "-14.4 ± 4"},
    "multiwalker": {"pcper": "221 ± 16", "refer": "205 ± 40", "is": "201 ± 43", "uniform": "168 ± 51"},
}
# the paper does not say how it aggregates returns over agents; these are the ones its figures fit
# (the README's "Departures")
AGGREGATION = {"spread": "mean", "multiwalker": "sum", "halfcheetah": "mean", "hopper": "mean", "pusher": "mean"}
BASELINES = ("uniform", "is", "refer")  # what PC-PER is compared with in Table I
LAST_EVALS = 5  # "final" return: the mean of each run's last 5 evaluations after learning starts


def load_runs(runs_dir):
    """Every run folder under runs_dir (any depth) with config.json and progress.csv."""
    runs = []
    for root, _, files in sorted(os.walk(runs_dir)):
        if "config.json" not in files or "progress.csv" not in files:
            continue
        with open(os.path.join(root, "config.json")) as f:
            config = json.load(f)
        with open(os.path.join(root, "progress.csv"), newline="") as f:
            rows = list(csv.DictReader(f))
        runs.append(dict(dir=root, env=config["env"], replay=config["replay"], seed=config["seed"],
                         steps=config["steps"], learning_starts=config.get("learning_starts", 0), rows=rows))
    return runs


def evaluations(run, aggregation):
    """The run's evaluations: steps (k,) and returns (k,), one per distinct eval_step."""
    seen = {}
    for r in run["rows"]:
        if r["eval_step"]:
            seen[int(r["eval_step"])] = float(r[f"eval_return_{aggregation}"])
    steps = sorted(seen)
    return np.array(steps), np.array([seen[s] for s in steps])


def final_return(run, aggregation, last=LAST_EVALS):
    """The mean of the run's last `last` evaluations among those after learning started."""
    steps, returns = evaluations(run, aggregation)
    returns = returns[steps > run["learning_starts"]][-last:]
    return float(returns.mean()) if len(returns) else float("nan")


def improvement(ours, best):
    """Relative improvement of ours over best, as a fraction of |best| (positive: ours is higher)."""
    return (ours - best) / abs(best)


def bootstrap_interval(a, b, resamples=10_000, level=0.95, seed=0):
    """Percentile bootstrap interval of mean(a) - mean(b), resampling each group with replacement."""
    rng = np.random.default_rng(seed)
    a, b = np.asarray(a, float), np.asarray(b, float)
    diffs = (rng.choice(a, (resamples, len(a))).mean(1) - rng.choice(b, (resamples, len(b))).mean(1))
    return tuple(np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2]))


def summarize(runs):
    """{env: {replay: final returns of its seeds}}, with the env's aggregation over agents."""
    table = {}
    for run in runs:
        table.setdefault(run["env"], {}).setdefault(run["replay"], []).append(
            final_return(run, AGGREGATION[run["env"]]))
    return table


def table_markdown(runs):
    """Table I's layout from measured runs, with the paper's figures and PC-PER's improvement."""
    table = summarize(runs)
    strategies = [s for s in STRATEGIES if any(s in t for t in table.values())]
    budgets = {env: sorted({r["steps"] for r in runs if r["env"] == env}) for env in table}
    averaged = sorted({min(LAST_EVALS, int((evaluations(r, "mean")[0] > r["learning_starts"]).sum())) for r in runs})
    lines = [f"Final evaluation return: per run, the mean of its last {LAST_EVALS} evaluations of the "
             f"deterministic policy after learning starts (fewer where a run has fewer; here "
             f"{'/'.join(map(str, averaged))}); then "
             "mean ± std over seeds (n seeds; no std for n = 1). Aggregation over agents: the mean "
             "for spread and the MaMuJoCo tasks, the sum for multiwalker (see the README's Departures).", "",
             "| task | budget | agents | " + " | ".join(strategies) + " |",
             "|---|---|---|" + "---|" * len(strategies)]
    gains = []
    for env, by_replay in table.items():
        cells = []
        for s in strategies:
            v = np.array(by_replay.get(s, []))
            if len(v) > 1:
                cell = f"{v.mean():.2f} ± {v.std(ddof=1):.2f} (n={len(v)})"
            else:
                cell = f"{v[0]:.2f} (n=1)" if len(v) else "–"
            if s in PAPER.get(env, {}):
                cell += f"<br>paper: {PAPER[env][s]}"
            cells.append(cell)
        lines.append(f"| {env} | {'/'.join(str(b) for b in budgets[env])} | {AGGREGATION[env]} | " + " | ".join(cells) + " |")
    lines += ["", "PC-PER against the strongest baseline (uniform, IS, ReF-ER) per task; the interval is a 95% "
              "percentile bootstrap of the difference of means over seeds:", ""]
    for env, by_replay in table.items():
        present = [b for b in BASELINES if by_replay.get(b)]
        if "pcper" not in by_replay or not present:
            lines.append(f"- {env}: no comparison (it needs pcper and at least one of {', '.join(BASELINES)})")
            continue
        best = max(present, key=lambda b: np.mean(by_replay[b]))
        ours, theirs = np.mean(by_replay["pcper"]), np.mean(by_replay[best])
        gain = improvement(ours, theirs)
        gains.append(gain)
        if min(len(by_replay["pcper"]), len(by_replay[best])) < 2:
            note = "one seed on a side: no interval, so no evidence either way"
        else:
            low, high = bootstrap_interval(by_replay["pcper"], by_replay[best])
            verdict = "a clear difference" if low > 0 or high < 0 else "within noise"
            note = f"95% interval [{low:+.2f}, {high:+.2f}]: {verdict}"
        lines.append(f"- {env}: PC-PER {ours:.2f} vs {best} {theirs:.2f}: {100 * gain:+.1f}% "
                     f"(difference {ours - theirs:+.2f}, {note})")
    if gains:
        lines.append(f"- average improvement over the strongest baseline: {100 * np.mean(gains):+.1f}% "
                     "(the paper reports +14.6%)")
    return "\n".join(lines) + "\n"


def plot_curves(runs, env, strategies, path, title):
    """Evaluation return against steps: the mean over seeds and a ±std band, one colour per strategy."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    aggregation = AGGREGATION[env]
    for s in strategies:
        curves = [evaluations(r, aggregation) for r in runs if r["env"] == env and r["replay"] == s]
        curves = [c for c in curves if len(c[0])]
        if not curves:
            continue
        k = min(len(c[0]) for c in curves)  # the steps every seed reached
        steps, returns = curves[0][0][:k], np.array([c[1][:k] for c in curves])
        mean, std = returns.mean(0), returns.std(0)
        color = f"C{list(STRATEGIES).index(s)}"  # a strategy keeps its colour in Fig. 2 and Fig. 3
        ax.plot(steps, mean, label=f"{s} (n={len(curves)})", color=color)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=color)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"evaluation return ({aggregation} over agents)")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_diagnostics(runs, env, path):
    """PC-PER's controller over training: zeta and zeta_eff, window fraction, median drift, replay age."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    panels = [("zeta", "ζ and ζ_eff", True), ("window_frac", "window fraction", False),
              ("median_drift", "median cached drift", True), ("replay_age", "replay age (steps)", False)]
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    for ax, (column, label, log) in zip(axes.flat, panels):
        for run in (r for r in runs if r["env"] == env and r["replay"] == "pcper"):
            rows = [r for r in run["rows"] if r[column]]
            steps = [int(r["step"]) for r in rows]
            line, = ax.plot(steps, [float(r[column]) for r in rows], label=f"seed {run['seed']}")
            if column == "zeta":
                ax.plot(steps, [float(r["zeta_eff"]) for r in rows], ls="--", color=line.get_color())
        ax.set_ylabel(label + (" (log)" if log else ""))
        if log:
            ax.set_yscale("log")
        if column == "window_frac":
            ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("environment steps")
    axes[0, 0].legend(fontsize=8, title="solid ζ, dashed ζ_eff", title_fontsize=8)
    fig.suptitle(f"PC-PER's controller on {env}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(runs_dir, out):
    """Write table.md and, per task, curves, ablation and diagnostics PNGs from the runs in runs_dir."""
    runs = load_runs(runs_dir)
    if not runs:
        raise SystemExit(f"report: no runs (config.json + progress.csv) under {runs_dir}")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(table_markdown(runs))
    envs = sorted({r["env"] for r in runs})
    for env in envs:
        suffix = "" if len(envs) == 1 else f"_{env}"
        plot_curves(runs, env, list(STRATEGIES), os.path.join(out, f"curves{suffix}.png"),
                    f"{env}: evaluation return (Fig. 2)")
        plot_curves(runs, env, ["pcper", "pc", "per", "uniform"], os.path.join(out, f"ablation{suffix}.png"),
                    f"{env}: ablation (Fig. 3)")
        if any(r["replay"] == "pcper" and r["env"] == env for r in runs):
            plot_diagnostics(runs, env, os.path.join(out, f"diagnostics{suffix}.png"))
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog="run.py report", description=__doc__.split("\n")[0])
    p.error = lambda message: p.exit(2, f"{p.prog}: error: {message}\n")  # one line, no usage dump
    p.add_argument("runs_dir", help="a folder of run folders (searched recursively)")
    p.add_argument("--out", default=None, help="where to write (default: RUNS_DIR/report)")
    a = p.parse_args(argv)
    if not os.path.isdir(a.runs_dir):
        p.error(f"{a.runs_dir}: not a folder")
    out = write_report(a.runs_dir, a.out or os.path.join(a.runs_dir, "report"))
    print(f"report written to {out}", file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
