"""Shared helpers of the benchmark scripts: timing, FLOP counting, the machine's matmul peak,
memory, policies and batches of the recipes' shapes, and a plain-text table.

Timing. Every figure is the best of ``repeats`` timed runs (the minimum is the least disturbed by
other processes). Two clocks are recorded: wall time (``time.perf_counter``) and this process's
CPU time (``time.process_time``). On a shared machine the wall clock includes the time the process
waits for a core; with one torch thread the CPU clock does not, so ratios between two CPU-clock
figures measured in the same run are the robust ones. With several threads CPU time adds up over
threads (OpenMP workers also spin while they wait), so use wall time there.

FLOPs. :func:`count_flops` runs the callable once under ``torch.utils.flop_counter.FlopCounterMode``:
it counts the matmul-like ops (mm, bmm, addmm, convolution, scaled-dot-product attention — the CPU
flash kernels with a formula added here — forward and backward) at 2 FLOPs per multiply-add; element-wise work (norms, activations, RoPE, the
optimiser) is not counted. "Achieved TFLOP/s" is that count over the measured time.
"""
from __future__ import annotations

import contextlib
import gc
import os
import resource
import statistics
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import torch


def set_threads(n: int) -> int:
    """Set torch's intra-op threads; returns the number in effect."""
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    torch.set_num_threads(n)
    return torch.get_num_threads()


@dataclass
class Timing:
    """Seconds per call: best and median over repeats, for the wall and the CPU clock."""

    wall: float
    cpu: float
    wall_median: float
    cpu_median: float
    repeats: int

    def clock(self, name: str) -> float:
        if name not in ("wall", "cpu"):
            raise ValueError(f"clock must be 'wall' or 'cpu', got {name!r}")
        return self.wall if name == "wall" else self.cpu


def timeit(fn: Callable[[], object], *, repeats: int = 3, warmup: int = 1, number: int = 1) -> Timing:
    """Time ``fn`` (``number`` calls per repeat) after ``warmup`` untimed calls."""
    if repeats < 1 or number < 1:
        raise ValueError(f"repeats and number must be >= 1, got {repeats}, {number}")
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(repeats):
        gc.collect()
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(number):
            fn()
        walls.append((time.perf_counter() - w0) / number)
        cpus.append((time.process_time() - c0) / number)
    return Timing(min(walls), min(cpus), statistics.median(walls), statistics.median(cpus), repeats)


def count_flops(fn: Callable[[], object]) -> int:
    """Matmul-like FLOPs of one call of ``fn`` (see the module docstring)."""
    from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

    aten = torch.ops.aten
    # FlopCounterMode has no formula for the CPU flash-attention kernels SDPA dispatches to (fp32, and
    # bf16 past blocks.MATH_ATTENTION_MAX_SCORES): without these they counted 0
    cpu_sdpa = {
        aten._scaled_dot_product_flash_attention_for_cpu:
            lambda q, k, v, *args, out_shape=None, **kwargs: sdpa_flop_count(q, k, v),
        aten._scaled_dot_product_flash_attention_for_cpu_backward:
            lambda grad, q, k, v, *args, out_shape=None, **kwargs: sdpa_backward_flop_count(grad, q, k, v),
    }
    counter = FlopCounterMode(display=False, custom_mapping=cpu_sdpa)
    with counter:
        fn()
    return int(counter.get_total_flops())


