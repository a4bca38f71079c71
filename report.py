"""Table I, Fig. 2, Fig. 3 and PC-PER's diagnostics from measured runs, with statistics that suit a
handful of seeds.

    python report.py RUNS_DIR --out DIR        # or: python run.py report RUNS_DIR --out DIR

Reads every run folder (config.json and progress.csv) under RUNS_DIR, at any depth. The unit is the
seed: a cell of the table is one task, one budget (the steps its runs reached) and one strategy,
with each seed once; runs that did not reach their budget are set aside and listed. Writes
table.md and, per task and budget, curves.png, ablation.png (when there is an ablation to show),
diagnostics.png and tradeoff.png (when some window bound: return, replay age and violation against
the window fraction); the file names get the task (and the budget) as a suffix when RUNS_DIR holds several.
"""

import argparse
import csv
import errno
import json
import math
import os
import sys
import zlib

import numpy as np
from scipy.stats import t as t_dist
from pcper import CONSISTENCY_TARGET, STRATEGIES
from stats import (LEVEL, MIN_IQM_SEEDS, MIN_SEEDS, block_means, compare, detectable, headline, holm_levels,
                   iqm, iqm_interval, plateau_step, share_interval, shared_episodes_se, verdict, welch, welch_power)

# Table I of the paper (MASAC base; mean ± std over seeds), at the paper's budgets
PAPER = {
    "pusher": {"pcper": "-30.4 ± 5.5", "refer": "-34.9 ± 6.1", "is": "-35.6 ± 6", "uniform": "43 ± 9.1 (sign missing)"},
    "halfcheetah": {"pcper": "4900 ± 711", "refer": "4200 ± 809", "is": "3600 ± 721", "uniform": "2750 ± 783"},
    "hopper": {"pcper": "882 ± 130", "refer": "742 ± 300", "is": "695 ± 200", "uniform": "390 ± 250"},
    "spread": {"pcper": "-8.4 ± 2.1", "refer": "-10.1 ± 2.4", "is": "-12.3 ± 2.3", "uniform": "-14.4 ± 4"},
    "multiwalker": {"pcper": "221 ± 16", "refer": "205 ± 40", "is": "201 ± 43", "uniform": "168 ± 51"},
}
PAPER_BUDGET = {"spread": 400_000, "multiwalker": 300_000, "halfcheetah": 400_000, "hopper": 400_000, "pusher": 300_000}
PAPER_GAIN = 14.6  # the paper's average improvement over the strongest baseline, in %
# the paper does not say how it aggregates returns over agents; these are the ones its figures fit
# (the README's "Departures")
AGGREGATION = {"spread": "mean", "multiwalker": "sum", "halfcheetah": "mean", "hopper": "mean", "pusher": "mean"}
BASELINES = ("uniform", "is", "refer")  # what PC-PER is compared with in Table I
ABLATIONS = ("pc", "per", "uniform")  # Fig. 3: PC-PER against its parts
CONTROLS = ("uniform", "per")  # what every windowed configuration is compared with
BINDING = 0.6  # a window that holds less of the buffer binds; tradeoff.png needs one that does on average
FINAL_FRACTION = 0.1  # the final return: the evaluations in the last 10 % of a run's steps
RANDOM_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "random")
# Simple Spread's scripted references (python run.py random --policy ...): <env>_<policy>.json
REFERENCE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "reference")


# --- where results go: checked when the command line is read, before any work -----------------

