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
import os
import sys
import zlib

import numpy as np
from scipy.stats import t as t_dist
from pcper import CONSISTENCY_TARGET, STRATEGIES
from stats import MIN_IQM_SEEDS, MIN_SEEDS, compare, headline, iqm, iqm_interval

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
                             learning_starts=0, zeta_target=None, learner=""))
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
                         algo=config.get("algo", "masac"), rows=rows, code=code_label(config),
                         learner=learner_label(config)))
    if len({r["algo"] for r in runs}) > 1:  # learners side by side: their configurations stay apart
        for r in runs:
            if r["replay"] is not None:
                r["replay"] += f" [{r['algo']}]" if r["algo"] != "masac" else ""
    return runs


def shared_learner(runs):
    """Where every run departs from the paper's learner in one and the same way (a --preset, say):
    that departure, and the runs named without it, so that a study at one learner reads as Table I
    does (pcper, refer, ...); else "" and the runs as they are. Learners side by side stay apart."""
    named = [r for r in runs if r["replay"] is not None]
    learners = {r["learner"] for r in named}
    if len(learners) != 1 or len({r["algo"] for r in named}) > 1 or not (suffix := learners.pop()):
        return "", runs
    return suffix.strip(), [dict(r, replay=r["replay"][:-len(suffix)]) if r["replay"] is not None else r for r in runs]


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
           "BenchMARL MASAC": "#228833",
           # the coordination screen's arms (results/spread_coordinate/)
           "uniform gamma=0.95 train_frequency=4": "#997700", "uniform gamma=0.95 target_entropy=-2": "#6699CC",
           "uniform gamma=0.95 n_step=5": "#6A3D9A", "uniform gamma=0.95 critic LayerNorm": "#8C564B",
           "uniform gamma=0.9": "#1B9E77", "uniform gamma=0.9 train_frequency=4": "#D62728"}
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


def table_markdown(runs, fraction=FINAL_FRACTION, random_dir=RANDOM_DIR, learner=""):
    """Table I's layout from measured runs, then pcper against each baseline, the paper's headline
    figure, and what was set aside. learner: the departure from the paper's learner that every run
    shares (shared_learner), which the names then leave out."""
    table, unfinished, duplicates = cells(runs, fraction)
    present = {name for t in table.values() for name in t}
    strategies = [s for s in STRATEGIES if s in present] + sorted(present - set(STRATEGIES))
    learners = sorted({r["algo"] for r in runs})
    lines = [f"Learner: {', '.join(learners)}" + (f", every run at {learner} (the paper's settings otherwise), which "
             "the configurations' names leave out" if learner else "") + "." +
             (" A configuration's name carries its learner unless it is masac." if len(learners) > 1 else ""), "",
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
        r = random["return"][AGGREGATION[env]] if random else None
        ref = (f"{r['mean']:.2f} (s.e. {r['std'] / random['episodes'] ** 0.5:.2f}, {random['episodes']} episodes)"
               if random else "not measured")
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
    learner, runs = shared_learner(load_runs(runs_dir))
    if not runs:
        raise ValueError(f"no runs (config.json + progress.csv) under {runs_dir}")
    os.makedirs(out, exist_ok=True)
    text = table_markdown(runs, fraction, random_dir, learner) + code_note([r for r in runs if not r["damaged"]])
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


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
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
    if a.out is None:  # the default under RUNS_DIR, which may be read-only
        try:
            writable_folder(out)
        except argparse.ArgumentTypeError as e:
            p.error(f"the report's default folder {e}: give --out elsewhere")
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
