"""What a config or shape field may hold, as metadata on the field's annotation, and the one check of it.

A field's range is part of its type: `dim: AtLeast1 = 32` is `Annotated[int, Bounds(1, INT_MAX, "at least 1")]`,
so the range is declared once, beside the field, and every reader of the field (a preset, a CLI override, a
manifest, a shape file) is checked against the same bound by `check_value`. Without metadata an int lies in
[0, 2**31) and a float is finite and >= 0. A tuple's `Bounds` hold for each item; `Check` is a rule on the whole
value (a positive sum, FSQ levels of at least 2); `Members` makes a tuple a non-empty selection from fixed names.

Data only (no numpy, no jax): the config schema and the models' shapes both read it (docs/architecture.md).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal


class ConfigError(ValueError):
    """A config key or value that cannot be accepted; the message names the key."""


INT_MAX = 2**31 - 1
BATCH_MAX = 2**16  # examples per step or call: more is an allocation no machine here holds


@dataclass(frozen=True)
class Bounds:
    """low <= value <= high (strict at an open end); `what` is the range as the error line says it."""

    low: float
    high: float
    what: str
    open_low: bool = False
    open_high: bool = False

    def holds(self, value: float) -> bool:
        low_ok = value > self.low if self.open_low else value >= self.low
        high_ok = value < self.high if self.open_high else value <= self.high
        return low_ok and high_ok


@dataclass(frozen=True)
class Check:
    """A rule on the whole value (after its items' bounds): `what` is what was expected."""

    holds: Callable[[Any], bool]
    what: str


@dataclass(frozen=True)
class Members:
    """A tuple of names drawn from `choices`: not empty, each at most once."""

    choices: tuple[str, ...]


INT_DEFAULT = Bounds(0, INT_MAX, "from 0 to 2**31 - 1")
FLOAT_DEFAULT = Bounds(0.0, math.inf, "at least 0")

AtLeast1 = Annotated[int, Bounds(1, INT_MAX, "at least 1")]
Batch = Annotated[int, Bounds(1, BATCH_MAX, f"from 1 to {BATCH_MAX}")]
Positive = Annotated[float, Bounds(0.0, math.inf, "greater than 0", open_low=True)]
Fraction = Annotated[float, Bounds(0.0, 1.0, "in [0, 1)", open_high=True)]  # a probability or a beta
Share = Annotated[float, Bounds(0.0, 1.0, "in [0, 1]")]
Counts = Annotated[tuple[int, ...], Bounds(1, INT_MAX, "at least 1")]


def split(tp: Any) -> tuple[Any, tuple[Any, ...]]:
    """An annotation as (its value type, its metadata): `Annotated[int, Bounds(...)]` -> (int, (Bounds(...),))."""
    if typing.get_origin(tp) is Annotated:
        return typing.get_args(tp)[0], tuple(tp.__metadata__)
    return tp, ()


@functools.cache
def hints(cls: type) -> dict[str, Any]:
    """A dataclass's fields and their annotations, metadata included, in field order."""
    every = typing.get_type_hints(cls, include_extras=True)
    return {f.name: every[f.name] for f in dataclasses.fields(cls)}


def check_value(key: str, tp: Any, value: Any) -> None:
    """Refuse a value outside the range its annotation `tp` gives, naming the key, the range and the value."""
    base, meta = split(tp)
    members = [m for m in meta if isinstance(m, Members)]
    if members:
        choices = members[0].choices
        bad = [v for v in value if v not in choices]
        if bad or not value:
            what = f"{bad[0]!r}" if bad else "an empty list"
            raise ConfigError(f"{key}: {what}; expected some of {', '.join(choices)}")
        if len(set(value)) != len(value):
            raise ConfigError(f"{key}: {list(value)} names one twice")
        return
    bounds = next((m for m in meta if isinstance(m, Bounds)), None)
    if isinstance(value, tuple):
        for v in value:
            _check_number(key, v, bounds)
    else:
        _check_number(key, value, bounds)
    for rule in (m for m in meta if isinstance(m, Check)):
        if not rule.holds(value):
            shown = list(value) if isinstance(value, tuple) else value
            raise ConfigError(f"{key}: {shown!r}; expected {rule.what}")


def _check_number(key: str, value: Any, bounds: Bounds | None) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{key}: {value!r}; expected a finite number")
    bounds = bounds or (INT_DEFAULT if isinstance(value, int) else FLOAT_DEFAULT)
    if not bounds.holds(value):
        raise ConfigError(f"{key}: {value!r}; expected {bounds.what}")


def check_fields(obj: Any, prefix: str) -> None:
    """Check every field of the dataclass `obj` against its annotation (the choices of a `Literal`, the bounds), as
    keys `prefix.<field>`: what a shape read from a file gets, so it meets the rules its config part met."""
    for name, tp in hints(type(obj)).items():
        value, (base, _) = getattr(obj, name), split(tp)
        if typing.get_origin(base) is Literal and value not in typing.get_args(base):
            choices = ", ".join(repr(a) for a in typing.get_args(base))
            raise ConfigError(f"{prefix}.{name}: expected one of {choices}, got {value!r}")
        check_value(f"{prefix}.{name}", tp, value)
