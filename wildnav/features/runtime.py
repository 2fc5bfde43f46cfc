"""Which runtime runs the learned models of a flight: torch (kornia), ONNX Runtime or OpenVINO (both on the
exported models, :mod:`wildnav.features.onnx_models`), by name or ``auto``."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError, WeightsError
from wildnav.features.onnx_models import conf_model_keys, default_onnx_dir, exported_files, read_meta

RUNTIMES = ("auto", "torch", "onnx", "openvino")
#: ``wildnav run``'s default (bench/RESULTS.md "runtime": ONNX Runtime is the faster on 2 CPU cores, same fixes)
DEFAULT_RUNTIME = "auto"


def onnxruntime_installed() -> bool:
    """Whether ``import onnxruntime`` would work (checked without importing it)."""
    return importlib.util.find_spec("onnxruntime") is not None


def openvino_installed() -> bool:
    """Whether ``import openvino`` would work (checked without importing it)."""
    return importlib.util.find_spec("openvino") is not None


def torch_installed() -> bool:
    """Whether torch and kornia are installed (checked without importing them): ``pip install wildnav[flight]``
    has neither."""
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "kornia"))


def require_torch(name: str, conf: dict[str, Any], runtime: str, onnx_dir: str | Path | None = None) -> None:
    """A one-line :class:`InvalidInputError` when configuration ``name`` would run on torch and torch is not
    installed, saying why ONNX Runtime was not used and what to do. SIFT needs no torch."""
    if conf.get("model") == "sift" or torch_installed():
        return
    if runtime == "torch":  # map building, or --runtime torch
        raise InvalidInputError(f"configuration {name} needs torch and kornia, which are not installed: pip install "
                                "'wildnav[full]' (building maps needs them; a drone flies a bundle packed with its "
                                "ONNX models instead: tilegen pack)")
    if not onnx_supported(conf):
        why = f"configuration {name} has no ONNX models"
    elif not onnxruntime_installed():
        why = "onnxruntime is not installed either"
    else:
        folder = Path(onnx_dir).expanduser() if onnx_dir else default_onnx_dir()
        why = (f"no exported ONNX models of this wildnav's export format were found in the map or in {folder}: "
               "pack the bundle again with this version")
    raise InvalidInputError(f"configuration {name} needs torch and kornia, which are not installed ({why}): fly a "
                            "bundle packed with its ONNX models (tilegen pack), or pip install 'wildnav[full]'")


def onnx_supported(conf: dict[str, Any]) -> bool:
    """Whether a configuration has an ONNX path: ALIKED or DISK with its LightGlue, colour input
    (:func:`~wildnav.features.onnx_models.conf_model_keys`)."""
    return conf_model_keys(conf) is not None


def onnx_exported(conf: dict[str, Any], onnx_dir: str | Path | None = None) -> bool:
    """Whether every ``.onnx`` file the configuration needs is in ``onnx_dir`` with a readable ``.json`` of this
    export format (an export of an older format is not used by ``auto``)."""
    folder = Path(onnx_dir).expanduser() if onnx_dir else default_onnx_dir()
    keys = conf_model_keys(conf)
    if keys is None:
        return False
    files = [p for key in keys for p in exported_files(folder, key)]
    try:
        return all(p.is_file() and read_meta(p) for p in files)
    except WeightsError:
        return False


def resolve_runtime(runtime: str, name: str, conf: dict[str, Any], onnx_dir: str | Path | None = None) -> str:
    """``torch``, ``onnx`` or ``openvino`` for configuration ``name``: ``auto`` is onnx when onnxruntime is
    installed and the configuration's models are exported, else openvino when that is installed (and the models
    are exported), else torch; ``onnx`` or ``openvino`` for a configuration without ONNX models is an error."""
    if runtime not in RUNTIMES:
        raise InvalidInputError(f"--runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if runtime == "torch":
        return "torch"
    if not onnx_supported(conf):
        if runtime in ("onnx", "openvino"):
            raise InvalidInputError(f"--runtime {runtime}: configuration {name} has no ONNX models (ALIKED or "
                                    "DISK with LightGlue only); use --runtime torch or auto")
        return "torch"
    if runtime == "onnx":
        if not onnxruntime_installed():
            raise InvalidInputError("--runtime onnx needs onnxruntime: pip install 'wildnav[onnx]'")
        return "onnx"
    if runtime == "openvino":
        if not openvino_installed():
            raise InvalidInputError("--runtime openvino needs OpenVINO: pip install 'wildnav[openvino]'")
        return "openvino"
    if onnx_exported(conf, onnx_dir):
        if onnxruntime_installed():
            return "onnx"
        if openvino_installed():
            return "openvino"
    return "torch"
