"""Training-step throughput: AWPLoss forward + backward + AdamW step, fp32 vs bf16 autocast.

    python benchmarks/bench_train_step.py                       # tiny and small, batch 32, 2 threads
    python benchmarks/bench_train_step.py --threads 1 --clock cpu --batch 64
    python benchmarks/bench_train_step.py --presets small paper --paper-depth 2   # + a paper-width slice
    python benchmarks/bench_train_step.py --presets small --batch 128 --dtypes bf16 --compile   # + torch.compile rows

For each preset and precision: samples/s, achieved TFLOP/s and its ratio to this machine's bf16
matmul peak, measured in the same process before and after the steps (best of both; the larger
of the ``--peak-sizes`` square matmuls). The FLOP count is ``FlopCounterMode`` on one step: the
matmul-like ops (linear layers, attention, convolutions; forward and backward), 2 FLOPs per
multiply-add, element-wise work excluded (see ``benchmarks/_common.py``).

Shapes are the PushT recipe's (``recipes/pusht/config.yaml``): 64² frames, pixel-patch tokenizer
of patch 8 (8x8x192 latents, 16 world-model tokens per frame), history 2, action horizon 16,
2 imagined frames, p_action 0.5 (the batch splits into a mode-I and a mode-II half). The loss's
generator is re-seeded before every step, so each step does exactly the same work.

``--compile`` measures every configuration a second time with the policy's blocks through
``torch.compile`` (``AdaWorldPolicy.compile_blocks``; dtype column ``<dtype>+compile``), same
process, same batch, and prints the compilation time (the first compiled step).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402


def build_step(preset: str, batch: int, bf16: bool, args):
    from awp_rl.objectives.awp_loss import AWPLoss

    wide = preset in ("paper", "paper_sim")
    policy = C.make_policy(preset, image_size=args.image_size, patch=args.patch, history=args.history,
                           future_frames=args.future_frames, horizon=16, with_force=args.force,
                           depth=args.paper_depth if wide else None)
    td = C.make_batch(policy, batch, args.image_size)
    gen = torch.Generator()
    loss_fn = AWPLoss(policy, p_action=args.p_action, generator=gen, mode_split=args.mode_split)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, fused=args.fused_adamw)

    def step():
        gen.manual_seed(0)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            total = C.total_loss(loss_fn(td))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    return policy, step


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--batch", type=int, nargs="+", default=[32], help="batch sizes to measure")
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--patch", type=int, default=8)
    parser.add_argument("--history", type=int, default=2)
    parser.add_argument("--future-frames", type=int, default=2)
    parser.add_argument("--force", action="store_true", help="add the force predictor (contact recipe)")
    parser.add_argument("--paper-depth", type=int, default=2,
                        help="blocks per stream when a preset is paper/paper_sim (a paper-width slice)")
    parser.add_argument("--p-action", type=float, default=0.5)
    parser.add_argument("--mode-split", choices=["bernoulli", "exact"], default="bernoulli",
                        help="AWPLoss mode_split (the generator is re-seeded every step either way)")
    parser.add_argument("--compile", action="store_true",
                        help="also measure each configuration with torch.compile'd blocks (compile_blocks)")
    parser.add_argument("--fused-adamw", action=argparse.BooleanOptionalAction, default=True,
                        help="torch's fused CPU AdamW kernel (default) or the per-parameter loop")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="clock of the ratios: wall (quiet machine) or process CPU time (1 thread, shared machine)")
    parser.add_argument("--peak-sizes", type=int, nargs="+", default=[2048, 4096])
    args = parser.parse_args(argv)
    threads = C.set_threads(args.threads)
    print(C.machine_line(threads))

    peak_before = C.matmul_peak(torch.bfloat16, args.peak_sizes)
    rows = []
    for preset in args.presets:
        for batch in args.batch:
            for dt in args.dtypes:
                policy, step = build_step(preset, batch, dt == "bf16", args)
                flops = C.count_flops(step)
                t = C.timeit(step, repeats=args.repeats, warmup=1)
                counts = C.token_counts(policy, args.image_size)
                n_params = sum(policy.parameter_counts().values())
                sec = t.clock(args.clock)
                rows.append([preset, dt, batch, counts, n_params / 1e6, flops / 1e9, sec, batch / sec,
                             flops / sec / 1e12, t.wall, t.cpu])
                if args.compile:
                    policy.compile_blocks()
                    start = time.perf_counter()
                    step()
                    compile_s = time.perf_counter() - start
                    print(f"{preset} {dt} batch {batch}: compiled in {compile_s:.0f} s wall (first step)", flush=True)
                    t = C.timeit(step, repeats=args.repeats, warmup=1)
                    sec = t.clock(args.clock)
                    rows.append([preset, f"{dt}+compile", batch, counts, n_params / 1e6, flops / 1e9, sec,
                                 batch / sec, flops / sec / 1e12, t.wall, t.cpu])
                del policy, step
    peak_after = C.matmul_peak(torch.bfloat16, args.peak_sizes)
    best = {n: min(peak_before[n], peak_after[n], key=lambda x: x.clock(args.clock)) for n in peak_before}
    peak, peak_n = C.peak_tflops(best, args.clock)
    fp32_peak, _ = C.peak_tflops(C.matmul_peak(torch.float32, [peak_n], repeats=2), args.clock)

    print(f"bf16 matmul peak ({args.clock} clock, best of {sorted(best)}): {peak:.3f} TFLOP/s at {peak_n}²; "
          f"fp32 at {peak_n}²: {fp32_peak:.3f} TFLOP/s")
    headers = ["preset", "dtype", "batch", "params M", "GFLOP/step", f"step s ({args.clock})", "samples/s",
               "TFLOP/s", "% bf16 peak", "wall s", "cpu s"]
    table_rows = [[p, dt, b, f"{m:.1f}", g, s, sps, tf, f"{100 * tf / peak:.1f}", w, c]
                  for p, dt, b, _, m, g, s, sps, tf, w, c in rows]
    print(C.table(headers, table_rows, title=f"AWPLoss fwd+bwd+AdamW (fused={args.fused_adamw}), {args.image_size}² frames, "
                                             f"patch {args.patch}, p_action {args.p_action}"))
    print("tokens per sample:", {r[0]: r[3] for r in rows})


if __name__ == "__main__":
    main()
