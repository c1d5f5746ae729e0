"""The pieces a recipe is built from, each made from a plain config object.

Every ``make_<thing>(cfg)`` takes the recipe config — an OmegaConf ``DictConfig`` (what hydra
passes to ``recipes/*/main.py``), a nested ``dict`` or a dataclass — and reads only the fields it
needs, with the defaults below where a field is missing. So a recipe can be rebuilt, and any one
piece replaced, in a notebook::

    from hydra import compose, initialize_config_dir
    with initialize_config_dir(config_dir="/abs/path/recipes/pusht", version_base="1.3"):
        cfg = compose("config", overrides=["data.n_episodes=4"])
    storage = make_dataset(cfg)
    policy = make_policy(cfg, normalizers=make_normalizers(cfg, storage))

Config fields read here (``recipes/pusht/config.yaml`` documents each one):

==============  ==============================================================================
``env``         ``name`` (``pusht`` | ``contact``), ``image_size``, ``max_steps``, ``obs_keys``
                (PushT), ``cameras`` (contact)
``data``        ``n_episodes``, ``first_seed``, ``path``, ``in_memory``, ``normalizers``
``tokenizer``   a :func:`awp_rl.modules.tokenizers.make_tokenizer` config (``kind`` + its
                arguments); ``train`` (its own training, see :mod:`awp_rl.training`) is ignored here
``model``       ``preset``, ``sizes`` (per-stream :class:`~awp_rl.modules.config.StreamConfig`
                overrides), ``horizons``, ``fusion``, ``num_steps``, ``with_world_model``,
                ``with_force``, ``known_attends_known``
``loss``        keyword arguments of :class:`~awp_rl.objectives.awp_loss.AWPLoss`
``optim``       ``lr``, ``betas``, ``weight_decay``, ``eps``, ``decay_steps``, ``final_lr_fraction``
``train``       ``batch_size`` (per process), ``steps``
==============  ==============================================================================

>>> cfg = {"env": {"name": "pusht", "image_size": 32}, "model": {"preset": "tiny"},
...        "tokenizer": {"kind": "pixel_patch", "patch": 8}}
>>> policy = make_policy(cfg)
>>> policy.horizons.horizon, policy.keys.views
(8, ('pixels',))
"""
from __future__ import annotations

import dataclasses
import json
import os
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from awp_rl._schema import FALSE_WORDS as _FALSE, TRUE_WORDS as _TRUE
from awp_rl.modules.config import Horizons, StreamConfig, preset

__all__ = [
    "TASKS", "as_config", "task_dims", "make_env", "make_env_factory", "make_expert", "make_dataset",
    "make_normalizers", "make_sampler", "make_tokenizer", "make_policy", "make_loss", "make_optimizer",
    "make_scheduler", "ConstantThenLinear", "make_trainer", "make_trained_tokenizer", "make_domains", "eval_seeds",
    "make_diffusion_baseline", "make_methods", "run_evaluation", "write_report", "eval_partial_path", "output_dir",
    "run_recipe", "run_request", "check_resume", "refuse_past_steps", "flag",
]

TASKS = ("pusht", "contact")

# per task: data sizes, the camera keys the policy reads, and the default normalisers
_TASK_INFO = {
    "pusht": {"action_dim": 2, "state_dim": 2, "force_dim": None, "views": ("pixels",), "score_key": None,
              "normalizers": {"action": "minmax", "state": "minmax"}},
    "contact": {"action_dim": 3, "state_dim": 3, "force_dim": 6, "views": ("pixels", "pixels_wrist"),
                "score_key": "coverage",  # its reward is the coverage's increase per step
                "normalizers": {"action": "minmax", "state": "minmax",
                                "force": {"type": "quantile", "q_low": 0.01, "q_high": 0.99}}},
}
_CONTACT_CAMERA_KEYS = {"static": "pixels", "wrist": "pixels_wrist"}


# ----------------------------------------------------------------------------------------- config
def as_config(cfg: Any) -> DictConfig:
    """Any plain config (``DictConfig``, ``dict``, dataclass instance) as a ``DictConfig``.

    >>> as_config({"model": {"preset": "tiny"}}).model.preset
    'tiny'
    """
    if isinstance(cfg, DictConfig):
        return cfg
    if cfg is None:
        return OmegaConf.create({})
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return OmegaConf.create(dataclasses.asdict(cfg))
    if isinstance(cfg, Mapping):
        return OmegaConf.create(dict(cfg))
    raise TypeError(f"expected a config (DictConfig, dict or dataclass instance), got {type(cfg).__name__}")


def _get(cfg: DictConfig, key: str, default: Any = None) -> Any:
    value = OmegaConf.select(cfg, key, default=default)
    return default if value is None else value


def flag(cfg: DictConfig, key: str, default: bool) -> bool:
    """A boolean field: hydra reads only ``true``/``false`` from the command line as booleans, so
    ``resume=no`` arrived as the string ``"no"`` — True to ``bool()``. yes/no/on/off/1/0 are read as
    YAML reads them; anything else is refused by name.

    >>> flag(as_config({"resume": "no"}), "resume", False), flag(as_config({}), "resume", True)
    (False, True)
    """
    value = _get(cfg, key, default)
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.lower() in _TRUE + _FALSE:
        return value.lower() in _TRUE
    raise ValueError(f"{key}={value!r}: expected true or false")


# sections whose options are passed on by name (checked by check_options): config.yaml lists some of them
OPEN_SECTIONS = ("tokenizer", "loss", "eval.adaol.hook", "baselines.diffusion_actor")
# keys of several valid forms, checked by what reads them: a normaliser is a name or a spec mapping
# (make_normalizers), the horizons are Horizons fields (check_options)
LOOSE_KEYS = ("data.normalizers", "model.horizons")
# keys of other kinds than their default (make_domains reads them): a list of names, one name, or for
# contact a mapping {name: shift}
OTHER_KINDS = {"eval.domains": (list, str, dict)}


def check_config(cfg: Any, base: str | os.PathLike | Mapping) -> None:
    """A recipe's composed config against its ``config.yaml`` (``base``): a key it lacks (a misspelt
    one in a preset file or a ``+`` override, which hydra merges silently) or a value of another kind
    than the default (``model.x0_prediction=world_model``, a string where a list goes) is refused by name. The
    :data:`OPEN_SECTIONS` take options ``config.yaml`` does not list; :func:`check_options` checks them;
    :data:`LOOSE_KEYS` and :data:`OTHER_KINDS` take more forms than their defaults (their builders check them).
    The recipes' ``main.py`` call it first; :func:`run_recipe` does not (a programmatic config need
    not carry every field).
    """
    from awp_rl._schema import check_config as _check

    _check(cfg, base, free=OPEN_SECTIONS, loose=LOOSE_KEYS, kinds=OTHER_KINDS)


_ABSENT = object()


def _get_or_null(cfg: DictConfig, key: str, default: Any) -> Any:
    """Like :func:`_get` for a field whose ``null`` means "off": an explicit null stays ``None``,
    the default applies only when the key is absent.

    >>> _get_or_null(as_config({"train": {"grad_clip": None}}), "train.grad_clip", 1.0) is None
    True
    >>> _get_or_null(as_config({"train": {}}), "train.grad_clip", 1.0)
    1.0
    """
    value = OmegaConf.select(cfg, key, default=_ABSENT)
    return default if value is _ABSENT else value


def _plain(value: Any) -> Any:
    """DictConfig / ListConfig -> dict / list (other values unchanged)."""
    if isinstance(value, (DictConfig,)) or OmegaConf.is_list(value):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _task(cfg: DictConfig) -> str:
    name = _get(cfg, "env.name", "pusht")
    if name not in TASKS:
        raise ValueError(f"env.name must be one of {TASKS}, got {name!r}")
    return name


