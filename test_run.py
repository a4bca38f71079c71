"""run.py end to end: smoke runs on every task and strategy, reproducibility, resume, Ctrl-C, bad flags."""

import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import envs
import run

TINY = ("--learning-starts 40 --hidden 16 --batch-size 16 --buffer-size 2000 --eval-every 100 "
        "--eval-episodes 1 --log-every 50 --checkpoint-every 100 --refresh-rows 32 --no-progress").split()
HERE = os.path.dirname(os.path.abspath(__file__))


def train(tmp_path, *flags):
    return run.main([*TINY, "--runs-dir", str(tmp_path), *flags])


def rows(run_dir, name="progress.csv"):
    with open(os.path.join(run_dir, name), newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("env", list(envs.TASKS))
@pytest.mark.parametrize("replay", list(run.STRATEGIES))
def test_smoke_every_task_and_strategy(tmp_path, env, replay):
    options = {"halfcheetah": ["--env-option", "agent_obsk=0"]}.get(env, [])
    run_dir = train(tmp_path, "--env", env, "--replay", replay, "--steps", "100", *options)
    log = rows(run_dir)
    assert [int(r["step"]) for r in log] == [50, 100]
    last = log[-1]
    assert last["eval_step"] == "100" and np.isfinite(float(last["eval_return_mean"]))
    assert np.isfinite(float(last["critic_loss"])) and float(last["alpha_0"]) > 0
    if replay in ("pc", "pcper"):
        assert 0 < float(last["window_frac"]) <= 1 and float(last["zeta"]) > 0
    if replay == "is":
        assert float(last["is_weight_mean"]) == pytest.approx(1.0) and float(last["is_ess"]) > 0
    if replay == "refer":
        assert 1 < float(last["refer_c_max"]) <= 5 and 0 <= float(last["refer_far_0"]) <= 1
        assert 0 < float(last["refer_beta_0"]) < 1
    assert os.path.exists(os.path.join(run_dir, "checkpoint.pt"))


def test_spread_settings_and_paper_defaults():
    e = envs.make_env("spread")
    assert (e.n_agents, e.obs_dims, e.act_dims, e.state_dim) == (3, [18] * 3, [5] * 3, 54)
    args = run.build_parser().parse_args([])
    assert (args.env, args.replay, args.batch_size, args.buffer_size, args.learning_starts) == \
        ("spread", ["pcper"], 128, 5_000_000, 5000)
    assert (args.lr, args.tau, args.zeta_target, args.kappa, args.hidden) == (1e-3, 0.005, 0.04, 3.0, 256)


def test_env_adapter_rescales_actions_and_separates_truncation():
    e = envs.make_env("pusher", seed=0)
    assert e._low[0].tolist() == [-2.0] * 3 and (e._scale[0] == 2.0).all()
    spread = envs.make_env("spread", seed=0)
    assert spread._low[0].tolist() == [0.0] * 5 and (spread._scale[0] == 0.5).all()  # [-1, 1] -> [0, 1]
    spread.reset()
    for t in range(25):
        obs, state, rew, terminated, truncated = spread.step([np.zeros(5)] * 3)
    assert truncated and not terminated and rew.shape == (3,) and state.shape == (54,)
    assert np.abs(np.concatenate(obs)).sum() > 0  # the real final observation, not zeros or a reset


def test_env_errors_name_the_choices():
    with pytest.raises(ValueError, match="env must be one of"):
        envs.make_env("pong")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['n'\].*allowed: \['N'"):
        envs.make_env("spread", n=4)


def test_same_seed_same_progress_csv(tmp_path):
    a = train(tmp_path / "a", "--steps", "200", "--seed", "3")
    b = train(tmp_path / "b", "--steps", "200", "--seed", "3")
    c = train(tmp_path / "c", "--steps", "200", "--seed", "4")
    read = lambda d: open(os.path.join(d, "progress.csv"), "rb").read()
    assert read(a) == read(b)
    assert read(a) != read(c)


def test_resume_mid_episode_equals_uninterrupted_run(tmp_path):
    full = train(tmp_path / "full", "--steps", "250", "--replay", "pcper")
    part = train(tmp_path / "part", "--steps", "250", "--replay", "pcper", "--stop-at", "137")  # mid-episode
    assert int(rows(part)[-1]["step"]) == 100
    run.main(["--resume", part, "--no-progress"])
    assert open(os.path.join(full, "progress.csv"), "rb").read() == open(os.path.join(part, "progress.csv"), "rb").read()


def test_ctrl_c_leaves_loadable_checkpoint_and_readable_csv(tmp_path):
    cmd = [sys.executable, os.path.join(HERE, "run.py"), *TINY, "--runs-dir", str(tmp_path), "--steps", "100000"]
    proc = subprocess.Popen(cmd, cwd=HERE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp_path.glob("*/progress.csv")):
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "stopped at step" in err and "Traceback" not in err
    (run_dir,) = tmp_path.glob("*__*")
    stopped = rows(run_dir)
    assert stopped and all(r["step"] for r in stopped)
    run.main(["--resume", str(run_dir), "--steps", str(int(stopped[-1]["step"]) + 60), "--no-progress"])
    assert len(rows(run_dir)) > len(stopped)


def test_strict_window_logs_dropped_fraction(tmp_path):
    run_dir = train(tmp_path, "--steps", "100", "--strict-window")
    dropped = float(rows(run_dir)[-1]["strict_dropped"])
    assert 0 <= dropped <= 1


@pytest.mark.parametrize("replay, refreshes", [("uniform", False), ("per", False), ("is", False),
                                               ("refer", False), ("pc", True), ("pcper", True)])
def test_drift_is_refreshed_only_where_the_window_reads_it(tmp_path, monkeypatch, replay, refreshes):
    calls = []
    original = run.ReplayBuffer.refresh_drift
    monkeypatch.setattr(run.ReplayBuffer, "refresh_drift", lambda self, *a, **k: calls.append(1) or original(self, *a, **k))
    train(tmp_path, "--steps", "60", "--replay", replay)
    assert len(calls) == (60 - 40 if refreshes else 0)  # one per update after --learning-starts 40


@pytest.mark.parametrize("flags, message", [
    (["--env", "pong"], "argument --env: invalid choice: 'pong'"),
    (["--replay", "prioritized"], "argument --replay: invalid choice: 'prioritized'"),
    (["--refer-beta0", "2"], "--refer-beta0 must be in [0, 1]"),
    (["--kappa", "1"], "--kappa must be > 1"),
    (["--steps", "-5"], "argument --steps"),
    (["--env-option", "N4"], "expected KEY=VALUE"),
    (["--env-option", "n_walkers=4"], "not known for --env spread"),
    (["--resume", "/nonexistent/run"], "needs config.json and checkpoint.pt"),
])
def test_bad_flags_give_one_line_and_status_2(flags, message):
    proc = subprocess.run([sys.executable, os.path.join(HERE, "run.py"), *flags], cwd=HERE,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr
