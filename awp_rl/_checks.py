"""Argument checks shared across the package (no heavy imports: the evaluation harness uses them too)."""
from __future__ import annotations

import numbers
from typing import Any


def is_int(value: Any) -> bool:
    """An integer (numpy ints too), not a bool (``True`` is an int to Python) nor a float (would be truncated).

    >>> is_int(3), is_int(True), is_int(2.0)
    (True, False, False)
    """
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def refuse_other_state_layout(saved_optimizer: dict, settings: list[dict], where: str) -> None:
    """ValueError when an optimiser state saved with ``amsgrad`` off is loaded into one with it on (or
    the reverse): the moments it keeps differ, and the first step would fail (``max_exp_avg_sq``)."""
    for i, (group, mine) in enumerate(zip(saved_optimizer.get("param_groups", []), settings)):
        if "amsgrad" in mine and bool(group.get("amsgrad", False)) != bool(mine["amsgrad"]):
            raise ValueError(f"{where}: param group {i} was saved with amsgrad={group.get('amsgrad')!r}, this optimiser "
                             f"has amsgrad={mine['amsgrad']!r} (another state layout); use the saved setting")


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU computes bf16 matmuls natively (oneDNN's AVX512-BF16 / AMX kernels). Without them
    (e.g. AVX2-only hosts) torch emulates bf16 and a matmul is ~90x slower than fp32, not faster."""
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def warn_slow_bf16(where: str) -> None:
    """A warning when ``where`` asks for bf16 on a CPU without native bf16 matmuls."""
    if not cpu_has_fast_bf16():
        import warnings

        import torch

        warnings.warn(f"{where}: this CPU has no native bf16 matmul (no AVX512-BF16 / AMX; torch reports "
                      f"{torch.backends.cpu.get_cpu_capability()}): bf16 is emulated here and ~90x slower "
                      "than fp32, not faster; use fp32", stacklevel=3)
