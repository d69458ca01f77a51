"""Unit tests of dit1dlnet_pusht.py: data windows, normalizer, network, DDPM, keypoints and simulator replay."""
import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import REPO, load_script, needs_real_pusht


@pytest.fixture(scope="module")
def set_pusht_state():
    """The exact state setter of benchmarks/pusht_protocols.py (the block's angle before its position)."""
    return load_script("pusht_protocols", REPO / "benchmarks" / "pusht_protocols.py").set_pusht_state


# ---------------------------------------------------------------------------------------------------------- data
def test_windows_pad_by_repeating_edge_frames(pusht):
    ends = np.array([5, 12])  # episode 0: frames 0..4, episode 1: frames 5..11
    windows = pusht.make_windows(ends, np.arange(2), horizon=4, pad_before=1, pad_after=2)
    # episode 0 has window starts -1..3 and episode 1 has -1..5 (relative), so 5 + 7 windows
    assert windows.shape == (12, 4)
    np.testing.assert_array_equal(windows[0], [0, 0, 1, 2])  # frame 0 repeated before the episode
    np.testing.assert_array_equal(windows[4], [3, 4, 4, 4])  # frame 4 repeated after it
    np.testing.assert_array_equal(windows[5], [5, 5, 6, 7])  # episode 1 starts at its own first frame
    np.testing.assert_array_equal(windows[-1], [10, 11, 11, 11])
    assert windows.min() == 0 and windows.max() == 11
    # no window mixes two episodes
    assert all(set(w) <= set(range(5)) or set(w) <= set(range(5, 12)) for w in windows.tolist())


def test_windows_first_executed_action_is_episode_start(pusht):
    ends = np.array([30])
    obs_steps, action_steps, horizon = 2, 8, 16
    windows = pusht.make_windows(ends, np.arange(1), horizon, obs_steps - 1, action_steps - 1)
    first, last = windows[0], windows[-1]
    assert first[obs_steps - 1] == 0  # the newest observation and the first executed action are frame 0
    assert last[obs_steps - 1 + action_steps - 1] == 29  # the last executed action can be the episode's last


def test_select_episodes(pusht):
    ends = np.arange(1, 207) * 10
    assert len(pusht.select_episodes(ends, None, 0)) == 206
    subset = pusht.select_episodes(ends, 90, 0)
    assert len(subset) == 90 and len(set(subset.tolist())) == 90
    np.testing.assert_array_equal(subset, pusht.select_episodes(ends, 90, 0))  # seeded


def test_datasets_are_looked_for_in_data_of_the_cwd_and_beside_the_script_only(pusht, tmp_path, monkeypatch):
    """Without --dataset-path: data/pusht/... in the cwd, then beside the script, then the download. A dataset in
    ../shared/data (a layout the scripts once searched) is not found."""
    project = tmp_path / "project"
    project.mkdir()
    (tmp_path / "shared" / "data" / pusht.DATASET_RELPATH).mkdir(parents=True)
    monkeypatch.chdir(project)
    assert pusht.data_roots() == [project / "data", REPO / "data"]

    def offline(url, target):
        raise OSError("offline")

    monkeypatch.setattr(pusht, "download_dataset", offline)
    args = pusht.Args()
    if not (REPO / "data" / pusht.DATASET_RELPATH).exists():  # a checkout with the data beside the scripts finds it
        with pytest.raises(pusht.UserError, match="no Push-T dataset found") as error:
            pusht.locate_dataset(args)
        assert "shared" not in str(error.value) and str(project / "data" / pusht.DATASET_RELPATH) in str(error.value)
    (project / "data" / pusht.DATASET_RELPATH).mkdir(parents=True)
    assert pusht.locate_dataset(args) == str(project / "data" / pusht.DATASET_RELPATH)


def test_dataset_identity_is_the_path_and_the_size(pusht, tmp_path):
    """A run records which data it learned from cheaply: the absolute path and the size in bytes, of every file for
    a folder such as a zarr store, hidden metadata files included (benchmarks/dataset_hash.py hashes the bytes)."""
    (tmp_path / "a.bin").write_bytes(b"push-t" * 1000)
    assert pusht.dataset_identity(str(tmp_path / "a.bin")) == {"path": str((tmp_path / "a.bin").resolve()),
                                                               "bytes": 6000}
    store = tmp_path / "store.zarr"
    (store / "data" / "action").mkdir(parents=True)
    (store / "data" / "action" / "0.0").write_bytes(bytes(range(256)))
    (store / ".zgroup").write_text('{"zarr_format": 2}')
    assert pusht.dataset_identity(str(store)) == {"path": str(store.resolve()), "bytes": 256 + 18}


