"""bc_rnn.py, robomimic's BC_RNN_GMM on Push-T: the GMM head and its likelihood against torch.distributions, the
parameter count of robomimic's config, the low-noise evaluation, the training windows, the LSTM state's reset
schedule and its rows per env in the real evaluate() (a scripted Push-T env in place of gym-pusht, as in
test_metrics.py), a learning test, and a tiny run resumed bit for bit."""
import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.distributions as D
import torch.nn.functional as F

from conftest import REPO, TINY, assert_clean_error, assert_same_pusht_scores, load_script, only_run_dir, run_inline

SCRIPT = "bc_rnn"
NET_TINY = ["--rnn-hidden-dim", "16"]  # two layers, as the default, at 16 units


@pytest.fixture(scope="module")
def bc_rnn():
    return load_script(SCRIPT)


def tensorboard_scalars(run_dir, tag: str) -> list:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


# --------------------------------------------------------------------------------------------- network and loss
def test_gmm_log_prob_matches_torch_distributions(bc_rnn):
    """The script's hand-written mixture likelihood, and the network's head, against robomimic's construction:
    MixtureSameFamily(Categorical(logits), Independent(Normal(tanh(mean), softplus(scale) + 1e-4), 1))."""
    g = torch.Generator().manual_seed(0)
    B, T, K, Da = 3, 4, 5, 2
    means = torch.rand(B, T, K, Da, generator=g) * 2 - 1
    scales = torch.rand(B, T, K, Da, generator=g) * 0.5 + 1e-3
    logits = torch.randn(B, T, K, generator=g) * 2
    actions = torch.rand(B, T, Da, generator=g) * 2 - 1
    dist = D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(means, scales), 1))
    torch.testing.assert_close(bc_rnn.gmm_log_prob(means, scales, logits, actions), dist.log_prob(actions))
    # a sharp mode right on the action: the likelihood is large, the loss negative (robomimic#296)
    sharp = torch.full_like(scales, 1e-4)
    on_mode = means[:, :, 0]
    assert (-bc_rnn.gmm_log_prob(means, sharp, logits, on_mode) < -10).all()

    torch.manual_seed(0)
    model = bc_rnn.BCRNN(20, Da, hidden_dim=16, num_layers=2, num_modes=K).train()
    obs = torch.randn(B, T, 20, generator=g)
    (m, s, lg), (h, c) = model(obs)
    assert m.shape == s.shape == (B, T, K, Da) and lg.shape == (B, T, K) and h.shape == c.shape == (2, B, 16)
    out, _ = model.lstm(obs)  # the top layer's output, read by all three heads
    raw_mean = model.mean(out).reshape(B, T, K, Da)
    raw_scale = model.scale(out).reshape(B, T, K, Da)
    expected = D.MixtureSameFamily(D.Categorical(logits=model.logits(out)),
                                   D.Independent(D.Normal(torch.tanh(raw_mean), F.softplus(raw_scale) + 1e-4), 1))
    torch.testing.assert_close(bc_rnn.gmm_log_prob(m, s, lg, actions), expected.log_prob(actions))
    # the training loss is the mean over batch x time
    torch.testing.assert_close(-bc_rnn.gmm_log_prob(m, s, lg, actions).mean(), -expected.log_prob(actions).mean())


def test_parameter_count_is_robomimics_1968425(bc_rnn):
    """Push-T: Do = 20 (keypoints), Da = 2. An LSTM layer with input i and hidden h has 4 gates, each with weights
    from the input (h x i) and from the state (h x h) and two biases (b_ih, b_hh: 2h), so 4 (i h + h h + 2 h)."""
    obs_dim, action_dim, h, modes = 20, 2, 400, 5
    layer1 = 4 * (obs_dim * h + h * h + 2 * h)  # 4 (8,000 + 160,000 + 800) = 675,200
    layer2 = 4 * (h * h + h * h + 2 * h)  # 4 (160,000 + 160,000 + 800) = 1,283,200
    mean_head = h * modes * action_dim + modes * action_dim  # Linear(400, 10): 4,010
    scale_head = h * modes * action_dim + modes * action_dim  # 4,010
    logits_head = h * modes + modes  # Linear(400, 5): 2,005
    assert layer1 + layer2 + mean_head + scale_head + logits_head == 1_968_425
    model = bc_rnn.build_model(bc_rnn.Args(), obs_dim, action_dim)
    assert sum(p.numel() for p in model.parameters()) == 1_968_425


