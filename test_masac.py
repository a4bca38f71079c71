"""MASAC's maths checked directly: the tanh log-prob, the target, the entropy targets, and the stacked
(padded) learner against a per-agent reference on the same batch."""

import copy
import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from oracles import PerAgentMASAC, random_rows
from masac import MASAC, tanh_gaussian_log_prob

PUSHER = ([16, 13, 16], [3, 1, 3], 23)  # unequal sizes: the padding case


def test_tanh_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    mean, log_std = torch.randn(3, 50, 4), torch.randn(3, 50, 4) * 0.5
    u = mean + log_std.exp() * torch.randn(3, 50, 4)
    squash = TanhTransform(cache_size=1)
    expected = TransformedDistribution(Normal(mean, log_std.exp()), [squash]).log_prob(squash(u)).sum(-1)
    got = tanh_gaussian_log_prob(u, mean, log_std, torch.ones(3, 1, 4))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-4)


def test_tanh_log_prob_ignores_padded_dims():
    torch.manual_seed(1)
    mean, log_std, u = torch.randn(2, 10, 3), torch.randn(2, 10, 3), torch.randn(2, 10, 3)
    mask = torch.tensor([[1.0, 1, 1], [1, 0, 0]])[:, None, :]
    full = tanh_gaussian_log_prob(u, mean, log_std, mask)
    only_first = tanh_gaussian_log_prob(u[1:, :, :1], mean[1:, :, :1], log_std[1:, :, :1], torch.ones(1, 1, 1))
    torch.testing.assert_close(full[1:], only_first)


def test_log_prob_stays_finite_where_tanh_saturates():
    u = torch.tensor([[[30.0], [-30.0]]])
    out = tanh_gaussian_log_prob(u, torch.zeros_like(u), torch.zeros_like(u), torch.ones(1, 1, 1))
    assert torch.isfinite(out).all()


def test_entropy_target_per_agent():
    learner = MASAC(*PUSHER, hidden=16)
    assert learner.target_entropy.tolist() == [-3.0, -1.0, -3.0]
    assert learner.log_alpha.exp().tolist() == pytest.approx([1.0, 1.0, 1.0])


def no_noise(monkeypatch):
    """Make every policy sample its mean, so two implementations see the same actions."""
    monkeypatch.setattr(torch, "randn_like", torch.zeros_like)


