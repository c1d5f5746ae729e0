"""Normalisers: statistics, round trips, degenerate dimensions, state_dict, storages."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from awp_rl.data.normalizers import IdentityNormalizer, MinMaxNormalizer, Normalizers, QuantileNormalizer


def _data(n=1000, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        action=torch.rand(n, 2, generator=g) * 512,
        state=torch.cat([torch.rand(n, 1, generator=g) * 10 - 5, torch.full((n, 1), 3.0)], -1),  # dim 1 constant
        force=torch.randn(n, 6, generator=g) * torch.tensor([1, 2, 5, 0.1, 0.1, 0.1]),
        next=TensorDict(force=torch.randn(n, 6, generator=g), batch_size=[n]),
        batch_size=[n],
    )


def test_minmax_statistics_and_round_trip():
    data = _data()["action"]
    norm = MinMaxNormalizer.from_data(data)
    assert torch.equal(norm.low, data.amin(0)) and torch.equal(norm.high, data.amax(0))
    y = norm.normalize(data)
    assert torch.allclose(y.amin(0), torch.full((2,), -1.0)) and torch.allclose(y.amax(0), torch.ones(2))
    assert torch.allclose(norm.unnormalize(y), data, atol=1e-4)
    # windows [B, T, D] use the per-dimension statistics
    assert torch.allclose(norm.normalize(data.reshape(10, 100, 2)), y.reshape(10, 100, 2))


def test_quantile_statistics_clip_and_round_trip():
    force = _data()["force"]
    norm = QuantileNormalizer.from_data(force)
    assert torch.allclose(norm.low, torch.quantile(force, 0.01, dim=0), atol=1e-5)
    assert torch.allclose(norm.high, torch.quantile(force, 0.99, dim=0), atol=1e-5)
    y = norm.normalize(force)
    inside = ((y >= -1) & (y <= 1)).float().mean(0)
    assert (inside > 0.97).all() and (inside < 1.0).all()  # ~98 % inside, outliers beyond
    assert torch.allclose(norm.unnormalize(y), force, atol=1e-4)
    clipped = QuantileNormalizer.from_data(force, clip=True).normalize(force)
    assert clipped.abs().max() <= 1.0
    with pytest.raises(ValueError, match="q_low"):
        QuantileNormalizer.from_data(force, q_low=0.9, q_high=0.1)


@pytest.mark.parametrize("cls", [MinMaxNormalizer, QuantileNormalizer])
def test_zero_range_dimension_is_finite(cls):
    state = _data()["state"]
    norm = cls.from_data(state)
    y = norm.normalize(state)
    assert torch.isfinite(y).all() and (y[:, 1] == 0).all()
    back = norm.unnormalize(y)
    assert torch.isfinite(back).all() and torch.allclose(back[:, 1], torch.full((len(state),), 3.0))
    assert torch.isfinite(norm.unnormalize(torch.randn(5, 2))).all()


def test_identity():
    x = torch.randn(4, 3)
    norm = IdentityNormalizer.from_data(x)
    assert norm.normalize(x) is x and norm.unnormalize(x) is x


def test_normalizers_from_storage_live_in_a_model_state_dict():
    data = _data()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(2000))
    rb.extend(data)
    spec = {"action": "minmax", "state": "minmax", "force": {"type": "quantile", "clip": True}, ("next", "force"): "quantile"}
    norms = Normalizers.from_storage(rb, spec)
    assert isinstance(norms["force"], QuantileNormalizer) and norms["force"].clip
    out = norms.normalize(data)
    assert out["action"].min() == -1 and out["action"].max() == 1
    assert out["force"].abs().max() <= 1 and ("next", "force") in out.keys(include_nested=True)
    assert not torch.equal(out["next", "force"], data["next", "force"])
    assert torch.equal(data["action"], rb.storage[:]["action"])  # the input is not modified
    back = norms.unnormalize(out)
    assert torch.allclose(back["action"], data["action"], atol=1e-3)
    assert torch.allclose(norms.normalize(data["state"], key="state"), out["state"])

    class Model(nn.Module):
        def __init__(self, normalizers):
            super().__init__()
            self.normalizers = normalizers
            self.net = nn.Linear(2, 2)

    sd = Model(norms).state_dict()
    assert {"normalizers.action.low", "normalizers.force.high", "normalizers.next/force.low"} <= set(sd)
    fresh = Model(Normalizers.from_spec(spec))
    fresh.load_state_dict(sd)
    assert torch.equal(fresh.normalizers["action"].high, norms["action"].high)
    assert fresh.normalizers["force"].clip
    assert torch.allclose(fresh.normalizers.normalize(data)["force"], out["force"])


def test_errors_name_the_key():
    data = _data()
    with pytest.raises(KeyError, match="pixels_wrist"):
        Normalizers.from_data(data, {"pixels_wrist": "minmax"})
    with pytest.raises(ValueError, match="zscore"):
        Normalizers.from_data(data, {"action": "zscore"})
    with pytest.raises(KeyError, match="force"):
        Normalizers.from_data(data, {"action": "minmax"}).normalize(data["force"], key="force")


@pytest.mark.parametrize("cls", [MinMaxNormalizer, QuantileNormalizer])
def test_non_finite_statistics_are_refused(cls):
    """NaN or inf samples give non-finite statistics, refused with a ValueError naming the
    dimensions (NaN passes a ``high < low`` check); Normalizers names the key."""
    x = torch.tensor([[0.0, 1.0, 0.0], [float("nan"), 2.0, float("inf")], [10.0, 3.0, 1.0]])
    with pytest.raises(ValueError, match=r"non-finite statistics in dimension\(s\) \[0, 2\]"):
        cls.from_data(x)
    with pytest.raises(ValueError, match=r"key 'action'.*dimension\(s\) \[0, 2\]"):
        Normalizers.from_data({"action": x}, {"action": "minmax" if cls is MinMaxNormalizer else "quantile"})
    with pytest.raises(ValueError, match=r"dimension\(s\) \[1\]"):
        cls(torch.zeros(2), torch.tensor([1.0, float("nan")]))


@pytest.mark.filterwarnings("ignore:for .* copying from a non-meta parameter:UserWarning")
def test_loaded_statistics_stay_on_the_module_device():
    """Statistics resized by load_state_dict live on the normaliser's device (the model was moved
    before loading; "meta" stands in for "cuda"), not on the checkpoint's."""
    src = Normalizers.from_data(_data(), {"action": "minmax", "force": "quantile"})
    dst = Normalizers.from_spec(src.spec()).to("meta")
    dst.load_state_dict(src.state_dict())
    for name in ("action", "force"):
        assert dst[name].low.device.type == "meta" and dst[name].high.device.type == "meta"
        assert dst[name].low.shape == src[name].low.shape and dst[name].low.dtype == torch.float32
    cpu = Normalizers.from_spec(src.spec())
    cpu.load_state_dict(src.state_dict())
    assert torch.equal(cpu["force"].high, src["force"].high)


