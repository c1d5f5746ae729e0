"""The trainer (awp_rl/training.py) and the recipe builders (awp_rl/builders.py)."""
from __future__ import annotations

import csv

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import TensorStorage

from awp_rl import builders as B
from awp_rl.checkpoint import CheckpointError, load_checkpoint
from awp_rl.modules.tokenizers import ConvAutoencoderTokenizer
from awp_rl.training import Trainer, ema_with_warmup, fit_tokenizer, make_logger, train_tokenizer

SIZE = 32


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: on a shared 2-core machine more threads only contend."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _cfg(**over):
    cfg = OmegaConf.create({
        "seed": 0,
        "env": {"name": "pusht", "image_size": SIZE},
        "tokenizer": {"kind": "pixel_patch", "patch": 8},
        "model": {"preset": "tiny", "horizons": {"history": 2, "horizon": 8, "future_frames": 2, "frame_stride": 4}},
        "loss": {"p_action": 0.5},
        "optim": {"lr": 1e-3, "decay_steps": 0.5},
        "train": {"batch_size": 8, "steps": 6},
    })
    cfg.merge_with_dotlist([f"{k}={v}" for k, v in over.items()])
    return cfg


def _storage(n_episodes: int = 3, length: int = 20, seed: int = 0) -> TensorStorage:
    """Step-level demos whose actions follow the state (a learnable map) and pixels encode the step."""
    g = torch.Generator().manual_seed(seed)
    n = n_episodes * length
    state = torch.rand(n, 2, generator=g) * 512
    pixels = (torch.arange(n) % 256).to(torch.uint8)[:, None, None, None].expand(n, 3, SIZE, SIZE).clone()
    data = TensorDict({
        "episode": torch.arange(n_episodes).repeat_interleave(length),
        "pixels": pixels, "state": state, "action": 512 - state,
        "next": TensorDict({"pixels": pixels.roll(-1, 0)}, [n]),
    }, [n])
    return TensorStorage(data)


def _trainer(cfg, storage, tmp_path=None, logger=None, steps=None, checkpoint_every=0):
    norms = B.make_normalizers(cfg, storage)
    policy = B.make_policy(cfg, normalizers=norms)
    loss = B.make_loss(cfg, policy)
    opt = B.make_optimizer(cfg, policy.parameters())
    torch.manual_seed(123)
    return Trainer(policy, loss, B.make_sampler(cfg, storage), opt, steps=steps or int(cfg.train.steps),
                   scheduler=B.make_scheduler(cfg, opt), ema_decay=0.9, log_every=1, progress=False,
                   checkpoint_dir=None if tmp_path is None else tmp_path / "ckpt", logger=logger,
                   checkpoint_every=checkpoint_every)


# ------------------------------------------------------------------------------------- schedule
def test_paper_schedule_constant_then_linear_to_one_percent():
    cfg = _cfg(**{"train.steps": 10, "optim.decay_steps": 4, "optim.lr": 0.5})
    opt = B.make_optimizer(cfg, [torch.nn.Parameter(torch.zeros(1))])
    sched = B.make_scheduler(cfg, opt)
    lrs = []  # the lr each of the 10 steps trains with
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[:6] == [0.5] * 6  # constant for total - decay_steps steps
    assert all(a > b for a, b in zip(lrs[5:], lrs[6:]))  # then decaying over the last 4 steps
    assert lrs[-1] == pytest.approx(0.005)  # the last step trains at 1 % of the initial lr
    assert lrs[6:] == pytest.approx([0.5 * (1 - 0.99 * k / 4) for k in (1, 2, 3, 4)])


def test_one_decay_step_trains_the_last_step_at_the_final_lr():
    cfg = _cfg(**{"train.steps": 5, "optim.decay_steps": 1, "optim.lr": 1.0})
    opt = B.make_optimizer(cfg, [torch.nn.Parameter(torch.zeros(1))])
    sched = B.make_scheduler(cfg, opt)
    lrs = []
    for _ in range(5):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs == pytest.approx([1.0, 1.0, 1.0, 1.0, 0.01])


def test_schedule_rejects_bad_values():
    with pytest.raises(ValueError, match="decay_steps"):
        B.ConstantThenLinear(total_steps=5, decay_steps=6)
    with pytest.raises(ValueError, match="final"):
        B.ConstantThenLinear(total_steps=5, decay_steps=2, final=0.0)


def test_ema_warmup_then_decay():
    avg, cur = [torch.zeros(1)], [torch.ones(1)]
    fn = ema_with_warmup(0.5)
    fn(avg, cur, torch.tensor(100))  # past the warm-up: plain decay 0.5
    assert avg[0].item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="decay"):
        ema_with_warmup(1.0)


# -------------------------------------------------------------------------------------- builders
def test_builders_take_dicts_dataclasses_and_sizes():
    from dataclasses import dataclass, field

    @dataclass
    class Model:
        preset: str = "tiny"
        sizes: dict = field(default_factory=lambda: {"action_expert": {"dim": 32}})

    @dataclass
    class Cfg:
        model: Model = field(default_factory=Model)
        tokenizer: dict = field(default_factory=lambda: {"kind": "pixel_patch", "patch": 8})

    policy = B.make_policy(Cfg())
    assert policy.net("action").cfg.dim == 32
    assert policy.net("world_model").cfg.in_channels == 192
    with pytest.raises(ValueError, match="model.sizes.action_expert"):
        B.make_policy({"model": {"sizes": {"action_expert": {"width": 3}}}})
    with pytest.raises(ValueError, match="env.name"):
        B.make_policy({"env": {"name": "atari"}})
    with pytest.raises(ValueError, match="no force sensor"):
        B.make_policy({"model": {"with_force": True}})


