"""One training run: the task, the learner, the replay buffer and Algorithm 1's loop around them,
with the checkpoints that let it stop and go on exactly.

A run lives in its folder: config.json (every setting), progress.csv (one row per --log-every
steps; identical for the same seed on the same machine), timing.csv (wall-clock throughput, kept
apart so progress.csv stays reproducible), checkpoint.pt and buffer-<step>.npz. run.py makes the
folder from the command line and drives one run; grid.py drives many.
"""

import contextlib
import csv
import fcntl
import json
import math
import os
import subprocess
import time
import types
import warnings

import numpy as np
import torch

from envs import benchmark_mpe, coordination, make_env
from masac import MASAC
from matd3 import MATD3
from pcper import STRATEGIES, ReplayBuffer
from report import write_atomically

# the learners, and the drift kind of the snapshot each stores: KL for MASAC's Gaussians, L2 for MATD3
ALGOS = {"masac": "gaussian", "matd3": "deterministic"}
# the most threads a lone run tries: on 2 cores the MASAC update runs 0.64x as long on 2 threads as
# on 1; by Amdahl's law that leaves 0.46x at 4 and 0.37x at 8: little beyond a few at these sizes
THREAD_CAP = 4
# settings added after runs were recorded, with the value every earlier run had
LATER_SETTINGS = dict(algo="masac", drift="gaussian", explore_std=0.1, target_std=0.2, target_clip=0.5,
                      policy_delay=2, actor_lr=None, critic_layernorm=False, shared_actor=False, train_frequency=1,
                      gradient_steps=1, target_entropy=None, n_step=1, preset=None, preset_set={})


# --- the task, the learner, and the loop ----------------------------------------------------------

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


def n_step_rows(pending, gamma, n, ended):
    """n-step returns: the rows to store now from `pending`, the current episode's transitions not
    yet stored, oldest first (each a dict of ReplayBuffer.add's arguments for one step), and the
    transitions to keep for later.

    A row starts at a transition and spans its horizon k = n steps, or fewer where the episode ends
    first: rew = sum_j gamma^j r_{t+j} over the k steps (per agent), next_obs, next_state and
    terminated are those of its last step, and horizon = k, so that the learner bootstraps with
    gamma^k. A time limit does not stop the bootstrap, a termination does. The row keeps the
    first step's act and psi: its drift is that of the action it starts with. Until the episode
    ends (ended), a row is stored once n steps have followed its start; at the end every pending
    transition starts one. n = 1 stores each transition as it is."""
    if not ended and len(pending) < n:
        return [], pending
    rows = []
    for start in range(len(pending) if ended else 1):  # at most n rows
        steps = pending[start:start + n]
        ret = steps[-1]["rew"]
        for step in steps[-2::-1]:  # Horner's rule: r_t + gamma (r_{t+1} + gamma (...))
            ret = step["rew"] + gamma * ret
        last = steps[-1]
        rows.append(dict(steps[0], rew=ret, next_obs=last["next_obs"], next_state=last["next_state"],
                         terminated=last["terminated"], horizon=len(steps)))
    return rows, [] if ended else pending[1:]


def updates_by(args, step):
    """The updates a run has made by environment step `step`: --gradient-steps at every
    --train-frequency-th step after --learning-starts."""
    if step <= args.learning_starts:
        return 0
    return (step // args.train_frequency - args.learning_starts // args.train_frequency) * args.gradient_steps


# Simple Spread's measures of an evaluation episode: at the last step, the mean over landmarks of the
# distance to the nearest agent (envs.coordination), then that distance averaged over the episode's
# steps, agent pairs in contact summed over the steps, and the landmarks an agent touches at the last
# step; and the same three as MPE's benchmark_data counts them (envs.benchmark_mpe): the distances
# summed over landmarks at the last step, each touching pair twice summed over the steps, and the
# landmarks with an agent's centre within 0.1 at the last step
COORDINATION = ("landmark_dist", "landmark_dist_avg", "collisions", "occupied", "landmark_dist_mpe", "collisions_mpe",
                "occupied_mpe")


def episode_returns(policy, env, seed, episodes):
    """policy(obs) -> actions on the evaluation episodes (the same episodes, by their seeds, at every
    evaluation): per-agent returns (episodes, N), and on Simple Spread each episode's COORDINATION
    (episodes, 4); None for the other tasks."""
    totals, measured, spread = [], [], env.name == "spread"
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed + 7919, k))
        ret, done, steps = np.zeros(env.n_agents), False, []
        while not done:
            obs, _, rew, terminated, truncated = env.step(policy(obs))
            ret += rew
            done = terminated or truncated
            if spread:
                layout = env.layout()
                steps.append((*coordination(*layout), *benchmark_mpe(*layout)))
        totals.append(ret)
        if spread:
            steps = np.array(steps)  # (T, 6): distance, pairs in contact, occupied; MPE's three
            measured.append([steps[-1, 0], steps[:, 0].mean(), steps[:, 1].sum(), steps[-1, 2], steps[-1, 3],
                             steps[:, 4].sum(), steps[-1, 5]])
    return np.array(totals), np.array(measured) if spread else None


