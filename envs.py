"""The paper's five tasks behind one small interface.

    env = make_env("spread", seed=0)
    obs, state = env.reset(seed=0)                        # per-agent list of (obs_dim_i,), (state_dim,)
    obs, state, rew, terminated, truncated = env.step(actions)   # actions: per-agent arrays in [-1, 1]

`agents` is a fixed order; `obs_dims`, `act_dims`, `state_dim` size the buffer and networks. Actions
are rescaled from [-1, 1] to each task's box. `rew` is (N,) float32. `terminated` is true only when
the episode ended by the task's own termination (a fall, an unhealthy hopper), `truncated` when it hit
the time limit; on truncation `obs` and `state` are the real final ones, never a reset.

On Simple Spread, `coordination(*env.layout())` measures one step: how far each landmark is from
its nearest agent, agents in contact, landmarks occupied (an agent touching it); `benchmark_mpe`
measures it as MPE's own `benchmark_data` does, which MADDPG's benchmarks log.
"""

import numpy as np

# name -> (the options a user may pass, with the paper's defaults)
TASKS = {
    "spread": dict(N=3, max_cycles=25, local_ratio=0.5),
    "multiwalker": dict(n_walkers=3, shared_reward=True, max_cycles=500, terminate_on_fall=True),
    "halfcheetah": dict(agent_obsk=1),
    "hopper": dict(agent_obsk=1),
    "pusher": dict(agent_obsk=1),
}
# the range each numeric option may take (low, high; None: unbounded)
# (the upper bounds: beyond them a task takes hours to build or step, or more memory than a machine has)
OPTION_RANGES = {"N": (1, 100), "max_cycles": (1, 10 ** 6), "local_ratio": (0, 1), "n_walkers": (1, 100),
                 "agent_obsk": (0, 100)}
_MAMUJOCO = {"halfcheetah": ("HalfCheetah", "6x1"), "hopper": ("Hopper", "3x1"), "pusher": ("Pusher", "3p")}


def _parallel_env(name, options):
    if name == "spread":
        from mpe2 import simple_spread_v3
        return simple_spread_v3.parallel_env(continuous_actions=True, **options)
    if name == "multiwalker":
        from pettingzoo.sisl import multiwalker_v9
        return multiwalker_v9.parallel_env(**options)
    _silence_mamujoco_notices()
    from gymnasium_robotics import mamujoco_v1
    return mamujoco_v1.parallel_env(*_MAMUJOCO[name], **options)


def _silence_mamujoco_notices():
    """Two notices that say nothing about these tasks, printed on every run: gymnasium-robotics'
    import-time note on the Adroit hand tasks' rewards, and MuJoCo's deprecation warning for the
    `settotalmass` attribute of the HalfCheetah model. Every other MuJoCo warning is still printed."""
    import sys

    import mujoco
    try:
        from farama_notifications import notifications
    except ImportError:
        notifications = {}
    notes = notifications.get("gymnasium_robotics", {})
    for version in [v for v, text in notes.items() if text.startswith("AdroitHand")]:
        del notes[version]

    def warn(message):
        if "'settotalmass' is deprecated" not in message:
            print(f"WARNING: {message}", file=sys.stderr)
    mujoco.set_mju_user_warning(warn)


