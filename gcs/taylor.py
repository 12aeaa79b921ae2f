"""Truncated Taylor series in time ("jets"): exact derivatives of smooth expressions.

A jet of length L is an array ``c`` of shape ``(L, ...)`` with ``c[k] = f^(k)(t) / k!``.
Sums and scalings are plain numpy; products, cross products, contractions and
powers below follow the Leibniz rule exactly, so a chain of them differentiates
an expression to every order that its inputs carry (Taylor-mode automatic
differentiation). The controller uses this to get the derivatives of the desired
link directions and vehicle attitudes along the reference without any numerical
differencing.

The result of a binary operation has the length of its shorter argument.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np

from protocol.geometry import LEVI_CIVITA
from protocol.geometry import cross as geometry_cross


@lru_cache(maxsize=None)
def _convolution(length: int) -> np.ndarray:
    """``T[k, i, j] = 1`` when ``i + j = k``: the Cauchy product of two jets."""
    t = np.zeros((length, length, length))
    for i in range(length):
        for j in range(length - i):
            t[i + j, i, j] = 1.0
    return t


@lru_cache(maxsize=None)
def _factorials(length: int) -> np.ndarray:
    return np.array([float(factorial(k)) for k in range(length)])


def constant(value: np.ndarray, length: int) -> np.ndarray:
    """Jet of a constant: ``value`` then zeros."""
    value = np.asarray(value, dtype=float)
    out = np.zeros((length,) + value.shape)
    out[0] = value
    return out


def derivative(c: np.ndarray) -> np.ndarray:
    """Jet of the time derivative; one shorter than ``c``."""
    k = np.arange(1, c.shape[0], dtype=float)
    return c[1:] * k.reshape((-1,) + (1,) * (c.ndim - 1))


def values(c: np.ndarray) -> np.ndarray:
    """``f, f', f'', ...`` (shape of ``c``) from the Taylor coefficients."""
    f = _factorials(c.shape[0])
    return c * f.reshape((-1,) + (1,) * (c.ndim - 1))


def contract(spec: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear product of two jets, ``spec`` as in ``np.einsum`` without the jet axis.

    Example: ``contract("ab,nb->na", R, v)`` is the jet of ``R v_n`` for each n.
    """
    length = min(a.shape[0], b.shape[0])
    if length == 1:  # plain values: a two-operand einsum is several times cheaper
        return np.einsum(_value_spec(spec), a[:1], b[:1])
    # Outer product of the coefficients, then the sums along anti-diagonals as one matmul:
    # cheaper than a three-operand einsum with the convolution tensor.
    outer = np.einsum(_outer_spec(spec), a[:length], b[:length])
    flat = _convolution(length).reshape(length, length * length) @ outer.reshape(length * length, -1)
    return flat.reshape((length,) + outer.shape[2:])


@lru_cache(maxsize=None)
def _value_spec(spec: str) -> str:
    inputs, output = spec.split("->")
    sa, sb = inputs.split(",")
    return f"z{sa},z{sb}->z{output}"


@lru_cache(maxsize=None)
def _outer_spec(spec: str) -> str:
    inputs, output = spec.split("->")
    sa, sb = inputs.split(",")
    return f"x{sa},y{sb}->xy{output}"


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise product of two jets (numpy broadcasting on the trailing axes)."""
    length = min(a.shape[0], b.shape[0])
    if length == 1:
        return a[:1] * b[:1]
    return np.einsum("zxy,x...,y...->z...", _convolution(length), a[:length], b[:length])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vector jets (last axis), broadcasting the axes between."""
    length = min(a.shape[0], b.shape[0])
    if length == 1:
        return geometry_cross(a[:1], b[:1])
    return np.einsum(
        "zxy,ijk,x...j,y...k->z...i", _convolution(length), LEVI_CIVITA, a[:length], b[:length], optimize=False
    )


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product along the last axis."""
    return contract("...i,...i->...", a, b)


@lru_cache(maxsize=None)
def _power_weights(length: int, p: float) -> tuple:
    return tuple(((p + 1.0) * np.arange(1, k + 1) - k) / k for k in range(length))


def power(a: np.ndarray, p: float) -> np.ndarray:
    """Jet of ``a**p`` for a positive scalar jet ``a`` (any trailing shape).

    Recurrence from ``a (a^p)' = p a' a^p``:
    ``c_k = 1 / (k a_0) * sum_{j=1..k} ((p + 1) j - k) a_j c_{k-j}``.
    """
    out = np.empty_like(a)
    out[0] = a[0] ** p
    if a.shape[0] == 1:
        return out
    inv_a0 = 1.0 / a[0]
    weights = _power_weights(a.shape[0], p)
    for k in range(1, a.shape[0]):
        acc = weights[k][0] * a[1] * out[k - 1]
        for j in range(2, k + 1):
            acc += weights[k][j - 1] * a[j] * out[k - j]
        out[k] = inv_a0 * acc
    return out


def normalize(v: np.ndarray) -> np.ndarray:
    """Jet of ``v / |v|`` for 3-vector jets (last axis)."""
    inv_norm = power(dot(v, v), -0.5)
    return multiply(v, inv_norm[..., None])


def vee_of_skew_product(r: np.ndarray, r_dot: np.ndarray) -> np.ndarray:
    """Jet of ``vee(R^T dR/dt)``: the body angular velocity of a rotation jet.

    ``r`` (L, ..., 3, 3) is the rotation's jet, ``r_dot`` its derivative jet.
    """
    m = contract("...ba,...bc->...ac", r, r_dot)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1
    )
