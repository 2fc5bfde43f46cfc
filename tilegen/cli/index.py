"""``tilegen index``: build (or check) a map's global tile index over one extractor's feature caches."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from tilegen.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.features import get_extractor
from wildnav.features.cache import read_tile_features
from wildnav.index import IndexConfig, StaleIndexError, TileIndex, build_index, index_paths, set_threads
from wildnav.mapformat import load_map


def build_map_index(map_dir: Path, extractor: str, *, rebuild: bool = False, progress: bool = True,
                    max_per_tile: int | None = None, codec: str | None = None) -> str:
    """Build ``map_dir``'s ``extractor`` tile index unless an up-to-date one is there; return a one-line summary."""

    folder, manifest = load_map(map_dir)
    ext = get_extractor(extractor)
    cfg = IndexConfig(**{k: v for k, v in (("max_per_tile", max_per_tile), ("codec", codec)) if v is not None})
    if not rebuild:
        try:
            index = TileIndex.load(folder, manifest, ext.name, ext.config_hash, config=cfg)
            if index.meta.settings != cfg.build_settings():
                raise StaleIndexError(f"the saved index was built with {index.meta.settings}")
            return f"{index_paths(folder, ext.name)[0]}: up to date ({len(index)} tiles, {index.meta.total} vectors)"
        except StaleIndexError as exc:
            if progress:
                typer.echo(f"{exc}; rebuilding", err=True)

    def bar(tiles):  # type: ignore[no-untyped-def]
        from tqdm import tqdm

        return tqdm(tiles, desc="index", unit="tile", disable=not progress)

    t0 = time.perf_counter()
    meta = build_index(folder, manifest, ext.name, ext.config_hash,
                       loader=lambda tile: read_tile_features(folder, tile, ext), config=cfg, progress=bar)
    return (f"{index_paths(folder, ext.name)[0]}: {len(meta.tiles)} tiles, {meta.total} vectors, {meta.factory} "
            f"({time.perf_counter() - t0:.1f} s)")


@app.command("index")
@cli_errors
def index(
    map_dir: Path = typer.Option(..., "--map", "-m", help="Map folder, e.g. maps/NAME."),
    extractor: str = typer.Option("aliked", "--extractor", "-e", help="Feature configuration whose caches to index."),
    rebuild: bool = typer.Option(False, "--rebuild", help="Rebuild even when the saved index is up to date."),
    max_per_tile: int = typer.Option(1024, "--max-per-tile", help="Strongest descriptors of each tile indexed."),
    threads: int | None = typer.Option(None, "--threads", help="CPU threads for FAISS (default: all)."),
    codec: str = typer.Option(IndexConfig.codec, "--codec",
                              help="FAISS codec of the indexed descriptors after the inverted lists: SQ4 (4 bits a "
                                   "dimension), SQ6, SQ8 (twice SQ4's memory), PQ32, Flat."),
) -> None:
    """Build the global tile index (features/<conf>/index.faiss + index.json) that ranks tiles at flight time.

    The index is refused at flight time once a tile or cache changes; re-run this command then.
    """

    set_threads(threads)
    typer.echo(build_map_index(map_dir, extractor, rebuild=rebuild, max_per_tile=max_per_tile, codec=codec))
