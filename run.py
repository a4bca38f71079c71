"""Train and evaluate MASAC (or MATD3: --algo matd3) with a replay strategy on one of the paper's tasks.

    python run.py --env spread                      # MASAC + PC-PER, the paper's settings and budget
    python run.py --env hopper --replay uniform --steps 50000 --seed 3
    python run.py --resume runs/spread__pcper__0__20261213-120000

Each run writes runs/<env>__<replay>__<seed>__<time>/: config.json, progress.csv (one row per
--log-every steps; identical for the same seed on the same machine), timing.csv (wall-clock
throughput, kept apart so progress.csv stays reproducible), checkpoint.pt and buffer-<step>.npz.
Ctrl-C, SIGTERM or --stop-at stops cleanly with a checkpoint; a checkpoint is also written every
--checkpoint-minutes of wall time, so even a kill -9 loses little. --resume continues exactly where
the last checkpoint left the run.

    python run.py report RUNS_DIR --out DIR         # Table I and the figures from measured runs
    python run.py random --env spread               # the random-play reference the report draws
"""

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import torch
from scipy import stats as scipy_stats

import report
from envs import OPTION_RANGES, TASKS, make_env
from masac import MASAC
from matd3 import MATD3
from pcper import CONSISTENCY_TARGET, CONTROLLERS, INDEXES, STRATEGIES, ReplayBuffer

# the learners, and the drift kind of the snapshot each stores: KL for MASAC's Gaussians, L2 for MATD3
ALGOS = {"masac": "gaussian", "matd3": "deterministic"}
# settings added after runs were recorded, with the value every earlier run had
LATER_SETTINGS = dict(algo="masac", drift="gaussian", explore_std=0.1, target_std=0.2, target_clip=0.5,
                      policy_delay=2)
# what --resume may be given: how far and how the run goes on, never what it is (config.json holds that)
RESUME_FLAGS = ("--steps", "--stop-at", "--checkpoint-minutes", "--no-progress")
# (--eval-every, --eval-episodes) per task: a run's final return (its evaluations in the last 10 % of
# the steps) then has a standard error of at most a third of the seed-to-seed SD where that was
# measured (spread, hopper: results/README.md); the other tasks keep 10 episodes every 5000 steps
EVALUATION = {"spread": (1000, 100), "multiwalker": (5000, 10), "halfcheetah": (5000, 10), "hopper": (5000, 10),
              "pusher": (5000, 10)}
# a single run's default torch threads: every core it may use, up to this many. On 2 cores the
# MASAC update runs 0.64x as long on 2 threads as on 1; by Amdahl's law that leaves 0.46x at 4 and
# 0.37x at 8: little beyond a few threads at these matrix sizes
THREAD_CAP = 4
BUDGETS = {"spread": 400_000, "multiwalker": 300_000, "halfcheetah": 400_000, "hopper": 400_000, "pusher": 300_000}


# --- arguments ---------------------------------------------------------------------------------

class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2, no usage dump or traceback
        self.exit(2, f"{self.prog}: error: {message}\n")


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
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0; got {text}")
        return value
    check.__name__ = kind.__name__
    return check


def non_negative_int(text):
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {text}")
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
    return names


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
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"seed {', '.join(map(str, repeated))} is repeated in {text!r}")
    return seeds


def build_parser():
    p = Parser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter, allow_abbrev=False,
               epilog="python run.py report RUNS_DIR [--out DIR] writes Table I and the figures from the runs "
                      "under RUNS_DIR (python run.py report --help); python run.py random --env TASK measures "
                      "random play, the report's reference.")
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
    a("--device", default="cpu", help="torch device: cpu, or cuda (cuda:N) when present")
    a("--threads", type=positive(int), default=None,
      help=f"torch CPU threads (default: a single run every core it may use, at most {THREAD_CAP}; a grid 1 per worker)")
    a("--runs-dir", default="runs", help="where run folders go")
    a("--resume", metavar="RUN_DIR", default=None,
      help="continue the run in RUN_DIR from its checkpoint (or start it over there if it has none); "
           f"only {', '.join(RESUME_FLAGS)} may be given with it")
    a("--stop-at", type=positive(int), default=None, help="stop cleanly after this step, as Ctrl-C would; resumable")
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
    a("--tau", type=positive(float), default=0.005, help="Polyak coefficient of the target critics, in (0, 1]")
    a("--hidden", type=positive(int), default=256, help="units in each of the two hidden layers")
    a("--alpha", dest="alpha0", type=positive(float), default=1.0, help="masac: initial entropy coefficient")
    a("--no-autotune", dest="autotune", action="store_false", help="masac: keep alpha fixed")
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
        args.threads = min(len(os.sched_getaffinity(0)), THREAD_CAP)
    every, episodes = EVALUATION[args.env]
    args.eval_every = every if args.eval_every is None else args.eval_every
    args.eval_episodes = episodes if args.eval_episodes is None else args.eval_episodes
    if args.steps <= args.learning_starts:
        parser.error(f"--steps {args.steps} is not above --learning-starts {args.learning_starts}: "
                     "the run would never train")
    check_env_options(parser, args.env, args.env_option)