class TaskEnv:
    """A PettingZoo parallel env seen with a fixed agent order and [-1, 1] actions."""

    def __init__(self, name, seed=None, **options):
        if name not in TASKS:
            raise ValueError(f"env must be one of {list(TASKS)}; got {name!r}")
        unknown = set(options) - set(TASKS[name])
        if unknown:
            raise ValueError(f"unknown option(s) {sorted(unknown)} for env {name!r}; "
                             f"allowed: {sorted(TASKS[name])}")
        self.name, self.options = name, {**TASKS[name], **options}
        self.env = _parallel_env(name, self.options)
        self.agents = list(self.env.possible_agents)
        self.n_agents = len(self.agents)
        spaces = [self.env.action_space(a) for a in self.agents]
        self.obs_dims = [int(np.prod(self.env.observation_space(a).shape)) for a in self.agents]
        self.act_dims = [int(np.prod(s.shape)) for s in spaces]
        self._low = [s.low.astype(np.float32) for s in spaces]
        self._scale = [((s.high - s.low) / 2).astype(np.float32) for s in spaces]
        # Multiwalker's own state() fails once a fallen walker's body is gone, so its global state
        # is the walkers' observations side by side (which is what Simple Spread's state() is too).
        self._state_from_obs = name == "multiwalker"
        if self._state_from_obs:
            self.state_dim = sum(self.obs_dims)
        elif name in _MAMUJOCO:  # MaMuJoCo's state is the single-agent task's full observation
            self.state_dim = int(np.prod(self.env.single_agent_env.observation_space.shape))
        else:
            self.state_dim = int(np.prod(self.env.state_space.shape))
        self._seed = seed
        self._obs = None

    def _observe(self, obs_dict):
        # an agent that has left the episode (a removed walker) is seen as zeros from then on
        obs = [np.asarray(obs_dict[a], np.float32).reshape(-1) if a in obs_dict else np.zeros(d, np.float32)
               for a, d in zip(self.agents, self.obs_dims)]
        state = np.concatenate(obs) if self._state_from_obs else np.asarray(self.env.state(), np.float32)
        return obs, state

    def reset(self, seed=None):
        """Start an episode; seed (default: the constructor's, on the first reset) fixes it."""
        seed = self._seed if seed is None else seed
        self._seed = None  # later resets continue the env's own random stream
        obs_dict, _ = self.env.reset(seed=seed)
        return self._observe(obs_dict)

    def step(self, actions):
        """actions: per-agent arrays in [-1, 1] (clipped). Returns obs, state, rew (N,), terminated, truncated."""
        if len(actions) != self.n_agents:
            raise ValueError(f"actions must be a list of {self.n_agents} per-agent arrays; got {len(actions)}")
        live = set(self.env.agents)
        act = {a: self._low[i] + (np.clip(np.asarray(actions[i], np.float32).reshape(-1), -1, 1) + 1) * self._scale[i]
               for i, a in enumerate(self.agents) if a in live}
        obs_dict, rew_dict, term, trunc, _ = self.env.step(act)
        obs, state = self._observe(obs_dict)
        rew = np.array([rew_dict.get(a, 0.0) for a in self.agents], np.float32)
        over = not self.env.agents  # every agent has left: the episode is over
        terminated = over and any(term.values())  # a real terminal state wins over the time limit
        return obs, state, rew, terminated, over and not terminated


    def layout(self):
        """Simple Spread's world now: agent positions (N, 2), landmark positions (L, 2), and their
        radii (N,), (L,). Other tasks have none: ValueError."""
        if self.name != "spread":
            raise ValueError(f"only spread has landmarks to cover; this env is {self.name!r}")
        world = self.env.unwrapped.world
        return (np.array([a.state.p_pos for a in world.agents]), np.array([m.state.p_pos for m in world.landmarks]),
                np.array([a.size for a in world.agents]), np.array([m.size for m in world.landmarks]))


def coordination(agent_pos, landmark_pos, agent_size, landmark_size):
    """Cooperative navigation at one step: agent_pos (N, 2), landmark_pos (L, 2), radii (N,), (L,) ->
    (the mean over landmarks of the distance to the nearest agent, the agent pairs in contact, the
    landmarks occupied). Two discs touch when their centres are closer than the sum of their radii,
    the task's own collision test; a landmark is occupied by an agent that touches it."""
    to_landmark = np.linalg.norm(landmark_pos[:, None] - agent_pos[None], axis=-1)  # (L, N)
    occupied = (to_landmark < landmark_size[:, None] + agent_size[None]).any(axis=1)
    apart = np.linalg.norm(agent_pos[:, None] - agent_pos[None], axis=-1)  # (N, N)
    contact = np.triu(apart < agent_size[:, None] + agent_size[None], k=1)
    return float(to_landmark.min(axis=1).mean()), int(contact.sum()), int(occupied.sum())


# MPE's benchmark counts a landmark as occupied when an agent's centre is this close to it
MPE_OCCUPIED = 0.1


def benchmark_mpe(agent_pos, landmark_pos, agent_size, landmark_size=None):
    """One step measured as MPE's Simple Spread `benchmark_data` measures it, summed over its agents:
    agent_pos (N, 2), landmark_pos (L, 2), radii (N,) -> (the sum over landmarks of the distance to the
    nearest agent; the ordered pairs of distinct agents in contact, so each touching pair counts twice;
    the landmarks with an agent's centre within MPE_OCCUPIED). landmark_size is not read (MPE's count
    ignores it); it is there so that the call takes env.layout() as coordination does."""
    nearest = np.linalg.norm(landmark_pos[:, None] - agent_pos[None], axis=-1).min(axis=1)  # (L,)
    apart = np.linalg.norm(agent_pos[:, None] - agent_pos[None], axis=-1)
    contact = (apart < agent_size[:, None] + agent_size[None]) & ~np.eye(len(agent_pos), dtype=bool)
    return float(nearest.sum()), int(contact.sum()), int((nearest < MPE_OCCUPIED).sum())


def make_env(name, seed=None, **options):
    """The task `name` (one of TASKS) with the paper's settings, overridden by options."""
    return TaskEnv(name, seed, **options)
