"""The one family of validation helpers: every `validate()` of a config dataclass and every shape
check of the encoders raises through these, so that a bad value always reads
`<field> = <value>: <why>` and a bad array `<name> has shape (..), expected (..)`."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def fail(name: str, value: Any, why: str) -> None:
    raise ValueError(f"{name} = {value!r}: {why}")


def require(name: str, value: Any, ok: bool, why: str) -> None:
    """`fail` unless `ok`."""
    if not ok:
        fail(name, value, why)


def finite(value: Any) -> bool:
    """A finite int or float (bool is no number here)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        fail(name, value, "must be a finite number > 0")


def non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        fail(name, value, "must be a finite number >= 0")


def unit_interval(name: str, value: float, *, open_low: bool = True) -> None:
    ok = math.isfinite(value) and (value > 0 if open_low else value >= 0) and value <= 1
    if not ok:
        fail(name, value, "must lie in (0, 1]" if open_low else "must lie in [0, 1]")


def check_number(name: str, value: float, low: float | None = None, high: float | None = None, low_open: bool = False) -> None:
    """Raise ValueError naming the field unless `value` is a finite number within [low, high]
    ((low, high] with `low_open`). NaN and infinities never pass."""
    ok = finite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        bound = ("" if low is None else f" {'>' if low_open else '>='} {low}") + (
            "" if high is None else f"{' and' if low is not None else ''} <= {high}"
        )
        raise ValueError(f"{name} = {value}: must be a finite number{bound}")


def check_shape(name: str, arr: np.ndarray, shape: tuple) -> None:
    if arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")


# --- the same checks on the fields of a config object, by name ------------------------------------------
def fields_at_least_one(cfg: object, *names: str) -> None:
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} = {getattr(cfg, name)}: must be >= 1")


def fields_positive(cfg: object, *names: str) -> None:
    for name in names:
        if not getattr(cfg, name) > 0:  # `not > 0` also rejects NaN
            raise ValueError(f"{name} = {getattr(cfg, name)}: must be > 0")


def fields_in_unit_interval(cfg: object, *names: str) -> None:
    for name in names:
        if not 0 <= getattr(cfg, name) <= 1:
            raise ValueError(f"{name} = {getattr(cfg, name)}: must lie in [0, 1]")
