"""The paper's baselines on the loss side: multi-agent importance sampling and
multi-agent ReF-ER, checked against hand computations, torch.distributions and autograd."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from oracles import random_rows
from masac import MASAC, gaussian_kl, is_weights, refer_near, stack
from pcper import ReplayBuffer

TWO = ([4, 3], [2, 1], 5)  # two agents, unequal sizes


def on_policy_batch(learner, dims, rows=64, seed=0):
    """A batch whose stored snapshots are the learner's current policy."""
    rng = np.random.default_rng(seed)
    obs_dims, act_dims, state_dim = dims
    obs = [rng.normal(size=(rows, d)).astype(np.float32) for d in obs_dims]
    actions, psi = learner.act(obs)
    buf = ReplayBuffer(obs_dims, act_dims, state_dim, rows, strategy="uniform", seed=seed)
    f = lambda *shape: rng.normal(size=(rows, *shape)).astype(np.float32)
    buf.add(obs, actions, f(len(obs_dims)), [f(d) for d in obs_dims], f(state_dim), f(state_dim), np.zeros(rows, bool), psi)
    return buf


def test_is_weight_is_one_on_policy():
    torch.manual_seed(0)
    learner = MASAC(*TWO, hidden=16, correction="is", lr=0.0)
    out = learner.update(on_policy_batch(learner, TWO).sample(32))
    np.testing.assert_allclose(out["is_weights"], 1.0, rtol=1e-5)
    assert out["is_ess"] == pytest.approx([32.0, 32.0], rel=1e-5)


def test_is_weight_matches_hand_computation_and_torch_distributions():
    torch.manual_seed(1)
    learner = MASAC(*TWO, hidden=16, correction="is", is_normalize=False, lr=0.0)
    batch = random_rows(*TWO, 16).sample(16)
    obs = stack(batch.obs, 4, learner.device)
    with torch.no_grad():
        mean, log_std = learner.policy(obs)
    log_ratio = []
    for j, d in enumerate(TWO[1]):
        u, p = torch.as_tensor(batch.psi[j]["u"]), batch.psi[j]
        current = Normal(mean[j, :, :d], log_std[j, :, :d].exp()).log_prob(u).sum(-1)
        behaviour = Normal(torch.as_tensor(p["mean"]), torch.as_tensor(p["log_std"]).exp()).log_prob(u).sum(-1)
        log_ratio.append(current - behaviour)
    expected = [torch.exp(torch.clamp(log_ratio[1], -7, 7)), torch.exp(torch.clamp(log_ratio[0], -7, 7))]
    out = learner.update(batch)
    for i in range(2):  # agent 0 is weighted by agent 1's ratio and agent 1 by agent 0's
        np.testing.assert_allclose(out["is_weights"][i], expected[i].numpy(), rtol=1e-4)


def test_is_weight_never_contains_the_agents_own_ratio():
    log_ratio = torch.tensor([[0.5, -0.2], [1.0, 0.3], [-0.4, 0.1]])
    keep = torch.ones(2)
    moved = log_ratio.clone()
    moved[0] += 3.0  # agent 0's own ratio changes
    a, b = is_weights(log_ratio, keep, normalize=False), is_weights(moved, keep, normalize=False)
    torch.testing.assert_close(a[0], b[0])
    assert not torch.allclose(a[1], b[1]) and not torch.allclose(a[2], b[2])
    torch.testing.assert_close(a[0], torch.exp(log_ratio[1] + log_ratio[2]))