def test_low_noise_eval_and_sampling_from_the_eval_generator(bc_rnn):
    """In eval mode every std is exactly 1e-4 (robomimic's low_noise_eval); in train mode softplus + 1e-4. A sample
    is a mode drawn with the logits' probabilities, then that mode's mean within a few 1e-4, both drawn from the
    generator given: the same seed draws the same actions."""
    torch.manual_seed(0)
    model = bc_rnn.BCRNN(6, 2, hidden_dim=8, num_layers=1, num_modes=3)
    obs = torch.randn(4, 5, 6)
    (_, train_scales, _), _ = model.train()(obs)
    assert (train_scales > 1e-4).all()
    (means, scales, logits), _ = model.eval()(obs)
    assert torch.equal(scales, torch.full_like(scales, 1e-4))

    n = 4000
    means = torch.tensor([[-0.5, 0.5], [0.2, 0.1], [0.9, -0.9]]).expand(n, 3, 2)
    scales = torch.full_like(means, 1e-4)
    logits = torch.log(torch.tensor([0.7, 0.0, 0.3])).expand(n, 3)  # mode 1 never
    actions = bc_rnn.sample_gmm(means, scales, logits, torch.Generator().manual_seed(1))
    distance = (actions[:, None, :] - means).abs().amax(-1)  # (n, 3)
    mode = distance.argmin(-1)
    assert (distance.min(-1).values < 6e-4).all() and (distance.min(-1).values > 0).any()
    assert (mode == 1).sum() == 0 and abs((mode == 0).float().mean().item() - 0.7) < 0.03
    assert torch.equal(actions, bc_rnn.sample_gmm(means, scales, logits, torch.Generator().manual_seed(1)))
    assert not torch.equal(actions, bc_rnn.sample_gmm(means, scales, logits, torch.Generator().manual_seed(2)))


def test_training_windows_start_at_every_frame_and_repeat_the_last(bc_rnn):
    """robomimic's sequences: seq_length frames from every frame of an episode, past the end the last frame again;
    never the frame before an episode's start."""
    args = bc_rnn.Args(seq_length=4)
    ends = np.array([3, 8])  # episodes of 3 and 5 frames
    windows = bc_rnn.training_windows(ends, np.arange(2), args)
    assert windows.tolist() == [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2],
                                [3, 4, 5, 6], [4, 5, 6, 7], [5, 6, 7, 7], [6, 7, 7, 7], [7, 7, 7, 7]]
    obs_all, action_all = torch.arange(8.0)[:, None] * 10, torch.arange(8.0)[:, None]
    obs, actions = bc_rnn.window_tensors(torch.as_tensor(windows[:2]), obs_all, action_all)
    assert obs.shape == (2, 4, 1) and actions.shape == (2, 4, 1)
    assert obs[1, :, 0].tolist() == [10, 20, 20, 20] and actions[1, :, 0].tolist() == [1, 2, 2, 2]


# ------------------------------------------------------------------------------------------------- evaluation
# Episode scenario s starts from state [s, 0, 0, 0, 0] and observes [t / 10, s / 10, 0.3, 0.4, 0.5] after t steps;
# its reward at step t is t / 100, and it terminates (a success) at TERMINATE[s] or truncates at TRUNCATE[s].
TERMINATE = {0: 3, 1: None, 2: None}
TRUNCATE = {0: None, 1: 9, 2: None}


class ScriptedPushT(gym.Env):
    observation_space = gym.spaces.Box(-1e6, 1e6, (5,), np.float64)
    action_space = gym.spaces.Box(-1e6, 1e6, (2,), np.float64)
    metadata = {"render_modes": ["rgb_array"]}
    episodes = []  # [scenario, steps taken] of every episode started from a state

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.scenario = 0, None
        if options and "reset_to_state" in options:
            self.scenario = int(options["reset_to_state"][0])
            self.record = [self.scenario, 0]
            ScriptedPushT.episodes.append(self.record)
        return self._obs(), {}

    def _obs(self):
        return np.array([self.t / 10, -1 if self.scenario is None else self.scenario / 10, 0.3, 0.4, 0.5])

    def step(self, action):
        assert np.shape(action) == (2,)
        self.t += 1
        if self.scenario is None:  # an env reset by the vector env's autoreset: scores a full 1.0 if counted
            return self._obs(), 1.0, True, False, {}
        self.record[1] = self.t
        return (self._obs(), self.t / 100, self.t == TERMINATE[self.scenario], self.t == TRUNCATE[self.scenario],
                {})

    def render(self):
        return np.zeros((4, 4, 3), dtype=np.uint8)


