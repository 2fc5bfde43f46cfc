"""ONNX Runtime models: where the exported files are, their metadata, and loading them into sessions."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

from wildnav.errors import InvalidInputError, WeightsError
from wildnav.features.weights import user_model_dir
from wildnav.mapformat import BundleFolder, MapFolder, sha256_file

log = logging.getLogger(__name__)

OPSET = 19
EXPORT_FORMAT = 4  # bump when the exported graphs change (an export of another format is redone); 2: the
# feature map leaves the network as (H, W, C), normalised by the head; 3: ALIKED's network returns its four branches
# and the head reads the feature map's rows from them (no full-resolution map: about a quarter of the memory);
# 4: LightGlue's attention in query chunks (the same outputs bit for bit, about a third of the memory)
#: export formats the runtime reads: format 3's graphs give the same outputs as 4's (with more memory), so a bundle
#: packed before 4 still flies; ``wildnav models export`` and ``tilegen pack`` export again what is not of 4
READ_FORMATS = (3, EXPORT_FORMAT)
ALIKED_VARIANTS = ("aliked-n16", "aliked-n16rot", "aliked-n32", "aliked-t16")
DISK_WEIGHTS = "disk-depth"  # DISK's U-Net: one file, ``disk-depth.onnx`` (wildnav.features.disk_onnx)
LIGHTGLUE_WEIGHTS = "aliked_lightglue"
#: LightGlue weights with an export (each in ``<key>/``), by the LightGlue feature type they match
LIGHTGLUE_KEYS = {"aliked": LIGHTGLUE_WEIGHTS, "disk": "disk_lightglue"}
#: the extractor weight keys ``wildnav models export`` takes, each exported with the LightGlue that matches it
EXTRACTOR_KEYS = (*ALIKED_VARIANTS, DISK_WEIGHTS)
LIGHTGLUE_LAYERS = 9
LIGHTGLUE_FILES = ("encode", *(f"layer{i}" for i in range(LIGHTGLUE_LAYERS)),
                   *(f"assign{i}" for i in range(LIGHTGLUE_LAYERS)))
ONNX_DIR_ENV = "WILDNAV_ONNX_DIR"
#: where a flight bundle (``tilegen pack``), an unpacked bundle or a map folder holds its exported models
MAP_MODELS_DIR = "models/onnx"


def default_onnx_dir() -> Path:
    """Where ``wildnav models export`` writes and the ONNX runtime reads: ``$WILDNAV_ONNX_DIR`` or
    ``<user model cache>/onnx``."""
    if env := os.environ.get(ONNX_DIR_ENV):
        return Path(env).expanduser()
    return user_model_dir() / "onnx"


def exported_files(folder: str | Path, key: str) -> list[Path]:
    """The ``.onnx`` files an export of weight ``key`` consists of."""
    return [Path(folder) / f"{stem}.onnx" for stem in _stems(key)]


def export_members(key: str) -> list[str]:
    """The files of weight ``key``'s export, relative to its ONNX folder: each ``.onnx`` and its ``.json``."""
    return [f"{stem}{ext}" for stem in _stems(key) for ext in (".onnx", ".json")]


def _stems(key: str) -> list[str]:
    if key in LIGHTGLUE_KEYS.values():
        return [f"{key}/{name}" for name in LIGHTGLUE_FILES]
    if key == DISK_WEIGHTS:
        return [key]
    return [key, f"{key}-sddh"]


def lightglue_key_for(extractor_key: str) -> str:
    """The LightGlue weight key that matches the features of extractor weight ``extractor_key``."""
    return LIGHTGLUE_KEYS["disk" if extractor_key == DISK_WEIGHTS else "aliked"]


