"""LIBERO recipe: fail-fast messages without LIBERO, and the data/training side on a fake LeRobot dataset."""
import importlib.util
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
Image = pytest.importorskip("PIL.Image")

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "libero"
LENGTHS = (10, 12)
TASKS = ("put the bowl on the plate", "open the drawer")
TINY = ["model.preset=tiny", "model.horizons.history=2", "model.horizons.horizon=8", "model.horizons.future_frames=2",
        "model.horizons.frame_stride=4", "model.num_steps=2", "env.image_size=32", "train.batch_size=2",
        "tokenizer.kind=pixel_patch", "+tokenizer.patch=8", "~tokenizer.latent_channels", "~tokenizer.downsample",
        "tokenizer.train.steps=0", "train.log_every=1", "train.bf16=false", "logger.backend=none"]


def _recipe():
    spec = importlib.util.spec_from_file_location("libero_recipe_main", RECIPE / "main.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cfg(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPE), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _png(frame):
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return {"bytes": buf.getvalue(), "path": None}


def _write_fake_libero(root: Path) -> Path:
    """A LeRobot v2.1 dataset in the layout of the LIBERO ones: two cameras (48x48 here), 8-d state, 7-d action."""
    rng = np.random.default_rng(0)
    image_struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    features = {
        "observation.images.image": {"dtype": "image", "shape": [48, 48, 3]},
        "observation.images.wrist_image": {"dtype": "image", "shape": [48, 48, 3]},
        "observation.state": {"dtype": "float32", "shape": [8]},
        "action": {"dtype": "float32", "shape": [7]},
        **{k: {"dtype": "int64", "shape": [1]} for k in ("episode_index", "frame_index", "index", "task_index")},
        "timestamp": {"dtype": "float32", "shape": [1]},
    }
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "features": features,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "total_episodes": len(LENGTHS), "total_frames": sum(LENGTHS)}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(
        json.dumps({"episode_index": e, "tasks": [TASKS[e]], "length": n}) for e, n in enumerate(LENGTHS)))
    (root / "meta" / "tasks.jsonl").write_text("\n".join(
        json.dumps({"task_index": i, "task": t}) for i, t in enumerate(TASKS)))
    start = 0
    for e, n in enumerate(LENGTHS):
        frames = rng.integers(0, 256, (2, n, 48, 48, 3), dtype=np.uint8)
        table = pa.table({
            "observation.images.image": pa.array([_png(f) for f in frames[0]], image_struct),
            "observation.images.wrist_image": pa.array([_png(f) for f in frames[1]], image_struct),
            "observation.state": pa.array(rng.normal(size=(n, 8)).astype(np.float32).tolist(), pa.list_(pa.float32())),
            "action": pa.array(rng.uniform(-1, 1, (n, 7)).astype(np.float32).tolist(), pa.list_(pa.float32())),
            "episode_index": pa.array([e] * n, pa.int64()), "frame_index": pa.array(range(n), pa.int64()),
            "index": pa.array(range(start, start + n), pa.int64()), "task_index": pa.array([e] * n, pa.int64()),
            "timestamp": pa.array([i / 10 for i in range(n)], pa.float32()),
        })
        pq.write_table(table, root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
        start += n
    return root


def _text_file(tmp_path) -> Path:
    table = {t: torch.full((3, 16), float(i + 1)) for i, t in enumerate(TASKS)}
    path = tmp_path / "text.pt"
    torch.save(table, path)
    return path


def _run(*args, timeout=240):
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(RECIPE / "main.py"), *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=timeout)


def test_fail_fast_names_every_missing_piece(tmp_path, monkeypatch):
    recipe = _recipe()
    problems = recipe.missing_requirements(_cfg())
    text = "\n".join(problems)
    assert "data.path" in text and "meta/info.json" in text
    if importlib.util.find_spec("libero") is None:
        assert "'libero'" in text and "git clone https://github.com/Lifelong-Robot-Learning/LIBERO" in text
    assert recipe.missing_requirements(_cfg(f"data.path={_write_fake_libero(tmp_path / 'ds')}",
                                            "eval.enabled=false")) == []
    bad = "\n".join(recipe.missing_requirements(_cfg(f"data.path={tmp_path}", "eval.enabled=false",
                                                     f"text.embeddings={tmp_path / 'none.pt'}")))
    assert "not a LeRobot dataset" in bad and "text.embeddings" in bad
    # a libero package without its assets (the PyPI case)
    fake = tmp_path / "site" / "libero" / "libero"
    (fake / "bddl_files").mkdir(parents=True)
    (fake / "bddl_files" / "x.bddl").write_text("")
    monkeypatch.setattr(recipe, "_libero_root", lambda: fake)
    msgs = "\n".join(recipe.missing_requirements(_cfg(f"data.path={tmp_path / 'ds'}")))
    assert "LIBERO assets missing" in msgs and "init_files" in msgs and "bddl_files" not in msgs
    with pytest.raises(recipe.RequirementsError, match="cannot run here"):
        recipe.check_requirements(_cfg())


