"""Learning is real: the tiny preset overfits a small synthetic dataset in both modes, on one core.

Data (4 samples, seeded): the state s and a goal g are random in [-1, 1]^2; the demonstrated action
chunk is the ramp a_k = s (1 - k/8) + g k/8 (k = 1..8); the two history frames are one random
colour c in [0.2, 0.8]^3 (4x4 pixels), the two recorded future frames j = 1, 2 are that colour
moved by the chunk, c + 0.2 j (m_x, m_y, m_x) with m the chunk's mean: the future depends on the
history and on the action. Latents are the pixel-patch tokens (patch 1, values in [-1, 1]).

Training: AWPLoss with p_action = 0.5 (both modes in every step), AdamW lr 3e-3 with cosine
decay, 300 steps on a batch of the 4 samples repeated 4 times. Then mode I samples the chunks from
the history alone and mode II imagines the future from the history and the demonstrated chunk
(10 Euler steps, fresh noise).

Tolerances (RMSE over all entries): actions <= 0.08, imagined latents <= 0.08; and every sample's
sampled chunk / imagined future is nearest to its own demonstration among the 4. Measured here
(one thread of a 2-core machine shared with other jobs), over data seeds 0-2 and init seeds 0-2:
actions 0.026-0.038, latents 0.028-0.053 (seed 0: 0.032 / 0.028); with 200 steps they would be
0.045-0.059 / 0.046-0.103, hence 300. For scale: the data's std is 0.39 (actions) / 0.43
(latents), predicting the mean chunk gives 0.30, copying the last history frame 0.17. Training
takes 19-29 s (< 60 s asserted).
"""
import time

import pytest
import torch
from tensordict import TensorDict

from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
from awp_rl.objectives.awp_loss import AWPLoss

N, STEPS, REPEAT, LR = 4, 300, 4, 3e-3
ACTION_TOL, LATENT_TOL = 0.08, 0.08


def make_dataset(seed: int = 0, n: int = N) -> TensorDict:
    """The synthetic windows described in the module docstring."""
    g = torch.Generator().manual_seed(seed)
    state = torch.rand(n, 2, 2, generator=g) * 2 - 1  # [B, T_c, S]
    goal = torch.rand(n, 1, 2, generator=g) * 2 - 1
    k = torch.arange(1, 9).float().view(1, 8, 1) / 8
    action = state[:, -1:] * (1 - k) + goal * k  # [B, T_a, A]: a ramp from the state to the goal
    colour = torch.rand(n, 3, generator=g) * 0.6 + 0.2
    m = action.mean(1)  # [B, 2]
    move = torch.cat([m, m[:, :1]], dim=1)  # [B, 3]
    future = torch.stack([colour + 0.2 * j * move for j in (1, 2)], dim=1).clamp(0, 1)  # [B, T_f, 3]
    frames = lambda c: (c[..., None, None].expand(*c.shape, 4, 4) * 255).round().to(torch.uint8)  # noqa: E731
    return TensorDict({"pixels": frames(colour[:, None].expand(n, 2, 3)), ("next", "pixels"): frames(future),
                       "state": state, "action": action}, batch_size=[n])


def train(data: TensorDict, steps: int = STEPS, seed: int = 0) -> tuple[AdaWorldPolicy, float]:
    torch.manual_seed(seed)
    policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(1), num_steps=10)
    loss_fn = AWPLoss(policy, p_action=0.5, generator=torch.Generator().manual_seed(seed + 1))
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=LR, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    batch = torch.cat([data] * REPEAT)
    start = time.perf_counter()
    for _ in range(steps):
        losses = loss_fn(batch)
        total = losses["loss_action"] + losses["loss_world_model"] + losses["loss_force"]
        opt.zero_grad()
        total.backward()
        opt.step()
        sched.step()
    return policy, time.perf_counter() - start


def evaluate(policy: AdaWorldPolicy, data: TensorDict, seed: int = 3) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    action = policy.act(data.exclude("action", "next"), generator=gen)["action"]
    latents = policy.imagine(data.exclude("next"), generator=gen)["next", "latents_imagined"]
    return {"action": action, "latents": latents, "recorded": policy.encode(data, future=True),
            "history": policy.encode(data)}


def _rmse(a, b) -> float:
    return (a - b).pow(2).mean().sqrt().item()


def _nearest_is_own(pred: torch.Tensor, truth: torch.Tensor) -> bool:
    d = torch.cdist(pred.flatten(1), truth.flatten(1))  # [B, B]
    return bool((d.argmin(dim=1) == torch.arange(len(pred))).all())


@pytest.fixture(scope="module")
def trained():
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # ONE core
    try:
        data = make_dataset()
        policy, seconds = train(data)
        yield data, policy, seconds, evaluate(policy, data)
    finally:
        torch.set_num_threads(n_threads)


def test_trains_in_under_a_minute(trained):
    _, _, seconds, _ = trained
    print(f"\noverfit: {STEPS} steps on one thread in {seconds:.1f} s")
    assert seconds < 60


def test_mode_one_reproduces_the_demonstrated_actions(trained):
    data, _, _, out = trained
    err = _rmse(out["action"], data["action"])
    baseline = _rmse(data["action"].mean(0, keepdim=True).expand_as(data["action"]), data["action"])
    print(f"\nmode I: action RMSE {err:.3f} (tolerance {ACTION_TOL}; data std {data['action'].std():.3f}, "
          f"mean-chunk baseline {baseline:.3f})")
    assert err <= ACTION_TOL
    assert _nearest_is_own(out["action"], data["action"])


def test_mode_two_reproduces_the_recorded_future(trained):
    data, _, _, out = trained
    err = _rmse(out["latents"], out["recorded"])
    copy = _rmse(out["history"][:, :, -1:].expand_as(out["recorded"]), out["recorded"])
    print(f"\nmode II: imagined-latent RMSE {err:.3f} (tolerance {LATENT_TOL}; data std "
          f"{out['recorded'].std():.3f}, copy-last-frame baseline {copy:.3f})")
    assert err <= LATENT_TOL
    assert _nearest_is_own(out["latents"], out["recorded"])


def test_imagination_follows_the_action(trained):
    """The trained world model reads the action: reversing the chunks moves the imagined future away
    from the recorded one (it did not only memorise the future from the history). Measured: 3x the
    imagination error at seed 0 (1.7x-3.3x over the seeds above); 1.5x asserted."""
    data, policy, _, out = trained
    swapped = data.exclude("next").clone()
    swapped["action"] = -swapped["action"]  # the move reverses: colours change the other way
    gen = torch.Generator().manual_seed(3)
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        moved = policy.imagine(swapped, generator=gen)["next", "latents_imagined"]
    finally:
        torch.set_num_threads(n_threads)
    assert _rmse(moved, out["recorded"]) > 1.5 * _rmse(out["latents"], out["recorded"])
