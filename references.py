"""Scripted reference policies for Simple Spread: what a learner's return means on that task.

    policy = make_policy("assignment", env)        # obs list -> per-agent actions in [-1, 1]

- `random`: every action dimension uniform in [-1, 1], each step (any task).
- `nearest`: each agent steers to the landmark nearest to it: no coordination, so agents that share
  a nearest landmark crowd it and leave another uncovered.
- `assignment`: one central matching of agents to distinct landmarks each step (the assignment of
  least total distance, `scipy.optimize.linear_sum_assignment`), each agent steering to its own.

Both scripted policies steer with the same proportional-derivative rule, a force towards the target
of KP times the offset less KD times the velocity, each axis clipped to the task's largest push (KP 8,
KD 2: the best `assignment` return of KP in {1, 2, 4, 8} by KD in {0, 0.5, 1, 2}, on 100 episodes other
than the evaluation's). They read only what each agent observes: Simple Spread's observation is [own velocity (2), own position (2), each landmark's position relative
to the agent (2 L), the other agents' (2 (N - 1)), communication].
"""

import numpy as np
from scipy.optimize import linear_sum_assignment

KP, KD = 8.0, 2.0
POLICIES = ("random", "nearest", "assignment")
SCRIPTED = ("nearest", "assignment")  # the policies that need Simple Spread's observation layout


def landmark_offsets(obs, n_landmarks):
    """obs: N arrays of one Simple Spread observation each -> every landmark's position relative to
    every agent, (N, L, 2), and the agents' velocities (N, 2)."""
    o = np.stack(obs)
    return o[:, 4:4 + 2 * n_landmarks].reshape(len(obs), n_landmarks, 2), o[:, :2]


def nearest_targets(offsets):
    """offsets (N, L, 2) -> the offset of each agent's nearest landmark, (N, 2)."""
    k = np.linalg.norm(offsets, axis=-1).argmin(axis=1)
    return offsets[np.arange(len(offsets)), k]


def assignment_targets(offsets):
    """offsets (N, L, 2) -> the offset of the landmark each agent is matched to, (N, 2): distinct
    landmarks (while N <= L) of least total distance."""
    agents, landmarks = linear_sum_assignment(np.linalg.norm(offsets, axis=-1))
    targets = np.zeros((len(offsets), 2))
    targets[agents] = offsets[agents, landmarks]
    return targets


def steer(offset, velocity, kp=KP, kd=KD):
    """offset, velocity (N, 2) -> Simple Spread actions (N, 5) in the actor's [-1, 1] range.

    The task reads a continuous action as [no-op, left, right, down, up] in [0, 1], the force along x
    being right - left and along y up - down; the desired force is split into those parts and mapped
    from [0, 1] to [-1, 1]."""
    force = np.clip(kp * offset - kd * velocity, -1, 1)
    parts = np.stack([np.zeros(len(force)), -force[:, 0], force[:, 0], -force[:, 1], force[:, 1]], axis=1)
    return (2 * np.clip(parts, 0, 1) - 1).astype(np.float32)


def make_policy(name, env, rng=None):
    """The reference policy `name` (one of POLICIES) for env: obs list -> list of per-agent actions.
    rng (a NumPy Generator) draws the random policy's actions."""
    if name == "random":
        return lambda obs: [rng.uniform(-1, 1, d).astype(np.float32) for d in env.act_dims]
    if name not in SCRIPTED:
        raise ValueError(f"policy must be one of {list(POLICIES)}; got {name!r}")
    if env.name != "spread":
        raise ValueError(f"the {name} policy steers to Simple Spread's landmarks; env is {env.name!r}")
    targets = nearest_targets if name == "nearest" else assignment_targets
    n_landmarks = env.options["N"]

    def policy(obs):
        offsets, velocity = landmark_offsets(obs, n_landmarks)
        return list(steer(targets(offsets), velocity))
    return policy
