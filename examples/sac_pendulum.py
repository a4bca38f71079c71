"""Single-agent SAC on Gymnasium's Pendulum-v1 with pcper.py as its replay buffer, in CleanRL's style.

    python examples/sac_pendulum.py --replay pcper --controller quantile --window-frac 0.25
    python examples/sac_pendulum.py --replay uniform --total-timesteps 15000 --out pendulum_uniform.csv

It imports pcper.py and nothing else of the project: the same few calls work in any learner. A
tanh-Gaussian actor, twin critics with target copies, the entropy coefficient tuned automatically.
Each evaluation (the deterministic policy, tanh of the mean) is a row of --out: step, return, and
the buffer's window fraction and radius zeta.
"""

import argparse
import csv
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.append(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))  # after the script's own folder
from pcper import CONTROLLERS, STRATEGIES, ReplayBuffer  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.error = lambda message: p.exit(2, f"{p.prog}: error: {message}\n")  # one line, no usage dump
    p.add_argument("--replay", choices=list(STRATEGIES)[:4], default="pcper", help="uniform, per, pc or pcper")
    p.add_argument("--controller", choices=CONTROLLERS, default="paper", help="how zeta moves (pc, pcper)")
    p.add_argument("--window-frac", type=float, default=0.25, help="the quantile controller's window share")
    p.add_argument("--total-timesteps", type=int, default=15_000, help="environment steps")
    p.add_argument("--learning-starts", type=int, default=1_000, help="steps by the initial actor before updates")
    p.add_argument("--buffer-size", type=int, default=100_000, help="replay capacity")
    p.add_argument("--batch-size", type=int, default=128, help="minibatch size")
    p.add_argument("--gamma", type=float, default=0.99, help="discount")
    p.add_argument("--tau", type=float, default=0.005, help="Polyak coefficient of the target critics")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    p.add_argument("--eval-every", type=int, default=1_000, help="steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    p.add_argument("--seed", type=int, default=0, help="seeds the env, the networks and the buffer")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (networks this small gain little)")
    p.add_argument("--out", default=None, help="CSV of the evaluations (default: none, printed only)")
    args = p.parse_args(argv)
    if args.learning_starts < args.batch_size or args.total_timesteps <= args.learning_starts:
        p.error("need --batch-size <= --learning-starts < --total-timesteps")
    if args.controller != "paper" and not STRATEGIES[args.replay]["windowed"]:
        p.error(f"--controller {args.controller} moves a consistency window: it applies to pc and pcper")
    if args.out and os.path.exists(args.out):  # it may be a committed result
        p.error(f"--out {args.out} exists already: name a new file")
    return args


# --- networks ---------------------------------------------------------------------------------

def mlp(n_in, n_out, hidden=256):
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, n_out))


class Actor(nn.Module):
    """A tanh-Gaussian policy. psi, the snapshot the buffer stores, is the pre-tanh Gaussian."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim)

    def forward(self, obs):
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(-5.0, 2.0)

    def sample(self, obs):
        """a = tanh(u), u ~ N(mean, std); log pi(a) with the stable tanh correction
        2 (log 2 - u - softplus(-2u)), exact where tanh saturates."""
        mean, log_std = self(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)
        logp = torch.distributions.Normal(mean, log_std.exp()).log_prob(u)
        logp = (logp - 2 * (np.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), logp, dict(mean=mean, log_std=log_std, u=u)


class Critic(nn.Module):
    """Twin Q networks on (obs, action): (2, B)."""

    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.q = nn.ModuleList([mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)])

    def forward(self, obs, act):
        x = torch.cat([obs, act], dim=-1)
        return torch.stack([q(x).squeeze(-1) for q in self.q])


def numpy(psi):
    return {k: v.detach().numpy() for k, v in psi.items()}


@torch.no_grad()
def snapshot(actor, obs):
    """The current policy's psi on stored observations (m, obs_dim): what refresh_drift asks for."""
    mean, log_std = actor(torch.as_tensor(obs))
    return dict(mean=mean.numpy(), log_std=log_std.numpy())


def evaluate(actor, env, scale, episodes, seed):
    """Mean return of the deterministic policy (tanh of the mean) over `episodes` episodes."""
    total = 0.0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + 10_000 + k)
        done = False
        while not done:
            with torch.no_grad():
                mean, _ = actor(torch.as_tensor(obs, dtype=torch.float32))
            obs, rew, terminated, truncated, _ = env.step(scale * torch.tanh(mean).numpy())
            total += rew
            done = terminated or truncated
    return total / episodes


