"""Small helpers that let one geometry function serve numpy arrays and torch tensors.

Most numpy / torch functions share names (sin, sqrt, where, stack, swapaxes, einsum, linalg.svd);
only the few that differ (array creation with dtype/device, clamping) are wrapped here.
"""

from __future__ import annotations

import numpy as np

import sys


def _T():
    # torch is looked up, never imported, here: a tensor can only exist once torch is loaded,
    # so numpy-only callers (the CLI, loaders, `prepare`) don't pay torch's import time.
    return sys.modules["torch"]


def is_torch(x) -> bool:
    t = sys.modules.get("torch")
    return t is not None and isinstance(x, t.Tensor)


def xp_of(*xs):
    """The array module (numpy or torch) of the inputs; torch wins if any input is a tensor."""
    return _T() if any(is_torch(x) for x in xs) else np


def as_float(x):
    """Tensors are kept as they are (dtype, device, graph); anything else becomes a float64
    numpy array (integers and lists included; float32 numpy arrays are kept as float32)."""
    if is_torch(x):
        return x if x.is_floating_point() else x.to(_T().float64)
    x = np.asarray(x)
    return x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)


def common(*xs):
    """All inputs as floats of one kind: torch (dtype/device of the first tensor) if any input
    is a tensor, else numpy."""
    xs = [as_float(x) for x in xs]
    ref = next((x for x in xs if is_torch(x)), None)
    return tuple(xs) if ref is None else tuple(match(x, ref) for x in xs)


def match(x, like):
    """``x`` converted to the array kind, dtype and device of ``like``."""
    if is_torch(like):
        if is_torch(x):
            return x.to(dtype=like.dtype, device=like.device)
        return _T().as_tensor(np.asarray(x), dtype=like.dtype, device=like.device)
    if is_torch(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=like.dtype)


_CONSTANTS: dict = {}


def constant(arr: np.ndarray, like):
    """A module-level numpy constant as an array like ``like``; tensors are cached per
    dtype / device so hot paths don't copy it to the GPU on every call."""
    if not is_torch(like):
        return arr.astype(like.dtype, copy=False)
    key = (id(arr), like.dtype, like.device)
    out = _CONSTANTS.get(key)
    if out is None:
        out = _CONSTANTS[key] = _T().as_tensor(arr, dtype=like.dtype, device=like.device)
    return out


def eye(n: int, like):
    if is_torch(like):
        return _T().eye(n, dtype=like.dtype, device=like.device)
    return np.eye(n, dtype=like.dtype)


def zeros(shape, like):
    if is_torch(like):
        return _T().zeros(tuple(shape), dtype=like.dtype, device=like.device)
    return np.zeros(tuple(shape), dtype=like.dtype)


def full(shape, value, like):
    if is_torch(like):
        return _T().full(tuple(shape), value, dtype=like.dtype, device=like.device)
    return np.full(tuple(shape), value, dtype=like.dtype)


def clamp(x, lo=None, hi=None):
    if is_torch(x):
        return _T().clamp(x, min=lo, max=hi)
    return np.clip(x, lo, hi)


def to_numpy(x) -> np.ndarray:
    if is_torch(x):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def poly(x, coeffs):
    """sum_k coeffs[k] * x**k by Horner's rule (smooth, so autograd-safe at x = 0)."""
    out = coeffs[-1] + 0.0 * x
    for c in reversed(coeffs[:-1]):
        out = out * x + c
    return out