def recording_evaluation(bc_rnn, monkeypatch, rnn_reset_every: int, episodes: int, num_envs: int,
                         max_episode_steps: int):
    """Run the real evaluate() with a tiny BCRNN that records, at every call, the observations and the (h, c) it is
    given and the (h, c) it returns, on the scripted env, with identity normalizers."""
    monkeypatch.setattr(bc_rnn, "make_env", lambda max_steps: (lambda: ScriptedPushT()))
    ScriptedPushT.episodes = []
    calls = []

    class Recording(bc_rnn.BCRNN):
        def forward(self, obs, state=None):
            out = super().forward(obs, state)
            calls.append({"obs": obs.clone(), "given": tuple(s.clone() for s in state),
                          "returned": tuple(s.clone() for s in out[1])})
            return out

    torch.manual_seed(0)
    model = Recording(5, 2, hidden_dim=8, num_layers=2, num_modes=3)
    args = bc_rnn.Args(obs_type="state", eval_episodes=episodes, num_envs=num_envs,
                       max_episode_steps=max_episode_steps, rnn_reset_every=rnn_reset_every, rnn_hidden_dim=8,
                       rnn_num_layers=2, num_modes=3)
    normalizer = {key: bc_rnn.Normalizer(-torch.ones(dim), torch.ones(dim)) for key, dim in (("obs", 5), ("action", 2))}
    states = np.array([[s, 0, 0, 0, 0] for s in range(episodes)], dtype=np.float64)
    result = bc_rnn.evaluate(model, normalizer, args, torch.device("cpu"), states=states)
    return model, calls, result


@pytest.mark.parametrize("rnn_reset_every", [4, 1, 0])
def test_hidden_state_is_zeroed_exactly_every_rnn_reset_every_steps(bc_rnn, monkeypatch, rnn_reset_every):
    """One episode of 11 steps (scenario 2 runs to the limit): the state given at step t is zeros when t is a
    multiple of rnn_reset_every (only t = 0 when 0), and otherwise exactly the state the LSTM returned at step t - 1."""
    _, calls, result = recording_evaluation(bc_rnn, monkeypatch, rnn_reset_every, episodes=3, num_envs=3,
                                            max_episode_steps=11)
    rollout = calls[:-5]  # then five batch-1 steps time the latency
    assert len(rollout) == 11 and all(c["obs"].shape == (3, 1, 5) for c in rollout)
    assert all(c["obs"].shape == (1, 1, 5) for c in calls[-5:])
    for t, call in enumerate(rollout):
        reset = t == 0 or rnn_reset_every > 0 and t % rnn_reset_every == 0
        for given, returned_before in zip(call["given"], rollout[t - 1]["returned"]):
            if reset:
                assert torch.count_nonzero(given) == 0, t
            else:
                assert torch.count_nonzero(given) > 0 and torch.equal(given, returned_before), t
    assert result["rnn_reset_every"] == rnn_reset_every
    assert result["inference_ms_batch"] > 0 and result["inference_ms_batch1"] > 0