def test_normalizer_round_trip(pusht):
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(500, 4, generator=gen) * torch.tensor([512.0, 3.0, 0.01, 1.0]) + torch.tensor([0, -1.0, 5, 0])
    x[:, 3] = 7.0  # a constant dimension
    norm = pusht.Normalizer.fit(x)
    y = norm.normalize(x)
    torch.testing.assert_close(y[:, :3].min(0).values, -torch.ones(3))
    torch.testing.assert_close(y[:, :3].max(0).values, torch.ones(3))
    torch.testing.assert_close(y[:, 3], torch.zeros(500))
    torch.testing.assert_close(norm.unnormalize(y), x, atol=1e-4, rtol=1e-5)


# ------------------------------------------------------------------------------------------------------- network
@pytest.mark.parametrize("horizon,obs_steps", [(16, 2), (8, 1), (32, 3), (10, 2)])
def test_network_output_shapes(pusht, horizon, obs_steps):
    net = pusht.DiT1dLnet(obs_dim=20, action_dim=2, horizon=horizon, obs_steps=obs_steps, d_model=64, n_heads=4,
                          n_dit_blocks=2, n_res_blocks=2)
    x = torch.randn(3, horizon, 2)
    out = net(x, torch.tensor([0, 2, 4]), torch.randn(3, obs_steps, 20))
    assert out.shape == (3, horizon, 2)


@pytest.mark.parametrize("variant", [
    {}, {"dit_blocks": False}, {"cnn_decoder": False}, {"film_shift": True}, {"residual": "single"},
    {"residual": "none"}])
def test_ablation_variants_build_and_train(pusht, variant):
    net = pusht.DiT1dLnet(20, 2, 16, 2, d_model=64, n_heads=4, n_dit_blocks=2, n_res_blocks=1, **variant)
    x, obs = torch.randn(4, 16, 2), torch.randn(4, 2, 20)
    out = net(x, torch.tensor([0, 1, 2, 3]), obs)
    assert out.shape == (4, 16, 2) and torch.isfinite(out).all()
    out.square().mean().backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
    assert len(net.blocks) == (0 if variant.get("dit_blocks") is False else 2)
    if variant.get("cnn_decoder", True):
        expected = {"triple": 3, "single": 1, "none": 0}[variant.get("residual", "triple")]
        assert len(net.action_residuals) == expected


def test_dit_block_modulation_widths_and_identity_at_init(pusht):
    d = 32
    block = pusht.DiTBlock(d, 4, film_shift=False)
    assert block.modulation[1].out_features == 5 * d  # scale+shift before attention, scale only before the MLP
    assert pusht.DiTBlock(d, 4, film_shift=True).modulation[1].out_features == 6 * d
    x, c = torch.randn(2, 16, d), torch.randn(2, d)
    torch.testing.assert_close(block(x, c), x)  # zero-initialised gates
    # the equations themselves, with non-zero modulation: test_reference_values.py


def test_default_size_matches_paper_table4(pusht):
    # Lift-ph: obs 19 x 2 steps, action 10, horizon 16 -> 13.48M parameters in Table 4
    net = pusht.build_model(pusht.Args(), obs_dim=19, action_dim=10)
    n = sum(p.numel() for p in net.parameters())
    assert abs(n - 13.48e6) / 13.48e6 < 0.05, n


# ----------------------------------------------------------------------------------------------------- diffusion
def test_forward_noising_matches_eq2(pusht):
    ddpm = pusht.DDPM(50, "cpu")
    x0, eps = torch.randn(6, 16, 2), torch.randn(6, 16, 2)
    k = torch.tensor([0, 1, 10, 25, 48, 49])
    ab = ddpm.alpha_bars[k][:, None, None]
    torch.testing.assert_close(ddpm.add_noise(x0, eps, k), ab.sqrt() * x0 + (1 - ab).sqrt() * eps)


