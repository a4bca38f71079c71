"""Train and evaluate MASAC with a replay strategy on one of the paper's tasks.

    python run.py --env spread                      # MASAC + PC-PER, the paper's settings and budget
    python run.py --env hopper --replay uniform --steps 50000 --seed 3
    python run.py --resume runs/spread__pcper__0__20261213-120000

Each run writes runs/<env>__<replay>__<seed>__<time>/: config.json, progress.csv (one row per
--log-every steps; identical for the same seed on the same machine), timing.csv (wall-clock
throughput, kept apart so progress.csv stays reproducible), checkpoint.pt and buffer-<step>.npz.
Ctrl-C (or --stop-at) stops cleanly; --resume continues exactly where the run stopped.
"""

import argparse
import csv
import json
import math
import os
import signal
import sys
import time

import numpy as np
import torch

from envs import TASKS, make_env
from masac import MASAC
from pcper import STRATEGIES, ReplayBuffer

BUDGETS = {"spread": 400_000, "multiwalker": 300_000, "halfcheetah": 400_000, "hopper": 400_000, "pusher": 300_000}


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2, no usage dump or traceback
        self.exit(2, f"{self.prog}: error: {message}\n")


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


def build_parser():
    p = Parser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    a = p.add_argument
    a("--env", choices=list(TASKS), default="spread", help="the task")
    a("--env-option", type=env_option, action="append", default=[], metavar="KEY=VALUE",
      help="a task option, e.g. N=4 or max_cycles=50 (spread), n_walkers=4, agent_obsk=2")
    a("--replay", choices=list(STRATEGIES), default="pcper", help="the replay strategy")
    a("--steps", "--total-timesteps", dest="steps", type=positive(int), default=None,
      help="environment steps (default: the paper's budget for the task)")
    a("--seed", type=non_negative_int, default=0, help="seeds the env, the networks and the buffer")
    a("--eval-every", type=positive(int), default=5000, help="evaluate the deterministic policy every this many steps")
    a("--eval-episodes", type=positive(int), default=10, help="episodes per evaluation")
    a("--log-every", type=positive(int), default=1000, help="steps between progress.csv rows")
    a("--checkpoint-every", type=positive(int), default=50_000, help="steps between checkpoints")
    a("--batch-size", type=positive(int), default=128, help="minibatch size")
    a("--buffer-size", type=positive(int), default=5_000_000, help="replay capacity")
    a("--learning-starts", type=non_negative_int, default=5000,
      help="steps collected by the initial actors before the first update")
    a("--learning-rate", "--lr", dest="lr", type=positive(float), default=1e-3, help="Adam learning rate")
    a("--gamma", type=positive(float), default=0.99, help="discount")
    a("--tau", type=positive(float), default=0.005, help="Polyak coefficient of the target critics")
    a("--hidden", type=positive(int), default=256, help="units in each of the two hidden layers")
    a("--alpha", dest="alpha0", type=positive(float), default=1.0, help="initial entropy coefficient")
    a("--no-autotune", dest="autotune", action="store_false", help="keep alpha fixed")
    a("--zeta-target", type=positive(float), default=0.04, help="PC-PER target drift")
    a("--kappa", type=float, default=3.0, help="PC-PER radius factor (> 1)")
    a("--per-alpha", type=float, default=0.6, help="priority exponent alpha (>= 0)")
    a("--per-eps", type=positive(float), default=1e-6, help="priority offset eps")
    a("--per-beta0", type=float, default=None, help="PER importance weights from beta0 annealed to 1 (off by default)")
    a("--min-window", type=non_negative_int, default=None, help="smallest window (default: the batch size; 0 = off)")
    a("--no-clamp", dest="clamp_zeta", action="store_false", help="let zeta leave the drift range (the paper's bare rule)")
    a("--refresh-rows", type=refresh_rows, default=256, help="rows whose drift is recomputed per update, or 'all'")
    a("--median-rows", type=positive(int), default=4096, help="rows the controller's median is taken over")
    a("--is-clip", type=positive(float), default=None, help="IS: truncate the weights at this value (default: no truncation)")
    a("--is-no-normalize", dest="is_normalize", action="store_false", help="IS: do not self-normalise the weights over the batch")
    a("--refer-c", type=positive(float), default=4.0, help="ReF-ER: C in c_max(t) = 1 + C / (1 + A t)")
    a("--refer-a", type=positive(float), default=5e-7, help="ReF-ER: A in c_max(t)")
    a("--refer-d", type=positive(float), default=0.1, help="ReF-ER: target far-policy fraction D")
    a("--refer-eta", type=positive(float), default=1e-4, help="ReF-ER: beta's step size eta")
    a("--refer-beta0", type=float, default=0.3, help="ReF-ER: initial beta, in [0, 1]")
    a("--strict-window", action="store_true",
      help="drop batch rows whose fresh drift is above zeta_eff (Definition 1 exactly); logs the fraction dropped")
    a("--device", default="cpu", help="torch device: cpu, or cuda when present")
    a("--threads", type=positive(int), default=1, help="torch CPU threads")
    a("--runs-dir", default="runs", help="where run folders go")
    a("--resume", metavar="RUN_DIR", default=None, help="continue the run in RUN_DIR (other flags but --steps and --stop-at are ignored)")
    a("--stop-at", type=positive(int), default=None, help="stop cleanly after this step, as Ctrl-C would; resumable")
    a("--no-progress", dest="progress", action="store_false", help="no progress bar")
    return p


