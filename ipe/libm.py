"""Trigonometry from the C library, for draws that become stored geometry and cameras.

numpy's own SIMD sin, cos and tan differ from the C library's in the last bit on CPUs with AVX-512
(numpy issue #23523), so a tower or camera drawn on such a node would differ from the same draw
elsewhere, and the stimulus sets' bytes with it. Python's math module calls the C library on every CPU.
"""
from __future__ import annotations

import math

import numpy as np


def _elementwise(f, x):
    if np.ndim(x) == 0:
        return f(float(x))
    a = np.asarray(x, float)
    return np.fromiter((f(v) for v in a.ravel().tolist()), float, a.size).reshape(a.shape)


def cos(x):
    return _elementwise(math.cos, x)


def sin(x):
    return _elementwise(math.sin, x)


def tan(x):
    return _elementwise(math.tan, x)
