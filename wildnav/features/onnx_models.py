"""ONNX Runtime models: where the exported files are, their metadata, and loading them into sessions."""

from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError, WeightsError
from wildnav.features.weights import user_model_dir

log = logging.getLogger(__name__)

OPSET = 19
EXPORT_FORMAT = 2  # bump when the exported graphs change (an export of another format is redone); 2: the
# feature map leaves the network as (H, W, C), normalised by the head
ALIKED_VARIANTS = ("aliked-n16", "aliked-n16rot", "aliked-n32", "aliked-t16")
LIGHTGLUE_WEIGHTS = "aliked_lightglue"
LIGHTGLUE_LAYERS = 9
LIGHTGLUE_FILES = ("encode", *(f"layer{i}" for i in range(LIGHTGLUE_LAYERS)),
                   *(f"assign{i}" for i in range(LIGHTGLUE_LAYERS)))
ONNX_DIR_ENV = "WILDNAV_ONNX_DIR"


def default_onnx_dir() -> Path:
    """Where ``wildnav models export`` writes and the ONNX runtime reads: ``$WILDNAV_ONNX_DIR`` or
    ``<user model cache>/onnx``."""
    if env := os.environ.get(ONNX_DIR_ENV):
        return Path(env).expanduser()
    return user_model_dir() / "onnx"


def exported_files(folder: str | Path, key: str) -> list[Path]:
    """The ``.onnx`` files an export of weight ``key`` consists of."""
    folder = Path(folder)
    if key == LIGHTGLUE_WEIGHTS:
        return [folder / key / f"{name}.onnx" for name in LIGHTGLUE_FILES]
    return [folder / f"{key}.onnx", folder / f"{key}-sddh.onnx"]


def read_meta(path: str | Path) -> dict[str, Any]:
    """The ``.json`` beside an exported ``.onnx`` file (a WeightsError when missing or unreadable)."""
    meta_path = Path(path).with_suffix(".json")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise WeightsError(f"ONNX model {path}: cannot read its metadata {meta_path.name} ({exc.__class__.__name__}); "
                           "export it again with `wildnav models export`") from None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        raise WeightsError(f"ONNX model {path}: metadata of another format; export it again with "
                           "`wildnav models export`")
    return meta


def check_source(path: Path, meta: dict[str, Any], expected_sha256: str | None) -> None:
    """A WeightsError when the export's recorded source sha256 is not ``expected_sha256`` (when given)."""
    got = meta.get("source_sha256")
    if expected_sha256 and got != expected_sha256:
        raise WeightsError(f"ONNX model {path} was exported from weights with sha256 {str(got)[:12]}, not "
                           f"{expected_sha256[:12]}; export it again with `wildnav models export`")


def providers_for(device: str) -> tuple[list[str], str]:
    """ONNX Runtime execution providers for ``device`` (``cpu``, ``cuda[:N]``) and the device actually used: CUDA
    falls back to the CPU with a warning when this onnxruntime build has no CUDA provider."""
    import onnxruntime as ort

    device = (device or "cpu").lower()
    if device == "cpu":
        return ["CPUExecutionProvider"], "cpu"
    if not device.startswith("cuda"):
        raise InvalidInputError(f"device must be cpu or cuda, got {device!r}")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        log.warning("CUDA was requested but this onnxruntime build has no CUDAExecutionProvider; using the CPU")
        return ["CPUExecutionProvider"], "cpu"
    return ["CUDAExecutionProvider", "CPUExecutionProvider"], device


_SESSIONS: dict[tuple[str, str, int], Any] = {}
_SESSION_LOCK = threading.Lock()


def session(path: str | Path, device: str = "cpu", threads: int | None = None) -> Any:
    """An ``onnxruntime.InferenceSession`` of ``path`` (loaded once per process, device and thread count); a missing
    or unreadable file is a one-line :class:`WeightsError`."""
    import onnxruntime as ort

    path = Path(path)
    providers, used = providers_for(device)
    n = int(threads or 0)
    key = (str(path.resolve()), used, n)
    with _SESSION_LOCK:
        if key in _SESSIONS:
            return _SESSIONS[key]
        if not path.is_file():
            raise WeightsError(f"ONNX model {path} not found: export it with `wildnav models export --out "
                               f"{_export_root(path)}`")
        so = ort.SessionOptions()
        so.intra_op_num_threads = n
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        # no spin-waiting between runs: numpy (keypoint detection, LightGlue's decisions) and the other stages
        # share these cores with the pool's threads (bench/RESULTS.md "runtime")
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options: list[dict[str, Any]] | None = None
        if used.startswith("cuda"):
            options = [{"device_id": int(used.partition(":")[2] or 0)}, {}]
        try:
            sess = ort.InferenceSession(str(path), so, providers=providers, provider_options=options)
        except Exception as exc:  # InvalidProtobuf, Fail, ...: a truncated or corrupt file
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
            raise WeightsError(f"ONNX model {path} cannot be loaded ({first[:160]}); export it again with "
                               "`wildnav models export`") from None
        _SESSIONS[key] = sess
        return sess


def _export_root(path: Path) -> Path:
    return path.parent.parent if path.parent.name == LIGHTGLUE_WEIGHTS else path.parent


def clear_sessions() -> None:
    """Forget every loaded session (tests)."""
    with _SESSION_LOCK:
        _SESSIONS.clear()
