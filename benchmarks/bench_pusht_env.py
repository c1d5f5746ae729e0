"""Steps per second of the PushT pixel env through the full transform stack, per visual shift.

    python benchmarks/bench_pusht_env.py --steps 500 --image-size 96

Random actions (seeded), episodes reset when done or truncated (``step_and_maybe_reset``). Env
workers of a ParallelEnv run with one torch thread; ``--threads`` sets it here likewise.
"""
from __future__ import annotations

import argparse
import time

import torch

from awp_rl.envs.pusht import make_pusht_env


def bench(shift: str | None, steps: int, image_size: int, history: int) -> float:
    env = make_pusht_env(image_size=image_size, history=history, seed=0, shift=shift)
    actions = torch.rand(steps, 2, generator=torch.Generator().manual_seed(0)) * 512
    td = env.reset()
    start = time.perf_counter()
    for action in actions:
        _, td = env.step_and_maybe_reset(td.set("action", action))
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def bench_raw_gym(steps: int, image_size: int) -> float:
    """gym-pusht alone (pixels at ``image_size``), the floor under the TorchRL stack."""
    from gym_pusht.envs.pusht import PushTEnv as GymPushT

    env = GymPushT(obs_type="pixels", observation_width=image_size, observation_height=image_size)
    env.reset(seed=0)
    actions = (torch.rand(steps, 2, generator=torch.Generator().manual_seed(0)) * 512).double().numpy()
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, _, _ = env.step(action)
        if terminated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--history", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--shifts", nargs="*", default=["none", "texture", "light", "color"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"PushT pixels {args.image_size}², history {args.history}, {args.steps} random steps, "
          f"{args.threads} torch thread(s)")
    print(f"  raw gym-pusht    {bench_raw_gym(args.steps, args.image_size):8.1f} steps/s")
    for name in args.shifts:
        rate = bench(None if name == "none" else name, args.steps, args.image_size, args.history)
        print(f"  shift={name:<8s} {rate:8.1f} steps/s")


if __name__ == "__main__":
    main()
