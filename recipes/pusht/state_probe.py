"""A diagnostic, not a method: how well can the demonstrations be imitated from the privileged state alone?

Trains a flow-matching MLP (current state -> a chunk of ``--horizon`` actions, Euler sampling, the
first ``--n-action`` executed) on a recipe's PushT demonstrations and scores it on the evaluation
seeds like the recipe's tables (mean over seeds of the per-episode maximum reward). It reads only
the agent and block pose, so it tells apart what the data allows from what AWP learns of it in a
budget, and how the block angle should be coded::

    python recipes/pusht/state_probe.py outputs/pusht/main/demos --angle cos_sin   # 0.366 (2026-12-23)
    python recipes/pusht/state_probe.py outputs/pusht/main_radians/demos --angle radians   # 0.231 (demos of env.block_angle=radians)

(Until 2026-12-23 the probe executed unclamped actions, and with ``--angle radians`` read gym's wrapped
angle against the demos' unwrapped one: 0.369 and 0.187 then. The README's probe figures are re-measured.)

The demonstrations must hold the privileged state (``env.block_pose_in_state=true``): agent x, y,
block x, y and the angle in radians (5 values; ``--angle radians`` needs these) or as cos, sin (6).
"""
from __future__ import annotations

import argparse
import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from awp_rl.data.collect import load_demonstrations

WORKSPACE = 512.0


def features(state: np.ndarray, angle: str) -> np.ndarray:
    """[N, 5 or 6] privileged states -> [N, 6] inputs: agent and block xy in [-1, 1], then the angle."""
    xy = state[:, :4] / (WORKSPACE / 2) - 1
    if state.shape[1] == 6:  # already cos, sin
        if angle == "radians":
            raise ValueError("--angle radians needs demonstrations with the angle in radians (env.block_angle=radians)")
        return np.concatenate([xy, state[:, 4:6]], 1)
    theta = state[:, 4:5]  # radians: scaled, and a zero column so that both codes are 6 wide
    code = np.concatenate([np.cos(theta), np.sin(theta)], 1) if angle == "cos_sin" else np.concatenate(
        [theta / math.pi, np.zeros_like(theta)], 1)
    return np.concatenate([xy, code], 1)


class FlowMLP(nn.Module):
    """v(x_t, t | obs) for x_t = (1 - t) x0 + t eps; sampled from t = 1 to 0 with Euler steps."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, depth: int = 3, time_features: int = 8):
        super().__init__()
        self.act_dim, self.freqs = act_dim, torch.arange(time_features) * 3.0
        layers, width = [], obs_dim + act_dim + 2 * time_features
        for _ in range(depth):
            layers += [nn.Linear(width, hidden), nn.SiLU()]
            width = hidden
        self.net = nn.Sequential(*layers, nn.Linear(width, act_dim))

    def forward(self, obs: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        angles = t[:, None] * self.freqs
        return self.net(torch.cat([obs, x, angles.sin(), angles.cos()], 1))

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, steps: int, generator: torch.Generator) -> torch.Tensor:
        x = torch.randn(obs.shape[0], self.act_dim, generator=generator)
        for i in range(steps):
            x = x - self(obs, x, torch.full((obs.shape[0],), 1 - i / steps)) / steps
        return x


class ActionCode:
    """Action chunks [N, horizon, 2] <-> the flow's targets [N, horizon * 2] in [-1, 1].

    ``absolute``: the env's target positions scaled from the workspace. ``relative``: each target
    minus the agent position at the chunk's first step, min-max scaled over the demonstrations."""

    def __init__(self, kind: str = "absolute", chunks: np.ndarray | None = None, agent: np.ndarray | None = None):
        self.kind = kind
        if kind == "relative":  # the scale comes from the demonstrations' offsets
            offsets = (chunks - agent[:, None]).reshape(-1, 2)
            self.low, self.high = offsets.min(0), offsets.max(0)

    def encode(self, chunks: np.ndarray, agent: np.ndarray) -> np.ndarray:
        if self.kind == "absolute":
            y = chunks / (WORKSPACE / 2) - 1
        else:
            y = 2 * (chunks - agent[:, None] - self.low) / (self.high - self.low) - 1
        return y.reshape(len(chunks), -1)

    def decode(self, y: np.ndarray, agent: np.ndarray) -> np.ndarray:
        y = y.reshape(len(y), -1, 2)
        if self.kind == "absolute":
            return (y + 1) * (WORKSPACE / 2)
        return (y + 1) / 2 * (self.high - self.low) + self.low + agent[:, None]


def windows(storage, horizon: int, angle: str, actions: str = "absolute",
            history: int = 1) -> tuple[torch.Tensor, torch.Tensor, ActionCode]:
    """Inputs [N, 6 * history] (the current state first, then the previous ones, repeated at an episode's
    start), action chunks [N, horizon * 2] in [-1, 1] (the episode's last action repeated) and their code."""
    td = storage[:]
    state, action, episode = td["state"].numpy().astype(np.float64), td["action"].numpy(), td["episode"].numpy()
    if state.ndim != 2 or state.shape[1] not in (5, 6):
        raise ValueError(f"expected the privileged state [N, 5 or 6] (env.block_pose_in_state=true), got {state.shape}")
    starts = np.r_[0, np.flatnonzero(np.diff(episode)) + 1]
    ends = np.r_[starts[1:], len(episode)]
    idx = np.concatenate([np.minimum(np.arange(s, e)[:, None] + np.arange(horizon), e - 1) for s, e in zip(starts, ends)])
    past = np.concatenate([np.maximum(np.arange(s, e)[:, None] - np.arange(history), s) for s, e in zip(starts, ends)])
    inputs = np.concatenate([features(state[past[:, j]], angle) for j in range(history)], 1)
    chunks = action[idx].astype(np.float64)
    code = ActionCode(actions, chunks, state[:, :2])
    return (torch.tensor(inputs, dtype=torch.float32), torch.tensor(code.encode(chunks, state[:, :2]), dtype=torch.float32),
            code)


