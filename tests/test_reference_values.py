"""Behaviour pinned against independent references: hard-coded values, hand-built episodes, a fake env that records
what it is given, and hand-written re-derivations of the paper's equations. The twin test (test_twins.py) makes
these checks hold for every copy of the same code in the other scripts."""
import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import REPO, load_script


@pytest.fixture(scope="module")
def scripts():
    return {name: load_script(name) for name in ("dit1dlnet_pusht", "diffusion_policy_unet", "diffusion_bc")}


@pytest.fixture(scope="module")
def protocols():
    return load_script("pusht_protocols", REPO / "benchmarks" / "pusht_protocols.py")


# -------------------------------------------------------------------------------------------- diffusion schedule
# squaredcos_cap_v2 betas, computed with numpy (alpha_bar on a linspace grid) outside the scripts and pinned here.
BETAS_K5 = [0.10129407940049107, 0.27954384598403004, 0.4736353534494313, 0.7240523691082572, 0.999]
BETAS_K50 = {0: 0.0017475135338653747, 1: 0.003688954726538851, 24: 0.05935366429225686, 48: 0.7497570035157484,
             49: 0.999}


def test_cosine_betas_are_the_reference_values(pusht):
    np.testing.assert_allclose(pusht.cosine_betas(5).numpy(), BETAS_K5, rtol=0, atol=1e-12)
    betas = pusht.cosine_betas(50).numpy()
    for k, value in BETAS_K50.items():
        assert betas[k] == pytest.approx(value, abs=1e-12), k
    ddpm = pusht.DDPM(5, "cpu")
    assert ddpm.alpha_bars[0].item() == pytest.approx(0.8987059205995089, abs=1e-7)
    assert ddpm.alpha_bars[-1].item() == pytest.approx(9.404561267665385e-05, rel=1e-5)


def test_reverse_step_is_the_ddpm_posterior_of_the_clipped_x0(pusht):
    """DDPM.step against the posterior written out in float64 from the pinned betas (Ho et al. eqs. 6-7), for an
    epsilon whose x0 estimate lies partly outside [-1, 1], so the clip to [-1, 1] matters."""
    ddpm = pusht.DDPM(5, "cpu")
    betas = np.array(BETAS_K5)
    alpha_bars = np.cumprod(1 - betas)
    gen = torch.Generator().manual_seed(0)
    x_k, z, target = (torch.randn(3, 16, 2, generator=gen) for _ in range(3))
    for k in (4, 3, 1, 0):
        ab, ab_prev = alpha_bars[k], (alpha_bars[k - 1] if k > 0 else 1.0)
        # the epsilon whose x0 estimate is `target` (standard normal: partly outside [-1, 1])
        eps = ((x_k.double() - math.sqrt(ab) * target.double()) / math.sqrt(1 - ab)).float()
        x0 = np.clip((x_k.double().numpy() - math.sqrt(1 - ab) * eps.double().numpy()) / math.sqrt(ab), -1, 1)
        assert (np.abs(x0) == 1).any() and (np.abs(x0) < 1).any()  # some entries clipped, some not
        mean = (math.sqrt(ab_prev) * betas[k] / (1 - ab)) * x0 + (math.sqrt(1 - betas[k]) * (1 - ab_prev) / (1 - ab)) \
            * x_k.double().numpy()
        sigma = math.sqrt(betas[k] * (1 - ab_prev) / (1 - ab))
        expected = mean + (sigma * z.double().numpy() if k > 0 else 0.0)
        np.testing.assert_allclose(ddpm.step(eps, k, x_k, z).double().numpy(), expected, atol=2e-5, rtol=1e-5)


def test_sampler_visits_every_step_once_in_order_with_fresh_noise(scripts):
    """sample() calls the network at k = K-1 .. 0 (DiffusionBC: then its Diffusion-X passes at k = 0), each call on
    the previous step's output."""
    for name, script in scripts.items():
        ddpm, seen = script.DDPM(5, "cpu"), []

        def network(x, k, obs):
            seen.append((k.tolist(), x.clone()))
            return torch.zeros_like(x)
        extra = {"extra_steps": 2} if name == "diffusion_bc" else {}
        out = ddpm.sample(network, torch.zeros(2, 2, 20), 4, 2, torch.Generator().manual_seed(0), **extra)
        expected_k = [4, 3, 2, 1, 0] + ([0, 0] if extra else [])
        assert [k for k, _ in seen] == [[k, k] for k in expected_k], name
        for (_, before), (_, after) in zip(seen, seen[1:] + [(None, out)]):
            assert not torch.equal(before, after)  # each pass moves x


