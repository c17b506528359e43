"""Option validation at the boundary, once: type, integer-ness, finiteness, range.

Every public config (``DynamicsConfig``, ``LipschitzParams``, ``LabelConfig``) and
``CCILAugment`` check their options here when they are built, so a bad value fails with a
message naming the argument, the value and what to pass, instead of deep inside a fit.
Errors are :class:`OptionError` (a ``ValueError``) or :class:`OptionTypeError` (a
``TypeError``), both :class:`CCILError`, so callers can catch the project's errors at once.

Examples:
    >>> check_int("num_labels", 20, minimum=1)
    20
    >>> try:
    ...     check_int("num_labels", 2.5, minimum=1)
    ... except OptionTypeError as e:
    ...     print(e)
    num_labels must be an integer, got 2.5 (float). Pass a whole number such as 2.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable

__all__ = [
    "CCILError",
    "OptionError",
    "OptionTypeError",
    "check_bool",
    "check_choice",
    "check_seed",
    "check_float",
    "check_int",
    "check_sizes",
]


class CCILError(Exception):
    """Base of the errors this project raises for bad input."""


class OptionError(CCILError, ValueError):
    """An option has the right type but a value outside its range."""


class OptionTypeError(CCILError, TypeError):
    """An option has the wrong type."""


def _show(value) -> str:
    return f"{value!r} ({type(value).__name__})"


def check_int(name: str, value, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer (Python or NumPy, not bool, not a float) within ``[minimum, maximum]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        whole = isinstance(value, float) and math.isfinite(value)
        hint = f" Pass a whole number such as {int(value)}." if whole else ""
        raise OptionTypeError(f"{name} must be an integer, got {_show(value)}.{hint}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise OptionError(f"{name} must be >= {minimum}, got {value}.")
    if maximum is not None and value > maximum:
        raise OptionError(f"{name} must be <= {maximum}, got {value}.")
    return value


SEED_RANGE = (-(1 << 63), (1 << 64) - 1)  # what torch.Generator.manual_seed takes


def check_seed(name: str, value) -> int:
    """An integer seed that torch's generators take (``-2**63 .. 2**64 - 1``), or a clear error."""
    value = check_int(name, value)
    low, high = SEED_RANGE
    if not low <= value <= high:
        raise OptionError(f"{name} must be an integer in [-2**63, 2**64 - 1] (what torch's generators take), got "
                          f"{value}; pass e.g. {name}={value % (1 << 63)}.")
    return value


def check_float(
    name: str,
    value,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    strict_minimum: bool = False,
    allow_none: bool = False,
) -> float | None:
    """A finite real number (int, float or NumPy scalar, not bool) within the given range."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        extra = " or None" if allow_none else ""
        raise OptionTypeError(f"{name} must be a number{extra}, got {_show(value)}.")
    value = float(value)
    if not math.isfinite(value):
        raise OptionError(f"{name} must be finite, got {value}.")
    if minimum is not None and (value <= minimum if strict_minimum else value < minimum):
        if strict_minimum and minimum == 0:
            raise OptionError(f"{name} must be positive, got {value}.")
        raise OptionError(f"{name} must be {'>' if strict_minimum else '>='} {minimum}, got {value}.")
    if maximum is not None and value > maximum:
        raise OptionError(f"{name} must be <= {maximum}, got {value}.")
    return value


def check_bool(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise OptionTypeError(f"{name} must be True or False, got {_show(value)}.")
    return value


def check_choice(name: str, value, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if not isinstance(value, str) or value not in choices:
        raise OptionError(f"{name} must be one of {choices}, got {_show(value)}.")
    return value


def check_sizes(name: str, value, *, allow_empty: bool = False) -> tuple[int, ...]:
    """A sequence of positive layer sizes, e.g. ``(512, 512)``."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise OptionTypeError(f"{name} must be a sequence of layer sizes such as (256, 256), got {_show(value)}.")
    sizes = tuple(check_int(f"{name}[{i}]", v, minimum=1) for i, v in enumerate(value))
    if not sizes and not allow_empty:
        raise OptionError(f"{name} must name at least one hidden layer, e.g. (256, 256).")
    return sizes