def write_atomically(path, write, mode="w"):
    """Write path by write(file) into path.tmp, then rename it over path: a crash or a full disk
    leaves the old file or the new one, never half of one, and no temp file behind."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, mode) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def no_space(error):
    """The one line for an OSError that is a full disk, naming the file system (its mount point), or
    None for any other error."""
    if getattr(error, "errno", None) != errno.ENOSPC:
        return None
    where = os.path.abspath(error.filename or ".")
    while not os.path.ismount(where):
        where = os.path.dirname(where)
    return (f"no space left on {where} (writing {error.filename}): free some and run the command again; every "
            "file written before is whole (results, checkpoints)")


def writable_folder(text):
    """An argparse type: a folder that exists or can be made, and can be written."""
    if not text:
        raise argparse.ArgumentTypeError("must name a folder; got ''")
    if os.path.exists(text) and not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} is a file, not a folder")
    _can_write_under(text)
    return text


def writable_file(text):
    """An argparse type: a file whose folder exists or can be made, and can be written."""
    if not text:
        raise argparse.ArgumentTypeError("must name a file; got ''")
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} is a folder; name a file")
    _can_write_under(os.path.dirname(os.path.abspath(text)))
    return text


def _can_write_under(folder):
    """ArgumentTypeError unless folder, or its nearest existing ancestor, is a folder a file can be
    written in (tried: a read-only file system refuses even root)."""
    import tempfile
    near = os.path.abspath(folder)
    while not os.path.exists(near):
        near = os.path.dirname(near)
    if not os.path.isdir(near):
        raise argparse.ArgumentTypeError(f"{folder} lies under {near}, which is a file")
    try:
        with tempfile.TemporaryFile(dir=near):
            pass
    except OSError as e:
        raise argparse.ArgumentTypeError(f"{folder} cannot be written ({near}: {e.strerror})") from None


# --- runs --------------------------------------------------------------------------------------

def load_runs(runs_dir):
    """Every run folder under runs_dir (any depth) with config.json and progress.csv. A folder whose
    config.json is not a run's, or whose progress.csv is damaged, is kept with the reason in
    `damaged`, to be named and set aside."""
    runs = []
    for root, _, files in sorted(os.walk(runs_dir)):
        if "config.json" not in files or "progress.csv" not in files:
            continue
        try:
            with open(os.path.join(root, "config.json")) as f:
                config = json.load(f)
            if not isinstance(config, dict) or not {"env", "replay", "seed", "steps"} <= set(config):
                raise ValueError("it lacks a run's env, replay, seed or steps")
            name = label(config)
        except (OSError, ValueError, KeyError, TypeError) as e:
            runs.append(dict(dir=root, env=None, replay=None, strategy=None, seed=None, steps=0, reached=0, rows=[],
                             damaged=f"config.json is not a run's ({type(e).__name__}: {e})", algo="masac",
                             learning_starts=0, zeta_target=None))
            continue
        with open(os.path.join(root, "progress.csv"), newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames or []
        damaged = damage(rows, header) if header else "progress.csv is empty"
        runs.append(dict(dir=root, env=config["env"], replay=name, strategy=config["replay"],
                         seed=config["seed"], steps=config["steps"], damaged=damaged,
                         reached=int(rows[-1]["step"]) if rows and not damaged else 0,
                         learning_starts=config.get("learning_starts", 0), zeta_target=config.get("zeta_target"),
                         algo=config.get("algo", "masac"), rows=rows, code=code_label(config)))
    if len({r["algo"] for r in runs}) > 1:  # learners side by side: their configurations stay apart
        for r in runs:
            if r["replay"] is not None:
                r["replay"] += f" [{r['algo']}]" if r["algo"] != "masac" else ""
    return runs


def code_label(config):
    """The code a run was made from, as config.json records it: a commit, with "+dirty" where the
    checkout had changes; "unrecorded" for runs from before it was recorded or outside git."""
    commit = config.get("commit")
    return "unrecorded" if not commit else commit[:10] + ("+dirty" if config.get("dirty") else "")


def code_note(runs):
    """Lines naming the code the runs were made from, where that is more than one commit (or tree);
    none where it is one, or where none of the runs recorded it."""
    by = {}
    for r in runs:
        by.setdefault(r.get("code", "unrecorded"), []).append(r)
    if len(by) < 2:
        return ""
    return "\nMade from different code: " + "; ".join(f"{code} ({len(rs)} run{'s' * (len(rs) != 1)})"
                                                      for code, rs in sorted(by.items())) + ".\n"


def damage(rows, header):
    """What is wrong with a progress.csv's rows (dicts from csv.DictReader), or None: a line with
    more or fewer fields than the header, or a step that is not a whole number."""
    if "step" not in header:
        return "progress.csv has no step column (not a run's rows)"
    for k, r in enumerate(rows, start=2):
        if None in r:
            return f"line {k} has {len(header) + len(r[None])} fields, the header {len(header)}"
        if None in r.values():
            return f"line {k} has fewer fields than the header's {len(header)}"
        if not r["step"].isdigit():
            return f"line {k}: step {r['step']!r} is not a whole number"
    return None


def label(config):
    """A run's configuration as the table names it: the strategy, and for pc and pcper the
    controller and refresh when they are not Algorithm 1's defaults."""
    name, controller = config["replay"], config.get("controller", "paper")
    default_target = CONSISTENCY_TARGET if controller == "consistency" else 0.04
    if STRATEGIES[name]["windowed"] and controller != "quantile" and config.get("zeta_target", default_target) != default_target:
        name += f" zeta_target={config['zeta_target']:g}"
    if controller == "quantile":
        name += f" quantile f={config['window_frac']:g}"
    elif controller != "paper":
        name += f" {controller}"
    if STRATEGIES[config["replay"]]["windowed"] and not config.get("age_refresh", True):
        name += " round-robin refresh"
    return name + learner_label(config)


# the learner's settings at the paper's values; a run that changes one carries it in its name
PAPER_LEARNER = dict(gamma=0.99, lr=1e-3, actor_lr=None, batch_size=128, hidden=256, tau=0.005, alpha0=1.0,
                     autotune=True, critic_layernorm=False, shared_actor=False, train_frequency=1, gradient_steps=1,
                     target_entropy=None, n_step=1)


def learner_label(config):
    """The learner settings in which a run departs from the paper's, as a suffix of its name."""
    changed = {k: config[k] for k, v in PAPER_LEARNER.items() if k in config and config[k] != v}
    words = {"critic_layernorm": "critic LayerNorm", "shared_actor": "shared actor", "autotune": "fixed" if "alpha0" in changed else "alpha fixed",
             "batch_size": f"batch={changed.get('batch_size')}", "alpha0": f"alpha={changed.get('alpha0'):g}"
             if "alpha0" in changed else ""}
    return "".join(f" {words.get(k) or f'{k}={v:g}'}" for k, v in changed.items())


# One colour per configuration in every figure of every study, from palettes that colour-blind readers
# can tell apart (Okabe & Ito's, then Tol's muted); black and grey are kept for the references.
PALETTE = {"uniform": "#0072B2", "per": "#E69F00", "is": "#56B4E9", "refer": "#999933", "pc": "#009E73",
           "pcper": "#CC79A7", "pcper quantile f=0.2": "#882255", "pc quantile f=0.2": "#117733",
           "pcper quantile f=0.05": "#D55E00", "pcper quantile f=0.5": "#44AA99", "pcper consistency": "#332288",
           "pcper quantile f=0.25": "#AA4499", "pcper quantile f=0.25 round-robin refresh": "#DDCC77",
           "pcper zeta_target=2": "#88CCEE",
           # the settings study's arms, and the peer drawn beside our learner
           "uniform gamma=0.95": "#EE6677", "uniform critic LayerNorm": "#AA3377", "uniform actor_lr=0.0003": "#66CCEE",
           "uniform batch=1024": "#CCBB44", "uniform alpha=0.01 fixed": "#BBCC33", "uniform shared actor": "#EE8866",
           "BenchMARL MASAC": "#228833"}
# for configurations PALETTE does not name: none of its colours, so that none reads as one of its own
OTHER_COLOURS = ["#4477AA", "#77AADD", "#99DDFF", "#FFAABB", "#AAAA00", "#CC6677", "#44BB99", "#EEDD88"]


