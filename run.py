"""Train and evaluate MASAC (or MATD3: --algo matd3) with a replay strategy on one of the paper's tasks.

    python run.py --env spread                      # MASAC + PC-PER, the paper's settings and budget
    python run.py --env hopper --replay uniform --steps 50000 --seed 3
    python run.py --resume runs/spread__pcper__0__20261213-120000

Each run writes runs/<env>__<replay>__<seed>__<time>/ (training.py says what is in it). Ctrl-C,
SIGTERM or --stop-at stops cleanly with a checkpoint; a checkpoint is also written every
--checkpoint-minutes of wall time, so even a kill -9 loses little. --resume continues exactly where
the last checkpoint left the run. Several strategies or --seeds make a grid (grid.py runs it).

    python run.py report RUNS_DIR --out DIR         # Table I and the figures from measured runs
    python run.py random --env spread               # the random-play reference the report draws
    python run.py evaluate RUN_DIR --episodes 500   # a trained run's policy on many episodes

This module is the command line: it checks every flag, then hands the run to training.py and a grid
to grid.py, which import nothing from here.
"""

import argparse
import importlib.util
import math
import os
import signal
import sys
import time
import types

import numpy as np
import torch
from scipy import stats as scipy_stats

import grid
import report
import studies
from envs import OPTION_RANGES, TASKS, make_env
from pcper import CONSISTENCY_TARGET, CONTROLLERS, INDEXES, STRATEGIES
from references import POLICIES, SCRIPTED, make_policy
from training import (ALGOS, COORDINATION, READS, THREAD_CAP, CheckpointError, Run, RunBusy, check_progress,
                      code_version, config_changes, episode_returns, first_line, hold_run, learner, next_action,
                      read_config, release_run, single_run_config, task_env, truncate_csv, unread, updates_by,
                      write_json)

# what --resume may be given: how far and how the run goes on, never what it is (config.json holds that)
RESUME_FLAGS = ("--steps", "--stop-at", "--checkpoint-minutes", "--no-progress", "--restart")
# (--eval-every, --eval-episodes) per task: a run's final return (its evaluations in the last 10 % of
# the steps) then has a standard error of at most a third of the seed-to-seed SD where that was
# measured (spread, hopper: results/README.md); the other tasks keep 10 episodes every 5000 steps
EVALUATION = {"spread": (1000, 100), "multiwalker": (5000, 10), "halfcheetah": (5000, 10), "hopper": (5000, 10),
              "pusher": (5000, 10)}
BUDGETS = {"spread": 400_000, "multiwalker": 300_000, "halfcheetah": 400_000, "hopper": 400_000, "pusher": 300_000}
# --preset NAME: a study's chosen learner settings in one word, for the task and learner it chose them
# on; each value is a flag's (by its destination), and a flag given on the command line wins over it
PRESETS = {
    "coordinate": dict(env="spread", algo="masac", study="results/spread_coordinate/",
                       values=dict(gamma=0.9, train_frequency=4)),
}


# --- arguments ---------------------------------------------------------------------------------

class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2, no usage dump or traceback
        self.exit(2, f"{self.prog}: error: {message}\n")

    def parse_known_args(self, args=None, namespace=None):
        """argparse's, then --preset's values for the flags that args does not give."""
        args = sys.argv[1:] if args is None else list(args)
        parsed, extra = super().parse_known_args(args, namespace)
        if hasattr(parsed, "preset"):
            parsed.preset_set = {}
            if parsed.preset is not None:
                apply_preset(self, parsed, args)
        return parsed, extra


def apply_preset(parser, args, argv):
    """Set args' values from its --preset (PRESETS) where argv gives no flag for them, and record
    which it set in args.preset_set; a task or learner other than the preset's is refused."""
    preset = PRESETS[args.preset]
    for key in ("env", "algo"):
        if getattr(args, key) != preset[key]:
            parser.error(f"--preset {args.preset} holds settings chosen for --env {preset['env']} --algo "
                         f"{preset['algo']} ({preset['study']}); with --{key} {getattr(args, key)} give the flags themselves")
    given = {a.dest for a in parser._actions if set(a.option_strings) & set(given_flags(parser, argv))}
    # a value that the run never reads (under every strategy of a grid) stays at its default
    ignored = set.intersection(*(unread(types.SimpleNamespace(**{**vars(args), "replay": r})) for r in args.replay))
    args.preset_set = {k: v for k, v in preset["values"].items() if k not in given and k not in ignored}
    vars(args).update(args.preset_set)


def preset_help():
    """--preset's help: what each preset sets."""
    flag = lambda k, v: f"--{k.replace('_', '-')}" + ("" if v is True else f" {v:g}")
    return "; ".join(f"{name} sets " + " ".join(flag(k, v) for k, v in p["values"].items())
                     + f" (chosen for --env {p['env']} --algo {p['algo']}: {p['study']})" for name, p in PRESETS.items())


class HelpFormatter(argparse.HelpFormatter):
    """--help shows a flag's default where there is one to show: not for on/off switches, not for
    flags whose help already says what the default is."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.nargs == 0 or action.default in (None, [], argparse.SUPPRESS) or "default" in text:
            return text
        return text + " (default: %(default)s)"


def positive(kind):
    def check(text):
        value = kind(text)
        if not value > 0 or not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be {'a finite number ' if kind is float else ''}> 0; got {text}")
        if kind is int and value > MAX_COUNT:
            raise argparse.ArgumentTypeError(f"must be at most {MAX_COUNT:.0e} (no run gets that far); got {text}")
        return value
    check.__name__ = kind.__name__
    return check


def finite(text):
    """A float that is a number: not nan or inf."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number; got {text}")
    return value


def threads_arg(text):
    """--threads: a positive number of threads, or auto."""
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    cores = len(os.sched_getaffinity(0))
    if not 0 < n <= cores:
        raise argparse.ArgumentTypeError(f"must be auto or a whole number from 1 to the {cores} cores this process "
                                         f"may use; got {text!r}")
    return n