def test_is_clip_truncation_and_self_normalisation():
    log_ratio = torch.tensor([[10.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    keep = torch.ones(3)
    w = is_weights(log_ratio, keep, normalize=False)
    assert w[1, 0] == pytest.approx(math.exp(7))  # the log-sum is clipped at 7
    assert is_weights(log_ratio, keep, clip=2.0, normalize=False)[1].max() == 2.0
    assert is_weights(log_ratio, keep)[1].mean() == pytest.approx(1.0)


@pytest.mark.parametrize("log_rho, c_max, near", [
    (math.log(5.0) - 1e-6, 5.0, 1.0), (math.log(5.0), 5.0, 0.0), (-math.log(5.0) + 1e-6, 5.0, 1.0),
    (-math.log(5.0), 5.0, 0.0), (0.0, 1.01, 1.0), (50.0, 5.0, 0.0), (-50.0, 5.0, 0.0),
])
def test_refer_classification_at_the_boundaries(log_rho, c_max, near):
    assert refer_near(torch.tensor([[log_rho]], dtype=torch.float64), c_max).item() == near


def test_refer_c_max_schedule():
    learner = MASAC(*TWO, hidden=8, correction="refer")
    assert learner.c_max() == 5.0
    learner.n_updates.fill_(2_000_000)
    assert learner.c_max() == pytest.approx(1 + 4 / (1 + 5e-7 * 2_000_000))


@pytest.mark.parametrize("far, expected", [(0.5, 0.3 * (1 - 1e-4)), (0.05, 0.3 * (1 - 1e-4) + 1e-4)])
def test_refer_beta_rule_both_branches(far, expected):
    torch.manual_seed(2)
    learner = MASAC(*TWO, hidden=8, correction="refer")
    out = learner.update(random_rows(*TWO, 32).sample(16), far_fraction=np.array([far, far]))
    assert out["beta"] == pytest.approx([expected, expected], rel=1e-6)


def test_far_fraction_matches_brute_force_recount():
    rng = np.random.default_rng(3)
    buf = ReplayBuffer(*TWO, capacity=50, strategy="refer", seed=0)
    buf.add(**transitions_for(buf, 30, rng))
    for step in range(40):
        if step % 7 == 6:  # overwrite: new rows enter near-policy
            buf.add(**transitions_for(buf, 9, rng))
        idx = rng.integers(0, buf.size, 12)  # duplicates included
        buf.set_far(idx, rng.random((12, 2)) < 0.4)
        recount = buf.far[:buf.size].sum(axis=0) / buf.size
        np.testing.assert_allclose(buf.far_fraction(), recount)


def transitions_for(buf, n, rng):
    f = lambda *shape: rng.normal(size=(n, *shape)).astype(np.float32)
    psi = [dict(mean=f(d), log_std=f(d) * 0.1, u=f(d)) for d in buf.act_dims]
    return dict(obs=[f(d) for d in buf.obs_dims], act=[np.tanh(f(d)) for d in buf.act_dims], rew=f(buf.n_agents),
                next_obs=[f(d) for d in buf.obs_dims], state=f(buf.state_dim), next_state=f(buf.state_dim),
                terminated=np.zeros(n, bool), psi=psi)


def grads(learner):
    return ([p.grad.clone() for p in learner.critic.parameters()], [p.grad.clone() for p in learner.actor.parameters()])


def test_far_row_gives_no_critic_or_policy_gradient():
    """Row 1 is far-policy for agent 0 only: changing its reward or state must not move agent 0's
    critic gradient nor agent 0's policy-gradient term; agent 1 (near) sees both."""
    torch.manual_seed(4)
    learner = MASAC(*TWO, hidden=16, correction="refer", lr=0.0)
    buf = on_policy_batch(learner, TWO, rows=4)
    batch = buf.sample(4)
    batch.idx[:] = np.arange(4)
    for name in ("obs", "next_obs", "act"):
        setattr(batch, name, [buf.record[:4, sl].copy() for sl in buf._agent_slices[name]])
    batch.psi = [{k: buf.record[:4, buf._agent_slices[k][i]].copy() for k in ("mean", "log_std", "u")} for i in range(2)]
    batch.rew, batch.state = buf.record[:4, buf._field["rew"]].copy(), buf.record[:4, buf._field["state"]].copy()
    batch.next_state, batch.terminated = buf.record[:4, buf._field["next_state"]].copy(), np.zeros(4, np.float32)
    batch.psi[0]["mean"][1] += 20.0  # agent 0's behaviour policy was far away on row 1
    torch.manual_seed(40)  # both updates draw the same fresh actions
    base = learner.update(batch)
    assert base["far"][1].tolist() == [True, False] and not base["far"][[0, 2, 3]].any()
    critic0, actor0 = grads(learner)

    batch.rew[1] += 5.0
    batch.state[1] += 1.0
    learner.refer_beta.fill_(0.3)  # undo the first update's beta step (lr = 0 froze everything else)
    torch.manual_seed(40)
    learner.update(batch)
    critic1, actor1 = grads(learner)
    n = 2
    for g0, g1 in zip(critic0, critic1):  # critics stacked [agent 0, agent 1] x twins
        torch.testing.assert_close(g0[[0, n]], g1[[0, n]])
        assert not torch.allclose(g0[[1, n + 1]], g1[[1, n + 1]])
    for g0, g1 in zip(actor0, actor1):  # actor 0 saw row 1 only through its KL term
        torch.testing.assert_close(g0[0], g1[0])
        assert not torch.allclose(g0[1], g1[1])


def test_kl_term_gradient_matches_autograd_of_closed_form():
    torch.manual_seed(5)
    m0, s0 = torch.randn(2, 6, 3), torch.randn(2, 6, 3) * 0.3
    m1, s1 = torch.randn(2, 6, 3, requires_grad=True), (torch.randn(2, 6, 3) * 0.3).requires_grad_()
    mask = torch.tensor([[1.0, 1, 1], [1, 0, 0]])[:, None, :]
    ours = gaussian_kl(m0, s0, m1, s1, mask)
    g_ours = torch.autograd.grad(ours.sum(), [m1, s1])
    reference = (kl_divergence(Normal(m0, s0.exp()), Normal(m1, s1.exp())) * mask).sum(-1)
    g_ref = torch.autograd.grad(reference.sum(), [m1, s1])
    torch.testing.assert_close(ours, reference)
    for a, b in zip(g_ours, g_ref):
        torch.testing.assert_close(a, b)


def test_per_weights_scale_every_agents_critic_loss():
    torch.manual_seed(6)
    a, b = MASAC(*TWO, hidden=8), MASAC(*TWO, hidden=8)
    b.load_state_dict(a.state_dict())
    batch = random_rows(*TWO, 32).sample(16)
    torch.manual_seed(7)
    plain = a.update(batch)
    torch.manual_seed(7)
    doubled = b.update(batch, weights=np.full(16, 2.0, np.float32))
    np.testing.assert_allclose(doubled["critic_loss"], 2 * np.array(plain["critic_loss"]), rtol=1e-5)


def test_refer_actor_kl_term_is_kl_of_behaviour_from_current_policy():
    # beta = 0: agent i's actor loss is the batch mean of KL(mu_i || pi_i) alone, behaviour first
    torch.manual_seed(8)
    learner = MASAC(*TWO, hidden=8, correction="refer", refer_beta0=0.0)
    batch = random_rows(*TWO, 32).sample(16)
    current = learner.snapshots(batch.obs)
    out = learner.update(batch)
    for i, (old, new) in enumerate(zip(batch.psi, current)):
        behaviour = Normal(torch.as_tensor(old["mean"]), torch.as_tensor(old["log_std"]).exp())
        policy = Normal(torch.as_tensor(new["mean"]), torch.as_tensor(new["log_std"]).exp())
        expected = kl_divergence(behaviour, policy).sum(-1).mean().item()
        reversed_kl = kl_divergence(policy, behaviour).sum(-1).mean().item()
        assert out["actor_loss"][i] == pytest.approx(expected, rel=1e-4)
        assert abs(expected - reversed_kl) > 0.1 * expected  # the test can tell the two apart