def colour(name, names):
    """A configuration's colour: its own in PALETTE, the same in every figure; any other configuration
    gets one fixed by its name (a checksum into OTHER_COLOURS), moved on to the next colour only where
    another configuration of the same figure (names) has it already (past eight such, they repeat)."""
    if name in PALETTE:
        return PALETTE[name]
    taken = {PALETTE[n] for n in names if n in PALETTE}
    for other in sorted(n for n in names if n not in PALETTE):
        k = zlib.crc32(other.encode()) % len(OTHER_COLOURS)
        for step in range(len(OTHER_COLOURS)):
            pick = OTHER_COLOURS[(k + step) % len(OTHER_COLOURS)]
            if pick not in taken or step == len(OTHER_COLOURS) - 1:
                break
        taken.add(pick)
        if other == name:
            return pick
    return OTHER_COLOURS[zlib.crc32(name.encode()) % len(OTHER_COLOURS)]


def shown(name):
    """A configuration's name in a figure: pc and pcper with Algorithm 1's controller say so."""
    return f"{name} (paper's controller)" if name in ("pc", "pcper") else name


def window_means(run):
    """Over a run's learning rows: the mean window fraction, the mean window_violation and the share
    of rows whose window held less than BINDING of the buffer (nan where not logged)."""
    rows = [r for r in run["rows"] if int(r["step"]) > run["learning_starts"] and r.get("window_violation")]
    if not rows:
        return float("nan"), float("nan"), float("nan")
    fractions = np.array([float(r["window_frac"]) for r in rows])
    return (float(fractions.mean()), float(np.mean([float(r["window_violation"]) for r in rows])),
            float(np.mean(fractions < BINDING)))


def evaluations(run, aggregation, column=None):
    """The run's evaluations: steps (k,) and returns (k,), one per distinct eval_step; or another of
    the evaluation's columns (eval_occupied, ...), where logged."""
    seen, column = {}, column or f"eval_return_{aggregation}"
    for r in run["rows"]:
        if r["eval_step"] and r.get(column):
            seen[int(r["eval_step"])] = float(r[column])
    steps = sorted(seen)
    return np.array(steps), np.array([seen[s] for s in steps])


def final_return(run, aggregation, fraction=FINAL_FRACTION, column=None):
    """The mean of the run's evaluations in the last `fraction` of its steps (at least the last one);
    nan without any."""
    steps, returns = evaluations(run, aggregation, column)
    if not len(steps):
        return float("nan")
    late = steps >= (1 - fraction) * run["reached"]
    late[-1] = True
    return float(returns[late].mean())


def curve_mean(run, aggregation):
    """The mean of all the run's evaluations: the area under its curve over the steps."""
    returns = evaluations(run, aggregation)[1]
    return float(returns.mean()) if len(returns) else float("nan")


def cells(runs, fraction=FINAL_FRACTION):
    """{(env, budget): {replay: {seed: dict(final, curve, dir)}}} of the finished runs, each seed
    once; also the unfinished runs and the duplicated seeds ((kept, also) folder pairs)."""
    table, unfinished, duplicates = {}, [], []
    for run in sorted(runs, key=lambda r: r["dir"]):
        if run["damaged"] or run["reached"] < run["steps"]:
            unfinished.append(run)
            continue
        cell = table.setdefault((run["env"], run["reached"]), {}).setdefault(run["replay"], {})
        if run["seed"] in cell:
            duplicates.append((cell[run["seed"]]["dir"], run["dir"]))
            continue
        aggregation = AGGREGATION[run["env"]]
        cell[run["seed"]] = dict(final=final_return(run, aggregation, fraction),
                                 curve=curve_mean(run, aggregation), window=window_means(run),
                                 age=learning_mean(run, "replay_age"), dir=run["dir"],
                                 occupied=final_return(run, aggregation, fraction, "eval_occupied"))
    return dict(sorted(table.items())), unfinished, duplicates


def finals(cell):
    return np.array([s["final"] for _, s in sorted(cell.items())])


# --- the table ---------------------------------------------------------------------------------

