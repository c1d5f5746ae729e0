"""Measure the scripted wiping expert in-domain and under each physical shift.

Prints, per condition: success rate over ``--episodes`` seeds, mean episode length, the mean
absolute wrist force/torque components over all steps of all episodes (the force profile), the
peak |Fz| and the hovering Fz at reset (the tool weight), then env steps/s unrendered and rendered. Controls show that force matters: the position-only
baseline (no force feedback) fails on a tilted board, and the expert with a nominal (unadapted)
tare fails with a heavier eraser.

    python benchmarks/measure_contact_expert.py            # 50 seeds, ~1-2 min on 2 CPU cores
    python benchmarks/measure_contact_expert.py --episodes 5
"""
from __future__ import annotations

import argparse
import time

import torch

from awp_rl.envs.contact import make_contact_env
from awp_rl.envs.contact_expert import ContactExpert

SHIFTS = {
    "in-domain": None,
    "tilt +10 deg": dict(tilt_deg=10.0),
    "tilt -10 deg": dict(tilt_deg=-10.0),
    "friction x2 (1.0)": dict(friction=1.0),
    "friction x0.5 (0.25)": dict(friction=0.25),
    "mass x3": dict(mass_scale=3.0),
    "mass x6": dict(mass_scale=6.0),
}
CONTROLS = {  # (label, shift, expert kwargs)
    "position-only, in-domain": (None, dict(force_feedback=False)),
    "position-only, tilt +10 deg": (dict(tilt_deg=10.0), dict(force_feedback=False)),
    "nominal tare, mass x3": (dict(mass_scale=3.0), dict(tare="nominal")),
    "nominal tare, mass x6": (dict(mass_scale=6.0), dict(tare="nominal")),
}


def evaluate(shift, episodes: int, max_steps: int, **expert_kwargs) -> dict:
    """Roll the expert out on seeds 0..episodes-1; return success, length and mean |F/T|."""
    env = make_contact_env(render=False, shift=shift, max_steps=max_steps)
    successes, lengths, abs_ft, hover_fz = [], [], [], []
    for seed in range(episodes):
        env.set_seed(seed)
        td = env.rollout(max_steps, ContactExpert(**expert_kwargs))
        successes.append(bool(td["next", "is_success"][-1]))
        lengths.append(td.shape[0])
        abs_ft.append(td["next", "force"].abs())  # [T, 6]
        hover_fz.append(td[0]["force"][2].item())  # at reset: the tool weight
    abs_ft = torch.cat(abs_ft)
    return dict(
        success=sum(successes) / episodes,
        length=sum(lengths) / episodes,
        mean_abs=abs_ft.mean(0).tolist(),
        peak_fz=abs_ft[:, 2].max().item(),
        hover_fz=sum(hover_fz) / episodes,
    )


def steps_per_second(render: bool, image_size: int, steps: int) -> float:
    env = make_contact_env(image_size=image_size, render=render, seed=0, max_steps=steps)
    env.rollout(5, ContactExpert())  # warm-up (renderer creation)
    start = time.perf_counter()
    td = env.rollout(steps, ContactExpert(), break_when_any_done=False)
    return td.shape[0] / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=200)
    args = parser.parse_args()

    start = time.perf_counter()
    columns = "|Fx|  |Fy|  |Fz|  |Tx|  |Ty|  |Tz|  peak|Fz|  hover Fz"
    header = f"{'condition':30s} {'success':>7s} {'len':>6s} {columns}"
    print(f"expert: ContactExpert(), {args.episodes} seeds, max_steps={args.max_steps}")
    print(header)
    rows = [(name, shift, {}) for name, shift in SHIFTS.items()]
    rows += [(name, shift, kw) for name, (shift, kw) in CONTROLS.items()]
    for i, (name, shift, kwargs) in enumerate(rows):
        if i == len(SHIFTS):
            print("controls (force matters):")
        r = evaluate(shift, args.episodes, args.max_steps, **kwargs)
        ft = " ".join(f"{v:5.2f}" for v in r["mean_abs"])
        peaks = f"{r['peak_fz']:6.2f}  {r['hover_fz']:8.2f}"
        print(f"{name:30s} {r['success']:7.0%} {r['length']:6.1f} {ft}  {peaks}")
    print(f"evaluation time: {time.perf_counter() - start:.1f} s")
    print(f"env steps/s unrendered: {steps_per_second(False, 64, 400):.0f}")
    for size in (64, 96):
        print(f"env steps/s rendered {size}x{size}, 2 cameras: {steps_per_second(True, size, 100):.0f}")


if __name__ == "__main__":
    main()
