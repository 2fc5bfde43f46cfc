"""``tilegen pack``, ``tilegen unpack`` and ``tilegen push``: flight bundles for the drone (docs/bundle.md)."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from tilegen.bundle import pack as do_pack
from tilegen.bundle import parse_size
from tilegen.bundle import unpack as do_unpack
from tilegen.cli.app import app
from tilegen.push import push as do_push
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError
from wildnav.features.pyramid import parse_altitude_range


def _bar(desc: str, unit: str):  # type: ignore[no-untyped-def]
    from tqdm import tqdm

    disable = not sys.stderr.isatty()
    return lambda xs: tqdm(xs, desc=desc, unit=unit, disable=disable, leave=False)


ALTITUDE_HELP = ("Heights above ground (m) of the mission, LOW-HIGH or one value: pack only the feature pyramid "
                 "levels its photos are matched on (default: every level of the map).")
CAMERA_HELP = "Camera preset of the mission, with --altitude (default mavic3; h20t, phantom4, ...)."
MODELS_HELP = ("ONNX models for the drone's ONNX Runtime (no torch there): auto packs them when they can be had "
               "(exported first when missing: needs the onnx extra; else a warning), onnx requires them, none packs "
               "none.")
ONNX_DIR_HELP = ("Folder of the exported ONNX models to pack (default: $WILDNAV_ONNX_DIR, else onnx/ in the user "
                 "model cache); models missing there are exported into it.")


def _flights(altitude: str | None, camera: str | None) -> tuple[tuple[float, float], str | None] | None:

    if altitude is None:
        if camera is not None:
            raise InvalidInputError("--camera needs --altitude (the levels are picked for both)")
        return None
    return parse_altitude_range(altitude), camera


@app.command()
@cli_errors
def pack(
    map_dir: Path = typer.Argument(..., help="Map folder to pack, e.g. maps/NAME."),
    out: Path = typer.Option(..., "--out", "-o", help="Bundle file to write, e.g. NAME.wnav (written atomically)."),
    extractor: list[str] = typer.Option([], "--extractor", "-e", help="Feature configuration(s) whose caches and "
                                        "index to pack (repeatable; default aliked, or the map's only one)."),
    tiles: str = typer.Option("none", "--tiles", help="Tile imagery to include: none (flight only), preview (small "
                              "JPEGs for plots and match pictures) or full (the GeoTIFFs)."),
    max_size: str | None = typer.Option(None, "--max-size", help="Refuse, before writing anything, a bundle larger "
                                        "than this (e.g. 2GB, 500MB, 1.5GiB)."),
    load_check: bool = typer.Option(True, "--load-check/--no-load-check", help="Time how long `wildnav run` takes "
                                    "to load the bundle (loads the extractor once)."),
    altitude: str | None = typer.Option(None, "--altitude", help=ALTITUDE_HELP),
    camera: str | None = typer.Option(None, "--camera", help=CAMERA_HELP),
    models: str = typer.Option("auto", "--models", help=MODELS_HELP),
    onnx_dir: Path | None = typer.Option(None, "--onnx-dir", help=ONNX_DIR_HELP),
) -> None:
    """Pack what flight needs (manifest, caches, index, ONNX models; imagery as asked) into one checksummed,
    deterministic file."""

    limit = parse_size(max_size) if max_size else None
    report = do_pack(map_dir, out, extractors=extractor, tiles=tiles, max_size=limit, measure=load_check,
                     flights=_flights(altitude, camera), progress=_bar("pack", "member"), models=models,
                     onnx_dir=onnx_dir)
    for line in report.lines():
        typer.echo(line)


@app.command()
@cli_errors
def unpack(
    bundle: Path = typer.Argument(..., help="Bundle file (NAME.wnav)."),
    out: Path = typer.Option(..., "--out", "-o", help="New folder to create; it appears complete or not at all."),
) -> None:
    """Extract a bundle into a new folder, checking every member's sha256; a damaged member is named and refused."""

    path = do_unpack(bundle, out, progress=_bar("unpack", "member"))
    typer.echo(f"{path}: unpacked and verified")


@app.command()
@cli_errors
def push(
    source: Path = typer.Argument(..., help="Map folder (maps/NAME) or bundle file (NAME.wnav) to send."),
    dest: str = typer.Argument(..., help="Map folder on the drone: a local or mounted path (an SD card), or "
                               "[user@]host:path over ssh (the system's rsync and ssh)."),
    extractor: list[str] = typer.Option([], "--extractor", "-e", help="As for pack (from a map folder)."),
    tiles: str = typer.Option("none", "--tiles", help="As for pack: none, preview or full."),
    ssh: str = typer.Option("ssh", "--ssh", help="ssh command for rsync over ssh, e.g. 'ssh -p 2222 -i key'."),
    altitude: str | None = typer.Option(None, "--altitude", help="As for pack (from a map folder): " + ALTITUDE_HELP),
    camera: str | None = typer.Option(None, "--camera", help=CAMERA_HELP),
    models: str = typer.Option("auto", "--models", help="As for pack (from a map folder): " + MODELS_HELP),
    onnx_dir: Path | None = typer.Option(None, "--onnx-dir", help=ONNX_DIR_HELP),
) -> None:
    """Send a map's flight bundle to the drone: resumable, only changed members travel, verified before the swap.

    The old map on the drone stays usable if the push is cut; running the same push again resumes it.
    """

    r = do_push(source, dest, extractors=extractor, tiles=tiles, ssh=ssh, progress=_bar("push", "member"),
                flights=_flights(altitude, camera), models=models, onnx_dir=onnx_dir)
    typer.echo(f"{r.dest}: {r.members} members verified; sent {r.sent} ({r.sent_bytes / 1e6:.1f} MB), "
               f"{r.reused} unchanged, {r.resumed} resumed")