def matmul_peak(dtype: torch.dtype = torch.bfloat16, sizes: Sequence[int] = (1024, 2048, 4096),
                repeats: int = 3) -> dict[int, Timing]:
    """Seconds of one ``n x n @ n x n`` matmul per size (best of ``repeats``), current thread count."""
    out = {}
    for n in sizes:
        a = torch.randn(n, n).to(dtype)
        b = torch.randn(n, n).to(dtype)
        number = max(1, int(2e10 // (2 * n**3)))  # ~20 GFLOP per repeat
        out[n] = timeit(lambda: torch.mm(a, b), repeats=repeats, warmup=1, number=number)
        del a, b
    return out


def peak_tflops(timings: dict[int, Timing], clock: str) -> tuple[float, int]:
    """(best TFLOP/s over sizes, the size that gave it) from :func:`matmul_peak` timings."""
    best = max(timings, key=lambda n: 2 * n**3 / timings[n].clock(clock))
    return 2 * best**3 / timings[best].clock(clock) / 1e12, best


def maxrss_mib() -> float:
    """Peak resident set size of this process so far (``getrusage`` ru_maxrss), MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mib() -> float:
    """Current resident set size (``/proc/self/statm``), MiB."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


@contextlib.contextmanager
def rss_peak():
    """Peak resident memory reached inside the block above the resident memory at entry.

    Yields a dict filled on exit: ``{"delta_mib": ru_maxrss at exit - RSS at entry, "maxrss_mib": the
    process peak}``. ``ru_maxrss`` is a process-lifetime peak, so the delta is only meaningful when
    nothing before the block used more memory: run each configuration in a fresh process
    (:func:`run_in_subprocess`)."""
    gc.collect()
    result: dict[str, float] = {}
    before = current_rss_mib()
    yield result
    peak = maxrss_mib()
    result["delta_mib"] = max(0.0, peak - before)
    result["maxrss_mib"] = peak


def run_in_subprocess(script: str, config: dict, timeout: float = 900.0) -> dict:
    """Run ``script --worker '<json config>'`` in a fresh interpreter; return the JSON dict it prints
    on its last stdout line (how the benchmarks isolate peak-memory measurements)."""
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, script, "--worker", json.dumps(config)], capture_output=True, text=True,
                          timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {config} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def table(headers: Sequence[str], rows: Iterable[Sequence[object]], title: str | None = None) -> str:
    """A markdown table (also readable in a terminal)."""
    rows = [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"
    out = [] if title is None else [title, ""]
    out += [line(headers), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(r) for r in rows]
    return "\n".join(out)


def _fmt(c: object) -> str:
    if isinstance(c, float):
        if c == 0:
            return "0"
        if abs(c) >= 100:
            return f"{c:.0f}"
        if abs(c) >= 10:
            return f"{c:.1f}"
        if abs(c) >= 0.01:
            return f"{c:.2f}"
        return f"{c:.2e}"
    return str(c)


def machine_line(threads: int) -> str:
    """One line naming the torch build, threads and the load average (contention shows there)."""
    try:
        load = " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:  # pragma: no cover - non-Linux
        load = "n/a"
    return (f"torch {torch.__version__}, {threads} thread(s), cpu capability "
            f"{torch.backends.cpu.get_cpu_capability()}, {os.cpu_count()} logical CPUs, load average {load}")


# -- the recipes' shapes ----------------------------------------------------------------------
def make_policy(preset: str = "small", *, image_size: int = 64, patch: int = 8, views: int = 1,
                history: int | None = None, future_frames: int | None = None, horizon: int | None = None,
                frame_stride: int | None = None, with_force: bool = False, known_attends_known: bool = False,
                num_steps: int = 10, seed: int = 0, fusion: str = "mmsa", dtype: torch.dtype | None = None,
                depth: int | None = None, with_world_model: bool = True, with_action: bool = True):
    """An :class:`~awp_rl.modules.AdaWorldPolicy` of a preset with the PushT recipe's layout
    (``recipes/pusht/config.yaml``: pixel-patch tokenizer of patch 8, T_c 2, T_a 16, T_f 2, k 4) at
    the ``small`` preset's 64² frames (the main job renders 32², ``small`` imagines T_f 4), any of
    them overridable; ``depth`` keeps only that many blocks per stream (a
    slice of a wide preset, e.g. ``paper`` with 2 blocks)."""
    from dataclasses import replace

    from awp_rl.modules import ActionExpert, AdaWorldPolicy, ForcePredictor, PixelPatchTokenizer, WorldModel
    from awp_rl.modules.config import Horizons, preset as preset_sizes

    if image_size % (patch * 2):
        raise ValueError(f"image_size {image_size} must be divisible by 2 * patch = {2 * patch}")
    tokenizer = PixelPatchTokenizer(patch)
    base = preset_sizes(preset, latent_channels=tokenizer.latent_channels).horizons
    base = replace(base, history=2, horizon=16, future_frames=2, frame_stride=4) if preset in ("tiny", "small") else base
    horizons = Horizons(history=history or base.history, horizon=horizon or base.horizon,
                        future_frames=future_frames or base.future_frames,
                        frame_stride=frame_stride or base.frame_stride)
    keys = None
    if views > 1:
        from awp_rl.modules.policy import AWPKeys

        keys = AWPKeys(views=tuple(["pixels"] + [f"pixels_{i}" for i in range(1, views)]))
    torch.manual_seed(seed)
    sizes = preset_sizes(preset, latent_channels=tokenizer.latent_channels, action_dim=2, state_dim=2)
    cut = (lambda c: replace(c, depth=depth)) if depth is not None else (lambda c: c)
    if with_force and sizes.force_predictor is None:
        raise ValueError(f"preset {preset!r} has no force predictor")
    policy = AdaWorldPolicy(
        world_model=WorldModel(cut(sizes.world_model)) if with_world_model else None,
        action_expert=ActionExpert(cut(sizes.action_expert)) if with_action else None,
        force_predictor=ForcePredictor(cut(sizes.force_predictor)) if with_force else None,
        tokenizer=tokenizer, horizons=horizons, known_attends_known=known_attends_known, num_steps=num_steps,
        fusion=fusion, keys=keys)
    if dtype is not None:
        policy.to(dtype)
    return policy


def make_batch(policy, batch: int, image_size: int = 64, seed: int = 0, future: bool = True):
    """A random training/acting tensordict with every key ``policy`` (and ``AWPLoss``) reads."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    h = policy.horizons
    data = {}
    frames = lambda n: torch.randint(0, 256, (batch, n, 3, image_size, image_size), dtype=torch.uint8, generator=g)
    for view in policy.keys.views:
        data[view] = frames(h.history)
        if future:
            data[("next", view)] = frames(h.future_frames)
    data[policy.keys.state] = torch.randn(batch, h.history, 2, generator=g)
    data[policy.keys.action] = torch.randn(batch, h.horizon, 2, generator=g)
    if policy.has("force"):
        data[policy.keys.force] = torch.randn(batch, h.n_force_history, 6, generator=g)
        if future:
            data[("next", policy.keys.force)] = torch.randn(batch, h.horizon, 6, generator=g)
    return TensorDict(data, batch_size=[batch])


def token_counts(policy, image_size: int) -> dict[str, int]:
    """Tokens per sample of each stream, known and target, in both modes (for the tables)."""
    h = policy.horizons
    out = {}
    if policy.has("world_model"):
        cfg = policy.net("world_model").cfg
        side = image_size // policy.tokenizer.spatial_factor
        per_frame = (side // cfg.patch_size[1]) * (side // cfg.patch_size[2]) * len(policy.keys.views)
        tf = getattr(policy.tokenizer, "temporal_factor", 1)
        latent_frames = lambda n: n if tf == 1 else 1 + (n - 1) // tf  # causal temporal compression
        out["wm_known"] = per_frame * latent_frames(h.history)
        out["wm_future"] = per_frame * latent_frames(h.future_frames)
    if policy.has("action"):
        out["action"] = h.horizon
    if policy.has("force"):
        out["force_known"] = h.n_force_history
        out["force_future"] = h.horizon
    return out


def total_loss(losses) -> torch.Tensor:
    return sum(losses[k] for k in ("loss_action", "loss_world_model", "loss_force"))