# the largest count a flag takes (steps, episodes, rows...), and the largest seed: beyond them nothing
# would finish (1e9 steps is years at the speeds measured here) or a seed overflows NumPy's
MAX_COUNT = 10 ** 9
MAX_SEED = 2 ** 31 - 1


def non_negative_int(text):
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {text}")
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_SEED}; got {text}")
    return value


def refresh_rows(text):
    return text if text == "all" else non_negative_int(text)


def env_option(text):
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE; got {text!r}")
    for cast in (int, float):
        try:
            return key, cast(value)
        except ValueError:
            pass
    return key, {"true": True, "false": False}.get(value.lower(), value)


def replay_list(text):
    """--replay: one strategy, a comma-separated list, or 'all'."""
    names = list(STRATEGIES) if text == "all" else [t.strip() for t in text.split(",")]
    unknown = [t for t in names if t not in STRATEGIES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(STRATEGIES)}, "
                                         "a comma-separated list of them, or 'all')")
    repeated = sorted({t for t in names if names.count(t) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"{', '.join(repeated)} is repeated in {text!r}")
    return names


MAX_SEEDS = 1000  # a grid's seeds
RUNS_DIR = "runs"  # --runs-dir's default: checked only where a run folder is made there, never for --resume


def seed_list(text):
    """--seeds: a count K (seeds 0..K-1), a range A-B (seeds A..B, both included: a grid finished in
    pieces, or one seed alone) or a comma-separated list of seeds."""
    try:
        if "-" in text.lstrip("-"):
            first, last = (int(t) for t in text.split("-", 1))
            seeds = list(range(first, last + 1))
        else:
            seeds = list(range(int(text))) if "," not in text else [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count, a range A-B or a comma-separated list of seeds; "
                                         f"got {text!r}")
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected at least one seed >= 0; got {text!r}")
    if len(seeds) > MAX_SEEDS or max(seeds) > MAX_SEED:
        raise argparse.ArgumentTypeError(f"at most {MAX_SEEDS} seeds, each at most {MAX_SEED}; got {text!r}")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"seed {', '.join(map(str, repeated))} is repeated in {text!r}")
    return seeds


def build_parser():
    p = Parser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter, allow_abbrev=False,
               epilog="python run.py report RUNS_DIR [--out DIR] writes Table I and the figures from the runs "
                      "under RUNS_DIR (python run.py report --help, with its study commands); python run.py "
                      "evaluate RUN_DIR --episodes N replays a run's policy; python run.py random --env TASK "
                      "measures random play, the report's reference (each with --help).")
    a = p.add_argument
    a("--env", choices=list(TASKS), default="spread", help="the task")
    a("--algo", choices=list(ALGOS), default="masac",
      help="the learner: masac (tanh-Gaussian actors, KL drift) or matd3 (deterministic actors, L2 drift)")
    a("--env-option", type=env_option, action="append", default=[], metavar="KEY=VALUE",
      help="a task option, e.g. N=4 or max_cycles=50 (spread), n_walkers=4, agent_obsk=2")
    a("--replay", type=replay_list, default=["pcper"],
      help=f"the replay strategy ({', '.join(STRATEGIES)}; default: pcper); a comma-separated list or 'all' "
           "runs a grid")
    a("--steps", "--total-timesteps", dest="steps", type=positive(int), default=None,
      help="environment steps (default: the paper's budget for the task)")
    a("--seed", type=non_negative_int, default=0, help="seeds the env, the networks and the buffer")
    a("--seeds", type=seed_list, default=None,
      help="run a grid over seeds: a count K (seeds 0..K-1), a range A-B or a comma-separated list")
    a("--workers", type=positive(int), default=1, help="grid runs in parallel, each a process with --threads threads")
    a("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
      help="run the grid's runs as tasks on a Ray cluster at ADDRESS (no address: start a local Ray instance)")
    a("--eval-every", type=positive(int), default=None,
      help="evaluate the deterministic policy every this many steps (default: per task, "
           f"{', '.join(f'{k} {v[0]}' for k, v in EVALUATION.items())})")
    a("--eval-episodes", type=positive(int), default=None,
      help=f"episodes per evaluation (default: per task, {', '.join(f'{k} {v[1]}' for k, v in EVALUATION.items())})")
    a("--log-every", type=positive(int), default=1000, help="steps between progress.csv rows")
    a("--checkpoint-every", type=positive(int), default=50_000, help="steps between checkpoints")
    a("--checkpoint-minutes", type=positive(float), default=10.0,
      help="also checkpoint after this many minutes of wall time since the last checkpoint")
    learner_arguments(a)
    replay_arguments(a)
    a("--preset", choices=list(PRESETS), default=None,
      help=f"a study's chosen learner settings in one word; a flag given explicitly wins over its value: {preset_help()}")
    a("--device", default="cpu", help="torch device: cpu, or cuda (cuda:N) when present")
    a("--threads", type=threads_arg, default=None,
      help=f"torch CPU threads, or auto: a single run's default, which measures its updates at 1 and at every "
           f"core it may use (at most {THREAD_CAP}) and keeps the faster, measuring again as the machine's load "
           "changes (README); a grid's runs default to 1 each")
    a("--runs-dir", default=None, type=report.writable_folder, help=f"where run folders go (default: {RUNS_DIR})")
    a("--resume", metavar="RUN_DIR", default=None,
      help="continue the run in RUN_DIR from its checkpoint (or start it over there if it has none); "
           f"only {', '.join(RESUME_FLAGS)} may be given with it")
    a("--stop-at", type=positive(int), default=None, help="stop cleanly after this step, as Ctrl-C would; resumable")
    a("--restart", action="store_true", help="with --resume: start the run over in its folder (its progress.csv, "
      "timing.csv and checkpoint are deleted): for a run stopped before its first checkpoint, or damaged logs")
    a("--no-progress", dest="progress", action="store_false", help="no progress bar")
    return p


