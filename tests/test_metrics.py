"""The rollout metrics of every script, against scripted envs whose traces are chosen by hand.

Each family's evaluate() drives a fake in place of its simulator: a gym env for Push-T, and for robomimic and Kitchen
the scripted envs of scripted_envs.py, which run inside the real gymnasium AsyncVectorEnv and the script's
EpisodeGuard, in worker processes. Each fake episode follows a trace picked to separate the right metric from a
plausible wrong one: a coverage that rises and then falls (the score is the best step, not the last), a success at a
known step (the episode ends there), a time limit reached first (not a success), tasks completed in some order and
then one repeated (counted once), a simulator that raises in a step or a reset (that episode alone ends, as a
failure). A recording sampler stands in for the DDPM and keeps the observation histories the policy is given;
normalizers are the identity, so the histories are the raw observations. Three episodes run on two envs, so every
evaluation takes two rounds. The expected values are written out by hand below.
"""
import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import load_script
from scripted_envs import ScriptedRobosuite, make_scripted_kitchen, read_logs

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

    def sample(self, model, obs, horizon, action_dim, generator, *extra, **options):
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


# ------------------------------------------------------------------------------------------- robomimic and Kitchen
# Both families evaluate through gymnasium's AsyncVectorEnv with their EpisodeGuard; the scripted envs of
# scripted_envs.py take the simulator's place inside the worker processes, and each episode's log there says how many
# steps its simulator took. A plan is the observation history one sample is given; every test checks the plans of
# each episode: the first sees its first observation twice (obs_steps 2, as the training windows repeat the first
# frame), then one every action_steps steps sees the newest two, until the episode ends.
def expected_plans(steps: int, action_steps: int) -> list:
    """The step numbers of the two observations in each plan of an episode that ran `steps` steps."""
    return [(max(t - 1, 0), t) for t in range(0, steps, action_steps)]


