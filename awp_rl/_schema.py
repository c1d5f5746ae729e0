"""A recipe's composed config checked against its ``config.yaml``.

Hydra refuses a command-line override of a key the config lacks (without ``+``), but a preset file
or a ``+`` override adds any key silently — a misspelt ``train.stpes: 5`` trained the default
number of steps without a word. And hydra reads ``model.x0_prediction=world_model`` as the string
``"world_model"``, which the recipe then took letter by letter. :func:`check_config` refuses both
by name before anything runs: every key must be one the recipe's ``config.yaml`` has (or sit under
a section whose options are checked elsewhere), and every value must be of its default's kind.
"""
from __future__ import annotations

import difflib
import numbers
from pathlib import Path
from typing import Any, Mapping, Sequence

from omegaconf import DictConfig, OmegaConf

# the words builders.flag reads as booleans (as YAML does)
TRUE_WORDS, FALSE_WORDS = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _kind_error(key: str, value: Any, default: Any) -> str | None:
    """Why ``value`` cannot stand where the config's default is ``default`` (``None``: it can).

    Only the kinds that a wrong value silently changes are checked: booleans, numbers, lists and
    sections. A ``null`` default, a ``null`` value and string defaults take anything (a string
    field's own builder checks its values; a normaliser's may be a mapping).
    """
    if default is None or value is None or isinstance(default, str):
        return None
    if isinstance(default, bool):
        ok = isinstance(value, bool) or (isinstance(value, str) and value.lower() in TRUE_WORDS + FALSE_WORDS) or (
            isinstance(value, int) and value in (0, 1))
        return None if ok else f"{key}={value!r}: expected true or false"
    if isinstance(default, numbers.Number):
        if isinstance(value, str) and value.lower() == "none":  # train.grad_clip=none: off, as null
            return None
        if isinstance(value, bool) or not isinstance(value, numbers.Number):
            what = "an integer" if isinstance(default, int) else "a number"
            return f"{key}={value!r}: expected {what} (the default is {default!r})"
        if isinstance(default, int) and not float(value).is_integer():
            return f"{key}={value!r}: expected an integer (the default is {default!r})"
        return None
    if isinstance(default, list):
        if isinstance(value, list):
            return None
        return (f"{key}={value!r}: expected a list (the default is {default!r}); on the command line "
                f"write {key}=[{value}]")
    if isinstance(default, dict):
        return None if isinstance(value, dict) else f"{key}={value!r}: expected a section (the default is {default!r})"
    return None


def _walk(value: Any, default: Any, key: str, free: Sequence[str], where: str, errors: list[str],
          loose: Sequence[str] = (), kinds: Mapping[str, tuple[type, ...]] | None = None) -> None:
    if key in loose:  # its builder checks it: several forms are valid (a normaliser: a name or a spec)
        return
    if kinds and key in kinds:
        if value is not None and not isinstance(value, kinds[key]):
            names = " or ".join({"list": "a list", "dict": "a mapping", "str": "a name"}.get(t.__name__, t.__name__)
                                for t in kinds[key])
            hint = f"; on the command line write {key}=[{value}]" if isinstance(value, str) and list in kinds[key] else ""
            errors.append(f"{key}={value!r}: expected {names} (the default is {default!r}){hint}")
        return
    error = _kind_error(key, value, default)
    if error is not None:
        errors.append(error)
        return
    if not (isinstance(value, dict) and isinstance(default, dict)):
        return
    open_section = not default or key in free  # `{}` defaults (model.sizes, data.expert) are open
    for name, sub in value.items():
        path = f"{key}.{name}" if key else str(name)
        if name in default:
            _walk(sub, default[name], path, free, where, errors, loose, kinds)
        elif not open_section and not any(path == f or path.startswith(f + ".") for f in (*free, *loose)):
            names = [str(k) for k in default]
            close = difflib.get_close_matches(str(name), names, n=1) or [
                k for k in names if str(name).startswith(k) or k.startswith(str(name))][:1]
            hint = (f"; did you mean {f'{key}.' if key else ''}{close[0]}?" if close
                    else f"; {key or 'the top level'} has {sorted(names)}")
            errors.append(f"unknown config key {path!r}: {where} has no such field (a preset file or a "
                          f"'+' override set it){hint}")


def check_config(cfg: Any, base: str | Path | Mapping | DictConfig, *, free: Sequence[str] = (),
                 loose: Sequence[str] = (), kinds: Mapping[str, tuple[type, ...]] | None = None) -> None:
    """ValueError naming every key of ``cfg`` that ``base`` lacks and every value of another kind.

    Args:
        cfg: the composed config (hydra's, with presets and overrides merged).
        base: the recipe's ``config.yaml`` (a path) or its content.
        free: sections that take options ``base`` does not list (each checked by the builder that
            reads it, e.g. ``loss`` by ``AWPLoss``'s signature); their listed keys are still checked.
            A section whose default is ``{}`` is free as well.
        loose: keys not checked at all, nor anything below them (their builders take several forms).
        kinds: ``{key: types}`` for keys that take other kinds than their default's (checked, not below).

    >>> check_config({"train": {"steps": 5}}, {"train": {"steps": 100, "bf16": False}})
    >>> check_config({"train": {"stpes": 5}}, {"train": {"steps": 100}})
    Traceback (most recent call last):
    ...
    ValueError: config: unknown config key 'train.stpes': the config has no such field (a preset file or a '+' override set it); did you mean train.steps?
    """
    where = f"{Path(base).parent.name}/{Path(base).name}" if isinstance(base, (str, Path)) else "the config"
    if isinstance(base, (str, Path)):
        base = OmegaConf.load(base)
    plain = lambda c: OmegaConf.to_container(c, resolve=False) if isinstance(c, DictConfig) else dict(c)  # noqa: E731
    default = plain(base)
    default.pop("defaults", None)
    default.pop("hydra", None)
    value = plain(cfg) if cfg is not None else {}
    value.pop("hydra", None)
    if isinstance(cfg, DictConfig):  # kinds of the resolved values (an interpolation is a string before)
        resolved = OmegaConf.to_container(cfg, resolve=True)
        resolved.pop("hydra", None)
        value = resolved
    default = _unresolved_as_free(default)
    errors: list[str] = []
    _walk(value, default, "", tuple(free), where, errors, tuple(loose), dict(kinds or {}))
    if errors:
        raise ValueError("config: " + "\n  ".join(errors))


def _unresolved_as_free(default: Any) -> Any:
    """Interpolations (``${output_dir}/demos``) in the defaults say nothing of the kind: ``None``."""
    if isinstance(default, dict):
        return {k: _unresolved_as_free(v) for k, v in default.items()}
    if isinstance(default, list):
        return [_unresolved_as_free(v) for v in default]
    if isinstance(default, str) and "${" in default:
        return None
    return default
