"""AWP on LIBERO: LeRobot-format demonstrations -> tokenizer -> AWP offline training -> LiberoEnv evaluation.

    python recipes/libero/main.py data.path=/data/libero_10_image                     # train + evaluate
    python recipes/libero/main.py data.path=/data/libero_10_image eval.enabled=false  # train only

What it needs, checked before anything runs (:func:`missing_requirements` names what is missing):
the LeRobot dataset at ``data.path`` (``meta/info.json``, read by
:func:`awp_rl.data.loaders.load_lerobot`), and for evaluation the ``libero`` package with its scene
assets, through torchrl's :class:`~torchrl.envs.LiberoEnv`.

The loop, step by step (config fields in ``config.yaml``)::

    data      load_lerobot(data.path) -> memory-mapped steps (pixels, pixels_wrist, state, action, task_index)
    text      task string -> embedding [L, D] (text.embeddings file or a T5 folder; optional)
    tokenizer fit on a sample of frames resized to env.image_size (conv autoencoder; skipped when not trainable)
    policy    AdaWorldPolicy sized from the data (action / state dims, cameras), AWPLoss, AdamW, EMA
    train     awp_rl.training.Trainer over windows resized to env.image_size (+ the task's text)
    eval      per task: LiberoEnv (keys renamed to the data contract, frame history) x eval.n_trials
              -> success rate per task -> results/<recipe>/results.md and .json
"""
from __future__ import annotations

import importlib.util
import json
import math  # noqa: F401  (doctest of quat_to_axis_angle)
import sys
from dataclasses import replace
from functools import partial
from pathlib import Path

import hydra
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage, Unbounded
from torchrl.envs import CatFrames, Compose, ObservationTransform, RenameTransform, Transform, TransformedEnv
from torchrl.envs import UnsqueezeTransform

from awp_rl.builders import (check_config, check_options, flag, make_loss, make_normalizers, make_optimizer, make_sampler,
                             make_scheduler, make_tokenizer, output_dir, refuse_past_steps)
from awp_rl.training import LAST_CHECKPOINT, Trainer, fit_tokenizer, make_logger, truncate_csv_logs

VIEWS = ("pixels", "pixels_wrist")
LIBERO_INSTALL = ("git clone https://github.com/Lifelong-Robot-Learning/LIBERO && pip install -e LIBERO "
                  "(it brings robosuite and bddl)")


class RequirementsError(RuntimeError):
    """Something the recipe needs is not on this machine (the message lists every missing piece)."""


# ---------------------------------------------------------------------------------------------
# requirements
# ---------------------------------------------------------------------------------------------
def _libero_root() -> Path | None:
    """Folder of ``libero.libero`` found without importing it (its import prompts on stdin)."""
    if importlib.util.find_spec("libero") is None:
        return None
    spec = importlib.util.find_spec("libero.libero")
    return Path(spec.origin).parent if spec is not None and spec.origin else None


def missing_requirements(cfg: DictConfig) -> list[str]:
    """Every missing package, asset folder or dataset, as one sentence each (empty: all there)."""
    problems = []
    path = cfg.data.path
    if path is None:
        problems.append("no dataset: set data.path=/path/to/a LeRobot LIBERO dataset (a folder with meta/info.json, "
                        "e.g. a local copy of lerobot/libero_10_image)")
    elif not (Path(path) / "meta" / "info.json").is_file():
        problems.append(f"data.path={path} is not a LeRobot dataset: missing {Path(path) / 'meta' / 'info.json'}")
    if cfg.text.encoder_path is not None and importlib.util.find_spec("transformers") is None:
        problems.append("text.encoder_path needs the package 'transformers': pip install 'awp_rl[cosmos]'")
    for name, value in (("text.embeddings", cfg.text.embeddings), ("text.encoder_path", cfg.text.encoder_path)):
        if value is not None and not Path(value).exists():
            problems.append(f"{name}={value} does not exist")
    if cfg.eval.enabled:
        root = _libero_root()
        if root is None:
            problems.append(f"evaluation needs the package 'libero' (not installed): {LIBERO_INSTALL}; "
                            "or train only with eval.enabled=false")
        else:
            for folder in ("assets", "bddl_files", "init_files"):
                if not (root / folder).is_dir() or not any((root / folder).iterdir()):
                    problems.append(f"LIBERO {folder} missing at {root / folder}: the PyPI 'libero' package ships "
                                    f"without them; install LIBERO from its git repository ({LIBERO_INSTALL})")
            if importlib.util.find_spec("robosuite") is None:
                problems.append("LIBERO needs the package 'robosuite': pip install robosuite")
    return problems


