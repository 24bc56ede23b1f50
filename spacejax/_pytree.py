"""Frozen dataclasses that are JAX pytrees and validate only on public construction.

`jax.tree_util.register_dataclass` rebuilds nodes through ``__init__``, so a validating
``__post_init__`` would reject the placeholders that ``tree_map`` and ``vmap(in_axes=...)``
put in the leaves (0, None, tracers). Here unflattening bypasses ``__init__``: validation
runs when a user builds a value, never when JAX rebuilds one.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np


def pytree_dataclass(cls=None, *, static=()):
    """Decorate ``cls`` as a frozen dataclass registered as a pytree.

    Fields named in ``static`` are auxiliary data (hashable, part of the jit cache key);
    all others are leaves.
    """

    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True, repr=False)(cls)
        names = tuple(f.name for f in dataclasses.fields(cls))
        data = tuple(n for n in names if n not in static)
        meta = tuple(n for n in names if n in static)

        def flatten_with_keys(obj):
            children = tuple((jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data)
            return children, tuple(getattr(obj, n) for n in meta)

        def flatten(obj):
            return tuple(getattr(obj, n) for n in data), tuple(getattr(obj, n) for n in meta)

        def unflatten(aux, children):
            obj = object.__new__(cls)
            for n, v in zip(data, children):
                object.__setattr__(obj, n, v)
            for n, v in zip(meta, aux):
                object.__setattr__(obj, n, v)
            return obj

        jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
        return cls

    return wrap if cls is None else wrap(cls)


def is_concrete(x) -> bool:
    """True when ``x`` holds values we can inspect now (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def float_leaf(x):
    """``x`` as a float numpy array, or unchanged when it is already a JAX value (array or
    tracer): what the public constructors store in their leaves."""
    return x if hasattr(x, "aval") else np.asarray(x, dtype=float)


def check_field(owner: str, name: str, value, rule: str, ok) -> None:
    """Raise ValueError naming ``owner.name`` when ``ok(array)`` fails anywhere.

    Tracers are skipped (values built inside jit are the caller's responsibility).
    """
    if not is_concrete(value):
        return
    if value is None or isinstance(value, (bool, np.bool_, str)):
        raise ValueError(f"{owner}.{name} must be a real number or array, got {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a real number or array, got {value!r}") from None
    good = np.asarray(ok(arr), dtype=bool)
    if not good.all():
        arr = np.broadcast_to(arr, good.shape)
        bad = arr[~good] if arr.ndim else arr
        shown = bad.ravel()[0] if bad.size else arr
        raise ValueError(f"{owner}.{name} = {float(shown)!r} is invalid: must be {rule}")


def check_joint_shape(owner: str, name: str, value, n: int = 2, what: str = "per joint") -> None:
    """Raise ValueError unless ``value`` has shape (n,) or (N, n) (a batch axis first)."""
    shape = np.shape(value)
    if not (len(shape) in (1, 2) and shape[-1] == n):
        raise ValueError(f"{owner}.{name} has shape {shape}: must be ({n},) {what}, or (N, {n}) "
                         f"with a batch axis first")


def positive_finite(owner, name, value):
    check_field(owner, name, value, "finite and > 0", lambda a: np.isfinite(a) & (a > 0))


def fmt_value(v) -> str:
    """Short human form of a leaf for reprs: scalars as numbers, arrays with their shape."""
    if not is_concrete(v):
        return f"<traced {getattr(v, 'shape', '')}>"
    a = np.asarray(v)
    if a.ndim == 0:
        f = float(a)
        return f"{f:.6g}" if math.isfinite(f) else str(f)
    if a.size <= 4:
        return "[" + ", ".join(f"{float(x):.6g}" for x in a.ravel()) + "]"
    return f"array{a.shape}"


def repr_with_units(obj, units: dict) -> str:
    parts = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        u = units.get(f.name, "")
        parts.append(f"{f.name}={fmt_value(v) if not isinstance(v, (str, type(None), tuple)) else repr(v)}"
                     + (f" {u}" if u else ""))
    return f"{type(obj).__name__}(" + ", ".join(parts) + ")"
