"""Reading values into a config: dotted-key overrides (`override`), manifests (`from_dict`), the command line
(`parse_args`) and its per-key help (`key_help`), all against the schema of `vipra_jax.config`.

A value is parsed against its field's annotated type (a CLI string or a JSON value: `_coerce`) and checked against
the bound on its annotation (`vipra_jax.fields.check_value`). An unknown key is refused naming the closest one at
any depth (`latent.lr`: did you mean latent.optim.lr?); every refusal is one line that starts with the key.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from vipra_jax.config import Config, ConfigError, field_types, is_part, leaf_keys, preset, to_dict
from vipra_jax.fields import check_value, split


def _suggestion(key: str) -> str | None:
    """The existing key closest to `key`, at any depth: the same leaf name in the same section first (`latent.lr`
    -> latent.optim.lr), then a leaf it starts, then a similar leaf name, then a similar whole key."""
    section, _, _ = key.partition(".")
    leaf = key.rpartition(".")[2]
    every = [k for k in leaf_keys() if "." in k]  # not `preset`
    pool = [k for k in every if k.partition(".")[0] == section] or every
    closeness = lambda k: difflib.SequenceMatcher(None, key, k).ratio()  # noqa: E731
    leaf_of = lambda k: k.rpartition(".")[2]  # noqa: E731
    for hits in (
        [k for k in pool if leaf_of(k) == leaf],
        [k for k in pool if leaf_of(k).startswith(leaf)],
        [k for k in pool if leaf_of(k) in difflib.get_close_matches(leaf, {leaf_of(k) for k in pool}, n=1)],
        difflib.get_close_matches(key, pool, n=1),
    ):
        if hits:
            return max(hits, key=closeness)
    return None


# Keys that left the schema, and where their job went (a command line or script of before gets the answer).
_MOVED = {
    "finetune.flow_steps": "eval.flow_steps (Euler steps at inference: the eval's, the server's) and "
    "finetune.val_flow_steps (the finetune validation's)",
}


def _unknown(key: str, level: str, cls: type) -> ConfigError:
    if key in _MOVED:
        return ConfigError(f"{key}: no longer a key; it became {_MOVED[key]}")
    best = _suggestion(key)
    hint = f" (did you mean {best}?)" if best else ""
    names = ", ".join(f"{n}.*" if is_part(tp) else n for n, tp in field_types(cls).items() if n != "preset")
    return ConfigError(f"{key}: unknown key{hint}; {level or 'the config'} has {names}")


def key_type(key: str) -> Any:
    """The annotated type at a dotted key (a leaf's value type, or a part's class); refuses unknown keys."""
    cls, level = Config, ""
    parts = key.split(".")
    for i, name in enumerate(parts):
        fields = field_types(cls)
        if name not in fields or (not level and name == "preset"):
            raise _unknown(key, level, cls)
        tp, level = fields[name], f"{level}.{name}".lstrip(".")
        if i < len(parts) - 1 and not is_part(tp):
            best = _suggestion(key)
            hint = f" (did you mean {best}?)" if best else ""
            raise ConfigError(f"{key}: unknown key{hint}; {level} is a value, not a part with fields")
        cls = tp
    return cls


# ---------------------------------------------------------------------------------------------- typed values


def _type_name(tp: Any) -> str:
    tp = split(tp)[0]
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        return f"tuple of {_type_name(typing.get_args(tp)[0])}"
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, tp: Any, value: Any) -> Any:
    """Convert `value` (a CLI string or a JSON value) to the annotated type `tp`, or refuse naming `key`."""
    tp = split(tp)[0]
    origin = typing.get_origin(tp)
    bad = ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if value in choices:
            return value
        raise bad
    if origin in (types.UnionType, typing.Union):
        for arm in typing.get_args(tp):
            if arm is type(None) and value in (None, "none", "None"):
                return None
        arms = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(key, arms[0], value)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if isinstance(value, str):
            items = [v.strip() for v in value.split(",") if v.strip()]
        elif isinstance(value, Sequence):
            items = list(value)
        else:
            raise bad
        return tuple(_coerce(key, item_tp, v) for v in items)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no"):
            return False
        raise bad
    if tp is int:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value.replace("_", ""))
            except ValueError:
                raise bad from None
        raise bad
    if tp is float:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int | float):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise bad from None
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


def _replace(obj: Any, updates: Mapping[str, Any]) -> Any:
    """`obj` with `updates` applied: a name maps to a new value, or to a mapping of updates of that part."""
    return dataclasses.replace(
        obj, **{k: _replace(getattr(obj, k), v) if isinstance(v, dict) else v for k, v in updates.items()}
    )


def override(cfg: Config, overrides: Mapping[str, Any]) -> Config:
    """Return `cfg` with dotted-key overrides applied at any depth (`{"latent.optim.lr": "3e-4"}`); refuses unknown
    keys (naming the closest one) and keys of a whole part (`latent.model`)."""
    updates: dict[str, Any] = {}
    for key, raw in overrides.items():
        tp = key_type(key)
        if is_part(tp):
            raise ConfigError(f"{key}: expected a dotted key like {key}.<field> (one of {', '.join(field_types(tp))})")
        *path, name = key.split(".")
        node = updates
        for p in path:
            node = node.setdefault(p, {})
        node[name] = _coerce(key, tp, raw)
        check_value(key, tp, node[name])
    return _replace(cfg, updates)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts of parts as dotted leaf keys, each key checked against the schema on the way."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        tp = key_type(key)
        if is_part(tp) and not isinstance(v, Mapping):
            raise ConfigError(f"{key}: expected a mapping of fields, got {v!r}")
        if isinstance(v, Mapping) and not is_part(tp):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {v!r}")
        out.update(_flatten(v, f"{key}.") if isinstance(v, Mapping) else {key: v})
    return out


def from_dict(d: Mapping[str, Any]) -> Config:
    """Rebuild a Config from `to_dict` or `hashed` output (a manifest's config), on its preset (default tiny): the
    keys it holds are set, the others keep the preset's values; unknown or mistyped keys are refused."""
    d = dict(d)
    base = preset(d.pop("preset", "tiny"))
    return override(base, _flatten(d))


def parse_args(argv: Sequence[str], default_preset: str = "tiny") -> tuple[Config, list[str]]:
    """Parse `--preset NAME` and `--section.key VALUE` / `--section.part.key=VALUE`; return (config, other args).

    The preset is applied first wherever it appears, then overrides in order. Arguments that are not config
    keys (no dot after `--`) are returned untouched for the caller's own parser.
    """
    name = default_preset
    pairs: list[tuple[str, str]] = []
    rest: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        key, eq, val = arg[2:].partition("=") if arg.startswith("--") else ("", "", "")
        if key == "preset" or "." in key:
            if not eq:
                if i + 1 >= len(args):
                    raise ConfigError(f"{key}: missing value")
                val = args[i + 1]
                i += 1
            if key == "preset":
                name = val
            else:
                pairs.append((key, val))
        else:
            rest.append(arg)
        i += 1
    cfg = preset(name)
    for key, val in pairs:  # one at a time so a repeated key takes the last value
        cfg = override(cfg, {key: val})
    return cfg, rest


# ---------------------------------------------------------------------------------------------- per-key help


@functools.cache
def _comments(cls: type) -> dict[str, str]:
    """Each field's comment in `cls`'s source: the one after it on its line, else the first sentence of the block
    above it ('' where there is none)."""
    out: dict[str, str] = {}
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return out
    block: list[str] = []
    for line in lines:
        text = line.strip()
        if text.startswith("#"):
            block.append(text.lstrip("# ").strip())
            continue
        m = re.match(r"(\w+):[^=]*=.*?(?:  # (.*))?$", text)
        if m and line.startswith("    ") and not line.startswith("     "):
            above = re.split(r"(?<=[.:;])\s+(?=[A-Z`\"'(])", " ".join(block), maxsplit=1)[0] if block else ""
            out[m.group(1)] = (m.group(2) or above).strip()
        block = []
    return out


def _owner(key: str) -> type:
    """The dataclass that declares the leaf at `key`."""
    cls: Any = Config
    for name in key.split(".")[:-1]:
        cls = field_types(cls)[name]
    for base in cls.__mro__:  # an inherited field's comment is in its base class's source
        if key.rpartition(".")[2] in getattr(base, "__annotations__", {}):
            return base
    return cls


def _shown(value: Any) -> str:
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value) or "''"  # as the command line gives an empty tuple
    return repr(value) if isinstance(value, str) else str(value)


def key_help(cfg: Config, sections: Sequence[str]) -> str:
    """The config keys of `sections`, one line each: `--key TYPE (default VALUE)` and its comment, the defaults
    being `cfg`'s (the preset chosen on the command line, else tiny)."""
    values = to_dict(cfg)
    lines = []
    for key in leaf_keys():
        if key.partition(".")[0] not in sections:
            continue
        value: Any = values
        for name in key.split("."):
            value = value[name]
        comment = _comments(_owner(key)).get(key.rpartition(".")[2], "")
        line = f"  --{key} {_type_name(key_type(key))} (default {_shown(value)})"
        lines.append(f"{line}: {comment}" if comment else line)
    return "\n".join(lines)
