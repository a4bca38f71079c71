"""MATD3 against TD3's maths: the smoothed, clipped, twin-min, terminal-masked target computed by
hand; the delayed actor and target updates; the L2 drift of a deterministic buffer against a
brute-force recount; and matd3 runs through run.py on every task, resumed exactly."""

import csv
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import envs
import run
import training
from masac import batch_tensors
from matd3 import MATD3
from pcper import ReplayBuffer
from test_run import TINY, rows, train

OBS, ACT, STATE = [3, 2], [2, 1], 4


def tiny_batch(rng, b=5):
    f = lambda *shape: rng.standard_normal(shape).astype(np.float32)
    return SimpleNamespace(obs=[f(b, o) for o in OBS], next_obs=[f(b, o) for o in OBS],
                           act=[np.tanh(f(b, a)) for a in ACT], rew=f(b, len(OBS)), state=f(b, STATE),
                           next_state=f(b, STATE), terminated=np.resize(np.array([0, 1, 0, 0, 1], np.float32), b),
                           horizon=np.resize(np.array([1, 3, 2, 1, 5], np.float32), b),
                           psi=[dict(mu=np.zeros((b, a), np.float32)) for a in ACT])


def mlp(net, k, x):
    """Network k of a StackedMLP on x (B, real in), one agent at a time in NumPy."""
    ws, bs = [w[k].detach().numpy() for w in net.weights], [b[k, 0].detach().numpy() for b in net.biases]
    for layer, (w, b) in enumerate(zip(ws, bs)):
        x = x @ w[:x.shape[1]] + b
        x = np.maximum(x, 0) if layer < len(ws) - 1 else x
    return x


def test_td3_target_by_hand():
    torch.manual_seed(0)
    learner = MATD3(OBS, ACT, STATE, hidden=8, gamma=0.9, target_clip=0.5)
    with torch.no_grad():  # targets unlike the online networks, so using the wrong ones shows
        for p in [*learner.actor_target.parameters(), *learner.critic_target.parameters()]:
            p.add_(0.3 * torch.randn_like(p))
    batch = tiny_batch(np.random.default_rng(1))
    noise = torch.tensor([[[0.9, -0.2]] * 5, [[-0.7, 3.0]] * 5])  # beyond the clip, within it, and padding
    b = batch_tensors(batch, 3, "cpu")
    y = learner.target_q(b, noise).numpy()
    actions = []
    for i, a in enumerate(ACT):
        mu = np.tanh(mlp(learner.actor_target, i, batch.next_obs[i]))[:, :a]
        actions.append(np.clip(mu + np.clip(noise[i, :, :a].numpy(), -0.5, 0.5), -1, 1))
    x = np.concatenate([batch.next_state, *actions], axis=1)
    for i in range(len(OBS)):
        q = np.minimum(mlp(learner.critic_target, i, x)[:, 0], mlp(learner.critic_target, len(OBS) + i, x)[:, 0])
        expected = batch.rew[:, i] + 0.9 ** batch.horizon * (1 - batch.terminated) * q  # n-step rows: 0.9^k
        np.testing.assert_allclose(y[i], expected, rtol=1e-5, atol=1e-5)
    end = batch.terminated == 1
    assert np.allclose(y[:, end], batch.rew[end].T)  # terminal rows: y = r


def test_actor_and_targets_move_every_second_update_and_the_critics_every_update():
    torch.manual_seed(0)
    learner = MATD3(OBS, ACT, STATE, hidden=8)
    rng = np.random.default_rng(0)
    flat = lambda net: torch.cat([p.detach().flatten() for p in net.parameters()]).clone()
    moved = []
    for _ in range(4):
        before = {k: flat(getattr(learner, k)) for k in ("actor", "critic", "actor_target", "critic_target")}
        out = learner.update(tiny_batch(rng))
        moved.append({k: not torch.equal(v, flat(getattr(learner, k))) for k, v in before.items()}
                     | {"actor_loss": out["actor_loss"] is not None})
    assert [m["critic"] for m in moved] == [True] * 4
    for key in ("actor", "actor_target", "critic_target", "actor_loss"):
        assert [m[key] for m in moved] == [False, True, False, True], key


def test_exploration_noise_is_clipped_and_the_snapshot_is_mu_before_it():
    torch.manual_seed(0)
    learner = MATD3(OBS, ACT, STATE, hidden=8, explore_std=5.0)
    obs = [np.random.default_rng(0).standard_normal((200, o)).astype(np.float32) for o in OBS]
    actions, psi = learner.act(obs)
    mu, _ = learner.act(obs, deterministic=True)
    for a, p, m in zip(actions, psi, mu):
        assert a.min() >= -1 and a.max() <= 1 and (np.abs(a) == 1).any()  # std 5: most draws clipped
        np.testing.assert_array_equal(p["mu"], m)


def test_exploration_and_smoothing_noise_have_their_stds():
    torch.manual_seed(0)
    learner = MATD3(OBS, ACT, STATE, hidden=8, explore_std=0.1, target_std=0.2)
    obs = [np.random.default_rng(0).standard_normal((4000, o)).astype(np.float32) * 0.1 for o in OBS]
    actions, _ = learner.act(obs)
    mu, _ = learner.act(obs, deterministic=True)
    for a, m in zip(actions, mu):
        assert 0.095 < np.std(a - m) < 0.105
    seen = []
    target_q = learner.target_q
    learner.target_q = lambda b, noise: seen.append(noise) or target_q(b, noise)
    learner.update(tiny_batch(np.random.default_rng(1), b=4000))
    assert 0.195 < float(seen[0].std()) < 0.205  # before its clip at 0.5