def test_contact_policy_has_force_and_two_views():
    policy = B.make_policy({"env": {"name": "contact"}, "tokenizer": {"kind": "pixel_patch", "patch": 8}})
    assert policy.has("force") and policy.keys.views == ("pixels", "pixels_wrist")
    assert policy.net("action").cfg.in_channels == 3
    assert not B.make_policy({"env": {"name": "contact"}, "model": {"with_force": False}}).has("force")


def test_sampler_seeds_differ_per_rank():
    storage = _storage()
    a = B.make_sampler(_cfg(), storage, rank=0).sample()
    b = B.make_sampler(_cfg(), storage, rank=1).sample()
    a2 = B.make_sampler(_cfg(), storage, rank=0).sample()
    assert torch.equal(a["state"], a2["state"]) and not torch.equal(a["state"], b["state"])
    assert a["pixels"].shape == (8, 2, 3, SIZE, SIZE) and a["next", "pixels"].shape == (8, 2, 3, SIZE, SIZE)


# --------------------------------------------------------------------------------------- trainer
def test_trainer_lowers_the_loss_and_ema_is_what_is_saved(tmp_path):
    cfg = _cfg(**{"train.steps": 40, "loss.p_action": 1.0})
    trainer = _trainer(cfg, _storage(), tmp_path)
    first = trainer.train().history
    assert first[-1][0] == 40
    start = sum(v for _, v in first[:5]) / 5
    end = sum(v for _, v in first[-5:]) / 5
    assert end < 0.8 * start, (start, end)
    raw = trainer.policy.state_dict()
    ema = trainer.eval_policy.state_dict()
    key = next(k for k in raw if "action" in k and k.endswith("final_layer.linear.weight"))
    assert not torch.equal(raw[key], ema[key])
    loaded, payload = load_checkpoint(tmp_path / "ckpt" / "last.pt")
    assert torch.equal(loaded.state_dict()[key], ema[key])
    assert payload["extra"]["step"] == 40


def test_resume_continues_exactly(tmp_path):
    """3 steps + checkpoint + a fresh trainer resuming for 3 more == 6 uninterrupted steps."""
    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})
    straight = _trainer(cfg, storage)
    straight_hist = straight.train().history

    log_dir = tmp_path / "logs"
    first = _trainer(cfg, storage, tmp_path, logger=make_logger("csv", log_dir), steps=3)
    first.train()
    # a run that went on past the checkpoint and was killed: its extra log rows must go
    first.logger.log_scalar("train/loss", 99.0, step=4)
    second = _trainer(cfg, storage, tmp_path, logger=make_logger("csv", log_dir))
    assert second.resume() and second.step == 3
    resumed_hist = second.train().history
    assert [s for s, _ in resumed_hist] == [4, 5, 6]
    assert [v for _, v in resumed_hist] == pytest.approx([v for s, v in straight_hist if s > 3], rel=1e-5)
    for (k, a), b in zip(straight.policy.state_dict().items(), second.policy.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), k
    rows = list(csv.reader((log_dir / "train" / "scalars" / "train" / "loss.csv").read_text().splitlines()))
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4, 5, 6]  # one curve, no duplicated step
    assert 99.0 not in [float(r[1]) for r in rows]


def test_resume_refuses_another_configuration(tmp_path):
    storage = _storage()
    _trainer(_cfg(**{"train.steps": 2}), storage, tmp_path).train()
    other = _trainer(_cfg(**{"train.steps": 2, "model.num_steps": 3}), storage, tmp_path)
    with pytest.raises(CheckpointError, match="num_steps"):
        other.resume()
    assert not _trainer(_cfg(), storage, tmp_path / "elsewhere").resume()


def test_bf16_autocast_and_clipping_run():
    cfg = _cfg(**{"train.steps": 2})
    storage = _storage()
    norms = B.make_normalizers(cfg, storage)
    policy = B.make_policy(cfg, normalizers=norms)
    opt = B.make_optimizer(cfg, policy.parameters())
    trainer = Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=2, bf16=True,
                      grad_clip=1e-3, ema_decay=None, progress=False)
    before = [p.detach().clone() for p in trainer.params]
    summary = trainer.train()
    assert summary.final_loss == summary.final_loss  # finite, not NaN
    # AdamW's step is ~lr per weight regardless of the clip; the clip bounds what feeds the moments
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.params))
    assert trainer.eval_policy is policy


def test_trainer_rejects_bad_arguments():
    policy = B.make_policy(_cfg())
    opt = B.make_optimizer(_cfg(), policy.parameters())
    with pytest.raises(ValueError, match="log_every"):
        Trainer(policy, B.make_loss(_cfg(), policy), None, opt, steps=1, log_every=0)
    with pytest.raises(ValueError, match="no trainable parameters"):
        B.make_optimizer(_cfg(), [torch.nn.Parameter(torch.zeros(1), requires_grad=False)])
    with pytest.raises(ValueError, match="logger backend"):
        make_logger("neptune", "/tmp")


def test_fused_adamw_is_opt_in_and_steps_like_the_default():
    params = [torch.nn.Parameter(torch.linspace(-1, 1, 7)) for _ in range(2)]
    default = B.make_optimizer({"optim": {"lr": 1e-2}}, [params[0]])
    fused = B.make_optimizer({"optim": {"lr": 1e-2, "fused": True}}, [params[1]])
    assert not default.defaults["fused"] and fused.defaults["fused"]
    for _ in range(3):
        for p, opt in zip(params, (default, fused)):
            opt.zero_grad()
            (p ** 2).sum().backward()
            opt.step()
    torch.testing.assert_close(params[0], params[1], rtol=1e-5, atol=1e-6)
    assert not torch.equal(params[0].detach(), torch.linspace(-1, 1, 7))


