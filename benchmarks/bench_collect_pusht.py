"""Time to collect PushT expert demonstrations into a memmap dataset (issue 3, acceptance 3).

    python benchmarks/bench_collect_pusht.py --episodes 200 --image-size 96

The scripted expert (plans on the simulator state) drives the pixel env through the full TorchRL
transform stack; every step is written to a ``LazyMemmapStorage`` with uint8 pixels. Prints the
wall time, episodes/s, steps/s, the expert's success rate and the dataset size on disk.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from awp_rl.builders import make_dataset


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = {"task": "pusht", "output_dir": tmp, "env": {"image_size": args.image_size},
               "data": {"n_episodes": args.episodes, "path": str(Path(tmp) / "demos")}}
        start = time.perf_counter()
        storage = make_dataset(cfg, progress=False)
        elapsed = time.perf_counter() - start
        data = storage[: len(storage)]
        steps = len(storage)
        episodes = data["episode"].unique().numel()
        ends = data["next", "done"].reshape(steps, -1).any(-1)
        success = data["next", "is_success"].reshape(steps, -1).any(-1)
        n_success = sum(bool(success[data["episode"] == e].any()) for e in data["episode"].unique())
        size = sum(f.stat().st_size for f in Path(tmp, "demos").rglob("*") if f.is_file())
    out = {"episodes": episodes, "steps": steps, "seconds": elapsed, "success": n_success / episodes,
           "bytes": size, "done_flags": int(ends.sum())}
    print(f"PushT demos at {args.image_size}², {args.threads} torch thread(s)")
    print(f"  {episodes} episodes, {steps} steps in {elapsed:.1f} s  "
          f"({episodes / elapsed:.2f} episodes/s, {steps / elapsed:.0f} steps/s)")
    print(f"  expert success {100 * out['success']:.1f} %, dataset {size / 2**20:.1f} MiB on disk")
    return out


if __name__ == "__main__":
    main()
