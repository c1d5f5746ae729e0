"""Demonstrations: collection into TorchRL storages, public-format loaders, training windows, normalisers."""
from awp_rl.data.collect import collect_demonstrations, load_demonstrations
from awp_rl.data.loaders import load_lerobot, load_pusht_zarr
from awp_rl.data.normalizers import IdentityNormalizer, MinMaxNormalizer, Normalizers, QuantileNormalizer
from awp_rl.data.windows import WindowDataset, WindowKeys, WindowSampler, make_window_sampler

__all__ = [
    "IdentityNormalizer", "MinMaxNormalizer", "Normalizers", "QuantileNormalizer", "WindowDataset", "WindowKeys",
    "WindowSampler", "collect_demonstrations", "load_demonstrations", "load_lerobot", "load_pusht_zarr",
    "make_window_sampler",
]
