"""`wildnav run` and `wildnav --help` start light: the CLI imports no renderer, map builder, GDAL or torch."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("wildnav.simulate", "wildnav.world", "tilegen.build", "rasterio", "torch", "kornia", "matplotlib", "scipy")


def test_cli_import_leaves_the_heavy_modules_out():
    code = ("import json, sys\nimport wildnav.cli\nfrom wildnav.localize import build_localizer\n"
            f"print(json.dumps(sorted(m for m in sys.modules if m.startswith({HEAVY!r}))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_help_still_lists_every_command():
    cmd = [sys.executable, "-c", "from wildnav.cli import main; main()", "--help"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for command in ("run", "simulate", "demo", "forecast", "models", "plan", "mavlink-check", "version"):
        assert command in out.stdout