def task_dims(cfg: Any) -> dict[str, Any]:
    """Action / state / force sizes and camera keys of the config's task.

    >>> task_dims({"env": {"name": "contact"}})["views"]
    ('pixels', 'pixels_wrist')
    """
    cfg = as_config(cfg)
    name = _task(cfg)
    info = dict(_TASK_INFO[name])
    if name == "pusht" and flag(cfg, "env.block_pose_in_state", False):
        # agent xy + block x, y, angle (privileged state); the angle as cos, sin with env.block_angle=cos_sin
        info["state_dim"] = 5 if _get(cfg, "env.block_angle", "radians") == "radians" else 6
    if name == "contact":
        cams = tuple(_get(cfg, "env.cameras", ("static", "wrist")))
        unknown = [c for c in cams if c not in _CONTACT_CAMERA_KEYS]
        if unknown or not cams:
            raise ValueError(f"env.cameras must be a non-empty subset of {tuple(_CONTACT_CAMERA_KEYS)}, got {cams}")
        info["views"] = tuple(_CONTACT_CAMERA_KEYS[c] for c in cams)
    return info


def score_key(cfg: Any) -> str | None:
    """The entry whose per-episode maximum is the score: ``eval.score_key``, else the task's
    (PushT ``None``: the reward; contact ``"coverage"`` — its reward is the increase per step, so
    its maximum would score the best single step). An explicit ``null`` means the reward.

    >>> score_key({"env": {"name": "contact"}}), score_key({"env": {"name": "contact"}, "eval": {"score_key": None}})
    ('coverage', None)
    """
    cfg = as_config(cfg)
    return _get_or_null(cfg, "eval.score_key", _TASK_INFO[_task(cfg)]["score_key"])


# --------------------------------------------------------------------------------------------- env
def _env_kwargs(cfg: DictConfig) -> dict[str, Any]:
    """JSON-serialisable keyword arguments of the task's env factory (saved with a dataset)."""
    name = _task(cfg)
    if name == "pusht":
        kwargs = {"image_size": int(_get(cfg, "env.image_size", 96)),
                  "obs_keys": list(_get(cfg, "env.obs_keys", ["pixels", "state"])),
                  "max_steps": int(_get(cfg, "env.max_steps", 300))}
        if flag(cfg, "env.block_pose_in_state", False):
            kwargs["block_pose_in_state"] = True
        angle = _get(cfg, "env.block_angle", "radians")
        if angle != "radians":  # left out at the default: datasets collected before the option still match
            kwargs["block_angle"] = angle
        return kwargs
    return {"image_size": int(_get(cfg, "env.image_size", 64)),
            "cameras": list(_get(cfg, "env.cameras", ["static", "wrist"])),
            "max_steps": int(_get(cfg, "env.max_steps", 200))}


def _build_env(task: str, history: int = 1, seed: int | None = None, shift: Any = None, **kwargs):
    if task == "pusht":
        from awp_rl.envs.pusht import make_pusht_env

        block_in_state = kwargs.pop("block_pose_in_state", False)
        obs_keys = tuple(kwargs.get("obs_keys", ("pixels", "state")))
        if block_in_state and "block_pose" not in obs_keys:
            obs_keys += ("block_pose",)
        kwargs["obs_keys"] = obs_keys
        env = make_pusht_env(history=history, seed=seed, shift=shift, **kwargs)
        if block_in_state:  # privileged: state = [agent x, y, block x, y, angle (or cos, sin)]
            from torchrl.envs import CatTensors

            env.append_transform(CatTensors(["state", "block_pose"], "state", del_keys=True, sort=False))
        return env
    from awp_rl.envs.contact import make_contact_env
    from torchrl.envs import StepCounter, TransformedEnv

    kwargs["cameras"] = tuple(kwargs.get("cameras", ("static", "wrist")))
    env = make_contact_env(history=history, seed=seed, shift=shift, render=True, **kwargs)
    # a step counter, as on PushT (experts and evaluation loops read "step_count")
    return env.append_transform(StepCounter()) if isinstance(env, TransformedEnv) else TransformedEnv(env, StepCounter())


def make_env(cfg: Any, *, history: int | None = None, seed: int | None = None, shift: Any = None):
    """The task's TorchRL env.

    Args:
        cfg: the recipe config (``env.*``; the default ``history`` is the policy's, ``T_c`` or
            ``model.horizons.force_history`` when that is longer).
        history: frames per observation (1 for collecting demonstrations; for a policy the default,
            ``max(T_c, force_history)``).
        seed: seed of the first reset.
        shift: PushT: a shift name (``"texture"``, ``"light"``, ``"color"``) or ``None``;
            contact: a :class:`~awp_rl.envs.contact.ContactShift` or a dict of its fields.
    """
    cfg = as_config(cfg)
    if history is None:
        history = _obs_history(cfg)
    return _build_env(_task(cfg), history=history, seed=seed, shift=shift, **_env_kwargs(cfg))


def make_env_factory(cfg: Any, *, history: int | None = None, shift: Any = None) -> Callable:
    """``factory(seed=None)`` building :func:`make_env` (picklable, for parallel envs and evaluation)."""
    cfg = as_config(cfg)
    if history is None:
        history = _obs_history(cfg)
    shift = _plain(shift)
    return partial(_build_env, _task(cfg), history, shift=shift, **_env_kwargs(cfg))


# ------------------------------------------------------------------------------------------ data
class _PushTExpertFn:
    """``(env, td) -> action`` of the scripted PushT expert; replans from scratch at every reset."""

    def __init__(self, seed: int = 0):
        from awp_rl.envs.pusht_expert import PushTExpert

        self.expert = PushTExpert(seed=seed)

    def __call__(self, env, td):
        if int(td.get("step_count", torch.zeros(1)).reshape(-1)[0]) == 0:
            self.expert.reset(env)
        return torch.as_tensor(self.expert.act(env), dtype=torch.float32)


def make_expert(cfg: Any):
    """The task's scripted expert in the form :func:`~awp_rl.data.collect.collect_demonstrations` takes."""
    cfg = as_config(cfg)
    if _task(cfg) == "pusht":
        return _PushTExpertFn(seed=int(_get(cfg, "data.expert_seed", 0)))
    from awp_rl.envs.contact_expert import ContactExpert

    return ContactExpert(**_plain(_get(cfg, "data.expert", {})))