# flags that only some runs read: (who reads them, whether a run with these settings does)
USED_BY = {
    **{f: ("pc and pcper", lambda a: STRATEGIES[a.replay]["windowed"])
       for f in ("--controller", "--zeta-target", "--kappa", "--ladder-steps", "--min-window", "--no-clamp",
                 "--refresh-rows", "--refresh-every", "--no-age-refresh", "--strict-window")},
    "--window-frac": ("--controller quantile with pc or pcper",
                      lambda a: STRATEGIES[a.replay]["windowed"] and a.controller == "quantile"),
    **{f: ("per and pcper", lambda a: STRATEGIES[a.replay]["prioritized"])
       for f in ("--per-alpha", "--per-eps", "--per-beta0")},
    **{f: ("--replay is", lambda a: a.replay == "is") for f in ("--is-clip", "--is-no-normalize")},
    **{f: ("--replay refer", lambda a: a.replay == "refer")
       for f in ("--refer-c", "--refer-a", "--refer-d", "--refer-eta", "--refer-beta0")},
    **{f: ("--algo matd3", lambda a: a.algo == "matd3")
       for f in ("--explore-std", "--target-std", "--target-clip", "--policy-delay")},
    **{f: ("--algo masac", lambda a: a.algo == "masac") for f in ("--alpha", "--no-autotune")},
}


def unread(settings):
    """The flags of USED_BY that a run with these settings (a Namespace, or config.json's dict) ignores."""
    # a config.json from before the controllers were added ran Algorithm 1's
    settings = argparse.Namespace(**{"controller": "paper", **settings}) if isinstance(settings, dict) else settings
    return {flag for flag, (_, reads) in USED_BY.items() if not reads(settings)}


def refuse_unread(parser, runs, given):
    """Refuse a flag set on the command line (given) that none of the runs (Namespaces) reads."""
    for flag in given:
        if all(flag in unread(a) for a in runs):
            what = sorted({f"--algo {a.algo} --replay {a.replay}" + (f" --controller {a.controller}"
                           if flag == "--window-frac" and STRATEGIES[a.replay]["windowed"] else "") for a in runs})
            parser.error(f"{flag} applies to {USED_BY[flag][0]} only; {'this run is' if len(what) == 1 else 'these runs are'} "
                         f"{', '.join(what)}")


def check_launch(parser, args, argv):
    """What a single run or a grid is given that it would ignore; before anything starts."""
    given = given_flags(parser, argv)
    grid = len(args.replay) > 1 or args.seeds is not None
    if args.seeds is not None and "--seed" in given:
        parser.error("--seed and --seeds: give one seed (--seed) or a grid of them (--seeds), not both")
    if not grid and args.ray:
        parser.error("--ray runs a grid's runs as Ray tasks; a single run has none: give --seeds or several "
                     "--replay strategies, or leave --ray out")
    if not grid and "--workers" in given:
        parser.error("--workers sets how many of a grid's runs go at once; a single run has one: give --seeds "
                     "or several --replay strategies, or leave --workers out")
    cores = len(os.sched_getaffinity(0))
    if grid and not args.ray and args.workers * (args.threads or 1) > cores:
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
        if (low is not None and value < low) or (high is not None and value > high):
            parser.error(f"--env-option {key}={value}: must be {'in' if high is not None else '>='} "
                         f"{f'[{low}, {high}]' if high is not None else low}")


# --- the run: task, learner, buffer, the loop, checkpoints -------------------------------------

def task_env(args):
    """The run's task; one that refuses its --env-option values raises ValueError naming them."""
    try:
        return make_env(args.env, **dict(args.env_option))
    except Exception as e:  # each task library fails in its own way (ValueError, TypeError, assertions)
        options = " ".join(f"--env-option {k}={v}" for k, v in args.env_option)
        raise ValueError(f"--env {args.env} {options}: the task cannot be made with these options "
                         f"({first_line(e)})") from None


def episode_seed(seed, episode):
    """Every episode starts from its own seed, so a resumed run can rebuild the env exactly."""
    return (seed * 1_000_003 + episode) % 2**31


def episode_returns(policy, env, seed, episodes):
    """Per-agent returns (episodes, N) of policy(obs) -> actions on the evaluation episodes: the same
    episodes, by their seeds, at every evaluation."""
    totals = []
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed + 7919, k))
        ret, done = np.zeros(env.n_agents), False
        while not done:
            obs, _, rew, terminated, truncated = env.step(policy(obs))
            ret += rew
            done = terminated or truncated
        totals.append(ret)
    return np.array(totals)