def evaluate(model: FlowMLP, angle: str, seeds: range, horizon: int, n_action: int, steps: int,
             max_steps: int, code: ActionCode | None = None, history: int = 1) -> list[float]:
    """Per-seed maximum reward on gym-pusht's state env (the recipe's evaluation seeds and score; actions
    clamped to [0, 512] and the block's unwrapped angle read, as in the recipe's env and demos)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from gym_pusht.envs.pusht import PushTEnv
    code = code if code is not None else ActionCode()
    generator, scores = torch.Generator().manual_seed(0), []
    def pose(env) -> np.ndarray:
        # the simulator's pose, as the demonstrations store it: gym's state observation wraps the angle
        # to [0, 2π), the demos hold the body's unwrapped angle (radians inputs outside the training range)
        return np.array([*env.agent.position, *env.block.position, env.block.angle], dtype=np.float64)

    for seed in seeds:
        env = PushTEnv(obs_type="state")
        env.reset(seed=seed)
        best, t, done = 0.0, 0, False
        past = [pose(env)] * history  # newest first, as in training
        while not done:
            x = torch.tensor(np.concatenate([features(s[None], angle) for s in past], 1), dtype=torch.float32)
            y = model.sample(x, steps, generator).numpy()
            chunk = code.decode(y, past[0][None, :2])[0]
            for action in chunk[:n_action]:
                # clamped to the action space, as the recipe's env and evaluate_policy do (gym-pusht does not)
                _, reward, terminated, truncated, _ = env.step(np.clip(action, 0.0, WORKSPACE))
                past = [pose(env)] + past[:-1]
                best, t = max(best, float(reward)), t + 1
                if terminated or truncated or t >= max_steps:
                    done = True
                    break
        env.close()
        scores.append(best)
    return scores


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("demos", type=Path, help="a recipe's demonstrations folder (<output_dir>/demos)")
    parser.add_argument("--angle", choices=("cos_sin", "radians"), default="cos_sin")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--actions", choices=("absolute", "relative"), default="absolute",
                        help="chunk targets as env positions, or relative to the agent at the chunk's start")
    parser.add_argument("--history", type=int, default=1, help="states in the input (the current and the previous ones)")
    parser.add_argument("--n-action", type=int, default=8)
    parser.add_argument("--sampling-steps", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=50, help="evaluation seeds first_seed .. first_seed + n - 1")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for name in ("steps", "batch", "horizon", "history", "n_action", "sampling_steps", "seeds", "max_steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.n_action > args.horizon:
        raise SystemExit(f"--n-action ({args.n_action}) must be <= --horizon ({args.horizon})")
    if not (args.demos / "meta.json").is_file():
        raise SystemExit(f"{args.demos} is not a demonstrations folder (no meta.json)")

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    obs, chunks, code = windows(load_demonstrations(args.demos, in_memory=True), args.horizon, args.angle,
                                args.actions, args.history)
    model = FlowMLP(obs.shape[1], chunks.shape[1])
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr)
    ema = [p.detach().clone() for p in model.parameters()]
    t0 = time.perf_counter()
    for _ in range(args.steps):
        b = torch.randint(len(obs), (args.batch,))
        x0, eps, t = chunks[b], torch.randn(args.batch, chunks.shape[1]), torch.sigmoid(torch.randn(args.batch))
        xt = (1 - t[:, None]) * x0 + t[:, None] * eps
        loss = ((model(obs[b], xt, t) - (eps - x0)) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            for e, p in zip(ema, model.parameters()):
                e.lerp_(p, 0.005)
    with torch.no_grad():
        for e, p in zip(ema, model.parameters()):
            p.copy_(e)
    train_s = time.perf_counter() - t0
    scores = evaluate(model, args.angle, range(args.first_seed, args.first_seed + args.seeds), args.horizon,
                      args.n_action, args.sampling_steps, args.max_steps, code, args.history)
    out = {"angle": args.angle, "actions": args.actions, "history": args.history, "windows": len(obs), "samples": args.steps * args.batch, "train_s": train_s,
           "final_loss": loss.item(), "score": float(np.mean(scores)),
           "score_sem": float(np.std(scores, ddof=1) / math.sqrt(len(scores))) if len(scores) > 1 else 0.0}
    print(f"angle {out['angle']}: {out['windows']} windows, {out['samples']} samples in {train_s:.0f} s, "
          f"loss {out['final_loss']:.4f}; score {out['score']:.3f} ± {out['score_sem']:.3f} on {len(scores)} seeds "
          f"(actions {args.actions}, history {args.history})")
    return out


if __name__ == "__main__":
    main()