def check_args(parser, args):
    """What argparse's types cannot see; failures are one-line errors with exit status 2."""
    if not 0 <= args.refer_beta0 <= 1:
        parser.error(f"--refer-beta0 must be in [0, 1]; got {args.refer_beta0}")
    if not args.kappa > 1:
        parser.error(f"--kappa must be > 1; got {args.kappa}")
    if not args.per_alpha >= 0:
        parser.error(f"--per-alpha must be >= 0; got {args.per_alpha}")
    if args.per_beta0 is not None and not 0 <= args.per_beta0 <= 1:
        parser.error(f"--per-beta0 must be in [0, 1]; got {args.per_beta0}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: no CUDA device is available here")
    if args.batch_size > args.buffer_size:
        parser.error(f"--batch-size {args.batch_size} is larger than --buffer-size {args.buffer_size}")
    if args.steps is None:
        args.steps = BUDGETS[args.env]
    unknown = {k for k, _ in args.env_option} - set(TASKS[args.env])
    if unknown:
        parser.error(f"--env-option {sorted(unknown)} not known for --env {args.env}; allowed: {sorted(TASKS[args.env])}")


def episode_seed(seed, episode):
    """Every episode starts from its own seed, so a resumed run can rebuild the env exactly."""
    return (seed * 1_000_003 + episode) % 2**31


def evaluate(learner, env, seed, episodes):
    """Mean over episodes of the per-agent episode return, as (mean over agents, sum over agents)."""
    totals = []
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed + 7919, k))  # the same episodes at every evaluation
        ret, done = np.zeros(env.n_agents), False
        while not done:
            actions, _ = learner.act(obs, deterministic=True)
            obs, _, rew, terminated, truncated = env.step(actions)
            ret += rew
            done = terminated or truncated
        totals.append(ret)
    totals = np.mean(totals, axis=0)
    return float(totals.mean()), float(totals.sum())