# torch's own Inductor import (torch.utils.mkldnn) warns about torch.jit.script_method, and Dynamo reads
# the .grad of the activations it takes as graph inputs (non-leaf tensors)
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
@pytest.mark.filterwarnings("ignore:The .grad attribute of a Tensor that is not a leaf Tensor:UserWarning")
def test_compiled_blocks_train_like_eager_and_keep_the_ema_eager():
    """``Trainer(compile=True)``: the same steps as eager (losses and weights within float reassociation),
    through the compiled blocks, while the EMA copy keeps eager ones; ``compile_blocks(False)`` restores eager."""
    from awp_rl.modules.fusion import run_blocks

    cfg = _cfg(**{"train.steps": 3, "loss.mode_split": "exact",  # one block per stream: compiles faster
                  "model.sizes.world_model.depth": 1, "model.sizes.action_expert.depth": 1})
    storage = _storage()
    runs = {}
    for compile in (False, True):
        policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
        opt = B.make_optimizer(cfg, policy.parameters())
        torch.manual_seed(123)
        trainer = Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=3,
                          ema_decay=0.9, log_every=1, progress=False, compile=compile)
        runs[compile] = (trainer, [v for _, v in trainer.train().history])
    (eager, eager_hist), (compiled, compiled_hist) = runs[False], runs[True]
    assert compiled.policy._full_blocks is not run_blocks and compiled.eval_policy._full_blocks is run_blocks
    assert compiled_hist == pytest.approx(eager_hist, rel=1e-4)
    for (k, a), b in zip(eager.policy.state_dict().items(), compiled.policy.state_dict().values()):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5, msg=k)
    compiled.policy.compile_blocks(False)
    assert compiled.policy._full_blocks is run_blocks


def test_compile_needs_a_fixed_mode_split():
    cfg = _cfg()  # mode_split bernoulli, p_action 0.5: the halves change size every step
    policy = B.make_policy(cfg)
    with pytest.raises(ValueError, match=r"mode_split='bernoulli'.*loss.mode_split=exact"):
        Trainer(policy, B.make_loss(cfg, policy), None, B.make_optimizer(cfg, policy.parameters()), steps=1,
                compile=True)


# ------------------------------------------------------------------------------------- tokenizer
def test_tokenizer_training_lowers_reconstruction_and_is_cached(tmp_path):
    g = torch.Generator().manual_seed(0)
    n = 64
    # frames with a bright square at a random place: structure an autoencoder can learn
    pixels = torch.zeros(n, 3, 16, 16, dtype=torch.uint8)
    for i, (y, x) in enumerate(torch.randint(0, 12, (n, 2), generator=g).tolist()):
        pixels[i, :, y:y + 4, x:x + 4] = 255
    storage = TensorStorage(TensorDict({"pixels": pixels, "episode": torch.zeros(n, dtype=torch.long)}, [n]))
    torch.manual_seed(0)
    tok = ConvAutoencoderTokenizer(latent_channels=4, downsample=4, base_channels=8)
    losses = train_tokenizer(tok, storage, steps=60, batch_size=16, lr=3e-3, progress=False)
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5
    assert not any(p.requires_grad for p in tok.parameters())
    z = tok.encode(pixels[:32][:, None])
    assert z.mean().abs() < 0.2 and (z.std() - 1).abs() < 0.3  # calibrated latents
    path = tmp_path / "tok.pt"
    tok2 = ConvAutoencoderTokenizer(latent_channels=4, downsample=4, base_channels=8)
    tok2, info = fit_tokenizer(tok2, storage, path, steps=3, batch_size=4, progress=False)
    assert info["trained"] and path.is_file()
    tok3 = ConvAutoencoderTokenizer(latent_channels=4, downsample=4, base_channels=8)
    tok3, info = fit_tokenizer(tok3, storage, path, steps=3, batch_size=4, progress=False)
    assert info["loaded"] and torch.equal(tok3.encoder[0][0].weight, tok2.encoder[0][0].weight)


