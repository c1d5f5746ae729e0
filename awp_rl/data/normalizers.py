"""Per-key normalisers with their statistics in buffers (saved in a model's ``state_dict``).

Min-max scaling maps each dimension's range to [-1, 1] (Diffusion Policy's convention for actions
and states); quantile scaling maps the 1st/99th percentiles to [-1, 1] and may clip outliers —
the paper uses it for the force stream, where min-max is unstable (AdaWorldPolicy, force
normalisation). A dimension with (near) zero range is mapped to 0 and back to its constant
value, never to NaN or inf.
"""
from __future__ import annotations

from typing import Mapping

import torch
from tensordict import NestedKey, TensorDictBase
from torch import nn

from awp_rl.data.storage import storage_data

__all__ = ["IdentityNormalizer", "MinMaxNormalizer", "QuantileNormalizer", "Normalizers", "NORMALIZERS"]

_EPS = 1e-6


def _flat(data: torch.Tensor) -> torch.Tensor:
    # [N, ..., D] -> [N*..., D]: statistics per last dimension
    data = torch.as_tensor(data)
    if data.ndim == 0:
        raise ValueError("need at least one sample dimension to compute statistics")
    data = data.reshape(-1, data.shape[-1]) if data.ndim > 1 else data.reshape(-1, 1)
    if data.shape[0] == 0:
        raise ValueError("cannot compute statistics from an empty tensor")
    return data.to(torch.float64)


