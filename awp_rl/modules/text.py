"""T5 text conditioning, computed the way Cosmos-Predict2 computes it (REFERENCE.md §2).

The world model's cross-attention reads ``text_embedding`` ``[B, L, 1024]``: the last hidden
state of the T5-XXL (``t5-11b``) encoder over the prompt, tokenised with padding to exactly
``L = 512`` tokens and truncation, and set to zero at every padding position (Cosmos does not mask
its cross-attention; the zeros are what its networks were trained on). Embeddings are usually
precomputed once per task and stored with the data; :class:`T5TextEncoder` computes them from a
local copy of the encoder (``transformers``, the ``cosmos`` extra).
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Sequence

import torch
from torch import nn

from awp_rl._extras import require

COSMOS_TEXT_LENGTH = 512  # tokens per prompt (cosmos_predict2 and diffusers: max_sequence_length=512)


class T5TextEncoder(nn.Module):
    """A frozen T5 encoder and its tokenizer, loaded from a local folder: prompts -> ``[B, L, D]``.

    Args:
        path: a folder holding the encoder (``config.json`` + weights, as written by
            ``save_pretrained``); the tokenizer files are read from the same folder unless
            ``tokenizer_path`` is given. A pipeline folder with ``text_encoder/`` and
            ``tokenizer/`` sub-folders (diffusers' Cosmos layout) is recognised.
        tokenizer_path: a folder with the tokenizer files, if not ``path``.
        max_length: tokens per prompt (Cosmos: 512); shorter prompts are padded, longer truncated.
        dtype: dtype of the encoder weights (e.g. ``torch.bfloat16``); ``None`` keeps the saved one.
        device: where the encoder runs.

    Nothing is downloaded: the folders must exist (``local_files_only``).

    Example:
        >>> import tempfile, torch
        >>> from transformers import T5Config, T5EncoderModel, T5Tokenizer
        >>> folder = tempfile.mkdtemp()
        >>> vocab = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0), ("▁", -2.0), ("▁push", -1.0), ("▁t", -1.0)]
        >>> _ = T5Tokenizer(vocab=vocab, extra_ids=0).save_pretrained(folder)
        >>> T5EncoderModel(T5Config(vocab_size=6, d_model=8, d_kv=4, num_heads=2, num_layers=1, d_ff=16)
        ...                ).save_pretrained(folder)
        >>> encoder = T5TextEncoder(folder)
        >>> emb = encoder.encode(["push t", "push"])
        >>> emb.shape, bool((emb[0, 3:] == 0).all()), bool((emb[1, 2:] == 0).all())
        (torch.Size([2, 512, 8]), True, True)
    """

    def __init__(self, path: str | os.PathLike, *, tokenizer_path: str | os.PathLike | None = None,
                 max_length: int = COSMOS_TEXT_LENGTH, dtype: torch.dtype | None = None,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        transformers = require("transformers", "the T5 text encoder")
        if not isinstance(max_length, int) or max_length < 1:
            raise ValueError(f"T5TextEncoder: max_length must be a positive int, got {max_length!r}")
        model_dir, tok_dir = _folders(Path(path), None if tokenizer_path is None else Path(tokenizer_path))
        kwargs = {"local_files_only": True}
        if dtype is not None:  # transformers >= 4.56 calls it `dtype`, older releases `torch_dtype`
            kwargs["dtype" if _version(transformers) >= (4, 56) else "torch_dtype"] = dtype
        self.encoder = transformers.T5EncoderModel.from_pretrained(os.fspath(model_dir), **kwargs)
        self.encoder.eval().requires_grad_(False)
        if device is not None:
            self.encoder.to(device)
        self.tokenizer = transformers.AutoTokenizer.from_pretrained(os.fspath(tok_dir), local_files_only=True)
        self.max_length = max_length

    def train(self, mode: bool = True) -> "T5TextEncoder":
        """The frozen encoder stays in eval mode (no dropout) whatever mode a parent module is put in."""
        super().train(mode)
        self.encoder.eval()
        return self

    @property
    def dim(self) -> int:
        """Width D of the embeddings (T5-XXL / t5-11b: 1024)."""
        return self.encoder.config.d_model

    def tokenize(self, prompts: str | Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Token ids and attention mask, each ``[B, max_length]`` (padded, truncated as Cosmos does)."""
        prompts = _prompts(prompts)
        tokens = self.tokenizer(prompts, padding="max_length", max_length=self.max_length, truncation=True,
                                return_tensors="pt")
        lengths = [len(ids) for ids in self.tokenizer(prompts)["input_ids"]]
        too_long = [(i, n) for i, n in enumerate(lengths) if n > self.max_length]
        if too_long:
            warnings.warn(f"T5TextEncoder: prompts {[i for i, _ in too_long]} have {[n for _, n in too_long]} tokens; "
                          f"truncated to max_length={self.max_length}", UserWarning, stacklevel=2)
        return tokens["input_ids"], tokens["attention_mask"]

    @torch.no_grad()
    def encode(self, prompts: str | Sequence[str], return_mask: bool = False):
        """Prompts -> embeddings ``[B, max_length, D]``, zero past each prompt's last token.

        With ``return_mask`` also the bool mask ``[B, max_length]`` (True on real tokens).
        """
        ids, mask = self.tokenize(prompts)
        device = next(self.encoder.parameters()).device
        ids, mask = ids.to(device), mask.to(device)
        hidden = self.encoder(input_ids=ids, attention_mask=mask).last_hidden_state  # [B, L, D]
        mask = mask.bool()
        hidden = hidden.masked_fill(~mask[..., None], 0.0)  # Cosmos zeroes the padding positions
        return (hidden, mask) if return_mask else hidden

    def forward(self, prompts: str | Sequence[str]) -> torch.Tensor:
        return self.encode(prompts)


def _prompts(prompts: str | Sequence[str]) -> list[str]:
    if isinstance(prompts, str):
        return [prompts]
    prompts = list(prompts)
    bad = [type(p).__name__ for p in prompts if not isinstance(p, str)]
    if not prompts or bad:
        raise TypeError(f"T5TextEncoder: expected a string or a non-empty list of strings, got {bad or 'an empty list'}")
    return prompts


def _folders(path: Path, tokenizer_path: Path | None) -> tuple[Path, Path]:
    """(encoder folder, tokenizer folder); a pipeline folder's text_encoder/ and tokenizer/ are found."""
    if not path.is_dir():
        raise FileNotFoundError(f"T5TextEncoder: no folder at {os.fspath(path)!r} (expected a local T5 encoder "
                                "saved with save_pretrained; nothing is downloaded)")
    model_dir = path / "text_encoder" if (path / "text_encoder").is_dir() else path
    if tokenizer_path is None:
        tokenizer_path = path / "tokenizer" if (path / "tokenizer").is_dir() else path
    if not tokenizer_path.is_dir():
        raise FileNotFoundError(f"T5TextEncoder: no tokenizer folder at {os.fspath(tokenizer_path)!r}")
    return model_dir, tokenizer_path


def _version(module) -> tuple[int, int]:
    major, minor = module.__version__.split(".")[:2]
    return int(major), int("".join(ch for ch in minor if ch.isdigit()) or 0)