# ----------------------------------------------------------------------------------------------------- data
def test_training_windows_pad_obs_steps_minus_1_before_and_action_steps_minus_1_after(scripts):
    """Hand-built episodes of 3 and 5 frames (frames 0-2 and 3-7), obs_steps 2, action_steps 2, horizon 4: every
    window the training loop draws, written out."""
    ends, episodes = np.array([3, 8]), np.arange(2)
    # window starts run from -pad_before to length - horizon + pad_after (Diffusion Policy's SequenceSampler)
    expected = [[0, 0, 1, 2], [0, 1, 2, 2],  # episode 0: starts -1, 0
                [3, 3, 4, 5], [3, 4, 5, 6], [4, 5, 6, 7], [5, 6, 7, 7]]  # episode 1: starts -1 .. 2
    for name in ("dit1dlnet_pusht", "diffusion_policy_unet"):
        script = scripts[name]
        args = script.Args(horizon=4, obs_steps=2, action_steps=2)
        np.testing.assert_array_equal(script.training_windows(ends, episodes, args), expected, err_msg=name)
    # DiffusionBC: a window holds its 2 observations and then its 1 action, starting at the newest observation
    dbc = scripts["diffusion_bc"]
    windows = dbc.training_windows(ends, episodes, dbc.Args(horizon=1, obs_steps=2, action_steps=1))
    np.testing.assert_array_equal(windows, [[0, 0], [0, 1], [1, 2], [3, 3], [3, 4], [4, 5], [5, 6], [6, 7]])


def test_a_batch_holds_the_first_obs_steps_observations_and_the_actions_to_predict(scripts):
    """Frame f's observation is f and its action 100 + f: the tensors the loss sees, written out."""
    obs_all = torch.arange(8.0)[:, None].repeat(1, 3)  # (8, 3)
    action_all = 100 + torch.arange(8.0)[:, None].repeat(1, 2)  # (8, 2)
    frames = torch.tensor([[3, 3, 4, 5], [4, 5, 6, 7]])
    for name in ("dit1dlnet_pusht", "diffusion_policy_unet"):
        obs, actions = scripts[name].window_tensors(frames, obs_all, action_all, scripts[name].Args(horizon=4,
                                                                                                    obs_steps=2))
        assert obs.shape == (2, 2, 3) and actions.shape == (2, 4, 2)
        np.testing.assert_array_equal(obs[..., 0].numpy(), [[3, 3], [4, 5]])
        np.testing.assert_array_equal(actions[..., 0].numpy(), [[103, 103, 104, 105], [104, 105, 106, 107]])
    # DiffusionBC: windows of obs_steps - 1 + horizon frames; its one action is the newest observation's
    dbc = scripts["diffusion_bc"]
    obs, actions = dbc.window_tensors(frames[:, :2], obs_all, action_all, dbc.Args(horizon=1, obs_steps=2))
    np.testing.assert_array_equal(obs[..., 0].numpy(), [[3, 3], [4, 5]])
    np.testing.assert_array_equal(actions[..., 0].numpy(), [[103], [105]])


def test_normalizer_maps_the_range_to_minus_one_one(pusht):
    """Against the min-max formula written out: y = 2 (x - low) / (high - low) - 1, and 0 for a constant dim."""
    x = torch.tensor([[0.0, -3.0, 7.0], [10.0, 1.0, 7.0], [2.5, -1.0, 7.0]])
    norm = pusht.Normalizer.fit(x)
    expected = torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-0.5, 0.0, 0.0]])
    torch.testing.assert_close(norm.normalize(x), expected)
    torch.testing.assert_close(norm.unnormalize(expected), x)
    torch.testing.assert_close(norm.low, torch.tensor([0.0, -3.0, 7.0]))
    torch.testing.assert_close(norm.high, torch.tensor([10.0, 1.0, 7.0]))