@pytest.mark.skipif(importlib.util.find_spec("libero") is not None, reason="LIBERO is installed here")
def test_script_exits_with_the_message_without_libero(tmp_path):
    out = _run(f"output_dir={tmp_path / 'out'}")
    assert out.returncode == 2, out.stderr[-2000:]
    assert "'libero'" in out.stderr and "data.path" in out.stderr
    assert not (tmp_path / "out" / "config.json").exists()  # nothing was done before the check


def test_data_side_windows_text_and_one_train_step(tmp_path):
    recipe = _recipe()
    from awp_rl.builders import make_loss, make_normalizers, make_optimizer, make_sampler, make_tokenizer
    from awp_rl.training import Trainer

    ds = _write_fake_libero(tmp_path / "ds")
    cfg = _cfg(f"data.path={ds}", f"output_dir={tmp_path / 'out'}", f"text.embeddings={_text_file(tmp_path)}",
               "eval.enabled=false", *TINY)
    storage = recipe.load_libero_data(cfg, progress=False)
    assert len(storage) == sum(LENGTHS)
    assert len(recipe.load_libero_data(cfg, progress=False)) == sum(LENGTHS)  # reopened from the cache
    dims = recipe.data_dims(storage)
    assert dims == {"action_dim": 7, "state_dim": 8, "views": ("pixels", "pixels_wrist"), "image_hw": (48, 48)}
    text = recipe.load_task_text(cfg)
    tasks = recipe._task_strings(ds)
    windows = recipe.LiberoWindows(make_sampler(cfg, storage), storage, 32, dims["views"], text, tasks)
    batch = windows.sample()
    assert batch["pixels"].shape == (2, 2, 3, 32, 32) and batch["pixels_wrist"].dtype == torch.uint8
    assert batch["next", "pixels"].shape == (2, 2, 3, 32, 32)
    assert batch["state"].shape == (2, 2, 8) and batch["action"].shape == (2, 8, 7)
    for i, e in enumerate(batch["episode"].tolist()):  # each window carries its episode's instruction
        assert torch.equal(batch["text_embedding"][i], text[TASKS[e]])

    tokenizer = make_tokenizer(cfg)
    policy = recipe.make_libero_policy(cfg, dims, tokenizer, make_normalizers(cfg, storage), text_dim=16)
    assert policy.keys.views == ("pixels", "pixels_wrist") and policy.horizons.horizon == 8
    before = [p.detach().clone() for p in policy.parameters() if p.requires_grad]
    optimizer = make_optimizer(cfg, policy.parameters())
    trainer = Trainer(policy, make_loss(cfg, policy), windows, optimizer, steps=1, ema_decay=None, progress=False)
    summary = trainer.train()
    assert summary.steps == 1 and math.isfinite(summary.final_loss)
    after = [p for p in policy.parameters() if p.requires_grad]
    assert any(not torch.equal(a, b) for a, b in zip(after, before))
    policy.act(batch)  # the trained policy acts on the windows' layout, text included
    assert batch["action"].shape == (2, 8, 7)


def test_state_conversion_to_axis_angle():
    recipe = _recipe()
    axis = torch.tensor([1.0, 2.0, -2.0]) / 3.0
    angle = 0.7
    quat = torch.cat([axis * math.sin(angle / 2), torch.tensor([math.cos(angle / 2)])])
    assert torch.allclose(recipe.quat_to_axis_angle(quat), axis * angle, atol=1e-6)
    assert torch.equal(recipe.quat_to_axis_angle(torch.tensor([0.0, 0.0, 0.0, 1.0])), torch.zeros(3))
    state = torch.cat([torch.tensor([0.1, 0.2, 0.3]), quat, torch.tensor([0.04, -0.04])])  # LiberoEnv's 9-d state
    out = recipe.QuatToAxisAngle()(TensorDict(state=state.expand(2, 9)))["state"]
    assert out.shape == (2, 8) and torch.allclose(out[0, 3:6], axis * angle, atol=1e-6)
    assert torch.equal(out[0, :3], state[:3]) and torch.equal(out[0, 6:], state[7:])


