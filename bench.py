"""Cost of PC-PER's replay side and of the MASAC update, each against a baseline measured in the same run.

    python bench.py            # buffers of 1e5 and 1e6 Simple Spread-shaped rows, then MASAC updates
    python bench.py --quick    # small sizes, few iterations: a smoke run

One `pcper` (or `per`) iteration is what a learner pays per update: the controller step,
sample(128), and update(idx, td_error, psi_new) (update_priorities and update_drift in one call) on
the 128 sampled rows. `uniform` is sample(128) alone.
"""

import argparse
import copy
import time

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal
from torch.distributions.transforms import TanhTransform

from masac import LOG_STD_MAX, LOG_STD_MIN, MASAC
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


def bench_replay(sizes, iters):
    """The replay side per learner iteration, against uniform sample(128) in the same run."""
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


# --- MASAC: the stacked learner against one module per network --------------------------------

def mlp(sizes):
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class PerAgentMASAC(nn.Module):
    """MASAC written the straightforward way: one nn.Sequential per actor and per critic, loops over
    agents. It is the speed baseline for masac.MASAC and the reference its tests compare against
    (copy_from gives it the stacked learner's weights). Same maths, SPEC.md section 6; the
    log-probability comes from torch.distributions."""

    def __init__(self, obs_dims, act_dims, state_dim, hidden=256, lr=1e-3, gamma=0.99, tau=0.005):
        super().__init__()
        self.act_dims, self.n, self.gamma, self.tau = list(act_dims), len(obs_dims), gamma, tau
        self.actors = nn.ModuleList(mlp([o, hidden, hidden, 2 * a]) for o, a in zip(obs_dims, act_dims))
        critic_in = state_dim + sum(act_dims)
        self.critics = nn.ModuleList(mlp([critic_in, hidden, hidden, 1]) for _ in range(2 * self.n))
        self.targets = copy.deepcopy(self.critics).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(self.n))
        self.actor_opt = torch.optim.Adam(self.actors.parameters(), lr=lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=lr)

    @torch.no_grad()
    def copy_from(self, stacked):
        """Take the stacked learner's weights (their real, unpadded parts) and alphas."""
        def linears(module):
            return [m for m in module if isinstance(m, nn.Linear)]
        for k, actor in enumerate(self.actors):
            a, a_max = self.act_dims[k], stacked.actor.weights[-1].shape[2] // 2
            for layer, (lin, w, b) in enumerate(zip(linears(actor), stacked.actor.weights, stacked.actor.biases)):
                rows = stacked.obs_dims[k] if layer == 0 else w.shape[1]
                cols = slice(None) if layer < 2 else np.r_[0:a, a_max:a_max + a]  # the mean and log_std halves
                lin.weight.copy_(w[k, :rows][:, cols].T)
                lin.bias.copy_(b[k, 0][cols])
        for mine, theirs in ((self.critics, stacked.critic), (self.targets, stacked.critic_target)):
            for k, critic in enumerate(mine):
                for lin, w, b in zip(linears(critic), theirs.weights, theirs.biases):
                    lin.weight.copy_(w[k].T)
                    lin.bias.copy_(b[k, 0])
        self.log_alpha.copy_(stacked.log_alpha)
        return self

    def sample(self, i, obs):
        mean, log_std = self.actors[i](obs).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        u = mean + log_std.exp() * torch.randn_like(mean)
        tanh = TanhTransform()
        a = tanh(u)
        logp = Normal(mean, log_std.exp()).log_prob(u).sum(-1) - tanh.log_abs_det_jacobian(u, a).sum(-1)
        return a, logp

    def q(self, nets, i, state, joint):
        """The twin critics of agent i: (2, B)."""
        x = torch.cat([state, joint], dim=-1)
        return torch.stack([nets[i](x)[:, 0], nets[self.n + i](x)[:, 0]])

    def update(self, batch):
        obs = [torch.as_tensor(o) for o in batch.obs]
        next_obs = [torch.as_tensor(o) for o in batch.next_obs]
        state, next_state = torch.as_tensor(batch.state), torch.as_tensor(batch.next_state)
        joint = torch.as_tensor(np.concatenate(batch.act, axis=1))
        rew, done = torch.as_tensor(batch.rew), torch.as_tensor(batch.terminated)
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            nxt = [self.sample(i, o) for i, o in enumerate(next_obs)]
            next_joint = torch.cat([a for a, _ in nxt], dim=-1)
            ys = [rew[:, i] + self.gamma * (1 - done)
                  * (self.q(self.targets, i, next_state, next_joint).min(0).values - alpha[i] * nxt[i][1])
                  for i in range(self.n)]
        qs = [self.q(self.critics, i, state, joint) for i in range(self.n)]
        critic_loss = [((q - y) ** 2).mean(-1).sum() for q, y in zip(qs, ys)]
        self.critic_opt.zero_grad(set_to_none=True)
        sum(critic_loss).backward()
        self.critic_opt.step()

        self.critics.requires_grad_(False)
        cur = [self.sample(i, o) for i, o in enumerate(obs)]
        actor_loss = []
        for i in range(self.n):
            joint_i = torch.cat([a if j == i else a.detach() for j, (a, _) in enumerate(cur)], dim=-1)
            actor_loss.append((alpha[i] * cur[i][1] - self.q(self.critics, i, state, joint_i).min(0).values).mean())
        self.actor_opt.zero_grad(set_to_none=True)
        sum(actor_loss).backward()
        self.actor_opt.step()
        self.critics.requires_grad_(True)

        alpha_loss = sum(-(self.log_alpha[i].exp() * (cur[i][1].detach() - self.act_dims[i])).mean()
                         for i in range(self.n))
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for p, t in zip(self.critics.parameters(), self.targets.parameters()):
                t.lerp_(p, self.tau)
            td = torch.stack([(q - y).abs().mean(0) for q, y in zip(qs, ys)]).mean(0)
        return dict(critic_loss=[c.item() for c in critic_loss], actor_loss=[a.item() for a in actor_loss],
                    alpha=self.log_alpha.exp().tolist(), td_error=td.numpy())


