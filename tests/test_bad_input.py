"""Bad input is named: a missing key, a wrong shape or a wrong dtype gives an error naming the key
and what was expected, in ``act``, ``imagine`` and the loss (not a matmul error deep inside)."""
import re

import pytest
import torch
from tensordict import TensorDict

from awp_rl.modules import AdaWorldPolicy, AWPKeys, PixelPatchTokenizer
from awp_rl.objectives.awp_loss import AWPLoss

VIEWS = ("pixels", "pixels_wrist")
B = 2


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is faster, and the machine's cores are shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def policy() -> AdaWorldPolicy:
    torch.manual_seed(0)
    return AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8), with_force=True,
                                      keys=AWPKeys(views=VIEWS), num_steps=2)


def _td() -> TensorDict:
    g = torch.Generator().manual_seed(0)
    px = lambda: torch.randint(0, 256, (B, 2, 3, 32, 32), dtype=torch.uint8, generator=g)  # noqa: E731
    return TensorDict({"pixels": px(), "pixels_wrist": px(), ("next", "pixels"): px(), ("next", "pixels_wrist"): px(),
                       "state": torch.randn(B, 2, 2, generator=g), "force": torch.randn(B, 2, 6, generator=g),
                       ("next", "force"): torch.randn(B, 8, 6, generator=g),
                       "action": torch.randn(B, 8, 2, generator=g)}, batch_size=[B])


def _entry_points(policy):
    loss = AWPLoss(policy, p_action=0.5, generator=torch.Generator().manual_seed(0))
    return {"act": policy.act, "imagine": policy.imagine, "loss": loss}


# key -> the entry points that read it
READERS = {
    "pixels": ("act", "imagine", "loss"), "pixels_wrist": ("act", "imagine", "loss"),
    "state": ("act", "imagine", "loss"), "force": ("act", "imagine", "loss"),
    "action": ("imagine", "loss"), ("next", "pixels"): ("loss",), ("next", "pixels_wrist"): ("loss",),
    ("next", "force"): ("loss",),
}
CASES = [(key, entry) for key, entries in READERS.items() for entry in entries]


def _id(case):
    key, entry = case
    return f"{'.'.join(key) if isinstance(key, tuple) else key}-{entry}"


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_missing_key(policy, case):
    key, entry = case
    with pytest.raises(KeyError) as err:
        _entry_points(policy)[entry](_td().exclude(key))
    assert f"has no key {key!r}" in err.value.args[0]  # (str(KeyError) would re-quote the message)


def test_unread_keys_may_be_missing(policy):
    td = _td()
    policy.act(td.exclude("action", "next"))
    policy.imagine(td.exclude("next"))
    AWPLoss(policy, p_action=1.0)(td.exclude("next"))


# key, bad value, expected-shape text in the message
WRONG_SHAPES = [
    ("pixels", torch.zeros(B, 2, 32, 32, 3, dtype=torch.uint8), "[B, 2, 3, H, W]"),  # channels last
    ("pixels_wrist", torch.zeros(B, 1, 3, 32, 32, dtype=torch.uint8), "[B, 2, 3, H, W]"),  # too short a history
    ("state", torch.zeros(B, 2, 5), "[B, 1, 2]"),
    ("force", torch.zeros(B, 2, 3), "[B, 2, 6]"),
    ("force", torch.zeros(B, 1, 6), "[B, 2, 6]"),
    ("action", torch.zeros(B, 4, 2), "[B, 8, 2]"),
    ("action", torch.zeros(B, 8, 7), "[B, 8, 2]"),
    (("next", "pixels"), torch.zeros(B, 2, 1, 32, 32, dtype=torch.uint8), "[B, 2, 3, H, W]"),
    (("next", "force"), torch.zeros(B, 5, 6), "[B, 8, 6]"),
]


@pytest.mark.parametrize("key, value, expected", WRONG_SHAPES,
                         ids=[f"{_id((k, ''))}{tuple(v.shape)}" for k, v, _ in WRONG_SHAPES])
def test_wrong_shape(policy, key, value, expected):
    td = _td()
    td[key] = value
    for entry in READERS[key]:
        with pytest.raises(ValueError, match=re.escape(f"key {key!r}: expected shape {expected}")) as err:
            _entry_points(policy)[entry](td.clone())
        assert f"got {tuple(value.shape)}" in str(err.value)