def fmt(x):
    """A CSV cell: empty for missing values, 6 significant digits for floats."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return f"{x:.6g}" if isinstance(x, float) else str(x)


class Run:
    """One training run: the env, learner, buffer and the loop's bookkeeping, all checkpointable."""

    def __init__(self, args, run_dir):
        self.args, self.dir = args, run_dir
        torch.manual_seed(args.seed)
        torch.set_num_threads(args.threads)
        options = dict(args.env_option)
        self.env = make_env(args.env, **options)
        self.eval_env = make_env(args.env, **options)
        e = self.env
        self.learner = MASAC(e.obs_dims, e.act_dims, e.state_dim, hidden=args.hidden, lr=args.lr, gamma=args.gamma,
                             tau=args.tau, alpha0=args.alpha0, autotune=args.autotune, device=args.device,
                             correction=args.replay if args.replay in ("is", "refer") else "none",
                             is_clip=args.is_clip, is_normalize=args.is_normalize, refer_c=args.refer_c,
                             refer_a=args.refer_a, refer_d=args.refer_d, refer_eta=args.refer_eta,
                             refer_beta0=args.refer_beta0)
        self.buffer = ReplayBuffer(e.obs_dims, e.act_dims, e.state_dim, args.buffer_size, kind="gaussian",
                                   strategy=args.replay, zeta_target=args.zeta_target, kappa=args.kappa,
                                   alpha=args.per_alpha, eps=args.per_eps, beta0=args.per_beta0,
                                   beta_steps=max(1, args.steps - args.learning_starts), min_window=args.min_window,
                                   clamp_zeta=args.clamp_zeta, refresh_rows=args.refresh_rows,
                                   median_rows=args.median_rows, seed=args.seed)
        self.step, self.episode, self.episode_actions = 0, 0, []
        self.episode_return = np.zeros(e.n_agents)
        self.finished = []  # per-agent returns of episodes finished since the last row
        self.last_eval = (None, None, None)
        self.losses, self.dropped, self.diagnostics = [], [], []
        self.stop_requested = False

    # --- checkpoints ----------------------------------------------------------------------------

    def save(self):
        """buffer-<step>.npz, then checkpoint.pt naming it, each written atomically; older buffer
        files go only after checkpoint.pt is in place, so a crash at any point leaves a loadable pair."""
        buffer_file = f"buffer-{self.step}.npz"
        self.buffer.save(os.path.join(self.dir, buffer_file))
        state = dict(step=self.step, episode=self.episode, episode_actions=self.episode_actions, buffer_file=buffer_file,
                     episode_return=self.episode_return, finished=self.finished, last_eval=self.last_eval,
                     losses=self.losses, dropped=self.dropped, diagnostics=self.diagnostics,
                     learner=self.learner.checkpoint(),
                     torch_rng=torch.get_rng_state(), buffer_added=self.buffer.n_added)
        tmp = os.path.join(self.dir, "checkpoint.pt.tmp")
        torch.save(state, tmp)
        os.replace(tmp, os.path.join(self.dir, "checkpoint.pt"))
        for name in os.listdir(self.dir):
            if name.startswith("buffer-") and name != buffer_file:
                os.remove(os.path.join(self.dir, name))

    def load(self):
        state = torch.load(os.path.join(self.dir, "checkpoint.pt"), weights_only=False)
        self.buffer = ReplayBuffer.load(os.path.join(self.dir, state["buffer_file"]))
        if self.buffer.n_added != state["buffer_added"]:
            raise RuntimeError(f"{self.dir}: {state['buffer_file']} and checkpoint.pt are from different steps")
        self.learner.load_checkpoint(state["learner"])
        torch.set_rng_state(state["torch_rng"])
        for key in ("step", "episode", "episode_actions", "episode_return", "finished", "last_eval", "losses",
                    "dropped", "diagnostics"):
            setattr(self, key, state[key])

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
        while self.step < stop and not self.stop_requested:
            # act with the current policy and store what it did, with the snapshot that did it;
            # before learning starts this is the initial actors (SPEC.md section 6)
            actions, psi = learner.act(self.obs)
            next_obs, next_state, rew, terminated, truncated = self.env.step(actions)
            # next_obs is the real final observation when the episode ends, truncated or not
            buf.add(self.obs, actions, rew, next_obs, self.state, next_state, terminated, psi)
            self.episode_actions.append(actions)
            self.episode_return += rew
            self.obs, self.state = next_obs, next_state
            self.step += 1
            if terminated or truncated:
                self.finished.append(self.episode_return)
                self.episode, self.episode_actions, self.episode_return = self.episode + 1, [], np.zeros(len(rew))
                self.start_episode()

            if self.step > args.learning_starts:
                self.learn()
            if self.step % args.eval_every == 0 or self.step == args.steps:
                self.last_eval = (self.step, *evaluate(learner, self.eval_env, args.seed, args.eval_episodes))
            if self.step % args.log_every == 0 or self.step == args.steps:
                elapsed = time.perf_counter() - clock
                self.log_row(elapsed, self.step - clock_step)
                clock, clock_step = time.perf_counter(), self.step
                if progress is not None:
                    progress.set_postfix_str(self.postfix(), refresh=False)
            if self.step % args.checkpoint_every == 0:
                self.save()
            if progress is not None:
                progress.update(1)
        if self.step % args.checkpoint_every:
            self.save()

    def learn(self):
        """One MASAC update and the buffer's side of it (Algorithm 1, one pass of the loop)."""
        buf, learner = self.buffer, self.learner
        buf.update_radius()
        batch = buf.sample(self.args.batch_size)
        mask = None
        if self.args.strict_window:
            mask = buf.consistent(batch.idx, [learner.psi(i, o) for i, o in enumerate(batch.obs)])
            self.dropped.append(1.0 - float(mask.mean()))
        refer = self.args.replay == "refer"
        out = learner.update(batch, weights=batch.weights, mask=mask, far_fraction=buf.far_fraction() if refer else None)
        buf.update(batch.idx, td_error=out["td_error"], psi_new=None if mask is not None else out["psi_new"])
        if refer:
            buf.set_far(batch.idx, out["far"])
        buf.refresh_drift(learner.psi)
        self.losses.append((np.mean(out["critic_loss"]), np.mean(out["actor_loss"]), out["alpha"]))
        if self.args.replay == "is":
            self.diagnostics.append([np.mean(out[k]) for k in ("is_weight_mean", "is_weight_max", "is_ess")])

    def log_row(self, elapsed, steps):
        s = self.buffer.stats()
        finished = np.mean(self.finished, axis=0) if self.finished else None
        losses = self.losses
        alphas = np.mean([a for *_, a in losses], axis=0) if losses else [float("nan")] * self.env.n_agents
        row = dict(step=self.step, episodes=self.episode,
                   episode_return_mean=float(finished.mean()) if finished is not None else None,
                   episode_return_sum=float(finished.sum()) if finished is not None else None,
                   eval_step=self.last_eval[0], eval_return_mean=self.last_eval[1], eval_return_sum=self.last_eval[2],
                   critic_loss=float(np.mean([c for c, _, _ in losses])) if losses else None,
                   actor_loss=float(np.mean([a for _, a, _ in losses])) if losses else None,
                   zeta=s["zeta"], zeta_eff=s["zeta_eff"], window_frac=s["window_frac"],
                   median_drift=s["median_drift"], replay_age=s["sample_age"],
                   drift_staleness=s["sample_drift_staleness"],
                   strict_dropped=float(np.mean(self.dropped)) if self.dropped else None)
        row.update({f"alpha_{i}": float(a) for i, a in enumerate(alphas)})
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
        self.finished, self.losses, self.dropped, self.diagnostics = [], [], [], []

    def postfix(self):
        s = self.buffer.stats()
        ev = self.last_eval[1]
        text = f"eval {ev:.2f}" if ev is not None else "eval -"
        if self.buffer.windowed:
            text += f" zeta {s['zeta']:.3g} window {s['window_frac']:.2f}"
        return text