def check_requirements(cfg: DictConfig) -> None:
    problems = missing_requirements(cfg)
    if problems:
        raise RequirementsError("the LIBERO recipe cannot run here:\n  - " + "\n  - ".join(problems))


# ---------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------
def load_libero_data(cfg: DictConfig, progress: bool = True) -> TensorStorage:
    """The LeRobot dataset as memory-mapped steps under ``data.cache_dir`` (converted once, then reopened)."""
    from awp_rl.data.loaders import _plain_key_map, load_lerobot
    from awp_rl.data.storage import read_metadata, read_steps

    cache = Path(cfg.data.cache_dir or Path(cfg.output_dir) / "data")
    key_map = OmegaConf.to_container(cfg.data.key_map, resolve=True) or {}
    if cache.exists():  # reused only when converted from the same folder with the same column map
        meta = read_metadata(cache)
        if (meta.get("origin") == str(Path(cfg.data.path)) and meta.get("key_map") == _plain_key_map(key_map)
                and meta.get("next_obs") is False):
            return read_steps(cache)
    # futures are read from "pixels" by the window sampler: no ("next", obs) copies (half the disk)
    return load_lerobot(cfg.data.path, cache, key_map=key_map, next_obs=False, progress=progress, overwrite=True)


def data_dims(storage, wrist_camera: bool = True) -> dict:
    """Action / state sizes and the cameras of the stored steps (without ``pixels_wrist`` when the
    run has no wrist camera, ``env.wrist_camera=null``: the policy must read only what the env renders)."""
    from awp_rl.data.storage import storage_data

    data = storage_data(storage)
    keys = set(data.keys())
    missing = [k for k in ("action", "state", "pixels", "episode") if k not in keys]
    if missing:
        raise KeyError(f"the LIBERO dataset has no {missing} after loading (keys: {sorted(map(str, keys))}); "
                       "map its columns with data.key_map")
    return {"action_dim": int(data.get("action").shape[-1]), "state_dim": int(data.get("state").shape[-1]),
            "views": tuple(v for v in VIEWS if v in keys and (wrist_camera or v != "pixels_wrist")),
            "image_hw": tuple(data.get("pixels").shape[-2:])}


def _task_strings(root: Path) -> dict[int, str]:
    """task_index -> instruction from ``meta/tasks.jsonl`` (v2) or ``meta/tasks.parquet`` (v3)."""
    jsonl = root / "meta" / "tasks.jsonl"
    if jsonl.is_file():
        rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
        return {int(r["task_index"]): str(r["task"]) for r in rows}
    table = root / "meta" / "tasks.parquet"
    if table.is_file():
        import pyarrow.parquet as pq

        rows = pq.read_table(table).to_pylist()
        out = {}
        for r in rows:
            text = r.get("task", r.get("__index_level_0__"))
            out[int(r["task_index"])] = str(text)
        return out
    raise FileNotFoundError(f"{root}: no meta/tasks.jsonl or meta/tasks.parquet (the task instructions)")


def load_task_text(cfg: DictConfig) -> dict[str, torch.Tensor] | None:
    """``{instruction: embedding [L, D]}`` for the dataset's tasks, or ``None`` without text conditioning."""
    if cfg.text.embeddings is not None:
        table = torch.load(cfg.text.embeddings, map_location="cpu", weights_only=True)
        if not isinstance(table, dict) or not all(isinstance(v, torch.Tensor) and v.dim() == 2 for v in table.values()):
            raise ValueError(f"text.embeddings={cfg.text.embeddings} must hold {{instruction: tensor [L, D]}}")
        return {str(k): v.float() for k, v in table.items()}
    if cfg.text.encoder_path is not None:
        from awp_rl.modules.text import T5TextEncoder

        encoder = T5TextEncoder(cfg.text.encoder_path, max_length=int(cfg.text.max_length))
        tasks = sorted(set(_task_strings(Path(cfg.data.path)).values()))
        return dict(zip(tasks, encoder.encode(tasks).float()))
    return None


