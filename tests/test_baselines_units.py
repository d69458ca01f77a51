"""Unit tests of the baselines: Diffusion Policy's ConditionalUnet1D and Pearce et al.'s DiffusionBC."""
import pytest
import torch

from conftest import load_script


@pytest.fixture(scope="module")
def unet():
    return load_script("diffusion_policy_unet")


@pytest.fixture(scope="module")
def dbc():
    return load_script("diffusion_bc")


# ---------------------------------------------------------------------------------------------------- the U-Net
@pytest.mark.parametrize("horizon,obs_steps,action_dim", [(16, 2, 2), (8, 1, 10), (32, 3, 7), (4, 2, 2)])
def test_unet_output_shapes(unet, horizon, obs_steps, action_dim):
    net = unet.ConditionalUnet1D(obs_dim=20, action_dim=action_dim, obs_steps=obs_steps, down_dims=(16, 32, 64),
                                 n_groups=4, step_embed_dim=32, obs_embed_dim=32)
    out = net(torch.randn(3, horizon, action_dim), torch.tensor([0, 1, 4]), torch.randn(3, obs_steps, 20))
    assert out.shape == (3, horizon, action_dim)


def test_unet_levels_halve_the_horizon_twice(unet):
    net = unet.ConditionalUnet1D(20, 2, 2, down_dims=(16, 32, 64), n_groups=4, step_embed_dim=32, obs_embed_dim=32)
    lengths = []
    hooks = [m.register_forward_hook(lambda _m, _i, out: lengths.append(out.shape[-1]))
             for m in (net.mid[0], net.up[0][2], net.up[1][2])]
    net(torch.randn(2, 16, 2), torch.tensor([0, 1]), torch.randn(2, 2, 20))
    for hook in hooks:
        hook.remove()
    assert lengths == [4, 8, 16]  # the middle runs at H/4, then each upsampling doubles the length back


def test_unet_forward_is_diffusion_policys_u_net(unet):
    """The forward pass written out from the network's own layers, as Diffusion Policy's ConditionalUnet1D runs:
    condition [step embedding ; Linear(obs)], two blocks per level with the level's output kept as a skip before
    each downsampling, two middle blocks, and each up level fed [x ; the skip of the same resolution], deepest first
    (the first level's skip, at full length, is not used)."""
    torch.manual_seed(0)
    net = unet.ConditionalUnet1D(20, 2, 2, down_dims=(16, 32, 64), n_groups=4, step_embed_dim=32, obs_embed_dim=32)
    a, k, obs = torch.randn(3, 16, 2), torch.tensor([0, 1, 4]), torch.randn(3, 2, 20)
    c = torch.cat([net.step_mlp(k), net.obs_embed(obs.flatten(1))], dim=-1)
    x = a.transpose(1, 2)
    level_outputs = []
    for block1, block2, downsample in net.down:
        x = block2(block1(x, c), c)
        level_outputs.append(x)  # (B, 16, 16), (B, 32, 8), (B, 64, 4)
        x = downsample(x)
    for block in net.mid:
        x = block(x, c)
    for (block1, block2, upsample), skip in zip(net.up, (level_outputs[2], level_outputs[1])):
        x = upsample(block2(block1(torch.cat([x, skip], dim=1), c), c))
    torch.testing.assert_close(net(a, k, obs), net.final(x).transpose(1, 2))


@pytest.mark.parametrize("horizon,ok", [(16, True), (12, True), (4, True), (10, False), (18, False), (2, False)])
def test_unet_horizon_check(unet, horizon, ok):
    args = unet.Args(horizon=horizon, action_steps=1)
    if ok:
        unet.check_args(args)
    else:
        with pytest.raises(unet.UserError, match="divisible by 4"):
            unet.check_args(args)


def test_unet_size_matches_paper_table4(unet):
    # Lift-ph: obs 19 x 2 steps, action 10, horizon 16 -> 68.913M parameters (Table 4)
    n = sum(p.numel() for p in unet.build_model(unet.Args(), obs_dim=19, action_dim=10).parameters())
    assert abs(n - 68.913e6) / 68.913e6 < 0.01, n


# ----------------------------------------------------------------------------------------------------- DiffusionBC
@pytest.mark.parametrize("network", ["mlp-sieve", "transformer"])
@pytest.mark.parametrize("horizon,obs_steps", [(1, 2), (1, 1), (4, 3)])
def test_dbc_output_shapes_and_gradients(dbc, network, horizon, obs_steps):
    args = dbc.Args(network=network, horizon=horizon, obs_steps=obs_steps, embed_dim=32, hidden_dim=64, trans_dim=32,
                    n_heads=4, n_layers=2)
    net = dbc.build_model(args, obs_dim=20, action_dim=2)
    out = net(torch.randn(5, horizon, 2), torch.tensor([0, 1, 2, 30, 49]), torch.randn(5, obs_steps, 20))
    assert out.shape == (5, horizon, 2)
    out.square().mean().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_dbc_sieve_rereads_raw_step_and_action(dbc):
    net = dbc.build_model(dbc.Args(embed_dim=16, hidden_dim=32), obs_dim=20, action_dim=2)
    # [hidden ; raw action (1 x 2) ; raw step (1)] after each hidden layer
    assert net.fc2.block[0].in_features == 32 + 2 + 1
    assert net.fc3.block[0].in_features == 32 + 2 + 1
    assert net.out.in_features == 32 + 2 + 1
    assert net.fc1.block[0].in_features == (2 + 2) * 16  # two observation embeddings, step and action


def test_dbc_size_matches_paper_table4(dbc):
    # Lift-ph: obs 19 x 2 steps, action 10, one action -> 0.834M parameters (Table 4)
    n = sum(p.numel() for p in dbc.build_model(dbc.Args(), obs_dim=19, action_dim=10).parameters())
    assert abs(n - 0.834e6) / 0.834e6 < 0.10, n


def test_diffusion_x_extra_steps(dbc):
    """K ancestral steps, then the extra passes at k = 0; with an oracle denoiser the sample is the target."""
    ddpm = dbc.DDPM(50, "cpu")
    target = torch.full((4, 1, 2), -0.4)
    calls = []

    def oracle(x, k, obs):
        calls.append(int(k[0]))
        ab = ddpm.alpha_bars[k][:, None, None]
        return (x - ab.sqrt() * target) / (1 - ab).sqrt()
    out = ddpm.sample(oracle, torch.zeros(4, 2, 20), 1, 2, torch.Generator().manual_seed(0), extra_steps=8)
    assert calls == list(range(49, -1, -1)) + [0] * 8
    torch.testing.assert_close(out, target)


def test_diffusion_x_passes_refine_toward_the_network_estimate(dbc):
    """Each extra pass replaces x by the network's clipped x0 estimate from x itself, deterministically."""
    ddpm = dbc.DDPM(10, "cpu")
    torch.manual_seed(0)
    net = dbc.build_model(dbc.Args(embed_dim=16, hidden_dim=32, diffusion_steps=10), obs_dim=20, action_dim=2).eval()
    obs = torch.randn(3, 2, 20)
    base = ddpm.sample(net, obs, 1, 2, torch.Generator().manual_seed(1), extra_steps=0)
    extra = ddpm.sample(net, obs, 1, 2, torch.Generator().manual_seed(1), extra_steps=2)
    with torch.no_grad():
        expected = base
        for _ in range(2):
            expected = ddpm.step(net(expected, torch.zeros(3, dtype=torch.long), obs), 0, expected, None)
    torch.testing.assert_close(extra, expected)
    assert not torch.allclose(extra, base)
