"""Small helpers shared by every layer."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_rng(rng=None) -> np.random.Generator:
    """Return a ``numpy.random.Generator`` from a Generator, an int seed or ``None``."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise InputError(f"rng: expected a numpy Generator, an int seed or None, got {type(rng).__name__}")


def choose(name: str, value: str, options) -> str:
    """Check that ``value`` is one of ``options``; the error lists the valid ones."""
    opts = list(options)
    if value not in opts:
        raise InputError(f"Unknown {name} {value!r}. Choose from: " + ", ".join(repr(o) for o in opts))
    return value


def readonly(a, dtype=None) -> np.ndarray:
    """A read-only copy of ``a`` (for arrays held by frozen value objects)."""
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out
