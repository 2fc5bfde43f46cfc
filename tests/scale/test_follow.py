"""Folder-follow mode: a photo written (slowly) while following is yielded once complete."""

from __future__ import annotations

import io
import threading
import time

import numpy as np
from PIL import Image

from tests.scale.scalekit import write_in_two_halves
from wildnav.follow import _candidates, follow_folder, has_end_marker


def _jpeg_bytes() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)).save(buf, "JPEG")
    return buf.getvalue()


def test_photo_written_while_following_is_yielded_complete(tmp_path):
    data = _jpeg_bytes()
    (tmp_path / "a_existing.jpg").write_bytes(data)
    (tmp_path / "notes.txt").write_text("not a photo")

    def camera():
        time.sleep(0.4)
        write_in_two_halves(tmp_path / "b_new.jpg", data, 0.6)

    writer = threading.Thread(target=camera)
    writer.start()
    got = []
    start = time.monotonic()
    for path in follow_folder(tmp_path, idle_timeout_s=1.5, poll_s=0.05, settle_s=0.2):
        assert has_end_marker(path) and path.stat().st_size == len(data)
        got.append((path.name, time.monotonic() - start))
    writer.join()
    assert [g[0] for g in got] == ["a_existing.jpg", "b_new.jpg"]
    assert got[1][1] >= 1.0  # not before the second half was written


def test_truncated_jpeg_is_not_complete(tmp_path):
    data = _jpeg_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[:-10])
    (tmp_path / "ok.jpg").write_bytes(data + b"\x00\x00")
    assert not has_end_marker(tmp_path / "cut.jpg")
    assert has_end_marker(tmp_path / "ok.jpg")
    stop = threading.Event()
    names = []
    for p in follow_folder(tmp_path, idle_timeout_s=0.6, poll_s=0.05, settle_s=0.1, stop=stop):
        names.append(p.name)
    assert names == ["ok.jpg"]


def test_a_poll_lists_only_the_photos_not_yet_seen(tmp_path):
    for name in ("b.JPG", "a.jpg", "c.png", ".hidden.jpg", "d.part.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "dir.jpg").mkdir()  # a folder named like a photo is not one
    assert [p.name for p in _candidates(tmp_path)] == ["a.jpg", "b.JPG", "c.png"]
    assert _candidates(tmp_path, {"a.jpg", "c.png"}) == [tmp_path / "b.JPG"]
