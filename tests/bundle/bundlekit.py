"""Helpers for the flight-bundle tests: CLI runners, CSV comparison, byte surgery on a ZIP member."""

from __future__ import annotations

import csv
import io
import zipfile
from pathlib import Path

from typer.testing import CliRunner


def tilegen(*args: str):  # type: ignore[no-untyped-def]
    from tilegen.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def wildnav(*args: str):  # type: ignore[no-untyped-def]
    from wildnav.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def results_without_time(path: Path) -> str:
    """The results CSV with its ``time_s`` column (wall-clock seconds) removed, as text."""
    rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"))))
    drop = rows[0].index("time_s")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow(r[:drop] + r[drop + 1:])
    return buf.getvalue()


def member_data_offset(bundle: Path, name: str) -> tuple[int, int]:
    """(offset of the first data byte, stored size) of a member inside the ZIP file."""
    with zipfile.ZipFile(bundle) as zf:
        info = zf.getinfo(name)
    with open(bundle, "rb") as fh:
        fh.seek(info.header_offset + 26)
        nlen, xlen = (int.from_bytes(fh.read(2), "little") for _ in range(2))
    return info.header_offset + 30 + nlen + xlen, info.compress_size


def flip_byte(bundle: Path, name: str, at: float = 0.5) -> None:
    """Invert one byte in the middle (``at``) of a member's stored data, in place."""
    off, size = member_data_offset(bundle, name)
    pos = off + int(size * at)
    data = bytearray(bundle.read_bytes())
    data[pos] ^= 0xFF
    bundle.write_bytes(bytes(data))