def _non_default_kwargs(cls: type, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``kwargs`` that differ from the defaults of ``cls``'s constructor (an
    argument without a default, or not in its signature, is kept).

    >>> from awp_rl.envs.contact_expert import ContactExpert
    >>> _non_default_kwargs(ContactExpert, {"target_force": 7, "speed": 0.004})
    {'speed': 0.004}
    """
    import inspect

    params = inspect.signature(cls.__init__).parameters
    return {k: v for k, v in kwargs.items()
            if k not in params or params[k].default is inspect.Parameter.empty or v != params[k].default}


def _expert_kwargs(cfg: DictConfig) -> dict[str, Any]:
    """The expert's settings that are part of a dataset's request: those that differ from the
    expert's own defaults (``data.expert`` for the contact task, ``data.expert_seed`` for PushT), so
    datasets collected with the default expert (before the expert was part of the request) still match."""
    if _task(cfg) == "pusht":
        from awp_rl.envs.pusht_expert import PushTExpert

        return _non_default_kwargs(PushTExpert, {"seed": int(_get(cfg, "data.expert_seed", 0))})
    from awp_rl.envs.contact_expert import ContactExpert

    return _non_default_kwargs(ContactExpert, _plain(_get(cfg, "data.expert", {})) or {})


def _dataset_path(cfg: DictConfig) -> Path:
    path = _get(cfg, "data.path", None)
    if path is None:
        path = Path(_get(cfg, "output_dir", "outputs")) / "demos"
    return Path(path)


def make_dataset(cfg: Any, *, progress: bool = True):
    """Collect (or reopen) the expert demonstrations of ``cfg``: a step-level TorchRL storage.

    ``data.n_episodes`` episodes from seeds ``data.first_seed, +1, ...`` (PushT: from
    :data:`~awp_rl.envs.pusht_expert.DEMO_SEED_OFFSET`, disjoint from the evaluation seeds) are
    written to ``data.path`` (default ``<output_dir>/demos``); an existing dataset of the same
    request is reused, an interrupted collection resumes. ``data.in_memory`` reads it into RAM.

    A dataset of another request (other episodes, env options, expert settings: contact
    ``data.expert``, PushT ``data.expert_seed``) is replaced only in a fresh run's
    own folder; a ``data.path`` given explicitly (demonstrations shared between runs) or a
    ``resume=true`` run (its checkpoint was trained on them) refuses with an error naming what
    differs instead of overwriting them.
    """
    from awp_rl.data.collect import DatasetRequestError, collect_demonstrations, load_demonstrations
    from awp_rl.envs.pusht_expert import DEMO_SEED_OFFSET

    cfg = as_config(cfg)
    task = _task(cfg)
    first_seed = int(_get(cfg, "data.first_seed", DEMO_SEED_OFFSET))
    n = int(_get(cfg, "data.n_episodes", 40))
    path = _dataset_path(cfg)
    kwargs = _env_kwargs(cfg)
    shared = path != Path(_get(cfg, "output_dir", "outputs")) / "demos"  # another run's (or a user's) folder
    keep = shared or flag(cfg, "resume", False)
    try:
        collect_demonstrations(partial(_build_env, task, 1), make_expert(cfg), n, path, seeds=first_seed,
                               progress=progress, env_kwargs=kwargs, max_steps=kwargs["max_steps"], overwrite=not keep,
                               expert_kwargs=_expert_kwargs(cfg))
    except DatasetRequestError as err:
        why = "data.path is given explicitly" if shared else "resume=true"
        raise DatasetRequestError(path, err.differences, f"not replaced because {why}: run with the config they were "
                                                         "collected with, or point data.path elsewhere") from None
    return load_demonstrations(path, in_memory=flag(cfg, "data.in_memory", True))


def make_normalizers(cfg: Any, storage):
    """Normalisers with statistics over every step of ``storage`` (``data.normalizers`` or the task's defaults)."""
    from awp_rl.data.normalizers import Normalizers

    cfg = as_config(cfg)
    spec = _plain(_get(cfg, "data.normalizers", None)) or task_dims(cfg)["normalizers"]
    return Normalizers.from_storage(storage, spec)


def make_sampler(cfg: Any, storage, *, rank: int = 0, batch_size: int | None = None, keys=None):
    """Training windows over ``storage`` (``model.horizons``; ``train.batch_size`` per process).

    The windows reach back ``max(T_c, force_history)`` steps (the policy reads the last ``T_c``
    frames and ``force_history`` force readings); ``keys``: a :class:`~awp_rl.data.windows.WindowKeys`
    (default: the data contract's keys). The sampler of process ``rank`` is seeded with
    ``seed·1000 + rank``: each DDP replica sees other windows (the Trainer reseeds ranks > 0 from
    that seed once more, as it does any sampler given to it).
    """
    from awp_rl.data.windows import make_window_sampler

    cfg = as_config(cfg)
    h = _horizons(cfg)
    batch_size = int(batch_size if batch_size is not None else _get(cfg, "train.batch_size", 32))  # 0: refused below
    return make_window_sampler(storage, _obs_history(cfg), h.horizon, h.future_frames, h.frame_stride, batch_size,
                               keys=keys, seed=int(_get(cfg, "seed", 0)) * 1000 + rank)



# ----------------------------------------------------------------------------------------- model
def _tokenizer_options() -> dict[str, tuple[str, ...]]:
    """``{kind: option names}`` of every known tokenizer kind (its constructor's arguments)."""
    from awp_rl.modules.tokenizers import TOKENIZERS, WAN_VAE_OPTIONS

    options = {kind: _keyword_names(cls.__init__) for kind, cls in TOKENIZERS.items()}
    options["wan_vae"] = WAN_VAE_OPTIONS
    return options


def make_tokenizer(cfg: Any):
    """The image tokenizer E(.) of ``cfg.tokenizer`` (``kind`` + its arguments; ``train`` is skipped).

    The section is shared by the kinds: an option of another known kind than ``kind`` (the recipes'
    ``patch`` of ``pixel_patch`` under ``tokenizer.kind=conv_autoencoder``) is ignored, an option
    no known kind takes is refused.

    >>> make_tokenizer({"tokenizer": {"kind": "conv_autoencoder", "latent_channels": 4}}).latent_channels
    4
    >>> make_tokenizer({"tokenizer": {"kind": "conv_autoencoder", "patch": 8}}).kind
    'conv_autoencoder'
    """
    from awp_rl.modules.tokenizers import make_tokenizer as _make

    return _make(_tokenizer_kwargs(as_config(cfg)))


def _tokenizer_kwargs(cfg: DictConfig) -> dict[str, Any]:
    """``cfg.tokenizer`` without ``train`` and the other kinds' options; an option no kind takes refused."""
    tok = _plain(_get(cfg, "tokenizer", {"kind": "pixel_patch", "patch": 8}))
    if not isinstance(tok, Mapping):
        raise ValueError(f"tokenizer={tok!r}: expected a section (kind: ..., and its options)")
    tok = {k: v for k, v in tok.items() if k != "train"}
    options = _tokenizer_options()
    own = options.get(tok.get("kind"))
    if own is not None:
        others = {name for kind, names in options.items() if kind != tok["kind"] for name in names}
        tok = {k: v for k, v in tok.items() if k == "kind" or k in own or k not in others}
        unknown = sorted(set(tok) - {"kind", *own})
        if unknown and tok["kind"] != "wan_vae":  # make_tokenizer names the Wan VAE's own
            raise ValueError(f"tokenizer.kind={tok['kind']}: unknown option(s) {unknown} in the tokenizer section; "
                             f"{tok['kind']} takes {list(own)}")
    return tok


def make_trained_tokenizer(cfg: Any, storage, *, dist_info=None, progress: bool = True):
    """:func:`make_tokenizer`, trained on the frames of ``storage`` when it is trainable
    (``tokenizer.train.steps`` > 0, required for a trainable kind such as ``conv_autoencoder``: the
    policy freezes its tokenizer) and saved to ``<output_dir>/tokenizer_<n>steps.pt``.

    A saved tokenizer is reused only when its configuration, training settings (steps, batch size,
    lr, seed, camera keys) and data (step count and a CRC of a few frames) match
    (:func:`~awp_rl.training.fit_tokenizer`); otherwise it is retrained. Under DDP rank 0 trains it
    and the other ranks load it.
    """
    from awp_rl.training import DistInfo, fit_tokenizer, require_training_steps

    cfg = as_config(cfg)
    dist_info = dist_info or DistInfo()
    with torch.random.fork_rng(devices=[]):  # initial weights from the run's seed; the global stream untouched
        torch.random.default_generator.manual_seed(int(_get(cfg, "seed", 0)))  # CPU only, as fork_rng restores
        tokenizer = make_tokenizer(cfg)
    train_options = _plain(_get(cfg, "tokenizer.train", {})) or {}
    _refuse_unknown_options("tokenizer.train", train_options, _TOKENIZER_TRAIN_OPTIONS)
    steps = int(_get(cfg, "tokenizer.train.steps", 0))
    if not getattr(tokenizer, "trainable", False):
        return tokenizer
    require_training_steps(tokenizer, steps)  # on every rank, before rank 0 trains and the others wait
    path = Path(_get(cfg, "output_dir", "outputs")) / f"tokenizer_{len(storage)}steps.pt"
    kwargs = dict(steps=steps, batch_size=int(_get(cfg, "tokenizer.train.batch_size", 64)),
                  lr=float(_get(cfg, "tokenizer.train.lr", 1e-3)), keys=task_dims(cfg)["views"],
                  seed=int(_get(cfg, "seed", 0)))
    if dist_info.is_main:
        tokenizer, _ = fit_tokenizer(tokenizer, storage, path, progress=progress, **kwargs)
    if dist_info.world_size > 1:
        import torch.distributed as dist

        dist.barrier()
        if not dist_info.is_main:
            tokenizer, info = fit_tokenizer(tokenizer, storage, path, progress=False, **kwargs)
    return tokenizer


def _refuse_unknown_options(section: str, options: Mapping, known: Sequence[str]) -> None:
    """A section whose options are picked by name: one it does not read (a misspelt one, from a preset
    file or a ``+`` override, which hydra does not check) is refused instead of ignored."""
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"{section}: unknown option(s) {unknown}; expected {sorted(known)}")