def main(argv=None):
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    env, eval_env = gym.make("Pendulum-v1"), gym.make("Pendulum-v1")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    scale = float(env.action_space.high[0])  # the actor acts in [-1, 1]; the env's box is [-2, 2]
    actor, critic = Actor(obs_dim, act_dim), Critic(obs_dim, act_dim)
    critic_target = Critic(obs_dim, act_dim)
    critic_target.load_state_dict(critic.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.lr)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.lr)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.lr)
    # one agent: sizes as ints, no global state (the critic sees the observation)
    buf = ReplayBuffer(obs_dim, act_dim, None, args.buffer_size, kind="gaussian", strategy=args.replay,
                       controller=args.controller, window_frac=args.window_frac, seed=args.seed)
    rows = []
    obs, _ = env.reset(seed=args.seed)
    start = time.time()
    for step in range(1, args.total_timesteps + 1):
        # --- act. Warm-up acts with the initial actor too, not a uniform box, so that every stored
        # row has the snapshot psi of the policy that really acted: drift needs it
        with torch.no_grad():
            a, _, psi = actor.sample(torch.as_tensor(obs, dtype=torch.float32))
        next_obs, rew, terminated, truncated, _ = env.step(scale * a.numpy())
        # next_obs is the real final observation; only termination (never truncation) is stored as done
        buf.add(obs, a.numpy(), rew, next_obs, terminated=terminated, psi=numpy(psi))
        obs = env.reset()[0] if terminated or truncated else next_obs

        if step > args.learning_starts:
            # --- Algorithm 1 around one SAC update: move zeta, sample inside the window
            buf.update_radius()
            b = buf.sample(args.batch_size)
            o, act, r = (torch.as_tensor(x) for x in (b.obs, b.act, b.rew))
            o2, done = torch.as_tensor(b.next_obs), torch.as_tensor(b.terminated)
            alpha = log_alpha.exp().detach()
            with torch.no_grad():
                a2, logp2, _ = actor.sample(o2)
                y = r + args.gamma * (1 - done) * (critic_target(o2, a2).min(0).values - alpha * logp2)
            q = critic(o, act)
            critic_opt.zero_grad()
            ((q - y) ** 2).mean(1).sum().backward()
            critic_opt.step()
            # --- actor and alpha. psi_new is the policy *before* this actor step: the one the batch
            # was judged by, and the drift the next window is built from
            a_new, logp, psi_new = actor.sample(o)
            actor_loss = (alpha * logp - critic(o, a_new).min(0).values).mean()
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            alpha_loss = -(log_alpha * (logp.detach() - act_dim)).mean()  # target entropy -|A|
            alpha_opt.zero_grad()
            alpha_loss.backward()
            alpha_opt.step()
            with torch.no_grad():
                for t, s in zip(critic_target.parameters(), critic.parameters()):
                    t.lerp_(s, args.tau)
            # --- hand back to the buffer: with twin critics the TD error is the mean over the twins
            # of |y - Q|; psi_new gives the batch's fresh drift (its u is not needed)
            td = (q.detach() - y).abs().mean(0).numpy()
            buf.update(b.idx, td_error=td, psi_new=numpy({k: psi_new[k] for k in ("mean", "log_std")}))
            # the cached drift of rows not replayed: this call is cheap on most updates, and every
            # refresh_every-th (32) it re-measures refresh_rows x refresh_every (1024) rows, the rows
            # whose age passed a power of two first; for uniform and per it does nothing
            buf.refresh_drift(lambda x: snapshot(actor, x))

        if step % args.eval_every == 0:
            ret = evaluate(actor, eval_env, scale, args.eval_episodes, args.seed)
            s = buf.stats()
            rows.append((step, round(ret, 2), round(s["window_frac"], 3), float(f"{s['zeta']:.4g}")))
            print(f"step {step}: eval return {ret:.1f}, window {s['window_frac']:.2f}, zeta {s['zeta']:.3g}, "
                  f"{time.time() - start:.0f} s", flush=True)
    if args.out:
        with open(args.out, "w", newline="") as f:
            csv.writer(f).writerows([("step", "eval_return", "window_frac", "zeta"), *rows])
    return rows


if __name__ == "__main__":
    main()
