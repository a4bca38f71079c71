"""What the tests check the project against, kept apart from the code under test.

PerAgentMASAC is MASAC written the plain way, one module per network; random_rows fills a buffer
with random transitions to draw batches from. bench.py times the stacked learner against
PerAgentMASAC too.
"""

import copy

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal
from torch.distributions.transforms import TanhTransform

from masac import LOG_STD_MAX, LOG_STD_MIN
from pcper import ReplayBuffer


def mlp(sizes):
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class PerAgentMASAC(nn.Module):
    """MASAC written the straightforward way: one nn.Sequential per actor and per critic, loops over
    agents. It is the speed baseline for masac.MASAC and the reference its tests compare against
    (copy_from gives it the stacked learner's weights). Same maths; the log-probability comes from
    torch.distributions."""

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

    def policy(self, i, obs):
        """Agent i's pre-tanh Gaussian on obs (B, o_i): mean, log_std (B, a_i)."""
        mean, log_std = self.actors[i](obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, i, obs):
        mean, log_std = self.policy(i, obs)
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
        discount = torch.as_tensor(self.gamma ** batch.horizon.astype(np.float64), dtype=torch.float32)
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            nxt = [self.sample(i, o) for i, o in enumerate(next_obs)]
            next_joint = torch.cat([a for a, _ in nxt], dim=-1)
            ys = [rew[:, i] + discount * (1 - done)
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



def random_rows(obs_dims, act_dims, state_dim, rows, seed=0):
    """A uniform buffer of random rows of horizons 1 to 5, to draw MASAC batches from."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(obs_dims, act_dims, state_dim, rows, strategy="uniform", seed=seed)
    f = lambda *shape: rng.standard_normal((rows, *shape)).astype(np.float32)
    psi = [dict(mean=f(a), log_std=f(a) * 0.1 - 1, u=f(a)) for a in act_dims]
    buf.add([f(o) for o in obs_dims], [np.tanh(f(a)) for a in act_dims], f(len(obs_dims)),
            [f(o) for o in obs_dims], f(state_dim), f(state_dim), np.zeros(rows, bool), psi,
            horizon=rng.integers(1, 6, rows))  # n-step rows, whose bootstrap is discounted by gamma^horizon
    return buf
