"""Compact MATD3: CTDE with deterministic tanh actors on each agent's observation, per-agent twin
centralized critics on the global state and the joint action, target policy smoothing, and
delayed actor and target updates (Fujimoto et al. 2018, per agent as in Ackermann et al. 2019).

The networks are stacked over agents with masac.py's StackedMLP and plumbing (one batched matmul
per layer for every agent), and the learner speaks MASAC's interface, so run.py, the buffer and
the report use either. The snapshot psi the buffer stores is the deterministic action mu(o) before
the exploration noise, and PC-PER's drift is the L2 distance between snapshots (pcper.l2_drift).

    learner = MATD3(obs_dims, act_dims, state_dim)
    actions, psi = learner.act(obs)                 # psi: per-agent dicts with "mu"
    out = learner.update(batch)                     # one critic step; every 2nd call also the actors
    out["td_error"], out["psi_new"]                 # hand back to the buffer
"""

import copy

import numpy as np
import torch
from torch import nn

from masac import StackedMLP, batch_tensors, joint_action, polyak, register_agent_layout, stack, twin_q, unstack


def smoothed_target_action(mu_next, noise, noise_clip, act_mask):
    """TD3's target policy smoothing: clip(mu'(o') + clip(noise, -c, c), -1, 1) on the real action
    dims (n, B, a_max); the padding stays 0."""
    return (mu_next + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0) * act_mask


def td3_target(rew, done, discount, q_next):
    """y_i = r_i + discount (1 - done) min_k Qbar_i^k(s', a'): rew (n, B), done (B,), discount (B,)
    (gamma^k for a row of horizon k), q_next (2, n, B) -> (n, B)."""
    return rew + discount * (1.0 - done) * q_next.min(0).values