def test_script_trains_on_fake_data(tmp_path):
    ds = _write_fake_libero(tmp_path / "ds")
    out = _run(f"data.path={ds}", f"output_dir={tmp_path / 'out'}", "eval.enabled=false", "train.steps=2",
               f"text.embeddings={_text_file(tmp_path)}", *TINY)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "out" / "checkpoints" / "last.pt").is_file() and (tmp_path / "out" / "config.json").is_file()
    assert "[train]" in out.stdout


def test_the_data_cache_follows_the_key_map_and_the_wrist_camera_setting(tmp_path):
    """The converted dataset is reused only with the column map it was converted with (another
    ``data.key_map`` in the same output_dir used to train on the old columns), and
    ``env.wrist_camera=null`` leaves ``pixels_wrist`` out of the policy's views."""
    recipe = _recipe()
    ds = _write_fake_libero(tmp_path / "ds")
    base = [f"data.path={ds}", f"output_dir={tmp_path / 'out'}", *TINY]
    views = lambda cfg, **kw: recipe.data_dims(recipe.load_libero_data(cfg, progress=False), **kw)["views"]  # noqa: E731
    assert views(_cfg(*base)) == ("pixels", "pixels_wrist")
    assert views(_cfg(*base, "+data.key_map={observation.images.wrist_image: null}")) == ("pixels",)
    assert views(_cfg(*base)) == ("pixels", "pixels_wrist")  # converted again, not the cache of the run before
    assert views(_cfg(*base), wrist_camera=False) == ("pixels",)


def test_resume_continues_the_windows_exactly(tmp_path):
    """LiberoWindows hands the trainer its sampler's generator and batch size: 2 steps + checkpoint +
    a resumed run of 2 more == 4 straight steps (the sampler's RNG is saved and restored), and the
    samples/s count the real batch size."""
    recipe = _recipe()
    from awp_rl.builders import (make_loss, make_normalizers, make_optimizer, make_sampler, make_scheduler,
                                 make_tokenizer)
    from awp_rl.training import Trainer

    ds = _write_fake_libero(tmp_path / "ds")
    cfg = _cfg(f"data.path={ds}", f"output_dir={tmp_path / 'out'}", f"text.embeddings={_text_file(tmp_path)}",
               "eval.enabled=false", *TINY)
    storage = recipe.load_libero_data(cfg, progress=False)
    dims = recipe.data_dims(storage)
    text, tasks = recipe.load_task_text(cfg), recipe._task_strings(ds)

    def trainer(steps, checkpoint_dir):
        torch.manual_seed(0)
        policy = recipe.make_libero_policy(cfg, dims, make_tokenizer(cfg), make_normalizers(cfg, storage), 16)
        optimizer = make_optimizer(cfg, policy.parameters())
        windows = recipe.LiberoWindows(make_sampler(cfg, storage), storage, 32, dims["views"], text, tasks)
        return Trainer(policy, make_loss(cfg, policy), windows, optimizer, steps=steps, ema_decay=0.9, log_every=1,
                       scheduler=make_scheduler(cfg, optimizer, 4), checkpoint_dir=checkpoint_dir, progress=False)

    straight = trainer(4, None)
    straight_hist = straight.train().history
    trainer(2, tmp_path / "ckpt").train()
    resumed = trainer(4, tmp_path / "ckpt")
    assert resumed.resume() and resumed.step == 2
    resumed_hist = resumed.train().history
    assert [s for s, _ in resumed_hist] == [3, 4]
    assert [v for _, v in resumed_hist] == pytest.approx([v for s, v in straight_hist if s > 2], rel=1e-5)
    saved = torch.load(tmp_path / "ckpt" / "last.pt", weights_only=True)["extra"]["trainer"]["rng"][0]
    assert "sampler" in saved
    assert straight.sampler.generator is straight.sampler.sampler.generator
    assert straight._batch_size() == cfg.train.batch_size == 2
    # the tokenizer-frame helper builds one without a sampler
    assert recipe.LiberoWindows(None, None, 32, ("pixels",)).generator is None


