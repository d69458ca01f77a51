"""The rollout metrics of every script, against scripted envs whose traces are chosen by hand.

Each family's evaluate() drives a fake in place of its simulator: a gym env for Push-T, and an in-process stand-in
for the robosuite and Kitchen worker pools. Each fake episode follows a trace picked to separate the right metric
from a plausible wrong one: a coverage that rises and then falls (the score is the best step, not the last), a
success at a known step (the episode ends there), a time limit reached first (not a success), tasks completed in
some order and then one repeated (counted once). A recording sampler stands in for the DDPM and keeps the
observation histories the policy is given; normalizers are the identity, so the histories are the raw
observations. Three episodes run on two envs, so every evaluation takes two rounds. The expected values are
written out by hand below.
"""
import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import load_script

PUSHT = ("dit1dlnet_pusht", "diffusion_policy_unet", "diffusion_bc")
ROBOMIMIC = ("dit1dlnet_robomimic", "diffusion_policy_unet_robomimic", "diffusion_bc_robomimic")
KITCHEN = ("dit1dlnet_kitchen", "diffusion_policy_unet_kitchen", "diffusion_bc_kitchen")


def identity_normalizer(script, obs_dim: int, action_dim: int) -> dict:
    return {key: script.Normalizer(-torch.ones(dim), torch.ones(dim))
            for key, dim in (("obs", obs_dim), ("action", action_dim))}


class RecordingSampler:
    """In place of the DDPM: keeps each observation history it is given and returns a constant chunk."""

    def __init__(self, fill=None):
        self.histories, self.fill = [], fill

    def sample(self, model, obs, horizon, action_dim, generator, *extra):
        self.histories.append(obs.clone())
        chunk = torch.zeros(obs.shape[0], horizon, action_dim)
        if self.fill is not None:
            chunk[..., :len(self.fill)] = torch.tensor(self.fill, dtype=torch.float32)
        return chunk


# ---------------------------------------------------------------------------------------------------------- Push-T
# Episode scenario s starts from state [s, 0, 0, 0, 0] and observes [10 + t, s, 3, 4, 5] after t steps. Its reward
# (gym-pusht's clip(coverage / 0.95, 0, 1)) at step t = 1, 2, ... follows PUSHT_REWARDS[s]; it terminates (coverage
# above 0.95) at PUSHT_TERMINATE[s] and truncates (its own time limit) at PUSHT_TRUNCATE[s].
PUSHT_REWARDS = {
    0: [0.1, 0.3, 0.6, 0.8, 0.5] + [0.2] * 40,  # rises to 0.8 at step 4, then falls: score 0.8, no success
    1: [0.2, 0.4, 0.7, 0.9, 1.0] + [0.0] * 40,  # success at step 5: score 1.0
    2: [0.3] * 11 + [0.9] + [1.0] * 40,  # truncated at step 12 with 0.9: score 0.9, no success; 1.0 comes too late
}
PUSHT_TERMINATE = {0: None, 1: 5, 2: None}
PUSHT_TRUNCATE = {0: None, 1: None, 2: 12}


class ScriptedPushT(gym.Env):
    observation_space = gym.spaces.Box(-1e6, 1e6, (5,), np.float64)
    action_space = gym.spaces.Box(-1e6, 1e6, (2,), np.float64)
    metadata = {"render_modes": ["rgb_array"]}
    episodes = []  # (scenario, steps taken) of every episode started from a state

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.scenario = 0, None
        if options and "reset_to_state" in options:
            self.scenario = int(options["reset_to_state"][0])
            self.record = [self.scenario, 0]
            ScriptedPushT.episodes.append(self.record)
        return self._obs(), {}

    def _obs(self):
        return np.array([10 + self.t, -1 if self.scenario is None else self.scenario, 3, 4, 5], dtype=np.float64)

    def step(self, action):
        self.t += 1
        if self.scenario is None:  # an env reset by the vector env's autoreset: scores a full 1.0 if counted
            return self._obs(), 1.0, True, False, {}
        self.record[1] = self.t
        reward = PUSHT_REWARDS[self.scenario][self.t - 1]
        return (self._obs(), reward, self.t == PUSHT_TERMINATE[self.scenario],
                self.t == PUSHT_TRUNCATE[self.scenario], {})

    def render(self):
        return np.zeros((4, 4, 3), dtype=np.uint8)


