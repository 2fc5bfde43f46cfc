"""DISK's keypoint NMS in numpy or in the exported graph (issue 21: "whichever is faster; measure both").

    .venv/bin/python bench/bench_disk_nms.py [--sides 800,400] [--repeats 15] [--threads 2]

Exports, into a temporary folder, DISK's U-Net as ``wildnav models export`` does and a variant whose graph also
returns the strict-maxima mask above the threshold (the NMS window's 24 shifted neighbours of the ``-inf``-padded
heatmap, as kornia's 5x5 ``nms2d``), and times on a real tile (the first of bench_real's native map of the first
area) at each canvas side, with ONNX Runtime on ``--threads`` threads: the network alone, the network with the
mask, the numpy selection (:func:`wildnav.features.disk_onnx.heatmap_keypoints`: NMS, threshold, top-n) and its
NMS alone. Medians of ``--repeats`` runs, alternating the variants; the keypoints of both ways are
checked equal. Prints a table; records nothing (bench/RESULTS.md "runtime" quotes a run)."""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))


def _export_with_mask(path: Path, window: int, threshold: float) -> None:
    """DISK's exported network plus the strict-maxima mask (``mask``: ``(H, W)`` bool) as a third output."""
    import torch

    from wildnav.features.onnx_export import _disk_torch, _precise_instance_norms, _quiet
    from wildnav.features.weights import require_weights

    fn = torch.nn.functional
    unet = _disk_torch(require_weights("disk-depth")).unet
    _precise_instance_norms(unet)
    r = window // 2

    class DenseNms(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unet = unet

        def forward(self, image: Any) -> tuple[Any, Any, Any]:
            x = image.permute(2, 0, 1)[None].float() / 255.0
            h, w = x.shape[-2], x.shape[-1]
            y = self.unet(fn.pad(x, (0, (16 - w % 16) % 16, 0, (16 - h % 16) % 16)))
            heat = y[0, 128, :h, :w]
            padded = fn.pad(heat[None, None], (r, r, r, r), value=float("-inf"))[0, 0]
            shifted = [padded[dy:dy + h, dx:dx + w] for dy in range(window) for dx in range(window)
                       if (dy, dx) != (r, r)]  # fmt: skip
            mask = (heat > torch.stack(shifted).amax(0)) & (heat > threshold)
            inner = torch.zeros_like(mask)
            inner[r:h - r, r:w - r] = True  # no maximum whose window runs off the image
            return y[:, 128:, :h, :w], y[:, :128, :h, :w], mask & inner

    image = torch.randint(0, 256, (90, 125, 3), dtype=torch.uint8)
    shapes = {"image": {0: torch.export.Dim.DYNAMIC, 1: torch.export.Dim.DYNAMIC}}
    with torch.no_grad(), _quiet():
        torch.onnx.export(DenseNms(), (image,), str(path), opset_version=19, input_names=["image"],
                          output_names=["heatmap", "descriptors", "mask"], dynamic_shapes=shapes, dynamo=True,
                          optimize=True, external_data=False)  # fmt: skip


def _med(xs: list[float]) -> float:
    return statistics.median(xs) * 1000


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sides", default="800,400", help="canvas sides (the disk and disk-400 levels)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    from bench import bench_real as br
    from wildnav.features.aliked_onnx import strict_maxima
    from wildnav.features.disk_onnx import heatmap_keypoints
    from wildnav.features.extractor import resize_for_model
    from wildnav.features.onnx_export import export_models
    from wildnav.features.onnx_models import session
    from wildnav.features.registry import resolve_conf
    from wildnav.photos import load_photo

    found = br.areas_available()
    if not found:
        print(f"no real data at {br.REAL}: nothing to measure")
        return 0
    conf = resolve_conf("disk")
    window, threshold, n = 2 * conf["nms_radius"] + 1, float(conf["detection_threshold"]), conf["max_keypoints"]
    area = sorted(found)[0]
    spec = br._map_for(area, "native", found[area])
    br.ensure_map(spec, [])  # the tiles (cached)
    tile = load_photo(sorted((spec.folder / "tiles").iterdir())[0])[0]
    with tempfile.TemporaryDirectory() as tmp:
        export_models(tmp, variants=("disk-depth",))
        _export_with_mask(Path(tmp) / "disk-nms.onnx", window, threshold)
        plain = session(Path(tmp) / "disk-depth.onnx", threads=args.threads)
        with_mask = session(Path(tmp) / "disk-nms.onnx", threads=args.threads)
        print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {os.getloadavg()[0]:.2f} on "
              f"{os.cpu_count()} cores, {args.threads} threads, a {area} native tile")
        print("| canvas | network ms | network + NMS in graph ms | numpy NMS ms | numpy selection (NMS, threshold, "
              "top-n) ms | NMS in graph: selection left in numpy ms |\n|---|---|---|---|---|---|")
        for side in (int(s) for s in args.sides.split(",")):
            img, _, _ = resize_for_model(tile, side)
            t: dict[str, list[float]] = {k: [] for k in ("net", "net_mask", "nms", "sel", "sel_mask")}
            for i in range(args.repeats + 1):
                for variant in (("plain", "mask") if i % 2 == 0 else ("mask", "plain")):
                    t0 = time.perf_counter()
                    if variant == "plain":
                        heat, _ = plain.run(None, {"image": img})
                        t1 = time.perf_counter()
                        strict_maxima(heat[0, 0], window // 2)
                        t2 = time.perf_counter()
                        idx, _ = heatmap_keypoints(heat[0, 0], n, window, threshold)
                        t3 = time.perf_counter()
                        rows = [("net", t1 - t0), ("nms", t2 - t1), ("sel", t3 - t2)]
                    else:
                        heat2, _, mask = with_mask.run(None, {"image": img})
                        t1 = time.perf_counter()
                        flat = heat2[0, 0].ravel()
                        cand = np.flatnonzero(mask.ravel())
                        if len(cand) > n:
                            cand = np.sort(cand[np.argsort(-flat[cand], kind="stable")[:n]])
                        t2 = time.perf_counter()
                        rows = [("net_mask", t1 - t0), ("sel_mask", t2 - t1)]
                    if i:  # the first round warms up
                        for k, v in rows:
                            t[k].append(v)
            if not np.array_equal(idx, cand):
                print(f"  {side}: the keypoints of the two ways differ")
            print(f"| {img.shape[1]}x{img.shape[0]} | {_med(t['net']):.0f} | {_med(t['net_mask']):.0f} | "
                  f"{_med(t['nms']):.1f} | {_med(t['sel']):.1f} | "
                  f"{_med(t['sel_mask']):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
