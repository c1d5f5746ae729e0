"""AWPLoss: masked flow matching over both modes. Mode I counts action tokens only, mode II future
tokens only; the flow convention is x_t = (1-t) x0 + t eps, v = eps - x0; keys are remappable."""
import pytest
import torch
from tensordict import TensorDict

from awp_rl.modules import ActionExpert, AdaWorldPolicy, AWPKeys, ForcePredictor, PixelPatchTokenizer, WorldModel, preset
from awp_rl.modules.sampler import expand_mask
from awp_rl.objectives.awp_loss import AWPLoss

B = 4
LOSSES = ("loss_action", "loss_world_model", "loss_force")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: one thread is faster, and the machine's cores are shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _make_policy(wm=True, act=True, force=True, keys=None, randomise=True) -> AdaWorldPolicy:
    torch.manual_seed(0)
    sizes = preset("tiny", latent_channels=48)
    policy = AdaWorldPolicy(WorldModel(sizes.world_model) if wm else None,
                            ActionExpert(sizes.action_expert) if act else None,
                            ForcePredictor(sizes.force_predictor) if force else None,
                            tokenizer=PixelPatchTokenizer(4) if wm else None, horizons=sizes.horizons,
                            keys=keys or AWPKeys())
    if randomise:
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for p in policy.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return policy


def _make_td(b=B, seed=2) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "pixels": torch.randint(0, 256, (b, 2, 3, 16, 16), dtype=torch.uint8, generator=g),
        ("next", "pixels"): torch.randint(0, 256, (b, 2, 3, 16, 16), dtype=torch.uint8, generator=g),
        "state": torch.randn(b, 2, 2, generator=g), "force": torch.randn(b, 2, 6, generator=g),
        ("next", "force"): torch.randn(b, 8, 6, generator=g), "action": torch.randn(b, 8, 2, generator=g),
    }, batch_size=[b])


def _loss(policy, p_action, seed=0, **kwargs) -> AWPLoss:
    return AWPLoss(policy, p_action=p_action, generator=torch.Generator().manual_seed(seed), **kwargs)


def _values(losses) -> dict[str, float]:
    return {k: losses[k].item() for k in LOSSES}


class _VelocityOffset:
    """Wraps ``policy.velocity``: adds ``offset`` to the velocity of the selected entries of a stream
    (``where(name, mask, x) -> bool tensor``), to see which entries the loss counts."""

    def __init__(self, policy, where, offset=100.0):
        # the class's own method, so that re-patching never stacks wrappers
        self.velocity, self.where, self.offset = type(policy).velocity.__get__(policy), where, offset

    def __call__(self, flow, t, state=None, text=None):
        out = self.velocity(flow, t, state, text)
        for name, (x, mask) in flow.items():
            sel = self.where(name, mask, x)
            if sel is not None:
                out[name] = out[name] + self.offset * sel.to(out[name].dtype)
        return out


def _known(names):
    return lambda name, mask, x: expand_mask(mask, x).expand_as(x) if name in names else None


def _targets(names):
    return lambda name, mask, x: (~expand_mask(mask, x)).expand_as(x) if name in names else None


