"""The learner settings beyond the paper's: n-step returns, the update schedule, the entropy target."""

import os

import numpy as np
import pytest
import torch

import grid
import run
import training
from masac import MASAC
from pcper import ReplayBuffer
from test_run import fails, rows, tiny, train

GAMMA = 0.5


def step(t, terminated=False):
    """Transition t of a hand-made two-agent episode: reward (t, 10 t), observations tagged by t."""
    return dict(obs=[np.full(2, t), np.full(2, t)], act=[np.zeros(1), np.zeros(1)], rew=np.array([t, 10.0 * t]),
                next_obs=[np.full(2, t + 1), np.full(2, t + 1)], state=np.full(3, t), next_state=np.full(3, t + 1),
                terminated=terminated, psi=[dict(mean=np.full(1, t), log_std=np.zeros(1), u=np.zeros(1))] * 2)


def feed(transitions, n, ended_at):
    """n_step_rows over an episode step by step, as the training loop calls it; the rows in order."""
    pending, out = [], []
    for k, t in enumerate(transitions):
        pending.append(t)
        rows_now, pending = training.n_step_rows(pending, GAMMA, n, k == ended_at)
        out += rows_now
    return out


def summary(row):
    """What a stored row is made of: its first step, reward, horizon, its last step and termination."""
    return (row["obs"][0][0], tuple(row["rew"]), row["horizon"], row["next_obs"][0][0], row["terminated"])


@pytest.mark.parametrize("terminated", [False, True])
def test_n_step_rows_of_a_hand_computed_episode(terminated):
    # four steps with rewards 1, 2, 3, 4 (agent 1: ten times), n = 3; the episode ends at its fourth
    # step by a time limit (bootstrapped from the observation after it) or a termination (not)
    episode = [step(t) for t in (1, 2, 3)] + [step(4, terminated)]
    got = [summary(r) for r in feed(episode, 3, ended_at=3)]
    assert got == [(1, (1 + 0.5 * 2 + 0.25 * 3, 10 + 5 * 2 + 2.5 * 3), 3, 4, False),   # at step 3
                   (2, (2 + 0.5 * 3 + 0.25 * 4, 20 + 15 + 10), 3, 5, terminated),      # at the end
                   (3, (3 + 0.5 * 4, 30 + 20), 2, 5, terminated),
                   (4, (4, 40), 1, 5, terminated)]
    rows_ = feed(episode, 3, ended_at=3)
    assert rows_[0]["psi"][0]["mean"][0] == 1 and rows_[1]["state"][0] == 2 and rows_[1]["next_state"][0] == 5


def test_an_episode_shorter_than_n_is_stored_at_its_end():
    got = [summary(r) for r in feed([step(1), step(2, True)], 5, ended_at=1)]
    assert got == [(1, (1 + 0.5 * 2, 10 + 10), 2, 3, True), (2, (2, 20), 1, 3, True)]


def test_one_step_rows_are_the_transitions_as_they_came():
    t = step(7)
    (row,), rest = training.n_step_rows([t], GAMMA, 1, False)
    assert rest == [] and row["rew"] is t["rew"] and row["horizon"] == 1 and row["next_obs"] is t["next_obs"]


def stored(run_dir):
    """The buffer a run's checkpoint names."""
    name = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["buffer_file"]
    return ReplayBuffer.load(os.path.join(run_dir, name))


