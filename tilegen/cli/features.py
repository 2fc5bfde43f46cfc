"""``tilegen features``: add (or repair) one extractor's feature caches in an existing map folder."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from tilegen.cli.app import app
from tilegen.cli.index import build_map_index
from wildnav.clikit import cli_errors
from wildnav.errors import ImageReadError
from wildnav.features import get_extractor
from wildnav.features.density import keypoint_density_png
from wildnav.features.mapjob import compute_map_features
from wildnav.features.pyramid import map_levels
from wildnav.index import index_paths
from wildnav.mapformat import load_map


@app.command()
@cli_errors
def features(
    map_dir: Path = typer.Option(..., "--map", "-m", help="Map folder, e.g. maps/NAME."),
    extractor: str = typer.Option("aliked", "--extractor", "-e", help="Extractor configuration: aliked, disk, "
                                  "superpoint or sift (`wildnav models list` shows the weights)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute every cache, also valid ones and ones made "
                                   "with another configuration, weights or tile version."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda (falls back to cpu with a warning)."),
    weights: Path | None = typer.Option(None, "--weights", help="Weight file (SuperPoint, or a custom checkpoint)."),
    threads: int | None = typer.Option(None, "--threads", help="CPU threads for torch/OpenCV "
                                       "(default: $WILDNAV_NUM_THREADS or torch's default)."),
    density: Path | None = typer.Option(None, "--density", help="Also write a keypoint-density overview PNG here."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar (tiles/s)."),
) -> None:
    """Compute EXTRACTOR's keypoint/descriptor caches for every tile of a map (resumable), with the pyramid
    levels (e.g. aliked-400, aliked-native) the flights the map was built for need (docs/features.md).

    Valid caches are kept; missing or corrupt ones are computed. Caches stored at a higher descriptor precision
    than the configuration's (float16 caches of an int8 configuration) are converted without re-extraction (and
    the tile index, where the map has one, rebuilt).
    Caches made with another configuration are refused unless --overwrite. An unreadable tile is reported and
    skipped; the rest is still cached (exit 1).
    """

    folder, manifest = load_map(map_dir)
    failed: dict[str, str] = {}
    for level in map_levels(manifest, extractor) if weights is None else [extractor]:  # + the pyramid levels
        ext = get_extractor(level, device=device, weights=weights, threads=threads)
        report = compute_map_features(folder, manifest, ext, overwrite=overwrite,
                                      progress=progress and sys.stderr.isatty())  # fmt: skip
        failed.update(report.failed)
        summary = manifest.features.get(ext.name, {})
        typer.echo(
            f"{ext.name}: {len(report.computed)} tile(s) computed ({report.tiles_per_second:.2f} tiles/s), "
            f"{len(report.kept)} kept, {len(report.converted)} converted to {ext.conf['descriptor_dtype']}, "
            f"{len(report.corrupt_recomputed)} corrupt recomputed, {len(report.failed)} failed; "
            f"keypoints per tile min/mean/max {summary.get('keypoints_min', 0)}/"
            f"{summary.get('keypoints_mean', 0)}/{summary.get('keypoints_max', 0)} -> {folder.features_dir(ext.name)}"
        )
        if report.converted and index_paths(folder, ext.name)[0].is_file():  # its index described the old caches
            typer.echo(f"{ext.name} index: {build_map_index(folder.root, ext.name, progress=False)}")
    ext = get_extractor(extractor, device=device, weights=weights, threads=threads)
    if density is not None:

        typer.echo(f"density overview: {keypoint_density_png(folder, manifest, ext.name, density)}")
    if failed:
        first, why = next(iter(failed.items()))
        raise ImageReadError(f"{len(failed)} tile(s) could not be read and were skipped (first: {first}: {why})")