# ---------------------------------------------------------------------------------------------------- network
def test_dit_block_is_the_asymmetric_adaln_of_the_paper(pusht):
    """The block against its equations written out with the block's own sublayers: the six (five) modulation
    chunks in the order s1, b1, g1, s2, g2 (, b2), the MLP's input scaled but not shifted, and --film-shift adding
    b2."""
    torch.manual_seed(0)
    d = 16
    x, c = torch.randn(2, 6, d), torch.randn(2, d)
    for film_shift in (False, True):
        block = pusht.DiTBlock(d, 4, film_shift)
        torch.nn.init.normal_(block.modulation[1].weight)  # as after training: non-zero gates and shifts
        torch.nn.init.normal_(block.modulation[1].bias)
        mod = block.modulation[1](torch.nn.functional.silu(c))[:, None, :]
        s1, b1, g1, s2, g2 = (mod[..., i * d:(i + 1) * d] for i in range(5))
        ln = lambda t: torch.nn.functional.layer_norm(t, (d,), eps=1e-6)  # noqa: E731
        h = ln(x) * (1 + s1) + b1
        y = x + g1 * block.attn(h, h, h, need_weights=False)[0]
        h = ln(y) * (1 + s2) + (mod[..., 5 * d:] if film_shift else 0)
        expected = y + g2 * block.mlp(h)
        torch.testing.assert_close(block(x, c), expected)


def test_triple_residual_is_added_once_after_each_stage(pusht):
    """Eqs. 14-16 with two ChiResidualBlocks per stage: H_i = Block_i2(Block_i1(H_{i-1})) + E_w(A^k), the action
    residual after the whole stage, not after each block; --residual single only after the last stage."""
    torch.manual_seed(0)
    for residual in ("triple", "single"):
        net = pusht.DiT1dLnet(20, 2, 16, 2, d_model=64, n_heads=4, n_dit_blocks=1, n_res_blocks=2, n_groups=4,
                              residual=residual)
        for p in net.parameters():  # random weights everywhere, gates included, so every path carries signal
            torch.nn.init.normal_(p, std=0.2)
        a, k, obs = torch.randn(3, 16, 2), torch.tensor([0, 1, 2]), torch.randn(3, 2, 20)
        c = net.obs_mlp(obs.flatten(1)) + net.step_mlp(k)
        h = net.blocks[0](net.action_in(a) + net.pos_emb, c).transpose(1, 2)
        for stage, width in zip(net.stages, (8, 16, 32)):
            h = stage[1](stage[0](h, c), c)
            if residual == "triple" or width == 32:
                h = h + net.action_residuals[str(width)](a.transpose(1, 2))
        torch.testing.assert_close(net(a, k, obs), net.out(h).transpose(1, 2))


# ------------------------------------------------------------------------------------------ Push-T test states
# Diffusion Policy's PushTEnv.reset for seeds 100000-100002: np.random.RandomState(seed), agent x, y =
# randint(50, 450), block x, y = randint(100, 400), angle = randn() * 2 pi - pi (computed once and pinned).
DP_STATES = [[235, 124, 335, 128, -0.9049274284249247], [365, 182, 275, 280, -1.0981131397099535],
             [159, 417, 295, 339, -6.114616737632861]]


def test_dp_test_states_are_diffusion_policys(pusht):
    args = pusht.Args(eval_episodes=3)
    np.testing.assert_allclose(pusht.initial_states(args), DP_STATES, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pusht.initial_states(pusht.Args(eval_episodes=3, eval_seed=100001))[0], DP_STATES[1])


def test_single_state_is_cleandiffusers(pusht, protocols):
    """benchmarks/pusht_protocols.py --protocol single. CleanDiffuser: numpy seeded with the training seed, one env
    seed drawn once (seed 0 -> 2732, found by running CleanDiffuser's own env code), the same state in every
    episode."""
    assert protocols.cleandiffuser_env_seed(0) == 2732
    single = protocols.protocol_states(pusht, "single", pusht.Args(eval_episodes=4, seed=0))
    np.testing.assert_allclose(single, [[297, 62, 165, 331, 6.1457477680568715]] * 4, rtol=0, atol=1e-12)
    assert not np.array_equal(protocols.protocol_states(pusht, "single", pusht.Args(eval_episodes=1, seed=1)),
                              single[:1])