def random_reference(env, random_dir=RANDOM_DIR):
    """The measured return of uniform-random play on env (results/random/<env>.json), or None."""
    path = os.path.join(random_dir, f"{env}.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def scripted_references(env, reference_dir=None):
    """Simple Spread's scripted references measured on the evaluation episodes (reference_dir, by
    default REFERENCE_DIR: <env>_<policy>.json, from python run.py random --policy ...): {policy:
    its JSON}, those present."""
    found, reference_dir = {}, reference_dir or REFERENCE_DIR
    for policy in ("nearest", "assignment"):
        path = os.path.join(reference_dir, f"{env}_{policy}.json")
        if os.path.isfile(path):
            with open(path) as f:
                found[policy] = json.load(f)
    return found


REFERENCE_STYLE = {"nearest": ("each agent to its nearest landmark", ":"),
                   "assignment": ("agents matched to landmarks", "-.")}


def draw_references(ax, env, random=None, reference_dir=None):
    """Random play and Simple Spread's scripted references as labelled horizontal lines."""
    aggregation = AGGREGATION[env]
    if random is not None:
        ax.axhline(random["return"][aggregation]["mean"], color="grey", linestyle="--", linewidth=1,
                   label=f"random play ({random['return'][aggregation]['mean']:.1f})")
    for policy, ref in scripted_references(env, reference_dir).items():
        text, style = REFERENCE_STYLE[policy]
        value = ref["return"][aggregation]["mean"]
        ax.axhline(value, color="black", linestyle=style, linewidth=1, label=f"scripted: {text} ({value:.1f})")


def reference_lines(table, random_dir=RANDOM_DIR, reference_dir=None):
    """Where each Simple Spread cell's mean final return lies among random play and the scripted
    references, for the cells of `table` whose task has them."""
    lines = []
    for (env, budget), by_replay in table.items():
        refs = {p: r["return"][AGGREGATION[env]]["mean"] for p, r in scripted_references(env, reference_dir).items()}
        random = random_reference(env, random_dir)
        if not refs:
            continue
        if random is not None:
            refs = {"random": random["return"][AGGREGATION[env]]["mean"], **refs}
        order = sorted(refs, key=refs.get)

        def where(v):
            below = [p for p in order if refs[p] <= v]
            above = [p for p in order if refs[p] > v]
            if not below:
                return f"below {above[0]}"
            return f"above {below[-1]}" if not above else f"between {below[-1]} and {above[0]}"
        lines.append(f"- {env}, {budget} steps: " + "; ".join(
            f"{s} {finals(c).mean():.2f}, {where(finals(c).mean())}" for s, c in by_replay.items()))
    if not lines:
        return []
    refs = "; ".join(f"{p} {r['return']['mean']['mean']:.2f} ± {r['return']['mean']['se']:.2f} ({r['episodes']} "
                     "episodes)" for p, r in scripted_references("spread", reference_dir).items())
    return ["", f"Simple Spread's scripted references on the evaluation episodes (mean ± s.e. per agent; "
            f"references.py): {refs}. Each cell's mean final return among them and random play:", ""] + lines


def cell_text(cell, env, s):
    v = finals(cell)
    text = f"{v.mean():.2f} ± {v.std(ddof=1):.2f} (n={len(v)})" if len(v) > 1 else f"{v[0]:.2f} (n=1)"
    if len(v) >= MIN_SEEDS:
        low, high = iqm_interval(v, np.random.default_rng(0))
        text += f"<br>IQM {iqm(v):.2f} [{low:.2f}, {high:.2f}]"
    elif len(v) >= MIN_IQM_SEEDS:
        text += f"<br>IQM {iqm(v):.2f} (too few seeds for an interval)"
    curve = np.array([x["curve"] for x in cell.values()])
    text += f"<br>curve {curve.mean():.2f}" + (f" ± {curve.std(ddof=1):.2f}" if len(curve) > 1 else "")
    window = np.array([x["window"] for x in cell.values()])
    if not np.isnan(window).all():
        text += (f"<br>window {np.nanmean(window[:, 0]):.2f} (below {BINDING:g} in {100 * np.nanmean(window[:, 2]):.0f} % "
                 f"of rows), violation {np.nanmean(window[:, 1]):.3f}")
    occupied = np.array([x["occupied"] for x in cell.values()])
    if not np.isnan(occupied).all():
        text += f"<br>landmarks occupied {np.nanmean(occupied):.2f}"
    age = np.array([x["age"] for x in cell.values()])
    if not np.isnan(age).all():
        text += f"<br>replay age {np.nanmean(age):.0f}"
    if s in PAPER.get(env, {}):
        text += f"<br>paper: {PAPER[env][s]}"
    return text


def table_markdown(runs, fraction=FINAL_FRACTION, random_dir=RANDOM_DIR):
    """Table I's layout from measured runs, then pcper against each baseline, the paper's headline
    figure, and what was set aside."""
    table, unfinished, duplicates = cells(runs, fraction)
    present = {name for t in table.values() for name in t}
    strategies = [s for s in STRATEGIES if s in present] + sorted(present - set(STRATEGIES))
    learners = sorted({r["algo"] for r in runs})
    lines = [f"Learner: {', '.join(learners)}." + (" A configuration's name carries its learner unless it is "
             "masac." if len(learners) > 1 else ""), "",
             f"Final return: per run, the mean of its evaluations (deterministic policy) in the last "
             f"{100 * fraction:g} % of its steps, at least one; per cell, mean ± std over seeds (n seeds), "
             f"then the interquartile mean (IQM; from {MIN_IQM_SEEDS} seeds) with a 95 % bootstrap interval over "
             f"seeds (from {MIN_SEEDS}). 'curve' is "
             "the mean of every evaluation of a run (the area under its curve), mean ± std over seeds. "
             "Aggregation over agents: the mean for spread and the MaMuJoCo tasks, the sum for multiwalker "
             "(see the README's Departures). 'paper' is Table I at the paper's budget (300k or 400k steps). "
             "'window': for pc and pcper, over learning rows, the mean window fraction, the share of rows "
             f"whose window held less than {BINDING:g} of the buffer, and the mean window_violation. 'replay age': "
             "the mean age in steps of the replayed rows over learning rows, mean over seeds. 'landmarks occupied' "
             "(spread, where logged): at the last step of an evaluation episode, as the final return takes "
             "evaluations, mean over seeds.", "",
             "| " + " | ".join(["task", "steps", "agents", *strategies, "random play"]) + " |",
             "|" + "---|" * (len(strategies) + 4)]
    for (env, budget), by_replay in table.items():
        random = random_reference(env, random_dir)
        cells_ = [cell_text(by_replay[s], env, s) if s in by_replay else "–" for s in strategies]
        ref = (f"{random['return'][AGGREGATION[env]]['mean']:.2f} ± {random['return'][AGGREGATION[env]]['std']:.2f}"
               f" ({random['episodes']} episodes)") if random else "not measured"
        lines.append(f"| {env} | {budget} | {AGGREGATION[env]} | " + " | ".join(cells_) + f" | {ref} |")
    lines += reference_lines(table, random_dir)
    lines += ["", "PC-PER against each baseline (uniform, IS, ReF-ER), per task and budget: the difference "
              "of mean final returns with Welch's t interval at the Holm-corrected level (Holm across the "
              "baselines), Welch's p-value and its Holm-adjusted value, and the probability that a pcper "
              "seed beats a baseline seed, with a 95 % bootstrap interval. 'better' or 'worse' only where "
              "Holm's step-down rule rejects equality (Holm-adjusted p < 0.05). With fewer than "
              f"{MIN_SEEDS} seeds a side, only the means: too few seeds for an interval.", ""]
    groups, rng = [], np.random.default_rng(0)
    for (env, budget), by_replay in table.items():
        present = {b: finals(by_replay[b]) for b in BASELINES if b in by_replay}
        if "pcper" not in by_replay or not present:
            lines.append(f"- {env}, {budget} steps: no comparison (it needs pcper and at least one of "
                         f"{', '.join(BASELINES)})")
            continue
        ours = finals(by_replay["pcper"])
        best = max(present, key=lambda b: present[b].mean())
        groups.append((ours, present))
        lines.append(f"- {env}, {budget} steps: pcper {ours.mean():.2f}; strongest baseline by mean final "
                     f"return: {best} ({present[best].mean():.2f})")
        lines += comparison_lines("pcper", ours, present, rng)
    if groups:
        gain, low, high = headline(groups, rng)
        interval = (f" [{low:+.1f}, {high:+.1f}] (95 % bootstrap over seeds, the strongest baseline chosen in "
                    "each resample)" if low == low else f" (too few seeds for an interval: fewer than {MIN_SEEDS})")
        lines += ["", f"Average improvement over the strongest baseline, over {len(groups)} task(s): "
                  f"{gain:+.1f} %{interval}; the paper reports +{PAPER_GAIN} % at its budgets."]
    lines += window_comparisons(table, rng)
    damaged = [r for r in unfinished if r["damaged"]]
    unfinished = [r for r in unfinished if not r["damaged"]]
    if damaged:
        lines += ["", "Set aside: runs whose files are damaged: " + ", ".join(
            f"{os.path.basename(r['dir'])} ({r['damaged']})" for r in damaged)]
    if unfinished:
        lines += ["", "Set aside: unfinished runs (steps reached of the budget): " + ", ".join(
            f"{os.path.basename(r['dir'])} ({r['reached']} of {r['steps']})" for r in unfinished)]
    if duplicates:
        lines += ["", "Duplicated seeds, reported once: " + ", ".join(
            f"{os.path.basename(also)} (the same seed as {os.path.basename(kept)})" for kept, also in duplicates)]
    return "\n".join(lines) + "\n"


def comparison_lines(name, ours, baselines, rng):
    """One markdown line per baseline: compare()'s difference, intervals, p-values and words."""
    lines = []
    for b, c in compare(ours, baselines, rng).items():
        if "low" not in c:
            lines.append(f"  - vs {b}: {c['diff']:+.2f}, {c['words']}")
            continue
        lines.append(f"  - vs {b}: {c['diff']:+.2f}, {100 * c['level']:.1f} % Welch interval "
                     f"[{c['low']:+.2f}, {c['high']:+.2f}]; Welch p = {c['p']:.3f} (Holm {c['p_holm']:.3f}), "
                     f"P({name} > {b}) = {c['poi']:.2f} [{c['poi_low']:.2f}, {c['poi_high']:.2f}]: {c['words']}")
    return lines


def windowed(name):
    """Whether a configuration's label names a strategy with a consistency window (pc, pcper)."""
    return STRATEGIES[name.split()[0]]["windowed"]


def window_comparisons(table, rng):
    """Every windowed configuration of a cell against uniform and per (per: the same TD priorities
    without the window), Holm-corrected across the two controls of each configuration."""
    lines = []
    for (env, budget), by_replay in table.items():
        controls = {b: finals(by_replay[b]) for b in CONTROLS if b in by_replay}
        configurations = sorted((s for s in by_replay if windowed(s)), key=lambda s: (s not in STRATEGIES, s))
        if not controls or not configurations:
            continue
        lines.append(f"- {env}, {budget} steps: " + ", ".join(
            f"{b} {v.mean():.2f} (n={len(v)})" for b, v in controls.items()))
        for name in configurations:
            ours = finals(by_replay[name])
            lines.append(f"  - {name}: {ours.mean():.2f} (n={len(ours)})")
            lines += ["  " + line for line in comparison_lines(name, ours, controls, rng)]
    if not lines:
        return []
    return ["", "Each configuration with a consistency window against uniform and per, with the same "
            "statistics; Holm's correction is across the two controls of one configuration, not across "
            "configurations.", ""] + lines


# --- figures -----------------------------------------------------------------------------------

def paper_value(env, strategy):
    text = PAPER.get(env, {}).get(strategy, "")
    return None if not text or "sign missing" in text else float(text.split(" ±")[0])


MAX_CURVES = 5  # more configurations than this in one curves figure: one panel each, beside the baselines


def seed_curves(runs, env, name):
    """A configuration's evaluation curves over its seeds, cut to the evaluations every seed reached:
    (steps (k,), returns (seeds, k)), or None without any evaluation."""
    curves = {r["seed"]: evaluations(r, AGGREGATION[env]) for r in runs if r["env"] == env and r["replay"] == name}
    curves = [c for c in curves.values() if len(c[0])]
    if not curves:
        return None
    k = min(len(c[0]) for c in curves)
    return curves[0][0][:k], np.array([c[1][:k] for c in curves])


def draw_curve(ax, steps, returns, color, label, band=True, **style):
    """The mean over seeds with markers at the evaluations, and with band a ±1 std band (from 2 seeds)."""
    mean = returns.mean(0)
    ax.plot(steps, mean, color=color, label=label, **{"marker": "o", "markersize": 3, **style})
    if band and len(returns) > 1:
        std = returns.std(0, ddof=1)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=color)