def test_reverse_step_matches_ddpm_posterior(pusht):
    ddpm = pusht.DDPM(50, "cpu")
    gen = torch.Generator().manual_seed(0)
    for k in (40, 10, 1):
        x0 = 0.5 * torch.rand(4, 16, 2, generator=gen) - 0.25  # well inside [-1, 1]: clipping is inactive
        eps = torch.randn(4, 16, 2, generator=gen)
        x_k = ddpm.add_noise(x0, eps, torch.full((4,), k))
        z = torch.randn(4, 16, 2, generator=gen)
        # eq. (7): x_{k-1} = 1/sqrt(alpha_k) (x_k - beta_k / sqrt(1 - alpha_bar_k) eps) + sigma_k z
        alpha, beta, ab = ddpm.alphas[k], ddpm.betas[k], ddpm.alpha_bars[k]
        sigma = (beta * (1 - ddpm.alpha_bars[k - 1]) / (1 - ab)).sqrt()
        expected = (x_k - beta / (1 - ab).sqrt() * eps) / alpha.sqrt() + sigma * z
        torch.testing.assert_close(ddpm.step(eps, k, x_k, z), expected, atol=1e-5, rtol=1e-4)
    # the last step returns the clipped x0 estimate with no noise (alpha_bar_{-1} = 1)
    x_0 = torch.randn(2, 16, 2)
    eps = torch.randn(2, 16, 2)
    x0_hat = ((x_0 - (1 - ddpm.alpha_bars[0]).sqrt() * eps) / ddpm.alpha_bars[0].sqrt()).clamp(-1, 1)
    torch.testing.assert_close(ddpm.step(eps, 0, x_0, torch.randn(2, 16, 2)), x0_hat)


SAMPLERS = {"dit1dlnet_pusht": {"d_model": 32, "n_heads": 4, "n_dit_blocks": 1, "n_res_blocks": 1, "n_groups": 4},
            "diffusion_policy_unet": {"down_dims": (16, 32, 64), "step_embed_dim": 32, "obs_embed_dim": 32,
                                      "n_groups": 4},
            "diffusion_bc": {"embed_dim": 16, "hidden_dim": 32, "diffusion_steps": 5, "extra_sample_steps": 2}}