@pytest.mark.parametrize("eval_states", ["dp", "gym", "single"])
def test_evaluation_starts_from_the_drawn_state_with_each_protocols_setter(pusht, protocols, eval_states,
                                                                           monkeypatch):
    """The first observation the policy sees. DP's test envs (legacy) set the block's position, then its angle,
    which turns the block about its centre of gravity: the position moves off the drawn one, exactly as in
    gym-pusht's reset_to_state (the scripts' dp states, and pusht_protocols.py's gym states). CleanDiffuser's env
    sets the angle first, so the block sits at the drawn position (pusht_protocols.py's single state). The tool
    evaluates a checkpoint (through evaluate_checkpoint.py): here one holding only the run's args and step, whose
    policy is the recording sampler."""
    args = pusht.Args(obs_type="state", eval_episodes=2, num_envs=2, max_episode_steps=1, seed=0)
    sampler = RecordingSampler()
    model, normalizer, device = torch.nn.Linear(1, 1), identity_normalizer(pusht), torch.device("cpu")
    make_env = pusht.make_env
    if eval_states == "dp":
        result = pusht.evaluate(model, normalizer, sampler, args, device)
        drawn = pusht.initial_states(args)
    else:
        monkeypatch.setattr(protocols.checkpoints, "build_policy", lambda *_: (model, normalizer, sampler))
        ckpt = {"args": dataclasses.asdict(args), "step": 0}
        result = protocols.evaluate_checkpoint(pusht, ckpt, "checkpoint.pt",
                                               protocols.Args("checkpoint.pt", eval_states, cuda=False))
        drawn = protocols.protocol_states(pusht, eval_states, args)
    assert pusht.make_env is make_env  # the tool's setter does not outlive its evaluation
    assert result["eval_states"] == eval_states
    np.testing.assert_allclose(result["initial_states"], drawn)
    first = sampler.histories[0][:, -1].double().numpy()  # (2, 5) newest observation at t = 0
    np.testing.assert_allclose(first[:, :2], drawn[:, :2], atol=1e-4)  # the agent is where it was put
    if eval_states == "single":
        np.testing.assert_allclose(first[:, 2:4], drawn[:, 2:4], atol=1e-4)
        np.testing.assert_allclose(first[:, 4], drawn[:, 4] % (2 * np.pi), atol=1e-5)
    else:
        env = gym.make("gym_pusht/PushT-v0", obs_type="state")
        for i in range(2):
            np.testing.assert_allclose(first[i], env.reset(options={"reset_to_state": drawn[i]})[0], atol=1e-4)
        assert np.abs(first[:, 2:4] - drawn[:, 2:4]).max() > 1  # legacy: the angle moved the block
        env.close()


def test_gym_states_are_what_gym_pusht_draws_for_the_seed(pusht, protocols):
    """benchmarks/pusht_protocols.py --protocol gym: gym-pusht's own reset(seed) and a reset to our reproduction of
    its draw give the same observation; DP's state for the same seed is another one."""
    env = gym.make("gym_pusht/PushT-v0", obs_type="state")
    states = protocols.protocol_states(pusht, "gym", pusht.Args(eval_episodes=3))
    for i, state in enumerate(states):
        drawn, _ = env.reset(seed=100_000 + i)
        again, _ = env.reset(options={"reset_to_state": state})
        np.testing.assert_array_equal(drawn, again)
        assert np.abs(state[:2] - np.array(DP_STATES[i][:2])).max() > 1
    env.close()


def identity_normalizer(script) -> dict:
    """Normalizers that map the 5-dim state observation and the 2-dim action to themselves ([-1, 1] -> [-1, 1])."""
    return {key: script.Normalizer(-torch.ones(dim), torch.ones(dim)) for key, dim in (("obs", 5), ("action", 2))}