def update_flops(obs_dims, act_dims, state_dim, hidden, batch):
    """Model FLOPs of one MASAC update, matmuls only (2 per multiply-add): critics' target pass,
    forward and backward (2 forwards), the actor loss's critic forward and input-only backward, and
    the actors' two forwards and backward."""
    n, critic_in = len(obs_dims), state_dim + sum(act_dims)
    critic = 2 * n * (critic_in * hidden + hidden * hidden + hidden)
    actor = sum(o * hidden + hidden * hidden + hidden * 2 * a for o, a in zip(obs_dims, act_dims))
    return 2 * batch * (critic * (1 + 1 + 2 + 1 + 1) + actor * (2 + 2))


def random_rows(obs_dims, act_dims, state_dim, rows, seed=0):
    """A uniform buffer of random rows, to draw MASAC batches from."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(obs_dims, act_dims, state_dim, rows, strategy="uniform", seed=seed)
    f = lambda *shape: rng.standard_normal((rows, *shape)).astype(np.float32)
    psi = [dict(mean=f(a), log_std=f(a) * 0.1 - 1, u=f(a)) for a in act_dims]
    buf.add([f(o) for o in obs_dims], [np.tanh(f(a)) for a in act_dims], f(len(obs_dims)),
            [f(o) for o in obs_dims], f(state_dim), f(state_dim), np.zeros(rows, bool), psi)
    return buf


def time_updates(learner, buf, iters):
    for _ in range(max(2, iters // 10)):
        learner.update(buf.sample(BATCH))
    times = []
    for _ in range(iters):
        batch = buf.sample(BATCH)
        start = time.perf_counter()
        learner.update(batch)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def matmul_gflops(size=2048, iters=5):
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    start = time.perf_counter()
    for _ in range(iters):
        a @ b
    return 2 * size ** 3 * iters / (time.perf_counter() - start) / 1e9


def bench_masac(iters, hidden):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tasks = {"3 agents (Simple Spread)": ([18] * 3, [5] * 3, 54),
             "6 agents (HalfCheetah 6x1)": ([9, 9, 8, 9, 9, 8], [1] * 6, 17)}
    print(f"\nMASAC update, batch {BATCH}, hidden {hidden}x{hidden}, 1 torch thread (median of {iters})")
    stacked_ms = []
    for name, (obs_dims, act_dims, state_dim) in tasks.items():
        buf = random_rows(obs_dims, act_dims, state_dim, 4096)
        flops = update_flops(obs_dims, act_dims, state_dim, hidden, BATCH)
        stacked = time_updates(MASAC(obs_dims, act_dims, state_dim, hidden=hidden), buf, iters)
        per_agent = time_updates(PerAgentMASAC(obs_dims, act_dims, state_dim, hidden=hidden), buf, iters)
        stacked_ms.append(stacked)
        print(f"  {name:<27} stacked {stacked * 1e3:6.2f} ms ({flops / stacked / 1e9:5.1f} GFLOP/s)  "
              f"per-agent modules {per_agent * 1e3:6.2f} ms ({flops / per_agent / 1e9:5.1f} GFLOP/s)  "
              f"stacked / per-agent {stacked / per_agent:.2f}")
    print(f"  6-agent / 3-agent stacked update: {stacked_ms[1] / stacked_ms[0]:.2f}")
    print(f"  one 2048x2048 fp32 matmul, 1 thread: {matmul_gflops():.1f} GFLOP/s")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes and few iterations (smoke run)")
    parser.add_argument("--iters", type=int, default=3000, help="timed iterations per replay case")
    args = parser.parse_args()
    bench_replay(*(([10_000], 200) if args.quick else ([100_000, 1_000_000], args.iters)))
    bench_masac(*((5, 64) if args.quick else (100, 256)))


if __name__ == "__main__":
    main()