def test_target_and_td_error_on_hand_made_batch(monkeypatch):
    no_noise(monkeypatch)
    torch.manual_seed(2)
    obs_dims, act_dims, state_dim = PUSHER
    learner = MASAC(obs_dims, act_dims, state_dim, hidden=16, gamma=0.9)
    batch = random_rows(obs_dims, act_dims, state_dim, 8).sample(8)
    batch.terminated[:] = [1, 0, 1, 0, 0, 0, 1, 0]
    before = copy.deepcopy(learner)
    out = learner.update(batch)

    # the target by hand, agent by agent, from the networks as they were before the step
    def mlp(net, k, x):
        for layer, (w, b) in enumerate(zip(net.weights, net.biases)):
            x = x @ w[k, :x.shape[1]] + b[k, 0]
            x = torch.relu(x) if layer < len(net.weights) - 1 else x
        return x

    n = len(obs_dims)
    a_max = max(act_dims)
    with torch.no_grad():
        nxt = [mlp(before.actor, i, torch.as_tensor(o)) for i, o in enumerate(batch.next_obs)]
        means = [h[:, :a] for h, a in zip(nxt, act_dims)]
        log_stds = [h[:, a_max:a_max + a].clamp(-20, 2) for h, a in zip(nxt, act_dims)]
        next_joint = torch.cat([torch.tanh(m) for m in means], 1)
        x_next = torch.cat([torch.as_tensor(batch.next_state), next_joint], 1)
        x = torch.cat([torch.as_tensor(batch.state), torch.as_tensor(np.concatenate(batch.act, 1))], 1)
        td = torch.zeros(8)
        for i in range(n):
            squash = TanhTransform(cache_size=1)
            logp = TransformedDistribution(Normal(means[i], log_stds[i].exp()), [squash]).log_prob(squash(means[i])).sum(1)
            q_next = torch.minimum(mlp(before.critic_target, i, x_next), mlp(before.critic_target, n + i, x_next))[:, 0]
            y = torch.as_tensor(batch.rew[:, i]) + 0.9 ** torch.as_tensor(batch.horizon) * (1 - torch.as_tensor(batch.terminated)) * (q_next - 1.0 * logp)
            done = torch.as_tensor(batch.terminated) == 1
            torch.testing.assert_close(y[done], torch.as_tensor(batch.rew[done.numpy(), i]))  # no bootstrap
            q1, q2 = mlp(before.critic, i, x)[:, 0], mlp(before.critic, n + i, x)[:, 0]
            td += ((q1 - y).abs() + (q2 - y).abs()) / 2 / n
    np.testing.assert_allclose(out["td_error"], td.numpy(), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dims", [PUSHER, ([18] * 3, [5] * 3, 54)], ids=["pusher", "spread"])
def test_stacked_learner_equals_per_agent_reference(monkeypatch, dims):
    """Padding and stacking never change an agent's losses, TD errors or updated weights."""
    no_noise(monkeypatch)
    torch.manual_seed(3)
    obs_dims, act_dims, state_dim = dims
    stacked = MASAC(obs_dims, act_dims, state_dim, hidden=32)
    reference = PerAgentMASAC(obs_dims, act_dims, state_dim, hidden=32).copy_from(stacked)
    buf = random_rows(obs_dims, act_dims, state_dim, 256)
    for _ in range(3):  # several steps: the optimiser states must agree too
        batch = buf.sample(32)
        a, b = stacked.update(batch), reference.update(batch)
        np.testing.assert_allclose(a["critic_loss"], b["critic_loss"], rtol=1e-4)
        np.testing.assert_allclose(a["actor_loss"], b["actor_loss"], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(a["alpha"], b["alpha"], rtol=1e-5)
        np.testing.assert_allclose(a["td_error"], b["td_error"], rtol=1e-4, atol=1e-5)
    after = PerAgentMASAC(obs_dims, act_dims, state_dim, hidden=32).copy_from(stacked)
    for p, q in zip(after.parameters(), reference.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
    # the padded input rows of the first layer never learn anything
    for k, o in enumerate(obs_dims):
        assert (stacked.actor.weights[0][k, o:] == 0).all()


def test_psi_and_act_agree_with_the_per_agent_reference():
    learner = MASAC(*PUSHER, hidden=16)
    reference = PerAgentMASAC(*PUSHER, hidden=16).copy_from(learner)
    rng = np.random.default_rng(4)
    obs = [rng.normal(size=(5, d)).astype(np.float32) for d in PUSHER[0]]
    actions, psi = learner.act(obs, deterministic=True)
    snapshots = learner.snapshots(obs)  # one stacked pass, padding cut off
    for i in range(3):
        with torch.no_grad():
            mean, log_std = (x.numpy() for x in reference.policy(i, torch.as_tensor(obs[i])))
        for snapshot in (psi[i], snapshots[i]):
            assert snapshot["mean"].shape == (5, PUSHER[1][i])
            np.testing.assert_allclose(snapshot["mean"], mean, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(snapshot["log_std"], log_std, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(actions[i], np.tanh(mean), rtol=1e-5, atol=1e-6)
    single, _ = learner.act([o[0] for o in obs])
    assert [a.shape for a in single] == [(3,), (1,), (3,)]
    assert all((np.abs(a) <= 1).all() for a in single)


def test_stochastic_psi_records_the_sample_that_acted():
    learner = MASAC(*PUSHER, hidden=16)
    obs = [np.zeros((4, d), np.float32) for d in PUSHER[0]]
    actions, psi = learner.act(obs)
    for a, p in zip(actions, psi):
        np.testing.assert_allclose(a, np.tanh(p["u"]), rtol=1e-6, atol=1e-6)


def test_checkpoint_round_trip():
    torch.manual_seed(5)
    learner = MASAC(*PUSHER, hidden=16)
    buf = random_rows(*PUSHER, 64)
    learner.update(buf.sample(16))
    clone = MASAC(*PUSHER, hidden=16)
    clone.load_checkpoint(copy.deepcopy(learner.checkpoint()))
    batch = buf.sample(16)
    torch.manual_seed(6)
    a = learner.update(batch)
    torch.manual_seed(6)
    b = clone.update(batch)
    assert a["critic_loss"] == b["critic_loss"] and a["actor_loss"] == b["actor_loss"]


def test_mask_removes_rows_from_every_loss(monkeypatch):
    no_noise(monkeypatch)
    torch.manual_seed(7)
    learner = MASAC(*PUSHER, hidden=16)
    clone = copy.deepcopy(learner)
    batch = random_rows(*PUSHER, 32).sample(16)
    mask = np.arange(16) < 8
    full = learner.update(batch, mask=mask)
    half = copy.copy(batch)
    for name in ("obs", "act", "next_obs", "psi"):
        setattr(half, name, [x[:8] if not isinstance(x, dict) else {k: v[:8] for k, v in x.items()}
                             for x in getattr(batch, name)])
    for name in ("rew", "state", "next_state", "terminated", "horizon", "idx", "weights"):
        setattr(half, name, getattr(batch, name)[:8])
    only = clone.update(half)
    np.testing.assert_allclose(full["critic_loss"], only["critic_loss"], rtol=1e-5)
    np.testing.assert_allclose(full["actor_loss"], only["actor_loss"], rtol=1e-5)
    assert math.isclose(sum(full["alpha"]), sum(only["alpha"]), rel_tol=1e-6)


def test_log_std_is_clamped_to_the_spec_range():
    # the actor's last layer set to constants: log_std outputs of -30, -10 (agent 0) and -3, 5 (agent 1)
    learner = MASAC([4, 3], [2, 2], 5, hidden=8)
    with torch.no_grad():
        learner.actor.weights[-1].zero_()
        learner.actor.biases[-1][:, 0, 2:] = torch.tensor([[-30.0, -10.0], [-3.0, 5.0]])
    obs = [np.ones((3, 4), np.float32), np.ones((3, 3), np.float32)]
    _, psi = learner.act(obs, deterministic=True)
    expected = [[-20.0, -10.0], [-3.0, 2.0]]  # [-20, 2]
    for i in range(2):
        np.testing.assert_array_equal(psi[i]["log_std"], np.tile(expected[i], (3, 1)))
        np.testing.assert_array_equal(learner.snapshots(obs)[i]["log_std"], np.tile(expected[i], (3, 1)))


def test_psi_new_is_the_policy_before_the_updates_actor_step():
    torch.manual_seed(0)
    learner = MASAC([3, 2], [2, 1], 4, hidden=16, lr=0.05)  # a large step, so that before and after differ
    batch = random_rows([3, 2], [2, 1], 4, 64).sample(32)
    before = [{k: v.copy() for k, v in p.items()} for p in learner.snapshots(batch.obs)]
    out = learner.update(batch)
    after = learner.snapshots(batch.obs)
    for new, b, a in zip(out["psi_new"], before, after):
        np.testing.assert_allclose(new["mean"], b["mean"], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(new["log_std"], b["log_std"], rtol=1e-6, atol=1e-7)
        assert not np.allclose(new["mean"], a["mean"], atol=1e-4)


# --- settings beyond the paper's (the settings study): each flag reaches the learner -------------

SPREAD = ([18] * 3, [5] * 3, 54)


def learner_from_flags(*flags):
    import run
    import training
    args = run.build_parser().parse_args(["--hidden", "16", *flags])
    env = type("E", (), dict(obs_dims=SPREAD[0], act_dims=SPREAD[1], state_dim=SPREAD[2]))
    return training.learner(args, env)


def test_gamma_flag_reaches_the_target():
    # the hand-made batch above checks that the target discounts by the learner's gamma
    assert learner_from_flags("--gamma", "0.95").gamma == 0.95 and learner_from_flags().gamma == 0.99


def test_actor_lr_moves_only_the_actors_step():
    learner = learner_from_flags("--actor-lr", "3e-4")
    assert [g["lr"] for g in learner.actor_opt.param_groups] == [3e-4]
    assert [g["lr"] for g in learner.critic_opt.param_groups + learner.alpha_opt.param_groups] == [1e-3, 1e-3]
    assert [g["lr"] for g in learner_from_flags().actor_opt.param_groups] == [1e-3]


def test_critic_layernorm_normalises_each_hidden_layer_before_the_relu():
    learner = learner_from_flags("--critic-layernorm")
    critic = learner.critic
    assert [tuple(g.shape) for g in critic.norm_gains] == [(6, 1, 16), (6, 1, 16)]
    assert not list(learner_from_flags().critic.norm_gains) and not list(learner.actor.norm_gains)
    with torch.no_grad():
        for g, b in zip(critic.norm_gains, critic.norm_biases):  # gains and biases of their own
            g.uniform_(0.5, 1.5), b.uniform_(-0.5, 0.5)
        x = torch.randn(1, 7, critic.weights[0].shape[1])
        out = critic(x)
        for k in (0, 4):  # network by network, LayerNorm written out
            h = x[0]
            for layer, (w, bias) in enumerate(zip(critic.weights, critic.biases)):
                h = h @ w[k] + bias[k, 0]
                if layer < 2:
                    z = (h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + 1e-5)
                    h = torch.relu(z * critic.norm_gains[layer][k, 0] + critic.norm_biases[layer][k, 0])
            torch.testing.assert_close(out[k], h, rtol=1e-5, atol=1e-5)


def test_shared_actor_is_one_parameter_set_for_every_agent():
    shared, own = learner_from_flags("--shared-actor"), learner_from_flags()
    assert all(w.shape[0] == 1 for w in shared.actor.weights) and all(w.shape[0] == 3 for w in own.actor.weights)
    assert sum(p.numel() for p in shared.actor.parameters()) * 3 == sum(p.numel() for p in own.actor.parameters())
    obs = np.random.default_rng(0).normal(size=(4, 18)).astype(np.float32)
    acts, psi = shared.act([obs, obs, obs[::-1]], deterministic=True)
    np.testing.assert_allclose(acts[0], acts[1], atol=1e-6)  # one network: the same observation, the same action
    np.testing.assert_allclose(acts[2], acts[0][::-1], atol=1e-6)
    before = [p.detach().clone() for p in shared.actor.parameters()]
    shared.update(random_rows(*SPREAD, 32, seed=1).sample(16))
    assert all(not torch.equal(a, b) for a, b in zip(before, shared.actor.parameters()))
    with pytest.raises(ValueError, match="one observation and action size"):
        MASAC(*PUSHER, hidden=8, shared_actor=True)
    with pytest.raises(ValueError, match="one observation and action size"):  # observations alike, actions not
        MASAC([5, 5, 5], [3, 1, 3], 10, hidden=8, shared_actor=True)