def learner_arguments(a):
    """The learner's flags (MASAC's and MATD3's), the paper's settings by default."""
    a("--batch-size", type=positive(int), default=128, help="minibatch size")
    a("--buffer-size", type=positive(int), default=5_000_000, help="replay capacity")
    a("--learning-starts", type=non_negative_int, default=5000,
      help="steps collected by the initial actors before the first update; at least --batch-size")
    a("--learning-rate", "--lr", dest="lr", type=positive(float), default=1e-3, help="Adam learning rate")
    a("--gamma", type=positive(float), default=0.99, help="discount, in (0, 1]")
    a("--train-frequency", type=positive(int), default=1,
      help="environment steps between rounds of updates once learning has started (the paper: every step)")
    a("--gradient-steps", type=positive(int), default=1, help="updates in each round")
    a("--n-step", type=positive(int), default=1,
      help="n-step returns: each row sums n discounted rewards (fewer at an episode's end) and bootstraps "
           "with gamma^n through a time limit, not through a termination")
    a("--tau", type=positive(float), default=0.005, help="Polyak coefficient of the target critics, in (0, 1]")
    a("--hidden", type=positive(int), default=256, help="units in each of the two hidden layers")
    a("--alpha", dest="alpha0", type=positive(float), default=1.0, help="masac: initial entropy coefficient")
    a("--no-autotune", dest="autotune", action="store_false", help="masac: keep alpha fixed")
    a("--target-entropy", type=finite, default=None,
      help="masac: every agent's entropy target, per agent (default: minus its action dimensions)")
    a("--actor-lr", type=positive(float), default=None, help="masac: the actors' Adam learning rate (default: --lr)")
    a("--critic-layernorm", action="store_true", help="masac: LayerNorm before each hidden ReLU of the critics")
    a("--shared-actor", action="store_true",
      help="masac: one actor whose parameters every agent uses (agents of one observation and action size)")
    a("--explore-std", type=positive(float), default=0.1, help="matd3: Gaussian exploration noise, in action units")
    a("--target-std", type=positive(float), default=0.2, help="matd3: target policy smoothing noise")
    a("--target-clip", type=positive(float), default=0.5, help="matd3: clip of the smoothing noise")
    a("--policy-delay", type=positive(int), default=2, help="matd3: critic updates per actor and target update")


def replay_arguments(a):
    """The replay strategies' flags: PC-PER's controller, window and refresh, PER, IS, ReF-ER."""
    a("--zeta-target", type=positive(float), default=None,
      help=f"PC-PER target drift (default: the paper's 0.04; {CONSISTENCY_TARGET} with --controller consistency)")
    a("--controller", choices=list(CONTROLLERS), default="paper",
      help="how zeta moves: paper (Algorithm 1), quantile (the window is the --window-frac of the rows with "
           "the lowest drift) or consistency (the median drift inside the window is held near --zeta-target)")
    a("--window-frac", type=positive(float), default=0.25, help="quantile controller: the window's share of the rows")
    a("--ladder-steps", type=positive(int), default=None,
      help="rungs of the radius ladder per factor kappa (default: 4 for --controller quantile, whose "
           "window then comes within about a tenth of --window-frac; else 1)")
    a("--no-age-refresh", dest="age_refresh", action="store_false",
      help="pc, pcper: do not re-measure rows at ages 1, 2, 4, ... (only the round-robin sweep)")
    a("--kappa", type=float, default=3.0, help="PC-PER radius factor (> 1)")
    a("--per-alpha", type=float, default=0.6, help="priority exponent alpha (>= 0)")
    a("--per-eps", type=positive(float), default=1e-6, help="priority offset eps")
    a("--per-beta0", type=float, default=None, help="PER importance weights from beta0 annealed to 1 (off by default)")
    a("--min-window", type=non_negative_int, default=None, help="smallest window (default: the batch size; 0 = off)")
    a("--no-clamp", dest="clamp_zeta", action="store_false", help="let zeta leave the drift range (the paper's bare rule)")
    a("--refresh-rows", type=refresh_rows, default=32,
      help="pc, pcper: rows whose drift is recomputed per update on average, or 'all'")
    a("--refresh-every", type=positive(int), default=32,
      help="pc, pcper: recompute refresh-rows x refresh-every rows' drift every this many updates (1 with "
           "--refresh-rows all is Algorithm 1 exactly)")
    a("--median-rows", type=positive(int), default=4096, help="rows the controller's median is taken over")
    a("--index", choices=list(INDEXES), default="ladder",
      help="the buffer's sampling index: ladder (fast) or flat (Algorithm 1 as written, O(buffer) per sample)")
    a("--is-clip", type=positive(float), default=None, help="IS: truncate the weights at this value (default: no truncation)")
    a("--is-no-normalize", dest="is_normalize", action="store_false", help="IS: do not self-normalise the weights over the batch")
    a("--refer-c", type=positive(float), default=4.0, help="ReF-ER: C in c_max(t) = 1 + C / (1 + A t)")
    a("--refer-a", type=positive(float), default=5e-7, help="ReF-ER: A in c_max(t)")
    a("--refer-d", type=positive(float), default=0.1, help="ReF-ER: target far-policy fraction D")
    a("--refer-eta", type=positive(float), default=1e-4, help="ReF-ER: beta's step size eta")
    a("--refer-beta0", type=float, default=0.3, help="ReF-ER: initial beta, in [0, 1]")
    a("--strict-window", action="store_true",
      help="drop batch rows whose fresh drift is above zeta_eff (Definition 1 exactly); logs the fraction dropped")