def test_fit_tokenizer_retrains_a_damaged_saved_tokenizer(tmp_path):
    """A saved tokenizer whose weights had changed on disk (or a truncated file) was reused — or
    crashed torch.load — instead of being trained again."""
    n = 16
    pixels = torch.randint(0, 255, (n, 3, 16, 16), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    storage = TensorStorage(TensorDict({"pixels": pixels, "episode": torch.zeros(n, dtype=torch.long)}, [n]))
    def tok():
        torch.manual_seed(0)  # the same initial weights each time
        return ConvAutoencoderTokenizer(latent_channels=4, downsample=4, base_channels=8)

    path = tmp_path / "tok.pt"
    trained, info = fit_tokenizer(tok(), storage, path, steps=2, batch_size=4, progress=False)
    assert info["trained"]
    saved = torch.load(path, weights_only=True)
    key = sorted(saved["state_dict"])[0]
    saved["state_dict"][key] = saved["state_dict"][key] + 1.0
    torch.save(saved, path)
    with pytest.warns(UserWarning, match="fail their checksum"):
        again, info = fit_tokenizer(tok(), storage, path, steps=2, batch_size=4, progress=False)
    assert info["trained"] and torch.equal(again.state_dict()[key], trained.state_dict()[key])
    assert fit_tokenizer(tok(), storage, path, steps=2, batch_size=4, progress=False)[1]["loaded"]  # replaced
    saved = torch.load(path, weights_only=True)
    del saved["crc32"]  # a file saved before the checksum: reused
    torch.save(saved, path)
    assert fit_tokenizer(tok(), storage, path, steps=2, batch_size=4, progress=False)[1]["loaded"]
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.warns(UserWarning, match="cannot read the saved tokenizer"):
        assert fit_tokenizer(tok(), storage, path, steps=2, batch_size=4, progress=False)[1]["trained"]


# ------------------------------------------------------------------------- review fixes (train)
def test_make_trainer_null_disables_ema_and_clipping(tmp_path):
    """``train.ema_decay: null`` / ``train.grad_clip: null`` disable the EMA / clipping (as the Trainer
    documents None); the defaults 0.999 / 1.0 apply only when the keys are absent."""
    storage = _storage()
    for over, ema, clip in (({"train.ema_decay": None, "train.grad_clip": None}, False, None), ({}, True, 1.0)):
        cfg = _cfg(**{"output_dir": str(tmp_path)})
        for k, v in over.items():
            OmegaConf.update(cfg, k, v)
        policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
        trainer = B.make_trainer(cfg, policy, storage)
        assert (trainer.ema is not None) is ema and trainer.grad_clip == clip, over


def test_trainer_refuses_a_negative_grad_clip():
    """A negative (or NaN) grad_clip would scale the gradients by a negative factor: refused by value."""
    policy = B.make_policy(_cfg())
    opt = B.make_optimizer(_cfg(), policy.parameters())
    for clip in (-1.0, float("nan")):
        with pytest.raises(ValueError, match=rf"grad_clip must be >= 0.*got {clip}"):
            Trainer(policy, B.make_loss(_cfg(), policy), None, opt, steps=1, grad_clip=clip)
    assert Trainer(policy, B.make_loss(_cfg(), policy), None, opt, steps=1, grad_clip=0).grad_clip is None


def test_resume_with_another_world_size_reseeds_the_sampler_and_loss_generators(tmp_path):
    """Resuming a checkpoint of another world size draws fresh windows (not the run's first ones again)
    and reseeds a loss generator too, not only the global RNG."""
    from awp_rl.checkpoint import read_checkpoint, save_checkpoint

    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})
    first = _trainer(cfg, storage, tmp_path, steps=3)
    seen, sample = [], first.sampler.sample
    first.sampler.sample = lambda: seen.append(sample()) or seen[-1]
    first.train()
    payload = read_checkpoint(tmp_path / "ckpt" / "last.pt")  # as if written by 2 processes
    state = payload["extra"]["trainer"]
    state["rng"], state["world_size"] = state["rng"] * 2, 2
    save_checkpoint(tmp_path / "ckpt" / "last.pt", first.eval_policy, extra=payload["extra"])
    second = _trainer(cfg, storage, tmp_path)
    second.loss_module.generator = torch.Generator().manual_seed(5)
    assert second.resume() and second.step == 3
    assert not torch.equal(second.sampler.sample()["state"], seen[0]["state"])
    assert not torch.equal(second.loss_module.generator.get_state(), torch.Generator().manual_seed(5).get_state())


def test_runs_of_other_seeds_resumed_with_another_world_size_draw_apart(tmp_path):
    """The fresh streams of a resume with another world size mix in the run's seeds: two runs of other
    ``seed`` resumed at the same step drew the same windows and noise from there on."""
    from awp_rl.checkpoint import read_checkpoint, save_checkpoint

    storage, draws = _storage(), {}
    for seed in (0, 1):
        cfg = _cfg(**{"seed": seed, "train.steps": 6})
        torch.manual_seed(seed)
        first = _trainer(cfg, storage, tmp_path / str(seed), steps=3)
        first.sampler.generator.manual_seed(seed * 1000)
        first.train()
        payload = read_checkpoint(tmp_path / str(seed) / "ckpt" / "last.pt")
        state = payload["extra"]["trainer"]
        state["rng"], state["world_size"] = state["rng"] * 2, 2  # as if written by 2 processes
        save_checkpoint(tmp_path / str(seed) / "ckpt" / "last.pt", first.eval_policy, extra=payload["extra"])
        second = _trainer(cfg, storage, tmp_path / str(seed))
        second.sampler.generator.manual_seed(seed * 1000)
        torch.manual_seed(seed)
        assert second.resume()
        draws[seed] = (second.sampler.sample()["state"], torch.randn(4))
    assert not torch.equal(draws[0][0], draws[1][0]) and not torch.equal(draws[0][1], draws[1][1])


def test_tokenizer_cache_needs_the_same_training_settings_and_data(tmp_path):
    """A cached tokenizer is reused only with the same lr, batch size, seed, keys and data (step count and a
    CRC of a few frames); any other one retrains. Through make_trained_tokenizer: other frames of the same size."""
    def storage(value):
        pixels = torch.full((32, 3, 16, 16), value, dtype=torch.uint8)
        return TensorStorage(TensorDict({"pixels": pixels, "episode": torch.zeros(32, dtype=torch.long)}, [32]))

    def tok():
        torch.manual_seed(0)
        return ConvAutoencoderTokenizer(latent_channels=4, downsample=4, base_channels=8)

    path, data = tmp_path / "tok.pt", storage(0)
    base = {"steps": 2, "batch_size": 4, "lr": 1e-3, "seed": 0, "keys": ("pixels",), "progress": False}
    assert fit_tokenizer(tok(), data, path, **base)[1]["trained"]
    assert fit_tokenizer(tok(), data, path, **base)[1]["loaded"]
    for over in ({"lr": 0.5}, {"batch_size": 8}, {"seed": 7}, {"keys": ("pixels", "pixels_wrist")}):
        assert fit_tokenizer(tok(), data, path, **{**base, **over})[1]["trained"], over
        assert fit_tokenizer(tok(), data, path, **base)[1]["trained"]  # back to base: retrained again
    assert fit_tokenizer(tok(), storage(255), path, **base)[1]["trained"]  # same size, other frames
    cfg = {"seed": 0, "output_dir": str(tmp_path / "run"), "env": {"name": "pusht"},
           "tokenizer": {"kind": "conv_autoencoder", "latent_channels": 4, "downsample": 4, "base_channels": 8,
                         "train": {"steps": 2, "batch_size": 4}}}
    t1 = B.make_trained_tokenizer(cfg, storage(0), progress=False)
    t2 = B.make_trained_tokenizer(cfg, storage(255), progress=False)
    assert not torch.equal(t1.latent_mean, t2.latent_mean)


