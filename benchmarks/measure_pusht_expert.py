"""Measure the scripted PushT expert: success rate, steps and wall time per episode.

Runs ``--episodes`` episodes on seeds ``--first-seed ..`` (default: the demonstration seeds from
``DEMO_SEED_OFFSET``, disjoint from the evaluation seeds 0..9999) and prints one line per episode
and a summary.

    python benchmarks/measure_pusht_expert.py --episodes 100
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from awp_rl.envs.pusht_expert import DEMO_SEED_OFFSET, PushTExpert, run_expert_episode


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=DEMO_SEED_OFFSET)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument(
        "--n-candidates", type=int, default=None, help="override PushTExpert(n_candidates=...)"
    )
    parser.add_argument("--quiet", action="store_true", help="print the summary only")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    kwargs = {} if args.n_candidates is None else dict(n_candidates=args.n_candidates)
    expert = PushTExpert(**kwargs)
    results = []
    t0 = time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        out = run_expert_episode(seed, max_steps=args.max_steps, expert=expert)
        results.append(out)
        if not args.quiet:
            print(
                f"seed {seed}: success={out['success']} steps={out['steps']} "
                f"max_coverage={max(out['coverage']):.3f} plans={expert.n_plans} time={out['seconds']:.2f}s",
                flush=True,
            )
    total = time.perf_counter() - t0

    success = np.array([r["success"] for r in results])
    steps = np.array([r["steps"] for r in results])
    seconds = np.array([r["seconds"] for r in results])
    summary = dict(
        episodes=len(results),
        success_rate=float(success.mean()),
        mean_steps=float(steps.mean()),
        mean_steps_success=float(steps[success].mean()) if success.any() else float("nan"),
        max_steps_success=int(steps[success].max()) if success.any() else -1,
        seconds_per_episode=float(seconds.mean()),
        total_seconds=total,
        failed_seeds=[args.first_seed + i for i in np.flatnonzero(~success)],
    )
    print(
        f"episodes {summary['episodes']} (seeds {args.first_seed}..{args.first_seed + args.episodes - 1}): "
        f"success {summary['success_rate']:.1%}, mean steps {summary['mean_steps']:.1f} "
        f"(successes {summary['mean_steps_success']:.1f}, max {summary['max_steps_success']}), "
        f"{summary['seconds_per_episode']:.2f} s/episode, total {summary['total_seconds']:.0f} s"
    )
    if summary["failed_seeds"]:
        print(f"failed seeds: {summary['failed_seeds']}")
    return summary


if __name__ == "__main__":
    main()
