"""Fixtures for the MAVLink tests: three simulated photos and a short video of a hover.

The map is the session's shared ``small_world_map`` (tests/conftest.py: the 960x720 px world at 0.5 m/px that
tests/scale also uses, 320x240 tiles, SIFT caches, built by ``tilegen build``); photos come from ``wildnav
simulate`` over ``small_world`` (320 px wide, 80 m, no tilt so that an ATTITUDE of zero is the truth); the video
repeats one simulated frame (a hover) for 5 s at 8 fps with cv2.VideoWriter.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

pytest.importorskip("pymavlink")

from tests.mavlink.mavkit import VIDEO_FPS, VIDEO_S


@pytest.fixture(scope="session", autouse=True)
def _two_threads():
    from wildnav.features import configure_threads

    configure_threads(2)


@pytest.fixture(scope="session")
def mav_flight(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], dict[str, dict]]:
    """Three simulated photos (DJI XMP, capture times 3 s apart) and their truth rows by file name."""
    from wildnav.simulate import TRUTH_NAME, simulate_flight

    out = tmp_path_factory.mktemp("mav_shots")
    shots = simulate_flight(small_world, out, count=3, altitude_m=80.0, width=320, seed=1, tilt_noise_deg=0.0,
                            heading_noise_deg=0.0)
    truth = {r["filename"]: r for r in csv.DictReader((out / TRUTH_NAME).open())}
    return [Path(s.path) for s in shots], truth


@pytest.fixture(scope="session")
def hover_video(mav_flight, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A 5 s video at 8 fps of the first simulated photo (no metadata: a live camera), and its truth row."""
    import cv2

    photos, truth = mav_flight
    bgr = cv2.imread(str(photos[0]))
    path = tmp_path_factory.mktemp("mav_video") / "hover.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), VIDEO_FPS, (bgr.shape[1], bgr.shape[0]))
    assert writer.isOpened()
    for _ in range(int(VIDEO_S * VIDEO_FPS)):
        writer.write(bgr)
    writer.release()
    return path, truth[photos[0].name]