WRONG_DTYPES = [
    ("pixels", torch.zeros(B, 2, 3, 32, 32, dtype=torch.int64), "uint8 or float"),
    ("state", torch.zeros(B, 2, 2, dtype=torch.int64), "floating-point"),
    ("force", torch.zeros(B, 2, 6, dtype=torch.int32), "floating-point"),
    ("action", torch.zeros(B, 8, 2, dtype=torch.int64), "floating-point"),
    (("next", "force"), torch.zeros(B, 8, 6, dtype=torch.bool), "floating-point"),
]


@pytest.mark.parametrize("key, value, expected", WRONG_DTYPES, ids=[f"{_id((k, ''))}{v.dtype}" for k, v, _ in WRONG_DTYPES])
def test_wrong_dtype(policy, key, value, expected):
    td = _td()
    td[key] = value
    for entry in READERS[key]:
        with pytest.raises(TypeError, match=re.escape(f"key {key!r}: expected") + ".*" + expected):
            _entry_points(policy)[entry](td.clone())


@pytest.mark.parametrize("key", ["state", "force", "pixels"])
def test_float64_input_is_converted_or_named(policy, key):
    td = _td()
    td[key] = td[key].double() / (255 if key == "pixels" else 1)
    try:
        out = policy.act(td)
    except (TypeError, ValueError) as err:  # refusing is fine if the key is named
        assert repr(key) in str(err)
    else:
        assert out["action"].dtype == torch.float32


def test_views_of_different_sizes_are_named(policy):
    td = _td()
    td["pixels_wrist"] = torch.zeros(B, 2, 3, 64, 64, dtype=torch.uint8)
    with pytest.raises(ValueError, match="pixels_wrist"):
        policy.act(td)


def test_image_size_error_names_the_key(policy):
    td = _td()
    td["pixels"] = torch.zeros(B, 2, 3, 30, 30, dtype=torch.uint8)
    with pytest.raises(ValueError, match="'pixels'"):
        policy.act(td)


def test_text_of_the_wrong_width_is_named():
    from dataclasses import replace

    from awp_rl.modules import ActionExpert, preset

    cfg = replace(preset("tiny").action_expert, text_pool_dim=16)
    policy = AdaWorldPolicy(None, ActionExpert(cfg), num_steps=2)
    td = TensorDict({"state": torch.randn(B, 2), "text_embedding": torch.randn(B, 5, 7)}, batch_size=[B])
    with pytest.raises(ValueError, match=re.escape("key 'text_embedding': expected shape [B, L, D] with D = [16]")):
        policy.act(td)
    td["text_embedding"] = torch.randn(B, 5, 16)
    assert policy.act(td)["action"].shape == (B, 8, 2)


def test_two_batch_dims_are_refused(policy):
    td = TensorDict({"pixels": torch.zeros(2, 3, 2, 3, 32, 32, dtype=torch.uint8)}, batch_size=[2, 3])
    with pytest.raises(ValueError, match=r"at most one batch dim, got batch_size \(2, 3\)"):
        policy.act(td)


def test_constructor_errors_are_named():
    from awp_rl.modules import ActionExpert, WorldModel, preset

    sizes = preset("tiny", latent_channels=48)
    with pytest.raises(ValueError, match="tokenizer gives 192 latent channels but the world model expects in_channels=48"):
        AdaWorldPolicy(WorldModel(sizes.world_model), tokenizer=PixelPatchTokenizer(8))
    with pytest.raises(ValueError, match="needs a tokenizer"):
        AdaWorldPolicy(WorldModel(sizes.world_model))
    with pytest.raises(TypeError, match="action must be a ActionExpert, got WorldModel"):
        AdaWorldPolicy(None, WorldModel(sizes.world_model))
    with pytest.raises(ValueError, match="at least one stream"):
        AdaWorldPolicy()
    with pytest.raises(ValueError, match="num_steps must be an int >= 1, got 0"):
        AdaWorldPolicy(None, ActionExpert(sizes.action_expert), num_steps=0)
    with pytest.raises(ValueError, match="AWPKeys.views must name at least one camera key"):
        AWPKeys(views=())