def test_results_are_named_after_the_run_and_captioned_with_the_libero_score(tmp_path, monkeypatch):
    """main's write_results: the caption says the per-episode maximum reward (not PushT's coverage),
    and the files are <results_dir>/<name>.md|json (``+name=...``; ``results`` by default, as before),
    so one run no longer overwrites another's."""
    from types import SimpleNamespace

    from awp_rl.evaluation import EpisodeRecord, EvalResult, SuiteRow

    recipe = _recipe()

    class NoTraining:  # the training side has its own tests
        def __init__(self, policy, *args, **kwargs):
            self.eval_policy, self.step = policy, 0

        def resume(self):
            return False

        def train(self):
            return SimpleNamespace(steps=0, seconds=0.0, samples_per_second=0.0, final_loss=0.0)

        def save(self):
            return "last.pt"

    rows = [SuiteRow("AWP", f"task {i}",
                     EvalResult.from_episodes([EpisodeRecord(s, 1.0, True, 5) for s in range(2)], 0.0))
            for i in range(2)]
    monkeypatch.setattr(recipe, "check_requirements", lambda cfg: None)  # no libero package here
    monkeypatch.setattr(recipe, "Trainer", NoTraining)
    monkeypatch.setattr(recipe, "evaluate_libero", lambda cfg, policy, text=None: rows)
    ds = _write_fake_libero(tmp_path / "ds")
    base = [f"data.path={ds}", f"output_dir={tmp_path / 'out'}", f"results_dir={tmp_path / 'results'}",
            "eval.enabled=true", *TINY]
    recipe.main(_cfg(*base))
    recipe.main(_cfg(*base, "name=run2"))
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["results.json", "results.md",
                                                                         "run2.json", "run2.md"]
    for stem in ("results", "run2"):
        md = (tmp_path / "results" / f"{stem}.md").read_text()
        assert "Score = mean over evaluation seeds of the per-episode maximum reward;" in md
        assert "PushT" not in md and "coverage" not in md


def test_resume_refuses_a_checkpoint_of_another_dataset_and_a_fresh_run_replaces_it(tmp_path):
    """train.resume=true (the default) with a shared output_dir used to resume dataset A's checkpoint
    on dataset B (and relabel it B's): refused, naming data.path and the ways out; train.resume=false
    trains afresh — the old checkpoint and CSV log rows go first — and a run that trains nothing
    leaves the checkpoint as it is."""
    from awp_rl.checkpoint import read_checkpoint

    recipe = _recipe()
    ds_a, ds_b = _write_fake_libero(tmp_path / "dsA"), _write_fake_libero(tmp_path / "dsB")
    base = [f"output_dir={tmp_path / 'out'}", "eval.enabled=false", *TINY, "logger.backend=csv"]
    last = tmp_path / "out" / "checkpoints" / "last.pt"
    loss_csv = tmp_path / "out" / "logs" / "train" / "scalars" / "train" / "loss.csv"
    recipe.main(_cfg(f"data.path={ds_a}", "train.steps=2", *base))
    assert read_checkpoint(last)["extra"]["config"]["data"]["path"] == str(ds_a)
    with pytest.raises(ValueError, match=r"data\.path: checkpoint .*dsA.*this run .*dsB.*output_dir.*train\.resume=false"):
        recipe.main(_cfg(f"data.path={ds_b}", "train.steps=2", *base))
    assert read_checkpoint(last)["extra"]["config"]["data"]["path"] == str(ds_a)  # untouched
    with pytest.raises(ValueError, match=r"checkpoint at step 2 .*is past train\.steps=1"):
        recipe.main(_cfg(f"data.path={ds_a}", "train.steps=1", *base))
    before = last.read_bytes()
    recipe.main(_cfg(f"data.path={ds_a}", "train.steps=2", "train.log_every=2", *base))  # nothing to train
    assert last.read_bytes() == before
    recipe.main(_cfg(f"data.path={ds_b}", "train.steps=1", "train.resume=false", *base))
    extra = read_checkpoint(last)["extra"]
    assert extra["step"] == 1 and extra["config"]["data"]["path"] == str(ds_b)
    assert [int(r.split(",")[0]) for r in loss_csv.read_text().split()] == [1]  # not A's 1, 2 then 1