class LiberoWindows:
    """Window batches ready for the policy: frames resized to ``image_size``, the task's text attached.

    Args:
        sampler: a window sampler (``sample() -> TensorDict [B]`` with ``episode``).
        storage: the step storage (its ``episode`` and ``task_index`` give each episode's task).
        image_size: side of the frames the policy sees.
        views: camera keys to resize (history and ``("next", view)`` futures).
        text: ``{instruction: [L, D]}`` and ``tasks`` ``{task_index: instruction}``, or ``None``.
    """

    def __init__(self, sampler, storage, image_size: int, views, text=None, tasks=None):
        from awp_rl.data.storage import storage_data

        self.sampler, self.image_size, self.views = sampler, int(image_size), tuple(views)
        self.text_table = self.text_of_episode = None
        if text is not None:
            data = storage_data(storage)
            if "task_index" not in data.keys():
                raise KeyError("text conditioning needs the 'task_index' column in the dataset")
            order = sorted(tasks)  # task_index -> row of the embedding table
            unknown = sorted({tasks[t] for t in order} - set(text))
            if unknown:
                raise KeyError(f"no text embedding for the task(s) {unknown[:3]}")
            self.text_table = torch.stack([text[tasks[t]] for t in order])  # [n_tasks, L, D]
            row = {t: i for i, t in enumerate(order)}
            episode, task = data.get("episode").reshape(-1).tolist(), data.get("task_index").reshape(-1).tolist()
            self.text_of_episode = torch.zeros(max(episode) + 1, dtype=torch.long)
            for e, t in zip(episode, task):
                self.text_of_episode[e] = row[int(t)]

    # the wrapped sampler's, so Trainer saves / restores its RNG on resume and counts samples per step
    @property
    def generator(self):
        return getattr(self.sampler, "generator", None)

    @property
    def batch_size(self):
        return getattr(self.sampler, "batch_size", 1)

    def _resize(self, frames: torch.Tensor) -> torch.Tensor:
        if tuple(frames.shape[-2:]) == (self.image_size, self.image_size):
            return frames
        lead = frames.shape[:-3]  # [B, T, 3, H, W] -> [B*T, 3, h, w]
        x = F.interpolate(frames.reshape(-1, *frames.shape[-3:]).float(), size=(self.image_size,) * 2,
                          mode="bilinear", antialias=True, align_corners=False)
        return x.round().clamp(0, 255).to(torch.uint8).reshape(*lead, 3, self.image_size, self.image_size)

    def sample(self) -> TensorDictBase:
        batch = self.sampler.sample()
        for view in self.views:
            for key in (view, ("next", view)):
                value = batch.get(key, None)
                if value is not None:
                    batch.set(key, self._resize(value))
        if self.text_of_episode is not None:
            batch.set("text_embedding", self.text_table[self.text_of_episode[batch.get("episode").reshape(-1)]])
        return batch


# frames read and resized at a time by tokenizer_frames (256 LIBERO frames of 256x256 are 0.2 GB as float)
RESIZE_CHUNK = 256


def tokenizer_frames(storage, views, image_size: int, max_frames: int = 20000, seed: int = 0,
                     chunk: int = RESIZE_CHUNK) -> TensorStorage:
    """A random sample of the stored frames of every view, resized (the tokenizer trains on these).

    The output of each view is allocated once and filled ``chunk`` frames at a time, so the peak
    memory is about the size of the (resized, uint8) result, not that of all the sampled frames at
    full resolution as float."""
    from awp_rl.data.storage import storage_data

    data = storage_data(storage)
    n = data.shape[0]
    idx = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_frames].sort().values
    resize = LiberoWindows(None, None, image_size, views)._resize
    chunk = max(1, int(chunk))
    sample = {}
    for v in views:
        frames = data.get(v)
        if len(idx) == 0:
            sample[v] = resize(frames[idx])
            continue
        first = resize(frames[idx[:chunk]])
        out = torch.empty((len(idx), *first.shape[1:]), dtype=first.dtype)
        out[:len(first)] = first
        for i in range(chunk, len(idx), chunk):
            out[i:i + chunk] = resize(frames[idx[i:i + chunk]])
        sample[v] = out
    return TensorStorage(TensorDict(sample, batch_size=[len(idx)]))