def test_a_run_stores_n_step_rows_that_wrap_around_the_ring(tmp_path):
    # before the first update both runs act alike (the initial actors, the same seed): the n-step run's
    # rows are the one-step run's rewards summed, episode by episode (Spread: 25 steps, time limit
    # only), in a ring of 64 rows that 100 steps wrap around
    flags = ["--steps", "100", "--learning-starts", "99", "--buffer-size", "64", "--gamma", "0.9"]
    one, three = (stored(train(tmp_path / str(n), *flags, "--n-step", str(n))) for n in (1, 3))
    assert one.size == three.size == 64 and one.n_added == three.n_added == 100
    f = one._field
    t = np.arange(36, 100)  # the transitions the ring holds, at rows t % 64
    end = (t // 25 + 1) * 25  # the step after each one's episode
    k = np.minimum(3, end - t)
    rew = one.record[:, f["rew"]].astype(np.float64)
    expected = sum(np.where(k > j, 0.9 ** j, 0.0)[:, None] * rew[(t + np.minimum(j, k - 1)) % 64] for j in range(3))
    got = three.record[t % 64]
    np.testing.assert_allclose(got[:, f["rew"]], expected, rtol=1e-6)
    np.testing.assert_array_equal(got[:, f["horizon"].start], k)
    np.testing.assert_array_equal(got[:, f["next_obs"]], one.record[(t + k - 1) % 64][:, f["next_obs"]])
    np.testing.assert_array_equal(got[:, f["terminated"]], 0)
    first = [c for name in ("obs", "act", "state", "mean", "log_std", "u") for c in range(f[name].start, f[name].stop)]
    np.testing.assert_array_equal(got[:, first], one.record[t % 64][:, first])  # the first step's, with its psi


def test_updates_come_in_rounds_of_gradient_steps_every_train_frequency_steps(tmp_path, monkeypatch):
    at = []
    learn = training.Run.learn
    monkeypatch.setattr(training.Run, "learn", lambda self: (at.append(self.step), learn(self)))
    d = train(tmp_path, "--steps", "100", "--train-frequency", "3", "--gradient-steps", "2")
    assert at == [s for s in range(41, 101) if s % 3 == 0 for _ in range(2)]  # learning starts after step 40
    timing = rows(d, "timing.csv")
    assert [int(r["updates"]) for r in timing] == [2 * len([s for s in range(41, int(r["step"]) + 1) if s % 3 == 0])
                                                  for r in timing]
    assert stored(d).n_updates == len(at) == training.updates_by(run.build_parser().parse_args(
        ["--steps", "100", "--learning-starts", "40", "--train-frequency", "3", "--gradient-steps", "2"]), 100)


@pytest.mark.parametrize("flags", [["--n-step", "3"], ["--train-frequency", "3", "--gradient-steps", "2"]])
def test_a_run_with_these_settings_resumes_mid_episode_exactly(tmp_path, flags):
    full = train(tmp_path / "full", "--steps", "250", "--replay", "pcper", *flags)
    part = train(tmp_path / "part", "--steps", "250", "--replay", "pcper", "--stop-at", "137", *flags)  # mid-episode
    run.main(["--resume", part, "--no-progress"])
    read = lambda d: open(os.path.join(d, "progress.csv"), "rb").read()
    assert read(full) == read(part)
    assert not np.array_equal(stored(full).record, stored(train(tmp_path / "default", "--steps", "250",
                                                                 "--replay", "pcper")).record)


def test_the_entropy_target_is_every_agents_and_moves_alpha_its_way():
    # Adam's first step moves log alpha by lr against the sign of its gradient,
    # -alpha (log pi + target): with log pi = -1, a target of 2 raises alpha, the default -|A| = -2 lowers it
    for target, sign in ((None, -1), (2.0, 1), (-0.5, -1)):
        learner = MASAC([4, 4], [2, 2], 5, hidden=8, lr=0.01, target_entropy=target)
        assert learner.target_entropy.tolist() == [-2.0, -2.0] if target is None else [target] * 2
        learner._alpha_step(torch.full((2, 6), -1.0), dict(keep=torch.ones(6), rows=torch.tensor(6.0)))
        np.testing.assert_allclose(learner.log_alpha.detach().numpy(), [sign * 0.01] * 2, rtol=1e-4)


def test_the_settings_reach_config_json_and_the_learner(tmp_path):
    d = train(tmp_path, "--steps", "60", "--target-entropy", "-1.5", "--n-step", "4", "--train-frequency", "2",
              "--gradient-steps", "3")
    config = training.read_config(os.path.join(d, "config.json"))
    assert (config["target_entropy"], config["n_step"], config["train_frequency"], config["gradient_steps"]) == \
        (-1.5, 4, 2, 3)
    state = torch.load(os.path.join(d, "checkpoint.pt"), weights_only=False)
    assert state["learner"]["model"]["target_entropy"].tolist() == [-1.5] * 3


@pytest.mark.parametrize("flags, message", [
    (["--train-frequency", "0"], "argument --train-frequency: must be > 0; got 0"),
    (["--gradient-steps", "-1"], "argument --gradient-steps: must be > 0; got -1"),
    (["--n-step", "2.5"], "argument --n-step: invalid int value: '2.5'"),
    (["--n-step", "0"], "argument --n-step: must be > 0; got 0"),
    (["--target-entropy", "nan"], "argument --target-entropy: must be a finite number; got nan"),
    (["--target-entropy=-inf"], "argument --target-entropy: must be a finite number; got -inf"),
    (["--target-entropy", "3.5"], "--target-entropy 3.5: must be below 3.47, the entropy of a uniform action"),
    (["--target-entropy", "-2", "--no-autotune"], "--target-entropy applies to --algo masac without --no-autotune"),
    (["--target-entropy", "-2", "--algo", "matd3"], "--target-entropy applies to --algo masac without --no-autotune"),
    (["--train-frequency", "30", "--steps", "59"], "--train-frequency 30: no step after --learning-starts 40"),
])
def test_bad_values_of_the_settings_are_one_line(tmp_path, capsys, flags, message):
    assert message in fails(capsys, tiny("--runs-dir", str(tmp_path / "runs"), "--steps", "60", *flags))
    assert not (tmp_path / "runs").exists()


# --- --preset ----------------------------------------------------------------------------------

TEST_PRESET = dict(env="spread", algo="masac", study="a study", values=dict(gamma=0.9, train_frequency=2,
                                                                             target_entropy=-2.0, critic_layernorm=True))


def parsed(*flags):
    return run.build_parser().parse_args(list(flags))


def test_a_preset_sets_its_values_and_an_explicit_flag_wins(monkeypatch):
    monkeypatch.setitem(run.PRESETS, "coordinate", TEST_PRESET)
    plain, preset = parsed(), parsed("--preset", "coordinate")
    assert (plain.gamma, plain.train_frequency, plain.target_entropy, plain.critic_layernorm) == (0.99, 1, None, False)
    assert (preset.gamma, preset.train_frequency, preset.target_entropy, preset.critic_layernorm) == (0.9, 2, -2.0, True)
    assert preset.preset_set == TEST_PRESET["values"] and plain.preset_set == {}
    for flags in (["--gamma", "0.8", "--preset", "coordinate"], ["--preset=coordinate", "--gamma=0.8"]):
        mixed = parsed(*flags)  # given before or after --preset, the flag wins
        assert mixed.gamma == 0.8 and mixed.train_frequency == 2 and "gamma" not in mixed.preset_set
    # a value the run does not read is left at its default: no autotune, no entropy target
    fixed = parsed("--preset", "coordinate", "--no-autotune")
    assert fixed.target_entropy is None and "target_entropy" not in fixed.preset_set and fixed.gamma == 0.9


def test_a_preset_value_read_by_one_strategy_of_a_grid_is_set(monkeypatch):
    monkeypatch.setitem(run.PRESETS, "coordinate", dict(TEST_PRESET, values=dict(gamma=0.9, per_alpha=0.5)))
    assert parsed("--preset", "coordinate", "--replay", "uniform").preset_set == dict(gamma=0.9)
    for replays in ("uniform,per", "per,uniform"):
        grid_args = parsed("--preset", "coordinate", "--replay", replays)
        assert grid_args.preset_set == dict(gamma=0.9, per_alpha=0.5) and grid_args.per_alpha == 0.5


def test_a_run_with_a_preset_records_it_and_is_the_same_experiment_as_its_flags(tmp_path, monkeypatch):
    monkeypatch.setitem(run.PRESETS, "coordinate", TEST_PRESET)
    run_dir = train(tmp_path, "--steps", "100", "--preset", "coordinate", "--seed", "3")
    config = training.read_config(os.path.join(run_dir, "config.json"))
    assert config["preset"] == "coordinate" and config["preset_set"] == TEST_PRESET["values"]
    assert (config["gamma"], config["train_frequency"], config["target_entropy"]) == (0.9, 2, -2.0)
    by_flags = parsed(*tiny("--runs-dir", str(tmp_path), "--steps", "100", "--seed", "3", "--gamma", "0.9",
                            "--train-frequency", "2", "--target-entropy", "-2", "--critic-layernorm"))
    by_flags.replay = by_flags.replay[0]
    run.check_args(run.build_parser(), by_flags)  # as the grid checks its runs' settings
    assert grid.find_run(by_flags) == run_dir  # a grid given the flags skips the preset's run, and the reverse
    by_flags.gamma = 0.95
    assert grid.find_run(by_flags) is None


def test_the_preset_in_help_and_its_values_valid():
    text = " ".join(run.build_parser().format_help().split())
    for name, preset in run.PRESETS.items():
        args = parsed("--preset", name, "--env", preset["env"], "--algo", preset["algo"])
        args.replay = args.replay[0]
        run.check_args(run.build_parser(), args)  # the preset's values pass the flags' own checks
        assert args.preset_set == preset["values"] and all(getattr(args, k) == v for k, v in preset["values"].items())
        for key in preset["values"]:
            assert f"--{key.replace('_', '-')}" in text.split(f"{name} sets")[1].split(";")[0]


@pytest.mark.parametrize("flags, message", [
    (["--preset", "fast"], "argument --preset: invalid choice: 'fast' (choose from"),
    (["--preset", "coordinate", "--env", "hopper"], "--preset coordinate holds settings chosen for --env spread"),
    (["--preset", "coordinate", "--algo", "matd3"], "with --algo matd3 give the flags themselves"),
    (["--preset", "coordinate", "--preset", "coordinate"], "--preset is given twice"),
])
def test_bad_presets_are_refused(tmp_path, capsys, flags, message):
    assert message in fails(capsys, tiny("--runs-dir", str(tmp_path / "runs")) + flags)
    assert not (tmp_path / "runs").exists() or not os.listdir(tmp_path / "runs")


def test_a_preset_is_not_given_to_a_resumed_run(tmp_path, capsys):
    run_dir = train(tmp_path, "--steps", "100", "--stop-at", "50")
    capsys.readouterr()
    assert "would change the run" in fails(capsys, ["--resume", run_dir, "--preset", "coordinate"])