def test_diffusion_actor_replans_like_the_other_rows_without_n_action_steps(monkeypatch):
    """With eval.n_action_steps unset, the DiffusionActor row and run_evaluation share one default,
    max(1, horizon // 2) (it was 8 for the baseline: another replan cadence, and horizon < 8 raised)."""
    import awp_rl.evaluation as E

    cfg = _cfg(**{"model.horizons.horizon": 4, "model.horizons.frame_stride": 2, "env.block_pose_in_state": True,
                  "baselines.diffusion_actor.enabled": True, "baselines.diffusion_actor.steps": 1,
                  "baselines.diffusion_actor.num_steps": 2, "baselines.diffusion_actor.hidden": 8,
                  "baselines.diffusion_actor.depth": 1})
    methods = B.make_methods(cfg, policy=object(), storage=_storage())
    passed = {}
    monkeypatch.setattr(E, "evaluate_suite", lambda *args, **kwargs: passed.update(kwargs) or [])
    B.run_evaluation(cfg, methods, progress=False)
    assert methods["DiffusionActor (low-dim)"].policy.replan_interval == passed["n_action_steps"] == 2


def test_trainer_without_dist_info_takes_the_policys_device():
    """Without ``dist_info`` the Trainer's device is the policy's (bf16 autocast follows it: a policy on
    another device is not run under CPU autocast); "meta" stands in for "cuda"."""
    import awp_rl.training as T

    cfg = _cfg(**{"train.steps": 1, "train.progress": "false"})
    storage = _storage()
    policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
    assert B.make_trainer(cfg, policy, storage).dist.device == torch.device("cpu")
    trainer = T.Trainer(policy.to("meta"), B.make_loss(cfg, policy), B.make_sampler(cfg, storage),
                        torch.optim.SGD(policy.parameters(), lr=0.0), steps=1, ema_decay=None, progress=False)
    assert trainer.dist.device.type == "meta"


def test_resume_takes_this_runs_learning_rate(tmp_path):
    """A run resumed with another ``optim.lr`` (e.g. lower after a divergence) trains at that lr on the
    current schedule, with a warning naming both; the same lr resumes silently (as before)."""
    import warnings

    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})
    _trainer(cfg, storage, tmp_path, steps=3).train()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = _trainer(cfg, storage, tmp_path)
        assert same.resume()
    lower = _trainer(_cfg(**{"train.steps": 6, "optim.lr": 1e-4}), storage, tmp_path)
    with pytest.warns(UserWarning, match=r"base learning rate\(s\) \[0.0001\] instead of the checkpoint's \[0.001\]"):
        assert lower.resume() and lower.step == 3
    fn = lower.scheduler.lr_lambdas[0]
    assert lower.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * fn(3))
    assert same.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * fn(3))
    lower.train()
    assert lower.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * fn(6))


def test_checkpoint_every_without_a_checkpoint_dir_writes_nothing():
    """checkpoint_dir=None means no checkpoint is written, checkpoint_every included (the periodic save
    used to raise at step checkpoint_every, after that step's training time was spent)."""
    cfg = _cfg(**{"train.steps": 4})
    trainer = _trainer(cfg, _storage(), checkpoint_every=2)
    summary = trainer.train()
    assert summary.steps == 4 and [s for s, _ in summary.history] == [1, 2, 3, 4]
    with pytest.raises(ValueError, match="no checkpoint_dir"):
        trainer.save()  # an explicit save without a path still says why


def test_a_train_call_that_trains_nothing_leaves_the_checkpoint_as_it_is(tmp_path):
    """Trainer.train's final save happens only when this call trained steps (or there is no
    checkpoint yet): a run whose checkpoint is already at ``steps`` used to rewrite last.pt with its
    own checkpoint_extra (another run's labels on the old weights)."""
    from awp_rl.checkpoint import read_checkpoint

    cfg, storage = _cfg(), _storage()
    first = _trainer(cfg, storage, tmp_path, steps=2)
    first.checkpoint_extra = {"label": "run A"}
    first.train()
    path = tmp_path / "ckpt" / "last.pt"
    before = path.read_bytes()
    again = _trainer(cfg, storage, tmp_path, steps=2)
    again.checkpoint_extra = {"label": "run B"}
    assert again.resume() and again.step == 2
    summary = again.train()
    assert summary.steps == summary.start_step == 2
    assert path.read_bytes() == before and read_checkpoint(path)["extra"]["label"] == "run A"
    # more steps: trained here, so saved (with this run's extra)
    more = _trainer(cfg, storage, tmp_path, steps=3)
    more.checkpoint_extra = {"label": "run C"}
    assert more.resume()
    more.train()
    assert read_checkpoint(path)["extra"]["step"] == 3 and read_checkpoint(path)["extra"]["label"] == "run C"
    # nothing to train and no checkpoint yet: the initial weights are still written, as before
    empty = _trainer(cfg, storage, tmp_path / "fresh", steps=1)
    empty.steps = 0  # a Trainer of no steps (the recipes' make_scheduler refuses train.steps=0)
    empty.train()
    assert read_checkpoint(tmp_path / "fresh" / "ckpt" / "last.pt")["extra"]["step"] == 0


def test_zero_train_steps_is_refused_naming_train_steps():
    """make_scheduler names train.steps (it used to fall through ``0 or default`` into
    ConstantThenLinear's 'need total_steps >= 1')."""
    cfg = _cfg()
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    with pytest.raises(ValueError, match=r"train\.steps=0"):
        B.make_scheduler(_cfg(**{"train.steps": 0}), opt)
    with pytest.raises(ValueError, match=r"train\.steps=0"):
        B.make_scheduler(cfg, opt, 0)  # an explicit 0 is not "the config's steps"
    assert B.make_scheduler(cfg, opt, 4).lr_lambdas[0].total_steps == 4