def check_args(parser, args):
    """What argparse's types cannot see; failures are one-line errors with exit status 2. Runs
    before a run folder is made, so a start that fails leaves nothing behind."""
    if args.algo == "matd3" and args.replay in ("is", "refer"):
        parser.error(f"--replay {args.replay} corrects by behaviour likelihoods, which matd3's deterministic "
                     "policies do not have; with --algo matd3 use uniform, per, pc or pcper")
    if not 0 <= args.refer_beta0 <= 1:
        parser.error(f"--refer-beta0 must be in [0, 1]; got {args.refer_beta0}")
    if not args.window_frac <= 1:
        parser.error(f"--window-frac must be in (0, 1]; got {args.window_frac}")
    if args.ladder_steps is None:
        args.ladder_steps = 4 if args.controller == "quantile" else 1
    if args.zeta_target is None:
        args.zeta_target = CONSISTENCY_TARGET if args.controller == "consistency" else 0.04
    if not args.kappa > 1:
        parser.error(f"--kappa must be > 1; got {args.kappa}")
    if not args.per_alpha >= 0:
        parser.error(f"--per-alpha must be >= 0; got {args.per_alpha}")
    if args.per_beta0 is not None and not 0 <= args.per_beta0 <= 1:
        parser.error(f"--per-beta0 must be in [0, 1]; got {args.per_beta0}")
    if STRATEGIES[args.replay]["prioritized"] and np.float32(args.per_eps) ** np.float32(args.per_alpha) < 1.2e-38:
        parser.error(f"--per-eps {args.per_eps} and --per-alpha {args.per_alpha} make the smallest priority "
                     "eps**alpha underflow float32; use a larger --per-eps or a smaller --per-alpha")
    if not args.gamma <= 1:
        parser.error(f"--gamma must be in (0, 1]; got {args.gamma}")
    if not args.tau <= 1:
        parser.error(f"--tau must be in (0, 1]; got {args.tau}")
    check_device(parser, args.device)
    if args.batch_size > args.buffer_size:
        parser.error(f"--batch-size {args.batch_size} is larger than --buffer-size {args.buffer_size}")
    if args.min_window is not None and args.min_window > args.buffer_size:
        parser.error(f"--min-window {args.min_window} is larger than --buffer-size {args.buffer_size}")
    if args.learning_starts < args.batch_size:
        parser.error(f"--learning-starts {args.learning_starts} is below --batch-size {args.batch_size}: "
                     "the first update would sample more rows than are stored")
    if args.steps is None:
        args.steps = BUDGETS[args.env]
    if args.threads is None:
        args.threads = "auto"
    every, episodes = EVALUATION[args.env]
    args.eval_every = every if args.eval_every is None else args.eval_every
    args.eval_episodes = episodes if args.eval_episodes is None else args.eval_episodes
    if args.steps <= args.learning_starts:
        parser.error(f"--steps {args.steps} is not above --learning-starts {args.learning_starts}: "
                     "the run would never train")
    if updates_by(args, args.steps) == 0:
        parser.error(f"--train-frequency {args.train_frequency}: no step after --learning-starts {args.learning_starts} "
                     f"up to --steps {args.steps} is a multiple of it: the run would never train")
    check_env_options(parser, args.env, args.env_option)


def refuse_unread(parser, runs, given):
    """Refuse a flag set on the command line (given) that none of the runs (Namespaces) reads."""
    dest = {o: act.dest for act in parser._actions for o in act.option_strings}
    for flag in given:
        key = dest[flag]
        if key in READS and all(key in unread(a) for a in runs):
            what = sorted({f"--algo {a.algo} --replay {a.replay}" + (f" --controller {a.controller}"
                           if key == "window_frac" and STRATEGIES[a.replay]["windowed"] else "") for a in runs})
            parser.error(f"{flag} applies to {READS[key][0]} only; {'this run is' if len(what) == 1 else 'these runs are'} "
                         f"{', '.join(what)}")


def check_launch(parser, args, argv):
    """What a single run or a grid is given that it would ignore; before anything starts."""
    given = given_flags(parser, argv)
    is_grid = len(args.replay) > 1 or args.seeds is not None
    if args.seeds is not None and "--seed" in given:
        parser.error("--seed and --seeds: give one seed (--seed) or a grid of them (--seeds), not both")
    if args.restart:
        parser.error("--restart starts a run over in its folder: it goes with --resume RUN_DIR")
    if args.ray == "":
        parser.error("--ray= names no address: give --ray (a local Ray instance) or --ray ADDRESS")
    if args.ray is not None and is_grid:
        if importlib.util.find_spec("ray") is None:
            parser.error("--ray needs Ray, which is not installed: pip install -c constraints.txt \".[ray]\"")
        if args.ray.startswith("ray://") and importlib.util.find_spec("grpc") is None:
            parser.error(f"--ray {args.ray}: a ray:// address needs Ray's client: pip install \"ray[client]\"")
    if not is_grid and args.ray:
        parser.error("--ray runs a grid's runs as Ray tasks; a single run has none: give --seeds or several "
                     "--replay strategies, or leave --ray out")
    if not is_grid and "--workers" in given:
        parser.error("--workers sets how many of a grid's runs go at once; a single run has one: give --seeds "
                     "or several --replay strategies, or leave --workers out")
    cores = len(os.sched_getaffinity(0))
    if is_grid and args.threads == "auto":
        parser.error("--threads auto is for a single run; a grid's runs take 1 thread each, or give a number")
    if is_grid and not args.ray and args.workers * (args.threads or 1) > cores:
        parser.error(f"--workers {args.workers} x --threads {args.threads or 1} is more than the {cores} cores "
                     "this process may use")
    if os.path.exists(args.runs_dir) and not os.path.isdir(args.runs_dir):
        parser.error(f"--runs-dir {args.runs_dir}: is a file, not a folder")
    return given


def check_device(parser, device):
    """--device: cpu, cuda or cuda:N, and a CUDA device only where one is present."""
    try:
        kind = torch.device(device)
    except (RuntimeError, ValueError):
        kind = None
    if kind is None or kind.type not in ("cpu", "cuda"):
        parser.error(f"--device must be cpu, cuda or cuda:N; got {device!r}")
    if kind.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (kind.index or 0) >= count:
            parser.error(f"--device {device}: {count} CUDA device(s) are available here")


