"""Extractors by configuration name: built from the registry (:mod:`wildnav.features.registry`), loaded once per
process and device."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError
from wildnav.features.aliked import AlikedExtractor
from wildnav.features.aliked_onnx import OnnxAlikedExtractor
from wildnav.features.disk import DiskExtractor
from wildnav.features.disk_onnx import OnnxDiskExtractor
from wildnav.features.extractor import MODEL_LOCK, Extractor, configure_threads, resolve_device
from wildnav.features.onnx_models import default_onnx_dir, providers_for
from wildnav.features.registry import resolve_conf
from wildnav.features.runtime import require_torch, resolve_runtime, torch_installed
from wildnav.features.sift import SiftExtractor
from wildnav.features.weights import find_weights, weights_key_for

log = logging.getLogger(__name__)

_EXTRACTORS: dict[tuple[str, str, str, str], Extractor] = {}


def _build(name: str, conf: dict[str, Any], device: str, weights: str | Path | None) -> Extractor:
    model = conf["model"]
    if model == "aliked":
        return AlikedExtractor(name, conf, device, weights)
    if model == "disk":
        return DiskExtractor(name, conf, device, weights)
    if model == "superpoint":
        from wildnav.features.superpoint import SuperPointExtractor  # lazy: imports torch at module level

        return SuperPointExtractor(name, conf, device, weights)
    return SiftExtractor(name, conf, device, weights)


def _weights_key(conf: dict[str, Any], weights: str | Path | None) -> str:
    """The weight file a configuration would load now (explicit, env variable, user cache, bundled)."""
    key = weights_key_for(conf)
    path = find_weights(key, weights) if key else (Path(weights) if weights else None)
    return str(path.expanduser().resolve()) if path is not None else ""


def get_extractor(
    name: str = "aliked",
    device: str = "cpu",
    weights: str | Path | None = None,
    *,
    overrides: dict[str, Any] | None = None,
    threads: int | None = None,
    runtime: str = "torch",
    onnx_dir: str | Path | None = None,
) -> Extractor:
    """The extractor of configuration ``name`` on ``device``, loaded once per process.

    ``weights`` replaces the default weight file; ``overrides`` changes configuration keys (unknown keys are
    an error; the cache folder stays ``name`` but the configuration hash changes); ``threads`` (or
    ``$WILDNAV_NUM_THREADS``) sets the CPU thread count. ``runtime``: ``torch``, ``onnx`` (the models exported by
    ``wildnav models export`` into ``onnx_dir``, default :func:`~wildnav.features.onnx_models.default_onnx_dir`,
    run by ONNX Runtime: neither torch nor kornia is imported) or ``auto``
    (:func:`~wildnav.features.runtime.resolve_runtime`).
    """
    conf = resolve_conf(name, overrides)
    rt = resolve_runtime(runtime, name, conf, onnx_dir)
    if rt in ("onnx", "openvino"):
        if weights is not None:
            raise InvalidInputError(f"--weights replaces a torch weight file; the {rt} runtime reads exported models")
        return _onnx_extractor(name, conf, device, configure_threads(threads, torch_threads=False), onnx_dir, rt)
    require_torch(name, conf, runtime, onnx_dir)
    configure_threads(threads, torch_threads=torch_installed())
    dev = resolve_device(device)
    key = (name, dev, _weights_key(conf, weights), json.dumps(conf, sort_keys=True))
    with MODEL_LOCK:
        ext = _EXTRACTORS.get(key)
        if ext is None:
            ext = _build(name, conf, dev, weights)
            _EXTRACTORS[key] = ext
            log.info("loaded %r", ext)
        return ext


def _onnx_extractor(name: str, conf: dict[str, Any], device: str, threads: int | None,
                    onnx_dir: str | Path | None, backend: str = "onnx") -> Extractor:
    folder = Path(onnx_dir).expanduser() if onnx_dir else default_onnx_dir()
    dev = providers_for(device)[1] if backend == "onnx" else (device or "cpu").lower()
    key = (name, f"{backend}:{dev}", f"{folder.resolve()}:{threads}", json.dumps(conf, sort_keys=True))
    with MODEL_LOCK:
        ext = _EXTRACTORS.get(key)
        if ext is None:
            cls = OnnxDiskExtractor if conf["model"] == "disk" else OnnxAlikedExtractor
            ext = cls(name, conf, dev, folder, threads, backend=backend)
            _EXTRACTORS[key] = ext
            log.info("loaded %r (%s, %s)", ext, "ONNX Runtime" if backend == "onnx" else "OpenVINO", folder)
        return ext


def clear_extractor_cache() -> None:
    """Forget every loaded model (tests)."""
    with MODEL_LOCK:
        _EXTRACTORS.clear()
