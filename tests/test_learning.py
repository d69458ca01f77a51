"""A learning test: each network, with its script's DDPM loss and sampler, fits a tiny synthetic task in a few
hundred CPU steps. The actions are a deterministic function of the observations, so a trained policy must sample
that function back. Many silent bugs (a wrong noise target, a broken conditioning path, a sampler that ignores the
network, a decoder that drops the input) leave shapes intact and fail this."""
import pytest
import torch

from conftest import load_script

OBS_DIM, ACTION_DIM, OBS_STEPS = 4, 2, 2
# each network small enough to train in seconds on one core
NETWORKS = {
    "dit1dlnet_pusht": dict(d_model=64, n_heads=4, n_dit_blocks=1, n_res_blocks=1, n_groups=4, horizon=8,
                            action_steps=4),
    "diffusion_policy_unet": dict(down_dims=(32, 64, 128), step_embed_dim=32, obs_embed_dim=32, n_groups=4,
                                  horizon=8, action_steps=4),
    "diffusion_bc": dict(embed_dim=32, hidden_dim=128),
}


def task(n: int, horizon: int, generator: torch.Generator):
    """Observations in [-1, 1] and the actions they determine: a smooth nonlinear function of both observations,
    with a ramp over the chunk, inside [-1, 1] (the normalized action range the sampler clips to)."""
    obs = torch.rand(n, OBS_STEPS, OBS_DIM, generator=generator) * 2 - 1
    newest, previous = obs[:, -1], obs[:, 0]
    base = torch.stack([torch.sin(2 * newest[:, 0]) * 0.6, newest[:, 1] * previous[:, 2] * 0.6], dim=-1)  # (n, 2)
    ramp = torch.linspace(-0.2, 0.2, horizon)[None, :, None]
    return obs, base[:, None, :] + ramp  # (n, To, Do), (n, H, Da)


@pytest.mark.parametrize("name", NETWORKS)
def test_network_learns_a_deterministic_policy(name):
    torch.manual_seed(0)
    script = load_script(name)
    args = script.Args(**NETWORKS[name], obs_steps=OBS_STEPS)
    model = script.build_model(args, OBS_DIM, ACTION_DIM)
    ddpm = script.DDPM(5, "cpu")
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3)
    generator = torch.Generator().manual_seed(0)
    held_out_obs, held_out_actions = task(256, args.horizon, torch.Generator().manual_seed(1))

    def noisy_loss(actions, obs, generator):  # eps ~ N(0, I) and k uniform on 0..K-1, as the training loop draws
        noise = torch.randn(actions.shape, generator=generator)
        k = torch.randint(0, 5, (len(actions),), generator=generator)
        return ddpm.loss(model, actions, obs, noise, k)

    def held_out_loss():
        with torch.no_grad():
            return noisy_loss(held_out_actions, held_out_obs, torch.Generator().manual_seed(2)).item()

    start = held_out_loss()
    model.train()
    for _ in range(400):
        obs, actions = task(64, args.horizon, generator)
        loss = noisy_loss(actions, obs, generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    end = held_out_loss()
    assert end < 0.25 * start, (start, end)
    model.eval()
    extra = {"extra_steps": 8} if name == "diffusion_bc" else {}
    sampled = ddpm.sample(model, held_out_obs, args.horizon, ACTION_DIM, torch.Generator().manual_seed(3), **extra)
    error = (sampled - held_out_actions).abs().mean().item()
    spread = (held_out_actions - held_out_actions.mean(0)).abs().mean().item()  # what ignoring the obs would give
    assert error < 0.3 * spread, (error, spread)