@pytest.mark.parametrize("name", PUSHT)
def test_pusht_score_success_end_and_first_history(name, monkeypatch):
    script = load_script(name)
    monkeypatch.setattr(script, "make_env", lambda max_steps: (lambda: ScriptedPushT()))
    ScriptedPushT.episodes = []
    dbc = name == "diffusion_bc"
    args = script.Args(obs_type="state", eval_episodes=3, num_envs=2, max_episode_steps=20,
                       **({"horizon": 1, "action_steps": 1} if dbc else {}))
    states = np.array([[s, 0, 0, 0, 0] for s in range(3)], dtype=np.float64)
    sampler = RecordingSampler()
    result = script.evaluate(torch.nn.Linear(1, 1), identity_normalizer(script, 5, 2), sampler, args,
                             torch.device("cpu"), states=states)
    assert result["scores"] == [0.8, 1.0, 0.9]
    assert result["successes"] == [False, True, False]
    assert result["score"] == pytest.approx(0.9) and result["success_rate"] == pytest.approx(1 / 3)
    # scenario 0 runs to the evaluation's 20-step limit; 1 ends at its success, 2 at its own time limit
    assert sorted(map(tuple, ScriptedPushT.episodes)) == [(0, 20), (1, 5), (2, 12)]
    # the first plan sees the first observation twice (obs_steps 2), as the training windows repeat the first frame
    first = sampler.histories[0].numpy()
    np.testing.assert_array_equal(first, [[[10, s, 3, 4, 5]] * 2 for s in range(2)])  # the first round: episodes 0, 1
    # the next plan of episode 0: [o_{t-1}, o_t] at t = 1 (DiffusionBC replans every step) or t = 8
    np.testing.assert_array_equal(sampler.histories[1].numpy()[0, :, 0], [10, 11] if dbc else [17, 18])


class ScriptedPool:
    """In place of a family's worker pool (RobosuiteVectorEnv, KitchenVectorEnv): the same reset/step/close calls, in
    this process. Env i plays episode seed - 100000; `steps_of` keeps each episode's step count."""
    made = []
    action_shape = None

    def __init__(self, *args, **kwargs):
        self.steps, self.episode, self.steps_of = {}, {}, {}
        type(self).made.append(self)

    def start(self, i, episode):
        self.episode[i], self.steps[i] = episode, 0

    def reset(self, seeds, record):
        for i, seed in seeds.items():
            self.start(i, seed - 100_000)
        return {i: self.reply(i) for i in seeds}

    def step(self, actions, record):
        for i, action in actions.items():
            assert np.shape(action) == self.action_shape
            self.steps[i] += 1
            self.steps_of[self.episode[i]] = self.steps[i]
        return {i: self.reply(i) for i in actions}

    def close(self):
        pass


# ------------------------------------------------------------------------------------------------------- robomimic
# Episode i (seed eval_seed + i) observes [20 + t, i, 0, 1] after t steps and is solved at the steps in
# ROBOMIMIC_SOLVED[i]: the first of them is a success that ends the episode.
ROBOMIMIC_SOLVED = {0: {7, 8, 9}, 1: set(), 2: {3}}  # success at step 7; never (runs to the limit); at step 3


class ScriptedRobosuitePool(ScriptedPool):
    made = []
    action_shape = (7,)  # the env's [pos 3, axis-angle 3, gripper 1]

    def reply(self, i):
        episode, t = self.episode[i], self.steps[i]
        return {"obs": np.array([20 + t, episode, 0, 1], dtype=np.float32), "success": t in ROBOMIMIC_SOLVED[episode],
                "frame": None, "error": None, "render_error": None}


