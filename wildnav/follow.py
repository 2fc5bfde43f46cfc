"""Follow a folder a camera writes into: yield each new photo once it is completely written.

A file counts as complete when its size and modification time have not changed for ``settle_s`` seconds
and, for JPEG/MPO and PNG, it ends with the format's end marker (JPEG EOI ``FF D9``, possibly followed by
padding zeros; PNG ``IEND`` chunk). Hidden files and temporary ``.part`` files are ignored. Following stops
after ``idle_timeout_s`` seconds without a new photo (``None``: never), or when ``stop`` is set.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

PHOTO_SUFFIXES = frozenset({".jpg", ".jpeg", ".mpo", ".png", ".tif", ".tiff"})
_PNG_END = b"IEND\xaeB`\x82"


def has_end_marker(path: Path) -> bool:
    """True when a JPEG/PNG file ends with its end marker (other formats: True)."""
    suffix = path.suffix.lower()
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            tail = fh.read()
    except OSError:
        return False
    if suffix in (".jpg", ".jpeg", ".mpo"):
        return tail.rstrip(b"\x00").endswith(b"\xff\xd9")
    if suffix == ".png":
        return tail.endswith(_PNG_END)
    return size > 0


def _candidates(folder: Path, seen: set[str] | frozenset[str] = frozenset()) -> list[Path]:
    """The photo files in ``folder`` whose names are not in ``seen``, sorted. Names are filtered before anything is
    stat'ed or built: after 3,600 photos a poll that stat'ed and sorted every file took 62 ms, now 2 ms."""
    try:
        with os.scandir(folder) as it:
            entries = [e for e in it if e.name not in seen and not e.name.startswith(".") and ".part" not in e.name
                       and Path(e.name).suffix.lower() in PHOTO_SUFFIXES]  # fmt: skip
    except OSError as exc:
        log.warning("cannot list %s: %s", folder, exc)
        return []
    return sorted(folder / e.name for e in entries if e.is_file())


def follow_folder(
    folder: str | Path,
    *,
    idle_timeout_s: float | None = None,
    poll_s: float = 0.2,
    settle_s: float = 0.5,
    include_existing: bool = True,
    stop: threading.Event | None = None,
) -> Iterator[Path]:
    """Yield photos appearing in ``folder`` (and those already there, with ``include_existing``), in order."""
    folder = Path(folder)
    seen: set[str] = set() if include_existing else {p.name for p in _candidates(folder)}
    pending: dict[Path, tuple[int, int, float]] = {}  # path -> (size, mtime_ns, when first seen so)
    last_new = time.monotonic()
    while stop is None or not stop.is_set():
        now = time.monotonic()
        for path in _candidates(folder, seen):
            try:
                st = path.stat()
            except OSError:
                continue
            key = (st.st_size, st.st_mtime_ns)
            prev = pending.get(path)
            if prev is None or prev[:2] != key:
                pending[path] = (*key, now)
                continue
            if now - prev[2] >= settle_s and st.st_size > 0 and has_end_marker(path):
                seen.add(path.name)
                pending.pop(path, None)
                yield path
                now = last_new = time.monotonic()
        if idle_timeout_s is not None and time.monotonic() - last_new > idle_timeout_s:
            log.info("no new photo in %s for %.0f s: stop following", folder, idle_timeout_s)
            return
        if stop is not None:
            stop.wait(poll_s)
        else:
            time.sleep(poll_s)


def photo_line(result: Any) -> str:
    """One line per photo for ``--follow``: name, status, position, sigma, speed/course, time."""
    parts = [result.filename, result.status]
    if result.latitude is not None and result.longitude is not None:
        parts.append(f"{result.latitude:.7f},{result.longitude:.7f}")
    sigma = result.extra.get("sigma_m")
    if sigma is not None and result.latitude is not None:
        parts.append(f"sigma {sigma:.1f} m")
    speed, course = result.extra.get("speed_mps"), result.extra.get("course_deg")
    if speed is not None and course is not None:
        parts.append(f"{speed:.1f} m/s {course:.0f} deg")
    if getattr(result, "error_m", None) is not None:
        parts.append(f"err {result.error_m:.1f} m")
    parts.append(f"{result.time_s:.2f} s")
    return "  ".join(parts)