def test_quantile_keeps_a_sparse_dimension_and_statistics_must_fit_the_values():
    """A dimension non-zero in fewer steps than the quantiles reach (contact spikes) had equal quantiles
    and normalised every value to 0; it falls back to its min/max. Statistics of D dims applied to values
    of another last dim broadcast silently, and a normaliser never given statistics returned empty."""
    import pytest
    import torch

    from awp_rl.data.normalizers import MinMaxNormalizer, QuantileNormalizer

    data = torch.zeros(1000, 2)
    data[:, 0] = torch.linspace(-1, 1, 1000)
    data[::200, 1] = torch.tensor([24.0, 3.0, 8.0, 1.0, 12.0])  # 5 spikes in 1000 steps
    norm = QuantileNormalizer.from_data(data)
    assert norm.high[1] == 24.0 and norm.low[1] == 0.0
    spikes = norm.unnormalize(norm.normalize(data[::200]))
    torch.testing.assert_close(spikes[:, 1], data[::200, 1])
    assert norm.high[0] < 1.0  # a dense dimension keeps its quantiles
    with pytest.raises(ValueError, match="statistics of 2 dimensions"):
        norm.normalize(torch.zeros(4, 1))
    with pytest.raises(RuntimeError, match="no statistics"):
        MinMaxNormalizer().normalize(torch.zeros(4, 1))
