"""The study commands of `python run.py report`, each testing or describing one question on measured
runs (report.py holds the paper's outputs: Table I and the figures):

    python run.py report noise EVAL.json ... --seeds-from RUNS_DIR --out FILE.md   # an evaluation's noise
    python run.py report confirm RUNS_DIR --ours NAME --primary NAME --out FILE.md  # a pre-registered test
    python run.py report long RUNS_DIR --ours NAME --other NAME --budgets ... --out FILE.md
    python run.py report curves RUNS_DIR ... --configurations ... --budgets ... --out FILE.md
    python run.py report coordinate RUNS_DIR --control NAME --out FILE.md          # Simple Spread's rule

Each reads run folders as report.py does, refuses what cannot make its answer in one line (exit
status 2), and writes a markdown file with a figure beside it where it draws one.
"""

import argparse
import csv
import json
import math
import os
import sys

import numpy as np

from report import (AGGREGATION, FINAL_FRACTION, REFERENCE_DIR, cells, code_note, colour, draw_curve, draw_references,
                    evaluations, finals, load_runs, parse_once, random_reference, scripted_references, shared_learner,
                    shown, writable_file, write_atomically)
from stats import (LEVEL, block_means, detectable, holm_levels, plateau_step, share_interval, shared_episodes_se, verdict,
                   welch, welch_power)


# --- the measurement's own noise: python run.py report noise EVAL.json ... --seeds-from RUNS_DIR ----

def pooled_seed_sd(table):
    """The seed-to-seed SD of final returns, pooled over every cell of {replay: {seed: ...}} with at
    least two seeds (each cell's variance about its own mean), and its degrees of freedom."""
    spreads = [(len(x) - 1, x.var(ddof=1)) for x in (finals(c) for c in table.values()) if len(x) > 1]
    dof = sum(d for d, _ in spreads)
    return (float(np.sqrt(sum(d * v for d, v in spreads) / dof)) if dof else float("nan")), dof


def markdown_file(text):
    """An argparse type: a .md file whose folder can be written (writable_file)."""
    if not text.endswith(".md"):
        raise argparse.ArgumentTypeError(f"must name a .md file (the table; a figure goes beside it); got {text}")
    return writable_file(text)


def subcommand_parser(name, description, runs=False):
    """`run.py report NAME`'s parser: a bad argument is one line and exit status 2, no usage dump;
    with runs, its first argument is the study's folder of runs."""
    p = argparse.ArgumentParser(prog=f"run.py report {name}", description=description)
    p.error = lambda message: p.exit(2, f"{p.prog}: error: {message}\n")
    if runs:
        p.add_argument("runs_dir", metavar="RUNS_DIR", help="the study's run folders")
    return p