@pytest.mark.parametrize("name", SAMPLERS)
def test_sampler_draws_as_the_plain_ddpm_loop_and_compiled_agrees_without_recompiling(name):
    """DDPM.sample equals, bit for bit, the textbook loop written here (x_K, then one draw per step from the same
    generator, the network called with (B,) steps, no noise at k = 0, then DiffusionBC's extra passes), so the
    evaluation's noise draws are those of the loop. Under --compile each denoising step is one graph for every k
    (k is a (1,) tensor): torch.compile(fullgraph=True) of DDPM.denoise_step gives the same chunks within float
    noise, and a second chunk compiles nothing new (dynamo's error_on_recompile)."""
    script = load_script(name)
    args = script.Args(**SAMPLERS[name])
    torch.manual_seed(0)
    net = script.build_model(args, 20, 2).eval()
    ddpm = script.DDPM(args.diffusion_steps, "cpu")
    extra = {"extra_steps": args.extra_sample_steps} if name == "diffusion_bc" else {}
    obs = torch.randn(3, args.obs_steps, 20)
    sampled = ddpm.sample(net, obs, args.horizon, 2, torch.Generator().manual_seed(7), **extra)

    generator = torch.Generator().manual_seed(7)
    shape = (3, args.horizon, 2)
    with torch.no_grad():
        x = torch.randn(shape, generator=generator)
        for k in reversed(range(args.diffusion_steps)):
            z = torch.randn(shape, generator=generator)
            eps = net(x, torch.full((3,), k), obs)
            ab = ddpm.alpha_bars[k]
            x0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1, 1)
            x = ddpm.coef_x0[k] * x0 + ddpm.coef_xk[k] * x  # the posterior mean (its coefficients: test above)
            if k > 0:
                x = x + ddpm.variance[k].sqrt() * z
        for _ in range(extra.get("extra_steps", 0)):
            eps = net(x, torch.zeros(3, dtype=torch.long), obs)
            x = ((x - (1 - ddpm.alpha_bars[0]).sqrt() * eps) / ddpm.alpha_bars[0].sqrt()).clamp(-1, 1)
    assert torch.equal(sampled, x)

    torch._dynamo.reset()
    step = torch.compile(ddpm.denoise_step, backend="aot_eager", dynamic=False, fullgraph=True)
    compiled = ddpm.sample(net, obs, args.horizon, 2, torch.Generator().manual_seed(7), denoise_step=step, **extra)
    torch.testing.assert_close(compiled, sampled, atol=1e-5, rtol=1e-5)
    with torch._dynamo.config.patch(error_on_recompile=True):
        again = ddpm.sample(net, obs, args.horizon, 2, torch.Generator().manual_seed(8), denoise_step=step, **extra)
    torch.testing.assert_close(again, ddpm.sample(net, obs, args.horizon, 2, torch.Generator().manual_seed(8),
                                                  **extra), atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------ keypoints and replay
@needs_real_pusht
def test_keypoints_match_dataset(pusht, pusht_zarr):
    data = pusht.load_pusht_zarr(pusht_zarr)
    state, keypoint = data["state"].astype(np.float64), data["keypoint"].astype(np.float64)
    # re-derive the local points: rotate each frame's keypoints back into the block frame
    cos, sin = np.cos(state[:, 4:5]), np.sin(state[:, 4:5])
    d = keypoint - state[:, None, 2:4]
    local = np.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]], axis=-1)
    np.testing.assert_allclose(np.median(local, axis=0), pusht.KEYPOINTS_LOCAL, atol=1e-3)
    error = np.abs(pusht.block_keypoints(state[:, 2:5]) - keypoint).max(axis=(1, 2))  # (N,) px
    # The dataset recorded the first few frames of some episodes before its physics settled (up to ~2 px off in
    # frames 0-4); a further ~50 frames are off by 0.05-0.15 px. Everything else matches to float32 precision.
    starts = np.concatenate([[0], data["episode_ends"][:-1]])
    frame_in_episode = np.arange(len(state)) - np.repeat(starts, np.diff(np.concatenate([[0], data["episode_ends"]])))
    settled = frame_in_episode >= 5
    assert error[settled].max() < 0.15, error[settled].max()
    assert np.mean(error < 0.05) > 0.995
    assert np.median(error) < 1e-3
    # the policy observation: 18 keypoint coordinates, then the agent's xy
    obs = pusht.state_to_obs(state, "keypoints")
    np.testing.assert_allclose(obs[settled, :18], keypoint[settled].reshape(-1, 18), atol=0.15)
    np.testing.assert_allclose(obs[:, 18:], state[:, :2], atol=1e-4)


@needs_real_pusht  # the generated fixture's keypoints come from block_keypoints itself, so it would prove nothing
def test_env_observation_matches_dataset_frame(pusht, pusht_zarr, set_pusht_state):
    """Put the simulator in a recorded state: its observation, through state_to_obs, is the recorded one."""
    data = pusht.load_pusht_zarr(pusht_zarr)
    env = pusht.make_env(300)().unwrapped
    env.reset(seed=0)
    for frame in (5, len(data["state"]) // 2):
        set_pusht_state(env, data["state"][frame].astype(np.float64))
        obs = pusht.state_to_obs(env.get_obs()[None], "keypoints")[0]
        np.testing.assert_allclose(obs[:18], data["keypoint"][frame].reshape(18), atol=0.05)
        np.testing.assert_allclose(obs[18:], data["state"][frame, :2], atol=1e-3)
    env.close()


@pytest.mark.parametrize("episode", [0, 1, 100])
def test_replay_reproduces_recorded_states(pusht, pusht_zarr, set_pusht_state, episode):
    data = pusht.load_pusht_zarr(pusht_zarr)
    ends = data["episode_ends"]
    episode = min(episode, len(ends) - 1)
    start, end = (0 if episode == 0 else ends[episode - 1]), ends[episode]
    states, actions = data["state"][start:end].astype(np.float64), data["action"][start:end].astype(np.float64)
    env = gym.make("gym_pusht/PushT-v0", obs_type="state").unwrapped
    env.reset(seed=0)
    set_pusht_state(env, states[0])
    worst = 0.0
    for t in range(len(actions) - 1):
        env.step(actions[t])
        sim = np.array([*env.agent.position, *env.block.position])
        worst = max(worst, np.abs(sim - states[t + 1, :4]).max())
        angle_error = (env.block.angle - states[t + 1, 4] + np.pi) % (2 * np.pi) - np.pi
        assert abs(angle_error) < 1e-4, (t, angle_error)
    env.close()
    assert worst <= 1e-3, worst