def _recipe_under_test():
    """recipes/libero/main.py of the checkout that holds the imported awp_rl (the same file as
    RECIPE in a checkout)."""
    import awp_rl

    path = Path(awp_rl.__file__).resolve().parents[1] / "recipes" / "libero" / "main.py"
    spec = importlib.util.spec_from_file_location("libero_recipe_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _NoTraining:
    """Trainer stand-in for main(): nothing trained (the training side has its own tests)."""

    def __init__(self, policy, *args, **kwargs):
        from types import SimpleNamespace

        self.eval_policy, self.step = policy, 0
        self._summary = SimpleNamespace(steps=0, seconds=0.0, samples_per_second=0.0, final_loss=0.0)

    def resume(self):
        return False

    def train(self):
        return self._summary


def test_a_refused_resume_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    """A train.resume=true run that check_resume refuses (another dataset, or past train.steps) used to
    rewrite config.json, reconvert the data cache and retrain / resave tokenizer.pt before refusing:
    now it is refused first, and the output_dir stays the checkpoint's run."""
    recipe = _recipe_under_test()
    ds_a, ds_b = _write_fake_libero(tmp_path / "dsA"), _write_fake_libero(tmp_path / "dsB")
    out = tmp_path / "out"
    base = [f"output_dir={out}", "eval.enabled=false", *TINY]
    recipe.main(_cfg(f"data.path={ds_a}", "train.steps=2", *base))
    (out / "tokenizer.pt").write_bytes(b"run A's tokenizer")  # (TINY's pixel_patch saves none)
    kept = {p: p.read_bytes() for p in (out / "config.json", out / "data" / "meta.json", out / "tokenizer.pt",
                                        out / "checkpoints" / "last.pt")}

    def not_before_the_check(*args, **kwargs):
        raise AssertionError("ran before check_resume refused the run")

    for name in ("load_libero_data", "load_task_text", "make_tokenizer", "fit_tokenizer", "tokenizer_frames"):
        monkeypatch.setattr(recipe, name, not_before_the_check)
    with pytest.raises(ValueError, match=r"data\.path: checkpoint .*dsA.*this run .*dsB"):
        recipe.main(_cfg(f"data.path={ds_b}", "train.steps=2", *base))
    with pytest.raises(ValueError, match=r"checkpoint at step 2 .*is past train\.steps=1"):
        recipe.main(_cfg(f"data.path={ds_a}", "train.steps=1", *base))
    assert {p: p.read_bytes() for p in kept} == kept


def test_tokenizer_frames_are_resized_a_slice_at_a_time(tmp_path, monkeypatch):
    """tokenizer_frames resized all its sampled frames in one float call (about 30 GiB per camera
    for 20000 LIBERO frames of 256x256): it fills a uint8 output a slice of a few hundred frames at a
    time, with the very frames of the one-shot resize."""
    from torchrl.data import TensorStorage

    recipe = _recipe_under_test()
    n, views = 700, ("pixels", "pixels_wrist")
    g = torch.Generator().manual_seed(0)
    frames = {v: torch.randint(0, 256, (n, 3, 20, 20), dtype=torch.uint8, generator=g) for v in views}
    storage = TensorStorage(TensorDict({**frames, "episode": torch.zeros(n, dtype=torch.long)}, [n]))
    sizes = []
    interpolate = torch.nn.functional.interpolate

    def counting(x, *args, **kwargs):
        sizes.append(x.shape[0])
        return interpolate(x, *args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "interpolate", counting)
    sample = recipe.tokenizer_frames(storage, views, 12, max_frames=650, seed=3)[:]
    assert max(sizes) <= 256 and sum(sizes) == 2 * 650
    idx = torch.randperm(n, generator=torch.Generator().manual_seed(3))[:650].sort().values
    resize = recipe.LiberoWindows(None, None, 12, views)._resize
    for v in views:
        assert sample[v].dtype == torch.uint8 and sample[v].shape == (650, 3, 12, 12)
        assert torch.equal(sample[v], resize(frames[v][idx]))


def test_a_fixed_tokenizer_skips_the_frame_sample(tmp_path, monkeypatch):
    """fit_tokenizer returns a tokenizer that does not train as it is, yet main built (and resized)
    its frame sample first; it builds it only for a trainable one."""
    recipe = _recipe_under_test()
    ds = _write_fake_libero(tmp_path / "ds")
    calls = []

    class Stop(Exception):
        pass

    def frames(*args, **kwargs):
        calls.append(args)
        raise Stop

    monkeypatch.setattr(recipe, "tokenizer_frames", frames)
    monkeypatch.setattr(recipe, "Trainer", _NoTraining)
    base = [f"data.path={ds}", f"output_dir={tmp_path / 'out'}", "eval.enabled=false"]
    recipe.main(_cfg(*base, *TINY))  # pixel_patch: not trainable
    assert calls == []
    conv = [x for x in TINY if not x.startswith(("tokenizer.", "+tokenizer", "~tokenizer"))]
    with pytest.raises(Stop):
        recipe.main(_cfg(*base, *conv, "tokenizer.train.steps=1", "tokenizer.latent_channels=4"))
    assert len(calls) == 1