def plot_curves(runs, env, strategies, path, title, random=None):
    """Evaluation return against steps: the mean over seeds with markers at the evaluations and a
    ±1 std band (sample std, as in the tables), one colour per configuration; random play and Simple
    Spread's scripted references as labelled lines; the paper's Table I, at its own budget, in a note
    beside the axes, so it neither sits at this budget's x nor stretches the y-axis. With more than
    MAX_CURVES configurations, one panel each (shared axes), with uniform and per, where present, as
    thin lines in every panel: eight overlapping bands cannot be read."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = {r["replay"] for r in runs}
    found = {s: c for s in strategies if (c := seed_curves(runs, env, s)) is not None}
    seeds = max((len(c[1]) for c in found.values()), default=0)
    label = lambda s: f"{shown(s)} (n={len(found[s][1])})"
    baselines = [s for s in ("uniform", "per") if s in found] if len(found) > MAX_CURVES else []
    panels = [[s] for s in found if s not in baselines] if baselines else [list(found)]
    columns = min(3, len(panels))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(10, 4.8) if len(panels) == 1 else (5 * columns, 3.4 * rows + 1),
                             sharex=True, sharey=True, squeeze=False)
    for ax, panel in zip(axes.flat, panels):
        for s in baselines:
            draw_curve(ax, *found[s], colour(s, names), label(s), band=False, marker=None, linewidth=1.0, alpha=0.8)
        for s in panel:
            draw_curve(ax, *found[s], colour(s, names), label(s))
        draw_references(ax, env, random)
        if len(panels) > 1:
            ax.set_title(label(panel[0]), fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax in axes.flat[:len(panels)]:
        ax.tick_params(labelbottom=True)  # a panel with an empty one below it keeps its steps
        ax.set_xlabel("environment steps")
    for ax in axes[:, 0]:
        ax.set_ylabel(f"evaluation return ({AGGREGATION[env]} over agents)")
    legend_title = "band: ±1 std over the n seeds" if seeds > 1 else "one seed: no band"
    paper = [(s, paper_value(env, s)) for s in strategies if paper_value(env, s) is not None]
    note = "\n".join([f"paper, {PAPER_BUDGET[env] // 1000}k steps:"] + [f"{shown(s)} {v:g}" for s, v in paper])
    if len(panels) == 1:
        ax = axes[0, 0]
        ax.set_title(title)
        ax.legend(fontsize=8, title=legend_title, title_fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        if paper:
            ax.text(1.02, 0.0, note, transform=ax.transAxes, fontsize=8, va="bottom", ha="left")
        fig.tight_layout()
    else:
        handles = {h.get_label(): h for ax in axes.flat for h in ax.get_legend_handles_labels()[0]}
        fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=3, fontsize=8,
                   title=legend_title + ("; thin: " + ", ".join(baselines) + " in every panel" if baselines else ""),
                   title_fontsize=8)
        line = f"paper, {PAPER_BUDGET[env] // 1000}k steps: " + "; ".join(f"{shown(s)} {v:g}" for s, v in paper)
        fig.suptitle(title + (f"; {line}" if paper else ""), fontsize=10)
        fig.tight_layout(rect=(0, 0.04 + 0.022 * (len(handles) // 3 + 1), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def seed_mean(runs, column):
    """A column's mean over the runs (seeds) at the steps all of them logged it: (steps, values)."""
    series = [{int(r["step"]): float(r[column]) for r in run["rows"] if r.get(column)} for run in runs]
    steps = sorted(set.intersection(*(set(x) for x in series))) if series else []
    return np.array(steps), np.array([np.mean([x[t] for x in series]) for t in steps])