def test_the_actor_climbs_the_first_twin_only():
    torch.manual_seed(0)
    learner = MATD3(OBS, ACT, STATE, hidden=8)
    batch = tiny_batch(np.random.default_rng(2), b=64)
    b = batch_tensors(batch, 3, "cpu")
    actions = [np.tanh(mlp(learner.actor, i, batch.obs[i]))[:, :a] for i, a in enumerate(ACT)]
    x = np.concatenate([batch.state, *actions], axis=1)
    q1 = np.array([mlp(learner.critic, i, x)[:, 0] for i in range(len(OBS))])
    q2 = np.array([mlp(learner.critic, len(OBS) + i, x)[:, 0] for i in range(len(OBS))])
    assert not np.allclose(q1, np.minimum(q1, q2))  # the twins differ here: the choice shows
    loss = learner._actor_step(b, learner.policy(b["obs"]))
    np.testing.assert_allclose(loss, -q1.mean(axis=1), rtol=1e-5, atol=1e-6)


def test_targets_move_by_tau_towards_the_online_networks():
    torch.manual_seed(0)
    learner = MATD3(OBS, ACT, STATE, hidden=8, tau=0.01)
    rng = np.random.default_rng(3)
    learner.update(tiny_batch(rng))  # a critic-only step: the targets stay
    old = {k: [p.detach().clone() for p in getattr(learner, k).parameters()] for k in ("actor_target", "critic_target")}
    learner.update(tiny_batch(rng))  # the actor's turn: both targets move
    for k, online in (("actor_target", learner.actor), ("critic_target", learner.critic)):
        for before, target, source in zip(old[k], getattr(learner, k).parameters(), online.parameters()):
            torch.testing.assert_close(target, before + 0.01 * (source - before), rtol=1e-5, atol=1e-7)


def test_a_deterministic_buffers_drift_is_the_l2_distance_averaged_over_agents():
    torch.manual_seed(0)
    learner, rng, n = MATD3(OBS, ACT, STATE, hidden=8), np.random.default_rng(0), 64
    buf = ReplayBuffer(OBS, ACT, STATE, n, kind="deterministic", strategy="pcper", seed=0)
    batch = tiny_batch(rng, 5)
    obs = [rng.standard_normal((n, o)).astype(np.float32) for o in OBS]
    actions, psi = learner.act(obs)
    buf.add(obs, actions, rng.standard_normal((n, 2)), obs, rng.standard_normal((n, STATE)),
            rng.standard_normal((n, STATE)), np.zeros(n, bool), psi)
    for _ in range(6):  # the actors move
        learner.update(batch)
    buf.refresh_drift(learner.snapshots, rows=np.arange(n), joint=True)
    expected = np.zeros(n)
    for row in range(n):  # one row and one agent at a time
        now, _ = learner.act([o[row] for o in obs], deterministic=True)
        expected[row] = np.mean([np.sqrt(np.sum((psi[i]["mu"][row] - now[i]) ** 2)) for i in range(len(OBS))])
    assert expected.min() > 0
    np.testing.assert_allclose(buf.drift[:n], expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("env", list(envs.TASKS))
def test_a_short_matd3_pcper_run_on_each_task(tmp_path, env):
    run_dir = train(tmp_path, "--env", env, "--algo", "matd3", "--replay", "pcper", "--steps", "150",
                    "--learning-starts", "60")  # a row before learning and two after
    config = json.load(open(os.path.join(run_dir, "config.json")))
    assert config["algo"] == "matd3" and config["drift"] == "deterministic"
    with open(os.path.join(run_dir, "progress.csv"), newline="") as f:
        lines = list(csv.reader(f))
    assert len(lines) == 4 and {len(line) for line in lines} == {len(lines[0])}  # every row fits the header
    last = rows(run_dir)[-1]
    assert last["step"] == "150" and float(last["critic_loss"]) >= 0 and float(last["median_drift"]) > 0
    assert "alpha_0" not in last and "log_std_0" not in last


def test_matd3_resumes_exactly(tmp_path):
    flags = ("--algo", "matd3", "--replay", "pcper", "--steps", "250")
    full = train(tmp_path / "full", *flags)
    part = train(tmp_path / "part", *flags, "--stop-at", "137")  # mid-episode, on an odd update
    run.main(["--resume", part, "--no-progress"])
    assert open(os.path.join(full, "progress.csv"), "rb").read() == open(os.path.join(part, "progress.csv"), "rb").read()


@pytest.mark.parametrize("replay", ["is", "refer"])
def test_matd3_refuses_likelihood_corrections_in_one_line(tmp_path, capsys, replay):
    with pytest.raises(SystemExit) as stop:
        train(tmp_path, "--algo", "matd3", "--replay", replay)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "behaviour likelihoods" in err and len(err.strip().splitlines()) == 1
    assert not tmp_path.exists() or not os.listdir(tmp_path)  # no run folder


def test_a_run_recorded_before_the_learner_choice_is_still_found_by_its_grid(tmp_path, capsys):
    flags = ("--replay", "uniform", "--steps", "60")
    run_dir = train(tmp_path, *flags)
    path = os.path.join(run_dir, "config.json")
    config = json.load(open(path))
    for key in training.LATER_SETTINGS:
        del config[key]
    json.dump(config, open(path, "w"))
    run.main([*TINY, "--runs-dir", str(tmp_path), *flags, "--seeds", "1"])
    assert f"skip {run_dir}: complete" in capsys.readouterr().err