def check_env_options(parser, env, options):
    """--env-option: known keys, each value of its default's type (int where the default is an int)."""
    allowed = TASKS[env]
    keys = [k for k, _ in options]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        parser.error(f"--env-option {', '.join(repeated)} is given more than once; give each option once")
    unknown = {k for k, _ in options} - set(allowed)
    if unknown:
        parser.error(f"--env-option {sorted(unknown)} not known for --env {env}; allowed: {sorted(allowed)}")
    for key, value in options:
        default = allowed[key]
        kinds = {bool: (bool,), int: (int,), float: (int, float)}.get(type(default), (type(default),))
        if not isinstance(value, kinds) or (bool not in kinds and isinstance(value, bool)):
            parser.error(f"--env-option {key}={value}: must be {kinds[-1].__name__} for --env {env} "
                         f"(default {key}={default})")
        low, high = OPTION_RANGES.get(key, (None, None))
        if isinstance(value, float) and not math.isfinite(value):
            parser.error(f"--env-option {key}={value}: must be a finite number")
        if (low is not None and value < low) or (high is not None and value > high):
            parser.error(f"--env-option {key}={value}: must be {'in' if high is not None else '>='} "
                         f"{f'[{low}, {high}]' if high is not None else low}")


# --- one run from the command line -----------------------------------------------------------

def given_flags(parser, argv):
    """The flags (each by its first long name) that argv sets explicitly."""
    names = {o: next(n for n in a.option_strings if n.startswith("--"))
             for a in parser._actions for o in a.option_strings}
    return sorted({names[t.split("=", 1)[0]] for t in argv if t.split("=", 1)[0] in names})


def resumed_args(parser, args, argv):
    """The settings of the run in --resume's folder (its config.json), with --steps and the other
    RESUME_FLAGS from the command line. Every failure is one line and exit status 2."""
    run_dir = args.resume
    extra = [f for f in given_flags(parser, argv) if f not in RESUME_FLAGS + ("--resume",)]
    if extra:
        parser.error(f"--resume: {', '.join(extra)} would change the run, whose settings are in its config.json; "
                     f"with --resume only {', '.join(RESUME_FLAGS)} may be given")
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        parser.error(f"--resume {run_dir}: needs config.json there (a run folder)")
    try:
        saved = read_config(path)
    except (OSError, ValueError) as e:
        parser.error(f"--resume {run_dir}: config.json cannot be read ({first_line(e)})")
    expected = single_run_config(build_parser().parse_args(["--steps", "1"]))
    missing = sorted(set(expected) - set(saved))
    if missing:
        parser.error(f"--resume {run_dir}: config.json lacks settings {missing}; it is not a run's config")
    saved["env_option"] = [tuple(o) for o in saved["env_option"]]
    resumed = argparse.Namespace(**{**saved, "steps": args.steps or saved["steps"], "stop_at": args.stop_at,
                                    "checkpoint_minutes": args.checkpoint_minutes, "progress": args.progress,
                                    "resume": run_dir, "restart": args.restart, "seeds": None, "workers": 1, "ray": None})
    # a hand-edited config.json gets the command line's checks, its errors said to come from there
    from_config = argparse.Namespace(error=lambda message: parser.error(
        f"--resume {run_dir}: {message} (the run's settings come from its config.json)"))
    for action in parser._actions:
        value = saved.get(action.dest)
        if value is None or action.dest in ("env_option", "steps", "threads") or not (action.type or action.choices):
            continue
        try:
            if action.type is not None:
                action.type(str(value))
            if action.choices is not None and value not in action.choices:
                raise ValueError(f"not one of {list(action.choices)}")
        except (argparse.ArgumentTypeError, ValueError, TypeError) as e:
            parser.error(f"--resume {run_dir}: config.json's {action.dest} = {value!r} is not a valid "
                         f"{action.option_strings[0]} ({e})")
    try:
        check_args(from_config, resumed)
    except TypeError as e:  # a setting of the wrong kind (a null number): the checkpoint's settings say which
        wrong = first_line(e)
    else:
        wrong = None
    changed = config_changes(run_dir, saved)
    if changed:  # the networks, the buffer and the loop were made with the checkpoint's settings
        parser.error(f"--resume {run_dir}: config.json's {', '.join(changed)} differ from the settings the run's "
                     "checkpoint was written with: put the run's config.json back")
    if wrong:
        parser.error(f"--resume {run_dir}: config.json holds a setting of the wrong kind ({wrong})")
    return resumed, saved