def test_hidden_state_per_env_across_a_round_whose_episodes_end_at_different_steps(bc_rnn, monkeypatch):
    """3 episodes on 2 envs, so 2 rounds: episode 0 succeeds at step 3 (its env is then autoreset by the vector
    env, and keeps being stepped and planned on, unscored), episode 1 truncates at step 9, which ends round 1;
    round 2 runs episode 2 to the 11-step limit beside a padding env. Every row of (h, c) is its own env's: the
    state given to env i at step t is what the LSTM alone makes of env i's observations since the last reset (at
    a multiple of 4, and at the start of each round)."""
    model, calls, result = recording_evaluation(bc_rnn, monkeypatch, 4, episodes=3, num_envs=2,
                                                max_episode_steps=11)
    assert sorted(map(tuple, ScriptedPushT.episodes)) == [(0, 3), (1, 9), (2, 11)]
    assert result["scores"] == pytest.approx([0.03, 0.09, 0.11])  # not the autoreset env's 1.0
    assert result["successes"] == [True, False, False]
    rollout = calls[:-5]
    assert len(rollout) == 9 + 11 and all(c["obs"].shape == (2, 1, 5) for c in rollout)
    rounds = [rollout[:9], rollout[9:]]
    # the observations of each episode reach the network in its own row, step by step
    assert [c["obs"][0, 0, 0].item() for c in rounds[0][:4]] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert [c["obs"][1, 0, :2].tolist() for c in rounds[0][:2]] == [pytest.approx([0.0, 0.1]),
                                                                     pytest.approx([0.1, 0.1])]
    assert [c["obs"][0, 0, 1].item() for c in rounds[1]] == pytest.approx([0.2] * 11)
    with torch.no_grad():
        for calls_of_round in rounds:
            for t, call in enumerate(calls_of_round):
                for env in range(2):
                    since = t - t % 4  # the last reset
                    if t % 4 == 0:
                        expected = (torch.zeros(2, 1, 8), torch.zeros(2, 1, 8))
                    else:  # the LSTM on this env's observations alone, from zeros, at batch 1
                        seen = torch.cat([c["obs"][env:env + 1] for c in calls_of_round[since:t]], dim=1)
                        _, expected = model.lstm(seen)
                    for given, want in zip(call["given"], expected):
                        torch.testing.assert_close(given[:, env:env + 1], want, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------------- learning
def test_network_learns_a_bimodal_policy_with_memory(bc_rnn):
    """A tiny BCRNN fits, by its GMM likelihood, actions that need both of its parts: a_t[0] = 0.6 sin(2 o_t[0])
    (the current observation), and a_t[1] = ±0.4 + 0.4 o_{t-1}[1], a fair coin for the sign (two modes) and the
    previous observation for the offset (the LSTM's memory). In eval mode (stds 1e-4) a sampled a_t[1] lands near
    one of the two branches, half the time each: one Gaussian would sit between them, 0.4 from both, and a policy
    without memory would be about 0.2 off."""
    obs_dim, steps = 4, 10

    def task(n: int, generator):
        obs = torch.rand(n, steps, obs_dim, generator=generator) * 2 - 1
        previous = torch.cat([torch.zeros(n, 1, obs_dim), obs[:, :-1]], dim=1)
        sign = torch.randint(0, 2, (n, steps), generator=generator).float() * 2 - 1
        actions = torch.stack([0.6 * torch.sin(2 * obs[..., 0]), 0.4 * sign + 0.4 * previous[..., 1]], dim=-1)
        return obs, actions, previous

    torch.manual_seed(0)
    model = bc_rnn.BCRNN(obs_dim, 2, hidden_dim=32, num_layers=2, num_modes=5)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(0)
    held_obs, held_actions, held_previous = task(256, torch.Generator().manual_seed(1))

    def held_out_nll():
        with torch.no_grad():
            return -bc_rnn.gmm_log_prob(*model(held_obs)[0], held_actions).mean().item()

    start = held_out_nll()
    for _ in range(400):
        obs, actions, _ = task(64, generator)
        loss = -bc_rnn.gmm_log_prob(*model(obs)[0], actions).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    end = held_out_nll()
    assert start > 0 and end < -2.5, (start, end)  # negative: sharper than unit Gaussians
    model.eval()
    with torch.no_grad():
        (means, scales, logits), _ = model(held_obs)
        sampled = bc_rnn.sample_gmm(means.flatten(0, 1), scales.flatten(0, 1), logits.flatten(0, 1),
                                    torch.Generator().manual_seed(3)).view(256, steps, 2)
    assert (sampled[..., 0] - held_actions[..., 0]).abs().mean() < 0.1
    branches = torch.stack([0.4 + 0.4 * held_previous[..., 1], -0.4 + 0.4 * held_previous[..., 1]], dim=-1)
    distance = (sampled[..., 1:] - branches).abs()  # (256, steps, 2)
    assert distance.min(-1).values.mean() < 0.1
    assert 0.35 < (distance.argmin(-1) == 0).float().mean() < 0.65


# ------------------------------------------------------------------------------------------------------- runs
def test_tiny_run_then_resume_is_bit_identical(pusht_zarr, tmp_path):
    """A 4-step run with tiny flags, evaluated and checkpointed at steps 2 and 4, then resumed from its step-2
    checkpoint in its own folder: the same weights, Adam state, generator, losses and scores as the run left
    alone. The checkpoint holds what a resume needs and no EMA; a resume with other architecture flags, and a bad
    flag, stop in one line."""
    flags = TINY + NET_TINY + ["--dataset-path", pusht_zarr, "--seed", "3", "--save-model", "--keep-checkpoints"]
    proc = run_inline(SCRIPT, flags, cwd=tmp_path, tiny=False)
    assert proc.returncode == 0, proc.stderr
    assert "BCRNN: " in proc.stdout and "summary: LAST score=" in proc.stdout
    run_dir = only_run_dir(tmp_path)
    assert run_dir.name.startswith("pusht__bc_rnn__3__")
    final = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert sorted(final) == ["args", "dataset", "model", "normalizer", "num_parameters", "optimizer", "rng",
                             "script", "step", "train_seconds"]
    assert final["step"] == 4 and final["script"] == "bc_rnn.py"
    report = json.loads((run_dir / "eval.json").read_text())
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    assert report["run"]["amp"] == "none" and report["run"]["compile"] is False
    for evaluation in report["evaluations"]:
        assert evaluation["seeds"] == [100000, 100001] and evaluation["rnn_reset_every"] == 10
        assert evaluation["inference_ms_batch"] > 0 and evaluation["inference_ms_batch1"] > 0
    assert report["summary"]["last_step"] == 4
    losses = tensorboard_scalars(run_dir, "losses/loss")
    assert [n for n, _ in losses] == [1, 2, 3, 4]
    assert tensorboard_scalars(run_dir, "charts/learning_rate") == [(n, pytest.approx(1e-4)) for n in range(1, 5)]

    middle = tmp_path / "interrupted_at_2.pt"
    shutil.copyfile(run_dir / "checkpoint_2.pt", middle)
    resumed = run_inline(SCRIPT, flags + ["--resume", middle], cwd=tmp_path, tiny=False)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed {middle} at step 2" in resumed.stdout and only_run_dir(tmp_path) == run_dir
    again = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert again["step"] == 4
    assert again["model"].keys() == final["model"].keys()
    assert all(torch.equal(again["model"][k], v) for k, v in final["model"].items())
    assert torch.equal(again["rng"]["generator"], final["rng"]["generator"])
    for key, state in final["optimizer"]["state"].items():
        assert all(torch.equal(value, again["optimizer"]["state"][key][name]) for name, value in state.items())
    after = dict(tensorboard_scalars(run_dir, "losses/loss"))  # the resumed run's values come last
    assert [after[n] for n in (3, 4)] == [dict(losses)[n] for n in (3, 4)]
    evaluations = json.loads((run_dir / "eval.json").read_text())["evaluations"]
    assert [e["step"] for e in evaluations] == [2, 4]
    for mine, theirs in zip(report["evaluations"], evaluations, strict=True):
        assert_same_pusht_scores(theirs["scores"], mine["scores"])
        assert theirs["successes"] == mine["successes"]

    other = run_inline(SCRIPT, flags + ["--rnn-hidden-dim", "8", "--resume", middle], cwd=tmp_path, tiny=False)
    assert_clean_error(other, "different architecture", "--rnn-hidden-dim 16 (you passed 8)")
    bad = run_inline(SCRIPT, flags + ["--rnn-reset-every", "-1"], cwd=tmp_path, tiny=False)
    assert_clean_error(bad, "--rnn-reset-every must be 0")
    assert len(list((tmp_path / "runs").iterdir())) == 1
    # benchmarks/evaluate_checkpoint.py evaluates the trained weights (there is no EMA), from a folder with no dataset
    # in reach, as the run's own last evaluation did
    elsewhere = tmp_path / "no_data"
    elsewhere.mkdir()
    evaluated = run_inline("evaluate_checkpoint", [run_dir / "checkpoint.pt", "--dataset-path", "/nonexistent.zarr"],
                           cwd=elsewhere, tiny=False, script_dir=REPO / "benchmarks")
    assert evaluated.returncode == 0, evaluated.stderr
    [evaluation] = json.loads((only_run_dir(elsewhere) / "eval.json").read_text())["evaluations"]
    assert evaluation["step"] == 4 and evaluation["seeds"] == evaluations[-1]["seeds"]
    assert_same_pusht_scores(evaluation["scores"], evaluations[-1]["scores"])
