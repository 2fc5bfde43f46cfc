"""A damaged photo never gives a wrong fix: 60 copies of a photo with real DJI metadata, damaged in their first
64 KB (byte flips, cuts, truncations, a broken XMP packet; tests/localize/photo_damage.py), through
``localize_file`` as ``wildnav run`` calls it."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from tests.localize.conftest import FLIGHT_CAM
from tests.localize.localize_synth import GSD, Raster, render_view, truth_lonlat, write_dji_jpeg
from tests.localize.photo_damage import HEAD, damage, scan_start
from wildnav.camera import CameraPose
from wildnav.errors import CorruptImageError
from wildnav.geo import distance_m
from wildnav.localize.result import CORRUPT_IMAGE, UNREADABLE_IMAGE
from wildnav.photos import load_photo

COPIES = 60
WRONG_M = 50.0


@pytest.fixture(scope="module")
def photo(tmp_path_factory, raster: Raster) -> tuple[Path, tuple[float, float]]:
    """One photo over the map with EXIF and DJI XMP (attitude, altitude), larger than the damaged first 64 KB."""
    e, n = raster.xy(0.30, 0.50)
    pose = CameraPose(e, n, 100.0, 30.0, -88.0, 1.0)
    path = write_dji_jpeg(tmp_path_factory.mktemp("corrupt") / "DJI_0001.JPG", render_view(raster, FLIGHT_CAM, pose),
                          FLIGHT_CAM, pose, when="2024:05:01 10:00:00")  # fmt: skip
    assert path.stat().st_size > HEAD
    return path, truth_lonlat(raster, pose)


def test_damaged_copies_never_give_a_wrong_fix(sift_localizer, photo, tmp_path: Path):
    path, (lon, lat) = photo
    original = path.read_bytes()
    scan = scan_start(original)
    good = sift_localizer.localize_file(path)
    assert good.is_fix and distance_m(good.longitude, good.latitude, lon, lat) <= 2 * GSD, good
    statuses: Counter[str] = Counter()
    for seed in range(COPIES):
        bad = damage(original, seed)
        copy = tmp_path / f"c{seed:02d}.jpg"
        copy.write_bytes(bad.data)
        r = sift_localizer.localize_file(copy)  # never raises
        statuses[r.status] += 1
        assert r.filename == copy.name and (r.is_fix or r.status.startswith("no_fix:")), r
        if r.is_fix:
            error = distance_m(r.longitude, r.latitude, lon, lat)
            assert error <= WRONG_M, f"{bad.kind} copy {seed} fixed {error:.1f} m off ({r.inliers} inliers)"
        if bad.kind in ("cut", "truncate", "xmp+cut") and bad.first_at > scan + 16:  # JPEG data lost
            assert r.status == CORRUPT_IMAGE and "corrupt image" in r.message and copy.name in r.message, (seed, r)
        if bad.kind == "xmp":  # pixels intact, metadata lost: localized without it
            assert r.status != CORRUPT_IMAGE, (seed, r)
    assert sum(statuses.values()) == COPIES
    assert statuses[CORRUPT_IMAGE] >= COPIES // 2, statuses
    assert set(statuses) <= {"fix", CORRUPT_IMAGE, UNREADABLE_IMAGE} | {s for s in statuses if s.startswith("no_fix:")}


def test_corrupt_jpeg_data_is_reported_by_libjpeg(photo, tmp_path: Path):
    path, _ = photo
    data = path.read_bytes()
    rgb, meta = load_photo(path)  # the intact photo decodes
    assert rgb.shape == (meta.height, meta.width, 3)
    scan = scan_start(data)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: scan + 4000] + data[scan + 4100 :])  # 100 bytes of the scan gone
    with pytest.raises(CorruptImageError, match="libjpeg: Corrupt JPEG data"):
        load_photo(cut)
    with pytest.raises(CorruptImageError):
        load_photo(cut, min_long_side=190)  # the reduced (DCT-scaled) decode reports it too
    short = tmp_path / "short.jpg"
    short.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptImageError):
        load_photo(short)
