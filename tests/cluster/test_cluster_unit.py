"""tilegen.cluster pieces that need no running cluster."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tilegen.cluster import _can_see, semaphore_name, validate_scheduler
from wildnav.errors import InvalidInputError


def test_validate_scheduler() -> None:
    assert validate_scheduler("local") == "local"
    assert validate_scheduler("tcp://10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    assert validate_scheduler(" tls://head:8786 ") == "tls://head:8786"
    assert validate_scheduler("head:8786") == "tcp://head:8786"
    for bad in ("", "lokal", ":8786"):
        with pytest.raises(InvalidInputError, match="--scheduler"):
            validate_scheduler(bad)


def test_semaphore_name_is_per_host_and_limit() -> None:
    assert semaphore_name("tiles.example.org", 2) == "tilegen-http-tiles.example.org-2"
    assert semaphore_name("a", 1) != semaphore_name("a", 2)


def test_can_see(tmp_path) -> None:
    probe = tmp_path / "probe"
    probe.write_text("token", encoding="utf-8")
    assert _can_see(str(probe), "token")
    assert not _can_see(str(probe), "other")
    assert not _can_see(str(tmp_path / "absent"), "token")


def test_dask_is_not_a_core_import() -> None:
    """Importing tilegen, its build and its CLI (and even tilegen.cluster) never imports dask."""
    code = (
        "import sys, importlib\n"
        "for m in ('tilegen', 'tilegen.cluster', 'tilegen.build', 'tilegen.cli'):\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except ModuleNotFoundError as e:\n"
        "        if e.name != m: raise\n"
        "bad = sorted(m for m in sys.modules if m == 'dask' or m.startswith(('dask.', 'distributed')))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