def _keyword_names(fn: Callable, skip: Sequence[str] = ("self",)) -> tuple[str, ...] | None:
    """The keyword arguments ``fn`` takes (``None`` when it takes ``**kwargs``: any name)."""
    import inspect

    params = inspect.signature(fn).parameters.values()
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return tuple(p.name for p in params if p.name not in skip and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def _refuse_unknown_kwargs(section: str, options: Any, fn: Callable, skip: Sequence[str] = ("self",)) -> None:
    if not isinstance(options, Mapping):
        raise ValueError(f"{section}={options!r}: expected a section of {getattr(fn, '__qualname__', fn)} arguments")
    known = _keyword_names(fn, skip)
    if known is not None:
        _refuse_unknown_options(section, options, known)


_TOKENIZER_TRAIN_OPTIONS = ("steps", "batch_size", "lr")
_DIFFUSION_ACTOR_OPTIONS = {"model": ("num_steps", "hidden", "depth", "beta_start", "beta_end", "clip_actions"),
                            "train": ("steps", "lr", "batch_size", "weight_decay", "grad_clip")}
_DIFFUSION_ACTOR_KNOWN = ("enabled", *_DIFFUSION_ACTOR_OPTIONS["model"], *_DIFFUSION_ACTOR_OPTIONS["train"])


def check_options(cfg: Any) -> None:
    """The sections whose options are passed on by name, checked before anything runs: ``loss``
    (:class:`~awp_rl.objectives.awp_loss.AWPLoss`), ``eval.adaol.hook`` (:class:`~awp_rl.collectors.adaol.AdaOLHook`,
    its ``lora`` and ``buffer``), ``data.expert`` (the contact expert), ``tokenizer`` and ``tokenizer.train``,
    ``model.horizons`` / ``model.sizes`` and ``baselines.diffusion_actor``. A misspelt option used to
    surface where it was read — the AdaOL hook's after the whole training — or, in a section picked by
    name, not at all.

    >>> check_options({"eval": {"adaol": {"hook": {"lr": 1e-4, "updates_per_step": 2}}}})
    Traceback (most recent call last):
    ...
    ValueError: eval.adaol.hook: unknown option(s) ['updates_per_step']; expected [...]
    """
    from awp_rl.collectors.adaol import AdaOLHook
    from awp_rl.collectors.online import OnlineTransitionBuffer
    from awp_rl.modules.lora import add_lora
    from awp_rl.objectives.awp_loss import AWPLoss

    cfg = as_config(cfg)
    sections = [("loss", AWPLoss.__init__, ("self", "policy")),
                ("eval.adaol.hook", AdaOLHook.__init__, ("self", "policy")),
                ("eval.adaol.hook.lora", add_lora, ("policy",)),
                ("eval.adaol.hook.buffer", OnlineTransitionBuffer.__init__, ("self",))]
    if _task(cfg) == "contact":
        from awp_rl.envs.contact_expert import ContactExpert

        sections.append(("data.expert", ContactExpert.__init__, ("self",)))
    for section, fn, skip in sections:
        options = _plain(_get(cfg, section, None))
        if options is not None:
            _refuse_unknown_kwargs(section, options, fn, skip)
    _tokenizer_kwargs(cfg)
    _refuse_unknown_options("tokenizer.train", _plain(_get(cfg, "tokenizer.train", {})) or {}, _TOKENIZER_TRAIN_OPTIONS)
    _horizons(cfg)
    _size_overrides(cfg)
    _refuse_unknown_options("baselines.diffusion_actor", _plain(_get(cfg, "baselines.diffusion_actor", {})) or {},
                            _DIFFUSION_ACTOR_KNOWN)


def _obs_history(cfg: DictConfig) -> int:
    """Steps of observation history the policy reads: ``T_c``, or ``force_history`` when longer."""
    h = _horizons(cfg)
    return max(h.history, h.n_force_history)


def _horizons(cfg: DictConfig) -> Horizons:
    base = preset(str(_get(cfg, "model.preset", "tiny")), latent_channels=1).horizons
    over = _plain(_get(cfg, "model.horizons", {})) or {}
    unknown = set(over) - {f.name for f in dataclasses.fields(Horizons)}
    if unknown:
        raise ValueError(f"unknown model.horizons fields {sorted(unknown)}; expected those of Horizons")
    return dataclasses.replace(base, **over)


def _size_overrides(cfg: DictConfig) -> dict[str, dict[str, Any]]:
    """``model.sizes``: ``{stream: StreamConfig field overrides}``, unknown streams and fields refused."""
    over = _plain(_get(cfg, "model.sizes", {})) or {}
    unknown = set(over) - {"world_model", "action_expert", "force_predictor"}
    if unknown:
        raise ValueError(f"unknown model.sizes entries {sorted(unknown)}; expected world_model, action_expert, force_predictor")
    known = {f.name for f in dataclasses.fields(StreamConfig)}
    for name, fields in over.items():
        bad = set(fields or {}) - known
        if bad:
            raise ValueError(f"unknown model.sizes.{name} fields {sorted(bad)}; expected a subset of {sorted(known)}")
    return over


def _stream(config: StreamConfig | None, overrides: Mapping | None, name: str) -> StreamConfig | None:
    if config is None or not overrides:
        return config
    return dataclasses.replace(config, **overrides)


def make_policy(cfg: Any, *, tokenizer=None, normalizers=None):
    """The :class:`~awp_rl.modules.AdaWorldPolicy` of ``cfg.model`` (streams of a named preset,
    optionally resized by ``model.sizes.<stream>``).

    Args:
        cfg: the recipe config.
        tokenizer: a (trained) tokenizer; default :func:`make_tokenizer`.
        normalizers: from :func:`make_normalizers`; default none (identity).
    """
    from awp_rl.modules.action_expert import ActionExpert
    from awp_rl.modules.force_predictor import ForcePredictor
    from awp_rl.modules.policy import AdaWorldPolicy, AWPKeys
    from awp_rl.modules.world_model import WorldModel

    cfg = as_config(cfg)
    dims = task_dims(cfg)
    with_wm = flag(cfg, "model.with_world_model", True)
    with_force = flag(cfg, "model.with_force", dims["force_dim"] is not None)
    if with_force and dims["force_dim"] is None:
        raise ValueError(f"model.with_force=true but task {_task(cfg)!r} has no force sensor")
    if tokenizer is None and with_wm:
        tokenizer = make_tokenizer(cfg)
    name = str(_get(cfg, "model.preset", "tiny"))
    sizes = preset(name, latent_channels=tokenizer.latent_channels if tokenizer is not None else 16,
                   action_dim=dims["action_dim"], force_dim=dims["force_dim"] or 6, state_dim=dims["state_dim"])
    over = _size_overrides(cfg)
    wm_cfg = _stream(sizes.world_model, over.get("world_model"), "world_model")
    ae_cfg = _stream(sizes.action_expert, over.get("action_expert"), "action_expert")
    fp_cfg = _stream(sizes.force_predictor, over.get("force_predictor"), "force_predictor")
    x0_prediction = tuple(_plain(_get(cfg, "model.x0_prediction", [])) or ())
    if not with_wm:  # the recipes' default [world_model] names a stream model.with_world_model=false leaves out
        x0_prediction = tuple(n for n in x0_prediction if n != "world_model")
    torch.manual_seed(int(_get(cfg, "seed", 0)))  # the same initial weights in every process
    return AdaWorldPolicy(
        WorldModel(wm_cfg) if with_wm else None,
        ActionExpert(ae_cfg),
        ForcePredictor(fp_cfg) if with_force else None,
        tokenizer=tokenizer if with_wm else None,
        horizons=_horizons(cfg),
        fusion=str(_get(cfg, "model.fusion", "mmsa")),
        num_steps=int(_get(cfg, "model.num_steps", 10)),
        normalizers=normalizers,
        keys=AWPKeys(views=dims["views"]),
        known_attends_known=flag(cfg, "model.known_attends_known", False),
        x0_prediction=x0_prediction,
    )


def make_loss(cfg: Any, policy):
    """:class:`~awp_rl.objectives.awp_loss.AWPLoss` with the keyword arguments of ``cfg.loss``."""
    from awp_rl.objectives.awp_loss import AWPLoss

    cfg = as_config(cfg)
    kwargs = _plain(_get(cfg, "loss", {})) or {}
    p_action = kwargs.get("p_action", 0.5)
    if (isinstance(p_action, (int, float)) and p_action < 1
            and not (policy.has("world_model") or policy.has("force"))):
        raise ValueError(f"loss.p_action={p_action} trains mode II (imagination), but the policy has no world model "
                         "(model.with_world_model=false) and no force predictor: set loss.p_action=1.0, "
                         "or model.with_world_model=true")
    return AWPLoss(policy, **kwargs)


# ------------------------------------------------------------------------------------- optimiser
def make_optimizer(cfg: Any, params) -> torch.optim.AdamW:
    """AdamW over ``params`` (``optim.lr``, ``betas``, ``weight_decay``, ``eps``); paper: lr 1e-4.

    ``optim.fused=true`` takes torch's fused AdamW kernel (one pass per tensor: 35 vs 108 ms per step
    at ``small`` on one core); off by default so that committed runs reproduce bit for bit.
    """
    cfg = as_config(cfg)
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("make_optimizer: no trainable parameters")
    return torch.optim.AdamW(params, lr=float(_get(cfg, "optim.lr", 1e-4)),
                             betas=tuple(float(b) for b in _get(cfg, "optim.betas", (0.9, 0.999))),
                             weight_decay=float(_get(cfg, "optim.weight_decay", 0.0)),
                             eps=float(_get(cfg, "optim.eps", 1e-8)), fused=flag(cfg, "optim.fused", False) or None)


@dataclasses.dataclass
class ConstantThenLinear:
    """The paper's schedule as an lr factor: 1 for the first ``total - decay_steps`` steps, then a
    linear decay over the last ``decay_steps`` steps, the last one training at ``final``.

    (AdaWorldPolicy §Implementation: constant lr, then a linear decay to 1 % of it once the loss
    plateaus, over at most 20k steps.) ``f(s)`` is the factor of the step that follows ``s``
    completed steps — what ``LambdaLR`` asks for (it gives the step after ``s`` scheduler steps
    ``base_lr * f(s)``).

    >>> f = ConstantThenLinear(total_steps=10, decay_steps=4, final=0.01)
    >>> [round(f(s), 4) for s in range(10)]  # steps 1..10
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.7525, 0.505, 0.2575, 0.01]
    """

    total_steps: int
    decay_steps: int
    final: float = 0.01

    def __post_init__(self):
        if self.total_steps < 1 or not 0 <= self.decay_steps <= self.total_steps:
            raise ValueError(f"need total_steps >= 1 and 0 <= decay_steps <= total_steps, got "
                             f"{self.total_steps}, {self.decay_steps}")
        if not 0 < self.final <= 1:
            raise ValueError(f"final lr fraction must be in (0, 1], got {self.final}")

    def __call__(self, step: int) -> float:
        start = self.total_steps - self.decay_steps  # the last step at the full lr
        if step + 1 <= start or self.decay_steps == 0:
            return 1.0
        frac = min(1.0, (step + 1 - start) / self.decay_steps)
        return 1.0 + (self.final - 1.0) * frac


def make_scheduler(cfg: Any, optimizer, total_steps: int | None = None) -> torch.optim.lr_scheduler.LambdaLR:
    """The paper's schedule: constant, then linear decay to ``optim.final_lr_fraction`` (1 %) over
    the last ``optim.decay_steps`` steps (an int, or a fraction of the steps when < 1; paper: <= 20k)."""
    cfg = as_config(cfg)
    total = int(total_steps if total_steps is not None else _get(cfg, "train.steps", 1000))
    if total < 1:
        raise ValueError(f"train.steps={total}: the schedule needs at least one training step (train.steps >= 1)")
    decay = float(_get(cfg, "optim.decay_steps", 0.5))
    decay_steps = int(round(decay * total)) if decay < 1 else int(min(decay, total))
    schedule = ConstantThenLinear(total, decay_steps, float(_get(cfg, "optim.final_lr_fraction", 0.01)))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)