def conf_model_keys(conf: dict[str, Any]) -> tuple[str, str] | None:
    """The exported models a configuration runs on (its extractor's weight key, its LightGlue's), or None when it
    has no ONNX path: ALIKED or DISK (``depth``) on colour images, matched by the LightGlue of its features."""
    model, matcher = conf.get("model"), conf.get("matcher", {})
    if model == "aliked" and conf.get("variant") in ALIKED_VARIANTS:
        key = str(conf["variant"])
    elif model == "disk" and conf.get("checkpoint") == "depth":
        key = DISK_WEIGHTS
    else:
        return None
    if conf.get("grayscale") or matcher.get("type") != "lightglue" or matcher.get("weights") != lightglue_key_for(key):
        return None
    return key, lightglue_key_for(key)


def map_onnx_dir(folder: MapFolder) -> Path | None:
    """The exported models a map carries in ``models/onnx/`` (``tilegen pack`` puts them into bundles), as a folder
    of files, or None.

    A map or unpacked bundle folder gives its own ``models/onnx``. A ``.wnav`` file read in place gives a copy of
    its models, extracted once (every member checked against the bundle's ``SHA256SUMS`` as it is read) into
    ``<user model cache>/onnx-bundles/<digest of their sha256s>``; later flights with the same models reuse it.
    """
    root = folder.root / MAP_MODELS_DIR
    if not folder.is_dir(root):
        return None
    if not isinstance(folder, BundleFolder):
        return root
    prefix = MAP_MODELS_DIR + "/"
    names = sorted(n for n in folder.names() if n.startswith(prefix) and not n.endswith("/"))
    digest = hashlib.sha256("".join(f"{folder.sums.get(n)}  {n}\n" for n in names).encode()).hexdigest()[:16]
    for base in (user_model_dir() / "onnx-bundles", Path(tempfile.gettempdir()) / f"wildnav-onnx-{os.getuid()}"):
        dest = base / digest
        if dest.is_dir() and all((dest / n[len(prefix):]).is_file() and (dest / n[len(prefix):]).stat().st_size
                                 == folder.file_stat(folder.root / n)[0] for n in names):  # fmt: skip
            return dest
        try:
            base.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{digest}.", suffix=".part", dir=base))
        except OSError:
            continue  # a read-only cache: the temporary folder next
        try:
            for n in names:
                folder.extract_member(n, tmp / n[len(prefix):])
            if dest.exists():  # a half-made copy from a crash, or another process won the race
                shutil.rmtree(dest, ignore_errors=True)
            tmp.rename(dest)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            if dest.is_dir():
                return dest
            continue
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        log.info("extracted the ONNX models of %s into %s", folder.root, dest)
        return dest
    raise WeightsError(f"cannot extract the ONNX models of bundle {folder.root}: no writable model cache "
                       f"(set $WILDNAV_MODEL_DIR, or unpack the bundle with tilegen unpack)")


def read_meta(path: str | Path) -> dict[str, Any]:
    """The ``.json`` beside an exported ``.onnx`` file (a WeightsError when missing or unreadable)."""
    meta_path = Path(path).with_suffix(".json")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise WeightsError(f"ONNX model {path}: cannot read its metadata {meta_path.name} ({exc.__class__.__name__}); "
                           "export it again with `wildnav models export`") from None
    if not isinstance(meta, dict) or meta.get("format") not in READ_FORMATS:
        raise WeightsError(f"ONNX model {path}: metadata of another format; export it again with "
                           "`wildnav models export`")
    return meta


#: files :func:`check_file` found intact, by (path, size, mtime): each pyramid level's matcher checks the same files
_CHECKED: set[tuple[str, int, int]] = set()


def check_file(path: Path) -> None:
    """A one-line WeightsError when the exported ``path`` is missing or its bytes are not those its export
    recorded (``onnx_sha256`` in its ``.json``): what loading it later would find, checked now (once per process
    for an unchanged file)."""
    if not path.is_file():
        raise WeightsError(f"ONNX model {path} not found: export it with `{_export_command(path)}`")
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key in _CHECKED:
        return
    recorded = read_meta(path).get("onnx_sha256")
    if recorded and sha256_file(path) != recorded:
        raise WeightsError(f"ONNX model {path} is damaged (its sha256 is not the one its export recorded); export "
                           "it again with `wildnav models export`")
    _CHECKED.add(key)