def assert_rounds_planned_until_their_last_episode_ends(sampler, steps: dict, args):
    """Each round is planned (all its envs at once) until its last episode ends, then the next round starts: a
    round whose episodes end by step T takes ceil(T / action_steps) batches (none when every reset failed)."""
    rounds = [range(i, min(i + args.num_envs, args.eval_episodes)) for i in range(0, args.eval_episodes, args.num_envs)]
    assert len(sampler.histories) - 5 == sum(-(-max(steps.get(j, 0) for j in r) // args.action_steps) for r in rounds)


def plans_by_episode(sampler, episode_and_step, steps: dict) -> dict:
    """{episode: [(step, step) of each plan's two observations]}, from the histories the sampler was given, without
    the five batch-1 samples that time one chunk after the rollout (inference_ms_batch1); `episode_and_step` reads
    (episode, step) off an observation, and `steps` holds the steps each episode's simulator took. Every batch
    holds every env of the vector env, so that its shape never changes: an ended episode's env is planned on its
    last observation, and not executed. Those rows are no plans: a live episode's plan at step t sees steps
    (t - 1, t) (or (0, 0) at the start) with t below the steps it took, an ended one's (T, T) with T its last step
    (or a failed reset's observation, before any step)."""
    plans = sampler.histories[:-5]
    for probe in sampler.histories[-5:]:  # the first env's last history, once per timed sample
        assert probe.shape[0] == 1, probe.shape
    assert len({batch.shape[0] for batch in plans}) == 1, [b.shape for b in plans]  # one batch shape throughout
    by_episode = {}
    for batch in plans:
        seen = set()  # the envs beyond a short last round's episodes are planned on a copy of its last episode's row
        for history in batch.numpy():
            (episode, first), (same, second) = (episode_and_step(obs) for obs in history)
            assert same == episode, history
            if 0 <= second < steps.get(episode, 0) and not first == second > 0 and episode not in seen:
                by_episode.setdefault(episode, []).append((first, second))
            seen.add(episode)
    return by_episode


def assert_one_error(result: dict, seed: int, message: str):
    """The errored episode is kept by its seed with the first line of its exception, as describe() writes it."""
    assert result["errors"] == {str(seed): message}, result["errors"]


# robomimic. Episode i (seed eval_seed + i) observes [20 + t, i, 0, 1] after t steps and is solved at the steps in
# ROBOMIMIC_SOLVED[i]: the first of them is a success, where RobosuiteEnv terminates and the episode ends.
ROBOMIMIC_SOLVED = {0: {7, 8, 9}, 1: set(), 2: {3}}  # success at step 7; never (runs to the limit); at step 3
# What the sampler returns, in the policy's action space. DiffusionBC executes its 7 delta dims as they are; the
# others an absolute action with a 6D rotation: position (0.1, -0.2, 0.3), the first two columns of a rotation by 90
# degrees about z, gripper -1, which reaches the env as the axis-angle (0, 0, pi/2).
ROBOMIMIC_FILL = {"absolute": [0.1, -0.2, 0.3, 0, 1, 0, -1, 0, 0, -1], "delta": [0.1, -0.2, 0.3, 0.01, 0.02, 0.03, -1]}
ROBOMIMIC_ENV_ACTION = {"absolute": [0.1, -0.2, 0.3, 0, 0, np.pi / 2, -1], "delta": ROBOMIMIC_FILL["delta"]}


def robomimic_evaluation(name: str, monkeypatch, log_dir, **errors) -> tuple:
    """evaluate() of a robomimic script on 3 scripted episodes, 2 envs, 20 steps at most: (result, plans by
    episode, the steps each episode's simulator took, action_steps, the sampler). Every env that was stepped got the
    sampled action, converted, on the controller of the script's action space."""
    script = load_script(name)
    monkeypatch.setattr(script, "RobosuiteEnv", ScriptedRobosuite)
    controller = "delta" if name == "diffusion_bc_robomimic" else "absolute"
    args = script.Args(env_id="lift-ph", eval_episodes=3, num_envs=2, max_episode_steps=20, eval_seed=100_000)
    sampler = RecordingSampler(fill=ROBOMIMIC_FILL[controller])
    env_args = {"base": 100_000, "log": str(log_dir), "solved": ROBOMIMIC_SOLVED, **errors}
    result = script.evaluate(torch.nn.Linear(1, 1), identity_normalizer(script, 4, len(ROBOMIMIC_FILL[controller])),
                             sampler, env_args, args, torch.device("cpu"))
    assert result["seeds"] == [100_000, 100_001, 100_002]
    logs = read_logs(log_dir, 100_000)
    for log in logs.values():
        assert log["controller"] == controller
        np.testing.assert_allclose(log["action"], ROBOMIMIC_ENV_ACTION[controller], atol=1e-6)
    steps = {i: log["steps"] for i, log in logs.items()}
    plans = plans_by_episode(sampler, lambda obs: (int(obs[1]), int(obs[0]) - 20), steps)
    assert_rounds_planned_until_their_last_episode_ends(sampler, steps, args)
    return result, plans, steps, args.action_steps, sampler


@pytest.mark.parametrize("name", ROBOMIMIC)
def test_robomimic_success_at_any_step_ends_the_episode(name, monkeypatch, tmp_path):
    result, plans, steps, action_steps, sampler = robomimic_evaluation(name, monkeypatch, tmp_path)
    assert result["successes"] == [True, False, True]
    assert result["scores"] == [1.0, 0.0, 1.0] and result["success_rate"] == pytest.approx(2 / 3)
    assert result["score"] == pytest.approx(2 / 3) and result["errors"] == {}
    # the simulator stops at the first success, or at the step limit: an ended episode is not stepped while the
    # other episode of its round goes on (episode 2 plays its round alone on env 0; env 1 waits, ended)
    assert steps == {0: 7, 1: 20, 2: 3}
    assert result["final_obs"] == [[27, 0, 0, 1], [40, 1, 0, 1], [23, 2, 0, 1]]
    np.testing.assert_array_equal(sampler.histories[0].numpy(), [[[20, i, 0, 1]] * 2 for i in range(2)])
    assert plans == {i: expected_plans(steps[i], action_steps) for i in range(3)}


@pytest.mark.parametrize("name", ROBOMIMIC)
@pytest.mark.parametrize("where", ["step", "reset"])
def test_robomimic_simulator_error_ends_only_its_episode(name, where, monkeypatch, tmp_path):
    """The issue's acceptance test: episode 0, which would succeed at step 7, raises in its step 5 (or in its reset).
    It ends there as a failure, with its error kept by its seed; episode 1, beside it in the round, and episode 2,
    which its env plays next, go on as in test_robomimic_success_at_any_step_ends_the_episode."""
    error = {"raise_at_step": {0: 5}} if where == "step" else {"raise_in_reset": [0]}
    result, plans, steps, action_steps, _ = robomimic_evaluation(name, monkeypatch, tmp_path, **error)
    assert result["successes"] == [False, False, True]
    assert result["scores"] == [0.0, 0.0, 1.0] and result["success_rate"] == pytest.approx(1 / 3)
    assert result["score"] == pytest.approx(1 / 3)
    if where == "step":
        assert_one_error(result, 100_000, "RuntimeError: scripted simulator error at step 5")
        assert steps == {0: 5, 1: 20, 2: 3}  # not stepped after its error
        first_final = [24, 0, 0, 1]  # its last good observation, after 4 steps
    else:
        assert_one_error(result, 100_000, "RuntimeError: scripted simulator error in the reset of episode 0")
        assert steps == {1: 20, 2: 3}  # never stepped
        first_final = [0, 0, 0, 0]  # EpisodeGuard's observation of a failed reset
    assert result["final_obs"] == [first_final, [40, 1, 0, 1], [23, 2, 0, 1]]
    # the errored episode is not planned after its error; the others are planned as without it
    assert plans.get(0, []) == expected_plans(steps.get(0, 0), action_steps)
    assert {i: plans[i] for i in (1, 2)} == {1: expected_plans(20, action_steps), 2: expected_plans(3, action_steps)}


# Kitchen. Episode i observes 100 i + t in all 59 dims after t steps and completes the tasks of KITCHEN_EVENTS[i] at
# those steps (the env reports the tasks so far, cumulative and in order). Episode 0 completes the microwave at step
# 3 and the kettle at step 6, and its env then reports the microwave again at step 9 (counted once: 2 tasks). Episode
# 1 completes 6 tasks by step 7 and the 7th at step 9, where it ends. Episode 2 completes nothing in its 30 steps.
ALL_SEVEN = ["microwave", "kettle", "light switch", "slide cabinet", "hinge cabinet", "bottom burner", "top burner"]
KITCHEN_EVENTS = {0: {3: ["microwave"], 6: ["kettle"], 9: ["microwave"]},
                  1: {2: ALL_SEVEN[:3], 5: ALL_SEVEN[3:5], 7: ALL_SEVEN[5:6], 9: ALL_SEVEN[6:]},
                  2: {}}


def kitchen_evaluation(name: str, monkeypatch, log_dir, **errors) -> tuple:
    """evaluate() of a Kitchen script on 3 scripted episodes, 2 envs, 30 steps: (result, plans by episode, the
    steps each episode's simulator took, action_steps, the sampler)."""
    script = load_script(name)
    monkeypatch.setattr(script, "make_eval_env", make_scripted_kitchen)
    args = script.Args(eval_episodes=3, num_envs=2, max_episode_steps=30, eval_seed=100_000)
    sampler = RecordingSampler()
    env_args = {"base": 100_000, "log": str(log_dir), "events": KITCHEN_EVENTS, **errors}
    result = script.evaluate(torch.nn.Linear(1, 1), identity_normalizer(script, 59, 9), sampler, env_args, args,
                             torch.device("cpu"))
    assert result["seeds"] == [100_000, 100_001, 100_002]
    steps = {i: log["steps"] for i, log in read_logs(log_dir, 100_000).items()}
    plans = plans_by_episode(sampler, lambda obs: (int(obs[0]) // 100, int(obs[0]) % 100), steps)
    assert_rounds_planned_until_their_last_episode_ends(sampler, steps, args)
    return result, plans, steps, args.action_steps, sampler


def assert_kitchen_metrics(result: dict, tasks: list):
    """p_i, the paper's score, scores, successes and tasks / 7 of these per-episode task lists, written out."""
    counts = [len(t) for t in tasks]
    assert result["tasks"] == tasks
    expected_p = [np.mean([c >= i for c in counts]) for i in range(1, 8)]
    assert [result[f"p{i}"] for i in range(1, 8)] == pytest.approx(expected_p)
    assert result["score"] == pytest.approx(sum(expected_p[:4]) / 4)  # the paper's (p1+p2+p3+p4)/4
    assert result["scores"] == pytest.approx([min(c, 4) / 4 for c in counts])
    assert result["successes"] == [c >= 4 for c in counts]
    assert result["success_rate"] == pytest.approx(expected_p[3])
    assert result["tasks_over_7"] == pytest.approx(np.mean(counts) / 7)  # Diffusion Policy's: mean of tasks / 7


@pytest.mark.parametrize("name", KITCHEN)
def test_kitchen_p_i_score_and_end_at_all_seven_tasks(name, monkeypatch, tmp_path):
    result, plans, steps, action_steps, sampler = kitchen_evaluation(name, monkeypatch, tmp_path)
    assert result["tasks"] == [["microwave", "kettle"], ALL_SEVEN, []]  # the repeated microwave counted once
    # distinct tasks per episode: 2, 7, 0 -> p1 = p2 = 2/3, p3 .. p7 = 1/3, written out by hand
    assert [result[f"p{i}"] for i in range(1, 8)] == pytest.approx([2 / 3, 2 / 3] + [1 / 3] * 5)
    assert result["score"] == pytest.approx((2 / 3 + 2 / 3 + 1 / 3 + 1 / 3) / 4)
    assert result["scores"] == pytest.approx([0.5, 1.0, 0.0])  # min(tasks, 4) / 4
    assert result["successes"] == [False, True, False] and result["success_rate"] == pytest.approx(1 / 3)
    assert result["tasks_over_7"] == pytest.approx((2 + 7 + 0) / 7 / 3)
    assert result["errors"] == {}
    assert steps == {0: 30, 1: 9, 2: 30}  # all 7 tasks end an episode; otherwise the step limit
    assert result["final_obs"] == [[30] * 59, [109] * 59, [230] * 59]
    np.testing.assert_array_equal(sampler.histories[0].numpy()[:, :, 0], [[0, 0], [100, 100]])
    # and episode 1 is no longer planned once its 7th task is done
    assert plans == {i: expected_plans(steps[i], action_steps) for i in range(3)}


@pytest.mark.parametrize("name", KITCHEN)
@pytest.mark.parametrize("where", ["step", "reset"])
def test_kitchen_simulator_error_ends_only_its_episode(name, where, monkeypatch, tmp_path):
    """The issue's acceptance test: episode 1, which would complete all 7 tasks by step 9, raises in its step 4 (or
    in its reset). It ends there with the tasks it had (3 or none, not a success), with its error kept by its seed;
    its env is not stepped again (the short last round leaves it ended); episodes 0 and 2 go on as in
    test_kitchen_p_i_score_and_end_at_all_seven_tasks."""
    error = {"raise_at_step": {1: 4}} if where == "step" else {"raise_in_reset": [1]}
    result, plans, steps, action_steps, _ = kitchen_evaluation(name, monkeypatch, tmp_path, **error)
    if where == "step":
        assert_one_error(result, 100_001, "RuntimeError: scripted simulator error at step 4")
        assert_kitchen_metrics(result, [["microwave", "kettle"], ALL_SEVEN[:3], []])
        assert result["scores"] == [0.5, 0.75, 0.0] and result["success_rate"] == 0.0
        assert steps == {0: 30, 1: 4, 2: 30}
        second_final = [103] * 59  # its last good observation, after 3 steps
    else:
        assert_one_error(result, 100_001, "RuntimeError: scripted simulator error in the reset of episode 1")
        assert_kitchen_metrics(result, [["microwave", "kettle"], [], []])
        assert result["scores"] == [0.5, 0.0, 0.0] and result["success_rate"] == 0.0
        assert steps == {0: 30, 2: 30}
        second_final = [0] * 59  # EpisodeGuard's observation of a failed reset
    assert result["final_obs"] == [[30] * 59, second_final, [230] * 59]
    assert plans.get(1, []) == expected_plans(steps.get(1, 0), action_steps)
    assert {i: plans[i] for i in (0, 2)} == {0: expected_plans(30, action_steps), 2: expected_plans(30, action_steps)}