def evaluate(learner, env, seed, episodes):
    """The deterministic policy on the evaluation episodes: its mean return (mean over agents, sum
    over agents), and the mean of each COORDINATION measure on Simple Spread (None elsewhere)."""
    returns, measured = episode_returns(lambda obs: learner.act(obs, deterministic=True)[0], env, seed, episodes)
    totals = returns.mean(axis=0)
    return float(totals.mean()), float(totals.sum()), None if measured is None else tuple(measured.mean(axis=0).tolist())


def check_memory(args, e):
    """ValueError, naming the flag, if the networks or a full buffer would not fit in this machine's
    memory. The buffer's arrays are allocated lazily, so an oversized one fails only once it fills."""
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    n, obs, act, state, h = e.n_agents, sum(e.obs_dims), sum(e.act_dims), e.state_dim, args.hidden
    # float32 parameters, their gradients, Adam's two moments and the critics' targets: about 5 copies
    weights = n * (max(e.obs_dims) * h + h * h + 2 * max(e.act_dims) * h) + 2 * n * ((state + act) * h + h * h + h)
    if 5 * 4 * weights > memory / 2:
        raise ValueError(f"--hidden {h}: the networks would need about {5 * 4 * weights / 2**30:.3g} GiB; this "
                         f"machine has {memory / 2**30:.3g} GiB")
    # a row: observations and next observations, state and next state, actions, rewards, the snapshot
    # (mean, log_std, u), and the index's priority, drift and bookkeeping
    row = 4 * (2 * obs + 2 * state + act + n + 3 * act) + 32
    if args.buffer_size * row > memory:
        raise ValueError(f"--buffer-size {args.buffer_size}: a full buffer would need about "
                         f"{args.buffer_size * row / 2**30:.3g} GiB for --env {args.env}; this machine has "
                         f"{memory / 2**30:.3g} GiB")


def learner(args, e):
    """The run's learner on env e's sizes: MASAC with the replay strategy's loss side, or MATD3.
    ValueError, naming the flag, for an entropy target no action of the task can reach."""
    if args.algo == "matd3":
        return MATD3(e.obs_dims, e.act_dims, e.state_dim, hidden=args.hidden, lr=args.lr, gamma=args.gamma,
                     tau=args.tau, explore_std=args.explore_std, target_std=args.target_std,
                     target_clip=args.target_clip, policy_delay=args.policy_delay, device=args.device)
    # the most entropy an action in [-1, 1]^A has is A log 2 (uniform): a target at or above it
    # drives alpha up forever
    most = min(e.act_dims) * math.log(2)
    if args.target_entropy is not None and args.target_entropy >= most:
        raise ValueError(f"--target-entropy {args.target_entropy:g}: must be below {most:.3g}, the entropy of a "
                         f"uniform action of {min(e.act_dims)} dimensions in [-1, 1] (--env {args.env})")
    return MASAC(e.obs_dims, e.act_dims, e.state_dim, hidden=args.hidden, lr=args.lr, gamma=args.gamma,
                 tau=args.tau, alpha0=args.alpha0, autotune=args.autotune, device=args.device,
                 correction=args.replay if args.replay in ("is", "refer") else "none",
                 is_clip=args.is_clip, is_normalize=args.is_normalize, refer_c=args.refer_c,
                 refer_a=args.refer_a, refer_d=args.refer_d, refer_eta=args.refer_eta,
                 refer_beta0=args.refer_beta0, actor_lr=args.actor_lr, critic_layernorm=args.critic_layernorm,
                 shared_actor=args.shared_actor, target_entropy=args.target_entropy)