def check_source(path: Path, meta: dict[str, Any], expected_sha256: str | None) -> None:
    """A WeightsError when the export's recorded source sha256 is not ``expected_sha256`` (when given)."""
    got = meta.get("source_sha256")
    if expected_sha256 and got != expected_sha256:
        raise WeightsError(f"ONNX model {path} was exported from weights with sha256 {str(got)[:12]}, not "
                           f"{expected_sha256[:12]}; export it again with `wildnav models export`")


def providers_for(device: str) -> tuple[list[str], str]:
    """ONNX Runtime execution providers for ``device`` (``cpu``, ``cuda[:N]``, ``tensorrt[:N]``) and the device
    actually used. TensorRT runs on CUDA with CUDA behind it for the operators it does not take; a provider this
    onnxruntime build lacks falls back (TensorRT to CUDA, CUDA to the CPU) with a warning."""
    import onnxruntime as ort

    device = (device or "cpu").lower()
    if device == "cpu":
        return ["CPUExecutionProvider"], "cpu"
    kind, _, index = device.partition(":")
    if kind not in ("cuda", "tensorrt") or (index and not index.isdigit()):
        raise InvalidInputError(f"device must be cpu, cuda[:N] or tensorrt[:N], got {device!r}")
    available = ort.get_available_providers()
    if kind == "tensorrt":
        if "TensorrtExecutionProvider" in available and "CUDAExecutionProvider" in available:
            return ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"], device
        log.warning("TensorRT was requested but this onnxruntime build has no TensorrtExecutionProvider; trying CUDA")
        device = "cuda" + (f":{index}" if index else "")
    if "CUDAExecutionProvider" not in available:
        log.warning("CUDA was requested but this onnxruntime build has no CUDAExecutionProvider; using the CPU")
        return ["CPUExecutionProvider"], "cpu"
    return ["CUDAExecutionProvider", "CPUExecutionProvider"], device


def on_gpu(device: str) -> bool:
    """Whether ``device`` (as :func:`providers_for` gives it) runs on a GPU."""
    return device.startswith(("cuda", "tensorrt"))


_SESSIONS: dict[tuple[str, str, int], Any] = {}
_SESSION_LOCK = threading.Lock()


#: what runs the exported models: ONNX Runtime, or OpenVINO (which reads the same .onnx files)
BACKENDS = ("onnx", "openvino")


class OpenVinoSession:
    """An OpenVINO compiled model behind ONNX Runtime's ``run(None, feeds)``: its outputs in graph order, copied
    (an infer request reuses its output buffers), one call at a time."""

    def __init__(self, compiled: Any) -> None:
        self._request = compiled.create_infer_request()
        self._outputs = list(compiled.outputs)
        self._lock = threading.Lock()

    def run(self, output_names: Any, feeds: dict[str, Any]) -> list[Any]:
        import numpy as np

        if output_names is not None:
            raise ValueError("OpenVinoSession.run returns every output: pass None")
        with self._lock:
            result = self._request.infer(feeds)
            return [np.array(result[o], copy=True) for o in self._outputs]


def _load_error(path: Path, exc: Exception, by: str) -> WeightsError:
    """The one-line error for a model file ONNX Runtime or OpenVINO cannot load (a truncated or corrupt file)."""
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
    return WeightsError(f"ONNX model {path} cannot be loaded{by} ({first[:160]}); export it again with "
                        "`wildnav models export`")


def _openvino_session(path: Path, device: str, n: int) -> OpenVinoSession:
    import openvino as ov

    props: dict[str, Any] = {"INFERENCE_PRECISION_HINT": "f32"}  # the same float32 arithmetic as the other runtimes
    if n:
        props["INFERENCE_NUM_THREADS"] = n
    try:
        return OpenVinoSession(ov.Core().compile_model(str(path), "CPU", props))
    except Exception as exc:  # InvalidProtobuf, Fail, ...
        raise _load_error(path, exc, " by OpenVINO") from None