# ---------------------------------------------------------------------------------------- trainer
def make_trainer(cfg: Any, policy, storage, *, dist_info=None, logger=None, loss=None):
    """The :class:`~awp_rl.training.Trainer` of ``cfg.train`` / ``cfg.optim`` for ``policy`` on ``storage``.

    Checkpoints go to ``<output_dir>/checkpoints`` (``train.checkpoint_every``); the EMA, clipping,
    bf16, compile and logging settings come from ``cfg.train``. ``loss`` defaults to :func:`make_loss`.
    ``train.ema_decay`` / ``train.grad_clip`` default to 0.999 / 1.0 when absent; ``null`` (or 0)
    disables the EMA / the clipping.
    """
    from awp_rl.training import DistInfo, Trainer

    cfg = as_config(cfg)
    dist_info = dist_info or DistInfo()
    loss = loss if loss is not None else make_loss(cfg, policy)
    optimizer = make_optimizer(cfg, policy.parameters())
    steps = int(_get(cfg, "train.steps", 1000))
    ema = _get_or_null(cfg, "train.ema_decay", 0.999)
    clip = _get_or_null(cfg, "train.grad_clip", 1.0)
    return Trainer(
        policy, loss, make_sampler(cfg, storage, rank=dist_info.rank), optimizer, steps=steps,
        scheduler=make_scheduler(cfg, optimizer, steps), grad_clip=None if clip in (None, "none") else clip,
        ema_decay=None if ema in (None, 0, "none") else float(ema), bf16=flag(cfg, "train.bf16", False),
        log_every=int(_get(cfg, "train.log_every", 10)), checkpoint_every=int(_get(cfg, "train.checkpoint_every", 0)),
        checkpoint_dir=Path(_get(cfg, "output_dir", "outputs")) / "checkpoints", logger=logger,
        progress=flag(cfg, "train.progress", True), dist_info=dist_info,
        checkpoint_extra={"recipe_config": OmegaConf.to_container(cfg, resolve=True),
                          "run_request": run_request(cfg)},
        compile=flag(cfg, "train.compile", False),
    )