def noise_markdown(evaluations, runs_dir, block=10):
    """A table of each evaluation's noise (from `python run.py evaluate --out`) beside the seed SD of
    the final returns of the runs in runs_dir, for the evaluation's task and aggregation."""
    table, _, _ = cells(load_runs(runs_dir))
    lines = [f"Evaluation noise against the seed-to-seed SD of final returns in `{runs_dir}`.", "",
             f"| run | step | episodes | eval seed | mean | per-episode std | s.e. of a {block}-episode mean | "
             f"std of disjoint {block}-episode means | seed SD (pooled, dof) | share of seed variance [95 %] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for e in evaluations:
        aggregation = AGGREGATION[e["env"]]
        r = e[aggregation]
        budgets = {b: c for (env, b), c in table.items() if env == e["env"]}
        sd, dof = pooled_seed_sd(budgets[max(budgets)]) if budgets else (float("nan"), 0)
        blocks = block_means(np.array(r["returns"]), block)
        se = r["std"] / np.sqrt(block)
        lines.append(f"| `{os.path.basename(e['run_dir'].rstrip('/'))}` | {e['step']} | {e['episodes']} | {e['seed']} | "
                     f"{r['mean']:.2f} | {r['std']:.2f} | {se:.2f} | {blocks.std(ddof=1):.2f} ({len(blocks)} blocks, "
                     f"{blocks.min():.1f} to {blocks.max():.1f}) | {sd:.2f} ({dof}) | {share_text(se ** 2 / sd ** 2, dof)} |")
    lines += ["", f"Returns are the {', '.join(sorted({AGGREGATION[e['env']] for e in evaluations}))} over agents. "
              f"The s.e. of a {block}-episode mean is the per-episode std over sqrt({block}) (episodes independent); the "
              "std of the evaluation's disjoint blocks beside it is the same quantity measured. The share is the "
              "first squared over the pooled seed variance of final returns, with the 95 % interval that the pooled "
              "variance's chi-square distribution (its dof) gives. A variance component cannot exceed 1; a share "
              "near 1, or an interval that holds 1, is consistent with nearly all of the seed spread being "
              "evaluation noise."]
    lines += shared_episode_lines(evaluations, runs_dir)
    return "\n".join(lines) + "\n"


def share_text(share, dof):
    """A variance share over a pooled variance of dof degrees of freedom, with its 95 % interval."""
    if not dof:
        return "nan"
    low, high = share_interval(share, dof)
    return f"{share:.3g} [{low:.3g}, {high:.3g}]"


def shared_episode_lines(files, runs_dir):
    """Where the study's final returns average several evaluations, which replay the same episodes
    (common random numbers over time): their within-run SD, the correlation it implies and a final
    return's evaluation s.e. (stats.shared_episodes_se), per evaluation file. None otherwise."""
    finals_ = [r for r in load_runs(runs_dir) if not r["damaged"] and r["reached"] >= r["steps"]]
    within, counts = [], set()
    for run in finals_:
        steps, returns = evaluations(run, AGGREGATION[run["env"]])
        late = returns[steps >= (1 - FINAL_FRACTION) * run["reached"]]
        counts.add(len(late))
        if len(late) > 1:
            within.append(late.var(ddof=1))
    episodes = study_episodes(finals_)
    if not within or len(counts) != 1 or episodes is None:
        return []
    (k,), s_w = counts, float(np.sqrt(np.mean(within)))
    lines = ["", f"The study's final returns average k = {k} evaluations of the same episodes (the evaluation episodes "
             f"are fixed: common random numbers over time). Their within-run SD, RMS over its {len(within)} runs, is "
             f"{s_w:.3f}. With an evaluation's per-episode std sigma over E episodes, the correlation of one episode's "
             "return across the k evaluations is rho = 1 - E s_w^2 / sigma^2, and a final return's evaluation s.e. "
             "sigma sqrt((1 + (k - 1) rho) / (k E)) (sigma / sqrt(k E) if they were independent):", "",
             "| run | sigma | E | rho | s.e. of a final return | if independent |", "|---|---:|---:|---:|---:|---:|"]
    for e in files:
        sigma = e[AGGREGATION[e["env"]]]["std"]
        rho, se = shared_episodes_se(sigma, episodes, k, s_w)
        lines.append(f"| `{os.path.basename(e['run_dir'].rstrip('/'))}` | {sigma:.2f} | {episodes} | {rho:.2f} | {se:.2f} | "
                     f"{sigma / np.sqrt(k * episodes):.2f} |")
    return lines


def study_episodes(runs):
    """The evaluation episodes every one of a study's runs used (config.json's eval_episodes), or
    None if they differ or are not recorded."""
    found = set()
    for r in runs:
        with open(os.path.join(r["dir"], "config.json")) as f:
            found.add(json.load(f).get("eval_episodes"))
    return found.pop() if len(found) == 1 else None


def write_text(path, text):
    """Write a subcommand's --out file, making its folder first."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomically(path, lambda f: f.write(text))


def noise_main(argv):
    p = subcommand_parser("noise", "How noisy an evaluation is, against the seed-to-seed SD of a study.")
    p.add_argument("evaluations", nargs="+", metavar="EVAL.json", help="files from python run.py evaluate --out")
    p.add_argument("--seeds-from", required=True, metavar="RUNS_DIR", help="the study whose seed SD to compare with")
    p.add_argument("--block", type=int, default=10, help="episodes in one evaluation of the study (default: 10)")
    p.add_argument("--out", required=True, type=markdown_file, metavar="FILE.md", help="a new file for the table")
    a = parse_once(p, argv)
    if os.path.exists(a.out):
        p.error(f"--out {a.out} exists already; name a new file")
    if not os.path.isdir(a.seeds_from):
        p.error(f"--seeds-from {a.seeds_from}: not a folder")
    if a.block < 2:
        p.error(f"--block must be >= 2; got {a.block}")
    evaluations = []
    for path in a.evaluations:
        try:
            with open(path) as f:
                e = json.load(f)
            if not isinstance(e, dict) or not {"env", "run_dir", "step", "episodes", "seed"} <= set(e) \
                    or not {"mean", "std", "returns"} <= set(e.get(AGGREGATION.get(e["env"], ""), {})):
                raise ValueError("not a file from python run.py evaluate --out")
        except (OSError, ValueError, TypeError, KeyError) as err:
            p.error(f"EVAL.json {path} cannot be read ({type(err).__name__}: {err})")
        if e["episodes"] < a.block:
            p.error(f"--block {a.block} is more than the {e['episodes']} episodes of {path}")
        evaluations.append(e)
    if len({os.path.realpath(path) for path in a.evaluations}) < len(a.evaluations):
        p.error("EVAL.json: a file is given twice; its episodes would count twice")
    study = [r for r in load_runs(a.seeds_from) if not r["damaged"]]
    if not study:
        p.error(f"--seeds-from {a.seeds_from}: holds no runs (config.json and progress.csv)")
    tasks = {r["env"] for r in study}
    other = sorted({e["env"] for e in evaluations} - tasks)
    if other:
        p.error(f"EVAL.json: evaluations of {', '.join(other)}, but --seeds-from {a.seeds_from} holds runs of "
                f"{', '.join(sorted(tasks))}: compare an evaluation with a study of its own task")
    text = noise_markdown(evaluations, a.seeds_from, a.block)
    write_text(a.out, text)
    print(text, end="")
    return a.out


# --- a pre-registered test: python run.py report confirm RUNS_DIR --ours NAME --primary NAME ... ----

def confirm_markdown(runs, ours, primary, secondary, curve, level=LEVEL, learner=""):
    """The confirmatory test: ours against primary on the final return, Welch alone (H1); then
    ours against each of secondary on the final return and, with curve, ours against primary on
    the curve mean, Holm's step-down correction among those. runs: load_runs' runs of one task
    and budget; learner: the departure from the paper's learner they share (shared_learner)."""
    table, unfinished, _ = cells(runs)
    if len(table) != 1:
        raise ValueError(f"expected the runs of one task and budget; got {sorted(table)}")
    (env, budget), by_replay = next(iter(table.items()))
    missing = [n for n in (ours, primary, *secondary) if n not in by_replay]
    if missing:
        raise ValueError(f"--ours, --primary, --secondary: no finished runs of {missing} (present: {sorted(by_replay)})")
    few = [n for n in (ours, primary, *secondary) if len(by_replay[n]) < 2]
    if few:
        raise ValueError(f"--ours, --primary, --secondary: {few} have fewer than 2 finished seeds; Welch's test needs "
                         "at least 2 a side")
    value = lambda name, key: np.array([s[key] for _, s in sorted(by_replay[name].items())])
    a, b = value(ours, "final"), value(primary, "final")
    p, (low, high) = welch(a, b, level)
    diff = float(a.mean() - b.mean())
    sd = float(np.sqrt(((len(a) - 1) * a.var(ddof=1) + (len(b) - 1) * b.var(ddof=1)) / (len(a) + len(b) - 2)))
    words = verdict(diff, p, level)
    lines = [f"Confirmatory test, {env}, {budget} steps ({AGGREGATION[env]} over agents; final return = the mean of "
             f"the evaluations in the last {100 * FINAL_FRACTION:g} % of the steps)" +
             (f"; every run at {learner}, which the configurations' names leave out" if learner else "") + ".", "",
             "| configuration | seeds | final return, mean ± std | curve mean, mean ± std |", "|---|---:|---:|---:|"]
    for name in (ours, primary, *secondary):
        f, c = value(name, "final"), value(name, "curve")
        lines.append(f"| {name} | {len(f)} | {f.mean():.2f} ± {f.std(ddof=1):.2f} | {c.mean():.2f} ± {c.std(ddof=1):.2f} |")
    lines += ["", f"**H1**, {ours} against {primary}, final return: {diff:+.2f}, Welch 95 % interval "
              f"[{low:+.2f}, {high:+.2f}], p = {p:.4f} (two-sided, alone): {words} (n = {len(a)} vs {len(b)}).",
              f"Power of this design for the difference found ({diff:+.2f}) at the pooled seed SD {sd:.2f}: "
              f"{welch_power(diff, sd, len(a), len(b), level):.2f}; the difference it detects with 80 % power: "
              f"{detectable(sd, len(a), len(b), level):.2f}.", ""]
    tests = [(f"{ours} against {s}, final return", value(ours, "final"), value(s, "final")) for s in secondary]
    if curve:
        tests.append((f"{ours} against {primary}, curve mean", value(ours, "curve"), value(primary, "curve")))
    if not tests:
        return "\n".join(lines) + "\n"
    pvalues = np.array([welch(x, y, level)[0] for _, x, y in tests])
    adjusted, levels = holm_levels(pvalues, level)
    lines.append("Secondary comparisons, Welch's test with Holm's step-down correction among them:")
    for (what, x, y), p_raw, p_holm, lvl in zip(tests, pvalues, adjusted, levels):
        lo, hi = welch(x, y, lvl)[1]
        d = float(x.mean() - y.mean())
        lines.append(f"- {what}: {d:+.2f}, {100 * lvl:.1f} % Welch interval [{lo:+.2f}, {hi:+.2f}], p = {p_raw:.4f} "
                     f"(Holm {p_holm:.4f}): {verdict(d, p_holm, level)} (n = {len(x)} vs {len(y)})")
    if unfinished:
        lines += ["", "Not counted (unfinished or damaged): " + ", ".join(os.path.basename(r["dir"]) for r in unfinished)]
    return "\n".join(lines) + "\n"


def confirm_main(argv):
    p = subcommand_parser("confirm", "A pre-registered comparison: one primary test, alone, then secondary ones "
                                     "under Holm's correction.", runs=True)
    p.add_argument("--ours", required=True, help="the configuration tested, as the table names it")
    p.add_argument("--primary", required=True, help="the configuration of the primary hypothesis")
    p.add_argument("--secondary", action="append", default=[], help="a configuration for a secondary comparison")
    p.add_argument("--curve", action="store_true", help="also compare ours and primary on the curve mean (secondary)")
    p.add_argument("--out", required=True, type=markdown_file, metavar="FILE.md", help="where to write the result")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = parse_once(p, argv)
    if not os.path.isdir(a.runs_dir):
        p.error(f"{a.runs_dir}: not a folder")
    if os.path.exists(a.out) and not a.overwrite:
        p.error(f"--out {a.out} exists already: give another, or --overwrite")
    if a.ours == a.primary or a.ours in a.secondary or a.primary in a.secondary:
        p.error(f"--ours, --primary and --secondary must name different configurations; got --ours {a.ours!r}, "
                f"--primary {a.primary!r}, --secondary {a.secondary}")
    try:
        learner, runs = shared_learner(load_runs(a.runs_dir))
        text = confirm_markdown(runs, a.ours, a.primary, a.secondary, a.curve, learner=learner)
    except ValueError as e:  # runs that do not make the comparison asked for
        p.error(str(e))
    write_text(a.out, text)
    print(text, end="")
    return a.out


# --- report long: where the curves flatten --------------------------------------------------------

def budget_return(run, aggregation, budget, fraction=FINAL_FRACTION):
    """The final return the run would have had with `budget` steps: the mean of its evaluations in
    [(1 - fraction) budget, budget], as final_return takes them; nan if it has none there."""
    return budget_mean(*evaluations(run, aggregation), budget, fraction)


def budget_mean(steps, values, budget, fraction=FINAL_FRACTION):
    """steps, values (k,) of one run's evaluations -> their mean over [(1 - fraction) budget, budget]
    (nan if none lies there)."""
    late = (steps >= (1 - fraction) * budget) & (steps <= budget)
    return float(values[late].mean()) if late.any() else float("nan")


def mean_curve(runs, aggregation):
    """The mean over runs (seeds) of their evaluations at the steps every one of them reached: (steps, values)."""
    curves = [evaluations(r, aggregation) for r in runs]
    k = min(len(c[0]) for c in curves)
    return curves[0][0][:k], np.mean([c[1][:k] for c in curves], axis=0)


def long_markdown(runs, ours, other, budgets, window, rise):
    """Descriptive: each configuration's plateau step (plateau_step on its mean curve) and its
    final return at each budget, and whether ours' order against other at the first budget holds
    at the later ones. runs: load_runs' finished runs of one task."""
    envs = {r["env"] for r in runs}
    if len(envs) != 1:
        raise ValueError(f"expected the runs of one task; got {sorted(envs)}")
    env = envs.pop()
    aggregation = AGGREGATION[env]
    arms = {name: sorted((r for r in runs if r["replay"] == name), key=lambda r: r["seed"]) for name in (ours, other)}
    missing = [n for n, rs in arms.items() if not rs]
    if missing:
        raise ValueError(f"--ours, --other: no finished runs of {missing} "
                         f"(present: {sorted({r['replay'] for r in runs})})")
    seeds = "; ".join(f"{n}, seeds {', '.join(str(r['seed']) for r in rs)}" for n, rs in arms.items())
    lines = [f"Where the curves flatten, {env} ({aggregation} over agents), descriptive: {seeds}.", "",
             f"Plateau step: the first step at which the mean over seeds of the {window} evaluations ending "
             f"there is exceeded by more than {rise:g} by no later mean of {window} consecutive evaluations "
             f"(single evaluations may exceed it; none: fewer than {window} evaluations follow it). Return at a budget B: each seed's mean evaluation in [{1 - FINAL_FRACTION:g} B, B], "
             "mean ± std over seeds.", "",
             "| configuration | plateau step | " + " | ".join(f"return at {kilo(b)}" for b in budgets) + " |",
             "|---|---:|" + "---:|" * len(budgets)]
    at = {}
    for name, rs in arms.items():
        plateau = plateau_step(*mean_curve(rs, aggregation), window, rise)
        at[name] = [np.array([budget_return(r, aggregation, b) for r in rs]) for b in budgets]
        cells = [f"{x.mean():.2f} ± {x.std(ddof=1):.2f}" if len(x) > 1 else f"{x.mean():.2f}" for x in at[name]]
        lines.append(f"| {name} | {'none' if plateau is None else f'{plateau:,}'} | " + " | ".join(cells) + " |")
    diffs = [float(a.mean() - b.mean()) for a, b in zip(at[ours], at[other])]
    n_seeds = min(len(rs) for rs in arms.values())
    order = lambda d: f"{ours} above" if d > 0 else f"{other} above"
    lines += ["", f"{ours} minus {other}: " + "; ".join(f"{kilo(b)} {d:+.2f} ({order(d)})"
                                                         for b, d in zip(budgets, diffs)) + ".",
              f"The order at {kilo(budgets[0])} " + ("holds at every later budget." if all(
                  (d > 0) == (diffs[0] > 0) for d in diffs) else "does not hold at every later budget."),
              f"With {n_seeds} seed{'s' if n_seeds != 1 else ''} a side this describes; it tests nothing."]
    return "\n".join(lines) + "\n"


def plot_long(runs, names, path, window, rise, budgets):
    """Two panels. Left, the whole run: each configuration's mean evaluation curve with random play
    and Simple Spread's scripted references. Right, zoomed to the running means: each
    configuration's {window}-evaluation running mean of its mean curve (thick) with a band of ±1 std
    over its seeds' running means, its plateau step (plateau_step, dashed) and the budgets (grey)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    env = runs[0]["env"]
    aggregation = AGGREGATION[env]
    fig, (whole, zoom) = plt.subplots(1, 2, figsize=(15, 5.2), gridspec_kw=dict(width_ratios=[1, 1.6]))
    low, high = np.inf, -np.inf
    for name in names:
        rs = [r for r in runs if r["replay"] == name]
        color = colour(name, set(names))
        steps, mean = mean_curve(rs, aggregation)
        whole.plot(steps, mean, color=color, linewidth=1.0, label=f"{shown(name)} (n={len(rs)})")
        if len(mean) < window:
            zoom.plot([], [], color=color, linewidth=2.2, label=f"{shown(name)} (n={len(rs)}; fewer than {window} "
                      "evaluations: no running mean)")
            continue
        kernel = np.ones(window) / window
        smooth = np.convolve(mean, kernel, mode="valid")
        seeds = np.array([np.convolve(evaluations(r, aggregation)[1][:len(mean)], kernel, mode="valid") for r in rs])
        spread = seeds.std(axis=0, ddof=1) if len(rs) > 1 else np.zeros_like(smooth)
        zoom.plot(steps[window - 1:], smooth, color=color, linewidth=2.2, label=f"{shown(name)} (n={len(rs)})")
        zoom.fill_between(steps[window - 1:], smooth - spread, smooth + spread, color=color, alpha=0.18)
        late = steps[window - 1:] >= budgets[0]  # the zoom is on the budgets compared, not the early rise
        if late.any():
            low, high = min(low, (smooth - spread)[late].min()), max(high, (smooth + spread)[late].max())
        plateau = plateau_step(steps, mean, window, rise)
        if plateau is not None:
            zoom.axvline(plateau, color=color, linestyle="--", linewidth=1.2, label=f"{shown(name)}: plateau {plateau:,}")
    for b in budgets:
        zoom.axvline(b, color="grey", linestyle=":", linewidth=0.9)
        zoom.text(b, 0.98, f" {kilo(b)}", transform=zoom.get_xaxis_transform(), ha="left", va="top",
                  fontsize=8, color="grey")
    draw_references(whole, env, random_reference(env))
    if low < high:
        pad = 0.15 * (high - low)
        zoom.set_ylim(low - pad, high + pad)
        zoom.set_xlim(left=budgets[0] - 0.1 * (max(budgets) - budgets[0]) if len(budgets) > 1 else None)
    whole.set_title("mean over seeds, with random play and the references", fontsize=10)
    band = "band: ±1 std over seeds" if max(len([r for r in runs if r["replay"] == n]) for n in names) > 1 else "one seed"
    zoom.set_title(f"running mean of {window} evaluations; {band}; dashed: plateau (rise {rise:g}); "
                   "grey: budgets", fontsize=10)
    for ax in (whole, zoom):
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    whole.set_ylabel(f"evaluation return ({aggregation} over agents)")
    whole.legend(fontsize=7, loc="lower right")
    zoom.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{env}: where the curves flatten")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def kilo(steps):
    """A budget as its column names it: 25000 -> 25k, 1500 -> 1.5k."""
    return f"{steps / 1000:g}k"


def budgets_and_out(p, a):
    """--budgets as ascending positive steps, and --out a .md file that is new or may be overwritten."""
    try:
        budgets = [int(b) for b in a.budgets.split(",")]
    except ValueError:
        p.error(f"--budgets must be comma-separated whole steps; got {a.budgets!r}")
    if not budgets or min(budgets) <= 0 or budgets != sorted(set(budgets)):
        p.error(f"--budgets must be positive and ascending; got {a.budgets!r}")
    if os.path.exists(a.out) and not a.overwrite:
        p.error(f"--out {a.out} exists already: give another, or --overwrite")
    return budgets


def long_main(argv):
    p = subcommand_parser("long", "Where two configurations' learning curves flatten, and whether their order at "
                                  "the first budget holds at the later ones (descriptive).", runs=True)
    p.add_argument("--ours", required=True, help="a configuration, as the table names it")
    p.add_argument("--other", required=True, help="the configuration it is ordered against")
    p.add_argument("--budgets", required=True, help="comma-separated steps, ascending, e.g. 25000,50000,75000,100000")
    p.add_argument("--window", type=int, default=10, help="evaluations in the running mean (default: 10)")
    p.add_argument("--rise", type=float, default=0.5, help="the rise that still counts as rising (default: 0.5)")
    p.add_argument("--out", required=True, type=markdown_file, metavar="FILE.md",
                   help="where to write the result; the figure goes "
                   "beside it as FILE.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = parse_once(p, argv)
    budgets = budgets_and_out(p, a)
    if a.ours == a.other:
        p.error(f"--ours and --other name the same configuration ({a.ours!r}): give two")
    if a.window < 1 or not a.rise >= 0:
        p.error(f"--window must be >= 1 and --rise >= 0; got {a.window} and {a.rise}")
    if not os.path.isdir(a.runs_dir):
        p.error(f"{a.runs_dir}: not a folder")
    runs = [r for r in load_runs(a.runs_dir) if not r["damaged"] and r["reached"] >= r["steps"]]
    if runs and max(budgets) > min(r["steps"] for r in runs):
        p.error(f"--budgets {max(budgets)} is beyond the {min(r['steps'] for r in runs)} steps some finished run has")
    try:
        text = long_markdown(runs, a.ours, a.other, budgets, a.window, a.rise)
    except ValueError as e:
        p.error(str(e))
    write_text(a.out, text)
    plot_long(runs, [a.ours, a.other], a.out[:-3] + ".png", a.window, a.rise, budgets)
    print(text, end="")
    return a.out


# --- configurations from several studies, and a peer's runs: python run.py report curves ------------

def peer_curves(peer_dir):
    """A peer's runs (peers/benchmarl_spread.py's OUT: seed<k>/evaluations.csv, frames and the mean
    return per agent): [(steps, returns)], one per seed, by seed."""
    curves = []
    for name in sorted(os.listdir(peer_dir)):
        path = os.path.join(peer_dir, name, "evaluations.csv")
        if name.startswith("seed") and os.path.isfile(path):
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            curves.append((np.array([int(r["frames"]) for r in rows]),
                           np.array([float(r["eval_return_mean"]) for r in rows])))
    return curves


def curves_markdown(arms, occupied, budgets, env):
    """arms: {name: [(steps, returns)] one per seed}; occupied: {name: the same of eval_occupied, where
    logged}. Each arm's return at each budget (each seed's mean evaluation in [0.9 B, B]) as mean ±
    std over seeds, and its landmarks occupied at the last budget; descriptive."""
    lines = [f"{env}, {AGGREGATION[env]} return over agents. Return at a budget B: each seed's mean evaluation in "
             f"[{1 - FINAL_FRACTION:g} B, B], mean ± std over seeds (a seed without an evaluation there is left out). "
             f"Landmarks occupied: the same mean of the evaluations' eval_occupied at {kilo(budgets[-1])}, "
             "where logged. Descriptive: a few seeds describe, they test nothing.", "",
             "| configuration | seeds | " + " | ".join(f"return at {kilo(b)}" for b in budgets)
             + f" | occupied at {kilo(budgets[-1])} |", "|---|---:|" + "---:|" * (len(budgets) + 1)]

    def cell(values):
        v = np.array([x for x in values if x == x])
        if not len(v):
            return "–"
        return f"{v.mean():.2f} ± {v.std(ddof=1):.2f}" if len(v) > 1 else f"{v[0]:.2f} (n=1)"
    for name, curves in arms.items():
        returns = [cell([budget_mean(s, r, b) for s, r in curves]) for b in budgets]
        occ = cell([budget_mean(s, o, budgets[-1]) for s, o in occupied.get(name, [])])
        lines.append(f"| {name} | {len(curves)} | " + " | ".join(returns) + f" | {occ} |")
    refs = scripted_references(env)
    random = random_reference(env)
    if refs or random:
        agg = AGGREGATION[env]
        found = ([f"random play {random['return'][agg]['mean']:.2f}"] if random else []) + [
            f"{p} {r['return'][agg]['mean']:.2f} ({r['coordination']['occupied']['mean']:.2f} occupied)"
            for p, r in refs.items()]
        lines += ["", "References on the evaluation episodes: " + "; ".join(found) + "."]
    return "\n".join(lines) + "\n"


def plot_arms(arms, env, path, title):
    """Each arm's mean evaluation curve over seeds with a ±1 std band where it has several, and the
    references."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(10, 4.8))
    for name, curves in arms.items():
        n = min(len(s) for s, _ in curves)
        steps, values = curves[0][0][:n], np.array([r[:n] for _, r in curves])
        draw_curve(ax, steps, values, colour(name, set(arms)), f"{name} (n={len(curves)})", marker=None, linewidth=1.4)
    draw_references(ax, env, random_reference(env))
    ax.set_xlabel("environment steps (frames)")
    ax.set_ylabel(f"evaluation return ({AGGREGATION[env]} over agents)")
    ax.set_title(title, fontsize=10)
    seeds = [len(curves) for curves in arms.values()]
    title = ("one seed an arm: no band" if max(seeds) == 1 else
             "band: ±1 std over seeds" + ("; an arm of one seed has none" if min(seeds) == 1 else ""))
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title_fontsize=8, title=title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def curves_main(argv):
    p = subcommand_parser("curves", "Configurations from several studies, and a peer implementation's runs, "
                                    "side by side: their returns at several budgets and one figure (descriptive).")
    p.add_argument("runs_dirs", nargs="+", metavar="RUNS_DIR", help="folders of finished runs")
    p.add_argument("--configurations", required=True,
                   help="comma-separated configurations, as the table names them (e.g. uniform,per)")
    p.add_argument("--peer", action="append", default=[], metavar="NAME=DIR",
                   help="a peer's runs (peers/benchmarl_spread.py's --out), shown as NAME; repeatable")
    p.add_argument("--budgets", required=True, help="comma-separated steps, ascending")
    p.add_argument("--title", default=None, help="the figure's title")
    p.add_argument("--out", required=True, type=markdown_file, metavar="FILE.md",
                   help="the table; the figure goes beside it as FILE.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = parse_once(p, argv)
    budgets = budgets_and_out(p, a)
    for d in a.runs_dirs:
        if not os.path.isdir(d):
            p.error(f"RUNS_DIR {d}: not a folder")
    if len({os.path.realpath(d) for d in a.runs_dirs}) < len(a.runs_dirs):
        p.error(f"RUNS_DIR: a folder is given twice ({' '.join(a.runs_dirs)}): its runs would count twice")
    runs = [dict(r, study=d) for d in a.runs_dirs for r in load_runs(d) if not r["damaged"] and r["reached"] >= r["steps"]]
    envs = {r["env"] for r in runs}
    if len(envs) != 1:
        p.error(f"RUNS_DIR: expected finished runs of one task; got {sorted(envs) or 'none'}")
    env = envs.pop()
    arms, occupied = {}, {}
    for name in a.configurations.split(","):
        rs = sorted((r for r in runs if r["replay"] == name), key=lambda r: r["seed"])
        if not rs:
            p.error(f"--configurations: no finished runs of {name!r} (present: {sorted({r['replay'] for r in runs})})")
        studies = sorted({r["study"] for r in rs})
        if len(studies) > 1:
            p.error(f"--configurations: {name!r} has runs in {' and '.join(studies)}; name one folder for it")
        if max(budgets) > min(r["steps"] for r in rs):
            p.error(f"--budgets {max(budgets)} is beyond the {min(r['steps'] for r in rs)} steps of {name!r}'s runs")
        arms[name] = [evaluations(r, AGGREGATION[env]) for r in rs]
        occupied[name] = [c for c in (evaluations(r, AGGREGATION[env], "eval_occupied") for r in rs) if len(c[0])]
    for text in a.peer:
        name, _, folder = text.partition("=")
        curves = peer_curves(folder) if name and os.path.isdir(folder) else []
        if not curves:
            p.error(f"--peer {text}: expected NAME=DIR, DIR holding seed<k>/evaluations.csv")
        if name in arms:
            p.error(f"--peer {text}: {name!r} is a configuration or peer already; give the peer another NAME")
        arms[name] = curves
    text = curves_markdown(arms, occupied, budgets, env) + code_note([r for r in runs if r["replay"] in arms])
    write_text(a.out, text)
    plot_arms(arms, env, a.out[:-3] + ".png", a.title or f"{env}: evaluation return, mean over seeds")
    print(text, end="")
    return a.out


# --- which learner settings coordinate on Simple Spread: python run.py report coordinate ----------

COORDINATION_MARGIN = 1.0  # a setting coordinates if its mean final return is this much above `nearest`


def coordinate_markdown(runs, control, margin=COORDINATION_MARGIN, reference_dir=None):
    """The settings study's rule, applied: per configuration of finished Simple Spread runs, the mean
    over seeds of the final return and of the landmarks occupied (both as final_return takes the
    evaluations), and whether it coordinates: a mean final return at least `margin` above the
    scripted `nearest` reference and more landmarks occupied than that reference occupies."""
    nearest = scripted_references("spread", reference_dir).get("nearest")
    if nearest is None:
        raise ValueError(f"the rule needs the nearest reference, spread_nearest.json in "
                         f"{reference_dir or REFERENCE_DIR} (python run.py random --env spread --policy nearest)")
    table, unfinished, _ = cells(runs)
    if len(table) != 1:
        raise ValueError(f"expected finished spread runs of one budget; got {sorted(table) or 'none'}")
    ((env, budget), by_name), = table.items()
    if env != "spread" or control not in by_name:
        raise ValueError(f"--control: no finished spread runs of {control!r} (present: {sorted(by_name)})")
    ref, ref_occupied = nearest["return"]["mean"]["mean"], nearest["coordination"]["occupied"]["mean"]
    lines = [f"Simple Spread, {budget} steps. Final return: each seed's mean evaluation in the last "
             f"{100 * FINAL_FRACTION:g} % of its steps (mean over agents); occupied: the same mean of the "
             "landmarks occupied at an evaluation episode's last step. A configuration coordinates if its mean "
             f"final return over seeds is at least {margin:g} above the nearest-landmark reference "
             f"({ref:.2f}, so {ref + margin:.2f}) and its mean occupied count is above that reference's "
             f"({ref_occupied:.2f}). Final return: mean ± SD over seeds.", "",
             "| configuration | seeds | final return | occupied | minus control | coordinates |",
             "|---|---|---:|---:|---:|---|"]
    base = finals(by_name[control]).mean()
    order = [control] + sorted(n for n in by_name if n != control)
    for name in order:
        v = finals(by_name[name])
        occupied = np.array([x["occupied"] for x in by_name[name].values()])
        yes = v.mean() >= ref + margin and np.nanmean(occupied) > ref_occupied
        seeds = ", ".join(str(k) for k in sorted(by_name[name]))
        spread_ = f" ± {v.std(ddof=1):.2f}" if len(v) > 1 else ""
        lines.append(f"| {name} | {seeds} | {v.mean():.2f}{spread_} | {np.nanmean(occupied):.2f} | "
                     f"{v.mean() - base:+.2f} | {'yes' if yes else 'no'} |")
    if unfinished:
        lines += ["", "Not yet finished: " + ", ".join(f"{os.path.basename(r['dir'])} ({r['reached']} of "
                                                         f"{r['steps']})" for r in unfinished)]
    return "\n".join(lines) + "\n"


def coordinate_main(argv):
    p = subcommand_parser("coordinate", "Which configurations of a Simple Spread study coordinate, by the "
                                        "settings study's rule (results/spread_settings/PLAN.md).", runs=True)
    p.add_argument("--control", required=True, help="the configuration the others change one thing of")
    p.add_argument("--margin", type=float, default=COORDINATION_MARGIN,
                   help=f"how far above the nearest reference a return must be (default: {COORDINATION_MARGIN:g})")
    p.add_argument("--out", required=True, type=markdown_file, metavar="FILE.md",
                   help="the table; the curves go beside it as FILE.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = parse_once(p, argv)
    if not (math.isfinite(a.margin) and a.margin >= 0):
        p.error(f"--margin must be a finite number >= 0 (how far above the nearest reference); got {a.margin}")
    if os.path.exists(a.out) and not a.overwrite:
        p.error(f"--out {a.out} exists already: give another, or --overwrite")
    if not os.path.isdir(a.runs_dir):
        p.error(f"{a.runs_dir}: not a folder")
    runs = load_runs(a.runs_dir)
    try:
        text = coordinate_markdown(runs, a.control, a.margin) + code_note(
            [r for r in runs if not r["damaged"] and r["reached"] >= r["steps"]])
    except ValueError as e:
        p.error(str(e))
    write_text(a.out, text)
    finished = [r for r in runs if not r["damaged"] and r["reached"] >= r["steps"]]
    names = [a.control] + sorted({r["replay"] for r in finished} - {a.control})
    arms = {n: [evaluations(r, "mean") for r in sorted(finished, key=lambda r: r["seed"]) if r["replay"] == n]
            for n in names}
    plot_arms(arms, "spread", a.out[:-3] + ".png", "spread: one setting changed at a time, uniform replay")
    print(text, end="")
    return a.out


COMMANDS = {"noise": noise_main, "confirm": confirm_main, "long": long_main, "curves": curves_main,
            "coordinate": coordinate_main}


def main(argv=None):
    """`python run.py report COMMAND ...` for the COMMANDS."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        raise SystemExit(f"studies.py: error: expected one of {', '.join(COMMANDS)}; got {argv[:1] or 'nothing'}")
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    main()
