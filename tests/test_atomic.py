"""Atomic writes leave either the old file or the new one, never a half-written file."""

import pytest

from wildnav.atomic import atomic_open, is_partial, write_json_atomic, write_text_atomic


def test_write_replaces_atomically(tmp_path):
    p = tmp_path / "a" / "x.json"
    write_json_atomic(p, {"k": 1})
    write_json_atomic(p, {"k": 2})
    assert p.read_text().strip().endswith("}") and '"k": 2' in p.read_text()
    assert [f.name for f in p.parent.iterdir()] == ["x.json"]


def test_failed_write_keeps_old_content_and_leaves_no_temp(tmp_path):
    p = tmp_path / "x.txt"
    write_text_atomic(p, "old")
    with pytest.raises(RuntimeError), atomic_open(p, "w") as fh:
        fh.write("half")
        raise RuntimeError("disk full")
    assert p.read_text() == "old"
    assert [f.name for f in tmp_path.iterdir()] == ["x.txt"]


def test_partial_names_are_recognised(tmp_path):
    assert is_partial(tmp_path / ".r0000_c0000.abc.part.tif")
    assert not is_partial(tmp_path / "r0000_c0000.tif")