# ---------------------------------------------------------------------------------------------
# model
# ---------------------------------------------------------------------------------------------
def make_libero_policy(cfg: DictConfig, dims: dict, tokenizer, normalizers, text_dim: int | None):
    """AdaWorldPolicy of ``cfg.model`` sized from the data (builders' make_policy knows only PushT/contact)."""
    from awp_rl.modules import ActionExpert, AdaWorldPolicy, WorldModel
    from awp_rl.modules.config import preset
    from awp_rl.modules.policy import AWPKeys

    sizes = preset(str(cfg.model.preset), latent_channels=tokenizer.latent_channels, action_dim=dims["action_dim"],
                   state_dim=dims["state_dim"])
    horizons = replace(sizes.horizons, **OmegaConf.to_container(cfg.model.horizons, resolve=True))
    wm, ae = sizes.world_model, sizes.action_expert
    if text_dim is not None:  # the pooled instruction embedding joins the shared conditioning
        wm, ae = replace(wm, text_pool_dim=text_dim), replace(ae, text_pool_dim=text_dim)
    torch.manual_seed(int(cfg.seed))
    return AdaWorldPolicy(WorldModel(wm), ActionExpert(ae), None, tokenizer=tokenizer, horizons=horizons,
                          fusion=str(cfg.model.fusion), num_steps=int(cfg.model.num_steps), normalizers=normalizers,
                          keys=AWPKeys(views=dims["views"]), known_attends_known=flag(cfg, "model.known_attends_known", False))