def test_a_policy_without_world_model_drops_it_from_x0_prediction_and_names_loss_p_action():
    """model.with_world_model=false with the recipes' default x0_prediction=[world_model] used to fail
    in AdaWorldPolicy naming no config field; p_action < 1 without a world model (nor force predictor)
    is refused naming loss.p_action."""
    cfg = _cfg(**{"model.with_world_model": "false", "model.x0_prediction": "[world_model]"})
    policy = B.make_policy(cfg)
    assert not policy.has("world_model") and policy.x0_prediction == ()
    with pytest.raises(ValueError, match=r"loss\.p_action=0\.5.*model\.with_world_model"):
        B.make_loss(cfg, policy)
    assert B.make_loss(_cfg(**{"model.with_world_model": "false", "loss.p_action": 1.0}), policy).p_action == 1.0
    # with a world model the stream stays x0-predicting
    assert B.make_policy(_cfg(**{"model.x0_prediction": "[world_model]"})).x0_prediction == ("world_model",)


@pytest.mark.parametrize("steps", [0, -1])
def test_fit_tokenizer_refuses_a_trainable_tokenizer_with_no_steps(tmp_path, steps):
    """fit_tokenizer (the LIBERO recipe calls it directly) refuses steps <= 0 for a trainable tokenizer, as
    make_trained_tokenizer does: the policy would freeze a random, uncalibrated encoder. A fixed one passes."""
    from awp_rl.modules import PixelPatchTokenizer
    tok = ConvAutoencoderTokenizer(latent_channels=4, downsample=8, base_channels=8)
    with pytest.raises(ValueError, match=r"tokenizer\.train\.steps=-?\d+: conv_autoencoder is trainable"):
        fit_tokenizer(tok, None, tmp_path / "t.pt", steps=steps)
    assert not (tmp_path / "t.pt").exists()
    fixed = PixelPatchTokenizer(8)
    assert fit_tokenizer(fixed, None, tmp_path / "p.pt", steps=steps) == (fixed, {"trained": False, "loaded": False})


# ------------------------------------------------------------- review fixes (resume, logs, checksum)
def _csv_steps(log_dir, name="loss"):
    rows = csv.reader((log_dir / "train" / "scalars" / "train" / f"{name}.csv").read_text().splitlines())
    return [int(r[0]) for r in rows]


def test_rows_logged_after_an_in_process_resume_are_kept(tmp_path):
    """Resuming an earlier checkpoint with the same logger (a rollback after a divergence) and training
    on: the new rows land in the log file (torchrl's CSV logger kept appending to the file the
    truncation had replaced, and every later row was lost)."""
    import shutil

    storage, log_dir = _storage(), tmp_path / "logs"
    trainer = _trainer(_cfg(**{"train.steps": 6}), storage, tmp_path, logger=make_logger("csv", log_dir), steps=3)
    trainer.train()
    shutil.copy(tmp_path / "ckpt" / "last.pt", tmp_path / "step3.pt")
    trainer.steps = 6
    trainer.train()
    assert _csv_steps(log_dir) == [1, 2, 3, 4, 5, 6]
    assert trainer.resume(tmp_path / "step3.pt") and _csv_steps(log_dir) == [1, 2, 3]
    trainer.train()
    assert _csv_steps(log_dir) == [1, 2, 3, 4, 5, 6]
    assert [s for s, _ in trainer.logger.experiment.scalars["train/loss"]] == [1, 2, 3, 4, 5, 6]


def test_resume_takes_this_runs_optimizer_settings_with_a_warning(tmp_path):
    """weight decay / betas / eps of this run, not the checkpoint's (the saved config recorded the new
    values while the optimizer kept the old ones); each change named in a warning."""
    storage = _storage()
    _trainer(_cfg(**{"train.steps": 6}), storage, tmp_path, steps=3).train()
    cfg = _cfg(**{"train.steps": 6, "optim.weight_decay": 0.1, "optim.betas": "[0.5,0.9]", "optim.eps": 1e-6})
    trainer = _trainer(cfg, storage, tmp_path)
    with pytest.warns(UserWarning, match=r"betas=\(0.5, 0.9\) \(checkpoint \(0.9, 0.999\)\).*weight_decay=0.1"):
        assert trainer.resume()
    group = trainer.optimizer.param_groups[0]
    assert (group["weight_decay"], group["betas"], group["eps"]) == (0.1, (0.5, 0.9), 1e-6)
    assert trainer.optimizer.state  # the moments are the checkpoint's


def test_a_scheduler_other_than_lambdalr_resumes_as_saved_and_says_so(tmp_path):
    """The docstring claimed every scheduler keeps this run's schedule; only a LambdaLR can (its lambdas
    are this run's). Another one resumes the checkpoint's schedule and lr, and the warning says that."""
    storage = _storage()

    def trainer(lr, t_max, steps=None):
        cfg = _cfg(**{"train.steps": 6, "optim.lr": lr})
        t = _trainer(cfg, storage, tmp_path, steps=steps)
        t.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(t.optimizer, T_max=t_max)
        return t

    first = trainer(1e-2, 6, steps=3)
    first.train()
    lr_saved = first.optimizer.param_groups[0]["lr"]
    resumed = trainer(1e-4, 12)
    with pytest.warns(UserWarning, match=r"CosineAnnealingLR resumes the checkpoint's schedule .*\[0.01\], not this run's \[0.0001\]"):
        assert resumed.resume()
    assert resumed.scheduler.T_max == 6 and resumed.optimizer.param_groups[0]["lr"] == pytest.approx(lr_saved)


