"""Array conversion at the Rust boundary: numpy in gives numpy out, torch in gives torch out.

Every public op converts its inputs once with :func:`as_array` (checking rank,
columns and finiteness where asked, naming the argument in the error) and its
outputs back with :func:`like`.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
import torch


def is_torch(*values: Any) -> bool:
    """True when any input is a torch tensor (outputs are then tensors too)."""
    # numpy arrays skip the isinstance check against torch's metaclass (~0.3 us each).
    return any(type(v) is not np.ndarray and isinstance(v, torch.Tensor) for v in values)


def as_array(
    value: Any,
    name: str,
    dtype: type | None = np.float32,
    ndim: int | None = None,
    min_cols: int | None = None,
    cols: int | None = None,
) -> np.ndarray:
    """Converts ``value`` to a C-contiguous numpy array of ``dtype`` (``None``: its own).

    Raises ``TypeError`` when the input cannot be cast (strings, objects, complex)
    and ``ValueError`` naming ``name`` when the rank or column count is wrong.
    CUDA tensors are copied to the host (callers keep large maps on the device
    themselves).
    """
    if isinstance(value, torch.Tensor):
        value = host_tensor(value, name).numpy()
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise TypeError(f"{name}: cannot convert {type(value).__name__} to an array ({exc})") from None
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array, got shape {tuple(arr.shape)}")
    if min_cols is not None and (arr.ndim < 2 or arr.shape[1] < min_cols):
        raise ValueError(f"{name}: expected at least {min_cols} columns, got shape {tuple(arr.shape)}")
    if cols is not None and (arr.ndim < 2 or arr.shape[1] != cols):
        raise ValueError(f"{name}: expected {cols} columns, got shape {tuple(arr.shape)}")
    try:
        # (``np.ascontiguousarray`` would turn a 0-d array into a 1-d one.)
        return np.asarray(arr, dtype=dtype, order="C")
    except ValueError as exc:  # an empty but huge shape whose dtype needs more bytes
        raise ValueError(f"{name}: cannot convert an array of shape {tuple(arr.shape)} to {np.dtype(dtype)} ({exc})") from None


def host_tensor(value: torch.Tensor, name: str) -> torch.Tensor:
    """``value`` detached and on the CPU; ``TypeError`` for a tensor without data (``meta``)."""
    if value.device.type == "meta":
        raise TypeError(f"{name}: a 'meta' tensor has no data to compute on")
    return value.detach().cpu()


#: The largest count an op accepts (the Rust core takes 64-bit sizes).
MAX_COUNT = 2**63 - 1


def as_count(value: Any, name: str, minimum: int, optional: bool = False) -> int | None:
    """An integer in ``[minimum, MAX_COUNT]`` (``None`` passes through when ``optional``)."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value}")
    if value > MAX_COUNT:
        raise ValueError(f"{name}: expected an integer < 2**63, got {value}")
    return int(value)


def as_real(value: Any, name: str) -> float:
    """A number that is not NaN, as a float (infinities pass)."""
    if type(value) is float and value == value:
        return value  # the common case, without the ABC check of numbers.Real
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    if math.isnan(value):
        raise ValueError(f"{name}: expected a number, got NaN")
    return float(value)


def like(result: np.ndarray, torch_out: bool, device: torch.device | str = "cpu"):
    """Returns ``result`` as a tensor on ``device`` when ``torch_out``, else unchanged."""
    if torch_out:
        return torch.from_numpy(np.ascontiguousarray(result)).to(device)
    return result


_CPU = torch.device("cpu")  # made once: constructing it took 2 of DIPM's ~15 us in Python


def device_of(*values: Any) -> torch.device:
    """The device of the first tensor among ``values`` (CPU when none is a tensor)."""
    for v in values:
        if type(v) is not np.ndarray and isinstance(v, torch.Tensor):
            return v.device
    return _CPU
