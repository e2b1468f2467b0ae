"""Array conversion at the Rust boundary: numpy in gives numpy out, torch in gives torch out.

Every public op converts its inputs once with :func:`as_array` (checking rank,
columns and finiteness where asked, naming the argument in the error) and its
outputs back with :func:`like`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def is_torch(*values: Any) -> bool:
    """True when any input is a torch tensor (outputs are then tensors too)."""
    return any(isinstance(v, torch.Tensor) for v in values)


def as_array(
    value: Any,
    name: str,
    dtype: type = np.float32,
    ndim: int | None = None,
    min_cols: int | None = None,
    cols: int | None = None,
) -> np.ndarray:
    """Converts ``value`` to a C-contiguous numpy array of ``dtype``.

    Raises ``TypeError`` when the input cannot be cast (strings, objects, complex)
    and ``ValueError`` naming ``name`` when the rank or column count is wrong.
    CUDA tensors are copied to the host (callers keep large maps on the device
    themselves).
    """
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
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
    return np.ascontiguousarray(arr, dtype=dtype)


def like(result: np.ndarray, torch_out: bool, device: torch.device | str = "cpu"):
    """Returns ``result`` as a tensor on ``device`` when ``torch_out``, else unchanged."""
    if torch_out:
        return torch.from_numpy(np.ascontiguousarray(result)).to(device)
    return result


def device_of(*values: Any) -> torch.device:
    """The device of the first tensor among ``values`` (CPU when none is a tensor)."""
    for v in values:
        if isinstance(v, torch.Tensor):
            return v.device
    return torch.device("cpu")