def evaluate(learner, env, seed, episodes):
    """The deterministic policy's mean return over the evaluation episodes, as (mean over agents,
    sum over agents)."""
    totals = episode_returns(lambda obs: learner.act(obs, deterministic=True)[0], env, seed, episodes).mean(axis=0)
    return float(totals.mean()), float(totals.sum())


def fmt(x):
    """A CSV cell: empty for missing values, 6 significant digits for floats."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return f"{x:.6g}" if isinstance(x, float) else str(x)


def learner(args, e):
    """The run's learner on env e's sizes: MASAC with the replay strategy's loss side, or MATD3."""
    if args.algo == "matd3":
        return MATD3(e.obs_dims, e.act_dims, e.state_dim, hidden=args.hidden, lr=args.lr, gamma=args.gamma,
                     tau=args.tau, explore_std=args.explore_std, target_std=args.target_std,
                     target_clip=args.target_clip, policy_delay=args.policy_delay, device=args.device)
    return MASAC(e.obs_dims, e.act_dims, e.state_dim, hidden=args.hidden, lr=args.lr, gamma=args.gamma,
                 tau=args.tau, alpha0=args.alpha0, autotune=args.autotune, device=args.device,
                 correction=args.replay if args.replay in ("is", "refer") else "none",
                 is_clip=args.is_clip, is_normalize=args.is_normalize, refer_c=args.refer_c,
                 refer_a=args.refer_a, refer_d=args.refer_d, refer_eta=args.refer_eta,
                 refer_beta0=args.refer_beta0)