class Run:
    """One training run: the env, learner, buffer and the loop's bookkeeping, all checkpointable."""

    def __init__(self, args, run_dir):
        self.args, self.dir = args, run_dir
        torch.manual_seed(args.seed)
        # --threads auto: the updates' count is measured and chosen as the run goes (ThreadChooser)
        cores = os.sched_getaffinity(0)
        self.chooser = ThreadChooser(auto_threads(), idle=lambda: idle_seconds(cores)) if args.threads == "auto" else None
        torch.set_num_threads(self.chooser.most if self.chooser else args.threads)
        self.updates, self.row_threads = 0, {}  # updates made in this process; updates per count since the last row
        self.env, self.eval_env = task_env(args), task_env(args)
        e = self.env
        check_memory(args, e)
        self.learner = learner(args, e)
        self.buffer = ReplayBuffer(e.obs_dims, e.act_dims, e.state_dim, args.buffer_size, kind=ALGOS[args.algo],
                                   strategy=args.replay, zeta_target=args.zeta_target, kappa=args.kappa,
                                   alpha=args.per_alpha, eps=args.per_eps, beta0=args.per_beta0,
                                   beta_steps=max(1, updates_by(args, args.steps)), min_window=args.min_window,
                                   clamp_zeta=args.clamp_zeta, refresh_rows=args.refresh_rows,
                                   refresh_every=args.refresh_every,
                                   median_rows=args.median_rows, index=args.index, controller=args.controller,
                                   window_frac=args.window_frac, age_refresh=args.age_refresh,
                                   ladder_steps=args.ladder_steps, seed=args.seed)
        self.step, self.episode, self.episode_actions, self.pending = 0, 0, [], []
        self.episode_return = np.zeros(e.n_agents)
        self.finished = []  # per-agent returns of episodes finished since the last row
        self.last_eval = (None, None, None, None)  # step, mean, sum, coordination
        self.losses, self.dropped, self.diagnostics, self.fidelity = [], [], [], []
        self.stop_requested = None  # the name of the signal that asked the loop to stop
        self.saved_step = None

    # --- checkpoints ----------------------------------------------------------------------------

    def save(self):
        """buffer-<step>.npz, then checkpoint.pt naming it, each written atomically; older buffer
        files go only after checkpoint.pt is in place, so a crash at any point leaves a loadable pair."""
        buffer_file = f"buffer-{self.step}.npz"
        self.buffer.save(os.path.join(self.dir, buffer_file))
        state = dict(step=self.step, episode=self.episode, episode_actions=self.episode_actions, pending=self.pending,
                     buffer_file=buffer_file, episode_return=self.episode_return, finished=self.finished,
                     last_eval=self.last_eval, losses=self.losses, dropped=self.dropped, diagnostics=self.diagnostics,
                     fidelity=self.fidelity, learner=self.learner.checkpoint(), torch_rng=torch.get_rng_state(),
                     config=single_run_config(self.args),
                     cuda_rng=torch.cuda.get_rng_state_all() if self.on_cuda() else None,
                     buffer_added=self.buffer.n_added)
        try:
            write_atomically(os.path.join(self.dir, "checkpoint.pt"), lambda f: torch.save(state, f), "wb")
        except BaseException:  # the old pair stays; the new buffer file, which nothing names, goes
            if self.saved_step != self.step:
                os.remove(os.path.join(self.dir, buffer_file))
            raise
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
        keys = ("step", "episode", "episode_actions", "pending", "episode_return", "finished", "last_eval", "losses",
                "dropped", "diagnostics", "fidelity")
        if set(keys) - set(state):
            raise CheckpointError(f"{self.dir}/checkpoint.pt was written by another version of run.py "
                                  f"(it lacks {sorted(set(keys) - set(state))})")
        for key in keys:
            setattr(self, key, state[key])
        self.last_eval = (*self.last_eval, None)[:4]  # a checkpoint from before coordination was measured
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
        clock, clock_step, clock_updates = time.perf_counter(), self.step, buf.n_updates
        self.saved_at = time.monotonic()
        while self.step < stop and not self.stop_requested:
            # --- act, and store what the policy did with the snapshot psi of the policy that did it;
            # before learning starts that is the initial actors (the README's "Departures"). Batch 1
            # costs the same on any thread count, and switching the count every step would restart
            # torch's thread pool before each update (4 % of a step on 2 threads)
            actions, psi = learner.act(self.obs)
            next_obs, next_state, rew, terminated, truncated = self.env.step(actions)
            # next_obs is the real final observation when the episode ends, truncated or not; with
            # --n-step n a row is stored once n steps have followed it (n_step_rows)
            self.pending.append(dict(obs=self.obs, act=actions, rew=rew, next_obs=next_obs, state=self.state,
                                     next_state=next_state, terminated=terminated, psi=psi))
            rows, self.pending = n_step_rows(self.pending, args.gamma, args.n_step, terminated or truncated)
            for row in rows:
                buf.add(**row)
            self.episode_actions.append(actions)
            self.episode_return += rew
            self.obs, self.state = next_obs, next_state
            self.step += 1
            # --- episode end: the next episode starts from its own seed
            if terminated or truncated:
                self.finished.append(self.episode_return)
                self.episode, self.episode_actions, self.episode_return = self.episode + 1, [], np.zeros(len(rew))
                self.start_episode()

            # --- learn: --gradient-steps updates every --train-frequency steps (the paper: one per
            # step), Algorithm 1's replay around each
            if self.step > args.learning_starts and self.step % args.train_frequency == 0:
                for _ in range(args.gradient_steps):
                    self.timed_learn()
            # --- evaluate the deterministic policy, log, checkpoint
            # a row follows every evaluation too, so that none is overwritten before it is logged
            evaluated = self.step % args.eval_every == 0 or self.step == args.steps
            if evaluated:
                with one_thread():  # episodes of batch-1 steps: one thread, one switch per evaluation
                    self.last_eval = (self.step, *evaluate(learner, self.eval_env, args.seed, args.eval_episodes))
            if evaluated or self.step % args.log_every == 0:
                elapsed = time.perf_counter() - clock
                self.log_row(elapsed, self.step - clock_step, buf.n_updates - clock_updates)
                clock, clock_step, clock_updates = time.perf_counter(), self.step, buf.n_updates
                if progress is not None:
                    progress.set_postfix_str(self.postfix(), refresh=False)
            # wall time decides too, so that a kill -9 loses at most --checkpoint-minutes of work
            if (self.step % args.checkpoint_every == 0
                    or time.monotonic() - self.saved_at >= 60 * args.checkpoint_minutes):
                self.save()
            if progress is not None:
                if self.step == args.learning_starts + 1:  # from here the rate is the learning steps'
                    progress.bar_format, progress.initial, progress.start_t = None, self.step - 1, time.time()
                progress.update(1)
        if self.saved_step != self.step:
            self.save()

    def timed_learn(self):
        """learn(), on the thread count --threads gives (or the chooser picks), counted per log row."""
        threads = self.chooser.count(self.updates) if self.chooser else torch.get_num_threads()
        if threads != torch.get_num_threads():
            torch.set_num_threads(threads)
        start = time.perf_counter()
        self.learn()
        if self.chooser:
            self.chooser.record(self.updates, time.perf_counter() - start)
        self.updates += 1
        self.row_threads[threads] = self.row_threads.get(threads, 0) + 1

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

    def log_row(self, elapsed, steps, updates):
        """A row of progress.csv and one of timing.csv, for the `steps` environment steps and
        `updates` updates made in the last `elapsed` seconds."""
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
                   **{f"eval_{k}": v for k, v in zip(COORDINATION, self.last_eval[3] or [None] * len(COORDINATION))},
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
        # the thread count most of the row's updates ran on (the warm-up's: the count set, no update)
        threads = max(self.row_threads, key=self.row_threads.get) if self.row_threads else torch.get_num_threads()
        cells = dict(step=self.step, seconds=f"{elapsed:.3f}", steps_per_s=f"{steps / max(elapsed, 1e-9):.2f}",
                     threads=threads, updates=self.buffer.n_updates,
                     updates_per_s=f"{updates / max(elapsed, 1e-9):.2f}")
        new = not os.path.isfile(timing) or not os.path.getsize(timing)
        columns = list(cells)
        if not new:  # a run begun before a column was logged goes on without it
            with open(timing) as f:
                columns = [c for c in f.readline().strip().split(",") if c in cells]
        with open(timing, "a", newline="") as f:
            if new:
                f.write(",".join(columns) + "\n")
            f.write(",".join(str(cells[c]) for c in columns) + "\n")
        self.row_threads = {}
        self.finished, self.losses, self.dropped, self.diagnostics, self.fidelity = [], [], [], [], []

    def postfix(self):
        s = self.buffer.stats()
        ev = self.last_eval[1]
        text = (f"eval {ev:.2f}" if ev is not None else "eval -") + f" updates {self.buffer.n_updates}"
        if self.buffer.windowed:
            text += f" zeta {s['zeta']:.3g} window {s['window_frac']:.2f}"
        return text


