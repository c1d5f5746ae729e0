"""LoRA adapters on the first k blocks of every AWP stream (AdaOL, paper §Closed-loop Online Adaptive Learning).

peft does the injection (``inject_adapter_in_model`` on each stream's network, with
``layers_pattern="blocks"`` so that only ``blocks.<i>.`` modules with ``i < k`` match: without it
peft may match modules of the same suffix elsewhere, REFERENCE.md §4). The target names are the
Cosmos-Predict2 ones, so the same list works for a Cosmos-loaded world model::

    "attention"  -> self_attn.{q,k,v,output}_proj  and  cross_attn.{q,k,v,output}_proj (if present)
    "self_attn"  -> self_attn.{q,k,v,output}_proj
    "cross_attn" -> cross_attn.{q,k,v,output}_proj
    "mlp"        -> mlp.layer1, mlp.layer2

Everything that is not LoRA is frozen (the previous ``requires_grad`` flags are restored by
:func:`remove_lora` / :func:`merge_lora`); LoRA weights are fp32 even on a bf16 base. Adapters are
saved on their own (the peft state dict of each stream, from ``get_peft_model_state_dict``) and
loaded with ``set_peft_model_state_dict``.

>>> from awp_rl.modules import AdaWorldPolicy, PixelPatchTokenizer
>>> policy = AdaWorldPolicy.from_preset("tiny", tokenizer=PixelPatchTokenizer(8))
>>> names = add_lora(policy, rank=4, layers=1)
>>> len(names), names[0]
(8, 'streams.action.module.blocks.0.self_attn.k_proj')
>>> lora, total = lora_parameter_count(policy); lora < total
True
>>> remove_lora(policy) is policy, has_lora(policy)
(True, False)
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from awp_rl._extras import require

__all__ = [
    "ADAPTER_NAME", "TARGET_GROUPS", "LoraSpec", "add_lora", "has_lora", "lora_spec", "lora_modules",
    "lora_parameters", "lora_parameter_count", "lora_state_dict", "load_lora_state_dict", "save_adapters",
    "load_adapters", "merge_lora", "remove_lora",
]

ADAPTER_NAME = "adaol"
_PROJ = ("q_proj", "k_proj", "v_proj", "output_proj")
TARGET_GROUPS: dict[str, tuple[str, ...]] = {
    "self_attn": tuple(f"self_attn.{p}" for p in _PROJ),
    "cross_attn": tuple(f"cross_attn.{p}" for p in _PROJ),
    "attention": tuple(f"{a}.{p}" for a in ("self_attn", "cross_attn") for p in _PROJ),
    "mlp": ("mlp.layer1", "mlp.layer2"),
}
FORMAT = "awp_rl.lora_adapters"
VERSION = 1
_SPEC_ATTR = "_awp_lora_spec"


@dataclass
class LoraSpec:
    """What :func:`add_lora` did to a policy (kept on the policy; saved with the adapters).

    Attributes:
        rank, alpha, dropout: LoRA hyper-parameters (scaling = alpha / rank).
        layers: the first ``layers`` blocks of each stream carry LoRA.
        targets: target groups (keys of :data:`TARGET_GROUPS`).
        streams: {stream name: module suffixes adapted in it}.
        modules: full module names (relative to the policy) that carry LoRA.
        requires_grad: parameter name -> flag before injection (restored on removal).
    """

    rank: int
    alpha: float
    dropout: float
    layers: int
    targets: tuple[str, ...]
    streams: dict[str, list[str]] = field(default_factory=dict)
    modules: list[str] = field(default_factory=list)
    requires_grad: dict[str, bool] = field(default_factory=dict)

    def public(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("requires_grad")
        d["targets"] = list(self.targets)
        return d


def _peft():
    return require("peft", "LoRA adapters (AdaOL)")


def _lora_layer_cls():
    return require("peft.tuners.lora", "LoRA adapters (AdaOL)").LoraLayer


def has_lora(policy: nn.Module) -> bool:
    """True when :func:`add_lora` adapters are in ``policy``."""
    return getattr(policy, _SPEC_ATTR, None) is not None


def lora_spec(policy: nn.Module) -> LoraSpec:
    spec = getattr(policy, _SPEC_ATTR, None)
    if spec is None:
        raise ValueError("the policy carries no LoRA adapters: call awp_rl.modules.lora.add_lora(policy) first")
    return spec


def _stream_nets(policy) -> dict[str, nn.Module]:
    """{stream: network} for the streams that own DiT blocks (under ``concat`` only the primary)."""
    nets = {}
    for name in policy.stream_names():
        net = policy.net(name)
        if isinstance(getattr(net, "blocks", None), nn.ModuleList) and len(net.blocks) > 0:
            nets[name] = net
    return nets


def _module_prefix(policy: nn.Module, module: nn.Module) -> str:
    for name, mod in policy.named_modules():
        if mod is module:
            return name
    raise ValueError("module is not part of the policy")


def _suffixes(targets: Sequence[str]) -> tuple[str, ...]:
    if isinstance(targets, str):
        targets = (targets,)
    unknown = [t for t in targets if t not in TARGET_GROUPS]
    if unknown or not targets:
        raise ValueError(f"add_lora: unknown target group(s) {unknown or targets!r}; expected a non-empty subset of "
                         f"{sorted(TARGET_GROUPS)}")
    out: list[str] = []
    for t in targets:
        out += [s for s in TARGET_GROUPS[t] if s not in out]
    return tuple(out)


def add_lora(policy: nn.Module, rank: int = 16, layers: int = 4, targets: Sequence[str] = ("attention",), *,
             alpha: float | None = None, dropout: float = 0.0, streams: Sequence[str] | None = None,
             seed: int | None = None) -> list[str]:
    """Inject LoRA (peft) into the first ``layers`` blocks of every stream of ``policy``; freeze the rest.

    Args:
        policy: an :class:`~awp_rl.modules.AdaWorldPolicy` (any device, ``meta`` included).
        rank: LoRA rank r (paper: 16).
        layers: k, blocks adapted per stream from the first (paper: 4); capped at a stream's depth.
        targets: target groups, see :data:`TARGET_GROUPS` (default attention projections).
        alpha: LoRA alpha (default ``rank``: scaling 1).
        dropout: LoRA dropout.
        streams: restrict to these streams (default all that own blocks).
        seed: seeds the adapters' initialisation (peft draws ``lora_A`` from the global RNG; with a
            seed the global RNG is left untouched). ``None``: the global RNG.

    Returns:
        The module names (relative to ``policy``) that got LoRA, sorted.
    """
    peft = _peft()
    if has_lora(policy):
        raise ValueError("add_lora: the policy already carries LoRA adapters (remove_lora or merge_lora first)")
    if int(rank) != rank or rank < 1:
        raise ValueError(f"add_lora: rank must be a positive int, got {rank!r}")
    if int(layers) != layers or layers < 1:
        raise ValueError(f"add_lora: layers must be a positive int, got {layers!r}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"add_lora: dropout must be in [0, 1), got {dropout!r}")
    suffixes = _suffixes(targets)
    nets = _stream_nets(policy)
    if streams is not None:
        missing = [s for s in streams if s not in nets]
        if missing:
            raise ValueError(f"add_lora: streams {missing} have no blocks in this policy; expected a subset of {sorted(nets)}")
        nets = {n: m for n, m in nets.items() if n in streams}
    if not nets:
        raise ValueError("add_lora: the policy has no stream with DiT blocks")
    alpha = float(rank if alpha is None else alpha)
    spec = LoraSpec(rank=int(rank), alpha=alpha, dropout=float(dropout), layers=int(layers),
                    targets=tuple([targets] if isinstance(targets, str) else targets),
                    requires_grad={n: p.requires_grad for n, p in policy.named_parameters()})
    lora_cls = _lora_layer_cls()
    saved = {name: _net_state(net) for name, net in nets.items()}
    try:  # all or nothing: a failure in any stream (peft's injection included) undoes every stream's
        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                # the CPU default generator only: fork_rng(devices=[]) restores no other device's, and
                # torch.manual_seed would reseed them (CUDA included); peft draws lora_A on the CPU
                torch.random.default_generator.manual_seed(int(seed))
            _inject(peft, nets, suffixes, spec, rank, layers, alpha, dropout)
        if not spec.streams:
            raise ValueError(f"add_lora: no module of {suffixes} in the first {layers} blocks of any stream")
        spec.modules = sorted(n for n, m in policy.named_modules() if isinstance(m, lora_cls))
        for n, p in policy.named_parameters():
            is_lora = ".lora_" in n
            if is_lora and p.dtype != torch.float32:  # fp32 adapters on a low-precision base
                p.data = p.data.float()
            p.requires_grad_(is_lora)
    except BaseException:
        for name, net in nets.items():
            _restore_net(net, saved[name], lora_cls)
        for n, p in policy.named_parameters():
            p.requires_grad_(spec.requires_grad.get(n, p.requires_grad))
        raise
    setattr(policy, _SPEC_ATTR, spec)
    return list(spec.modules)


_MISSING = object()


def _net_state(net: nn.Module) -> tuple[dict[str, nn.Module], Any, dict]:
    """What :func:`_restore_net` needs to undo an injection into ``net``: its modules by name and its
    ``peft_config`` (the object and a shallow copy: peft adds to an existing one in place)."""
    config = vars(net).get("peft_config", _MISSING)
    return dict(net.named_modules()), config, dict(config) if isinstance(config, dict) else None


def _restore_net(net: nn.Module, state: tuple[dict[str, nn.Module], Any, dict], lora_cls) -> None:
    """Put back the original modules in place of the LoRA layers injected since :func:`_net_state`
    (peft wraps the original module as ``base_layer``: no copy), and the previous ``peft_config``."""
    modules, config, config_copy = state
    for name, module in list(net.named_modules()):
        if isinstance(module, lora_cls) and modules.get(name) is not module:
            parent, _, child = name.rpartition(".")
            setattr(net.get_submodule(parent) if parent else net, child, modules.get(name, module.get_base_layer()))
    if config is _MISSING:
        vars(net).pop("peft_config", None)
    else:
        if isinstance(config, dict):
            config.clear()
            config.update(config_copy)
        net.peft_config = config


def _inject(peft, nets, suffixes, spec: LoraSpec, rank, layers, alpha, dropout) -> None:
    for name, net in nets.items():
        k = min(int(layers), len(net.blocks))
        present = [s for s in suffixes if any(_has_submodule(net.blocks[i], s) for i in range(k))]
        if not present:
            continue
        cfg = peft.LoraConfig(r=int(rank), lora_alpha=alpha, lora_dropout=float(dropout), target_modules=present,
                              layers_to_transform=list(range(k)), layers_pattern="blocks", bias="none")
        peft.inject_adapter_in_model(cfg, net, adapter_name=ADAPTER_NAME)
        spec.streams[name] = present


def _has_submodule(module: nn.Module, path: str) -> bool:
    try:
        module.get_submodule(path)
        return True
    except AttributeError:
        return False


def lora_modules(policy: nn.Module) -> list[str]:
    """Names of the modules that carry LoRA (as returned by :func:`add_lora`)."""
    return list(lora_spec(policy).modules)


def lora_parameters(policy: nn.Module) -> list[nn.Parameter]:
    """The LoRA parameters (the only trainable ones after :func:`add_lora`)."""
    lora_spec(policy)
    return [p for n, p in policy.named_parameters() if ".lora_" in n]


def lora_parameter_count(policy: nn.Module) -> tuple[int, int]:
    """(LoRA parameters, all parameters incl. LoRA); meta-safe."""
    lora = sum(p.numel() for p in lora_parameters(policy))
    return lora, sum(p.numel() for p in policy.parameters())


def lora_state_dict(policy: nn.Module) -> dict[str, dict[str, torch.Tensor]]:
    """{stream: peft adapter state dict} (``get_peft_model_state_dict``; cloned, detached)."""
    peft = _peft()
    spec = lora_spec(policy)
    nets = _stream_nets(policy)
    return {name: {k: v.detach().clone() for k, v in peft.get_peft_model_state_dict(nets[name], adapter_name=ADAPTER_NAME).items()}
            for name in spec.streams}


def load_lora_state_dict(policy: nn.Module, state: dict[str, dict[str, torch.Tensor]]) -> None:
    """Set the adapters from :func:`lora_state_dict` output; every adapter weight must be given.

    All or nothing: every stream's keys and shapes are checked before any is loaded, and on an
    error the adapters are put back as they were."""
    peft = _peft()
    spec = lora_spec(policy)
    if not isinstance(state, dict) or set(state) != set(spec.streams):
        names = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"adapter state for streams {names} does not fit the policy's LoRA streams {sorted(spec.streams)}")
    nets = _stream_nets(policy)
    for name, sd in state.items():
        expected = peft.get_peft_model_state_dict(nets[name], adapter_name=ADAPTER_NAME)
        if not isinstance(sd, dict) or set(sd) != set(expected):
            given = set(sd) if isinstance(sd, dict) else set()
            raise ValueError(f"adapter state of stream {name!r}: missing {sorted(set(expected) - given)[:4]}, "
                             f"unexpected {sorted(given - set(expected))[:4]}")
        wrong = [(k, tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__, tuple(expected[k].shape))
                 for k, v in sorted(sd.items()) if not isinstance(v, torch.Tensor) or v.shape != expected[k].shape]
        if wrong:
            raise ValueError(f"adapter state of stream {name!r}: shape mismatch (given, expected) for "
                             + ", ".join(f"{k}: {g} vs {e}" for k, g, e in wrong[:4]))
    before = lora_state_dict(policy)
    try:
        for name, sd in state.items():
            peft.set_peft_model_state_dict(nets[name], sd, adapter_name=ADAPTER_NAME)
    except BaseException:
        for name, sd in before.items():
            peft.set_peft_model_state_dict(nets[name], sd, adapter_name=ADAPTER_NAME)
        raise


def save_adapters(policy: nn.Module, path: str | os.PathLike) -> Path:
    """Save the adapters alone (spec + peft state dicts), atomically; loadable with ``weights_only=True``."""
    from awp_rl.checkpoint import atomic_torch_save, tree_crc32

    payload = {"format": FORMAT, "version": VERSION, "spec": lora_spec(policy).public(),
               "adapters": lora_state_dict(policy)}
    payload["crc32"] = tree_crc32([payload["spec"], payload["adapters"]])  # load_adapters refuses a damaged file
    return atomic_torch_save(payload, path)


def load_adapters(policy: nn.Module, path: str | os.PathLike) -> list[str]:
    """Load adapters saved by :func:`save_adapters`; injects them first if the policy has none
    (with a fixed seed: the global RNG is left untouched).

    Returns the LoRA module names; raises if the saved spec or weights do not fit the policy's
    adapters, and then leaves the policy as it was (adapters injected by this call are removed)."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not an awp_rl adapter file (expected format {FORMAT!r})")
    if payload.get("version") != VERSION:
        raise ValueError(f"{path}: adapter file version {payload.get('version')!r}, expected {VERSION}")
    saved = payload.get("spec")
    if not isinstance(saved, dict) or "adapters" not in payload:
        raise ValueError(f"{path}: adapter file without a spec or adapters")
    if "crc32" in payload:  # files saved before the checksum have none
        from awp_rl.checkpoint import tree_crc32

        if tree_crc32([saved, payload["adapters"]]) != payload["crc32"]:
            raise ValueError(f"{path}: adapter file checksum mismatch (the file is damaged)")
    added = not has_lora(policy)
    if added:  # a fixed seed: the loaded weights overwrite the init, which must not draw the global RNG
        add_lora(policy, rank=saved["rank"], layers=saved["layers"], targets=tuple(saved["targets"]),
                 alpha=saved["alpha"], dropout=saved["dropout"], streams=list(saved["streams"]), seed=0)
    try:  # a failed load leaves the policy as it was: the adapters this call injected are removed
        mine = lora_spec(policy).public()
        for key in ("rank", "alpha", "layers", "modules"):
            if mine[key] != saved.get(key):
                raise ValueError(f"{path}: saved adapters have {key}={saved.get(key)!r} but the policy's have {mine[key]!r}")
        load_lora_state_dict(policy, payload["adapters"])
    except BaseException:
        if added:
            remove_lora(policy)
        raise
    return lora_modules(policy)