def run_request(cfg: Any) -> dict[str, Any]:
    """What a recipe checkpoint is trained on, by config field: the dataset request (``data.path``
    when it is not the run's own ``<output_dir>/demos``, ``data.n_episodes``, ``data.first_seed``, the env options of :func:`_env_kwargs`,
    the expert's non-default settings) and ``seed``. :func:`make_trainer` records it in every
    checkpoint; a ``resume=true`` run of another request is refused (:func:`check_resume`).

    >>> run_request({"env": {"name": "pusht"}, "data": {"n_episodes": 2}})["data.n_episodes"]
    2
    """
    from awp_rl.envs.pusht_expert import DEMO_SEED_OFFSET

    cfg = as_config(cfg)
    path = _dataset_path(cfg)
    own = Path(_get(cfg, "output_dir", "outputs")) / "demos"  # the run's own demos: a moved run folder still resumes
    request = {"env.name": _task(cfg), "data.path": None if path.resolve() == own.resolve() else str(path.resolve()),
               "data.n_episodes": int(_get(cfg, "data.n_episodes", 40)),
               "data.first_seed": int(_get(cfg, "data.first_seed", DEMO_SEED_OFFSET)),
               **{f"env.{k}": v for k, v in _env_kwargs(cfg).items()},
               "expert": _expert_kwargs(cfg), "seed": int(_get(cfg, "seed", 0))}
    return json.loads(json.dumps(request, default=str))


