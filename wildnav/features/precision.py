"""Descriptor precision in feature caches: ``float32``, ``float16`` or ``int8`` (the registry's default).

``int8`` stores each L2-normalised descriptor ``d`` as ``q = round(d16 / max|d16| * 127)`` (symmetric, one
scale per descriptor; ``d16`` is ``d`` rounded to float16 first, so converting a float16 cache gives the same
bytes as extracting again) and reads it back as ``q / ||q||``: no scale is stored, as every cached descriptor
is a unit vector (the :class:`~wildnav.features.base.Features` contract). Decoding sums squares of integers
(exact in float32), so it is the same bit for bit on every machine. Half the bytes of float16; the matches
are measured in bench/RESULTS.md ("bundle").

The stored array's dtype says which precision a cache has (float16, float32 or int8), so a cache file
describes itself; a configuration's ``descriptor_dtype`` says which precision its caches must have.
"""

from __future__ import annotations

import numpy as np

DESCRIPTOR_DTYPES = ("int8", "float16", "float32")
INT8_MAX = 127


def encode_descriptors(desc: np.ndarray, dtype: str) -> np.ndarray:
    """The array a cache of precision ``dtype`` stores for the (N, D) descriptors ``desc``."""
    if dtype not in DESCRIPTOR_DTYPES:
        raise ValueError(f"descriptor precision must be one of {', '.join(DESCRIPTOR_DTYPES)}, got {dtype!r}")
    if dtype != "int8":
        return np.ascontiguousarray(desc, dtype)
    d = np.asarray(desc).astype(np.float16).astype(np.float32)
    peak = np.abs(d).max(axis=1, keepdims=True) if d.size else np.ones((len(d), 1), np.float32)
    q = np.rint(d / np.maximum(peak, np.float32(1e-30)) * np.float32(INT8_MAX))
    return np.ascontiguousarray(q, np.int8)


def decode_descriptors(stored: np.ndarray) -> np.ndarray:
    """float32 descriptors of a cache's stored array (float16/float32 widened, int8 re-normalised)."""
    if stored.dtype != np.int8:
        return np.ascontiguousarray(stored, np.float32)
    q = stored.astype(np.float32)
    norm = np.sqrt(np.einsum("ij,ij->i", q, q))[:, None] if len(q) else np.ones((0, 1), np.float32)
    return np.ascontiguousarray(q / np.maximum(norm, np.float32(1.0)))


def round_descriptors(desc: np.ndarray, dtype: str) -> np.ndarray:
    """``desc`` as a cache of precision ``dtype`` gives it back (float32): extraction returns this, so that a
    cache round trip is bit-exact."""
    return decode_descriptors(encode_descriptors(desc, dtype))


def is_compatible(stored: np.dtype, wanted: str) -> bool:
    """Whether a cache whose descriptors are stored as ``stored`` has the precision ``wanted``."""
    return np.dtype(stored) == np.dtype(wanted)