@pytest.mark.parametrize("name", ROBOMIMIC)
def test_robomimic_success_at_any_step_ends_the_episode(name, monkeypatch):
    script = load_script(name)
    monkeypatch.setattr(script, "RobosuiteVectorEnv", ScriptedRobosuitePool)
    ScriptedRobosuitePool.made = []
    dbc = name == "diffusion_bc_robomimic"
    args = script.Args(env_id="lift-ph", eval_episodes=3, num_envs=2, max_episode_steps=20, eval_seed=100_000,
                       **({"horizon": 1, "action_steps": 1} if dbc else {}))
    # DiffusionBC executes the recorded 7-dim deltas; the others an absolute action with a 6D rotation, here
    # position 0, the identity rotation ([1, 0, 0], [0, 1, 0]) and gripper 0
    sampler = RecordingSampler(fill=None if dbc else [0, 0, 0, 1, 0, 0, 0, 1, 0, 0])
    result = script.evaluate(torch.nn.Linear(1, 1), identity_normalizer(script, 4, 7 if dbc else 10), sampler, {},
                             args, torch.device("cpu"))
    assert result["successes"] == [True, False, True]
    assert result["scores"] == [1.0, 0.0, 1.0] and result["success_rate"] == pytest.approx(2 / 3)
    pool = ScriptedRobosuitePool.made[0]
    assert pool.steps_of == {0: 7, 1: 20, 2: 3}  # ends at the first success, or at the step limit
    np.testing.assert_array_equal(sampler.histories[0].numpy(), [[[20, i, 0, 1]] * 2 for i in range(2)])


# --------------------------------------------------------------------------------------------------------- Kitchen
# Episode i reports, after t steps, the tasks completed so far (cumulative, in order). Episode 0 completes the
# microwave at step 3 and the kettle at step 6, and its env then reports the microwave again at step 9 (counted once:
# 2 tasks). Episode 1 completes 6 tasks by step 7 and the 7th at step 9, where it ends. Episode 2 completes nothing
# in its 30 steps.
ALL_SEVEN = ["microwave", "kettle", "light switch", "slide cabinet", "hinge cabinet", "bottom burner", "top burner"]
KITCHEN_EVENTS = {0: {3: ["microwave"], 6: ["kettle"], 9: ["microwave"]},
                  1: {2: ALL_SEVEN[:3], 5: ALL_SEVEN[3:5], 7: ALL_SEVEN[5:6], 9: ALL_SEVEN[6:]},
                  2: {}}


class ScriptedKitchenPool(ScriptedPool):
    made = []
    action_shape = (9,)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.tasks = {}  # by env: the tasks completed so far, as the env reports them

    def start(self, i, episode):
        super().start(i, episode)
        self.tasks[i] = []

    def reply(self, i):
        self.tasks[i] += KITCHEN_EVENTS[self.episode[i]].get(self.steps[i], [])
        return {"obs": np.full(59, 100 * self.episode[i] + self.steps[i], dtype=np.float32),
                "tasks": list(self.tasks[i]), "frame": None, "error": None, "render_error": None}


@pytest.mark.parametrize("name", KITCHEN)
def test_kitchen_p_i_score_and_end_at_all_seven_tasks(name, monkeypatch):
    script = load_script(name)
    monkeypatch.setattr(script, "KitchenVectorEnv", ScriptedKitchenPool)
    ScriptedKitchenPool.made = []
    dbc = name == "diffusion_bc_kitchen"
    args = script.Args(eval_episodes=3, num_envs=2, max_episode_steps=30, eval_seed=100_000,
                       **({"horizon": 1, "action_steps": 1} if dbc else {}))
    sampler = RecordingSampler()
    result = script.evaluate(torch.nn.Linear(1, 1), identity_normalizer(script, 59, 9), sampler, {}, args,
                             torch.device("cpu"))
    # distinct tasks per episode: 2, 7, 0 -> p1 = p2 = 2/3, p3 .. p7 = 1/3
    expected_p = [2 / 3, 2 / 3] + [1 / 3] * 5
    assert [result[f"p{i}"] for i in range(1, 8)] == pytest.approx(expected_p)
    assert result["score"] == pytest.approx((2 / 3 + 2 / 3 + 1 / 3 + 1 / 3) / 4)  # the paper's (p1+p2+p3+p4)/4
    assert result["scores"] == pytest.approx([0.5, 1.0, 0.0])  # min(tasks, 4) / 4
    assert result["successes"] == [False, True, False] and result["success_rate"] == pytest.approx(1 / 3)
    assert result["tasks_over_7"] == pytest.approx((2 + 7 + 0) / 7 / 3)  # Diffusion Policy's: mean of tasks / 7
    pool = ScriptedKitchenPool.made[0]
    assert pool.steps_of == {0: 30, 1: 9, 2: 30}  # all 7 tasks end an episode; otherwise the step limit
    np.testing.assert_array_equal(sampler.histories[0].numpy()[:, :, 0], [[0, 0], [100, 100]])