# ---------------------------------------------------------------------------------------------
# env
# ---------------------------------------------------------------------------------------------
def quat_to_axis_angle(quat: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` (x, y, z, w; robosuite's order) -> axis-angle ``[..., 3]``.

    >>> q = torch.tensor([0.0, 0.0, math.sin(0.25), math.cos(0.25)])  # 0.5 rad about z
    >>> quat_to_axis_angle(q)
    tensor([0.0000, 0.0000, 0.5000])
    """
    w = quat[..., 3:4].clamp(-1.0, 1.0)
    den = (1.0 - w * w).clamp_min(0.0).sqrt()
    angle = 2.0 * torch.acos(w)
    scale = torch.where(den > 1e-8, angle / den.clamp_min(1e-8), torch.zeros_like(den))
    return quat[..., :3] * scale


class QuatToAxisAngle(ObservationTransform):
    """``state`` = [eef pos 3, quat 4, rest] -> [eef pos 3, axis-angle 3, rest] (the LeRobot LIBERO state)."""

    def __init__(self, in_keys=("state",), quat_slice: tuple[int, int] = (3, 7)):
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.lo, self.hi = quat_slice

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        aa = quat_to_axis_angle(state[..., self.lo:self.hi])
        return torch.cat([state[..., :self.lo], aa, state[..., self.hi:]], dim=-1)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        for key in self.in_keys:
            spec = observation_spec[key]
            shape = (*spec.shape[:-1], spec.shape[-1] - 1)
            observation_spec[key] = Unbounded(shape, dtype=spec.dtype, device=spec.device)
        return observation_spec


class ConstantEntry(Transform):
    """Writes a fixed tensor (e.g. the task's text embedding) into every reset and step output."""

    def __init__(self, key: str, value: torch.Tensor):
        super().__init__(in_keys=[], out_keys=[key])
        self.key, self.value = key, value

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset.set(self.key, self.value.clone())

    def _step(self, tensordict, next_tensordict):
        return next_tensordict.set(self.key, self.value.clone())

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.key] = Unbounded(self.value.shape, dtype=self.value.dtype,
                                               device=observation_spec.device)
        return observation_spec


def make_libero_env(cfg: DictConfig, task_id: int, seed: int | None = None, text=None):
    """torchrl ``LiberoEnv`` with the data contract's keys and a ``T_c`` frame history.

    ``("observation", "image" | "wrist_image" | "state")`` -> ``pixels`` / ``pixels_wrist`` / ``state``;
    the init states are cycled in order (LIBERO's fixed 50-trial protocol).
    """
    if _libero_root() is None:
        raise RequirementsError(f"LiberoEnv needs the package 'libero': {LIBERO_INSTALL}")
    from torchrl.envs import LiberoEnv

    size = int(cfg.env.image_size)
    env = LiberoEnv(str(cfg.env.suite), int(task_id), camera_height=size, camera_width=size, camera=str(cfg.env.camera),
                    wrist_camera=cfg.env.wrist_camera, proprio_keys=tuple(cfg.env.proprio_keys),
                    init_state_mode="cycle", max_episode_steps=int(cfg.env.max_steps))
    pairs = [(("observation", "image"), "pixels"), (("observation", "state"), "state")]
    if cfg.env.wrist_camera is not None:
        pairs.append((("observation", "wrist_image"), "pixels_wrist"))
    transforms: list[Transform] = [RenameTransform([a for a, _ in pairs], [b for _, b in pairs])]
    if cfg.env.state_format == "axis_angle":
        transforms.append(QuatToAxisAngle())
    elif cfg.env.state_format != "raw":
        raise ValueError(f"env.state_format must be 'axis_angle' or 'raw', got {cfg.env.state_format!r}")
    if text is not None:
        instruction = env.instruction if hasattr(env, "instruction") else None
        if instruction not in text:
            raise KeyError(f"no text embedding for the LIBERO instruction {instruction!r}")
        transforms.append(ConstantEntry("text_embedding", text[instruction]))
    history = int(cfg.model.horizons.history)
    if history > 1:
        for _, key in pairs:
            dim = -2 if key == "state" else -4
            transforms += [UnsqueezeTransform(dim, in_keys=[key]), CatFrames(N=history, dim=dim, in_keys=[key])]
    env = TransformedEnv(env, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def evaluate_libero(cfg: DictConfig, policy, text=None) -> list:
    """Success rate per task of the suite (``eval.n_trials`` trials each) as results-table rows."""
    from awp_rl.evaluation import evaluate_policy, SuiteRow

    task_ids = list(cfg.env.task_ids) if cfg.env.task_ids is not None else list(range(10))
    rows = []
    for task_id in task_ids:
        factory = partial(_env_for_seed, cfg, int(task_id), text)
        result = evaluate_policy(policy, factory, range(int(cfg.eval.n_trials)), n_action_steps=int(cfg.eval.n_action_steps),
                                 max_steps=int(cfg.env.max_steps), num_steps=cfg.eval.num_steps, success_key="success",
                                 method="AWP", domain=f"task {task_id}", progress=True)
        print(f"[eval] task {task_id}: success {result.success_rate:.2f} ({result.n_episodes} trials)", flush=True)
        rows.append(SuiteRow("AWP", f"task {task_id}", result))
    return rows


# what a checkpoint of this recipe was trained on (its extra["config"]): a resumed run must match it
RESUME_FIELDS = ("data.path", "data.key_map", "data.normalizers", "env.suite", "env.image_size", "env.camera",
                 "env.wrist_camera", "env.proprio_keys", "env.state_format", "text.embeddings", "text.encoder_path",
                 "text.max_length", "seed")
_PATH_FIELDS = ("data.path", "text.embeddings", "text.encoder_path")


def _resume_value(config: dict, field: str):
    value = config
    for part in field.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    if field in _PATH_FIELDS and value is not None:
        return str(Path(value).resolve())
    return value


def check_resume(cfg: DictConfig, path: Path) -> None:
    """Refuse (ValueError) to resume the checkpoint at ``path`` when it was trained with another
    dataset, column map, suite, cameras, text or seed (:data:`RESUME_FIELDS`, each difference named)
    or is past ``train.steps``; nothing to check without a checkpoint. ``env.task_ids`` may differ:
    it chooses only the evaluated tasks of the suite."""
    from awp_rl.checkpoint import read_checkpoint

    if not path.is_file():
        return
    extra = read_checkpoint(path)["extra"]
    saved, now = extra.get("config"), OmegaConf.to_container(cfg, resolve=True)
    if isinstance(saved, dict):
        diffs = [f"{f}: checkpoint {_resume_value(saved, f)!r}, this run {_resume_value(now, f)!r}"
                 for f in RESUME_FIELDS if _resume_value(saved, f) != _resume_value(now, f)]
        if diffs:
            raise ValueError(f"train.resume=true: {path} was trained with another configuration ({'; '.join(diffs)}); "
                             "use another output_dir for this run, or train afresh with train.resume=false "
                             "(which replaces the checkpoint)")
    refuse_past_steps(extra, int(cfg.train.steps), path, flag="train.resume")


def _env_for_seed(cfg, task_id, text, seed):
    return make_libero_env(cfg, task_id, seed=seed, text=text)


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------
@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig) -> None:
    check_config(cfg, Path(__file__).with_name("config.yaml"))  # a misspelt preset field or + override: refused
    check_options(cfg)  # and the options of loss / tokenizer / horizons, before the data is converted
    try:
        check_requirements(cfg)  # fail before any time is spent
    except RequirementsError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    torch.manual_seed(int(cfg.seed))
    out = output_dir(cfg)
    path = out / "checkpoints" / LAST_CHECKPOINT
    if flag(cfg, "train.resume", False):  # refused before config.json, the data cache or tokenizer.pt is replaced
        check_resume(cfg, path)  # another dataset / suite / text, or past train.steps: refused, named
    (out / "config.json").write_text(json.dumps(OmegaConf.to_container(cfg, resolve=True), indent=1, default=str))

    storage = load_libero_data(cfg)
    dims = data_dims(storage, wrist_camera=cfg.env.wrist_camera is not None)
    text = load_task_text(cfg)
    tasks = _task_strings(Path(cfg.data.path)) if text is not None else None
    print(f"[data] {len(storage)} steps, action {dims['action_dim']}, state {dims['state_dim']}, "
          f"views {dims['views']}, frames {dims['image_hw']} -> {cfg.env.image_size}", flush=True)

    tokenizer = make_tokenizer(cfg)
    tok_cfg = cfg.tokenizer.get("train", {}) or {}
    # the frame sample only for a tokenizer that trains (fit_tokenizer returns a fixed one as is)
    frames = (tokenizer_frames(storage, dims["views"], int(cfg.env.image_size), seed=int(cfg.seed))
              if getattr(tokenizer, "trainable", False) else None)
    tokenizer, info = fit_tokenizer(tokenizer, frames, out / "tokenizer.pt", steps=int(tok_cfg.get("steps", 0)),
                                    batch_size=int(tok_cfg.get("batch_size", 64)), lr=float(tok_cfg.get("lr", 1e-3)),
                                    keys=dims["views"], seed=int(cfg.seed), progress=True)
    print(f"[tokenizer] {info}", flush=True)

    text_dim = next(iter(text.values())).shape[-1] if text else None
    policy = make_libero_policy(cfg, dims, tokenizer, make_normalizers(cfg, storage), text_dim)
    loss = make_loss(cfg, policy)
    optimizer = make_optimizer(cfg, policy.parameters())
    steps = int(cfg.train.steps)
    logger = make_logger(cfg.logger.backend, out / "logs")
    sampler = LiberoWindows(make_sampler(cfg, storage), storage, int(cfg.env.image_size), dims["views"], text, tasks)
    trainer = Trainer(policy, loss, sampler, optimizer, steps=steps, scheduler=make_scheduler(cfg, optimizer, steps),
                      grad_clip=cfg.train.grad_clip, ema_decay=cfg.train.ema_decay, bf16=flag(cfg, "train.bf16", False),
                      log_every=int(cfg.train.log_every), checkpoint_every=int(cfg.train.checkpoint_every),
                      checkpoint_dir=out / "checkpoints", logger=logger,
                      checkpoint_extra={"recipe": "libero", "config": OmegaConf.to_container(cfg, resolve=True)})
    if flag(cfg, "train.resume", False):  # check_resume ran at the start
        if trainer.resume():
            print(f"[train] resumed at step {trainer.step}", flush=True)
    else:  # a fresh run: the old checkpoint goes now (an interrupted fresh run must not resume it later)
        path.unlink(missing_ok=True)
    truncate_csv_logs(logger, trainer.step)  # a fresh run's loss curve starts empty
    summary = trainer.train()  # writes the checkpoint when it trained (or there is none)
    print(f"[train] {summary.steps} steps in {summary.seconds:.0f}s ({summary.samples_per_second:.1f} samples/s), "
          f"final loss {summary.final_loss:.4f}; checkpoint {path}", flush=True)

    if cfg.eval.enabled:
        from awp_rl.results import write_results

        rows = evaluate_libero(cfg, trainer.eval_policy, text)
        mean = sum(r.result.success_rate for r in rows) / len(rows)
        # the caption's score is LIBERO's (not PushT's coverage); name=<run> keeps one run from
        # overwriting another's results.md
        paths = write_results(rows, Path(cfg.results_dir), name=str(cfg.get("name", None) or "results"),
                              title=f"AWP on {cfg.env.suite}", score_text="the per-episode maximum reward",
                              meta={"mean_success": mean, "suite": str(cfg.env.suite),
                                    "trials_per_task": int(cfg.eval.n_trials)})
        print(f"[eval] mean success {mean:.3f}; {paths['md']}", flush=True)


if __name__ == "__main__":
    main()