def auto_threads():
    """The most threads --threads auto tries: every core this process may use, up to THREAD_CAP."""
    return min(len(os.sched_getaffinity(0)), THREAD_CAP)


def idle_seconds(cores, stat="/proc/stat"):
    """Seconds the CPUs `cores` (a set of ids) have spent idle since boot, from /proc/stat's per-CPU
    idle and iowait ticks (a core waiting on the disk runs no thread); None where the file cannot
    be read (not Linux)."""
    try:
        with open(stat) as f:
            cpus = [line.split() for line in f if line.startswith("cpu") and line[3].isdigit()]
    except OSError:
        return None
    return sum(int(c[4]) + int(c[5]) for c in cpus if int(c[0][3:]) in cores) / os.sysconf("SC_CLK_TCK")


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


class ThreadChooser:
    """--threads auto: torch's thread count for the updates, chosen by measuring them.

    Torch's intra-op threads wait for each other at every small matmul, so on a machine whose cores
    are busy with other work the most threads can be many times slower than one, while on a quiet
    machine they are faster. The update's result does not depend on the count (progress.csv is the
    same at any), so it may change at any update. A trial times `trial` updates at one thread and
    `trial` at `most`, taking turns in blocks of `block`, and keeps the count whose median update was
    faster. A trial runs first and every `period` updates after. Should the kept count's updates
    slow to `slower` times the trial's median (over the last `block` of them), one thread takes over
    at once. While one thread is kept, `probe` updates run at `most` once `probe_every` have passed,
    and a trial follows if their median was faster (of three, one slow update does not decide);
    each probe that was not doubles the wait for the next, up to `period` (on a machine that stays
    busy the probes' slow updates thin out). With `idle` (a function giving the
    seconds this process's cores have spent idle so far, as idle_seconds does) a probe that falls
    due while fewer than most - 1.5 cores were idle since the last one was scheduled is put off by
    the same wait instead: on a busy machine no slow probe runs, and once it quietens the next due
    probe runs, `probe_every` updates later at most."""

    def __init__(self, most, period=5000, trial=10, block=5, slower=2.0, probe_every=100, probe=3,
                 idle=None, clock=time.monotonic):
        self.most, self.period, self.trial, self.block, self.slower = most, period, trial, block, slower
        self.probe_every, self.probe, self.idle, self.clock = probe_every, probe, idle, clock
        self.chosen, self.trial_start, self.expected = most, 0, None
        self.times, self.recent, self.probes = {}, [], []
        self.wait, self.probe_at = probe_every, None  # while one thread is kept: the next probe's first update
        self._since = None  # (clock, idle seconds) when the next probe was scheduled, for _too_busy

    def count(self, k):
        """The thread count for update k (0, 1, ... counted from this chooser's first)."""
        phase = k - self.trial_start
        if self.most == 1:
            return 1
        if phase < 2 * self.trial:
            return 1 if (phase // self.block) % 2 == 0 else self.most
        if self.chosen == 1 and self.probe_at is not None and self.probe_at <= k < self.probe_at + self.probe:
            return self.most
        return self.chosen

    def record(self, k, seconds):
        """Update k took `seconds` at count(k)."""
        if self.most == 1:
            return
        phase, count = k - self.trial_start, self.count(k)
        if phase < 2 * self.trial:
            self.times.setdefault(count, []).append(seconds)
            if phase == 2 * self.trial - 1:
                medians = {n: float(np.median(ts)) for n, ts in self.times.items()}
                self.chosen = min(medians, key=lambda n: (medians[n], n))
                self.expected, self.times, self.recent, self.probes = medians[self.chosen], {}, [], []
                self._schedule_probe(k, self.probe_every)
            return
        if self.chosen == 1 and k + 1 == self.probe_at and self._too_busy():
            self._schedule_probe(k, self.wait)  # a probe now would measure the other work, not the threads
        if count != self.chosen:  # a probe
            self.probes.append(seconds)
            if len(self.probes) == self.probe:
                if float(np.median(self.probes)) < self.expected:
                    self.trial_start = k + 1
                else:
                    self._schedule_probe(k, min(2 * self.wait, self.period))
                self.probes = []
            return
        if self.expected is None:  # one thread just taken over from a slowed count: its speed first
            self.recent.append(seconds)
            if len(self.recent) == self.trial:
                self.expected, self.recent = float(np.median(self.recent)), []
            return
        self.recent = self.recent[-(self.block - 1):] + [seconds]
        if self.chosen > 1 and len(self.recent) == self.block and float(np.median(self.recent)) > self.slower * self.expected:
            # slowed: another process has taken a core; one thread at once, probes to come back
            self.chosen, self.expected, self.recent = 1, None, []
            self._schedule_probe(k, self.probe_every)
        elif phase >= self.period:
            self.trial_start = k + 1

    def _schedule_probe(self, k, wait):
        """The next probe after `wait` more updates than update k; the idle count starts over."""
        self.wait, self.probe_at = wait, k + 1 + wait
        idle = self.idle() if self.idle is not None else None
        self._since = None if idle is None else (self.clock(), idle)

    def _too_busy(self):
        """Whether fewer than most - 1.5 cores were idle, on average, since the probe was scheduled
        (False where unknown)."""
        idle = self.idle() if self._since is not None else None
        if idle is None:
            return False
        start, idle_before = self._since
        return (idle - idle_before) / max(self.clock() - start, 1e-9) < self.most - 1.5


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


# --- the run folder: settings, CSV rows, errors --------------------------------------------

# settings (config.json's keys) that only some runs read: (who reads them, whether a run with these
# settings does)
READS = {
    **{k: ("pc and pcper", lambda a: STRATEGIES[a.replay]["windowed"])
       for k in ("controller", "zeta_target", "kappa", "ladder_steps", "min_window", "clamp_zeta",
                 "refresh_rows", "refresh_every", "age_refresh", "strict_window")},
    "window_frac": ("--controller quantile with pc or pcper",
                    lambda a: STRATEGIES[a.replay]["windowed"] and a.controller == "quantile"),
    **{k: ("per and pcper", lambda a: STRATEGIES[a.replay]["prioritized"]) for k in ("per_alpha", "per_eps", "per_beta0")},
    **{k: ("--replay is", lambda a: a.replay == "is") for k in ("is_clip", "is_normalize")},
    **{k: ("--replay refer", lambda a: a.replay == "refer")
       for k in ("refer_c", "refer_a", "refer_d", "refer_eta", "refer_beta0")},
    **{k: ("--algo matd3", lambda a: a.algo == "matd3")
       for k in ("explore_std", "target_std", "target_clip", "policy_delay")},
    **{k: ("--algo masac", lambda a: a.algo == "masac")
       for k in ("alpha0", "autotune", "actor_lr", "critic_layernorm", "shared_actor")},
    "target_entropy": ("--algo masac without --no-autotune", lambda a: a.algo == "masac" and a.autotune),
}


def unread(settings):
    """The settings of READS that a run with these settings (a Namespace, or config.json's dict) ignores."""
    # a config.json from before the controllers were added ran Algorithm 1's
    settings = types.SimpleNamespace(**{"controller": "paper", **settings}) if isinstance(settings, dict) else settings
    return {key for key, (_, reads) in READS.items() if not reads(settings)}


def fmt(x):
    """A CSV cell: empty for missing values, 6 significant digits for floats."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return f"{x:.6g}" if isinstance(x, float) else str(x)


def read_config(path):
    """A run's config.json: every setting of the run."""
    with open(path) as f:
        config = json.load(f)
    if not isinstance(config, dict):
        raise ValueError(f"expected a JSON object of settings; got {type(config).__name__}")
    return {**LATER_SETTINGS, **config}


def write_json(path, data):
    """Write data to path atomically: a crash or a full disk leaves the old file or the new one."""
    write_atomically(path, lambda f: json.dump(data, f, indent=1))


def single_run_config(args):
    """What config.json records: every setting of one run (not how it was launched)."""
    launch = ("resume", "restart", "stop_at", "checkpoint_minutes", "progress", "seeds", "workers", "ray")
    config = {k: v for k, v in vars(args).items() if k not in launch}
    config["env_option"] = [list(o) for o in config["env_option"]]
    config["drift"] = ALGOS[args.algo]  # the buffer's drift kind: KL (gaussian) or L2 (deterministic)
    return config


def code_version():
    """The code a run is made from, for its config.json: the git commit of this file's checkout and
    whether its tracked files differ from it (dirty); both None outside a git checkout."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=30)
        changed = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):  # no git here
        return dict(commit=None, dirty=None)
    if commit.returncode or changed.returncode:
        return dict(commit=None, dirty=None)
    return dict(commit=commit.stdout.strip(), dirty=bool(changed.stdout.strip()))


def check_progress(run_dir, step, log_every, eval_every):
    """Raise CheckpointError, naming progress.csv, if it cannot continue a run whose checkpoint is at
    `step`: missing, not a progress.csv, or ending before the last row the run wrote by then (its
    rows would be lost for good)."""
    expected = max(step // log_every * log_every, step // eval_every * eval_every)
    path = os.path.join(run_dir, "progress.csv")
    if not expected:
        return
    if not os.path.isfile(path):
        raise CheckpointError(f"{path} is missing, but the checkpoint is at step {step}: the rows before it would be "
                              "lost; put the file back, or give --restart to start the run over")
    with open(path, newline="") as f:
        lines = [line for line in f.read().splitlines(keepends=True) if line.endswith("\n")]
    steps = [line.split(",", 1)[0] for line in lines[1:]]
    if not lines or not lines[0].startswith("step,") or not all(s.isdigit() for s in steps):
        raise CheckpointError(f"{path} is damaged (not the rows of a run): put the run's file back, or give "
                              "--restart to start the run over")
    repeated = next((a for a, b in zip(steps, steps[1:]) if int(b) <= int(a)), None)
    if repeated is not None:  # one row per step, in order: a repeated row is a copy or a merge of two files
        raise CheckpointError(f"{path} is damaged (a row at step {repeated} is followed by one at the same or an "
                              "earlier step): put the run's file back, or give --restart to start the run over")
    check_timing(run_dir)
    last = max((int(s) for s in steps if int(s) <= step), default=0)
    if last < expected:
        raise CheckpointError(f"{path} ends at step {last}, but the checkpoint is at step {step} (rows up to "
                              f"{expected} were written): put the whole file back, or give --restart to start over")


def check_timing(run_dir):
    """Raise CheckpointError, naming timing.csv, if the run's timing.csv is there but not a run's
    (a resume would append to it and cut it at the checkpoint's step)."""
    path = os.path.join(run_dir, "timing.csv")
    if not os.path.isfile(path):
        return
    with open(path, newline="") as f:
        lines = [line for line in f.read().splitlines(keepends=True) if line.endswith("\n")]
    if not lines or not lines[0].startswith("step,") or not all(line.split(",", 1)[0].isdigit() for line in lines[1:]):
        raise CheckpointError(f"{path} is damaged (not a run's timing rows): delete it to start it afresh (only "
                              "wall-clock figures are in it), or give --restart to start the run over")


def truncate_csv(path, step):
    """Drop the rows after `step` (written after the checkpoint a resume starts from), and a last
    line that a kill cut short: it has no newline, and its step may read as an earlier one."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        lines = f.read().splitlines(keepends=True)
    complete = [line for line in lines if line.endswith("\n")]
    keep = complete[:1] + [line for line in complete[1:] if int(line.split(",", 1)[0]) <= step]
    write_atomically(path, lambda f: f.writelines(keep))  # a full disk must not leave the rows half written


def logged_step(run_dir):
    """The step of the last whole row of run_dir's progress.csv (0 without one)."""
    path = os.path.join(run_dir, "progress.csv")
    if not os.path.isfile(path):
        return 0
    with open(path, newline="") as f:
        lines = [line for line in f.read().splitlines(keepends=True)[1:] if line.endswith("\n")]
    step = lines[-1].split(",", 1)[0] if lines else ""
    return int(step) if step.isdigit() else 0


def checkpoint_step(run_dir):
    """The step of run_dir's checkpoint.pt; None without one, 0 for one that cannot be read (resuming
    it then says what is wrong)."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.isfile(path):
        return None
    try:
        return int(torch.load(path, weights_only=False)["step"])
    except Exception:  # truncated or foreign
        return 0


# what a run's config.json may say differently from its checkpoint: how far it goes, where its folder is,
# the code that made it
FREE_ON_RESUME = ("steps", "runs_dir", "commit", "dirty")


def config_changes(run_dir, config):
    """The settings (sorted keys) in which config (config.json's, as read_config reads it) differs
    from the settings run_dir's checkpoint.pt was written with, FREE_ON_RESUME aside; [] for a
    checkpoint from before they were kept, or none at all (resuming it says what is wrong)."""
    path = os.path.join(run_dir, "checkpoint.pt")
    try:
        saved = torch.load(path, weights_only=False).get("config") if os.path.isfile(path) else None
    except Exception:  # truncated or foreign: the resume's load names it
        return []
    if not isinstance(saved, dict):
        return []
    return sorted(k for k in set(saved) | set(config) if k not in FREE_ON_RESUME and saved.get(k) != config.get(k))


def run_state(run_dir):
    """A run folder's own budget (config.json's steps; 0 if unreadable), the steps it has made (its
    checkpoint's step, else progress.csv's last whole row) and whether it has checkpoint.pt."""
    try:
        budget = int(read_config(os.path.join(run_dir, "config.json"))["steps"])
    except (OSError, ValueError, KeyError, TypeError):
        budget = 0
    at = checkpoint_step(run_dir)
    return budget, logged_step(run_dir) if at is None else at, at is not None


def next_action(run_dir, steps, resume=False):
    """What a run folder asked to reach `steps` needs, for a grid and for --resume alike: "done"
    (it reached its own budget, and `steps` is no further; a grid skips it), "resume" (from
    checkpoint.pt) or "restart" (no checkpoint yet: from step 0 there). ValueError, in one line,
    where it cannot: below the steps an unfinished run has made (or any run, with resume: --resume
    never shortens a run), or beyond a finished run kept without its checkpoint."""
    budget, made, checkpoint = run_state(run_dir)
    if steps < made and (resume or made < budget):
        raise ValueError(f"{run_dir}: --steps {steps} is below the {made} steps the run has made (of its {budget}); "
                         f"continue it with --steps {max(budget, made)} or more, or give another --runs-dir")
    if made >= budget and steps <= made:
        return "done"
    if not checkpoint and made >= budget:
        raise ValueError(f"{run_dir}: the run finished its {made} steps and has no checkpoint.pt to continue from "
                         f"(results are kept without them): it cannot go on to {steps}; start a new run, or give "
                         "another --runs-dir")
    return "resume" if checkpoint else "restart"


def hold_run(run_dir):
    """Hold run_dir for this process alone: an exclusive lock on its run.lock, which the system
    releases when the process ends, however it ends (a crash leaves the file, never a held lock).
    Returns the open lock file, to keep while the run goes and give to release_run; RunBusy if
    another process holds the folder, OSError if the folder cannot be written."""
    lock = open(os.path.join(run_dir, "run.lock"), "a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise RunBusy(f"{run_dir} is in use by another process (a run or --resume of it is going on): wait for it "
                      "to end, or stop it") from None
    return lock


def release_run(lock):
    """Give up a folder hold_run held, removing its run.lock first: a folder left as it was found."""
    with contextlib.suppress(OSError):  # gone already, or a folder made read-only meanwhile
        os.remove(lock.name)
    lock.close()


class RunBusy(Exception):
    """Another process holds the run folder (hold_run)."""


class CheckpointError(Exception):
    """A run folder's checkpoint or buffer file is missing or damaged."""


def first_line(error):
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__