def test_outputs_and_gradients():
    policy = _make_policy()
    losses = _loss(policy, 0.5)(_make_td())
    assert all(losses[k].shape == () and losses[k] > 0 for k in LOSSES)
    assert 0 < losses["fraction_act"] < 1
    sum(losses[k] for k in LOSSES).backward()
    for name in ("world_model", "action", "force"):
        grads = [p.grad for p in policy.net(name).parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name
    assert all(p.grad is None for p in policy.tokenizer.parameters())


def test_seeded_losses_are_reproducible():
    policy = _make_policy()
    td = _make_td()
    a, b, c = (_values(_loss(policy, 0.5, seed=s)(td)) for s in (3, 3, 4))
    assert a == b and a != c


def test_flow_convention_and_masked_mean(monkeypatch):
    """An oracle velocity (x_t - x0) / t gives zero loss iff x_t = (1-t) x0 + t eps and v = eps - x0;
    an error delta on every target entry gives exactly delta**2 (a mean over target entries)."""
    policy = _make_policy()
    flows = []
    real_flow = policy.flow
    monkeypatch.setattr(policy, "flow", lambda p, mode: flows.append(real_flow(p, mode)) or flows[-1])

    def oracle(delta):
        def velocity(flow, t, state=None, text=None):
            clean = flows[-1]
            return {n: (x - clean[n][0]) / t.view(-1, *([1] * (x.dim() - 1))) + delta * (~expand_mask(m, x))
                    for n, (x, m) in flow.items()}
        return velocity

    td = _make_td()
    for delta in (0.0, 0.5):
        monkeypatch.setattr(policy, "velocity", oracle(delta))
        for p_action in (1.0, 0.0):
            got = _values(_loss(policy, p_action, time_sampling="uniform")(td))
            counted = ["loss_action"] if p_action == 1 else ["loss_world_model", "loss_force"]
            for k in LOSSES:
                expected = delta**2 if k in counted else 0.0
                assert got[k] == pytest.approx(expected, abs=1e-4), (p_action, delta, k)


class TestModeOne:
    def test_world_model_and_force_losses_are_zero(self):
        losses = _loss(_make_policy(), 1.0)(_make_td())
        assert losses["loss_world_model"] == 0 and losses["loss_force"] == 0 and losses["loss_action"] > 0
        assert losses["fraction_act"] == 1

    def test_future_takes_no_part(self):
        policy = _make_policy()
        td = _make_td()
        base = _values(_loss(policy, 1.0)(td))
        other = td.clone()
        other["next", "pixels"] = 255 - other["next", "pixels"]
        other["next", "force"] = other["next", "force"] * 7
        assert _values(_loss(policy, 1.0)(other)) == base
        assert _values(_loss(policy, 1.0)(td.exclude("next"))) == base  # not even read

    def test_counts_action_tokens_only(self, monkeypatch):
        policy = _make_policy()
        td = _make_td()
        base = _values(_loss(policy, 1.0)(td))
        # in mode I every world-model and force token is known: offsets there change nothing
        monkeypatch.setattr(policy, "velocity", _VelocityOffset(policy, _known(["world_model", "force", "action"])))
        assert _values(_loss(policy, 1.0)(td)) == base
        monkeypatch.setattr(policy, "velocity", _VelocityOffset(policy, _targets(["action"])))
        assert _values(_loss(policy, 1.0)(td))["loss_action"] > base["loss_action"] + 100

    def test_padded_actions_are_excluded(self, monkeypatch):
        policy = _make_policy()
        td = _make_td()
        pad = torch.zeros(B, 8, dtype=torch.bool)
        pad[:, 5:] = True
        td["action_is_pad"] = pad
        base = _values(_loss(policy, 1.0)(td))

        def padded(name, mask, x):
            return pad[..., None].expand_as(x) if name == "action" else None

        monkeypatch.setattr(policy, "velocity", _VelocityOffset(policy, padded))
        assert _values(_loss(policy, 1.0)(td)) == base
        td["action_is_pad"] = torch.ones(B, 8, dtype=torch.bool)
        assert _loss(policy, 1.0)(td)["loss_action"] == 0


class TestModeTwo:
    def test_action_loss_is_zero(self):
        losses = _loss(_make_policy(), 0.0)(_make_td())
        assert losses["loss_action"] == 0 and losses["loss_world_model"] > 0 and losses["loss_force"] > 0
        assert losses["fraction_act"] == 0

    def test_counts_future_tokens_only(self, monkeypatch):
        policy = _make_policy()
        td = _make_td()
        base = _values(_loss(policy, 0.0)(td))
        # the action and the history are known in mode II
        monkeypatch.setattr(policy, "velocity", _VelocityOffset(policy, _known(["world_model", "force", "action"])))
        assert _values(_loss(policy, 0.0)(td)) == base
        for name in ("world_model", "force"):
            monkeypatch.setattr(policy, "velocity", _VelocityOffset(policy, _targets([name])))
            got = _values(_loss(policy, 0.0)(td))
            assert got[f"loss_{name}"] > base[f"loss_{name}"] + 100, name

    def test_the_action_is_an_input(self):
        policy = _make_policy()
        td = _make_td()
        base = _values(_loss(policy, 0.0)(td))
        other = td.clone()
        other["action"] = other["action"] + 1.0
        got = _values(_loss(policy, 0.0)(other))
        assert got["loss_world_model"] != base["loss_world_model"] and got["loss_force"] != base["loss_force"]


def test_mixed_modes_split_the_batch():
    policy = _make_policy()
    losses = _loss(policy, 0.5, seed=7)(_make_td(b=16))
    assert 0 < losses["fraction_act"] < 1
    assert all(losses[k] > 0 for k in LOSSES)


def test_weights_scale_the_losses():
    policy = _make_policy()
    td = _make_td()
    base = _values(_loss(policy, 0.5)(td))
    got = _values(_loss(policy, 0.5, action_weight=2.0, world_model_weight=0.5, force_weight=0.0)(td))
    assert got["loss_action"] == pytest.approx(2 * base["loss_action"])
    assert got["loss_world_model"] == pytest.approx(0.5 * base["loss_world_model"])
    assert got["loss_force"] == 0


def test_time_sampling():
    loss = _loss(_make_policy(randomise=False), 0.5)
    ln = loss.sample_time(20000, "cpu")
    loss.time_sampling = "uniform"
    un = loss.sample_time(20000, "cpu")
    assert 0 < ln.min() and ln.max() < 1 and 0 <= un.min() and un.max() <= 1
    assert ln.mean() == pytest.approx(0.5, abs=0.01) and un.mean() == pytest.approx(0.5, abs=0.01)
    # the logit-normal concentrates on mid noise levels: P(0.25 < t < 0.75) = 0.73 vs 0.5
    mid = lambda t: ((t > 0.25) & (t < 0.75)).float().mean().item()  # noqa: E731
    assert mid(ln) == pytest.approx(0.73, abs=0.02) and mid(un) == pytest.approx(0.5, abs=0.02)


def test_set_keys_remaps_every_input():
    keys = AWPKeys(views=("cam", "wrist_cam"), state="q", force="ft", action="chunk")
    policy = _make_policy(keys=keys)
    loss = _loss(policy, 0.5)
    td = _make_td()
    g = torch.Generator().manual_seed(9)
    remapped = TensorDict({"cam": td["pixels"], ("next", "cam"): td["next", "pixels"],
                           "wrist_cam": torch.randint(0, 256, td["pixels"].shape, dtype=torch.uint8, generator=g),
                           ("next", "wrist_cam"): torch.randint(0, 256, td["pixels"].shape, dtype=torch.uint8,
                                                                generator=g),
                           "q": td["state"], "ft": td["force"], ("next", "ft"): td["next", "force"],
                           "chunk": td["action"]}, batch_size=[B])
    assert set(loss.in_keys) == set(remapped.keys(True, True))
    assert all(loss(remapped)[k] > 0 for k in LOSSES)
    # set_keys on the loss alone (policy keys unchanged)
    loss.set_keys(action="other_chunk")
    with pytest.raises(KeyError, match="other_chunk"):
        loss(remapped)
    remapped["other_chunk"] = remapped["chunk"]
    assert loss(remapped)["loss_action"] > 0


@pytest.mark.parametrize("p_action", [0.0, 1.0])
def test_in_keys_are_what_the_loss_reads(p_action):
    policy = _make_policy()
    loss = _loss(policy, p_action)
    td = _make_td()
    needed = set(loss.in_keys)
    assert (("next", "pixels") in needed) == (p_action < 1)
    loss(td.select(*needed))
    for key in needed:
        with pytest.raises(KeyError):
            _loss(policy, p_action)(td.select(*needed).exclude(key))


def test_in_keys_without_action_expert():
    loss = _loss(_make_policy(act=False), 0.0)
    assert "action" not in loss.in_keys
    assert loss(_make_td().exclude("action"))["loss_world_model"] > 0


def test_constructor_errors_are_named():
    policy = _make_policy(randomise=False)
    with pytest.raises(ValueError, match=r"p_action must be in \[0, 1\], got 1.5"):
        AWPLoss(policy, p_action=1.5)
    with pytest.raises(ValueError, match="time_sampling"):
        AWPLoss(policy, time_sampling="cosine")
    with pytest.raises(ValueError, match="needs an action expert"):
        AWPLoss(_make_policy(act=False, randomise=False), p_action=0.5)
    with pytest.raises(ValueError, match="needs a world model or a force predictor"):
        AWPLoss(_make_policy(wm=False, force=False, randomise=False), p_action=0.5)
    with pytest.raises(TypeError, match="AdaWorldPolicy"):
        AWPLoss(torch.nn.Linear(2, 2))


@pytest.mark.parametrize("p_action,b", [(0.5, 8), (0.9, 64), (0.3, 5)])
def test_exact_mode_split_keeps_the_sizes_and_the_per_sample_probability(p_action, b):
    """``mode_split="exact"``: every draw puts floor or ceil of p*B samples in mode I, their mean is p*B,
    and over draws each sample is in mode I with probability p (the Bernoulli split varies far more)."""
    loss = _loss(_make_policy(randomise=False), p_action, mode_split="exact")
    draws = torch.stack([loss.sample_modes(b) for _ in range(2000)])  # [draws, B]
    counts = draws.sum(1)
    expected = p_action * b
    assert set(counts.tolist()) <= {int(expected), int(expected) + 1}
    assert counts.float().mean().item() == pytest.approx(expected, abs=0.05)
    assert draws.float().mean(0).sub(p_action).abs().max() < 0.05
    bernoulli = _loss(_make_policy(randomise=False), p_action)
    spread = torch.stack([bernoulli.sample_modes(b).sum() for _ in range(200)])
    assert len(set(spread.tolist())) > 2


def test_exact_mode_split_loss_counts_its_halves():
    """The loss of an exact split weights each mode by its share, like the Bernoulli split."""
    policy = _make_policy()
    losses = _loss(policy, 0.5, mode_split="exact")(_make_td(b=4))
    assert losses["fraction_act"].item() == 0.5
    assert all(losses[k].item() > 0 for k in LOSSES)
    with pytest.raises(ValueError, match="mode_split must be one of .* got 'half'"):
        _loss(policy, 0.5, mode_split="half")


def test_an_empty_batch_is_refused_by_name():
    """An empty batch crashed with a bare ZeroDivisionError (the fraction of mode-I samples)."""
    with pytest.raises(ValueError, match=r"AWPLoss: the batch holds no samples \(batch_size \[0\]\)"):
        _loss(_make_policy(randomise=False), 0.5)(_make_td()[:0])