def train_run(parser, args, argv, exit_on_stop=True):
    """One run, new or resumed, to its budget or a stop request; returns the Run. A signal's stop
    exits with 128 + its number, unless exit_on_stop is False (a grid's own loop, which stops)."""
    args.replay = args.replay[0] if isinstance(args.replay, list) else args.replay
    if args.resume:
        args, saved = resumed_args(parser, args, argv)
        run_dir = args.resume
    else:
        check_args(parser, args)
        refuse_unread(parser, [args], given_flags(parser, argv))
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = os.path.join(args.runs_dir, f"{args.env}__{args.replay}__{args.seed}__{stamp}")
    try:  # everything that can refuse the settings comes before the run folder is made
        run = Run(args, run_dir)
    except (TypeError, ValueError, AssertionError) as e:
        parser.error(str(e) if str(e).startswith("--") else f"cannot start the run with these settings: {first_line(e)}")
    if not args.resume:
        base, k = run_dir, 1
        while True:  # another run of the same strategy and seed may have started this second
            try:
                os.makedirs(run_dir)
                break
            except FileExistsError:
                k += 1
                run_dir = f"{base}-{k}"
        run.dir = run_dir
        lock = hold_run(run_dir)  # a folder just made: no other process can hold it yet
        write_json(os.path.join(run_dir, "config.json"), {**single_run_config(args), **code_version()})
    else:
        try:  # before the folder is read or changed: two processes on one run would write it by turns
            lock = hold_run(run_dir)
        except RunBusy as e:
            parser.error(f"--resume {e}")
        except OSError as e:
            parser.error(f"--resume {run_dir}: the folder cannot be written ({first_line(e)})")
        try:
            continue_in_folder(parser, run, args, saved)
        except SystemExit:  # refused: the folder is free again at once (a test's process goes on)
            release_run(lock)
            raise
    if args.resume and args.steps != saved["steps"]:  # config.json says what the run is now
        write_json(os.path.join(run_dir, "config.json"), {**saved, "steps": args.steps,
                                                           "env_option": [list(o) for o in saved["env_option"]]})
    print(f"run folder: {run_dir} (step {run.step} of {args.steps})", file=sys.stderr)

    # Ctrl-C or SIGTERM asks the loop to stop after the current step, with a checkpoint, so nothing
    # is left half-written; a second Ctrl-C interrupts at once (a second SIGTERM changes nothing).
    def request_stop(signum, frame):
        run.stop_requested = signal.Signals(signum).name
        signal.signal(signal.SIGINT, signal.default_int_handler)
    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = None
    if args.progress:
        from tqdm import tqdm
        # no time estimate during the warm-up, whose steps are many times faster than learning ones;
        # after it, the rate and the estimate are the learning steps' average (the clock restarts)
        warm_up = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, warm-up{postfix}]"
        progress = tqdm(total=args.steps, initial=run.step, unit="step", dynamic_ncols=True, smoothing=0,
                        bar_format=warm_up if run.step < args.learning_starts else None)
    try:
        run.train(progress)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if progress is not None:
            progress.close()
        release_run(lock)
    if run.step < args.steps:
        why = f" ({run.stop_requested})" if run.stop_requested else ""
        print(f"stopped at step {run.step}{why}, checkpoint written; continue with: "
              f"python run.py --resume {run_dir}", file=sys.stderr)
        if run.stop_requested and exit_on_stop:  # as shells expect of a program a signal stopped: 128 + its number
            raise SystemExit(128 + signal.Signals[run.stop_requested].value)
    else:
        _, mean, total, measured = run.last_eval
        occupied = f", {measured[COORDINATION.index('occupied')]:.2f} landmarks occupied" if measured else ""
        print(f"done: {run_dir}: step {run.step}, last evaluation return {mean:.3f} per agent "
              f"({total:.3f} summed){occupied}", file=sys.stderr)
    return run


def continue_in_folder(parser, run, args, saved):
    """--resume's work on the run's folder, held by this process: start it over (--restart), or load
    its checkpoint and drop the log rows written after it. Refusals are one line, exit status 2."""
    run_dir = run.dir
    try:
        action = "restart" if args.restart else next_action(run_dir, args.steps, resume=True)
    except ValueError as e:
        parser.error(f"--resume {e}")
    if action == "restart" and not args.restart:
        parser.error(f"--resume {run_dir}: has no checkpoint.pt (the run stopped before its first): give --restart "
                     "as well to start it over there (its progress.csv and timing.csv are deleted)")
    if args.restart:  # the same run, from step 0, in its folder
        print(f"{run_dir}: starting the run over there", file=sys.stderr)
        for name in os.listdir(run_dir):
            if name in ("progress.csv", "timing.csv", "checkpoint.pt", "checkpoint.pt.tmp") or name.startswith("buffer-"):
                os.remove(os.path.join(run_dir, name))
    elif not os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
        parser.error(f"--resume {run_dir}: the run finished its {saved['steps']} steps and has no checkpoint.pt "
                     "to continue from (results are kept without them); start a new run instead")
    else:
        try:
            run.load()
            check_progress(run_dir, run.step, args.log_every, args.eval_every)
        except CheckpointError as e:
            parser.error(f"--resume {run_dir}: {e}")
        truncate_csv(os.path.join(run_dir, "progress.csv"), run.step)
        truncate_csv(os.path.join(run_dir, "timing.csv"), run.step)


# --- grids: every strategy x seed, locally or on Ray -------------------------------------------

def switches(parser):
    """The option strings that take no value (--no-clamp, --strict-window, ...)."""
    return {o for a in parser._actions if a.nargs == 0 for o in a.option_strings}


def strip_flags(argv, names, switches=()):
    """argv without the given flags and their values (as --flag VALUE or --flag=VALUE; a switch
    has none)."""
    out, skip = [], False
    for token in argv:
        if skip:
            skip = False
        elif token in names:
            skip = token not in switches
        elif token.split("=", 1)[0] not in names:
            out.append(token)
    return out


def grid_runs(parser, args, argv):
    """The grid's runs, each as (Namespace, argv) with every flag checked: strategies x seeds, each
    given only the flags it reads (the others record their defaults). Seed by seed, the strategies
    taking turns, so that a grid stopped part way leaves every strategy with the same seeds."""
    launch = ("--replay", "--seeds", "--seed", "--workers", "--ray", "--runs-dir", "--threads")
    base = strip_flags(argv, launch, switches(parser)) + ["--runs-dir", args.runs_dir, "--threads", str(args.threads)]
    flags = {act.dest: act.option_strings for act in parser._actions}
    planned = []
    for seed in (args.seeds if args.seeds is not None else [args.seed]):
        for replay in args.replay:
            job = base + ["--replay", replay, "--seed", str(seed)]
            job_args = parser.parse_args(job)
            job_args.replay = replay
            check_args(parser, job_args)
            planned.append((job_args, job))
    refuse_unread(parser, [a for a, _ in planned], given_flags(parser, argv))
    for k, (job_args, job) in enumerate(planned):
        job = strip_flags(job, sorted(f for key in unread(job_args) for f in flags[key]), switches(parser))
        job_args = parser.parse_args(job)
        job_args.replay = job_args.replay[0]
        check_args(parser, job_args)
        planned[k] = (job_args, job)
    return planned