def truncate_csv(path, step):
    """Drop progress rows after `step` (written after the checkpoint a resume starts from)."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    keep = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= step]
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(keep)


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume:
        run_dir = args.resume
        if not all(os.path.isfile(os.path.join(run_dir, f)) for f in ("config.json", "checkpoint.pt")):
            parser.error(f"--resume {run_dir}: needs config.json and checkpoint.pt there")
        with open(os.path.join(run_dir, "config.json")) as f:
            saved = json.load(f)
        saved["env_option"] = [tuple(o) for o in saved["env_option"]]
        args = argparse.Namespace(**{**saved, "steps": args.steps or saved["steps"], "stop_at": args.stop_at,
                                     "progress": args.progress, "resume": run_dir})
    else:
        check_args(parser, args)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = os.path.join(args.runs_dir, f"{args.env}__{args.replay}__{args.seed}__{stamp}")
        os.makedirs(run_dir, exist_ok=False)
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump({k: v for k, v in vars(args).items() if k not in ("resume", "stop_at", "progress")}, f, indent=1)

    run = Run(args, run_dir)
    if args.resume:
        run.load()
        truncate_csv(os.path.join(run_dir, "progress.csv"), run.step)
        truncate_csv(os.path.join(run_dir, "timing.csv"), run.step)
    print(f"run folder: {run_dir} (step {run.step} of {args.steps})", file=sys.stderr)

    # Ctrl-C asks the loop to stop after the current step, so nothing is left half-written;
    # a second Ctrl-C interrupts at once.
    def request_stop(signum, frame):
        run.stop_requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
    previous = signal.signal(signal.SIGINT, request_stop)
    progress = None
    if args.progress:
        from tqdm import tqdm
        progress = tqdm(total=args.steps, initial=run.step, unit="step", dynamic_ncols=True)
    try:
        run.train(progress)
    finally:
        signal.signal(signal.SIGINT, previous)
        if progress is not None:
            progress.close()
    if run.step < args.steps:
        print(f"stopped at step {run.step}; continue with: python run.py --resume {run_dir}", file=sys.stderr)
    else:
        _, mean, total = run.last_eval
        print(f"done: step {run.step}, last evaluation return {mean:.3f} per agent ({total:.3f} summed)",
              file=sys.stderr)
    return run_dir


if __name__ == "__main__":
    main()