class MATD3(nn.Module):
    """MATD3 for N agents. Defaults are the paper's shared settings and TD3's own (README, "MATD3")."""

    def __init__(self, obs_dims, act_dims, state_dim, hidden=256, lr=1e-3, gamma=0.99, tau=0.005,
                 explore_std=0.1, target_std=0.2, target_clip=0.5, policy_delay=2, device="cpu"):
        """explore_std: the Gaussian exploration noise, in action units; target_std and target_clip:
        the target policy smoothing noise and its clip; policy_delay: critic updates per actor and
        target update."""
        super().__init__()
        self.obs_dims, self.act_dims = list(obs_dims), list(act_dims)
        self.n, self.gamma, self.tau = len(obs_dims), gamma, tau
        self.explore_std, self.target_std, self.target_clip = explore_std, target_std, target_clip
        self.policy_delay, self.device = policy_delay, torch.device(device)
        n, o_max, a_max = self.n, max(obs_dims), max(act_dims)
        self.actor = StackedMLP(n, [o_max, hidden, hidden, a_max], obs_dims)
        critic_in = state_dim + sum(act_dims)
        self.critic = StackedMLP(2 * n, [critic_in, hidden, hidden, 1], [critic_in] * (2 * n))
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        register_agent_layout(self, act_dims)
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))  # critic steps: the delay's phase
        self.to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)

    # --- the policy ---------------------------------------------------------------------------

    def policy(self, obs, actor=None):
        """obs (n, B, o_max) -> mu (n, B, a_max) in [-1, 1], 0 on the padding."""
        return torch.tanh((actor or self.actor)(obs)) * self.act_mask

    @torch.no_grad()
    def act(self, obs, deterministic=False):
        """obs: per-agent (B, o_i) or (o_i,) arrays. Returns per-agent actions (mu plus Gaussian
        noise of std explore_std, clipped to [-1, 1]; mu itself if deterministic) and the snapshot
        psi (per-agent dicts of mu, before the noise) that the buffer stores."""
        single = np.ndim(obs[0]) == 1
        mu = self.policy(stack([np.atleast_2d(o) for o in obs], max(self.obs_dims), self.device))
        a = mu if deterministic else (mu + self.explore_std * torch.randn_like(mu)).clamp(-1.0, 1.0)
        actions, psi = unstack(a, self.act_dims), [dict(mu=m) for m in unstack(mu, self.act_dims)]
        if single:
            actions, psi = [x[0] for x in actions], [dict(mu=p["mu"][0]) for p in psi]
        return actions, psi

    @torch.no_grad()
    def snapshots(self, obs):
        """The current snapshot of every agent on per-agent obs (m, o_i), in one stacked pass:
        per-agent dicts of mu (m, a_i). For the buffer's drift refresh."""
        mu = self.policy(stack(list(obs), max(self.obs_dims), self.device))
        return [dict(mu=m) for m in unstack(mu, self.act_dims)]

    # --- learning -----------------------------------------------------------------------------

    def update(self, batch, weights=None, mask=None, far_fraction=None):
        """One critic step for every agent on a Batch from pcper.ReplayBuffer; every policy_delay-th
        call also the actor step and both Polyak targets.

        weights (B,): per-row critic-loss weights (PER importance weights); mask (B,) bool: rows to
        learn from at all (the strict window). far_fraction is ReF-ER's and unused here: MATD3
        takes no likelihood-ratio correction. Returns a dict: critic_loss per agent, actor_loss per
        agent (None on a critic-only step), td_error (B,) = mean over agents and twins of
        |y_i - Q_i^k|, psi_new (per-agent dicts of mu before this step)."""
        b = batch_tensors(batch, max(self.obs_dims), self.device, weights, mask)
        actor_turn = (int(self.n_updates) + 1) % self.policy_delay == 0
        with torch.set_grad_enabled(actor_turn):  # the actor step reuses this pass
            mu = self.policy(b["obs"])
        noise = self.target_std * torch.randn_like(mu.detach())
        td, critic_loss = self._critic_step(b, self.target_q(b, noise))
        self.n_updates += 1
        actor_loss = None
        if actor_turn:
            actor_loss = self._actor_step(b, mu)
            polyak(self.actor_target, self.actor, self.tau)
            polyak(self.critic_target, self.critic, self.tau)
        return dict(critic_loss=critic_loss, actor_loss=actor_loss, td_error=td,
                    psi_new=[dict(mu=m) for m in unstack(mu, self.act_dims)])

    @torch.no_grad()
    def target_q(self, b, noise):
        """y (n, B) from the target actors' smoothed actions at o' (noise (n, B, a_max), before its
        clip) and the target critics at (s', a')."""
        next_a = smoothed_target_action(self.policy(b["next_obs"], self.actor_target), noise, self.target_clip,
                                        self.act_mask)
        q_next = twin_q(self.critic_target, self.n, b["next_state"], joint_action(next_a, self.joint_index)[None])
        return td3_target(b["rew"], b["done"], self.gamma ** b["horizon"], q_next)

    def _critic_step(self, b, y):
        """Both twins of every agent regress on y (their squared errors summed, weighted per row).
        Returns |TD error| (B,) and the loss per agent."""
        q = twin_q(self.critic, self.n, b["state"], b["joint"][None])
        loss = (((q - y) ** 2).sum(0) * b["w"]).sum(-1) / b["rows"]  # (n,)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        self.critic_opt.step()
        return (q.detach() - y).abs().mean(dim=(0, 1)).cpu().numpy().astype(np.float64), loss.tolist()

    def _actor_step(self, b, mu):
        """-Q_i^1(s, mu_i(o_i), a_-i) with the other agents' fresh actions detached, so agent i's
        loss moves only agent i's actor (TD3: the first twin only). Returns the loss per agent."""
        fresh = joint_action(mu, self.joint_index)
        joint_i = fresh.detach() + self.own_slice * (fresh - fresh.detach())  # (n, B, sum A)
        self.critic.requires_grad_(False)
        q1 = twin_q(self.critic, self.n, b["state"], joint_i)[0]
        loss = -(q1 * b["keep"]).sum(-1) / b["rows"]
        self.actor_opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        return loss.tolist()

    # --- checkpoints --------------------------------------------------------------------------

    def checkpoint(self):
        """Everything a resumed run needs: networks, targets, the delay's phase and optimiser states."""
        return dict(model=self.state_dict(), actor_opt=self.actor_opt.state_dict(),
                    critic_opt=self.critic_opt.state_dict())

    def load_checkpoint(self, state):
        self.load_state_dict(state["model"])
        for name in ("actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
