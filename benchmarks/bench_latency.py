"""Mode-I latency per action chunk (``AdaWorldPolicy.act``, batch 1) and the control rate it allows.

    python benchmarks/bench_latency.py                       # small, 2/5/10/20 steps, history 2 and 5
    python benchmarks/bench_latency.py --threads 1 --clock cpu --histories 2

Three models per row, with identical weights:
  - ``unmasked``: the default policy (``known_attends_known=False``); known tokens attend to the
    targets, so every Euler step runs every token through every block;
  - ``masked``: ``known_attends_known=True`` sampled WITHOUT the cache (``euler_sample`` over
    ``policy.velocity``), the same computation as the default but with the block mask;
  - ``cached``: the same masked model through ``policy.act`` (known tokens' keys/values computed
    once per chunk, only the action tokens run per step). Its outputs equal ``masked`` (tested in
    tests/test_known_token_cache.py); the ratio masked/cached is the caching speed-up;
  - ``cached+compile`` (with ``--compile``): ``cached`` after ``policy.compile_sampling()`` (the
    known-token pass and the per-step target pass through torch.compile, weights live; compiling
    happens in the warm-up call, its time is printed separately);
  - ``inference`` (with ``--inference``): ``masked.for_inference()``, the frozen deployment copy:
    bf16 weights, both passes compiled with the weights folded in (Inductor ``freezing``) and
    ``max_autotune`` (its own bf16 whatever the row's dtype).

Shapes are the PushT recipe's layout at the ``small`` preset's 64² frames (pixel-patch tokenizer of
patch 8: 16 world-model tokens per frame, action horizon 16; the main job renders 32²); ``--histories`` sets T_c (the recipe uses 2; the paper's PushT 5).
Control rate = ``--n-action-steps`` executed actions per chunk / latency (the recipe executes 8 of
the 16 planned actions, then replans), ignoring the env's own step time.
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402


def actors(policy, masked, td, steps: int, bf16: bool, compiled=None, inference=None):
    """Callables sampling one chunk: {"unmasked", "masked", "cached"} -> fn()."""
    from awp_rl.modules.sampler import euler_sample

    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)

    def act(model):
        def fn():
            with autocast():
                model.act(td.clone(False), num_steps=steps, generator=torch.Generator().manual_seed(0))
        return fn

    @torch.no_grad()
    def masked_uncached():
        with autocast():
            p = masked.prepare(td)
            flow = masked.flow(p, "act")
            out = euler_sample(lambda f, t: masked.velocity(f, t, p.state, p.text), flow, steps,
                               torch.Generator().manual_seed(0))
            return masked._unnorm("action", out["action"])

    fns = {"unmasked": act(policy), "masked": masked_uncached, "cached": act(masked)}
    if compiled is not None:
        fns["cached+compile"] = act(compiled)
    if inference is not None:
        fns["inference"] = act(inference)
    return fns


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--steps", type=int, nargs="+", default=[2, 5, 10, 20])
    parser.add_argument("--histories", type=int, nargs="+", default=[2, 5])
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--patch", type=int, default=8)
    parser.add_argument("--force", action="store_true", help="add the force predictor (contact recipe)")
    parser.add_argument("--n-action-steps", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    parser.add_argument("--compile", action="store_true", help="add the cached+compile column (torch.compile)")
    parser.add_argument("--inference", action="store_true",
                        help="add the inference column (for_inference(): bf16, frozen, compiled, max-autotune)")
    args = parser.parse_args(argv)
    threads = C.set_threads(args.threads)
    print(C.machine_line(threads))

    rows, tokens = [], {}
    for history in args.histories:
        kw = dict(image_size=args.image_size, patch=args.patch, history=history, with_force=args.force)
        policy = C.make_policy(args.preset, **kw).eval()
        masked = C.make_policy(args.preset, known_attends_known=True, **kw).eval()
        masked.load_state_dict(policy.state_dict())
        td = C.make_batch(policy, 1, args.image_size, future=False)[0]
        compiled = inference = None
        if args.compile:
            compiled = copy.deepcopy(masked).compile_sampling()
            start = time.perf_counter()
            compiled.act(td.clone(False), num_steps=2)
            print(f"T_c={history}: compile (first chunk) {time.perf_counter() - start:.1f} s wall")
        if args.inference:
            start = time.perf_counter()
            inference = masked.for_inference()
            inference.act(td.clone(False), num_steps=2)
            print(f"T_c={history}: for_inference() + compile (first chunk) {time.perf_counter() - start:.1f} s wall")
        tokens[history] = C.token_counts(policy, args.image_size)
        for dt in args.dtypes:
            for steps in args.steps:
                fns = actors(policy, masked, td, steps, dt == "bf16", compiled, inference)
                ms = {k: 1e3 * C.timeit(fn, repeats=args.repeats, warmup=1).clock(args.clock) for k, fn in fns.items()}
                extra = [ms[k] for k in ("cached+compile", "inference") if k in ms]
                best = min([ms["cached"], *extra])
                rows.append([history, dt, steps, ms["unmasked"], ms["masked"], ms["cached"], ms["masked"] / ms["cached"],
                             ms["unmasked"] / ms["cached"], *extra, 1e3 / best, args.n_action_steps * 1e3 / best])
    headers = ["T_c", "dtype", "steps", "unmasked ms", "masked ms", "cached ms", "masked/cached", "unmasked/cached"]
    headers += ["cached+compile ms"] if args.compile else []
    headers += ["inference ms"] if args.inference else []
    headers += ["chunks/s (best)", f"control Hz ({args.n_action_steps}/chunk, best)"]
    print(C.table(headers, rows, title=f"mode-I latency per chunk, {args.preset}, batch 1, {args.clock} clock"))
    for history, counts in tokens.items():
        print(f"tokens per sample at T_c={history}: {counts}  (cached: {counts.get('wm_known', 0) + counts.get('force_known', 0)} "
              f"known tokens once per chunk, {counts['action']} action tokens per step)")


if __name__ == "__main__":
    main()
