"""Descriptor precision in feature caches: ``float32``, ``float16``, ``int8`` or ``int4``.

``int8`` stores each L2-normalised descriptor ``d`` as ``q = round(d16 / max|d16| * 127)`` (symmetric, one
scale per descriptor; ``d16`` is ``d`` rounded to float16 first, so converting a float16 cache gives the same
bytes as extracting again) and reads it back as ``q / ||q||``: no scale is stored, as every cached descriptor
is a unit vector (the :class:`~wildnav.features.base.Features` contract). Decoding sums squares of integers
(exact in float32), so it is the same bit for bit on every machine. Half the bytes of float16.

``int4`` re-quantizes that int8 code: ``c = round(q * 7 / max|q|)`` in integers (-7..7, half away from zero),
two codes to a byte (``uint8``, ``(N, D/2)``: the even dimension in the high nibble, stored as ``c + 8``), read
back as ``c / ||c||``. A quarter of float16's bytes. Only caches hold it: extraction rounds a photo's
descriptors to int8 (:func:`extraction_precision`), so a photo is matched at int8 against 4-bit tiles.

The stored array's dtype says which precision a cache has (:func:`stored_precision`), so a cache file
describes itself; a configuration's ``descriptor_dtype`` says which precision its caches must have. The
matches each precision keeps are measured in bench/RESULTS.md ("precision", "bundle").
"""

from __future__ import annotations

import numpy as np

DESCRIPTOR_DTYPES = ("int4", "int8", "float16", "float32")
INT8_MAX = 127
INT4_MAX = 7
_STORED = {"int8": "int8", "uint8": "int4", "float16": "float16", "float32": "float32"}  # array dtype -> precision
#: Lower precisions first: a cache can be converted to a lower one without extracting again.
PRECISION_RANK = {"int4": -1, "int8": 0, "float16": 1, "float32": 2}


def _check(dtype: str) -> None:
    if dtype not in DESCRIPTOR_DTYPES:
        raise ValueError(f"descriptor precision must be one of {', '.join(DESCRIPTOR_DTYPES)}, got {dtype!r}")


def _int8_code(desc: np.ndarray) -> np.ndarray:
    d = np.asarray(desc).astype(np.float16).astype(np.float32)
    peak = np.abs(d).max(axis=1, keepdims=True) if d.size else np.ones((len(d), 1), np.float32)
    q = np.rint(d / np.maximum(peak, np.float32(1e-30)) * np.float32(INT8_MAX))
    return np.ascontiguousarray(q, np.int8)


def _int4_code(q8: np.ndarray) -> np.ndarray:
    """int8 codes (N, D) -> 4-bit codes in -7..7 (int16), by integer arithmetic only."""
    q = q8.astype(np.int16)
    mag = np.abs(q)
    peak = np.maximum(mag.max(axis=1, keepdims=True) if q.size else np.ones((len(q), 1), np.int16), 1)
    return np.sign(q) * ((2 * INT4_MAX * mag + peak) // (2 * peak))


def _pack_nibbles(codes: np.ndarray) -> np.ndarray:
    if codes.shape[1] % 2:
        raise ValueError(f"int4 descriptors need an even dimension, got {codes.shape[1]}")
    u = (codes + 8).astype(np.uint8)
    return np.ascontiguousarray((u[:, 0::2] << 4) | u[:, 1::2])


def _unpack_nibbles(packed: np.ndarray) -> np.ndarray:
    out = np.empty((packed.shape[0], packed.shape[1] * 2), np.int8)
    out[:, 0::2] = (packed >> 4).astype(np.int8) - 8
    out[:, 1::2] = (packed & 0x0F).astype(np.int8) - 8
    return out


def stored_precision(stored: np.ndarray) -> str | None:
    """The precision of a cache's stored descriptor array (its dtype says it); None for no known one."""
    return _STORED.get(np.dtype(stored.dtype).name)


def extraction_precision(dtype: str) -> str:
    """The precision extraction rounds descriptors to for caches of ``dtype``: int8 for int4 caches (a photo
    is never stored, and is matched at int8), else ``dtype`` itself (a cache round trip is bit-exact)."""
    _check(dtype)
    return "int8" if dtype == "int4" else dtype


def encode_descriptors(desc: np.ndarray, dtype: str) -> np.ndarray:
    """The array a cache of precision ``dtype`` stores for the (N, D) descriptors ``desc``."""
    _check(dtype)
    if dtype == "int8":
        return _int8_code(desc)
    if dtype == "int4":
        return _pack_nibbles(_int4_code(_int8_code(desc)))
    return np.ascontiguousarray(desc, dtype)


def decode_descriptors(stored: np.ndarray) -> np.ndarray:
    """float32 descriptors of a cache's stored array (float16/float32 widened, int8 and int4 re-normalised)."""
    if stored.dtype == np.uint8:
        stored = _unpack_nibbles(stored)
    elif stored.dtype != np.int8:
        return np.ascontiguousarray(stored, np.float32)
    q = stored.astype(np.float32)
    norm = np.sqrt(np.einsum("ij,ij->i", q, q))[:, None] if len(q) else np.ones((0, 1), np.float32)
    return np.ascontiguousarray(q / np.maximum(norm, np.float32(1.0)))


def round_descriptors(desc: np.ndarray, dtype: str) -> np.ndarray:
    """``desc`` as a cache of precision ``dtype`` gives it back (float32)."""
    return decode_descriptors(encode_descriptors(desc, dtype))