def run_grid(parser, args, argv):
    """Every strategy x seed of the grid, one run folder each: complete runs are skipped,
    interrupted ones resumed; then the report. Returns the report folder."""
    args.runs_dir = os.path.abspath(args.runs_dir)  # a worker process or Ray task may start elsewhere
    if args.threads is None:  # a grid fills the cores with one process per worker, not threads
        args.threads = 1
    try:
        jobs = grid.pending(grid_runs(parser, args, argv))
    except ValueError as e:  # an earlier folder that cannot reach the budget (training.next_action)
        parser.error(str(e))
    where = f"on Ray ({args.ray})" if args.ray else f"{args.workers} at a time"
    print(f"grid: {len(jobs)} run(s) to do, {where}", file=sys.stderr)
    # no progress bars from the workers (they would interleave), each flag given once
    commands = [[sys.executable, os.path.abspath(__file__), *job] + ([] if "--no-progress" in job else ["--no-progress"])
                for job in jobs]
    stopped = False
    if args.ray:
        codes = grid.run_on_ray(commands, args.ray, args.threads)
    elif args.workers > 1:
        codes, stopped = grid.run_processes(commands, args.workers)
    else:
        codes = []
        for job in jobs:
            one = train_run(parser, parser.parse_args(job), job, exit_on_stop=False)
            codes.append(0)
            if one.stop_requested:
                stopped = True
                break
    if stopped:
        raise SystemExit("grid: stopped; every run it started has a checkpoint, and the same command "
                         "finishes the grid")
    failed = [job for job, code in zip(jobs, codes) if code != 0]
    if failed:
        raise SystemExit(f"grid: {len(failed)} run(s) failed: {failed}")
    try:
        out = report.write_report(args.runs_dir, os.path.join(args.runs_dir, "report"))
    except ValueError as e:  # no run has logged a row yet (every one stopped before it)
        print(f"grid: no report ({e}); the same command continues the grid", file=sys.stderr)
        return None
    print(f"grid: report written to {out}", file=sys.stderr)
    return out