def _ort_session(path: Path, providers: list[str], used: str, n: int) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = n
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    # no spin-waiting between runs: numpy (keypoint detection, LightGlue's decisions) and the other stages
    # share these cores with the pool's threads (bench/RESULTS.md "runtime")
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # one CPU arena for every session of the process, not one each: the sessions run one after the other, and
    # nine LightGlue layers each holding their own peak cost hundreds of MB; no memory pattern (a planned block
    # per session and input shape). bench/RESULTS.md "runtime": RSS of the demo flight 1204 -> 651 MB
    _register_shared_arena(ort)
    so.add_session_config_entry("session.use_env_allocators", "1")
    so.enable_mem_pattern = False
    options: list[dict[str, Any]] | None = None
    if on_gpu(used):
        gpu = {"device_id": int(used.partition(":")[2] or 0)}
        options = [gpu, {}]
        if used.startswith("tensorrt"):  # engines built once per model and shape, kept beside the user's models
            engines = user_model_dir() / "tensorrt-engines"
            options = [{**gpu, "trt_engine_cache_enable": "True", "trt_engine_cache_path": str(engines)}, gpu, {}]
    try:
        return ort.InferenceSession(str(path), so, providers=providers, provider_options=options)
    except Exception as exc:  # InvalidProtobuf, Fail, ...
        raise _load_error(path, exc, "") from None


def session(path: str | Path, device: str = "cpu", threads: int | None = None, backend: str = "onnx") -> Any:
    """An ``onnxruntime.InferenceSession`` of ``path`` (``backend`` ``openvino``: an :class:`OpenVinoSession`),
    loaded once per process, backend, device and thread count; a missing or unreadable file is a one-line
    :class:`WeightsError`."""
    if backend not in BACKENDS:
        raise InvalidInputError(f"ONNX model backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    path = Path(path)
    n = int(threads or 0)
    if backend == "openvino":
        if (device or "cpu").lower() != "cpu":
            raise InvalidInputError(f"--runtime openvino runs on the CPU here, not {device!r}")
        providers, used = [], "openvino:cpu"
    else:
        providers, used = providers_for(device)
    key = (str(path.resolve()), used, n)
    with _SESSION_LOCK:
        if key not in _SESSIONS:
            if not path.is_file():
                raise WeightsError(f"ONNX model {path} not found: export it with `{_export_command(path)}`")
            _SESSIONS[key] = (_openvino_session(path, device, n) if backend == "openvino"
                              else _ort_session(path, providers, used, n))  # fmt: skip
        return _SESSIONS[key]


_SHARED_ARENA: list[bool] = []


def _register_shared_arena(ort: Any) -> None:
    """Register the process's shared CPU arena with ONNX Runtime's environment, once (under the session lock)."""
    if _SHARED_ARENA:
        return
    # max memory 0 (no cap), extend strategy 0 (next power of two), initial chunk and dead bytes per chunk: defaults
    cfg = ort.OrtArenaCfg(0, 0, -1, -1)
    info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(info, cfg)
    _SHARED_ARENA.append(True)


def _export_command(path: Path) -> str:
    """The ``wildnav models export`` command that writes the missing model file ``path``."""
    lightglue = path.parent.name in LIGHTGLUE_KEYS.values()
    root = path.parent.parent if lightglue else path.parent
    disk = path.stem == DISK_WEIGHTS or path.parent.name == LIGHTGLUE_KEYS["disk"]
    return f"wildnav models export --out {root}{' --variant disk' if disk else ''}"


def clear_sessions() -> None:
    """Forget every loaded session (tests)."""
    with _SESSION_LOCK:
        _SESSIONS.clear()
        _CHECKED.clear()
