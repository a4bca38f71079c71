"""run.py end to end: smoke runs on every task and strategy, reproducibility, resume, Ctrl-C, bad flags."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import envs
import grid
import pcper
import run
import training

TINY = ("--learning-starts 40 --hidden 16 --batch-size 16 --buffer-size 2000 --eval-every 100 "
        "--eval-episodes 1 --log-every 50 --checkpoint-every 100 --threads 1 --no-progress").split()
HERE = os.path.dirname(os.path.abspath(__file__))


def tiny(*flags):
    """TINY and then flags, each flag once (once)."""
    return once(*TINY, *flags)


def once(*tokens):
    """A command line with each flag once: where a flag comes twice (a test's own after a base's),
    the last stays, as the test means it; run.py itself refuses a flag given twice."""
    switches = run.switches(run.build_parser())
    pairs, k = [], 0
    while k < len(tokens):
        takes_value = tokens[k] not in switches and "=" not in tokens[k] and k + 1 < len(tokens) \
            and not tokens[k + 1].startswith("--")
        pairs.append(tokens[k:k + 1 + takes_value])
        k += 1 + takes_value
    name = lambda pair: pair[0].split("=", 1)[0]
    last = {name(p): i for i, p in enumerate(pairs)}
    return [t for i, p in enumerate(pairs) if name(p) == "--env-option" or last[name(p)] == i for t in p]


def train(tmp_path, *flags):
    return run.main(tiny("--runs-dir", str(tmp_path), *flags))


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
    if env == "spread":  # the coordination measures of the evaluation, on Simple Spread only
        assert 0 <= float(last["eval_occupied"]) <= 3 and float(last["eval_landmark_dist"]) >= 0
    else:
        assert all(last[f"eval_{k}"] == "" for k in training.COORDINATION)
    if replay in ("pc", "pcper"):
        assert 0 < float(last["window_frac"]) <= 1 and float(last["zeta"]) > 0
    if replay == "is":
        assert 0 < float(last["is_ess"]) <= 16 and float(last["is_weight_max"]) >= 1  # batch 16, mean 1
    if replay == "refer":
        assert 1 < float(last["refer_c_max"]) <= 5 and 0 <= float(last["refer_far_0"]) <= 1
        assert 0 < float(last["refer_beta_0"]) < 1
    assert os.path.exists(os.path.join(run_dir, "checkpoint.pt"))


@pytest.mark.parametrize("controller", ["quantile", "consistency"])
def test_controllers_train_end_to_end(tmp_path, controller):
    run_dir = train(tmp_path, "--steps", "150", "--replay", "pcper", "--controller", controller)
    last = rows(run_dir)[-1]
    assert 0 < float(last["window_frac"]) <= 1 and 0 <= float(last["window_violation"]) <= 1
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    assert config["controller"] == controller
    assert config["zeta_target"] == (run.CONSISTENCY_TARGET if controller == "consistency" else 0.04)


def test_two_runs_started_in_the_same_second_get_their_own_folders(tmp_path, monkeypatch):
    monkeypatch.setattr(run.time, "strftime", lambda fmt: "20261215-120000")
    a = train(tmp_path, "--steps", "50", "--learning-starts", "40")
    b = train(tmp_path, "--steps", "50", "--learning-starts", "40")
    assert a != b and b == a + "-2" and all(os.path.isfile(os.path.join(d, "progress.csv")) for d in (a, b))


def test_flat_index_trains_end_to_end(tmp_path):
    run_dir = train(tmp_path, "--steps", "100", "--replay", "pcper", "--index", "flat")
    last = rows(run_dir)[-1]
    assert 0 < float(last["window_frac"]) <= 1 and np.isfinite(float(last["critic_loss"]))
    with open(os.path.join(run_dir, "config.json")) as f:
        assert json.load(f)["index"] == "flat"


def test_spread_settings_and_paper_defaults():
    e = envs.make_env("spread")
    assert (e.n_agents, e.obs_dims, e.act_dims, e.state_dim) == (3, [18] * 3, [5] * 3, 54)
    parser = run.build_parser()
    args = parser.parse_args([])
    assert (args.env, args.replay, args.batch_size, args.buffer_size, args.learning_starts) == \
        ("spread", ["pcper"], 128, 5_000_000, 5000)
    args.replay = args.replay[0]
    run.check_args(parser, args)
    assert (args.lr, args.tau, args.zeta_target, args.kappa, args.hidden) == (1e-3, 0.005, 0.04, 3.0, 256)
    assert (args.controller, args.age_refresh) == ("paper", True)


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
    assert proc.returncode == 130, err  # 128 + SIGINT, as shells expect: a script can tell it from a finished run
    assert "stopped at step" in err and "Traceback" not in err
    (run_dir,) = tmp_path.glob("*__*")
    stopped = rows(run_dir)
    assert stopped and all(r["step"] for r in stopped)
    run.main(["--resume", str(run_dir), "--steps", str(int(stopped[-1]["step"]) + 60), "--no-progress"])
    assert len(rows(run_dir)) > len(stopped)


def make_run(tmp_path, *flags, trained=True):
    """A training.Run built as run.py builds one, trained for its --steps (or not yet)."""
    parser = run.build_parser()
    args = parser.parse_args([*TINY, "--runs-dir", str(tmp_path), *flags])
    args.replay = args.replay[0]
    run.check_args(parser, args)
    r = training.Run(args, str(tmp_path))
    if trained:
        r.train()
    return r


def test_strict_window_drops_exactly_the_rows_whose_fresh_drift_leaves_the_window(tmp_path, monkeypatch):
    r = make_run(tmp_path, "--steps", "100", "--strict-window", "--min-window", "0", "--no-clamp")
    buf, n = r.buffer, r.buffer.size
    # every cached drift 0, as for rows never refreshed: the window holds every row, and the strict
    # form must judge them by their drift now, which is about half the time above zeta
    stored = [{k: buf.record[:n, buf._agent_slices[k][i]] for k in ("mean", "log_std")} for i in range(3)]
    buf.update(np.arange(n), psi_new=stored)
    now = pcper.policy_drift(stored, r.learner.snapshots([buf.record[:n, sl] for sl in buf._agent_slices["obs"]]),
                             "gaussian")
    buf.rung = buf.ladder.rung_at_least(float(np.median(now))) + 1  # learn()'s controller step takes one rung off
    seen = {}
    update = r.learner.update

    def spy(batch, **kw):  # the batch's drift against the policy the update starts from
        seen.update(batch=batch, fresh=pcper.policy_drift(batch.psi, r.learner.snapshots(batch.obs), "gaussian"), **kw)
        return update(batch, **kw)
    monkeypatch.setattr(r.learner, "update", spy)
    cached = buf.drift.copy()
    r.dropped = []
    r.learn()
    batch, fresh = seen["batch"], seen["fresh"]
    expected = fresh <= buf.zeta_eff
    assert 0 < expected.sum() < len(expected), "test design: the batch should straddle the window's edge"
    np.testing.assert_array_equal(seen["mask"], expected)
    assert r.dropped == [pytest.approx(1 - expected.mean())]
    np.testing.assert_allclose(buf.drift[batch.idx], fresh, rtol=1e-5)  # the batch's cache is refreshed
    assert not np.array_equal(cached[batch.idx], buf.drift[batch.idx])


@pytest.mark.parametrize("seed", range(20))
def test_window_fidelity_is_the_violation_rate_and_the_median_lag(seed):
    rng = np.random.default_rng(seed)
    b = int(rng.integers(1, 12))
    fresh = np.where(rng.random(b) < 0.3, 0.0, rng.random(b)).astype(np.float32)
    cached = rng.random(b).astype(np.float32)
    zeta = float(rng.random())
    violation, lag = training.window_fidelity(cached, fresh, zeta)
    assert violation == sum(f > zeta for f in fresh) / b
    ratios = sorted(float(c / f) for c, f in zip(cached, fresh) if f > 0)
    if ratios:  # the median of an even count is the mean of the middle two
        assert lag == pytest.approx(float(np.median(ratios)))
    else:
        assert np.isnan(lag)


def test_a_row_on_the_radius_is_no_violation():
    fresh = np.array([0.5, 0.5, 0.7], np.float32)
    assert training.window_fidelity(fresh, fresh, float(np.float32(0.5)))[0] == pytest.approx(1 / 3)


def test_violation_is_judged_against_the_widened_radius(tmp_path, monkeypatch):
    seen = []
    fidelity = training.window_fidelity

    def spy(cached, fresh, zeta_eff):
        seen.append((zeta_eff, r.buffer.zeta_eff, r.buffer.zeta))
        return fidelity(cached, fresh, zeta_eff)
    monkeypatch.setattr(training, "window_fidelity", spy)
    r = make_run(tmp_path, "--steps", "80", "--zeta-target", "1e-6", "--no-clamp", trained=False)
    r.train()
    assert seen and all(arg == eff for arg, eff, _ in seen)
    assert any(eff != zeta for _, eff, zeta in seen)  # min_window widened the window: the radii differ


@pytest.mark.parametrize("replay, refreshes", [("uniform", False), ("per", False), ("is", False),
                                               ("refer", False), ("pc", True), ("pcper", True)])
def test_drift_is_refreshed_only_where_the_window_reads_it(tmp_path, monkeypatch, replay, refreshes):
    calls = []
    original = training.ReplayBuffer.refresh_drift
    monkeypatch.setattr(training.ReplayBuffer, "refresh_drift", lambda self, *a, **k: calls.append(1) or original(self, *a, **k))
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
    (["--resume", "/nonexistent/run"], "needs config.json there"),
])
def test_bad_flags_give_one_line_and_status_2(flags, message):
    proc = subprocess.run([sys.executable, os.path.join(HERE, "run.py"), *flags], cwd=HERE,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr


# --- no lost work: SIGTERM, kill -9 and a folder without a checkpoint all resume exactly ------------

LONG = ["--steps", "2000", "--seed", "5"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """progress.csv of the run that the interrupted ones below must reproduce, byte for byte."""
    run_dir = train(tmp_path_factory.mktemp("full"), *LONG)
    return open(os.path.join(run_dir, "progress.csv"), "rb").read()


def start_child(tmp_path, *flags):
    cmd = [sys.executable, os.path.join(HERE, "run.py"), *tiny("--runs-dir", str(tmp_path), *LONG, *flags)]
    return subprocess.Popen(cmd, cwd=HERE, stderr=subprocess.PIPE, text=True)


def wait_for(tmp_path, pattern, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline and not list(tmp_path.glob(pattern)):
        time.sleep(0.05)
    (found,) = tmp_path.glob(pattern)
    return found.parent


def test_sigterm_stops_with_checkpoint_and_resumes_exactly(tmp_path, uninterrupted):
    child = start_child(tmp_path)
    run_dir = wait_for(tmp_path, "*/progress.csv")
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 128 + signal.SIGTERM, err
    assert "(SIGTERM)" in err and f"--resume {run_dir}" in err and "Traceback" not in err
    stopped = torch_step(run_dir)
    assert 0 < stopped < 2000 and stopped % 100, "test design: SIGTERM should land between checkpoints"
    run.main(["--resume", str(run_dir), "--no-progress"])
    assert open(os.path.join(run_dir, "progress.csv"), "rb").read() == uninterrupted


def test_kill_9_loses_at_most_the_checkpoint_interval_and_resumes_exactly(tmp_path, uninterrupted):
    # only wall-time checkpoints (every 0.1 s), so the one kill -9 finds is one of them
    child = start_child(tmp_path, "--checkpoint-every", "100000", "--checkpoint-minutes", "0.0017")
    run_dir = wait_for(tmp_path, "*/checkpoint.pt")
    time.sleep(0.5)
    child.kill()
    child.communicate(timeout=60)
    assert torch_step(run_dir) > 0
    run.main(["--resume", str(run_dir), "--no-progress"])
    assert open(os.path.join(run_dir, "progress.csv"), "rb").read() == uninterrupted


def test_folder_without_checkpoint_starts_over_only_when_told(tmp_path, uninterrupted, capsys):
    run_dir = train(tmp_path, *LONG, "--stop-at", "130")  # then lose the checkpoint: killed before it
    for name in os.listdir(run_dir):
        if name == "checkpoint.pt" or name.startswith("buffer-"):
            os.remove(os.path.join(run_dir, name))
    before = open(os.path.join(run_dir, "progress.csv"), "rb").read()
    capsys.readouterr()
    assert "give --restart" in fails(capsys, ["--resume", run_dir, "--no-progress"])
    assert open(os.path.join(run_dir, "progress.csv"), "rb").read() == before  # nothing lost
    run.main(["--resume", run_dir, "--restart", "--no-progress"])
    assert "starting the run over there" in capsys.readouterr().err
    assert open(os.path.join(run_dir, "progress.csv"), "rb").read() == uninterrupted
    assert "--restart starts a run over" in fails(capsys, [*TINY, "--runs-dir", str(tmp_path), "--restart"])


def test_a_runs_state_is_its_checkpoints_step_between_log_rows(tmp_path):
    run_dir = train(tmp_path, "--steps", "250", "--stop-at", "137")  # rows at 50 and 100
    assert training.logged_step(run_dir) == 100
    assert training.run_state(run_dir) == (250, 137, True)


def test_a_progress_csv_that_lost_an_evaluation_row_after_the_last_log_row_is_refused(tmp_path):
    # log rows every 50 steps, evaluations every 30 (each followed by a row): at step 95 the last row
    # written is the evaluation's at 90, after the log row at 50
    run_dir = train(tmp_path, "--steps", "250", "--eval-every", "30", "--stop-at", "95")
    path = os.path.join(run_dir, "progress.csv")
    lines = open(path).read().splitlines(keepends=True)
    assert lines[-1].startswith("90,")
    training.check_progress(run_dir, 95, 50, 30)
    open(path, "w").writelines(lines[:-1])
    with pytest.raises(training.CheckpointError, match="ends at step 60"):
        training.check_progress(run_dir, 95, 50, 30)


def test_a_grid_starts_over_a_folder_without_a_checkpoint_below_its_budget(tmp_path):
    run_dir = train(tmp_path, "--steps", "250", "--stop-at", "130")
    for name in os.listdir(run_dir):
        if name == "checkpoint.pt" or name.startswith("buffer-"):
            os.remove(os.path.join(run_dir, name))
    parser = run.build_parser()
    argv = [*TINY, "--runs-dir", str(tmp_path), "--steps", "250", "--seeds", "0-0", "--replay", "pcper"]
    (job,) = grid.pending(run.grid_runs(parser, parser.parse_args(argv), argv))
    assert job[:2] == ["--resume", run_dir] and job[-1] == "--restart"


def test_restart_deletes_the_old_checkpoint_before_the_run_starts_over(tmp_path, monkeypatch):
    run_dir = train(tmp_path, "--steps", "250", "--stop-at", "130")
    seen = []
    monkeypatch.setattr(training.Run, "train", lambda self, progress=None: seen.append(
        sorted(n for n in os.listdir(self.dir) if n == "checkpoint.pt" or n.startswith("buffer-"))))
    run.main(["--resume", run_dir, "--restart", "--no-progress"])
    assert seen == [[]]  # a kill now leaves no checkpoint of the old run to be resumed over the new logs


def test_a_run_folder_is_held_by_one_process_and_freed_when_it_dies(tmp_path, capsys):
    run_dir = train(tmp_path, "--steps", "100000", "--stop-at", "60")
    child = subprocess.Popen([sys.executable, os.path.join(HERE, "run.py"), "--resume", run_dir, "--no-progress"],
                             cwd=HERE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and training.logged_step(run_dir) <= 60:  # the child is training
            time.sleep(0.1)
        before = open(os.path.join(run_dir, "progress.csv"), "rb").read()
        capsys.readouterr()
        assert "is in use by another process" in fails(capsys, ["--resume", run_dir, "--no-progress"])
        assert open(os.path.join(run_dir, "progress.csv"), "rb").read().startswith(before)  # not truncated
    finally:
        child.kill()
        child.wait()
    capsys.readouterr()
    assert run.main(["--resume", run_dir, "--steps", "100000", "--stop-at", "200", "--no-progress"]) == run_dir


def test_resume_in_a_folder_that_cannot_be_written_is_one_line(tmp_path, capsys, monkeypatch):
    run_dir = train(tmp_path, "--steps", "250", "--stop-at", "60")

    def read_only(path, *args, **kwargs):
        if str(path).endswith("run.lock"):
            raise PermissionError(13, "Permission denied", path)
        return open(path, *args, **kwargs)
    monkeypatch.setattr(training, "open", read_only, raising=False)
    capsys.readouterr()
    assert "the folder cannot be written (PermissionError" in fails(capsys, ["--resume", run_dir, "--no-progress"])


@pytest.mark.parametrize("where", ["random", "report", "checkpoint"])
def test_a_full_disk_is_one_line_and_leaves_no_half_file(tmp_path, capsys, monkeypatch, where):
    import errno
    import json as json_module
    import studies
    full = OSError(errno.ENOSPC, "No space left on device")
    if where == "checkpoint":
        run_dir = train(tmp_path, "--steps", "250", "--stop-at", "100")
        before = {p: open(os.path.join(run_dir, p), "rb").read() for p in os.listdir(run_dir)}

        def save(obj, f):
            f.write(b"part of a checkpoint")
            full.filename = f.name
            raise full
        monkeypatch.setattr(training.torch, "save", save)
        argv = ["--resume", run_dir, "--stop-at", "150", "--no-progress"]
    else:
        def dump(*args, **kwargs):
            full.filename = args[1].name
            raise full
        monkeypatch.setattr(json_module, "dump", dump)
        monkeypatch.setattr(studies, "write_text", lambda path, text: studies.write_atomically(
            path, lambda f: dump(None, f)))
        os.makedirs(tmp_path / "out")
        argv = (["random", "--env", "spread", "--episodes", "2", "--out", str(tmp_path / "out")] if where == "random"
                else ["report", "coordinate", os.path.join(HERE, "results", "spread_settings", "runs"), "--control",
                      "uniform", "--out", str(tmp_path / "out" / "c.md")])
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        run.main(argv)
    assert str(stop.value.code).startswith("no space left on /") and ".tmp)" in str(stop.value.code)
    if where == "checkpoint":  # the checkpoint and buffer of step 100 are whole; the rows after them are kept
        assert open(os.path.join(run_dir, "checkpoint.pt"), "rb").read() == before["checkpoint.pt"]
        assert sorted(p for p in os.listdir(run_dir) if p.endswith((".tmp", ".npz"))) == ["buffer-100.npz"]
    else:
        assert os.listdir(tmp_path / "out") == []


def torch_step(run_dir):
    return training.checkpoint_step(str(run_dir))


def test_a_line_cut_short_by_a_kill_is_dropped_on_resume(tmp_path):
    path = tmp_path / "progress.csv"
    path.write_bytes(b"step,x\r\n50,1\r\n100,2\r\n1")  # "1" is the start of "150,3": it must not read as step 1
    training.truncate_csv(str(path), 100)
    assert path.read_bytes() == b"step,x\r\n50,1\r\n100,2\r\n"


def test_checkpoint_after_minutes_of_wall_time(tmp_path, monkeypatch):
    clock = iter(range(0, 10 ** 6, 61))  # every call to the clock: a minute and a second later
    monkeypatch.setattr(training.time, "monotonic", lambda: next(clock))
    saves = []
    save = training.Run.save
    monkeypatch.setattr(training.Run, "save", lambda self: saves.append(self.step) or save(self))
    make_run(tmp_path, "--steps", "90", "--checkpoint-every", "100000", "--checkpoint-minutes", "2")
    assert saves == list(range(2, 91, 2))  # a save each 2 minutes (two steps), the last at the end


# --- bad input: one line, exit status 2, and no run folder ----------------------------------------

def fails(capsys, argv):
    with pytest.raises(SystemExit) as stop:
        run.main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("flags, message", [
    (["--device", "gpu"], "--device must be cpu, cuda or cuda:N; got 'gpu'"),
    (["--device", "quantum"], "--device must be cpu, cuda or cuda:N"),
    (["--env-option", "N=abc"], "--env-option N=abc: must be int"),
    (["--env-option", "N=0"], "--env-option N=0: must be in [1, 100]"),
    (["--env-option", "local_ratio=2"], "must be in [0, 1]"),
    (["--learning-starts", "5", "--batch-size", "16"], "--learning-starts 5 is below --batch-size 16"),
    (["--gamma", "2"], "--gamma must be in (0, 1]"),
    (["--tau", "1.5"], "--tau must be in (0, 1]"),
    (["--min-window", "1000", "--buffer-size", "500"], "--min-window 1000 is larger than --buffer-size 500"),
    (["--steps", "100", "--learning-starts", "500"], "--steps 100 is not above --learning-starts 500"),
    (["--per-alpha", "8"], "underflow float32"),
    (["--window-frac", "2"], "--window-frac must be in (0, 1]"),
    (["--lr", "inf"], "argument --learning-rate/--lr: must be a finite number > 0; got inf"),
    (["--replay", "refer", "--refer-a", "nan"], "argument --refer-a: must be a finite number > 0; got nan"),
    (["--seed", "99999999999999999999"], "argument --seed: must be at most 2147483647"),
    (["--steps", "99999999999999999999"], "argument --steps/--total-timesteps: must be at most 1e+09"),
    (["--seeds", "1000000"], "argument --seeds: at most 1000 seeds"),
    (["--threads", "1000"], "argument --threads: must be auto or a whole number from 1 to the"),
    (["--env-option", "N=4", "--env-option", "N=5"], "--env-option N is given more than once"),
    (["--env-option", "N=1000000"], "--env-option N=1000000: must be in [1, 100]"),
    (["--env", "multiwalker", "--env-option", "n_walkers=1000"], "--env-option n_walkers=1000: must be in [1, 100]"),
    (["--replay", "uniform,uniform"], "argument --replay: uniform is repeated"),
    (["--hidden", "100000000"], "--hidden 100000000: the networks would need about"),
    (["--buffer-size", "900000000"], "--buffer-size 900000000: a full buffer would need about"),
    (["--ray=", "--seeds", "2"], "--ray= names no address"),
    (["--threads", "auto", "--seeds", "2"], "--threads auto is for a single run"),
])
def test_bad_settings_leave_no_run_folder(tmp_path, capsys, flags, message):
    err = fails(capsys, ["--runs-dir", str(tmp_path / "runs"), "--no-progress", *flags])
    assert message in err
    assert not (tmp_path / "runs").exists()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    return train(tmp_path_factory.mktemp("finished"), "--steps", "120")


@pytest.mark.parametrize("damage, flags, message", [
    ("config", [], "config.json cannot be read (JSONDecodeError"),
    ("config-list", [], "config.json cannot be read (ValueError: expected a JSON object"),
    ("checkpoint", [], "checkpoint.pt cannot be read"),
    ("buffer", [], "buffer-120.npz cannot be read"),
    ("no-buffer", [], "buffer-120.npz, which checkpoint.pt names, is missing"),
    (None, ["--steps", "100"], "--steps 100 is below the 120 steps the run has made"),
    (None, ["--replay", "uniform", "--seed", "9"], "--resume: --replay, --seed would change the run"),
    ("config-keys", [], "config.json lacks settings ['batch_size']"),
    ("progress-missing", [], "progress.csv is missing, but the checkpoint is at step 120"),
    ("progress-garbage", [], "progress.csv is damaged"),
    ("progress-truncated", [], "progress.csv ends at step 50, but the checkpoint is at step 120"),
    ("config-gamma", [], "--gamma must be in (0, 1]; got 5 (the run's settings come from its config.json)"),
    ("config-hidden", [], "config.json's hidden = 'big' is not a valid --hidden"),
    (None, ["--steps", "30"], "--steps 30 is not above --learning-starts 40: the run would never train (the run's "
                              "settings come from its config.json)"),
    ("progress-repeated", [], "a row at step 50 is followed by one at the same or an earlier step"),
    ("timing-garbage", [], "timing.csv is damaged (not a run's timing rows)"),
    ("config-edited", [], "config.json's env_option, gamma, replay, threads differ from the settings the run's checkpoint"),
    ("config-null", [], "config.json's gamma differ from the settings"),
])
def test_bad_resume_is_one_line_and_changes_nothing(tmp_path, capsys, finished, damage, flags, message):
    import shutil
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    if damage == "config":
        (run_dir / "config.json").write_text("{ not json")
    elif damage == "config-list":
        (run_dir / "config.json").write_text("[1, 2]")
    elif damage == "config-keys":
        config = json.loads((run_dir / "config.json").read_text())
        del config["batch_size"]
        (run_dir / "config.json").write_text(json.dumps(config))
    elif damage == "checkpoint":
        data = (run_dir / "checkpoint.pt").read_bytes()
        (run_dir / "checkpoint.pt").write_bytes(data[:len(data) // 2])
    elif damage == "buffer":
        data = (run_dir / "buffer-120.npz").read_bytes()
        (run_dir / "buffer-120.npz").write_bytes(data[:len(data) // 2])
    elif damage == "no-buffer":
        os.remove(run_dir / "buffer-120.npz")
    elif damage == "progress-missing":
        os.remove(run_dir / "progress.csv")
    elif damage == "progress-garbage":
        (run_dir / "progress.csv").write_text("\x00\x01 garbage\nmore,garbage\n")
    elif damage == "progress-truncated":
        lines = (run_dir / "progress.csv").read_text().splitlines(keepends=True)
        (run_dir / "progress.csv").write_text("".join(lines[:2]))  # the header and the row at 50
    elif damage == "progress-repeated":
        lines = (run_dir / "progress.csv").read_text().splitlines(keepends=True)
        (run_dir / "progress.csv").write_text("".join(lines[:2] + lines[1:]))  # the row at 50 twice
    elif damage == "timing-garbage":
        (run_dir / "timing.csv").write_text("\x00\x01 garbage\nmore,garbage\n")
    elif damage in ("config-edited", "config-null"):
        config = json.loads((run_dir / "config.json").read_text())
        config.update(gamma=0.95, replay="uniform", threads=99, env_option=[["N", 4]]) if damage == "config-edited" \
            else config.update(gamma=None)
        (run_dir / "config.json").write_text(json.dumps(config))
    elif damage in ("config-gamma", "config-hidden"):
        config = json.loads((run_dir / "config.json").read_text())
        config.update(gamma=5) if damage == "config-gamma" else config.update(hidden="big")
        (run_dir / "config.json").write_text(json.dumps(config))
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    assert message in fails(capsys, ["--resume", str(run_dir), "--no-progress", *flags])
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before


def test_help_shows_each_default_once_and_the_report_command():
    text = run.build_parser().format_help()
    assert "(default: True)" not in text and "(default: False)" not in text and "(default: None)" not in text
    steps = text[text.index("  --steps STEPS"):text.index("  --seed SEED")]
    assert steps.count("default") == 1
    assert "(default: 128)" in text  # --batch-size
    assert "run.py report RUNS_DIR" in text


def test_grid_names_each_finished_run_and_its_report(tmp_path, capsys):
    out = run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--replay", "uniform", "--seeds", "2"])
    err = capsys.readouterr().err
    for seed in (0, 1):
        (run_dir,) = tmp_path.glob(f"spread__uniform__{seed}__*")
        assert f"done: {run_dir}: step 60" in err
    assert f"grid: report written to {out}" in err and os.path.isfile(os.path.join(out, "table.md"))


@pytest.mark.parametrize("workers", [1, 2])
def test_sigterm_to_a_grid_stops_every_worker_with_a_checkpoint(tmp_path, workers):
    cmd = [sys.executable, os.path.join(HERE, "run.py"), *TINY, "--runs-dir", str(tmp_path), "--steps", "100000",
           "--replay", "uniform,per,pc", "--workers", str(workers)]
    parent = subprocess.Popen(cmd, cwd=HERE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(tmp_path.glob("*/progress.csv"))) < workers:
        time.sleep(0.1)
    parent.send_signal(signal.SIGTERM)
    _, err = parent.communicate(timeout=120)
    assert parent.returncode == 1 and "grid: stopped" in err and "Traceback" not in err, err
    folders = list(tmp_path.glob("spread__*"))
    assert len(folders) == workers  # the third run never started
    assert all(0 < training.checkpoint_step(str(f)) < 100000 for f in folders)


# --- python run.py evaluate ---------------------------------------------------------------------

def test_evaluate_replays_the_training_time_evaluation_and_changes_nothing(tmp_path, capsys, finished):
    before = {p.name: open(p.path, "rb").read() for p in os.scandir(finished)}
    out = tmp_path / "eval.json"
    result = run.main(["evaluate", finished, "--episodes", "1", "--out", str(out)])
    last = rows(finished)[-1]  # the run's own evaluation at its last step: TINY's one episode
    assert result["step"] == 120 and result["mean"]["mean"] == pytest.approx(float(last["eval_return_mean"]), abs=1e-4)
    assert result["sum"]["mean"] == pytest.approx(float(last["eval_return_sum"]), abs=1e-3)
    assert json.loads(out.read_text())["mean"]["returns"] == result["mean"]["returns"]
    assert {p.name: open(p.path, "rb").read() for p in os.scandir(finished)} == before


def test_evaluate_interval_is_the_t_interval_of_the_episode_returns(finished):
    result = run.main(["evaluate", finished, "--episodes", "4", "--seed", "3"])["mean"]
    x = np.array(result["returns"])
    half = 3.182446305284263 * x.std(ddof=1) / 2  # t(0.975, 3 df) s / sqrt(4)
    assert result["std"] == pytest.approx(x.std(ddof=1)) and len(set(x)) > 1
    assert (result["low"], result["high"]) == pytest.approx((x.mean() - half, x.mean() + half))


def test_evaluate_bad_input_is_one_line(tmp_path, capsys, finished):
    import shutil
    assert "needs config.json there" in fails(capsys, ["evaluate", str(tmp_path)])
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(os.path.join(finished, "config.json"), bare)
    assert "has no checkpoint.pt" in fails(capsys, ["evaluate", str(bare)])
    assert "--episodes: must be > 0; got 0" in fails(capsys, ["evaluate", finished, "--episodes", "0"])
    (tmp_path / "taken.json").write_text("{}")
    assert "exists already" in fails(capsys, ["evaluate", finished, "--out", str(tmp_path / "taken.json")])
    assert "is inside RUN_DIR" in fails(capsys, ["evaluate", finished, "--out", os.path.join(finished, "e.json")])
    os.symlink(finished, tmp_path / "link")  # the run's folder under another name
    assert "is inside RUN_DIR" in fails(capsys, ["evaluate", finished, "--out", str(tmp_path / "link" / "e.json")])
    assert not os.path.exists(os.path.join(finished, "e.json"))


def test_every_evaluation_reaches_progress_csv(tmp_path):
    run_dir = train(tmp_path, "--steps", "130", "--eval-every", "30", "--log-every", "50")
    log = rows(run_dir)
    assert sorted({int(r["eval_step"]) for r in log}) == [30, 60, 90, 120, 130]
    assert [int(r["step"]) for r in log] == [30, 50, 60, 90, 100, 120, 130]


def checked(*flags):
    args = run.build_parser().parse_args(list(flags))
    args.replay = args.replay[0]
    run.check_args(run.build_parser(), args)
    return args


def test_evaluation_defaults_are_per_task():
    for env, (every, episodes) in run.EVALUATION.items():
        args = checked("--env", env)
        assert (args.eval_every, args.eval_episodes) == (every, episodes)
    args = checked("--eval-every", "7", "--eval-episodes", "3")
    assert (args.eval_every, args.eval_episodes) == (7, 3)


# --- what a new user types: each refusal is one line, before anything starts ---------------------

def test_a_flag_given_twice_is_refused_not_the_last_taken(tmp_path, capsys):
    for argv, message in (([*TINY, "--steps", "60", "--steps", "70"], "--steps is given twice: give each flag once"),
                          ([*TINY, "--steps", "60", "--total-timesteps=70"], "--total-timesteps is given twice (as "
                                                                             "--steps too)"),
                          (["report", "curves", str(tmp_path), "--budgets", "1", "--budgets", "2"], "--budgets is "
                                                                                                   "given twice"),
                          (["random", "--env", "spread", "--env", "hopper"], "--env is given twice"),
                          (["evaluate", str(tmp_path), "--episodes", "5", "--episodes", "6"], "--episodes is given")):
        assert message in fails(capsys, [*argv, "--runs-dir", str(tmp_path / "runs")] if argv[0] == "--learning-starts"
                                else argv)
    assert not (tmp_path / "runs").exists()
    d = train(tmp_path / "ok", "--steps", "60", "--env-option", "N=2", "--env-option", "max_cycles=10")  # they gather
    assert training.read_config(os.path.join(d, "config.json"))["env_option"] == [["N", 2], ["max_cycles", 10]]


@pytest.mark.parametrize("flags, message", [
    (["--ray"], "--ray runs a grid's runs as Ray tasks; a single run has none"),
    (["--workers", "2"], "--workers sets how many of a grid's runs go at once"),
    (["--seed", "7", "--seeds", "2"], "--seed and --seeds: give one seed"),
    (["--window-frac", "0.3"], "--window-frac applies to --controller quantile with pc or pcper only"),
    (["--controller", "quantile", "--replay", "per"], "--controller applies to pc and pcper only"),
    (["--replay", "uniform,per", "--seeds", "2", "--no-clamp"], "--no-clamp applies to pc and pcper only; these runs"),
    (["--algo", "matd3", "--alpha", "0.5"], "--alpha applies to --algo masac only"),
    (["--replay", "uniform", "--per-alpha", "0.5"], "--per-alpha applies to per and pcper only"),
    (["--replay", "pcper,"], "argument --replay: invalid choice: 'pcper,'"),
    (["--seeds", "1,1"], "argument --seeds: seed 1 is repeated in '1,1'"),
])
def test_a_flag_the_run_would_ignore_is_refused(tmp_path, capsys, flags, message):
    assert message in fails(capsys, [*TINY, "--runs-dir", str(tmp_path / "runs"), "--steps", "60", *flags])
    assert not (tmp_path / "runs").exists()


def test_only_a_new_run_checks_the_default_runs_folder(tmp_path, capsys, monkeypatch):
    done = train(tmp_path, "--steps", "60")
    real = run.report._can_write_under

    def read_only_default(folder):
        if folder == run.RUNS_DIR:
            raise run.argparse.ArgumentTypeError(f"{folder} cannot be written (read-only)")
        real(folder)
    monkeypatch.setattr(run.report, "_can_write_under", read_only_default)
    assert run.main(["--resume", done, "--steps", "80", "--no-progress"]) == done  # its folder is elsewhere
    capsys.readouterr()
    assert "--runs-dir runs (the default): runs cannot be written" in fails(capsys, [*TINY, "--steps", "60"])


def test_runs_dir_naming_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert "--runs-dir" in fails(capsys, [*TINY, "--runs-dir", str(tmp_path / "file"), "--steps", "60"])


def test_a_grid_gives_each_flag_to_the_runs_that_read_it(tmp_path):
    run.main([*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--replay", "uniform,pcper", "--seeds", "1",
              "--controller", "quantile", "--window-frac", "0.3", "--no-clamp"])
    configs = {json.loads(p.read_text())["replay"]: json.loads(p.read_text()) for p in tmp_path.glob("*/config.json")}
    assert (configs["pcper"]["controller"], configs["pcper"]["window_frac"], configs["pcper"]["clamp_zeta"]) == \
        ("quantile", 0.3, False)
    assert (configs["uniform"]["controller"], configs["uniform"]["clamp_zeta"]) == ("paper", True)
    assert grid.same_experiment({**configs["uniform"], "refresh_rows": 256}, configs["uniform"])  # not read
    assert not grid.same_experiment({**configs["pcper"], "refresh_rows": 256}, configs["pcper"])


def test_a_grid_runs_seed_by_seed_with_the_strategies_taking_turns(tmp_path):
    parser = run.build_parser()
    argv = [*TINY, "--runs-dir", str(tmp_path), "--steps", "60", "--replay", "pcper,refer", "--seeds", "3,4"]
    planned = run.grid_runs(parser, parser.parse_args(argv), argv)
    assert [(a.seed, a.replay) for a, _ in planned] == [(3, "pcper"), (3, "refer"), (4, "pcper"), (4, "refer")]


def test_ray_never_takes_a_flag_for_its_address():
    assert run.ray_address_apart(["--ray", "--steps", "160"]) == ["--ray=local", "--steps", "160"]
    assert run.ray_address_apart(["--steps", "1", "--ray"]) == ["--steps", "1", "--ray=local"]
    assert run.ray_address_apart(["--ray", "ray://head:10001"]) == ["--ray", "ray://head:10001"]


def test_random_and_report_keep_a_result_unless_told(tmp_path, capsys):
    out = tmp_path / "random"
    run.main(["random", "--env", "spread", "--episodes", "2", "--out", str(out)])
    before = (out / "spread.json").read_text()
    capsys.readouterr()
    assert "exists already" in fails(capsys, ["random", "--env", "spread", "--episodes", "3", "--out", str(out)])
    assert (out / "spread.json").read_text() == before
    run.main(["random", "--env", "spread", "--episodes", "3", "--out", str(out), "--overwrite"])
    assert json.loads((out / "spread.json").read_text())["episodes"] == 3
    runs = tmp_path / "runs"
    train(runs, "--steps", "60")
    run.main(["report", str(runs), "--out", str(tmp_path / "rep")])
    capsys.readouterr()
    assert "holds a report already" in fails(capsys, ["report", str(runs), "--out", str(tmp_path / "rep")])
    run.main(["report", str(runs), "--out", str(tmp_path / "rep"), "--overwrite"])


@pytest.mark.parametrize("command", ["report", "random", "evaluate"])
def test_subcommand_help_is_whole(command, capsys):
    with pytest.raises(SystemExit):
        run.main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    description = text.split("positional arguments:")[0].split("options:")[0].split("]")[-1]
    assert description.rstrip().endswith(".") and len(description) > 60, description


def test_every_committed_config_can_be_matched_by_a_grid():
    import glob
    paths = glob.glob(os.path.join(HERE, "results", "*", "runs", "*", "config.json"))
    assert paths
    for path in paths:
        config = run.read_config(path)
        assert grid.same_experiment(config, config), path


# --- threads ------------------------------------------------------------------------------------

def test_a_lone_run_chooses_its_threads_and_a_grids_workers_take_one(tmp_path):
    defaults = run.strip_flags(TINY, ["--threads"])
    lone = run.main([*defaults, "--runs-dir", str(tmp_path / "lone"), "--steps", "60"])
    assert json.loads(open(os.path.join(lone, "config.json")).read())["threads"] == "auto"
    assert {r["threads"] for r in rows(lone, "timing.csv")} <= {"1", str(training.auto_threads())}
    run.main([*defaults, "--runs-dir", str(tmp_path / "grid"), "--steps", "60", "--replay", "uniform", "--seeds", "2"])
    assert [json.loads(p.read_text())["threads"] for p in (tmp_path / "grid").glob("*/config.json")] == [1, 1]


def test_the_chooser_keeps_the_faster_count_and_tries_again_when_it_slows():
    chooser = training.ThreadChooser(2, period=1000, trial=4, block=2, probe_every=10, probe=2)
    # the trial: blocks of 2 updates at 1, 2, 1, 2 threads
    assert [chooser.count(k) for k in range(8)] == [1, 1, 2, 2, 1, 1, 2, 2]
    for k in range(8):  # a busy machine: two threads are five times slower
        chooser.record(k, 1.0 if chooser.count(k) == 1 else 5.0)
    assert chooser.chosen == 1 and chooser.count(8) == 1
    # kept at one thread, 2 updates probe two threads after 10, then 20, 40 (each probe slower)
    probes = []
    for k in range(8, 90):
        probes += [k] if chooser.count(k) == 2 else []
        chooser.record(k, 1.0 if chooser.count(k) == 1 else 5.0)
    assert probes == [18, 19, 40, 41, 82, 83] and chooser.trial_start == 0 and chooser.chosen == 1
    k = 90
    while chooser.count(k) == 1:  # the machine quietens: the next probe is faster, and a trial follows it
        chooser.record(k, 1.0)
        k += 1
    for k in range(k, k + 2):
        chooser.record(k, 0.6)
    assert chooser.trial_start == k + 1
    for k in range(k + 1, k + 9):
        chooser.record(k, 1.0 if chooser.count(k) == 1 else 0.6)
    assert chooser.chosen == 2 and chooser.count(k + 1) == 2
    for k in range(k + 1, k + 3):  # and then the other core fills up: the kept count's updates slow down
        chooser.record(k, 3.0)
    assert chooser.chosen == 1 and chooser.count(k + 1) == 1  # one thread at once, no trial
    for k in range(k + 1, k + 5):  # its own speed measured first, then probes as before
        chooser.record(k, 1.0)
    assert chooser.expected == 1.0 and chooser.probe_at == k - 3 + 10
    single = training.ThreadChooser(1)
    assert single.count(0) == 1 and single.chosen == 1


def test_one_slow_update_in_a_probe_does_not_keep_the_slower_count():
    # one thread kept at 1.0 s an update; the probe's three updates at two threads: 0.5, 9.0 (another
    # process woke for one update), 0.5: their median is faster, so a trial follows
    chooser = training.ThreadChooser(2, period=1000, trial=4, block=2, probe_every=10)
    for k in range(8):  # the trial: one thread faster
        chooser.record(k, 1.0 if chooser.count(k) == 1 else 3.0)
    k, probe = 8, iter([0.5, 9.0, 0.5])
    while chooser.trial_start == 0:
        chooser.record(k, next(probe) if chooser.count(k) == 2 else 1.0)
        k += 1
    assert chooser.trial_start == k and k == 8 + 10 + 3


def test_auto_puts_off_its_probes_while_the_cores_are_busy_and_probes_once_they_idle():
    clock, idle = [0.0], [0.0]  # each update takes one second; idle: the other cores' idle seconds so far
    chooser = training.ThreadChooser(2, period=1000, trial=4, block=2, probe_every=10, probe=2,
                                     idle=lambda: idle[0], clock=lambda: clock[0])
    probes = []

    def updates(ks, idle_cores, two_threads):
        for k in ks:
            probes.extend([k] if chooser.count(k) == 2 and k >= 8 else [])
            chooser.record(k, 1.0 if chooser.count(k) == 1 else two_threads)
            clock[0] += 1.0
            idle[0] += idle_cores
    updates(range(8), 0.0, 5.0)  # the trial on a busy machine: one thread kept
    assert chooser.chosen == 1
    updates(range(8, 60), 0.2, 5.0)  # 0.2 cores idle, under 2 - 1.5: every due probe is put off, not doubled
    assert probes == [] and chooser.wait == 10
    updates(range(60, 80), 1.0, 0.6)  # the other core idles: the next due probe runs, is faster, a trial follows
    assert probes[:2] == [68, 69] and chooser.trial_start == 70
    unknown = training.ThreadChooser(2, trial=4, block=2, probe_every=10, idle=lambda: None)
    for k in range(8):
        unknown.record(k, 1.0 if unknown.count(k) == 1 else 5.0)
    assert not unknown._too_busy() and [k for k in range(8, 30) if unknown.count(k) == 2] == [18, 19, 20]


def test_idle_seconds_reads_the_cores_it_is_given():
    cores = os.sched_getaffinity(0)
    idle = training.idle_seconds(cores)
    if idle is None:
        pytest.skip("no /proc/stat here")
    assert 0 <= training.idle_seconds(set()) == 0 <= idle <= training.idle_seconds(cores)


def test_idle_seconds_count_idle_and_iowait_ticks_of_the_cores_given(tmp_path):
    # /proc/stat's per-CPU lines: user nice system idle iowait irq softirq steal ...
    stat = tmp_path / "stat"
    stat.write_text("cpu  9 9 9 9 9 9 9 9\ncpu0 1 2 3 40 5 6 7 8\ncpu1 1 2 3 400 50 6 7 8\ncpu2 1 2 3 4000 500 6 7 8\n"
                    "intr 1 2 3\n")
    tick = os.sysconf("SC_CLK_TCK")
    assert training.idle_seconds({0, 2}, str(stat)) == pytest.approx((40 + 5 + 4000 + 500) / tick)
    assert training.idle_seconds({1}, str(stat)) == pytest.approx(450 / tick)
    assert training.idle_seconds({0}, str(tmp_path / "missing")) is None


def test_a_kept_count_that_slows_long_after_its_trial_gives_way_to_one_thread():
    chooser = training.ThreadChooser(2, period=10_000, trial=4, block=3, probe_every=10)
    for k in range(8):  # the trial: two threads faster
        chooser.record(k, 1.0 if chooser.count(k) == 1 else 0.5)
    assert chooser.chosen == 2
    for k in range(8, 508):  # long after it, at the trial's speed
        chooser.record(k, 0.5)
    for k in range(508, 511):  # then three updates at three times that: one thread takes over
        chooser.record(k, 1.5)
    assert chooser.chosen == 1


@pytest.mark.skipif(training.auto_threads() < 2, reason="needs two cores to choose between")
def test_a_slow_many_thread_update_makes_auto_drop_to_one_thread(tmp_path, monkeypatch):
    import torch
    learn = training.Run.learn

    def slow_when_threaded(self):  # the busy machine's symptom: many threads far slower than one
        learn(self)
        if torch.get_num_threads() > 1:
            time.sleep(0.02)
    monkeypatch.setattr(training.Run, "learn", slow_when_threaded)
    flags = run.strip_flags(TINY, ["--threads"])
    auto = run.main(once(*flags, "--runs-dir", str(tmp_path / "a"), "--steps", "100", "--log-every", "20"))
    assert [r["threads"] for r in rows(auto, "timing.csv")][-2:] == ["1", "1"]
    one = run.main(tiny("--runs-dir", str(tmp_path / "b"), "--steps", "100", "--log-every", "20"))
    assert open(os.path.join(auto, "progress.csv")).read() == open(os.path.join(one, "progress.csv")).read()


def test_workers_times_threads_above_the_cores_is_refused(tmp_path, capsys):
    cores = len(os.sched_getaffinity(0))
    assert "is more than the" in fails(capsys, tiny("--runs-dir", str(tmp_path), "--seeds", "2",
                                                   "--workers", str(cores), "--threads", "2"))


def test_two_threads_give_the_same_progress_csv_for_the_same_seed(tmp_path):
    a, b = (run.main(tiny("--runs-dir", str(tmp_path / k), "--steps", "120", "--threads", "2")) for k in "ab")
    assert open(os.path.join(a, "progress.csv")).read() == open(os.path.join(b, "progress.csv")).read()


def test_the_modules_import_one_way():
    # every project module's imports of other project modules, read from the source: no cycle
    import ast
    names = {f[:-3] for f in os.listdir(HERE) if f.endswith(".py") and not f.startswith("test_")}
    graph = {}
    for name in names:
        tree = ast.parse(open(os.path.join(HERE, f"{name}.py")).read())
        found = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        found |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        graph[name] = found & names
    assert graph["run"] >= {"grid", "training", "report"} and "run" not in graph["grid"] | graph["training"]

    def cycle(node, path):
        if node in path:
            return path[path.index(node):] + [node]
        return next((c for nxt in sorted(graph[node]) if (c := cycle(nxt, path + [node]))), None)
    assert [cycle(n, []) for n in sorted(names)] == [None] * len(names)


def test_evaluation_runs_on_one_thread_and_training_gets_its_threads_back():
    import torch
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with training.one_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_grid_whose_runs_all_stop_before_their_first_row_says_so_in_one_line(tmp_path, capsys):
    assert run.main(tiny("--runs-dir", str(tmp_path), "--steps", "200", "--seeds", "0-1", "--stop-at", "10")) is None
    err = capsys.readouterr().err
    assert "grid: no report (no runs (config.json + progress.csv) under" in err and "continues the grid" in err


def test_a_grid_resumes_with_its_own_launch_flags():
    import types
    args = types.SimpleNamespace(steps=300, checkpoint_minutes=2.5, stop_at=250, progress=False)
    assert grid.resume_job("runs/x", args) == ["--resume", "runs/x", "--steps", "300", "--checkpoint-minutes", "2.5",
                                               "--stop-at", "250", "--no-progress"]


def test_a_grid_continues_the_oldest_folder_of_its_experiment(tmp_path):
    import shutil
    import types
    first = train(tmp_path, "--steps", "100", "--stop-at", "50")
    config = training.read_config(os.path.join(first, "config.json"))
    older, newer = (os.path.join(tmp_path, f"spread__pcper__0__2026120{d}-000000") for d in (1, 2))
    shutil.copytree(first, newer)
    os.rename(first, older)
    assert grid.find_run(types.SimpleNamespace(**config)) == older


def test_complete_means_the_runs_own_budget(tmp_path, capsys):
    interrupted = train(tmp_path, "--steps", "200", "--stop-at", "150")
    assert training.run_state(interrupted) == (200, 150, True)
    with pytest.raises(ValueError, match="--steps 100 is below the 150 steps the run has made .of its 200."):
        training.next_action(interrupted, 100)
    assert training.next_action(interrupted, 200) == "resume" and training.next_action(interrupted, 150) == "resume"
    capsys.readouterr()
    message = fails(capsys, [*TINY, "--runs-dir", str(tmp_path), "--steps", "100", "--seeds", "1"])  # seed 0
    assert "--steps 100 is below the 150 steps the run has made (of its 200)" in message
    assert "--steps 100 is below the 150" in fails(capsys, ["--resume", interrupted, "--steps", "100"])
    finished = train(tmp_path / "done", "--steps", "100")
    assert training.next_action(finished, 100) == "done" and training.next_action(finished, 60) == "done"
    with pytest.raises(ValueError, match="--steps 60 is below the 100 steps"):  # --resume never shortens a run
        training.next_action(finished, 60, resume=True)
    os.remove(os.path.join(finished, "checkpoint.pt"))  # as results are kept
    assert training.next_action(finished, 100) == "done"
    with pytest.raises(ValueError, match="has no checkpoint.pt to continue from"):
        training.next_action(finished, 200)


@pytest.mark.parametrize("command", [["--steps", "60"], ["random", "--env", "spread", "--episodes", "2"],
                                     ["report", "RUNS"]], ids=["runs-dir", "random", "report"])
@pytest.mark.parametrize("where", ["", "under-a-file"])
def test_a_folder_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys, finished, command, where):
    (tmp_path / "file").write_text("x")
    target = "" if not where else str(tmp_path / "file" / "out")
    flag = "--runs-dir" if command[0] == "--steps" else "--out"
    argv = [*TINY, *command] if command[0] == "--steps" else [c if c != "RUNS" else os.path.dirname(finished)
                                                              for c in command]
    err = fails(capsys, [*argv, flag, target])
    assert f"argument {flag}" in err and ("must name a folder" in err if not where else "which is a file" in err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_evaluate_refuses_an_unwritable_out_before_its_episodes(tmp_path, capsys, finished, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(run, "episode_returns", lambda *a: pytest.fail("episodes ran before --out was checked"))
    (tmp_path / "file").write_text("x")
    for out, message in (("", "must name a file"), (str(tmp_path / "file" / "e.json"), "which is a file"),
                         (str(tmp_path), "is a folder; name a file")):
        assert message in fails(capsys, ["evaluate", finished, "--out", out])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no stray .tmp


def test_report_out_naming_a_run_folder_is_refused(capsys, finished):
    assert "is a run folder" in fails(capsys, ["report", os.path.dirname(finished), "--out", finished])
    assert "--random /nowhere: not a folder" in fails(capsys, ["report", os.path.dirname(finished), "--random", "/nowhere"])


def test_the_progress_bar_gives_no_estimate_in_the_warm_up_and_the_learning_rate_after(tmp_path, monkeypatch):
    import tqdm
    seen = []  # (updates so far, bar_format, initial, start_t) at each update

    class Bar:
        def __init__(self, total, initial, bar_format=None, **kw):
            self.n, self.initial, self.bar_format, self.start_t = initial, initial, bar_format, 0.0

        def update(self, k):
            self.n += k
            seen.append((self.n, self.bar_format, self.initial, self.start_t))

        def set_postfix_str(self, *a, **kw):
            pass

        def close(self):
            pass
    monkeypatch.setattr(tqdm, "tqdm", Bar)
    flags = [f for f in TINY if f != "--no-progress"]
    run.main(["--env", "spread", "--replay", "uniform", "--steps", "60", "--seed", "0", *flags, "--runs-dir", str(tmp_path)])
    warm = [s for s in seen if s[0] <= 40]
    learning = [s for s in seen if s[0] > 41]
    assert len(warm) == 40 and all("warm-up" in f and "remaining" not in f for _, f, _, _ in warm)
    # from the first learning step on: tqdm's own format (rate and estimate), counted from step 40
    assert learning and all(f is None and initial == 40 and start > 0 for _, f, initial, start in learning)
