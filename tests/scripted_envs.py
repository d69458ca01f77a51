"""Scripted gymnasium envs that stand in for the simulators in the evaluation tests (test_metrics.py).

They live in a module of their own because gymnasium's AsyncVectorEnv builds them in forkserver worker processes,
which import this module by name: pytest puts tests/ on sys.path, and multiprocessing hands sys.path to its children.
A test passes the episode scripts through the `env_args` that a script's evaluate() gives its env, and each env
writes what its simulator did (steps taken, the last action, its controller) to `env_args["log"]/<seed>.json`: the
test reads there what happened inside the workers.

An episode is told apart by its reset seed: episode i is seed env_args["base"] + i. A step that raises or a reset
that raises stand for a simulator error (a MuJoCo instability) at that point.
"""
import json
import os

import gymnasium as gym
import numpy as np


class ScriptedEpisode(gym.Env):
    """What the two families' scripted envs share: the seed bookkeeping, the log and the scripted errors
    (env_args["raise_in_reset"]: episodes whose reset raises; env_args["raise_at_step"]: {episode: step} whose step
    raises before it returns)."""
    action_shape = None

    def __init__(self, env_args: dict):
        self.env_args, self.episode_seed, self.episode, self.t = env_args, None, None, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode_seed, self.episode, self.t = seed, seed - self.env_args["base"], 0
        if self.episode in self.env_args.get("raise_in_reset", ()):
            raise RuntimeError(f"scripted simulator error in the reset of episode {self.episode}")
        return self.observation(), {}

    def step(self, action):
        self.t += 1
        self.log(action)
        if self.env_args.get("raise_at_step", {}).get(self.episode) == self.t:
            raise RuntimeError(f"scripted simulator error at step {self.t}\nwith a second line")
        if np.shape(action) != self.action_shape:
            raise ValueError(f"action of shape {np.shape(action)}, expected {self.action_shape}")
        return self.outcome()

    def log(self, action):
        record = {"steps": self.t, "action": np.asarray(action).tolist(), **self.extra_log()}
        path = os.path.join(self.env_args["log"], f"{self.episode_seed}.json")
        with open(path + ".tmp", "w") as f:
            json.dump(record, f)
        os.replace(path + ".tmp", path)

    def extra_log(self) -> dict:
        return {}

    def render(self):
        return np.zeros((4, 4, 3), dtype=np.uint8)


def read_logs(log_dir, base: int) -> dict:
    """{episode: its env's last log record} of the episodes whose simulator was stepped."""
    records = {}
    for name in os.listdir(log_dir):
        if name.endswith(".json"):
            with open(os.path.join(log_dir, name)) as f:
                records[int(name[:-len(".json")]) - base] = json.load(f)
    return records


class ScriptedRobosuite(ScriptedEpisode):
    """In place of a robomimic script's RobosuiteEnv, with its signature: episode i observes [20 + t, i, 0, 1] after t
    steps, and is solved at the steps in env_args["solved"][i]; as RobosuiteEnv, a solved step terminates with
    reward 1 and info["success"]."""
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, env_args: dict, obs_keys: list, obs_dim: int, action_dim: int, render_mode=None,
                 controller: str = "absolute"):
        super().__init__(env_args)
        self.controller, self.render_mode, self.action_shape = controller, render_mode, (action_dim,)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (action_dim,), np.float64)

    def observation(self):
        return np.array([20 + self.t, self.episode, 0, 1], dtype=np.float32)

    def outcome(self):
        success = self.t in self.env_args["solved"][self.episode]
        return self.observation(), float(success), success, False, {"success": success}

    def extra_log(self):
        return {"controller": self.controller}


class ScriptedKitchen(ScriptedEpisode):
    """In place of FrankaKitchen-v1 behind a Kitchen script's make_eval_env: episode i observes 100 i + t in all 59
    dims after t steps, and completes the tasks env_args["events"][i][t] at step t. info["episode_task_completions"]
    lists the tasks completed so far in order, a task the env reports again included (the scripts count it once).
    As FrankaKitchen-v1 with its 7 tasks to complete, an episode terminates once all 7 are done."""
    action_shape = (9,)

    def __init__(self, env_args: dict):
        super().__init__(env_args)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (59,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (9,), np.float32)
        self.tasks = []

    def reset(self, *, seed=None, options=None):
        self.tasks = []
        return super().reset(seed=seed, options=options)

    def observation(self):
        return np.full(59, 100 * self.episode + self.t, dtype=np.float32)

    def outcome(self):
        self.tasks += self.env_args["events"][self.episode].get(self.t, [])
        return self.observation(), 0.0, len(set(self.tasks)) == 7, False, {"episode_task_completions": list(self.tasks)}


def make_scripted_kitchen(env_args: dict, max_episode_steps: int, render: bool = False):
    """In place of make_eval_env(env_args, max_episode_steps, render): the scripted env under gymnasium's TimeLimit,
    as gym.make gives FrankaKitchen-v1 its max_episode_steps."""
    return gym.wrappers.TimeLimit(ScriptedKitchen(env_args), max_episode_steps)