class Run:
    """One training run: the env, learner, buffer and the loop's bookkeeping, all checkpointable."""

    def __init__(self, args, run_dir):
        self.args, self.dir = args, run_dir
        torch.manual_seed(args.seed)
        torch.set_num_threads(args.threads)
        self.env, self.eval_env = task_env(args), task_env(args)
        e = self.env
        self.learner = learner(args, e)
        self.buffer = ReplayBuffer(e.obs_dims, e.act_dims, e.state_dim, args.buffer_size, kind=ALGOS[args.algo],
                                   strategy=args.replay, zeta_target=args.zeta_target, kappa=args.kappa,
                                   alpha=args.per_alpha, eps=args.per_eps, beta0=args.per_beta0,
                                   beta_steps=max(1, args.steps - args.learning_starts), min_window=args.min_window,
                                   clamp_zeta=args.clamp_zeta, refresh_rows=args.refresh_rows,
                                   refresh_every=args.refresh_every,
                                   median_rows=args.median_rows, index=args.index, controller=args.controller,
                                   window_frac=args.window_frac, age_refresh=args.age_refresh,
                                   ladder_steps=args.ladder_steps, seed=args.seed)
        self.step, self.episode, self.episode_actions = 0, 0, []
        self.episode_return = np.zeros(e.n_agents)
        self.finished = []  # per-agent returns of episodes finished since the last row
        self.last_eval = (None, None, None)
        self.losses, self.dropped, self.diagnostics, self.fidelity = [], [], [], []
        self.stop_requested = None  # the name of the signal that asked the loop to stop
        self.saved_step = None

    # --- checkpoints ----------------------------------------------------------------------------

    def save(self):
        """buffer-<step>.npz, then checkpoint.pt naming it, each written atomically; older buffer
        files go only after checkpoint.pt is in place, so a crash at any point leaves a loadable pair."""
        buffer_file = f"buffer-{self.step}.npz"
        self.buffer.save(os.path.join(self.dir, buffer_file))
        state = dict(step=self.step, episode=self.episode, episode_actions=self.episode_actions, buffer_file=buffer_file,
                     episode_return=self.episode_return, finished=self.finished, last_eval=self.last_eval,
                     losses=self.losses, dropped=self.dropped, diagnostics=self.diagnostics, fidelity=self.fidelity,
                     learner=self.learner.checkpoint(), torch_rng=torch.get_rng_state(),
                     cuda_rng=torch.cuda.get_rng_state_all() if self.on_cuda() else None,
                     buffer_added=self.buffer.n_added)
        tmp = os.path.join(self.dir, "checkpoint.pt.tmp")
        torch.save(state, tmp)
        os.replace(tmp, os.path.join(self.dir, "checkpoint.pt"))
        for name in os.listdir(self.dir):
            if name.startswith("buffer-") and name != buffer_file:
                os.remove(os.path.join(self.dir, name))
        self.saved_step, self.saved_at = self.step, time.monotonic()

    def on_cuda(self):
        return torch.device(self.args.device).type == "cuda"

    def load(self):
        """Continue from checkpoint.pt and the buffer file it names. A damaged or missing file
        raises CheckpointError, saying which."""
        where = os.path.join(self.dir, "checkpoint.pt")
        try:
            state = torch.load(where, weights_only=False)
        except Exception as e:  # a truncated or foreign file fails in torch, zipfile or pickle
            raise CheckpointError(f"{where} cannot be read ({first_line(e)})") from None
        where = os.path.join(self.dir, state["buffer_file"])
        if not os.path.isfile(where):
            raise CheckpointError(f"{where}, which checkpoint.pt names, is missing")
        try:
            self.buffer = ReplayBuffer.load(where)
        except Exception as e:  # truncated: BadZipFile, EOFError, KeyError, ValueError
            raise CheckpointError(f"{where} cannot be read ({first_line(e)})") from None
        if self.buffer.n_added != state["buffer_added"]:
            raise CheckpointError(f"{where} and checkpoint.pt are from different steps")
        self.learner.load_checkpoint(state["learner"])
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") is not None and self.on_cuda():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        keys = ("step", "episode", "episode_actions", "episode_return", "finished", "last_eval", "losses",
                "dropped", "diagnostics", "fidelity")
        if set(keys) - set(state):
            raise CheckpointError(f"{self.dir}/checkpoint.pt was written by another version of run.py "
                                  f"(it lacks {sorted(set(keys) - set(state))})")
        for key in keys:
            setattr(self, key, state[key])
        self.saved_step = self.step

    def start_episode(self):
        """Reset to this episode's seed and replay the actions it has taken so far (after a resume)."""
        self.obs, self.state = self.env.reset(seed=episode_seed(self.args.seed, self.episode))
        for actions in self.episode_actions:
            self.obs, self.state, *_ = self.env.step(actions)

    # --- the loop -------------------------------------------------------------------------------

    def train(self, progress=None):
        """Run until --steps, --stop-at or a stop request; always ends with a checkpoint."""
        args, buf, learner = self.args, self.buffer, self.learner
        stop = min(args.steps, args.stop_at or args.steps)
        self.start_episode()
        clock, clock_step = time.perf_counter(), self.step
        self.saved_at = time.monotonic()
        while self.step < stop and not self.stop_requested:
            # --- act, and store what the policy did with the snapshot psi of the policy that did it;
            # before learning starts that is the initial actors (the README's "Departures")
            with one_thread():  # batch 1: more threads only add their start-up
                actions, psi = learner.act(self.obs)
            next_obs, next_state, rew, terminated, truncated = self.env.step(actions)
            # next_obs is the real final observation when the episode ends, truncated or not
            buf.add(self.obs, actions, rew, next_obs, self.state, next_state, terminated, psi)
            self.episode_actions.append(actions)
            self.episode_return += rew
            self.obs, self.state = next_obs, next_state
            self.step += 1
            # --- episode end: the next episode starts from its own seed
            if terminated or truncated:
                self.finished.append(self.episode_return)
                self.episode, self.episode_actions, self.episode_return = self.episode + 1, [], np.zeros(len(rew))
                self.start_episode()

            # --- learn: one update per environment step, Algorithm 1's replay around it
            if self.step > args.learning_starts:
                self.learn()
            # --- evaluate the deterministic policy, log, checkpoint
            # a row follows every evaluation too, so that none is overwritten before it is logged
            evaluated = self.step % args.eval_every == 0 or self.step == args.steps
            if evaluated:
                with one_thread():
                    self.last_eval = (self.step, *evaluate(learner, self.eval_env, args.seed, args.eval_episodes))
            if evaluated or self.step % args.log_every == 0:
                elapsed = time.perf_counter() - clock
                self.log_row(elapsed, self.step - clock_step)
                clock, clock_step = time.perf_counter(), self.step
                if progress is not None:
                    progress.set_postfix_str(self.postfix(), refresh=False)
            # wall time decides too, so that a kill -9 loses at most --checkpoint-minutes of work
            if (self.step % args.checkpoint_every == 0
                    or time.monotonic() - self.saved_at >= 60 * args.checkpoint_minutes):
                self.save()
            if progress is not None:
                progress.update(1)
        if self.saved_step != self.step:
            self.save()

    def learn(self):
        """One MASAC update and the buffer's side of it (Algorithm 1, one pass of the loop)."""
        buf, learner = self.buffer, self.learner
        buf.update_radius()
        batch = buf.sample(self.args.batch_size)
        cached = buf.drift[batch.idx] if buf.windowed else None  # the drift the window chose these rows by
        mask = None
        if self.args.strict_window:
            _, psi_now = learner.act(batch.obs, deterministic=True)  # every agent in one stacked pass
            mask = buf.consistent(batch.idx, psi_now)
            self.dropped.append(1.0 - float(mask.mean()))
        refer = self.args.replay == "refer"
        out = learner.update(batch, weights=batch.weights, mask=mask, far_fraction=buf.far_fraction() if refer else None)
        fresh = buf.update(batch.idx, td_error=out["td_error"], psi_new=None if mask is not None else out["psi_new"])
        if mask is not None:  # consistent() has just refreshed the batch's drift
            fresh = buf.drift[batch.idx]
        fidelity = window_fidelity(cached, fresh, buf.zeta_eff) if buf.windowed else (float("nan"),) * 2
        self.fidelity.append([*fidelity, *(float(p["log_std"].mean()) for p in out["psi_new"] if "log_std" in p)])
        if refer:
            buf.set_far(batch.idx, out["far"])
        if buf.windowed:  # only pc and pcper read the cached drift of rows they did not just replay
            buf.refresh_drift(learner.snapshots, joint=True)  # every agent in one stacked pass
        # per-agent lists, averaged when a row is logged; matd3: no actor loss on a critic-only step,
        # and no entropy coefficient
        self.losses.append((out["critic_loss"], out["actor_loss"], out.get("alpha")))
        if self.args.replay == "is":
            self.diagnostics.append([np.mean(out[k]) for k in ("is_weight_mean", "is_weight_max", "is_ess")])

    def log_row(self, elapsed, steps):
        s = self.buffer.stats()
        finished = np.mean(self.finished, axis=0) if self.finished else None
        losses = self.losses
        actor_losses = [a for _, a, _ in losses if a is not None]
        alphas = [a for *_, a in losses if a is not None]
        alphas = np.mean(alphas, axis=0) if alphas else [float("nan")] * self.env.n_agents
        row = dict(step=self.step, episodes=self.episode,
                   episode_return_mean=float(finished.mean()) if finished is not None else None,
                   episode_return_sum=float(finished.sum()) if finished is not None else None,
                   eval_step=self.last_eval[0], eval_return_mean=self.last_eval[1], eval_return_sum=self.last_eval[2],
                   critic_loss=float(np.mean([c for c, _, _ in losses])) if losses else None,
                   actor_loss=float(np.mean(actor_losses)) if actor_losses else None,
                   zeta=s["zeta"], zeta_eff=s["zeta_eff"], window_frac=s["window_frac"],
                   median_drift=s["median_drift"], replay_age=s["sample_age"],
                   drift_staleness=s["sample_drift_staleness"],
                   strict_dropped=float(np.mean(self.dropped)) if self.dropped else None)
        if self.args.algo == "masac":
            row.update({f"alpha_{i}": float(a) for i, a in enumerate(alphas)})
        with np.errstate(all="ignore"), warnings.catch_warnings():  # a column of nan (no drift yet) stays nan
            warnings.simplefilter("ignore", RuntimeWarning)
            spreads = self.env.n_agents if self.args.algo == "masac" else 0  # log_std_i: MASAC's Gaussians only
            fidelity = np.nanmean(self.fidelity, axis=0) if self.fidelity else [None] * (2 + spreads)
        row.update({f"log_std_{i}": v for i, v in enumerate(fidelity[2:])})
        if self.buffer.windowed:  # how faithful the window is: see the README's progress.csv columns
            n = self.buffer.size
            p10, p50, p90 = (float(p) for p in np.percentile(self.buffer.drift[:n], [10, 50, 90]))
            row.update(window_rows=s["window_size"], window_violation=fidelity[0], drift_lag=fidelity[1],
                       drift_p10=p10, drift_p50=p50, drift_p90=p90)
        if self.args.replay == "is":  # the weights over the rows since the last row, mean over agents
            d = np.mean(self.diagnostics, axis=0) if self.diagnostics else [None] * 3
            row.update(is_weight_mean=d[0], is_weight_max=d[1], is_ess=d[2])
        if self.args.replay == "refer":
            row.update(refer_c_max=self.learner.c_max())
            row.update({f"refer_beta_{i}": b for i, b in enumerate(self.learner.refer_beta.tolist())})
            row.update({f"refer_far_{i}": float(f) for i, f in enumerate(self.buffer.far_fraction())})
        path = os.path.join(self.dir, "progress.csv")
        new = not os.path.exists(path)
        with open(path, "a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(list(row))
            writer.writerow([fmt(v) for v in row.values()])
        timing = os.path.join(self.dir, "timing.csv")
        new = not os.path.exists(timing)
        with open(timing, "a", newline="") as f:
            if new:
                f.write("step,seconds,steps_per_s\n")
            f.write(f"{self.step},{elapsed:.3f},{steps / max(elapsed, 1e-9):.2f}\n")
        self.finished, self.losses, self.dropped, self.diagnostics, self.fidelity = [], [], [], [], []

    def postfix(self):
        s = self.buffer.stats()
        ev = self.last_eval[1]
        text = f"eval {ev:.2f}" if ev is not None else "eval -"
        if self.buffer.windowed:
            text += f" zeta {s['zeta']:.3g} window {s['window_frac']:.2f}"
        return text


@contextlib.contextmanager
def one_thread():
    """torch on one thread inside the block, as many as before after it."""
    threads = torch.get_num_threads()
    if threads > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if threads > 1:
            torch.set_num_threads(threads)


def window_fidelity(cached, fresh, zeta_eff):
    """Definition 1 on a replayed batch: the fraction of rows whose drift against the policy now,
    fresh (B,), is above the radius zeta_eff they were sampled under, and the median of
    cached / fresh drift over the rows with fresh drift > 0 (nan without any)."""
    violation = np.count_nonzero(fresh > zeta_eff) / len(fresh)
    moved = fresh > 0
    ratio = np.sort(cached[moved] / fresh[moved])  # one sort: np.median costs several times more on a batch
    k = len(ratio)
    lag = (float(ratio[(k - 1) // 2]) + float(ratio[k // 2])) / 2 if k else float("nan")
    return violation, lag


class CheckpointError(Exception):
    """A run folder's checkpoint or buffer file is missing or damaged."""


def first_line(error):
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


def truncate_csv(path, step):
    """Drop the rows after `step` (written after the checkpoint a resume starts from), and a last
    line that a kill cut short: it has no newline, and its step may read as an earlier one."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        lines = f.read().splitlines(keepends=True)
    complete = [line for line in lines if line.endswith("\n")]
    keep = complete[:1] + [line for line in complete[1:] if int(line.split(",", 1)[0]) <= step]
    with open(path, "w", newline="") as f:
        f.writelines(keep)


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
                                    "resume": run_dir, "seeds": None, "workers": 1, "ray": None})
    check_args(parser, resumed)  # a hand-edited config.json gets the same checks as the command line
    return resumed, saved


def train_run(parser, args, argv):
    """One run, new or resumed, to its budget or a stop request; returns the Run."""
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
        write_json(os.path.join(run_dir, "config.json"), single_run_config(args))
    elif os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
        try:
            run.load()
        except CheckpointError as e:
            parser.error(f"--resume {run_dir}: {e}")
        if args.steps < run.step:
            parser.error(f"--resume {run_dir}: --steps {args.steps} is below the {run.step} steps the run has made")
        truncate_csv(os.path.join(run_dir, "progress.csv"), run.step)
        truncate_csv(os.path.join(run_dir, "timing.csv"), run.step)
    else:  # stopped before its first checkpoint: the same run, from step 0
        print(f"{run_dir} has no checkpoint: starting the run over there", file=sys.stderr)
        for name in os.listdir(run_dir):
            if name in ("progress.csv", "timing.csv", "checkpoint.pt.tmp") or name.startswith("buffer-"):
                os.remove(os.path.join(run_dir, name))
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
        progress = tqdm(total=args.steps, initial=run.step, unit="step", dynamic_ncols=True)
    try:
        run.train(progress)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if progress is not None:
            progress.close()
    if run.step < args.steps:
        why = f" ({run.stop_requested})" if run.stop_requested else ""
        print(f"stopped at step {run.step}{why}, checkpoint written; continue with: "
              f"python run.py --resume {run_dir}", file=sys.stderr)
    else:
        _, mean, total = run.last_eval
        print(f"done: {run_dir}: step {run.step}, last evaluation return {mean:.3f} per agent "
              f"({total:.3f} summed)", file=sys.stderr)
    return run


def read_config(path):
    """A run's config.json: every setting of the run."""
    with open(path) as f:
        config = json.load(f)
    if not isinstance(config, dict):
        raise ValueError(f"expected a JSON object of settings; got {type(config).__name__}")
    return {**LATER_SETTINGS, **config}


def write_json(path, data):
    """Write data to path atomically: a crash leaves the old file or the new one, never half of one."""
    with open(f"{path}.tmp", "w") as f:
        json.dump(data, f, indent=1)
    os.replace(f"{path}.tmp", path)


def single_run_config(args):
    """What config.json records: every setting of one run (not how it was launched)."""
    launch = ("resume", "stop_at", "checkpoint_minutes", "progress", "seeds", "workers", "ray")
    config = {k: v for k, v in vars(args).items() if k not in launch}
    config["env_option"] = [list(o) for o in config["env_option"]]
    config["drift"] = ALGOS[args.algo]  # the buffer's drift kind: KL (gaussian) or L2 (deterministic)
    return config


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


def checkpoint_step(run_dir):
    """The step of run_dir's checkpoint: 0 without one, or with one that cannot be read (resuming
    it then says what is wrong)."""
    try:
        return torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["step"]
    except Exception:  # missing, truncated or foreign
        return 0


def find_run(args):
    """An earlier run folder of this exact experiment (any budget), or None."""
    config = single_run_config(args)
    prefix = f"{args.env}__{args.replay}__{args.seed}__"
    if not os.path.isdir(args.runs_dir):
        return None
    for name in sorted(os.listdir(args.runs_dir)):
        path = os.path.join(args.runs_dir, name, "config.json")
        if name.startswith(prefix) and os.path.isfile(path):
            try:
                saved = read_config(path)
            except (OSError, ValueError):
                print(f"warning: {path} cannot be read; that folder is not reused", file=sys.stderr)
                continue
            saved["env_option"] = [list(o) for o in saved["env_option"]]
            if same_experiment(saved, config):
                return os.path.join(args.runs_dir, name)
    return None


def same_experiment(a, b):
    """Two configs describe the same experiment: the budget may grow, the folder may have moved, and
    settings that the run does not read (a uniform run's refresh, say) may differ."""
    parser = build_parser()
    dest = {o: act.dest for act in parser._actions for o in act.option_strings}
    differ_freely = {"steps", "runs_dir"} | {dest[f] for f in unread(a) | unread(b)}
    return {k: v for k, v in a.items() if k not in differ_freely} == {k: v for k, v in b.items() if k not in differ_freely}


def run_grid(parser, args, argv):
    """Every strategy x seed of the grid, one run folder each: complete runs are skipped,
    interrupted ones resumed; then the report. Returns the report folder."""
    # absolute paths: a worker process or Ray task may start elsewhere
    args.runs_dir = os.path.abspath(args.runs_dir)
    jobs, checked = [], []
    base = strip_flags(argv, ("--replay", "--seeds", "--seed", "--workers", "--ray", "--runs-dir"), switches(parser))
    base += ["--runs-dir", args.runs_dir]
    if args.threads is None:  # a grid fills the cores with one process per worker, not threads
        args.threads = 1
        base += ["--threads", "1"]
    planned = []
    for replay in args.replay:
        for seed in (args.seeds if args.seeds is not None else [args.seed]):
            job = base + ["--replay", replay, "--seed", str(seed)]
            job_args = parser.parse_args(job)
            job_args.replay = replay
            check_args(parser, job_args)
            checked.append(job_args)
            # a grid's flag goes only to the runs that read it: the others record their defaults
            planned.append((replay, strip_flags(job, sorted(unread(job_args)), switches(parser))))
    refuse_unread(parser, checked, given_flags(parser, argv))
    for replay, job in planned:
        job_args = parser.parse_args(job)
        job_args.replay = replay
        check_args(parser, job_args)
        existing = find_run(job_args)
        done = checkpoint_step(existing) if existing else 0
        if existing and done >= job_args.steps:
            print(f"skip {existing}: complete ({done} steps)", file=sys.stderr)
            continue
        jobs.append(["--resume", existing, "--steps", str(job_args.steps),
                     "--checkpoint-minutes", str(job_args.checkpoint_minutes)] if existing else job)
    where = f"on Ray ({args.ray})" if args.ray else f"{args.workers} at a time"
    print(f"grid: {len(jobs)} run(s) to do, {where}", file=sys.stderr)
    commands = [[sys.executable, os.path.abspath(__file__), *job, "--no-progress"] for job in jobs]
    stopped = False
    if args.ray:
        codes = run_on_ray(commands, args.ray, args.threads)
    elif args.workers > 1:
        codes, stopped = run_processes(commands, args.workers)
    else:
        codes = []
        for job in jobs:
            one = train_run(parser, parser.parse_args(job), job)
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
    out = report.write_report(args.runs_dir, os.path.join(args.runs_dir, "report"))
    print(f"grid: report written to {out}", file=sys.stderr)
    return out


def run_processes(commands, workers):
    """Each command as a child process, `workers` at a time; returns their exit codes and whether a
    Ctrl-C or SIGTERM stopped the grid. A stop is passed on to the running children as SIGTERM
    (each checkpoints and exits), and no further command starts."""
    import threading
    from concurrent.futures import ThreadPoolExecutor
    live, lock, stop = set(), threading.Lock(), threading.Event()

    def one(command):
        with lock:
            if stop.is_set():
                return None
            child = subprocess.Popen(command)
            live.add(child)
        code = child.wait()
        with lock:
            live.discard(child)
        return code

    def request_stop(signum, frame):
        stop.set()
        with lock:
            for child in live:
                child.terminate()
    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with ThreadPoolExecutor(workers) as pool:
            codes = list(pool.map(one, commands))
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return codes, stop.is_set()


def run_on_ray(commands, address, threads):
    """Each command as a Ray task holding `threads` CPUs; returns their exit codes. On a cluster
    of several machines, the project and --runs-dir must sit at the same path on every node."""
    try:
        import ray
    except ImportError:
        raise SystemExit('--ray needs Ray: pip install ".[ray]"')
    ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=threads)(lambda command: subprocess.run(command).returncode)
        return ray.get([task.remote(c) for c in commands])
    finally:
        ray.shutdown()


def random_play(argv):
    """Measure the return of uniform-random actions on a task's evaluation episodes and write it to
    OUT/<task>.json, the report's random-play reference; an existing file is kept unless --overwrite."""
    p = Parser(prog="run.py random", description=" ".join(random_play.__doc__.split()))
    p.add_argument("--env", choices=list(TASKS), required=True, help="the task")
    p.add_argument("--episodes", type=positive(int), default=200, help="episodes (default: 200)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the evaluation seed and the actions' (default: 0)")
    p.add_argument("--out", default=report.RANDOM_DIR, help="the folder for <task>.json (default: results/random)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing <task>.json")
    a = p.parse_args(argv)
    path = os.path.join(a.out, f"{a.env}.json")
    if os.path.exists(path) and not a.overwrite:
        p.error(f"{path} exists already (it may be a committed result): give another --out, or --overwrite")
    env, rng = make_env(a.env), np.random.default_rng(a.seed)
    returns = episode_returns(lambda obs: [rng.uniform(-1, 1, d).astype(np.float32) for d in env.act_dims],
                              env, a.seed, a.episodes)
    result = dict(env=a.env, episodes=a.episodes, seed=a.seed,
                  policy="every action dimension uniform in [-1, 1] (the actor's range), each step",
                  command=f"python run.py random --env {a.env} --episodes {a.episodes} --seed {a.seed}",
                  **{"return": {agg: dict(mean=float(r.mean()), std=float(r.std(ddof=1)))
                                for agg, r in (("mean", returns.mean(1)), ("sum", returns.sum(1)))}})
    os.makedirs(a.out, exist_ok=True)
    write_json(path, result)
    print(f"random play on {a.env}: {result['return']['mean']['mean']:.3f} per agent over {a.episodes} "
          f"episodes; written to {path}", file=sys.stderr)
    return path


def evaluate_run(argv):
    """Evaluate the deterministic policy of a run's checkpoint on --episodes evaluation episodes, as
    training-time evaluation does; the run folder is only read."""
    p = Parser(prog="run.py evaluate", description=" ".join(evaluate_run.__doc__.split()),
               formatter_class=HelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (config.json and checkpoint.pt)")
    p.add_argument("--episodes", type=positive(int), default=100, help="evaluation episodes")
    p.add_argument("--seed", type=non_negative_int, default=None,
                   help="the evaluation episodes' seed (default: the run's, i.e. the episodes it was evaluated on)")
    p.add_argument("--out", default=None, metavar="FILE.json", help="also write the figures to this new file")
    a = p.parse_args(argv)
    config_path, checkpoint = (os.path.join(a.run_dir, name) for name in ("config.json", "checkpoint.pt"))
    if not os.path.isfile(config_path):
        p.error(f"RUN_DIR {a.run_dir}: needs config.json there (a run folder)")
    if not os.path.isfile(checkpoint):
        p.error(f"RUN_DIR {a.run_dir}: has no checkpoint.pt to evaluate (checkpoints are not committed with results)")
    if a.out is not None and os.path.exists(a.out):
        p.error(f"--out {a.out} exists already; name a new file")
    if a.out is not None and os.path.abspath(a.out).startswith(os.path.abspath(a.run_dir) + os.sep):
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
    per_agent = episode_returns(lambda obs: policy.act(obs, deterministic=True)[0], env, seed, a.episodes)
    result = dict(run_dir=a.run_dir, step=int(state["step"]), env=config["env"], episodes=a.episodes, seed=seed,
                  command=f"python run.py evaluate {a.run_dir} --episodes {a.episodes} --seed {seed}")
    for aggregation, returns in (("mean", per_agent.mean(1)), ("sum", per_agent.sum(1))):
        result[aggregation] = episode_summary(returns)
    m = result["mean"]
    print(f"{a.run_dir} at step {result['step']}, {a.episodes} episodes (seed {seed}): return per agent "
          f"{m['mean']:.3f}, per-episode std {m['std']:.3f}, 95 % interval [{m['low']:.3f}, {m['high']:.3f}]; "
          f"summed over agents {result['sum']['mean']:.3f}")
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
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["report"]:
        return report.main(argv[1:])
    if argv[:1] == ["random"]:
        return random_play(argv[1:])
    if argv[:1] == ["evaluate"]:
        return evaluate_run(argv[1:])
    parser = build_parser()
    argv = ray_address_apart(argv)
    args = parser.parse_args(argv)
    if args.resume:
        return train_run(parser, args, argv).dir
    check_launch(parser, args, argv)
    if len(args.replay) > 1 or args.seeds is not None:
        return run_grid(parser, args, argv)
    return train_run(parser, args, argv).dir


if __name__ == "__main__":
    main()
