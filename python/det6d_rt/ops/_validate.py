"""Argument checks shared by every public op: one message format, one conversion rule.

Messages name the argument, what was expected and what was given, e.g.
``xyz: expected shape (N, 3) or (B, N, 3), got (100, 4)``.

Conversion rule: floating inputs (float16/32/64) and integer inputs are converted to the dtype the
kernel computes in (float32 for coordinates) with one explicit ``np.ascontiguousarray``; no other
copy is made. Booleans, complex numbers, strings and objects are refused with ``TypeError``.
"""

from __future__ import annotations

import numbers
from typing import Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "as_array",
    "check_finite",
    "first_non_finite",
    "check_int",
    "check_float",
    "shape_str",
    "to_ndarray",
]


def shape_str(shape: Sequence[int]) -> str:
    shape = tuple(int(s) for s in shape)
    if len(shape) == 1:
        return f"({shape[0]},)"
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _dtype_ok(dtype: np.dtype) -> bool:
    return dtype.kind in "fiu"  # float, signed int, unsigned int


def to_ndarray(value, name: str, expected: str) -> np.ndarray:
    """`value` as an ndarray (no copy of an ndarray); TypeError naming `name` if numpy cannot.

    expected: what the message says was expected, e.g. "an integer array of shape (M, K)".
    """
    if isinstance(value, np.ndarray):
        return value
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as e:  # ragged nested lists and the like
        raise TypeError(f"{name}: expected {expected}, got {type(value).__name__}") from e


def as_array(
    value,
    name: str,
    dtype,
    *,
    ndims: Tuple[int, ...],
    last: Optional[int] = None,
    expected: str,
    finite: bool = True,
) -> np.ndarray:
    """Convert `value` to a C-contiguous array of `dtype` and check rank / last width / finiteness.

    ndims: accepted ranks (e.g. (2, 3) for one cloud or a batch); last: required size of the last
    axis (None = any); expected: the human form used in messages, e.g. "(N, 3) or (B, N, 3)".
    """
    arr = to_ndarray(value, name, f"a numeric array of shape {expected}")
    if not _dtype_ok(arr.dtype):
        raise TypeError(
            f"{name}: expected a real numeric array (float or int) of shape {expected}, "
            f"got dtype {arr.dtype}"
        )
    if arr.ndim not in ndims or (last is not None and arr.shape[-1] != last):
        raise ValueError(f"{name}: expected shape {expected}, got {shape_str(arr.shape)}")
    # Values beyond the target dtype's range become inf here and are reported by check_finite
    # below, with the argument's name, instead of as numpy's anonymous overflow warning.
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=dtype)
    if finite:
        check_finite(out, name)
    return out


def first_non_finite(arr: np.ndarray):
    """None when a float array holds only finite values (or is not float), else
    ``(count of NaN/Inf, index of the first one, its value)`` — what every "expected finite values"
    message (ops arguments, checkpoint tensors, artifact weights) reports."""
    if arr.dtype.kind != "f" or arr.size == 0:
        return None
    bad = ~np.isfinite(arr)
    if not bad.any():
        return None
    at = tuple(int(i) for i in np.argwhere(bad)[0])
    return int(bad.sum()), at, arr[at]


def check_finite(arr: np.ndarray, name: str) -> None:
    """Raise ValueError naming the first row (leading index) that holds NaN or Inf."""
    hit = first_non_finite(arr)
    if hit is None:
        return
    _, bad, value = hit
    where = shape_str(bad[:-1]) if arr.ndim > 1 else shape_str(bad)
    raise ValueError(f"{name}: expected finite values, got {value} at row {where}")


def check_int(value, name: str, *, low: Optional[int] = None, high: Optional[int] = None) -> int:
    """Return `value` as int; TypeError if it is not an integer, ValueError if out of [low, high]."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__} {value!r}")
    v = int(value)
    if low is not None and v < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name}: expected an integer <= {high}, got {v}")
    return v


def check_float(
    value,
    name: str,
    *,
    low: Optional[float] = None,
    low_inclusive: bool = True,
    high: Optional[float] = None,
) -> float:
    """Return `value` as a finite float; TypeError if not a real number, ValueError if out of range."""
    real = (numbers.Real, np.floating, np.integer)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, real):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if low is not None and (v < low or (not low_inclusive and v == low)):
        op = ">=" if low_inclusive else ">"
        raise ValueError(f"{name}: expected a number {op} {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name}: expected a number <= {high}, got {v}")
    return v