def test_resume_between_two_log_rows_logs_the_same_curve(tmp_path):
    """checkpoint_every not a multiple of log_every: the open logging window is saved with the
    checkpoint, so the resumed run's first row averages the same steps as the uninterrupted one's."""
    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})

    def trainer(name, steps=None):
        t = _trainer(cfg, storage, tmp_path / name, logger=make_logger("csv", tmp_path / name / "logs"), steps=steps,
                     checkpoint_every=3)
        t.log_every = 2
        return t

    straight = trainer("straight")
    straight.train()
    first = trainer("resumed")  # checkpoint at step 3, between the rows of steps 2 and 4
    first_train = first._step

    def stop_after_three(batch):  # a run killed after its step-3 checkpoint
        if first.step == 3:
            raise KeyboardInterrupt
        return first_train(batch)

    first._step = stop_after_three
    with pytest.raises(KeyboardInterrupt):
        first.train()
    second = trainer("resumed")
    assert second.resume() and second.step == 3
    second.train()
    read = lambda name: (tmp_path / name / "logs" / "train" / "scalars" / "train" / "loss.csv").read_text()  # noqa: E731
    assert read("resumed") == read("straight")


def test_the_logged_lr_is_the_lr_of_the_logged_step(tmp_path):
    """train/lr at step s is the lr step s trained with (it was the next step's)."""
    storage, log_dir = _storage(), tmp_path / "logs"
    cfg = _cfg(**{"train.steps": 4, "optim.decay_steps": 4, "optim.lr": 1.0})
    trainer, used = _trainer(cfg, storage, logger=make_logger("csv", log_dir)), []
    trainer.optimizer.register_step_pre_hook(lambda opt, args, kwargs: used.append(opt.param_groups[0]["lr"]))
    trainer.train()
    rows = csv.reader((log_dir / "train" / "scalars" / "train" / "lr.csv").read_text().splitlines())
    assert [float(r[1]) for r in rows] == used == pytest.approx([1 - 0.99 * k / 4 for k in (1, 2, 3, 4)])


def test_a_corrupt_trainer_state_is_caught_by_the_checksum(tmp_path):
    """The checksum covered the config and the EMA policy only: a flipped bit in the raw weights or
    the optimiser state that resume loads went unnoticed."""
    from awp_rl.checkpoint import read_checkpoint

    _trainer(_cfg(), _storage(), tmp_path, steps=2).train()
    path = tmp_path / "ckpt" / "last.pt"
    payload = torch.load(path, weights_only=True)
    name = next(iter(payload["extra"]["trainer"]["model"]))
    payload["extra"]["trainer"]["model"][name].view(-1)[0] += 1.0
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"corrupt: what was saved beside the weights"):
        read_checkpoint(path)
    del payload["extra_checksum"]  # a file from before the extra checksum is still read
    torch.save(payload, path)
    assert read_checkpoint(path)["extra"]["step"] == 2


def test_a_force_history_longer_than_the_frame_history_trains_and_builds_its_envs():
    """model.horizons.force_history > history: the windows and the envs reach back far enough for the
    force readings (they read T_c steps, and the loss raised 'expected [B, 4, 6] (history force)')."""
    L = 20
    v = torch.arange(L).float()
    storage = TensorStorage(TensorDict({
        "episode": torch.zeros(L, dtype=torch.long), "state": v[:, None].repeat(1, 3), "force": v[:, None].repeat(1, 6),
        "action": v[:, None].repeat(1, 3), "next": TensorDict({"force": (v + 1)[:, None].repeat(1, 6)}, [L])}, [L]))
    cfg = {"env": {"name": "contact"}, "loss": {"p_action": 0.5}, "train": {"batch_size": 4},
           "model": {"preset": "tiny", "with_world_model": False,
                     "horizons": {"history": 2, "horizon": 8, "future_frames": 1, "frame_stride": 1, "force_history": 4}}}
    policy = B.make_policy(cfg)
    batch = B.make_sampler(cfg, storage).sample()
    assert batch["force"].shape == (4, 4, 6) and batch["state"].shape == (4, 4, 3)
    step = batch["force"].diff(dim=1)
    assert ((step == 1) | (step == 0)).all()  # consecutive readings (repeated at the episode's start)
    total = sum(v for k, v in B.make_loss(cfg, policy)(batch).items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    assert B.make_env_factory(cfg).args == ("contact", 4)  # the env's observation history


def test_the_pixel_only_pusht_baseline_trains_on_state_and_block_pose():
    """env.block_pose_in_state=false (the pixels preset): the DiffusionActor reads state + block_pose,
    which the default window keys left out (KeyError: no key 'block_pose')."""
    n = 40
    g = torch.Generator().manual_seed(0)
    storage = TensorStorage(TensorDict({
        "episode": torch.arange(2).repeat_interleave(n // 2), "state": torch.rand(n, 2, generator=g) * 512,
        "block_pose": torch.rand(n, 3, generator=g), "action": torch.rand(n, 2, generator=g) * 512}, [n]))
    cfg = _cfg(**{"env.block_pose_in_state": False, "baselines.diffusion_actor.steps": 2,
                  "baselines.diffusion_actor.batch_size": 4})
    baseline = B.make_diffusion_baseline(cfg, storage, progress=False)
    assert baseline.obs_dims == {"state": 2, "block_pose": 3}


@pytest.mark.parametrize("kind", ["one_cycle", "sequential", "chained_one_cycle"])
def test_a_scheduler_driving_the_optimizer_resumes_exactly(tmp_path, kind):
    """OneCycleLR moves AdamW's betas every step: resume replaced the saved mid-cycle betas by this run's
    initial ones (the weights drifted from an uninterrupted run), also inside a ChainedScheduler.
    SequentialLR has no base_lrs (resume raised AttributeError)."""
    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})

    def trainer(out, steps):
        policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
        opt = B.make_optimizer(cfg, policy.parameters())
        if kind == "one_cycle":
            sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=6)
        elif kind == "chained_one_cycle":
            sched = torch.optim.lr_scheduler.ChainedScheduler([torch.optim.lr_scheduler.OneCycleLR(
                opt, max_lr=1e-3, total_steps=6)])
        else:
            sched = torch.optim.lr_scheduler.SequentialLR(opt, [torch.optim.lr_scheduler.ConstantLR(opt, 0.5, 2),
                                                                torch.optim.lr_scheduler.LinearLR(opt, 1.0, 0.01, 4)],
                                                          milestones=[2])
        torch.manual_seed(123)
        return Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=steps,
                       scheduler=sched, ema_decay=None, log_every=1, progress=False, checkpoint_dir=out)

    straight = trainer(tmp_path / "a", 6)
    straight.train()
    trainer(tmp_path / "b", 3).train()
    resumed = trainer(tmp_path / "b", 6)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resumed.resume()
    resumed.train()
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_tensor_lr_is_logged_as_the_step_trained_with(tmp_path):
    """A tensor lr (capturable / compiled optimisers) is updated in place by the scheduler: train/lr kept
    a reference to it and logged the next step's value."""
    storage, log_dir = _storage(), tmp_path / "logs"
    cfg = _cfg(**{"train.steps": 3})
    policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=torch.tensor(1e-3))
    trainer = Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=3, ema_decay=None,
                      scheduler=torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 ** s), log_every=1,
                      progress=False, logger=make_logger("csv", log_dir))
    used = []
    opt.register_step_pre_hook(lambda o, args, kwargs: used.append(float(o.param_groups[0]["lr"])))
    trainer.train()
    rows = csv.reader((log_dir / "train" / "scalars" / "train" / "lr.csv").read_text().splitlines())
    assert [float(r[1]) for r in rows] == used == pytest.approx([1e-3, 5e-4, 2.5e-4])


