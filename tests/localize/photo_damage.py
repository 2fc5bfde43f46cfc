"""Damaged copies of a photo file, as a user's disk, card or transfer makes them: byte flips, cuts (bytes
removed), truncations and a broken XMP packet, all within the first 64 KB; deterministic for a seed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HEAD = 64 * 1024
KINDS = ("flip", "cut", "truncate", "xmp", "xmp+flip", "xmp+cut")
_XMP_OPEN, _XMP_CLOSE = b"<x:xmpmeta", b"</x:xmpmeta>"
_XML_BREAKERS = list(b'<>"&= \x00')


def xmp_span(data: bytes) -> tuple[int, int] | None:
    """Where the XMP packet's ``x:xmpmeta`` element lies in the file, or None."""
    a, b = data.find(_XMP_OPEN), data.find(_XMP_CLOSE)
    return (a, b + len(_XMP_CLOSE)) if a >= 0 and b > a else None


@dataclass(frozen=True)
class Damaged:
    kind: str  # one of KINDS
    data: bytes
    first_at: int  # offset of the first byte changed, removed or cut off


def damage(data: bytes, seed: int) -> Damaged:
    """One damaged copy of a file's bytes; the kind cycles through :data:`KINDS` with the seed."""
    rng = np.random.default_rng(seed)
    kind = KINDS[seed % len(KINDS)]
    d = bytearray(data)
    head = min(len(d), HEAD)
    at: list[int] = []
    if kind.startswith("xmp"):
        span = xmp_span(bytes(d))
        assert span is not None, "the photo has no XMP packet"
        for _ in range(int(rng.integers(1, 6))):
            at.append(int(rng.integers(*span)))
            d[at[-1]] = int(rng.choice(_XML_BREAKERS))
    if kind.endswith("flip"):
        for _ in range(int(rng.integers(1, 9))):
            at.append(int(rng.integers(2, head)))
            d[at[-1]] ^= int(rng.integers(1, 256))
    if kind.endswith("cut"):
        at.append(int(rng.integers(2, head)))
        del d[at[-1] : at[-1] + int(rng.integers(1, 2049))]
    if kind == "truncate":
        at.append(int(rng.integers(2, head)))
        del d[at[-1] :]
    return Damaged(kind, bytes(d), min(at))


def scan_start(data: bytes) -> int:
    """Offset of the JPEG's first start-of-scan marker (the entropy-coded data follows it)."""
    return data.index(b"\xff\xda")