def _quantile(flat: torch.Tensor, q: float) -> torch.Tensor:
    # linear interpolation between order statistics, per column (torch.quantile's default, but
    # without its input-size limit)
    ordered = flat.sort(0).values
    pos = q * (ordered.shape[0] - 1)
    lo, hi = int(pos // 1), min(int(pos // 1) + 1, ordered.shape[0] - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


class _AffineNormalizer(nn.Module):
    """``x -> (x - low) / (high - low) * 2 - 1`` per last dimension; zero-range dims map to 0."""

    def __init__(self, low: torch.Tensor | None = None, high: torch.Tensor | None = None, clip: bool = False):
        super().__init__()
        # without statistics: empty buffers, sized by load_state_dict
        low = torch.zeros(0) if low is None else torch.as_tensor(low, dtype=torch.float32)
        high = torch.zeros(0) if high is None else torch.as_tensor(high, dtype=torch.float32)
        if low.shape != high.shape:
            raise ValueError(f"low and high must have the same shape, got {tuple(low.shape)} and {tuple(high.shape)}")
        bad = (~torch.isfinite(low) | ~torch.isfinite(high)).reshape(-1)
        if bad.any():
            dims = bad.nonzero().squeeze(-1).tolist()
            raise ValueError(f"low and high must be finite, got non-finite statistics in dimension(s) {dims} "
                             f"(low {low.reshape(-1)[bad].tolist()}, high {high.reshape(-1)[bad].tolist()}); "
                             "remove NaN / inf samples from the data")
        if (high < low).any():
            raise ValueError("high must be >= low in every dimension")
        self.clip = clip
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # statistics of any size can be loaded into a normaliser built without them
        for name in ("low", "high"):
            value = state_dict.get(prefix + name)
            current = getattr(self, name)
            if value is not None and value.shape != current.shape:  # on the module's device, not the file's
                setattr(self, name, torch.empty(value.shape, dtype=torch.float32, device=current.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def _range(self) -> tuple[torch.Tensor, torch.Tensor]:
        span = self.high - self.low
        degenerate = span < _EPS
        return torch.where(degenerate, torch.ones_like(span), span), degenerate

    def _check(self, x: torch.Tensor) -> None:
        if self.low.numel() == 0:
            raise RuntimeError(f"{type(self).__name__}: no statistics (built without data and never loaded)")
        if self.low.numel() > 1 and x.shape[-1:] != self.low.shape[-1:]:  # would broadcast silently
            raise ValueError(f"{type(self).__name__}: statistics of {self.low.shape[-1]} dimensions for values of "
                             f"shape {tuple(x.shape)} (last dim {x.shape[-1] if x.dim() else '-'})")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        span, degenerate = self._range
        y = (x - self.low) / span * 2 - 1
        y = torch.where(degenerate, torch.zeros_like(y), y)
        return y.clamp(-1, 1) if self.clip else y

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        self._check(y)
        span, degenerate = self._range
        x = (y + 1) / 2 * span + self.low
        return torch.where(degenerate, (self.low + self.high) / 2 + torch.zeros_like(x), x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"dims={self.low.numel()}, clip={self.clip}"


class MinMaxNormalizer(_AffineNormalizer):
    """Maps each dimension's [min, max] to [-1, 1].

    >>> norm = MinMaxNormalizer.from_data(torch.tensor([[0.0, 5.0], [512.0, 5.0]]))
    >>> norm.normalize(torch.tensor([256.0, 5.0]))
    tensor([0., 0.])
    >>> norm.unnormalize(torch.tensor([1.0, 0.3]))
    tensor([512.,   5.])
    """

    @classmethod
    def from_data(cls, data: torch.Tensor, clip: bool = False) -> "MinMaxNormalizer":
        """Statistics over every dimension but the last of ``data`` ([N, ..., D])."""
        flat = _flat(data)
        return cls(flat.amin(0), flat.amax(0), clip=clip)


class QuantileNormalizer(_AffineNormalizer):
    """Maps each dimension's ``q_low``/``q_high`` quantiles (default 1st/99th percentile) to [-1, 1]
    (a dimension whose quantiles coincide but whose values do not — sparse spikes — by its min/max).

    Args:
        low, high: the quantile values per dimension.
        clip: clamp normalised values to [-1, 1] (outliers beyond the quantiles).

    >>> data = torch.cat([torch.linspace(0, 1, 101), torch.tensor([100.0])])[:, None]
    >>> norm = QuantileNormalizer.from_data(data, clip=True)
    >>> norm.normalize(torch.tensor([[100.0]]))
    tensor([[1.]])
    """

    @classmethod
    def from_data(
        cls, data: torch.Tensor, q_low: float = 0.01, q_high: float = 0.99, clip: bool = False
    ) -> "QuantileNormalizer":
        if not 0.0 <= q_low < q_high <= 1.0:
            raise ValueError(f"need 0 <= q_low < q_high <= 1, got q_low={q_low}, q_high={q_high}")
        flat = _flat(data)
        low, high = _quantile(flat, q_low), _quantile(flat, q_high)
        # a sparse dimension (non-zero in fewer steps than the quantiles reach, e.g. a contact force)
        # has equal quantiles: it falls back to its min / max instead of mapping every value to 0
        sparse = (high - low < _EPS) & (flat.amax(0) - flat.amin(0) >= _EPS)
        low, high = torch.where(sparse, flat.amin(0), low), torch.where(sparse, flat.amax(0), high)
        return cls(low, high, clip=clip)


class IdentityNormalizer(nn.Module):
    """Leaves values unchanged (same interface as the others).

    >>> IdentityNormalizer().normalize(torch.ones(2))
    tensor([1., 1.])
    """

    @classmethod
    def from_data(cls, data: torch.Tensor | None = None) -> "IdentityNormalizer":
        return cls()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


NORMALIZERS = {"minmax": MinMaxNormalizer, "quantile": QuantileNormalizer, "identity": IdentityNormalizer}


def _module_key(key: NestedKey) -> str:
    # ModuleDict names cannot contain "."; nested keys ("next", "force") become "next/force".
    return "/".join(key) if isinstance(key, tuple) else key


class Normalizers(nn.ModuleDict):
    """Normalisers keyed by data key, e.g. ``{"action": minmax, "state": minmax, "force": quantile}``.

    Nested keys are stored as ``"next/force"``; :meth:`normalize` / :meth:`unnormalize` accept a
    tensor (with its key) or a TensorDict (every key that has a normaliser is transformed, in a
    shallow copy). Windows of a key (``[B, T, D]``) use the per-step statistics of that key.

    Example:
        >>> from tensordict import TensorDict
        >>> data = TensorDict(action=torch.rand(100, 2) * 512, force=torch.randn(100, 6), batch_size=[100])
        >>> norms = Normalizers.from_data(data, spec={"action": "minmax", "force": "quantile"})
        >>> out = norms.normalize(data)
        >>> bool(out["action"].min() == -1), torch.allclose(norms.unnormalize(out)["action"], data["action"], atol=1e-3)
        (True, True)
    """

    def __init__(self, normalizers: Mapping[NestedKey, nn.Module] | None = None):
        super().__init__({_module_key(k): v for k, v in (normalizers or {}).items()})

    @classmethod
    def from_data(
        cls, data: TensorDictBase | Mapping[NestedKey, torch.Tensor], spec: Mapping[NestedKey, str | Mapping]
    ) -> "Normalizers":
        """Statistics from step-level data ([N, ...] per key).

        ``spec`` maps a key to ``"minmax"`` / ``"quantile"`` / ``"identity"`` or to a dict
        ``{"type": "quantile", "q_low": 0.01, "q_high": 0.99, "clip": True}``.
        """
        out = {}
        for key, how in spec.items():
            kwargs = dict(how) if isinstance(how, Mapping) else {"type": how}
            kind = kwargs.pop("type", None)
            if kind not in NORMALIZERS:
                raise ValueError(f"unknown normaliser {kind!r} for key {key!r}; choose one of {sorted(NORMALIZERS)}")
            value = data.get(key, None) if isinstance(data, TensorDictBase) else data.get(key)
            if value is None:
                raise KeyError(f"no data for key {key!r} to compute normalisation statistics")
            try:
                out[key] = NORMALIZERS[kind].from_data(torch.as_tensor(value).float(), **kwargs)
            except ValueError as err:
                raise ValueError(f"normalisation statistics of key {key!r}: {err}") from None
        return cls(out)

    @classmethod
    def from_storage(cls, storage, spec: Mapping[NestedKey, str | Mapping]) -> "Normalizers":
        """Statistics over every step of a TorchRL storage or replay buffer (see :meth:`from_data`)."""
        return cls.from_data(storage_data(storage), spec)

    @classmethod
    def from_spec(cls, spec: Mapping[NestedKey, str | Mapping]) -> "Normalizers":
        """Normalisers without statistics, to be filled by ``load_state_dict`` (e.g. from a checkpoint)."""
        out = {}
        for key, how in spec.items():
            kind = how.get("type") if isinstance(how, Mapping) else how
            if kind not in NORMALIZERS:
                raise ValueError(f"unknown normaliser {kind!r} for key {key!r}; choose one of {sorted(NORMALIZERS)}")
            clip = bool(how.get("clip", False)) if isinstance(how, Mapping) else False
            out[key] = NORMALIZERS[kind]() if kind == "identity" else NORMALIZERS[kind](clip=clip)
        return cls(out)

    def _get(self, key: NestedKey) -> nn.Module:
        name = _module_key(key)
        if name not in self:
            raise KeyError(f"no normaliser for key {key!r}; have {list(self.keys())}")
        return self[name]

    def normalize(self, data, key: NestedKey | None = None):
        """Normalise a tensor (given its ``key``) or every normalised key of a TensorDict."""
        return self._transform(data, key, "normalize")

    def unnormalize(self, data, key: NestedKey | None = None):
        """Inverse of :meth:`normalize`."""
        return self._transform(data, key, "unnormalize")

    def _transform(self, data, key, method):
        if key is not None:
            return getattr(self._get(key), method)(data)
        if not isinstance(data, TensorDictBase):
            raise TypeError("pass a TensorDict, or a tensor together with its key")
        out = data.copy()
        present = set(data.keys(include_nested=True, leaves_only=True))
        for name, module in self.items():
            k = tuple(name.split("/")) if "/" in name else name
            if k in present:
                out.set(k, getattr(module, method)(data.get(k)))
        return out

    def spec(self) -> dict[str, dict]:
        """The ``from_spec`` argument that rebuilds these normalisers (without statistics)."""
        kinds = {cls: name for name, cls in NORMALIZERS.items()}
        out = {}
        for name, module in self.items():
            kind = kinds.get(type(module))
            if kind is None:
                raise TypeError(f"normaliser {name!r} of type {type(module).__name__} has no registered kind")
            out[name] = {"type": kind, "clip": bool(getattr(module, "clip", False))}
        return out