def test_resume_with_a_step_scheduler_takes_this_runs_settings_and_refuses_another_amsgrad(tmp_path):
    """A StepLR resume kept the checkpoint's weight decay without a word (only the settings a scheduler
    drives — cycle_momentum's betas — resume as saved); another amsgrad would crash the first step."""
    storage = _storage()

    def trainer(steps, **optim):
        cfg = _cfg(**{"train.steps": 6})
        policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, **optim)
        return Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=steps,
                       scheduler=torch.optim.lr_scheduler.StepLR(opt, 2), ema_decay=None, progress=False,
                       checkpoint_dir=tmp_path)

    trainer(3, weight_decay=0.01).train()
    resumed = trainer(6, weight_decay=0.1)
    with pytest.warns(UserWarning, match=r"takes this run's weight_decay=0.1 \(checkpoint 0.01\)"):
        assert resumed.resume()
    assert resumed.optimizer.param_groups[0]["weight_decay"] == 0.1
    with pytest.raises(ValueError, match=r"saved with amsgrad=False, this optimiser has amsgrad=True"):
        trainer(6, amsgrad=True).resume()


def test_a_one_cycle_resume_keeps_its_saved_schedule(tmp_path):
    """OneCycleLR keeps max_lr / min_lr in the param groups: resume copied this run's over the saved
    ones, so the 'restored as saved' scheduler followed this run's schedule."""
    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})

    def trainer(steps, max_lr):
        policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
        opt = B.make_optimizer(cfg, policy.parameters())
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=max_lr, total_steps=6)
        return Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=steps,
                       scheduler=sched, ema_decay=None, progress=False, checkpoint_dir=tmp_path)

    straight = trainer(6, 1e-3)
    straight.train()
    trainer(3, 1e-3).train()
    resumed = trainer(6, 2e-3)
    with pytest.warns(UserWarning, match="OneCycleLR resumes the checkpoint's schedule"):
        assert resumed.resume()
    assert resumed.optimizer.param_groups[0]["max_lr"] == 1e-3
    resumed.train()
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(straight.optimizer.param_groups[0]["lr"])


def test_a_multiplicative_lr_resumes_as_saved(tmp_path):
    """MultiplicativeLR has lr_lambdas too, so resume took it for a LambdaLR and set lr = base * f(step):
    the lr jumped back up (0.0005 instead of 0.000125 after three halvings)."""
    storage = _storage()
    cfg = _cfg(**{"train.steps": 6})

    def trainer(steps):
        policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
        return Trainer(policy, B.make_loss(cfg, policy), B.make_sampler(cfg, storage), opt, steps=steps,
                       scheduler=torch.optim.lr_scheduler.MultiplicativeLR(opt, lambda s: 0.5), ema_decay=None,
                       progress=False, checkpoint_dir=tmp_path)

    trainer(3).train()
    resumed = trainer(6)
    assert resumed.resume() and resumed.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.5 ** 3)


@pytest.mark.parametrize("fast", [True, False])
def test_bf16_on_a_cpu_without_native_bf16_warns(monkeypatch, fast):
    """On AVX2-only hosts bf16 matmuls are emulated (~90x slower than fp32): train.bf16=true and the
    bf16 inference copy slowed runs down silently there."""
    import warnings

    import awp_rl._checks as C

    monkeypatch.setattr(C, "cpu_has_fast_bf16", lambda: fast)
    cfg = _cfg(**{"train.steps": 1, "train.bf16": True, "train.progress": "false"})
    storage = _storage()
    policy = B.make_policy(cfg, normalizers=B.make_normalizers(cfg, storage))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        B.make_trainer(cfg, policy, storage)
        policy.for_inference(compile=False)
    slow = [w for w in seen if "no native bf16 matmul" in str(w.message)]
    assert len(slow) == (0 if fast else 2), [str(w.message) for w in seen]
    if not fast:
        assert "train.bf16" in str(slow[0].message) and "for_inference" in str(slow[1].message)