def random_play(argv):
    """Measure a reference policy's return on a task's evaluation episodes and write it to
    OUT/<task>.json (uniform-random actions: the report's random-play reference) or
    OUT/<task>_<policy>.json (Simple Spread's scripted policies); an existing file is kept unless
    --overwrite."""
    p = Parser(prog="run.py random", description=" ".join(random_play.__doc__.split()))
    p.add_argument("--env", choices=list(TASKS), required=True, help="the task")
    p.add_argument("--policy", choices=POLICIES, default="random",
                   help="random: uniform actions; nearest or assignment (spread only): each agent steers to its "
                   "nearest landmark, or to the landmark a central matching gives it (references.py)")
    p.add_argument("--episodes", type=positive(int), default=200, help="episodes (default: 200)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the evaluation seed and the actions' (default: 0)")
    p.add_argument("--out", default=None, type=report.writable_folder,
                   help="the folder for the file (default: results/random for --policy "
                   "random, results/reference otherwise)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    a = report.parse_once(p, argv)
    if a.policy in SCRIPTED and a.env != "spread":
        p.error(f"--policy {a.policy} steers to Simple Spread's landmarks: it needs --env spread")
    out = a.out if a.out is not None else report.RANDOM_DIR if a.policy == "random" else report.REFERENCE_DIR
    path = os.path.join(out, f"{a.env}.json" if a.policy == "random" else f"{a.env}_{a.policy}.json")
    if os.path.exists(path) and not a.overwrite:
        p.error(f"{path} exists already (it may be a committed result): give another --out, or --overwrite")
    env = make_env(a.env)
    policy = make_policy(a.policy, env, np.random.default_rng(a.seed))
    returns, measured = episode_returns(policy, env, a.seed, a.episodes)
    command = f"python run.py random --env {a.env} --episodes {a.episodes} --seed {a.seed}"
    result = dict(env=a.env, policy=REFERENCE_TEXT[a.policy], episodes=a.episodes, seed=a.seed,
                  command=command + (f" --policy {a.policy}" if a.policy != "random" else ""),
                  **{"return": {agg: summary(r) for agg, r in (("mean", returns.mean(1)), ("sum", returns.sum(1)))}})
    if measured is not None:
        result["coordination"] = {k: summary(m) for k, m in zip(COORDINATION, measured.T)}
    os.makedirs(out, exist_ok=True)
    write_json(path, result)
    r = result["return"]["mean"]
    print(f"{a.policy} on {a.env}: {r['mean']:.3f} ± {r['se']:.3f} (s.e.) per agent over {a.episodes} episodes; "
          f"written to {path}", file=sys.stderr)
    if measured is not None:
        print(coordination_text(result["coordination"], env.options["N"]), file=sys.stderr)
    return path


REFERENCE_TEXT = {"random": "every action dimension uniform in [-1, 1] (the actor's range), each step",
                  "nearest": "each agent steers to its nearest landmark (references.py)",
                  "assignment": "a central matching of agents to distinct landmarks each step, each agent "
                                "steering to its own (references.py)"}


def coordination_text(measures, n_landmarks):
    """One line of Simple Spread's COORDINATION means with their standard errors."""
    c = {k: f"{v['mean']:.3f} ± {v['se']:.3f}" for k, v in measures.items()}
    return (f"coordination (mean ± s.e. over episodes): {c['occupied']} of {n_landmarks} landmarks occupied at the "
            f"end; distance from a landmark to its nearest agent {c['landmark_dist']} at the end, "
            f"{c['landmark_dist_avg']} over the episode; {c['collisions']} agent contacts (pairs x steps); as MPE's "
            f"benchmark_data counts them: {c['occupied_mpe']} landmarks with an agent within 0.1, summed distance "
            f"{c['landmark_dist_mpe']}, {c['collisions_mpe']} collisions (each pair twice, x steps)")


def summary(values):
    """values (n,) -> their mean, sample std and the mean's standard error."""
    std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    return dict(mean=float(values.mean()), std=std, se=std / math.sqrt(len(values)))


def evaluate_run(argv):
    """Evaluate the deterministic policy of a run's checkpoint on --episodes evaluation episodes, as
    training-time evaluation does; the run folder is only read."""
    p = Parser(prog="run.py evaluate", description=" ".join(evaluate_run.__doc__.split()),
               formatter_class=HelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (config.json and checkpoint.pt)")
    p.add_argument("--episodes", type=positive(int), default=100, help="evaluation episodes")
    p.add_argument("--seed", type=non_negative_int, default=None,
                   help="the evaluation episodes' seed (default: the run's, i.e. the episodes it was evaluated on)")
    p.add_argument("--out", default=None, type=report.writable_file, metavar="FILE.json",
                   help="also write the figures to this new file")
    a = report.parse_once(p, argv)
    config_path, checkpoint = (os.path.join(a.run_dir, name) for name in ("config.json", "checkpoint.pt"))
    if not os.path.isfile(config_path):
        p.error(f"RUN_DIR {a.run_dir}: needs config.json there (a run folder)")
    if not os.path.isfile(checkpoint):
        p.error(f"RUN_DIR {a.run_dir}: has no checkpoint.pt to evaluate (checkpoints are not committed with results)")
    if a.out is not None and os.path.exists(a.out):
        p.error(f"--out {a.out} exists already; name a new file")
    # through links too: a linked folder's files are the run's
    if a.out is not None and os.path.realpath(a.out).startswith(os.path.realpath(a.run_dir) + os.sep):
        p.error(f"--out {a.out} is inside RUN_DIR, which evaluate does not change; name a file elsewhere")
    try:
        config = read_config(config_path)
        args = argparse.Namespace(**{**config, "env_option": [tuple(o) for o in config["env_option"]], "device": "cpu"})
        state = torch.load(checkpoint, weights_only=False, map_location="cpu")
        env = task_env(args)
        policy = learner(args, env)
        policy.load_checkpoint(state["learner"])
    except Exception as e:  # a foreign config.json or a damaged checkpoint fails in many ways
        p.error(f"RUN_DIR {a.run_dir}: cannot load its policy ({first_line(e)})")
    torch.set_num_threads(1)
    seed = config["seed"] if a.seed is None else a.seed
    per_agent, measured = episode_returns(lambda obs: policy.act(obs, deterministic=True)[0], env, seed, a.episodes)
    result = dict(run_dir=a.run_dir, step=int(state["step"]), env=config["env"], episodes=a.episodes, seed=seed,
                  command=f"python run.py evaluate {a.run_dir} --episodes {a.episodes} --seed {seed}")
    for aggregation, returns in (("mean", per_agent.mean(1)), ("sum", per_agent.sum(1))):
        result[aggregation] = episode_summary(returns)
    m = result["mean"]
    print(f"{a.run_dir} at step {result['step']}, {a.episodes} episodes (seed {seed}): return per agent "
          f"{m['mean']:.3f}, per-episode std {m['std']:.3f}, 95 % interval [{m['low']:.3f}, {m['high']:.3f}]; "
          f"summed over agents {result['sum']['mean']:.3f}")
    if measured is not None:
        result["coordination"] = {k: summary(v) for k, v in zip(COORDINATION, measured.T)}
        print(coordination_text(result["coordination"], env.options["N"]))
    if a.out is not None:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        write_json(a.out, result)
        print(f"written to {a.out}", file=sys.stderr)
    return result


def episode_summary(returns):
    """returns: (n,) episode returns -> their mean, per-episode std (ddof 1, 0 for one episode), the
    mean's 95 % t interval, and the returns themselves."""
    n, mean = len(returns), float(returns.mean())
    std = float(returns.std(ddof=1)) if n > 1 else 0.0
    half = float(scipy_stats.t.ppf(0.975, n - 1)) * std / math.sqrt(n) if n > 1 else float("nan")
    return dict(mean=mean, std=std, low=mean - half, high=mean + half, returns=[float(r) for r in returns])


def ray_address_apart(argv):
    """argv with a bare --ray (followed by a flag or nothing) written --ray=local, so that argparse
    never takes the next flag for its address."""
    return [("--ray=local" if t == "--ray" and (k + 1 == len(argv) or argv[k + 1].startswith("-")) else t)
            for k, t in enumerate(argv)]


def main(argv=None):
    """The command line: a run, a grid, or a subcommand (report, random, evaluate). A full disk ends
    it in one line (exit status 1), every file written before it whole."""
    try:
        return dispatch(sys.argv[1:] if argv is None else list(argv))
    except OSError as e:
        line = report.no_space(e)
        if line is None:
            raise
        raise SystemExit(line) from None


def dispatch(argv):
    if argv[:1] == ["report"]:  # the paper's outputs, or a study command (studies.py)
        return (studies.main if argv[1:2] and argv[1] in studies.COMMANDS else report.main)(argv[1:])
    if argv[:1] == ["random"]:
        return random_play(argv[1:])
    if argv[:1] == ["evaluate"]:
        return evaluate_run(argv[1:])
    parser = build_parser()
    argv = ray_address_apart(argv)
    args = report.parse_once(parser, argv)
    if args.resume:
        return train_run(parser, args, argv).dir
    if args.runs_dir is None:
        try:
            args.runs_dir = report.writable_folder(RUNS_DIR)
        except argparse.ArgumentTypeError as e:
            parser.error(f"--runs-dir {RUNS_DIR} (the default): {e}")
    check_launch(parser, args, argv)
    if len(args.replay) > 1 or args.seeds is not None:
        return run_grid(parser, args, argv)
    return train_run(parser, args, argv).dir


if __name__ == "__main__":
    main()
