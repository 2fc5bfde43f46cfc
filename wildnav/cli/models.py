"""``wildnav models list|path|fetch|export``: where the feature models' weight files are, fetching them, and their
ONNX export."""

from __future__ import annotations

from pathlib import Path

import typer

from wildnav.cli.app import app
from wildnav.clikit import cli_errors
from wildnav.errors import InvalidInputError
from wildnav.features.onnx_models import default_onnx_dir
from wildnav.features.weights import WEIGHTS, fetch_weights, find_weights, require_weights, user_model_dir

models_app = typer.Typer(help="Feature-model weight files: list, locate, fetch, export to ONNX.", no_args_is_help=True)
app.add_typer(models_app, name="models")

ALIASES = {"aliked": "aliked-n16", "disk": "disk-depth"}


def _key(name: str) -> str:

    key = ALIASES.get(name, name)
    if key not in WEIGHTS:
        raise InvalidInputError(f"unknown model {name!r}; known: {', '.join(WEIGHTS)}")
    return key


@models_app.command("list")
@cli_errors
def list_models() -> None:
    """List every weight file wildnav knows, where it was found, and its licence."""

    for key, spec in WEIGHTS.items():
        path = find_weights(key)
        where = str(path) if path is not None and path.is_file() else "MISSING"
        typer.echo(f"{key:22s} {where}\n{'':22s} source: {spec.source}; licence: {spec.licence}")
    typer.echo(f"user model cache: {user_model_dir()}")


@models_app.command("path")
@cli_errors
def path(name: str = typer.Argument(..., help="Model key, e.g. aliked-n16, disk-depth, superpoint.")) -> None:
    """Print the path of a model's weight file (exit 1 with instructions when it is missing)."""

    typer.echo(str(require_weights(_key(name))))


@models_app.command("fetch")
@cli_errors
def fetch(
    name: str = typer.Argument(..., help="superpoint, superpoint_lightglue (downloads) or a bundled model."),
) -> None:
    """Download a model's weights into the user cache and verify their sha256 (bundled ones: print the path).

    SuperPoint's official weights are licensed for NON-COMMERCIAL use only (Magic Leap); by fetching them you
    accept that licence. wildnav's default extractor, ALIKED, has no such restriction.
    """

    key = _key(name)
    if "non-commercial" in WEIGHTS[key].licence:
        typer.echo(f"note: {WEIGHTS[key].filename} is licensed {WEIGHTS[key].licence}", err=True)
    typer.echo(str(fetch_weights(key)))


@models_app.command("export")
@cli_errors
def export(
    out: Path | None = typer.Option(None, "--out", help="Folder for the .onnx files and their .json (default: "
                                    "$WILDNAV_ONNX_DIR or the user model cache's onnx/; `wildnav run --runtime onnx` "
                                    "reads it)."),
    variant: list[str] = typer.Option(["aliked-n16"], "--variant", help="Extractor(s) to export, each with the "
                                      "LightGlue of its features: ALIKED variants (aliked-n16, ...) or disk-depth "
                                      "(aliases: aliked, disk)."),
    force: bool = typer.Option(False, "--force", help="Export again even when the files are up to date."),
) -> None:
    """Export ALIKED or DISK and its LightGlue to ONNX (opset 19) for the ONNX Runtime path (needs torch, kornia,
    onnx, onnxscript). Each .onnx gets a .json with its opset, dynamic axes and the source weights' sha256; an export
    whose recorded sha256 differs from the weights found now is redone, one that matches is kept."""
    from wildnav.features.onnx_export import describe, export_models  # lazy: imports torch and kornia

    variants = tuple(ALIASES.get(v, v) for v in variant)
    reports = export_models(out if out is not None else default_onnx_dir(), variants=variants, force=force)
    typer.echo(describe(reports))
