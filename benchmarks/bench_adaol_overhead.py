"""Wall-clock per control step with and without AdaOL at the ``small`` preset (issue 4, acceptance 6).

    python benchmarks/bench_adaol_overhead.py --steps 96 --image-size 64 --threads 1

One process, one run per mode, the same PushT env (light shift), the same seeds and the same
planner noise; the chunk actor plans every ``--n-action-steps`` steps. Modes:

* ``frozen``: the chunk actor alone (no adaptation);
* ``adapt``: + :class:`~awp_rl.collectors.AdaOLHook` after every executed chunk: the transition's
  2 LoRA updates and its imagined-vs-real discrepancy (a mode-II sampling of ``--num-steps`` steps);
* ``adapt, no discrepancy``: the updates only (``log_interval=0``);
* ``adapt, discrepancy every 10``: the discrepancy on every 10th transition;
* ``adapt, 2-step discrepancy``: the discrepancy on every transition with 2 Euler steps;
* ``adapt, background``: the ``adapt`` work in a worker thread (``AdaOLHook(background=True)``),
  overlapped with the next chunk's planning and execution (the acting policy one chunk behind);
* ``adapt, background, discrepancy every 10``: the same with the discrepancy on every 10th transition.

The background modes need a second core: run with ``--threads 1`` (one torch thread for the
control loop, one for the worker) on a machine with two idle cores.

Every mode runs the same network: the LoRA adapters are in place (at their pre-trained values)
in the frozen mode too.

Also prints the time of one plan, one online update (forward + backward + step on the LoRA
parameters) and one discrepancy measurement. Figures on a shared machine are noisy.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import threading
import time

import torch
from torchrl.envs.utils import step_mdp

from awp_rl.collectors.actor import add_init_tracker, make_chunk_actor
from awp_rl.collectors.adaol import AdaOLHook
from awp_rl.envs.pusht import make_pusht_env
from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
from awp_rl.modules.lora import lora_parameter_count


class Timed:
    """Wrap a bound method and keep its call durations."""

    def __init__(self, obj, name):
        self.fn, self.times = getattr(obj, name), []
        setattr(obj, name, self)

    def __call__(self, *args, **kwargs):
        t = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.times.append(time.perf_counter() - t)
        return out


def run(policy, hook, *, steps: int, warmup: int, n_action_steps: int, image_size: int, seed: int) -> list[float]:
    """Per-step wall-clock of ``steps`` control steps (after ``warmup``), episodes reset on done."""
    env = add_init_tracker(make_pusht_env(image_size=image_size, history=policy.horizons.history, seed=seed,
                                          shift="light"))
    actor = make_chunk_actor(policy, n_action_steps, generator=torch.Generator().manual_seed(seed))
    if hook is not None:
        hook.reset()
    td, chunk, times = env.reset(), [], []
    for i in range(warmup + steps):
        t = time.perf_counter()
        td = env.step(actor(td))
        chunk.append(td.copy())
        done = bool(td["next", "done"].any())
        if hook is not None and (done or len(chunk) == n_action_steps):
            hook.observe(torch.stack(chunk))
        if done or len(chunk) == n_action_steps:
            chunk = []
        td = env.reset() if done else step_mdp(td, keep_other=True)
        if i >= warmup:
            times.append(time.perf_counter() - t)
    env.close()
    return times


def thread_speedup(fn, repeats: int = 3) -> float:
    """(time of ``fn`` twice, one after the other) / (time of ``fn`` in two threads at once)."""
    import threading

    fn()
    start = time.perf_counter()
    for _ in range(2 * repeats):
        fn()
    serial = time.perf_counter() - start

    def loop():
        for _ in range(repeats):
            fn()

    start = time.perf_counter()
    worker = threading.Thread(target=loop)
    worker.start()
    loop()
    worker.join()
    return serial / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=96, help="timed control steps per mode")
    parser.add_argument("--warmup", type=int, default=16)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--n-action-steps", type=int, default=8)
    parser.add_argument("--num-steps", type=int, default=10, help="Euler steps per plan and per imagination")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (more only contend on a shared machine)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = AdaWorldPolicy.from_preset("small", tokenizer=PixelPatchTokenizer(8), num_steps=args.num_steps)
    policy.eval()
    hook = AdaOLHook(policy, lr=5e-7, seed=args.seed)  # paper defaults: rank 16, first 4 blocks, 2 updates
    background = AdaOLHook(policy, lr=5e-7, seed=args.seed, background=True)  # the same adapters, a shadow learner
    lora, total = lora_parameter_count(policy)
    h = policy.horizons
    print(f"small preset: {total / 1e6:.1f} M parameters, LoRA {lora / 1e3:.0f} k ({100 * lora / total:.2f} %); "
          f"PushT {args.image_size}² light shift; T_c {h.history}, T_a {h.horizon}, T_f {h.future_frames}; "
          f"plan every {args.n_action_steps} steps, {args.num_steps} Euler steps; {args.threads} thread(s); "
          f"{args.steps} timed steps per mode")
    plan = Timed(policy, "act")
    update = Timed(hook, "update")
    measure = Timed(hook, "discrepancy")
    common = dict(steps=args.steps, warmup=args.warmup, n_action_steps=args.n_action_steps,
                  image_size=args.image_size, seed=args.seed)
    rows = []
    modes = (("frozen", None, None, None), ("adapt", hook, 1, None), ("adapt, no discrepancy", hook, 0, None),
             ("adapt, discrepancy every 10", hook, 10, None), ("adapt, 2-step discrepancy", hook, 1, 2),
             ("adapt, background", background, 1, None), ("adapt, background, discrepancy every 10", background, 10, None))
    for name, mode_hook, interval, disc_steps in modes:
        if mode_hook is not None:
            mode_hook.log_interval, mode_hook.discrepancy_steps = interval, disc_steps
        times = run(policy, mode_hook, **common)  # (run resets the hook: its counters count this mode)
        counts = {"updates": 0, "measurements": 0}
        if mode_hook is not None:
            mode_hook.wait()
            counts = mode_hook.counters
        rows.append((name, 1e3 * sum(times) / len(times), 1e3 * statistics.median(times),
                     counts["updates"], counts["measurements"]))
    background.close()
    base = rows[0][1]
    print(f"\n| mode | ms / control step (mean) | median | ratio to frozen | updates | discrepancy measurements |")
    print("|---|---|---|---|---|---|")
    for name, mean, median, n_up, n_me in rows:
        print(f"| {name} | {mean:.1f} | {median:.1f} | {mean / base:.3f} | {n_up} | {n_me} |")
    ms = lambda xs: 1e3 * statistics.median(xs) if xs else float("nan")  # noqa: E731
    full = measure.times[: rows[1][4]]  # the "adapt" mode's measurements ran with --num-steps
    # per executed chunk: n_action_steps env steps (median step of the frozen mode, a non-planning
    # step) + one plan [+ updates_per_sample updates + one measurement]; medians resist load drift
    if not (plan.times and update.times and full):
        print("\nno AdaOL transition completed in the timed steps (the ratios above did no adaptation): "
              "raise --steps (one transition needs T_c + T_a steps and the imagined frames after them)")
    else:
        chunk = args.n_action_steps * rows[0][2] / 1e3 + statistics.median(plan.times)
        upd = hook.updates_per_sample * statistics.median(update.times)
        print(f"\nratio from component medians (per chunk): adapt {(chunk + upd + statistics.median(full)) / chunk:.3f}, "
              f"no discrepancy {(chunk + upd) / chunk:.3f}")
    print(f"\none plan (mode I, {args.num_steps} steps): {ms(plan.times):.1f} ms;  one online update: "
          f"{ms(update.times):.1f} ms;  one discrepancy measurement ({args.num_steps} steps): {ms(full):.1f} ms (medians)")
    # how much two threads can overlap here: the ceiling of the background modes' gain
    a = torch.randn(1024, 1024)
    twin = copy.deepcopy(policy)
    obs = add_init_tracker(make_pusht_env(image_size=args.image_size, history=policy.horizons.history,
                                          seed=args.seed)).reset()
    mm = thread_speedup(lambda: [a @ a for _ in range(20)])
    plans = thread_speedup(lambda: (policy if threading.current_thread() is threading.main_thread() else twin).act(
        obs.clone(False), num_steps=args.num_steps))
    print(f"two threads at once vs one after the other: 1024² matmuls {mm:.2f}x, planning {plans:.2f}x "
          "(2.0 = two free cores)")


if __name__ == "__main__":
    main()
