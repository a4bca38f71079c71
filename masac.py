"""Compact MASAC: CTDE with tanh-Gaussian actors on each agent's observation,
per-agent twin centralized critics on the global state and the joint action, Polyak target critics,
and per-agent automatic entropy tuning.

All N agents' networks are stacked: one weight tensor per layer holds every agent's (or every
critic's) weights, so each layer is one batched matmul instead of N small ones. Agents whose sizes
differ (Pusher: action sizes 3/1/3) are zero-padded to the largest; masks keep the padding out of
actions, log-probabilities and losses.

    learner = MASAC(obs_dims, act_dims, state_dim)
    actions, psi = learner.act(obs)                 # psi: what the buffer stores (mean, log_std, u)
    out = learner.update(batch)                     # one gradient step for all agents
    out["td_error"], out["psi_new"]                 # hand back to the buffer
"""

import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def is_weights(log_ratio, keep, clip=None, normalize=True):
    """Multi-agent importance weights (Foerster et al. 2017), detached.

    log_ratio (n, B): log pi_j(u_j | o_j) - log mu_j(u_j | o_j) per agent j and row; keep (B,) rows
    in use. Agent i's weight is exp(clip(sum over j != i, -7, 7)): never its own ratio. Optionally
    truncated at `clip`, then self-normalised to mean 1 over the kept rows. Returns (n, B).
    """
    w = (log_ratio.sum(0, keepdim=True) - log_ratio).clamp(-7.0, 7.0).exp()
    if clip is not None:
        w = w.clamp(max=clip)
    # choice: truncation first, then normalisation, per agent, over the rows the strict window kept
    if normalize:
        w = w / ((w * keep).sum(-1, keepdim=True) / keep.sum().clamp(min=1.0))
    return w.detach()


def refer_near(log_ratio, c_max):
    """ReF-ER: near-policy iff 1/c_max < rho < c_max, with log rho clamped to [-7, 7]. (n, B) float."""
    return (log_ratio.clamp(-7.0, 7.0).abs() < math.log(c_max)).float()


class StackedMLP(nn.Module):
    """n independent MLPs with the same layer sizes, evaluated in one batched matmul per layer.

    sizes: [in, hidden..., out]; in_dims: each network's real input size (<= in; the rest is zero
    padding, whose weights stay zero). layer_norm: each hidden layer's pre-activations normalised
    over its units, with a gain and bias per network (LayerNorm before the ReLU). Input (n, B, in)
    -> output (n, B, out).
    """

    def __init__(self, n, sizes, in_dims, layer_norm=False):
        super().__init__()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for layer, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = torch.zeros(n, fan_in, fan_out)
            for k in range(n):  # Xavier-uniform on each network's real fan-in
                real_in = in_dims[k] if layer == 0 else fan_in
                bound = math.sqrt(6.0 / (real_in + fan_out))
                w[k, :real_in].uniform_(-bound, bound)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(n, 1, fan_out)))
        hidden = sizes[1:-1] if layer_norm else []
        self.norm_gains = nn.ParameterList([nn.Parameter(torch.ones(n, 1, h)) for h in hidden])
        self.norm_biases = nn.ParameterList([nn.Parameter(torch.zeros(n, 1, h)) for h in hidden])

    def forward(self, x):
        """x: (n, B, in), or (1, B, in) to give every network the same input."""
        for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x.expand(w.shape[0], -1, -1), w)  # bias added inside the matmul
            if layer < len(self.weights) - 1:
                if len(self.norm_gains):
                    x = F.layer_norm(x, x.shape[-1:]) * self.norm_gains[layer] + self.norm_biases[layer]
                x = x.relu_()  # in place: baddbmm's backward needs its inputs, not its output
        return x


# --- stacked agents: the plumbing both learners (this file and matd3.py) use --------------------

def register_agent_layout(module, act_dims):
    """Buffers on module that place each agent's actions in the padded (n, B, a_max) layout:
    act_mask (n, 1, a_max), 1 on real action dims; joint_index, where the real dims sit in the
    flattened layout; own_slice (n, 1, sum A), 1 on agent i's own slice of the joint action."""
    n, a_max = len(act_dims), max(act_dims)
    module.register_buffer("act_mask", (torch.arange(a_max)[None, :] < torch.tensor(act_dims)[:, None])
                           .float()[:, None, :])
    module.register_buffer("joint_index", torch.tensor([i * a_max + d for i, a in enumerate(act_dims)
                                                        for d in range(a)]))
    owner = torch.repeat_interleave(torch.arange(n), torch.tensor(act_dims))
    module.register_buffer("own_slice", (owner[None, :] == torch.arange(n)[:, None]).float()[:, None, :])