def check_resume(cfg: Any, path: str | os.PathLike) -> None:
    """Refuse to resume the checkpoint at ``path`` (when there is one) with ``cfg``: a ValueError
    naming every field of :func:`run_request` that differs from the checkpoint's, or saying that the
    checkpoint is past ``train.steps``. Checkpoints written before the request was recorded are
    checked for the step only."""
    from awp_rl.checkpoint import read_checkpoint

    cfg = as_config(cfg)
    path = Path(path)
    if not path.is_file():
        return
    extra = read_checkpoint(path)["extra"]
    saved = extra.get("run_request")
    if saved is not None:
        now = run_request(cfg)
        def show(key, value):  # run_request's data.path is None for the run's own demos
            return "the run's own <output_dir>/demos" if key == "data.path" and value is None else repr(value)

        diffs = [f"{k}: checkpoint {show(k, saved.get(k))}, this run {show(k, now.get(k))}"
                 for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
        if diffs:
            raise ValueError(f"resume=true: {path} was trained with other data or seed ({'; '.join(diffs)}); resume "
                             "with the checkpoint's settings, or train afresh (resume=false, which replaces the "
                             "checkpoint) or in another output_dir")
    refuse_past_steps(extra, int(_get(cfg, "train.steps", 1000)), path)


def refuse_past_steps(extra: Mapping[str, Any], steps: int, path: Path, flag: str = "resume") -> None:
    """A checkpoint (its ``extra``) at a step past ``train.steps`` is not resumed (ValueError): the run
    would train nothing and report the later checkpoint as this run's. ``flag``: the config's switch."""
    step = extra.get("step")
    if step is not None and int(step) > steps:
        raise ValueError(f"{flag}=true: the checkpoint at step {int(step)} ({path}) is past train.steps={steps}: "
                         f"set train.steps >= {int(step)} (or train afresh with {flag}=false, or in another output_dir)")


# ------------------------------------------------------------------------------------- evaluation
_PUSHT_DOMAINS = ("original", "texture", "light", "color")
_CONTACT_SHIFTS = {"tilt": {"tilt_deg": 10.0}, "friction": {"friction": 0.2}, "mass": {"mass_scale": 3.0}}


def make_domains(cfg: Any, domains=None) -> dict[str, Callable]:
    """``{domain: env_factory(seed)}`` for ``eval.domains`` (policy history ``T_c``).

    PushT: ``original``, ``texture``, ``light``, ``color`` (the visual shifts) and ``texture@<k>``
    (one texture, drawn from seed ``k``, kept in every episode and trial). Contact: ``original``
    and physical shifts, given as names of the defaults (``tilt``, ``friction``, ``mass``) or as a
    mapping ``{name: {tilt_deg, friction, mass_scale}}``.

    >>> sorted(make_domains({"env": {"name": "pusht"}, "eval": {"domains": ["original", "light"]}}))
    ['light', 'original']
    """
    cfg = as_config(cfg)
    task = _task(cfg)
    domains = _plain(domains if domains is not None else _get(cfg, "eval.domains", ["original"]))
    if isinstance(domains, str):
        domains = [domains]
    if task == "pusht":
        from awp_rl.envs.pusht import parse_shift

        bad = []
        for d in domains:
            try:
                if d != "original":
                    parse_shift(d)
            except ValueError:
                bad.append(d)
        if bad:
            raise ValueError(f"unknown PushT domain(s) {bad}; expected some of {_PUSHT_DOMAINS} "
                             "or 'texture@<k>' (k a non-negative int)")
        return {d: make_env_factory(cfg, shift=None if d == "original" else d) for d in domains}
    if isinstance(domains, Mapping):
        shifts = dict(domains)
    else:
        bad = [d for d in domains if d != "original" and d not in _CONTACT_SHIFTS]
        if bad:
            raise ValueError(f"unknown contact domain(s) {bad}; expected 'original', {sorted(_CONTACT_SHIFTS)} "
                             "or a mapping {name: {tilt_deg, friction, mass_scale}}")
        shifts = {d: (None if d == "original" else _CONTACT_SHIFTS[d]) for d in domains}
    return {d: make_env_factory(cfg, shift=shift) for d, shift in shifts.items()}


def eval_seeds(cfg: Any) -> list[int]:
    """``eval.n_episodes`` seeds from ``eval.first_seed`` (disjoint from the demonstration seeds).

    >>> eval_seeds({"eval": {"n_episodes": 3, "first_seed": 10}})
    [10, 11, 12]
    """
    cfg = as_config(cfg)
    first, n = int(_get(cfg, "eval.first_seed", 0)), int(_get(cfg, "eval.n_episodes", 20))
    seeds = list(range(first, first + n))
    demo_first = int(_get(cfg, "data.first_seed", 100_000))
    demo = range(demo_first, demo_first + int(_get(cfg, "data.n_episodes", 40)))
    overlap = sorted(set(seeds) & set(demo))
    if overlap:
        raise ValueError(f"evaluation seeds {overlap[:5]} overlap the demonstration seeds "
                         f"{demo.start}..{demo.stop - 1}: move eval.first_seed or data.first_seed")
    return seeds


def make_diffusion_baseline(cfg: Any, storage, *, progress: bool = False):
    """torchrl's ``DiffusionActor`` on low-dim observations (:mod:`awp_rl.baselines`), trained on the
    same windows as AWP for ``baselines.diffusion_actor.steps`` steps: the external reference row.

    Observations: PushT ``state`` (with ``env.block_pose_in_state``; else ``state`` + ``block_pose``,
    which the demonstrations must then hold), contact ``state`` + ``force``.
    """
    from awp_rl.baselines import make_diffusion_baseline as _make, train_diffusion_baseline

    cfg = as_config(cfg)
    h = _horizons(cfg)
    if _task(cfg) == "contact":
        obs_keys = ("state", "force")
    else:
        obs_keys = ("state",) if flag(cfg, "env.block_pose_in_state", False) else ("state", "block_pose")
    opts = _plain(_get(cfg, "baselines.diffusion_actor", {})) or {}
    model_keys = _DIFFUSION_ACTOR_OPTIONS["model"]
    _refuse_unknown_options("baselines.diffusion_actor", opts, _DIFFUSION_ACTOR_KNOWN)
    kwargs = {k: opts[k] for k in model_keys if k in opts}
    torch.manual_seed(int(_get(cfg, "seed", 0)))
    baseline = _make(storage, history=h.history, horizon=h.horizon, obs_keys=obs_keys, **kwargs)
    from awp_rl.data.windows import WindowKeys

    sampler = make_sampler(cfg, storage, batch_size=int(opts.get("batch_size", _get(cfg, "train.batch_size", 64))),
                           keys=WindowKeys(history=obs_keys, future=(), chunk_next=(), static=()))  # what it reads
    train_diffusion_baseline(baseline, sampler, int(opts.get("steps", 2000)), lr=float(opts.get("lr", 3e-4)),
                             progress=progress, **{k: float(opts[k]) for k in ("weight_decay", "grad_clip") if k in opts})
    return baseline


def _n_action_steps(cfg: DictConfig) -> int:
    """``eval.n_action_steps``: actions of each chunk executed before replanning (default half the
    horizon, at least 1), shared by every row of the table.

    >>> _n_action_steps(as_config({"model": {"horizons": {"horizon": 4, "frame_stride": 2}}}))
    2
    """
    return int(_get(cfg, "eval.n_action_steps", max(1, _horizons(cfg).horizon // 2)))


def make_methods(cfg: Any, policy, storage=None) -> dict[str, Any]:
    """The rows of the results table for a trained ``policy``: ``AWP``, for each
    ``eval.ablation_steps`` entry ``n`` an ``AWP (n steps)`` row (the sampling-steps ablation), and
    with ``eval.adaol.enabled`` the ``AWP(ol)`` row (:func:`awp_rl.evaluation.adaol_method`;
    ``eval.adaol.hook``: the :class:`~awp_rl.collectors.adaol.AdaOLHook` arguments), and with
    ``baselines.diffusion_actor.enabled`` torchrl's ``DiffusionActor`` on low-dim state, trained
    here on ``storage`` (:func:`make_diffusion_baseline`)."""
    from awp_rl.evaluation import Method, adaol_method

    cfg = as_config(cfg)
    methods: dict[str, Any] = {"AWP": Method("AWP", policy=policy, num_steps=_get(cfg, "eval.num_steps", None))}
    for n in _get(cfg, "eval.ablation_steps", []) or []:
        methods[f"AWP ({int(n)} steps)"] = Method(f"AWP ({int(n)} steps)", policy=policy, num_steps=int(n))
    if flag(cfg, "eval.adaol.enabled", False):
        # the paper's protocol per domain on a copy of the pre-trained policy: the first
        # adapt_fraction of the seeds adapt online (LoRA, mode-II loss), the rest run frozen
        # (its trials are scored like the other rows: run_evaluation passes the suite's score_key,
        # which adaol_method forwards to the protocol; the reward stays the env's reward)
        n = int(_get(cfg, "eval.n_episodes", 20))
        method = adaol_method(
            policy, adapt_trials=int(round(float(_get(cfg, "eval.adaol.adapt_fraction", 0.5)) * n)),
            hook_kwargs=_plain(_get(cfg, "eval.adaol.hook", {})) or {})
        method.num_steps = _get(cfg, "eval.num_steps", None)
        methods["AWP(ol)"] = method
    if flag(cfg, "baselines.diffusion_actor.enabled", False):
        if storage is None:
            raise ValueError("make_methods: the DiffusionActor baseline is trained on the demonstrations: pass storage")
        baseline = make_diffusion_baseline(cfg, storage, progress=flag(cfg, "train.progress", False))
        n_act = _n_action_steps(cfg)  # as run_evaluation executes the other rows' chunks
        methods["DiffusionActor (low-dim)"] = Method("DiffusionActor (low-dim)", policy=baseline.chunk_actor(n_act))
    return methods


def run_evaluation(cfg: Any, methods: Mapping[str, Any], *, progress: bool = True,
                   partial_path: str | os.PathLike | None = None, fingerprint: Mapping[str, Any] | None = None):
    """Evaluate ``methods`` in every domain of ``eval.domains`` on :func:`eval_seeds` (plus the random
    baseline when ``eval.random_baseline``): a list of :class:`~awp_rl.evaluation.SuiteRow`.

    The score is the per-episode maximum of the reward (PushT) or of :func:`score_key` (the
    contact task: ``coverage``, the erased fraction). ``eval.sample_seed`` seeds the policies' sampling
    noise (AWP rows; the AdaOL trial ``i`` uses ``sample_seed + i``): another value re-evaluates the
    same weights with another noise draw.

    With ``partial_path`` (a JSON file), every finished cell is written there at once (atomically), and the
    cells of an earlier, interrupted evaluation found there are reused instead of re-run — but only
    when that file's ``fingerprint`` (what the cells depend on: the weights, given by the caller, and
    the ``eval`` / ``env`` settings, always added here) equals this one.
    """
    from awp_rl.evaluation import evaluate_suite
    from awp_rl.results import atomic_write_text, load_results

    cfg = as_config(cfg)
    demo_first = int(_get(cfg, "data.first_seed", 100_000))
    settings = {"eval": _plain(_get(cfg, "eval", {})), "env": _plain(_get(cfg, "env", {}))}
    fingerprint = json.loads(json.dumps({**dict(fingerprint or {}), "eval_settings": settings}, default=str))
    completed, on_row, done = [], None, []
    if partial_path is not None:
        partial_path = Path(partial_path)
        if partial_path.exists():
            rows, meta = load_results(partial_path)
            if meta.get("fingerprint") == fingerprint:
                completed = rows
            elif progress:
                print(f"[eval] {partial_path}: from other weights or evaluation settings, not reused", flush=True)

        def on_row(row):
            done.append(row)
            payload = {"meta": {"fingerprint": fingerprint}, "rows": [r.to_dict() for r in done]}
            atomic_write_text(partial_path, json.dumps(payload, default=str) + "\n")

    return evaluate_suite(
        methods, make_domains(cfg), eval_seeds(cfg),
        n_action_steps=_n_action_steps(cfg),
        max_steps=int(_get(cfg, "eval.max_steps", _get(cfg, "env.max_steps", 300))),
        num_envs=int(_get(cfg, "eval.num_envs", 1)), include_random=flag(cfg, "eval.random_baseline", True),
        progress=progress, demo_seeds=range(demo_first, demo_first + int(_get(cfg, "data.n_episodes", 40))),
        score_key=score_key(cfg), on_row=on_row, completed=completed,
        sample_seed=int(_get(cfg, "eval.sample_seed", 0)),
    )


def write_report(cfg: Any, rows, meta: Mapping[str, Any] | None = None,
                 adaol_trials: Mapping[str, list] | None = None) -> dict[str, Path]:
    """``<results_dir>/<name>.md`` (the table in the paper's layout) and ``.json`` (every episode),
    plus ``<name>_scores.png`` (and ``<name>_adaol.png``: discrepancy and score over the AdaOL
    trials) when matplotlib is installed. ``meta`` gets the resolved config."""
    from awp_rl.results import plot_scores, score_caption, write_results

    cfg = as_config(cfg)
    name = str(_get(cfg, "name", "run"))
    out = Path(_get(cfg, "results_dir", "results"))
    meta = {**dict(meta or {}), "config": OmegaConf.to_container(cfg, resolve=True)}
    key = score_key(cfg)
    task = _task(cfg)
    text = score_caption(task, key)  # the rule recipes/pusht/table.py captions merged tables with
    paths = write_results(rows, out, name=name, title=f"{_task(cfg)} — {name}", meta=meta, score_text=text)
    try:
        paths["plot"] = plot_scores(rows, out / f"{name}_scores.png", title=f"{_task(cfg)} — {name}")
        if adaol_trials:
            from awp_rl.results import plot_adaol_trials

            paths["adaol_plot"] = plot_adaol_trials(adaol_trials, out / f"{name}_adaol.png",
                                                    title=f"AdaOL trials — {name}")
    except ImportError:  # matplotlib (extra "plots") not installed: the table and JSON are enough
        pass
    return paths


def write_imagination_grid(cfg: Any, policy, path: str | os.PathLike) -> Path | None:
    """The paper's qualitative figure: in each domain of ``eval.domains`` (rows, in that order), from
    the first evaluation seed (whose episode lasts two chunks) after one executed chunk, the real frames of the next executed chunk
    above the policy's imagination of them (mode II, first camera). ``None`` for a policy without a
    world model."""
    from awp_rl.evaluation import imagination_rollout
    from awp_rl.results import save_imagination_grid

    cfg = as_config(cfg)
    if not policy.has("world_model"):
        return None
    steps = _get(cfg, "eval.num_steps", None)

    def rollout(factory):  # the first evaluation seed whose episode lasts the two chunks
        for seed in eval_seeds(cfg)[:10]:
            try:
                return imagination_rollout(policy, factory, seed, warmup_steps=policy.horizons.horizon,
                                           num_steps=steps, generator=torch.Generator().manual_seed(seed))
            except RuntimeError as err:
                if "episode" not in str(err):
                    raise
        raise RuntimeError("write_imagination_grid: every one of the first 10 evaluation seeds' episodes ended "
                           "within two chunks")

    windows = [rollout(factory) for factory in make_domains(cfg).values()]
    return save_imagination_grid(torch.cat(windows), path, view=policy.keys.views[0], max_samples=len(windows))


def state_digest(module: torch.nn.Module) -> str:
    """CRC-32 (hex) of a module's state dict, as checkpoints check theirs: which weights were evaluated."""
    from awp_rl.checkpoint import state_crc32

    return f"{state_crc32(module.state_dict()):08x}"


def eval_partial_path(cfg: Any) -> Path:
    """``<output_dir>/eval_partial_<name>.json``: the finished cells of this run's evaluation.

    One file per run name, so that runs evaluating one ``output_dir``'s checkpoint under other
    names (the recipes' ``name=main_ol output_dir=... resume=true`` runs) neither delete nor
    overwrite each other's cells.
    """
    return output_dir(cfg) / f"eval_partial_{_get(as_config(cfg), 'name', 'run')}.json"


def output_dir(cfg: Any) -> Path:
    """``cfg.output_dir`` (default ``outputs``), created."""
    path = Path(_get(as_config(cfg), "output_dir", "outputs"))
    os.makedirs(path, exist_ok=True)
    return path


# ------------------------------------------------------------------------------------ the recipe
def run_recipe(cfg: Any) -> dict[str, Any]:
    """The whole offline recipe, as ``recipes/<task>/main.py`` runs it::

        1. demonstrations   make_dataset          (rank 0 collects; the other ranks reopen them)
        2. tokenizer        make_trained_tokenizer (trained on the demo frames when trainable)
        3. AWP offline      make_policy -> make_trainer -> Trainer.train  (resume=true continues)
        4. evaluation       run_evaluation (rank 0; AWP + ablation rows + random, same seeds)
        5. report           write_report -> <results_dir>/<name>.md|json|_scores.png; table printed

    Under ``torchrun`` step 3 runs with DDP. Returns ``{"rows": [...], "timings_s": {...}}``
    (rank 0; other ranks get ``{}``).
    """
    import time

    import torch.distributed as dist

    from awp_rl.results import results_table
    from awp_rl.training import LAST_CHECKPOINT, truncate_csv_logs, init_distributed, make_logger

    cfg = as_config(cfg)
    t_start = time.perf_counter()
    info = init_distributed(device=_get(cfg, "device", "cpu"), timeout_s=_get(cfg, "dist_timeout_s", None))
    if _get(cfg, "num_threads", None):
        torch.set_num_threads(int(cfg.num_threads))
    output_dir(cfg)
    last = Path(_get(cfg, "output_dir", "outputs")) / "checkpoints" / LAST_CHECKPOINT
    resume = flag(cfg, "resume", False)
    if resume:  # refused before any demo is collected or tokenizer retrained
        check_resume(cfg, last)  # another dataset / seed, or past train.steps: refused, named
    make_domains(cfg)  # the evaluation's domains and seeds are refused now, not after the training
    eval_seeds(cfg)
    check_options(cfg)  # so are the options of the sections passed on by name (the AdaOL hook's ...)
    progress = flag(cfg, "train.progress", True)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    storage = make_dataset(cfg, progress=progress) if info.is_main else None
    if info.world_size > 1:
        dist.barrier()
    if storage is None:
        storage = make_dataset(cfg, progress=False)  # the same request: reopens rank 0's dataset
    timings["demos_s"] = time.perf_counter() - t

    t = time.perf_counter()
    tokenizer = make_trained_tokenizer(cfg, storage, dist_info=info, progress=progress)
    timings["tokenizer_s"] = time.perf_counter() - t

    policy = make_policy(cfg, tokenizer=tokenizer, normalizers=make_normalizers(cfg, storage)).to(info.device)
    logger = make_logger(_get(cfg, "logger.backend", "csv"),
                         _get(cfg, "logger.dir", str(Path(_get(cfg, "output_dir", "outputs")) / "logs"))
                         ) if info.is_main else None
    trainer = make_trainer(cfg, policy, storage, dist_info=info, logger=logger)
    if resume:
        if trainer.resume() and info.is_main:
            print(f"[train] resumed from step {trainer.step}", flush=True)
    elif info.is_main:
        # a fresh run: the old run's checkpoint goes now, not at this run's first checkpoint (an
        # interrupted fresh run resumed later would continue the old weights on this run's data)
        last.unlink(missing_ok=True)
    if info.is_main:  # a fresh run's loss curve starts empty; a resumed one keeps the rows up to its step
        truncate_csv_logs(logger, trainer.step)
    t = time.perf_counter()
    summary = trainer.train()
    timings["train_s"] = time.perf_counter() - t
    trained = summary.steps > summary.start_step
    if info.is_main and trained:
        print(f"[train] {summary.steps} steps, final loss {summary.final_loss:.4f}, "
              f"{summary.samples_per_second:.0f} samples/s, {timings['train_s']:.0f}s", flush=True)
    elif info.is_main:
        print(f"[train] the checkpoint is at step {summary.steps}, already train.steps={trainer.steps}: "
              "nothing to train, evaluating", flush=True)
    if info.world_size > 1:
        # the other ranks are done: they leave now rather than wait in a barrier while rank 0
        # evaluates (an evaluation of more than the group's timeout — 30 min on gloo — killed the job)
        dist.barrier()
        dist.destroy_process_group()
        if not info.is_main:
            return {}

    result: dict[str, Any] = {}
    if info.is_main:
        t = time.perf_counter()
        methods = make_methods(cfg, trainer.eval_policy.cpu(), storage)
        # every finished cell goes to the partial file; resume=true reuses those of an interrupted
        # evaluation of the same weights with the same evaluation settings
        partial_path = eval_partial_path(cfg)
        if not resume:
            partial_path.unlink(missing_ok=True)
        # run_evaluation adds the env and eval settings itself
        fingerprint = {"weights": state_digest(trainer.eval_policy), "seed": _get(cfg, "seed", 0),
                       "baselines": _plain(_get(cfg, "baselines", None))}
        rows = run_evaluation(cfg, methods, progress=True, partial_path=partial_path, fingerprint=fingerprint)
        timings["eval_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t_start
        meta = {"timings_s": timings, "demo_steps": len(storage), "parameters": policy.parameter_counts(),
                "train": {"steps": summary.steps, "start_step": summary.start_step,
                          "final_loss": summary.final_loss if trained else None,
                          "samples_per_s": summary.samples_per_second if trained else None,
                          "world_size": info.world_size}}
        trials = {r.domain: r.result.info["trials"] for r in rows if r.method == "AWP(ol)" and "trials" in r.result.info}
        paths = write_report(cfg, rows, meta, adaol_trials=trials)
        partial_path.unlink(missing_ok=True)  # the report holds every cell now
        try:
            grid = write_imagination_grid(cfg, trainer.eval_policy, Path(paths["md"]).with_name(
                f"{_get(cfg, 'name', 'run')}_imagination.png"))
            if grid is not None:
                paths["imagination"] = grid
        except (RuntimeError, ImportError) as exc:  # e.g. an episode too short for a chunk; the table stands
            print(f"[report] no imagination grid: {exc}", flush=True)
        print(f"\n{results_table(rows, sem=True)}\n", flush=True)
        print(f"[done] {timings['total_s'] / 60:.1f} min; table: {paths['md']}", flush=True)
        result = {"rows": [r.to_dict() for r in rows], "timings_s": timings}
    return result