class RecordingPushT(gym.Env):
    """A stand-in for gym-pusht that records the actions it is given and whose state counts its steps:
    observation [t, episode tag, 0, 0, 0] after t steps."""
    observation_space = gym.spaces.Box(-1e6, 1e6, (5,), np.float64)
    action_space = gym.spaces.Box(-1e6, 1e6, (2,), np.float64)
    metadata = {"render_modes": ["rgb_array"]}
    log = []

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.tag = 0, (options or {}).get("reset_to_state", [0, -1])[1]
        self.actions = []
        RecordingPushT.log.append(self)
        return self._obs(), {}

    def _obs(self):
        return np.array([self.t, self.tag, 0, 0, 0], dtype=np.float64)

    def step(self, action):
        self.actions.append(np.array(action))
        self.t += 1
        return self._obs(), 0.0, False, False, {}

    def render(self):
        return np.zeros((4, 4, 3), dtype=np.uint8)


class RecordingSampler:
    """In place of the DDPM: records the observation histories it is given and returns chunks whose entry
    [b, h] = (call number, h), so the executed actions name the plan and the index they came from."""

    def __init__(self):
        self.histories = []

    def sample(self, model, obs, horizon, action_dim, generator, *extra, **options):
        self.histories.append(obs.clone())
        call = len(self.histories) - 1
        chunk = torch.zeros(obs.shape[0], horizon, action_dim)
        chunk[..., 0] = call
        chunk[..., 1] = torch.arange(horizon, dtype=torch.float32)
        return chunk


def test_receding_horizon_executes_the_8_actions_from_the_newest_observation(scripts, monkeypatch):
    """20-step episodes, horizon 16, obs_steps 2, action_steps 8: plans at t = 0, 8 and 16; each executes plan
    indices 1..8 (a_t .. a_t+7, index obs_steps - 1 first), and each plan sees [o_{t-1}, o_t], with o_0 repeated
    at the start. DiffusionBC (horizon 1, one action) executes index 0 of a plan at every step."""
    for name, script in scripts.items():
        dbc = name == "diffusion_bc"
        monkeypatch.setattr(script, "make_env", lambda max_steps: (lambda: gym.wrappers.TimeLimit(
            RecordingPushT(), max_steps)))
        RecordingPushT.log = []
        args = script.Args(obs_type="state", eval_episodes=2, num_envs=2, max_episode_steps=20,
                           **({"horizon": 1, "action_steps": 1} if dbc else {}))
        sampler = RecordingSampler()
        script.evaluate(torch.nn.Linear(1, 1), identity_normalizer(script), sampler, args, torch.device("cpu"))
        envs = list({id(e): e for e in RecordingPushT.log if e.actions}.values())  # each env logs every reset
        assert len(envs) == 2, name
        tags = sorted(int(e.tag) for e in envs)  # episode i starts from initial state i: tag = its agent y
        assert tags == sorted(int(s[1]) for s in script.initial_states(args)), name
        plans = 20 if dbc else 3
        assert len(sampler.histories) == plans + 5, name  # + the 5 calls of the batch-1 latency measurement
        for env in envs:
            executed = np.array(env.actions)  # (20, 2): (plan, index) of each executed action
            assert len(executed) == 20, name
            for t, (plan, index) in enumerate(executed):
                assert (plan, index) == ((t, 0) if dbc else (t // 8, 1 + t % 8)), (name, t)
        for call, history in enumerate(sampler.histories[:plans]):
            t = call * (1 if dbc else 8)
            np.testing.assert_array_equal(history[:, :, 0].numpy(), [[max(t - 1, 0), t]] * 2, err_msg=name)


# --------------------------------------------------------------------------------------------------- summaries
def test_last_is_the_final_evaluation_and_max_the_best_of_the_last_10(pusht):
    """12 evaluations: the best one (step 1) is outside the last 10 and must not count; MAX is the best of steps
    3..12, for score and success rate separately."""
    scores = [0.2, 0.99, 0.5, 0.6, 0.55, 0.8, 0.4, 0.7, 0.3, 0.65, 0.75, 0.45]
    rates = [0.1, 0.98, 0.3, 0.2, 0.6, 0.5, 0.1, 0.4, 0.2, 0.3, 0.35, 0.25]
    history = [{"step": 1000 * (i + 1), "score": s, "success_rate": r} for i, (s, r) in enumerate(zip(scores, rates))]
    assert pusht.summarize(history) == {"last_step": 12000, "last_score": 0.45, "last_success_rate": 0.25,
                                        "max_score": 0.8, "max_success_rate": 0.6}