def stack(arrays, width, device):
    """Per-agent (B, d_i) arrays -> (n, B, width) float tensor on device, zero-padded."""
    out = np.zeros((len(arrays), len(arrays[0]), width), np.float32)
    for i, a in enumerate(arrays):  # a loop over the N agents: their sizes differ
        out[i, :, :a.shape[1]] = a
    return torch.from_numpy(out).to(device)


def unstack(x, dims):
    """(n, B, width) tensor -> per-agent (B, d_i) float32 arrays."""
    x = x.detach().cpu().numpy()
    return [x[i, :, :d] for i, d in enumerate(dims)]


def joint_action(a, joint_index):
    """Padded actions (n, B, a_max) -> the joint action (B, sum act_dims), in agent order."""
    return a.permute(1, 0, 2).reshape(a.shape[1], -1)[:, joint_index]


def twin_q(critic, n, state, joint):
    """Twin critics of every agent, stacked as [agent 0..n-1 twin 1, agent 0..n-1 twin 2]: state
    (B, S) and joint (m, B, sum A) with m in {1, n} -> (2, n, B). m = 1: every critic sees the same
    joint action; m = n: agent i's twins see joint[i]."""
    x = torch.cat([state.expand(joint.shape[0], -1, -1), joint], dim=-1)
    return critic(x if x.shape[0] == 1 else x.repeat(2, 1, 1))[..., 0].view(2, n, -1)


def batch_tensors(batch, obs_width, device, weights=None, mask=None):
    """A Batch from pcper.ReplayBuffer as (n, B, ...) tensors on device, with the rows kept (mask,
    default all) and their critic weights (weights times keep)."""
    done = torch.as_tensor(batch.terminated, device=device)
    keep = torch.ones(len(done), device=device) if mask is None else torch.as_tensor(mask, device=device).float()
    return dict(obs=stack(batch.obs, obs_width, device), next_obs=stack(batch.next_obs, obs_width, device),
                state=torch.as_tensor(batch.state, device=device),
                next_state=torch.as_tensor(batch.next_state, device=device),
                joint=torch.as_tensor(np.concatenate(batch.act, axis=1), device=device),
                rew=torch.as_tensor(batch.rew, device=device).T, done=done, keep=keep,
                horizon=torch.as_tensor(batch.horizon, device=device),
                w=keep if weights is None else keep * torch.as_tensor(weights, device=device),
                rows=keep.sum().clamp(min=1.0), psi=batch.psi)


