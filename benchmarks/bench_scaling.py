"""How a bf16 training step's time and peak memory grow with tokens and with parameters.

    python benchmarks/bench_scaling.py                   # all sweeps, batch 8, 2 threads
    python benchmarks/bench_scaling.py --sweeps params --threads 1 --clock cpu

One training step = AWPLoss (p_action 0.5) forward + backward + AdamW under bf16 autocast, on
the PushT recipe's shapes unless a sweep changes them (``small``, 64² frames, pixel-patch
tokenizer of patch 8 -> 16 world-model tokens per frame and view, T_c 2, T_f 2, T_a 16):

  - ``history``: T_c = 1, 2, 4, 8 observed frames (known tokens);
  - ``future``: T_f = 1, 2, 4 imagined frames (mode-II target tokens);
  - ``image``: 32², 64², 128² frames (4, 16, 64 tokens per frame);
  - ``views``: 1, 2, 3 cameras (tokens of each view concatenated);
  - ``params``: tiny -> small -> a ``paper``-width slice (the paper preset's widths, D 2048 /
    832 / 832 with the force predictor, cut to ``--paper-depth`` blocks per stream).

Memory: every configuration runs in a fresh interpreter; "step peak" is the peak resident set
size (``getrusage`` ru_maxrss) over the warm-up step and the timed steps, minus the resident
size after building the model and the batch — activations, gradients, AdamW state and the
allocator's slack; "model" is parameter bytes (fp32). The last column is the local growth
exponent d log(time) / d log(x) between consecutive rows of a sweep (x = tokens per sample, or
parameters): 1 = linear, below 1 where a fixed per-step cost still dominates; under each table a
least-squares line (fixed cost + cost per token or per parameter) for time and memory.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402

SWEEPS = {
    "history": [dict(history=h) for h in (1, 2, 4, 8)],
    "future": [dict(future_frames=f) for f in (1, 2, 4)],
    "image": [dict(image_size=s) for s in (32, 64, 128)],
    "views": [dict(views=v) for v in (1, 2, 3)],
    "params": [dict(preset="tiny"), dict(preset="small"), dict(preset="paper", with_force=True, depth="paper_depth")],
}


def worker(cfg: dict) -> dict:
    """One configuration: build, warm up, time, measure the peak (run in its own process)."""
    from awp_rl.objectives.awp_loss import AWPLoss

    C.set_threads(cfg.pop("threads"))
    batch, repeats, clock = cfg.pop("batch"), cfg.pop("repeats"), cfg.pop("clock")
    image_size = cfg.get("image_size", 64)
    future = cfg.setdefault("future_frames", 2)
    cfg.setdefault("frame_stride", max(1, min(4, 16 // future)))
    policy = C.make_policy(cfg.pop("preset", "small"), history=cfg.pop("history", 2), horizon=16, **cfg)
    td = C.make_batch(policy, batch, image_size)
    gen = torch.Generator()
    loss_fn = AWPLoss(policy, p_action=0.5, generator=gen)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4, fused=True)

    def step():
        gen.manual_seed(0)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            total = C.total_loss(loss_fn(td))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    n_params = sum(p.numel() for p in policy.parameters())
    with C.rss_peak() as mem:
        t = C.timeit(step, repeats=repeats, warmup=1)
    flops = C.count_flops(step)
    counts = C.token_counts(policy, image_size)
    return {"seconds": t.clock(clock), "wall": t.wall, "cpu": t.cpu, "step_peak_mib": mem["delta_mib"],
            "maxrss_mib": mem["maxrss_mib"], "params": n_params, "tokens": counts, "gflop": flops / 1e9,
            "tokens_per_sample": sum(counts.values())}


def _line(points):
    """Least-squares (intercept, slope) of y over x."""
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    slope = sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else 0.0
    return my - slope * mx, slope


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", nargs="+", default=list(SWEEPS), choices=list(SWEEPS))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--paper-depth", type=int, default=2, help="blocks per stream of the paper-width slice")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    print(C.machine_line(args.threads))
    for sweep in args.sweeps:
        rows, prev, points = [], None, []
        for cfg in SWEEPS[sweep]:
            cfg = {k: (args.paper_depth if v == "paper_depth" else v) for k, v in cfg.items()}
            r = C.run_in_subprocess(__file__, {**cfg, "threads": args.threads, "batch": args.batch,
                                               "repeats": args.repeats, "clock": args.clock})
            x = r["params"] if sweep == "params" else r["tokens_per_sample"]
            slope = "" if prev is None else f"{math.log(r['seconds'] / prev[1]) / math.log(x / prev[0]):.2f}"
            prev = (x, r["seconds"])
            points.append((x, r["seconds"], r["step_peak_mib"]))
            label = ", ".join(f"{k}={v}" for k, v in cfg.items())
            rows.append([label, r["tokens_per_sample"], r["params"] / 1e6, r["gflop"], r["seconds"],
                         args.batch / r["seconds"], r["step_peak_mib"], r["params"] * 4 / 2**20, slope])
        headers = ["config", "tokens/sample", "params M", "GFLOP/step", f"step s ({args.clock})", "samples/s",
                   "step peak MiB", "model MiB", "time exponent"]
        print()
        print(C.table(headers, rows, title=f"sweep '{sweep}': bf16 training step, batch {args.batch}"))
        unit = "M parameters" if sweep == "params" else "tokens/sample"
        scale = 1e6 if sweep == "params" else 1.0
        (a, b), (c, d) = (_line([(x / scale, y[i]) for x, *y in points]) for i in (0, 1))
        print(f"least-squares lines: step = {a:.3f} s + {1e3 * b:.2f} ms per {unit.split('/')[0].rstrip('s')} "
              f"({unit}); step peak = {c:.0f} MiB + {d:.2f} MiB per {unit.split('/')[0].rstrip('s')}")


if __name__ == "__main__":
    main()