def plot_diagnostics(runs, env, path):
    """The window over training for pcper and pc, per configuration (mean over seeds, bold; each
    seed faint), a panel each: zeta, zeta_eff, window fraction, the buffer's drift percentiles against
    the controller's thresholds (0.5, 1 and 1.5 zeta_target), window_violation, replay age. The drift
    is the learner's (Gaussian KL for MASAC, L2 between actions for MATD3); the legend sits below."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    windowed_runs = [r for r in runs if r["env"] == env and r["strategy"] in ("pcper", "pc")]
    drift = {"masac": "Gaussian KL", "matd3": "L2 between actions"}
    kinds = " / ".join(drift.get(a, a) for a in sorted({r["algo"] for r in windowed_runs}))
    percentiles = any(r.get("drift_p50") for run in windowed_runs for r in run["rows"])
    drift_column = "drift_p50" if percentiles else "median_drift"  # runs logged before the percentiles
    drift_label = (f"buffer drift ({kinds}): p50 solid, p10 and p90 dotted" if percentiles
                   else f"median cached drift ({kinds})")
    panels = [("zeta", "ζ", True), ("zeta_eff", "ζ_eff (the radius used)", True),
              ("window_frac", "window fraction", False), (drift_column, drift_label, True),
              ("window_violation", "window_violation", False), ("replay_age", "replay age (steps)", False)]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharex=True)
    names = sorted({r["replay"] for r in windowed_runs}, key=lambda n: (n not in STRATEGIES, n))
    for ax, (column, label, log) in zip(axes.flat, panels):
        for name in names:
            group, color = [r for r in windowed_runs if r["replay"] == name], colour(name, names)
            extra = [("drift_p10", ":"), ("drift_p90", ":")] if column == "drift_p50" else []
            for col, style in [(column, "-")] + extra:
                for run in group:
                    rows = [r for r in run["rows"] if r.get(col) and (float(r[col]) > 0 or not log)]
                    ax.plot([int(r["step"]) for r in rows], [float(r[col]) for r in rows], ls=style,
                            color=color, alpha=0.15, linewidth=0.6)
                steps, mean = seed_mean(group, col)
                keep = mean > 0 if log else np.ones(len(mean), bool)  # a log axis has no place for 0
                ax.plot(steps[keep], mean[keep], ls=style, color=color, linewidth=1.6)
        if column == drift_column:
            for target in sorted({r["zeta_target"] for r in windowed_runs if r["zeta_target"]}):
                for factor, style in ((0.5, ":"), (1.0, "-"), (1.5, ":")):
                    ax.axhline(factor * target, color="black", linestyle=style, linewidth=0.8)
            label += "\nblack: ζ_target (solid), 0.5 and 1.5 ζ_target (dotted)"
        ax.set_title(label + (" (log)" if log else ""), fontsize=9)
        if log:
            ax.set_yscale("log")
        if column == "window_frac":
            ax.set_ylim(0, 1.05)
        ax.tick_params(labelbottom=True)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("environment steps")
    seeds = {s: len({r["seed"] for r in windowed_runs if r["replay"] == s}) for s in names}
    handles = [matplotlib.lines.Line2D([], [], color=colour(s, names), linewidth=1.6) for s in names]
    fig.legend(handles, [f"{shown(s)} ({n} seed{'s' * (n != 1)})" for s, n in seeds.items()], loc="lower center",
               ncol=min(4, len(names)), fontsize=9)
    several = max(seeds.values(), default=0) > 1
    fig.suptitle(f"The consistency window on {env}: " + ("mean over seeds (bold), each seed (faint)" if several
                                                        else "one seed a configuration"))
    fig.tight_layout(rect=(0, 0.05 + 0.03 * ((len(names) - 1) // 4), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def learning_mean(run, column):
    """A column's mean over a run's learning rows (nan where it was not logged)."""
    values = [float(r[column]) for r in run["rows"] if int(r["step"]) > run["learning_starts"] and r.get(column)]
    return float(np.mean(values)) if values else float("nan")


def tradeoff_points(runs, env):
    """Per configuration: (name, mean window fraction, mean final return over seeds, its 95 % t
    interval (nan below 2 seeds), replay age, window_violation), means over seeds of the learning
    rows' means. Without a window (uniform, per, is, refer) every row may be replayed: the fraction is
    1 and the violation undefined. The mean, not the IQM, since the tests compare means."""
    points = []
    for name in sorted({r["replay"] for r in runs}, key=lambda n: (n not in STRATEGIES, n)):
        group = [r for r in runs if r["replay"] == name]
        finals_ = np.array([final_return(r, AGGREGATION[env]) for r in group])
        windows = np.array([window_means(r) for r in group])
        fraction = float(np.nanmean(windows[:, 0])) if windowed(name) else 1.0
        violation = float(np.nanmean(windows[:, 1])) if windowed(name) else float("nan")
        half = (t_dist.ppf(0.975, len(finals_) - 1) * finals_.std(ddof=1) / np.sqrt(len(finals_))
                if len(finals_) > 1 else float("nan"))
        points.append((name, fraction, float(finals_.mean()), (finals_.mean() - half, finals_.mean() + half),
                       float(np.mean([learning_mean(r, "replay_age") for r in group])), violation))
    return points


def spread_apart(xs, gap=0.015):
    """x positions (k,) moved apart by gap where several configurations share one (within gap), so
    that none hides another: each group centred on its own x."""
    xs, out = np.asarray(xs, float), np.asarray(xs, float).copy()
    for i, x in enumerate(xs):
        same = [j for j in range(len(xs)) if abs(xs[j] - x) < gap]
        out[i] = x + gap * (same.index(i) - (len(same) - 1) / 2)
    return out


def plot_tradeoff(runs, env, path, title):
    """What a narrower window buys and costs, against the mean window fraction, one point per
    configuration, in three panels of their own axes: the mean final return with a 95 % t interval
    over seeds, replay age, window_violation. Configurations at one fraction (every one without a
    window sits at 1) are drawn side by side; the legend sits below the panels, off the data."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    points = tradeoff_points(runs, env)
    names = [p[0] for p in points]
    xs = spread_apart([p[1] for p in points])
    fig, (ret, age_ax, viol_ax) = plt.subplots(1, 3, figsize=(15, 5))
    for x, (name, _, value, (low, high), age, violation) in zip(xs, points):
        color = colour(name, names)
        yerr = None if low != low else [[value - low], [high - value]]
        seeds = len({r["seed"] for r in runs if r["replay"] == name})
        ret.errorbar([x], [value], yerr=yerr, fmt="o", color=color, capsize=4, label=f"{shown(name)} (n={seeds})")
        age_ax.scatter([x], [age], marker="o", color=color)
        if violation == violation:
            viol_ax.scatter([x], [violation], marker="s", color=color)
    ret.set_ylabel(f"final return, mean over seeds ({AGGREGATION[env]} over agents)")
    ret.set_title("final return; bars: 95 % t interval over seeds", fontsize=10)
    age_ax.set_ylabel("replay age (steps)")
    age_ax.set_title("replay age, mean over learning rows", fontsize=10)
    viol_ax.set_ylabel("window_violation")
    viol_ax.set_title("window_violation, mean over learning rows (windowed only)", fontsize=10)
    for ax in (ret, age_ax, viol_ax):
        ax.set_xlim(0, 1.08)
        ax.set_xlabel("mean window fraction over learning rows (1: every row)")
        ax.grid(alpha=0.3)
    age_ax.set_ylim(bottom=0)  # from 0, so that a small difference looks small
    viol_ax.set_ylim(0, 1.3 * max([p[5] for p in points if p[5] == p[5]] + [0.01]))
    fig.legend(*ret.get_legend_handles_labels(), loc="lower center", ncol=min(4, len(points)), fontsize=8)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06 + 0.035 * ((len(points) - 1) // 4), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(runs_dir, out, fraction=FINAL_FRACTION, random_dir=RANDOM_DIR):
    """table.md and, per task and budget, the figures, from the runs in runs_dir."""
    runs = load_runs(runs_dir)
    if not runs:
        raise ValueError(f"no runs (config.json + progress.csv) under {runs_dir}")
    os.makedirs(out, exist_ok=True)
    text = table_markdown(runs, fraction, random_dir) + code_note([r for r in runs if not r["damaged"]])
    write_atomically(os.path.join(out, "table.md"), lambda f: f.write(text))
    table, _, _ = cells(runs, fraction)
    for env, budget in table:
        several = len([1 for e, _ in table if e == env]) > 1
        suffix = ("" if len(table) == 1 else f"_{env}") + (f"_{budget}" if several else "")
        group = [r for r in runs if r["env"] == env and r["reached"] == budget and r["reached"] >= r["steps"]
                 and not r["damaged"]]
        present = {r["replay"] for r in group}
        n = max(len({r["seed"] for r in group if r["replay"] == s}) for s in present)
        random = random_reference(env, random_dir)
        names = [s for s in STRATEGIES if s in present] + sorted(present - set(STRATEGIES))
        plot_curves(group, env, names, os.path.join(out, f"curves{suffix}.png"),
                    f"{env}: evaluation return, {budget} steps, up to {n} seed{'s' * (n != 1)} (Fig. 2)", random)
        if "pcper" in present and len(present & set(ABLATIONS)) >= 2:
            plot_curves(group, env, ["pcper", *ABLATIONS], os.path.join(out, f"ablation{suffix}.png"),
                        f"{env}: ablation, {budget} steps, up to {n} seed{'s' * (n != 1)} (Fig. 3)", random)
        if {r["strategy"] for r in group} & {"pcper", "pc"}:
            plot_diagnostics(group, env, os.path.join(out, f"diagnostics{suffix}.png"))
        if any(windowed(name) and fraction < BINDING for name, fraction, *_ in tradeoff_points(group, env)):
            plot_tradeoff(group, env, os.path.join(out, f"tradeoff{suffix}.png"),
                          f"{env}, {budget} steps: what the window buys and costs, up to {n} seed{'s' * (n != 1)}")
    return out


# --- the measurement's own noise: python run.py report noise EVAL.json ... --seeds-from RUNS_DIR ----

def pooled_seed_sd(table):
    """The seed-to-seed SD of final returns, pooled over every cell of {replay: {seed: ...}} with at
    least two seeds (each cell's variance about its own mean), and its degrees of freedom."""
    spreads = [(len(x) - 1, x.var(ddof=1)) for x in (finals(c) for c in table.values()) if len(x) > 1]
    dof = sum(d for d, _ in spreads)
    return (float(np.sqrt(sum(d * v for d, v in spreads) / dof)) if dof else float("nan")), dof


def parse_once(p, argv):
    """p.parse_args(argv), with a flag given twice refused in one line (argparse would let the last
    one win without a word); flags that gather their values (--env-option, --peer) may repeat."""
    actions = {o: a for a in p._actions for o in a.option_strings}
    seen = {}
    for token in argv:
        flag = token.split("=", 1)[0]
        action = actions.get(flag)
        if action is None or isinstance(action, argparse._AppendAction):
            continue
        if action.dest in seen:
            p.error(f"{flag} is given twice{f' (as {seen[action.dest]} too)' if seen[action.dest] != flag else ''}: "
                    "give each flag once")
        seen[action.dest] = flag
    return p.parse_args(argv)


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
    p.add_argument("--out", required=True, type=writable_file, metavar="FILE.md", help="a new file for the table")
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

def confirm_markdown(runs, ours, primary, secondary, curve, level=LEVEL):
    """The confirmatory test: ours against primary on the final return, Welch alone (H1); then
    ours against each of secondary on the final return and, with curve, ours against primary on
    the curve mean, Holm's step-down correction among those. runs: load_runs' runs of one task
    and budget."""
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
             f"the evaluations in the last {100 * FINAL_FRACTION:g} % of the steps).", "",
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
    p.add_argument("--out", required=True, type=writable_file, metavar="FILE.md", help="where to write the result")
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
        text = confirm_markdown(load_runs(a.runs_dir), a.ours, a.primary, a.secondary, a.curve)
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
    if not a.out.endswith(".md"):
        p.error(f"--out must name a .md file; got {a.out}")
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
    p.add_argument("--out", required=True, type=writable_file, metavar="FILE.md",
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
    p.add_argument("--out", required=True, type=writable_file, metavar="FILE.md",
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
    p.add_argument("--out", required=True, type=writable_file, metavar="FILE.md",
                   help="the table; the curves go beside it as FILE.png")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    a = parse_once(p, argv)
    if not (math.isfinite(a.margin) and a.margin >= 0):
        p.error(f"--margin must be a finite number >= 0 (how far above the nearest reference); got {a.margin}")
    if not a.out.endswith(".md"):
        p.error(f"--out must name a .md file; got {a.out}")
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


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["coordinate"]:
        return coordinate_main(argv[1:])
    if argv[:1] == ["curves"]:
        return curves_main(argv[1:])
    if argv[:1] == ["noise"]:
        return noise_main(argv[1:])
    if argv[:1] == ["confirm"]:
        return confirm_main(argv[1:])
    if argv[:1] == ["long"]:
        return long_main(argv[1:])
    p = argparse.ArgumentParser(prog="run.py report", description=" ".join(__doc__.split("\n\n")[0].split()) +
                                " An --out folder that holds a report already is kept unless --overwrite.",
                                epilog="The study commands, each with --help: run.py report noise (an evaluation's "
                                       "noise against the seed SD), confirm (a pre-registered comparison), long (two "
                                       "configurations over a long budget), curves (configurations and peers side by "
                                       "side), coordinate (which configurations coordinate on Simple Spread).")
    p.error = lambda message: p.exit(2, f"{p.prog}: error: {message}\n")  # one line, no usage dump
    p.add_argument("runs_dir", help="a folder of run folders (searched recursively)")
    p.add_argument("--out", default=None, type=writable_folder, help="where to write (default: RUNS_DIR/report)")
    p.add_argument("--final-fraction", type=float, default=FINAL_FRACTION,
                   help=f"the final return is the mean of the evaluations in this last fraction of a run's "
                        f"steps (default: {FINAL_FRACTION})")
    p.add_argument("--random", default=RANDOM_DIR, help="where the random-play references are "
                   "(<task>.json, from python run.py random; default: results/random)")
    p.add_argument("--overwrite", action="store_true", help="replace the report in an --out folder that has one "
                   "(RUNS_DIR/report, the default, is always re-drawn)")
    a = parse_once(p, argv)
    if not os.path.isdir(a.runs_dir):
        p.error(f"{a.runs_dir}: not a folder")
    if not 0 < a.final_fraction <= 1:
        p.error(f"--final-fraction must be in (0, 1]; got {a.final_fraction}")
    if not os.path.isdir(a.random):
        p.error(f"--random {a.random}: not a folder (python run.py random --env TASK writes one)")
    out = a.out or os.path.join(a.runs_dir, "report")
    if os.path.isfile(os.path.join(out, "config.json")):
        p.error(f"--out {out} is a run folder; name another folder for the report")
    if a.out and os.path.isfile(os.path.join(out, "table.md")) and not a.overwrite:
        p.error(f"--out {out} holds a report already (it may be a committed result): give another --out, "
                "or --overwrite")
    try:
        out = write_report(a.runs_dir, out, a.final_fraction, a.random)
    except ValueError as e:  # no runs there
        p.error(str(e))
    print(f"report written to {out}", file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
