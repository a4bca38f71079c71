"""Simple Spread's coordination measures and scripted reference policies, against hand-built worlds."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import references
import run
import training
from envs import benchmark_mpe, coordination, make_env

AGENT, LANDMARK = 0.15, 0.05  # Simple Spread's radii


def radii(n, size):
    return np.full(n, size)


def test_agents_on_landmarks_occupy_all_at_distance_zero():
    landmarks = np.array([[-0.8, -0.8], [0.0, 0.9], [0.8, -0.3]])
    assert coordination(landmarks.copy(), landmarks, radii(3, AGENT), radii(3, LANDMARK)) == (0.0, 0, 3)


def test_two_agents_on_one_landmark_touch_and_leave_one_uncovered():
    landmarks = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    agents = np.array([[0.0, 0.0], [0.1, 0.0], [1.0, 0.0]])  # 0.1 apart: in contact (< 0.3)
    dist, pairs, occupied = coordination(agents, landmarks, radii(3, AGENT), radii(3, LANDMARK))
    assert (pairs, occupied) == (1, 2)
    assert dist == pytest.approx((0 + 0 + 1.0) / 3)  # (0, 1)'s nearest agent is the one at (0, 0)


def test_occupied_means_touching_the_landmark():
    landmarks = np.array([[0.0, 0.0]])
    just_in, just_out = np.array([[0.199, 0.0]]), np.array([[0.201, 0.0]])  # radii sum 0.2
    assert coordination(just_in, landmarks, radii(1, AGENT), radii(1, LANDMARK))[2] == 1
    assert coordination(just_out, landmarks, radii(1, AGENT), radii(1, LANDMARK))[2] == 0


def test_discs_exactly_a_radius_sum_apart_do_not_touch():
    # the task's own test is strict: dist < size1 + size2
    apart = AGENT + AGENT
    agents, landmarks = np.array([[0.0, 0.0], [apart, 0.0]]), np.array([[5.0, 5.0]])
    assert coordination(agents, landmarks, radii(2, AGENT), radii(1, LANDMARK))[1] == 0
    assert benchmark_mpe(agents, landmarks, radii(2, AGENT))[1] == 0
    closer = np.array([[0.0, 0.0], [np.nextafter(apart, 0), 0.0]])
    assert coordination(closer, landmarks, radii(2, AGENT), radii(1, LANDMARK))[1] == 1
    assert benchmark_mpe(closer, landmarks, radii(2, AGENT))[1] == 2
    on_edge = np.array([[AGENT + LANDMARK, 0.0]])
    assert coordination(on_edge, np.zeros((1, 2)), radii(1, AGENT), radii(1, LANDMARK))[2] == 0


def test_mpe_counts_a_landmark_within_a_tenth_and_each_touching_pair_twice():
    landmarks = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    agents = np.array([[0.09, 0.0], [0.2, 0.0], [1.0, 0.15]])  # the first two touch; the third touches (1, 0)
    dist, pairs, occupied = benchmark_mpe(agents, landmarks, radii(3, AGENT))
    assert (pairs, occupied) == (2, 1)  # (1, 0) is 0.15 from the third agent: touching, not MPE's occupied
    assert dist == pytest.approx(0.09 + 0.15 + np.hypot(0.09, 1.0))
    assert coordination(agents, landmarks, radii(3, AGENT), radii(3, LANDMARK))[1:] == (1, 2)


def test_the_env_reports_its_own_world():
    env = make_env("spread")
    env.reset(seed=3)
    world = env.env.unwrapped.world
    for agent, landmark in zip(world.agents, world.landmarks):
        agent.state.p_pos = landmark.state.p_pos.copy()
    agents, landmarks, agent_size, landmark_size = env.layout()
    assert agent_size.tolist() == [AGENT] * 3 and landmark_size.tolist() == [LANDMARK] * 3
    dist, _, occupied = coordination(agents, landmarks, agent_size, landmark_size)
    assert dist == 0.0 and occupied == 3
    with pytest.raises(ValueError, match="only spread"):
        make_env("hopper").layout()


def test_episode_measures_come_from_every_step():
    env = make_env("spread")
    policy = references.make_policy("nearest", env)
    returns, measured = training.episode_returns(policy, env, seed=0, episodes=2)
    assert returns.shape == (2, 3) and measured.shape == (2, len(training.COORDINATION))
    # replay the first episode by hand and take the same measures
    # (MPE's three by MPE's own benchmark_data: per agent, its collisions, the summed distance, the occupied)
    obs, _ = env.reset(seed=training.episode_seed(7919, 0))
    steps, done = [], False
    raw = env.env.unwrapped
    while not done:
        obs, _, _, terminated, truncated = env.step(policy(obs))
        data = [raw.scenario.benchmark_data(a, raw.world) for a in raw.world.agents]
        steps.append((*coordination(*env.layout()), data[0][2], sum(d[1] for d in data), data[0][3]))
        done = terminated or truncated
    steps = np.array(steps)
    assert measured[0] == pytest.approx([steps[-1, 0], steps[:, 0].mean(), steps[:, 1].sum(), steps[-1, 2],
                                         steps[-1, 3], steps[:, 4].sum(), steps[-1, 5]])
    assert training.episode_returns(references.make_policy("random", make_env("hopper"), np.random.default_rng(0)),
                                    make_env("hopper"), 0, 1)[1] is None


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_assignment_gives_distinct_landmarks_of_least_total_distance(seed):
    offsets = np.random.default_rng(seed).uniform(-2, 2, (3, 3, 2))
    targets = references.assignment_targets(offsets)
    chosen = [int(np.flatnonzero((offsets[i] == targets[i]).all(axis=1))[0]) for i in range(3)]
    assert sorted(chosen) == [0, 1, 2]
    distance = np.linalg.norm(offsets, axis=-1)
    best = min(sum(distance[i, p[i]] for i in range(3)) for p in __import__("itertools").permutations(range(3)))
    assert sum(distance[i, chosen[i]] for i in range(3)) == pytest.approx(best)


def test_nearest_picks_each_agents_closest_landmark():
    offsets = np.array([[[1.0, 0.0], [0.1, 0.1], [0.0, -2.0]], [[0.3, 0.0], [0.2, 0.0], [0.0, 0.25]]])
    assert references.nearest_targets(offsets).tolist() == [[0.1, 0.1], [0.2, 0.0]]


def test_steering_pushes_along_the_clipped_pd_force():
    offset, velocity = np.array([[0.1, -0.05], [2.0, 0.0]]), np.array([[0.2, 0.0], [0.0, -3.0]])
    parts = (references.steer(offset, velocity, kp=8, kd=2) + 1) / 2  # the task's [0, 1] action
    force = np.clip(8 * offset - 2 * velocity, -1, 1)
    assert parts[:, 0].tolist() == [0, 0]  # no no-op push
    assert parts[:, 2] - parts[:, 1] == pytest.approx(force[:, 0])  # right - left
    assert parts[:, 4] - parts[:, 3] == pytest.approx(force[:, 1])  # up - down


def test_assignment_covers_the_landmarks_and_beats_nearest():
    env = make_env("spread")
    measured = {name: training.episode_returns(references.make_policy(name, env), env, 1, 40)
                for name in ("nearest", "assignment")}
    occupied = {name: m[:, training.COORDINATION.index("occupied")].mean() for name, (_, m) in measured.items()}
    assert occupied["assignment"] > 2.8 > occupied["nearest"]
    assert measured["assignment"][0].mean() > measured["nearest"][0].mean() + 3


def test_reference_command_writes_return_and_coordination(tmp_path, capsys):
    path = run.main(["random", "--env", "spread", "--policy", "assignment", "--episodes", "3", "--out", str(tmp_path)])
    result = json.loads(open(path).read())
    assert path.endswith("spread_assignment.json") and result["episodes"] == 3
    r = result["return"]["mean"]
    assert r["se"] == pytest.approx(r["std"] / np.sqrt(3))
    assert set(result["coordination"]) == set(training.COORDINATION)
    assert "landmarks occupied" in capsys.readouterr().err


def test_a_scripted_policy_needs_spread(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        run.main(["random", "--env", "hopper", "--policy", "nearest", "--out", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "--policy nearest" in err and "--env spread" in err and len(err.splitlines()) == 1
    assert not list(tmp_path.iterdir())