def _unload(policy: nn.Module, merge: bool) -> nn.Module:
    spec = lora_spec(policy)
    lora_cls = _lora_layer_cls()
    modules = {name: policy.get_submodule(name) for name in spec.modules}
    for name, module in modules.items():  # every check before the first change: a refusal leaves the policy as it was
        if not isinstance(module, lora_cls):
            raise RuntimeError(f"module {name!r} should carry LoRA but is a {type(module).__name__}")
        if merge and module.weight.is_meta:
            raise ValueError("merge_lora: cannot merge adapters on the meta device")
        if merge and not module.merged:
            with torch.no_grad():
                merged = module.get_base_layer().weight + module.get_delta_weight(ADAPTER_NAME)
            if not bool(torch.isfinite(merged).all()):
                raise ValueError(f"merge_lora: merging the adapter of {name!r} gives non-finite weights (a diverged "
                                 "adaptation?); nothing was merged — drop the adapters with remove_lora(policy)")
    for name, module in modules.items():
        if merge:
            if not module.merged:
                module.merge(safe_merge=True, adapter_names=[ADAPTER_NAME])
        elif module.merged:
            module.unmerge()
        parent_name, _, child = name.rpartition(".")
        setattr(policy.get_submodule(parent_name) if parent_name else policy, child, module.get_base_layer())
    for stream in spec.streams:
        net = _stream_nets(policy)[stream]
        if hasattr(net, "peft_config"):
            del net.peft_config
    for n, p in policy.named_parameters():
        p.requires_grad_(spec.requires_grad.get(n, p.requires_grad))
    setattr(policy, _SPEC_ATTR, None)
    return policy


def merge_lora(policy: nn.Module) -> nn.Module:
    """Fold the adapters into the base weights (``W += scale * B A``) and drop the LoRA modules (in place)."""
    return _unload(policy, merge=True)


def remove_lora(policy: nn.Module) -> nn.Module:
    """Drop the adapters without merging: the pre-trained policy back, bit for bit (in place)."""
    return _unload(policy, merge=False)