@torch.no_grad()
def polyak(target, source, tau):
    """target <- (1 - tau) target + tau source, parameter by parameter."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)  # a handful of stacked tensors: a plain loop costs nothing


CORRECTIONS = ("none", "is", "refer")  # the loss side of the replay strategies


def gaussian_log_prob(u, mean, log_std, mask):
    """log N(u; mean, exp(log_std)^2) summed over the real action dims: (n, B, A) -> (n, B).

    In pre-tanh space: likelihood ratios of tanh-Gaussian policies need nothing more, since the
    tanh Jacobians of the two policies cancel."""
    return ((-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)) * mask).sum(-1)


def tanh_gaussian_log_prob(u, mean, log_std, mask):
    """log pi(tanh(u)) for pre-tanh samples u, summed over the real action dims: (n, B, A) -> (n, B).

    The tanh correction log(1 - tanh(u)^2) is written 2 (log 2 - u - softplus(-2u)), which is exact
    and stays finite where tanh(u) rounds to +-1.
    """
    squash = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return gaussian_log_prob(u, mean, log_std, mask) - (squash * mask).sum(-1)


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new, mask):
    """KL(old || new) of diagonal Gaussians over the real action dims: (n, B, A) -> (n, B)."""
    kl = (log_std_new - log_std_old
          + 0.5 * ((2 * log_std_old).exp() + (mean_old - mean_new) ** 2) / (2 * log_std_new).exp() - 0.5)
    return (kl * mask).sum(-1)


class MASAC(nn.Module):
    """MASAC for N agents. Defaults are the paper's settings (README, "Departures" for the rest)."""

    def __init__(self, obs_dims, act_dims, state_dim, hidden=256, lr=1e-3, gamma=0.99, tau=0.005,
                 alpha0=1.0, autotune=True, device="cpu", correction="none", is_clip=None, is_normalize=True,
                 refer_c=4.0, refer_a=5e-7, refer_d=0.1, refer_eta=1e-4, refer_beta0=0.3, actor_lr=None,
                 critic_layernorm=False, shared_actor=False, target_entropy=None):
        """actor_lr: the actors' Adam learning rate (default lr, which the critics and alpha use);
        target_entropy: every agent's entropy target (default: -|A_i| for agent i);
        critic_layernorm: LayerNorm before each hidden ReLU of the critics; shared_actor: one actor
        whose parameters every agent uses (parameter sharing; the agents' observation and action
        sizes must agree).

        correction: the loss side of the replay strategy: "none", "is" (multi-agent importance
        sampling: critic i weighted by the other agents' likelihood ratios, clipped in log space
        to [-7, 7], truncated at is_clip if given, self-normalised over the batch unless
        is_normalize is False) or "refer" (multi-agent ReF-ER with the constants C, A, D, eta and
        beta0 of the README's ReF-ER section)."""
        super().__init__()
        if correction not in CORRECTIONS:
            raise ValueError(f"correction must be one of {list(CORRECTIONS)}; got {correction!r}")
        self.correction, self.is_clip, self.is_normalize = correction, is_clip, is_normalize
        self.refer_c, self.refer_a, self.refer_d, self.refer_eta = refer_c, refer_a, refer_d, refer_eta
        self.obs_dims, self.act_dims = list(obs_dims), list(act_dims)
        self.n, self.gamma, self.tau, self.autotune = len(obs_dims), gamma, tau, autotune
        self.device = torch.device(device)
        n, o_max, a_max = self.n, max(obs_dims), max(act_dims)
        self.shared_actor = shared_actor
        if shared_actor and (len(set(obs_dims)) > 1 or len(set(act_dims)) > 1):
            raise ValueError(f"shared_actor needs agents of one observation and action size; got "
                             f"observations {list(obs_dims)} and actions {list(act_dims)}")
        self.actor = StackedMLP(1 if shared_actor else n, [o_max, hidden, hidden, 2 * a_max], obs_dims)
        critic_in = state_dim + sum(act_dims)
        # critics stacked as [agent 0..N-1 twin 1, agent 0..N-1 twin 2]
        self.critic = StackedMLP(2 * n, [critic_in, hidden, hidden, 1], [critic_in] * (2 * n),
                                 layer_norm=critic_layernorm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.full((n,), math.log(alpha0)))
        register_agent_layout(self, act_dims)
        self.register_buffer("target_entropy", -torch.tensor(act_dims, dtype=torch.float32) if target_entropy is None
                             else torch.full((n,), float(target_entropy)))
        self.register_buffer("refer_beta", torch.full((n,), float(refer_beta0)))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))  # gradient steps, for c_max
        self.to(self.device)
        # fused: one kernel per step for all of a network's tensors (foreach Adam spends a fifth of
        # the update in elementwise passes here)
        actor_lr = lr if actor_lr is None else actor_lr
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=lr, fused=True)

    # --- the policy ---------------------------------------------------------------------------

    def policy(self, obs):
        """obs (n, B, o_max) -> mean, log_std (n, B, a_max) of the pre-tanh Gaussian."""
        if self.shared_actor:  # every agent's rows through the one network, as one batch
            out = self.actor(obs.reshape(1, -1, obs.shape[-1])).view(*obs.shape[:2], -1)
        else:
            out = self.actor(obs)
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, mean, log_std):
        """Reparametrised sample from the policy (mean, log_std): a = tanh(u) and log pi(a) (n, B)."""
        u = mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u) * self.act_mask, tanh_gaussian_log_prob(u, mean, log_std, self.act_mask)

    def c_max(self):
        """ReF-ER's trust bound c_max(t) = 1 + C / (1 + A t), t = gradient steps so far."""
        return 1.0 + self.refer_c / (1.0 + self.refer_a * float(self.n_updates))

    @torch.no_grad()
    def act(self, obs, deterministic=False):
        """obs: per-agent (B, o_i) or (o_i,) arrays. Returns per-agent actions in [-1, 1] and the
        snapshot psi (per-agent dicts of mean, log_std, u) that the buffer stores."""
        single = np.ndim(obs[0]) == 1
        x = stack([np.atleast_2d(o) for o in obs], max(self.obs_dims), self.device)
        mean, log_std = self.policy(x)
        u = mean if deterministic else mean + log_std.exp() * torch.randn_like(mean)
        dims = self.act_dims
        actions = unstack(torch.tanh(u), dims)
        psi = [dict(mean=m, log_std=s, u=z) for m, s, z in zip(unstack(mean, dims), unstack(log_std, dims),
                                                               unstack(u, dims))]
        if single:
            actions = [a[0] for a in actions]
            psi = [{k: v[0] for k, v in p.items()} for p in psi]
        return actions, psi

    @torch.no_grad()
    def snapshots(self, obs):
        """The current snapshot of every agent on per-agent obs (m, o_i), in one stacked pass:
        per-agent dicts of mean and log_std (m, a_i). For the buffer's drift refresh."""
        mean, log_std = self.policy(stack(list(obs), max(self.obs_dims), self.device))
        return [dict(mean=m, log_std=s) for m, s in zip(unstack(mean, self.act_dims), unstack(log_std, self.act_dims))]

    # --- learning -----------------------------------------------------------------------------

    def update(self, batch, weights=None, mask=None, far_fraction=None):
        """One gradient step for every agent on a Batch from pcper.ReplayBuffer: critic, actor,
        entropy coefficient, Polyak targets, in that order.

        weights (B,): per-row critic-loss weights (PER importance weights); mask (B,) bool: rows to
        learn from at all (the strict zeta-consistent window); both default to all ones.
        far_fraction (N,): ReF-ER's far-policy fraction over the buffer (default: this batch's).
        Returns a dict: losses and alpha per agent, td_error (B,) = mean over agents and twins of
        |y_i - Q_i^k|, psi_new (per-agent dicts of mean, log_std), and the correction's
        diagnostics (IS weights; ReF-ER's far flags (B, N), beta and c_max).
        """
        b = batch_tensors(batch, max(self.obs_dims), self.device, weights, mask)
        # the current policy on the batch, with gradient: the critic step leaves the actors as they
        # are, so the actor step reuses this pass
        mean, log_std = self.policy(b["obs"])
        out = {}
        critic_w, near, old = self._correction(b, mean, log_std, out)
        td = self._critic_step(b, critic_w, out)
        logp = self._actor_step(b, mean, log_std, near, old, out)
        if self.autotune:
            self._alpha_step(logp, b)
        polyak(self.critic_target, self.critic, self.tau)
        if self.correction == "refer":
            self._refer_beta_step(near, far_fraction, out)
        self.n_updates += 1
        out.update(alpha=self.log_alpha.exp().tolist(), td_error=td,
                   psi_new=[dict(mean=m, log_std=s) for m, s in zip(unstack(mean, self.act_dims),
                                                                    unstack(log_std, self.act_dims))])
        return out

    def _correction(self, b, mean, log_std, out):
        """The replay strategy's loss side: agent i's per-row critic weights (n, B), ReF-ER's near
        flags (n, B) or None, and the stored snapshot as tensors (None without a correction)."""
        critic_w = b["w"].expand(self.n, -1)
        if self.correction == "none":
            return critic_w, None, None
        a_max = max(self.act_dims)
        old = {k: stack([p[k] for p in b["psi"]], a_max, self.device) for k in ("u", "mean", "log_std")}
        # pre-tanh likelihood ratios of the stored sample: the tanh Jacobians of both policies cancel
        log_ratio = (gaussian_log_prob(old["u"], mean.detach(), log_std.detach(), self.act_mask)
                     - gaussian_log_prob(old["u"], old["mean"], old["log_std"], self.act_mask))  # (n, B)
        if self.correction == "is":
            w_is = is_weights(log_ratio, b["keep"], self.is_clip, self.is_normalize)
            kept, rows = w_is * b["keep"], b["rows"]
            out.update(is_weights=w_is.cpu().numpy(), is_weight_mean=(kept.sum(-1) / rows).tolist(),
                       is_weight_max=kept.max(-1).values.tolist(),
                       is_ess=(kept.sum(-1) ** 2 / (kept ** 2).sum(-1).clamp(min=1e-12)).tolist())
            return critic_w * w_is, None, old
        c_max = self.c_max()
        near = refer_near(log_ratio, c_max)
        out.update(far=(near == 0).T.cpu().numpy(), c_max=c_max)
        return critic_w * near, near, old  # a far row gives agent i's critic no gradient

    def _critic_step(self, b, critic_w, out):
        """y_i = r_i + gamma^k (1 - done) (min_k Qbar_i^k(s', a') - alpha_i log pi_i(a'_i | o'_i)), a' from
        the current actors, k the row's horizon (1 but for n-step rows); the twins' squared errors
        summed (as CleanRL). Returns |TD error| (B,)."""
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_a, next_logp = self.sample(*self.policy(b["next_obs"]))
            q_next = twin_q(self.critic_target, self.n, b["next_state"], joint_action(next_a, self.joint_index)[None])
            q_next = q_next.min(0).values
            discount = self.gamma ** b["horizon"]
            y = b["rew"] + discount * (1.0 - b["done"]) * (q_next - alpha[:, None] * next_logp)
        q = twin_q(self.critic, self.n, b["state"], b["joint"][None])
        critic_loss = (((q - y) ** 2).sum(0) * critic_w).sum(-1) / b["rows"]  # (n,)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self.critic_opt.step()
        out["critic_loss"] = critic_loss.tolist()
        return (q.detach() - y).abs().mean(dim=(0, 1)).cpu().numpy().astype(np.float64)

    def _actor_step(self, b, mean, log_std, near, old, out):
        """alpha_i log pi_i - min_k Q_i^k at agent i's fresh action; with ReF-ER,
        beta_i near (that) + (1 - beta_i) KL(mu_i || pi_i). Returns log pi (n, B) of the fresh actions."""
        # agent i's own fresh action carries the gradient; the others' fresh actions are detached,
        # so agent i's loss moves only agent i's policy
        alpha = self.log_alpha.exp().detach()
        a, logp = self.sample(mean, log_std)
        fresh = joint_action(a, self.joint_index)
        joint_i = fresh.detach() + self.own_slice * (fresh - fresh.detach())  # (n, B, sum A)
        self.critic.requires_grad_(False)  # the actor step needs no critic weight gradients
        q_pi = twin_q(self.critic, self.n, b["state"], joint_i).min(0).values
        terms = alpha[:, None] * logp - q_pi
        if self.correction == "refer":  # the KL term on every row, far ones included
            beta = self.refer_beta[:, None]
            kl = gaussian_kl(old["mean"], old["log_std"], mean, log_std, self.act_mask)
            terms = beta * near * terms + (1.0 - beta) * kl
        # far rows (ReF-ER) count in the mean with a zero policy-gradient term, as the KL does
        actor_loss = (terms * b["keep"]).sum(-1) / b["rows"]
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.sum().backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        out["actor_loss"] = actor_loss.tolist()
        return logp

    def _alpha_step(self, logp, b):
        """Per-agent entropy tuning towards the target entropy (-|A_i| by default), over every kept row."""
        alpha_loss = (-self.log_alpha.exp()[:, None] * (logp.detach() + self.target_entropy[:, None])
                      * b["keep"]).sum(-1) / b["rows"]
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.sum().backward()
        self.alpha_opt.step()

    @torch.no_grad()
    def _refer_beta_step(self, near, far_fraction, out):
        """beta_i shrinks by (1 - eta) while the far fraction exceeds D, else moves eta towards 1.
        The far fraction is the buffer's from before this batch's flags are stored (run.py stores
        them right after): one update of lag."""
        far = 1.0 - near.mean(-1) if far_fraction is None else torch.as_tensor(far_fraction, device=self.device).float()
        eta = self.refer_eta
        self.refer_beta.copy_(torch.where(far > self.refer_d, (1 - eta) * self.refer_beta,
                                          (1 - eta) * self.refer_beta + eta))
        out["beta"] = self.refer_beta.tolist()

    # --- checkpoints --------------------------------------------------------------------------

    def checkpoint(self):
        """Everything a resumed run needs: networks, targets, alphas and optimiser states."""
        return dict(model=self.state_dict(), actor_opt=self.actor_opt.state_dict(),
                    critic_opt=self.critic_opt.state_dict(), alpha_opt=self.alpha_opt.state_dict())

    def load_checkpoint(self, state):
        self.load_state_dict(state["model"])
        for name in ("actor_opt", "critic_opt", "alpha_opt"):
            getattr(self, name).load_state_dict(state[name])
