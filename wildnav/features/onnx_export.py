"""Export the learned models of a flight (ALIKED, DISK and the LightGlue of each) to ONNX, for the ONNX Runtime
path (:mod:`wildnav.features.onnx_models`).

What is exported, per weight file (``wildnav models export``):

- ``aliked-n16.onnx``: the ALIKED network from the uint8 ``H x W x 3`` image to the dense feature map and the
  score map (dynamic ``H``, ``W``; the deformable convolutions become gathers);
  ``aliked-n16-sddh.onnx``: its descriptor head, from the feature map and ``N`` keypoints to ``N`` descriptors.
  Keypoint detection (NMS, threshold, soft-argmax) runs in numpy between the two.
- ``disk-depth.onnx``: DISK's U-Net from the uint8 image to the heatmap and the dense descriptors (dynamic ``H``,
  ``W``); keypoint selection (strict-maximum NMS, threshold, top-n) and descriptor sampling run in numpy.
- ``aliked_lightglue/`` and ``disk_lightglue/``: LightGlue cut at its layers so that the adaptive depth (early
  stopping) and width (point pruning) run in numpy between them, as kornia decides them: ``encode.onnx`` (descriptor
  projection and positional encoding of one image), ``layer<i>.onnx`` (transformer layer ``i``, its token
  confidences and matchability) and ``assign<i>.onnx`` (the log assignment after layer ``i``, without the dustbins).

Beside each ``X.onnx`` is ``X.json``: the opset, the inputs and outputs with their dynamic axes, and the sha256 of
the source weight file, which the runtime checks against the map's caches. Files are written atomically; an export
whose recorded source sha256 differs from the weights found now is redone.

This module imports torch and kornia (inside the functions): it builds models, the flight never imports it.
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wildnav import __version__
from wildnav.atomic import atomic_path, write_json_atomic
from wildnav.errors import WeightsError
from wildnav.features.onnx_models import (
    DISK_WEIGHTS,
    EXPORT_FORMAT,
    EXTRACTOR_KEYS,
    LIGHTGLUE_KEYS,
    OPSET,
    exported_files,
    lightglue_key_for,
    read_meta,
)
from wildnav.features.weights import require_weights, weights_sha256
from wildnav.mapformat import sha256_file

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_models` did for one weight file."""

    key: str  # the weight key (aliked-n16, aliked_lightglue, disk-depth, disk_lightglue)
    source_sha256: str
    files: list[Path]
    exported: bool  # False: up to date, kept
    seconds: float


def _torch_modules() -> tuple[Any, Any]:
    import torch
    from torch import nn

    return torch, nn


def _export(module: Any, args: tuple[Any, ...], path: Path, input_names: list[str], output_names: list[str],
            dynamic: dict[str, dict[int, str]], source: Path, sha: str, key: str) -> Path:
    """``torch.onnx.export`` ``module`` at :data:`OPSET` to ``path`` (atomically) with its ``.json`` beside it."""
    import torch

    # the dynamo exporter (torch.export): sizes stay symbolic. The TorchScript tracer would freeze the sizes the
    # model reads as Python numbers (ALIKED's padding, its offset bound, the descriptor head's pixel scale).
    shapes = {name: dict.fromkeys(dynamic.get(name, {}), torch.export.Dim.DYNAMIC) for name in input_names}
    with atomic_path(path) as tmp, _quiet():
        torch.onnx.export(module, args, str(tmp), opset_version=OPSET, input_names=input_names,
                          output_names=output_names, dynamic_shapes=shapes, dynamo=True, optimize=True,
                          external_data=False, verbose=False)  # fmt: skip
        tmp.chmod(0o644)
    meta = {
        "format": EXPORT_FORMAT, "model": key, "file": path.name, "opset": OPSET,
        "inputs": input_names, "outputs": output_names,
        "dynamic_axes": {name: {str(k): v for k, v in axes.items()} for name, axes in dynamic.items()},
        "source_weights": source.name, "source_sha256": sha, "onnx_sha256": sha256_file(path),
        "torch": torch.__version__, "kornia": _kornia_version(), "wildnav": __version__,
        "exported_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }  # fmt: skip
    write_json_atomic(path.with_suffix(".json"), meta)
    return path


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """The exporter's progress lines (stdout), its warnings and its optimiser's INFO logs, silenced."""
    loggers = [logging.getLogger(name) for name in ("onnx_ir", "onnxscript", "torch.onnx")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _kornia_version() -> str:
    import kornia

    return str(kornia.__version__)


def _aliked_torch(variant: str, path: Path) -> Any:
    from kornia.feature import ALIKED

    from wildnav.features.matchers import load_checkpoint, load_into

    model = ALIKED(variant)
    load_into(model, load_checkpoint(path), path, allowed_missing=("dkd.hw_grid",))
    return model.eval()


def _unit_rows(rows: Any) -> Any:
    """``F.normalize(rows, p=2, dim=1)``: the feature map is normalised where the head reads it, not everywhere."""
    return rows / rows.norm(p=2, dim=1, keepdim=True).clamp_min(1e-12)


def _upsampled_rows(branch: Any, ys: Any, xs: Any, hp: Any, wp: Any) -> Any:
    """Rows ``(M, C)`` of ``branch`` ``(1, C, hb, wb)`` upsampled bilinearly (``align_corners=True``) to ``hp x wp``,
    read at the integer pixels ``ys, xs`` ``(M,)`` only: what ALIKED's ``nn.Upsample`` gives there, without the
    full-resolution map."""
    import torch

    c, hb, wb = branch.shape[1], branch.shape[2], branch.shape[3]
    fy = ys.to(torch.float32) * ((hb - 1) / (hp - 1))
    fx = xs.to(torch.float32) * ((wb - 1) / (wp - 1))
    y0, x0 = torch.floor(fy), torch.floor(fx)
    ly, lx = (fy - y0)[:, None], (fx - x0)[:, None]
    y0, x0 = y0.long().clamp(0, hb - 1), x0.long().clamp(0, wb - 1)
    y1, x1 = (y0 + 1).clamp(max=hb - 1), (x0 + 1).clamp(max=wb - 1)
    flat = branch.reshape(c, hb * wb).transpose(0, 1)

    def at(yy: Any, xx: Any) -> Any:
        return flat.index_select(0, yy * wb + xx)

    top = at(y0, x0) * (1 - lx) + at(y0, x1) * lx
    bottom = at(y1, x0) * (1 - lx) + at(y1, x1) * lx
    return top * (1 - ly) + bottom * ly


def _feature_rows(branches: list[Any], ys: Any, xs: Any) -> Any:
    """Rows ``(M, 4 C)`` of ALIKED's feature map (``cat(b1, up2 b2, up8 b3, up32 b4)``, not normalised) at the
    padded integer pixels ``ys, xs``."""
    import torch

    b1 = branches[0]
    hp, wp = b1.shape[2], b1.shape[3]
    first = b1.reshape(b1.shape[1], hp * wp).transpose(0, 1).index_select(0, ys * wp + xs)
    return torch.cat([first, *(_upsampled_rows(b, ys, xs, hp, wp) for b in branches[1:])], dim=1)


def export_aliked(variant: str, out: Path, source: Path, sha: str) -> list[Path]:
    """Export ALIKED ``variant``'s dense network and descriptor head into ``out``.

    The network never builds the full-resolution 128-channel feature map: it returns the score map and the four
    gated branches at their own resolutions (the score head's first 1x1 convolution applied to each branch before
    the upsampling, which commutes with it), and the head, kornia's ``SDDH``, reads the feature map's rows at the
    pixels it samples from the branches, normalising them there. The same values to float rounding (checked here
    against kornia); the network's memory is about a quarter.
    """
    torch, nn = _torch_modules()
    from kornia.core.ops import _copied_literal
    from kornia.feature.aliked.aliked import InputPadder

    fn = torch.nn.functional
    model = _aliked_torch(variant, source)
    sddh = model.desc_head
    if sddh.mask or sddh.conv2d or sddh.kernel_size != 3:
        raise WeightsError(f"cannot export {variant}: its descriptor head is not the 3x3, unmasked SDDH")

    class Dense(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, image: Any) -> tuple[Any, ...]:
            """kornia ``ALIKED.extract_dense_map``'s score map, and its feature map as the four branches."""
            m = self.model
            x = image.permute(2, 0, 1)[None].float() / 255.0
            padder = InputPadder(x.shape[-2], x.shape[-1], 2**5)
            x = padder.pad(x)
            x1 = m.block1(x)
            x2 = m.block2(m.pool2(x1))
            x3 = m.block3(m.pool4(x2))
            x4 = m.block4(m.pool4(x3))
            b = [m.gate(conv(t)) for conv, t in ((m.conv1, x1), (m.conv2, x2), (m.conv3, x3), (m.conv4, x4))]
            w = m.score_head[0].weight.split(b[0].shape[1], dim=1)  # its first layer: a 1x1 convolution, no bias
            s = (fn.conv2d(b[0], w[0]) + m.upsample2(fn.conv2d(b[1], w[1])) + m.upsample8(fn.conv2d(b[2], w[2]))
                 + m.upsample32(fn.conv2d(b[3], w[3])))  # fmt: skip
            score_map = torch.sigmoid(m.score_head[1:](s))
            return padder.unpad(score_map), b[0], b[1], b[2], b[3]

    class Head(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.sd = sddh

        def forward(self, score_map: Any, b1: Any, b2: Any, b3: Any, b4: Any, keypoints: Any) -> Any:
            sd = self.sd
            branches = [b1, b2, b3, b4]
            h, w = score_map.shape[2], score_map.shape[3]  # the image; the branches are padded around it
            top, left = (b1.shape[2] - h) // 2, (b1.shape[3] - w) // 2
            wh = _copied_literal([[w - 1, h - 1]], device=b1.device, dtype=torch.float32)
            max_offset = max(h, w) / 4.0
            conv_offset, gate, conv_1x1 = sd.offset_conv
            kw = (keypoints / 2 + 0.5) * wh
            corner = (kw.long() - 1).clamp(min=0)  # kornia get_patches: the 3x3 window at the keypoint's pixel
            cx, cy = corner[:, 0].clamp(max=w - 4), corner[:, 1].clamp(max=h - 4)
            r = torch.arange(3, device=b1.device)
            ys = (cy[:, None, None] + r[None, :, None]).expand(-1, 3, 3).reshape(-1)
            xs = (cx[:, None, None] + r[None, None, :]).expand(-1, 3, 3).reshape(-1)
            n = keypoints.shape[0]
            c = b1.shape[1] * 4
            patch = _unit_rows(_feature_rows(branches, ys + top, xs + left)).reshape(n, 9, c).permute(0, 2, 1)
            patch = patch.reshape(n, c * 9)
            offset = gate(fn.linear(patch, conv_offset.weight.flatten(1), conv_offset.bias))
            offset = fn.linear(offset, conv_1x1.weight.flatten(1), conv_1x1.bias).clamp(-max_offset, max_offset)
            pos = kw.unsqueeze(1) + offset.view(n, 2, sd.n_pos).permute(0, 2, 1)
            pos = (2.0 * pos / wh[None] - 1).reshape(n * sd.n_pos, 2)
            ix, iy = ((pos[:, 0] + 1) / 2) * (w - 1), ((pos[:, 1] + 1) / 2) * (h - 1)
            # grid_sample(bilinear, align_corners=True, zeros) of the normalised map: its four neighbours' rows
            x0, y0 = torch.floor(ix), torch.floor(iy)
            x1, y1 = x0 + 1, y0 + 1
            feats = None
            for xx, yy, weight in ((x0, y0, (x1 - ix) * (y1 - iy)), (x1, y0, (ix - x0) * (y1 - iy)),
                                   (x0, y1, (x1 - ix) * (iy - y0)), (x1, y1, (ix - x0) * (iy - y0))):  # fmt: skip
                valid = (xx >= 0) & (xx <= w - 1) & (yy >= 0) & (yy <= h - 1)
                rows = _feature_rows(branches, yy.clamp(0, h - 1).long() + top, xx.clamp(0, w - 1).long() + left)
                v = _unit_rows(rows) * (weight * valid.to(weight.dtype))[:, None]
                feats = v if feats is None else feats + v
            feats = feats.reshape(n, sd.n_pos, c)
            feats = torch.selu(fn.linear(feats, sd.sf_conv.weight.flatten(1)))
            return fn.normalize(feats.flatten(1) @ sd.agg_weights.flatten(0, 1), p=2.0, dim=1)

    dense_path = out / f"{variant}.onnx"
    head_path = out / f"{variant}-sddh.onnx"
    with torch.inference_mode(False), torch.no_grad():
        image = torch.randint(0, 256, (90, 125, 3), dtype=torch.uint8)
        fmap, smap = model.extract_dense_map(image.permute(2, 0, 1)[None].float() / 255.0)
        kpts = torch.rand(60, 2) * 2 - 1
        kpts[0], kpts[1] = -1.0, 1.0  # the corners: the clamps of the window
        ref = sddh(fmap, [kpts])[0][0]
        smap2, *branches = Dense()(image)
        if (Head()(smap2, *branches, kpts) - ref).abs().max() > 1e-5 or (smap2 - smap).abs().max() > 1e-5:
            raise WeightsError(f"{variant}: the export's form of the network or head differs from kornia's")
        names = ["b1", "b2", "b3", "b4"]
        branch_axes = {nm: {2: f"{nm}_height", 3: f"{nm}_width"} for nm in names}
        _export(Dense(), (image,), dense_path, ["image"], ["score_map", *names],
                {"image": {0: "height", 1: "width"}, "score_map": {2: "height", 3: "width"}, **branch_axes},
                source, sha, variant)  # fmt: skip
        _export(Head(), (smap2, *branches, kpts), head_path, ["score_map", *names, "keypoints"], ["descriptors"],
                {"score_map": {2: "height", 3: "width"}, **branch_axes, "keypoints": {0: "n"},
                 "descriptors": {0: "n"}}, source, sha, variant)  # fmt: skip
    return [dense_path, head_path]


def _lightglue_torch(features: str, source: Path) -> Any:
    from kornia.feature import LightGlue

    from wildnav.features.matchers import load_checkpoint, load_into

    conf = {k: v for k, v in LightGlue.features[features].items() if k != "weights"}
    model = LightGlue(features=None, **conf)
    state = {k.removeprefix("matcher."): v for k, v in load_checkpoint(source).items()}
    for i in range(model.conf.n_layers):
        state = {k.replace(f"self_attn.{i}", f"transformers.{i}.self_attn"): v for k, v in state.items()}
        state = {k.replace(f"cross_attn.{i}", f"transformers.{i}.cross_attn"): v for k, v in state.items()}
    params = {n for n, _ in model.named_parameters()}
    load_into(model, state, source, allowed_missing=tuple(n for n, _ in model.named_buffers() if n not in params))
    return model.eval()


#: the query chunks of each exported attention (LightGlue's self and cross attention): a chunk's rows attend to every
#: key, so each output row is the one-piece attention's bit for bit, but only a chunk's score matrix lives at a time
#: (one layer matching 1,024 photo keypoints to a tile's 2,048: 181 MB of ONNX Runtime memory in one piece, 67 MB in
#: four chunks; bench/RESULTS.md "runtime")
ATTENTION_CHUNKS = 4


def _query_chunked_attention(chunks: int) -> Any:
    """A module for kornia's LightGlue ``Attention`` (no mask, the CPU path) that attends ``chunks`` query slices
    one after the other: the exported graph holds one slice's ``(heads, rows, keys)`` scores at a time."""
    torch, nn = _torch_modules()

    class QueryChunkedAttention(nn.Module):
        def forward(self, q: Any, k: Any, v: Any, mask: Any = None) -> Any:
            if mask is not None:
                raise WeightsError("the ONNX export of LightGlue takes no attention mask")
            step = (q.shape[2] + chunks - 1) // chunks
            k, v = k.contiguous(), v.contiguous()
            return torch.cat([torch.nn.functional.scaled_dot_product_attention(
                q[:, :, i * step:(i + 1) * step].contiguous(), k, v) for i in range(chunks)], dim=2)  # fmt: skip

    return QueryChunkedAttention()


def export_lightglue(features: str, out: Path, source: Path, sha: str, key: str) -> list[Path]:
    """Export LightGlue for ``features`` cut at its layers (module docstring) into ``out/<key>/``, each attention
    in :data:`ATTENTION_CHUNKS` query chunks (checked here against kornia's layers)."""
    torch, nn = _torch_modules()
    model = _lightglue_torch(features, source)
    n_layers = model.conf.n_layers
    reference = copy.deepcopy(model.transformers)
    for block in model.transformers:
        block.self_attn.inner_attn = _query_chunked_attention(ATTENTION_CHUNKS)
        block.cross_attn.inner_attn = _query_chunked_attention(ATTENTION_CHUNKS)

    class Encode(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.proj, self.posenc = model.input_proj, model.posenc

        def forward(self, keypoints: Any, descriptors: Any) -> tuple[Any, Any]:
            return self.proj(descriptors), self.posenc(keypoints)

    class Layer(nn.Module):
        def __init__(self, i: int) -> None:
            super().__init__()
            self.layer, self.assign = model.transformers[i], model.log_assignment[i]
            self.token = model.token_confidence[i] if i < n_layers - 1 else None

        def forward(self, desc0: Any, desc1: Any, enc0: Any, enc1: Any) -> tuple[Any, ...]:
            desc0, desc1 = self.layer(desc0, desc1, enc0, enc1)
            if self.token is None:
                return desc0, desc1
            token0, token1 = self.token(desc0, desc1)
            return desc0, desc1, token0, token1, self.assign.get_matchability(desc0), \
                self.assign.get_matchability(desc1)

    class Assign(nn.Module):
        def __init__(self, i: int) -> None:
            super().__init__()
            self.assign = model.log_assignment[i]

        def forward(self, desc0: Any, desc1: Any) -> Any:
            a = self.assign
            mdesc0, mdesc1 = a.final_proj(desc0), a.final_proj(desc1)
            d = mdesc0.shape[-1]
            mdesc0, mdesc1 = mdesc0 / d**0.25, mdesc1 / d**0.25
            sim = torch.einsum("bmd,bnd->bmn", mdesc0, mdesc1)
            z0, z1 = a.matchability(desc0), a.matchability(desc1)
            certainties = torch.nn.functional.logsigmoid(z0) + torch.nn.functional.logsigmoid(z1).transpose(1, 2)
            scores0 = torch.nn.functional.log_softmax(sim, 2)
            scores1 = torch.nn.functional.log_softmax(sim.transpose(-1, -2).contiguous(), 2).transpose(-1, -2)
            return scores0 + scores1 + certainties

    folder = out / key
    folder.mkdir(parents=True, exist_ok=True)
    dim = model.conf.descriptor_dim
    m, n = 30, 40
    k0, k1 = torch.rand(1, m, 2) * 2 - 1, torch.rand(1, n, 2) * 2 - 1
    d0 = torch.nn.functional.normalize(torch.randn(1, m, model.conf.input_dim), dim=-1)
    files = []
    with torch.inference_mode(False), torch.no_grad():
        files.append(_export(Encode(), (k0, d0), folder / "encode.onnx", ["keypoints", "descriptors"],
                             ["desc", "encoding"],
                             {"keypoints": {1: "n"}, "descriptors": {1: "n"}, "desc": {1: "n"}, "encoding": {3: "n"}},
                             source, sha, key))  # fmt: skip
        x0, e0 = model.input_proj(d0), model.posenc(k0)  # the layers' example inputs
        x1, e1 = torch.randn(1, n, dim), model.posenc(k1)
        for i in range(n_layers):
            got, ref = model.transformers[i](x0, x1, e0, e1), reference[i](x0, x1, e0, e1)
            if any((a - b).abs().max() > 1e-5 for a, b in zip(got, ref, strict=True)):
                raise WeightsError(f"{key}: the export's chunked attention of layer {i} differs from kornia's")
        for i in range(n_layers):
            last = i == n_layers - 1
            outs = ["out0", "out1"] + ([] if last else ["token0", "token1", "matchability0", "matchability1"])
            dyn = {"desc0": {1: "m"}, "desc1": {1: "n"}, "enc0": {3: "m"}, "enc1": {3: "n"}, "out0": {1: "m"},
                   "out1": {1: "n"}}
            if not last:
                dyn.update(token0={1: "m"}, token1={1: "n"}, matchability0={1: "m"}, matchability1={1: "n"})
            files.append(_export(Layer(i), (x0, x1, e0, e1), folder / f"layer{i}.onnx",
                                 ["desc0", "desc1", "enc0", "enc1"], outs, dyn, source, sha, key))  # fmt: skip
            files.append(_export(Assign(i), (x0, x1), folder / f"assign{i}.onnx", ["desc0", "desc1"], ["scores"],
                                 {"desc0": {1: "m"}, "desc1": {1: "n"}, "scores": {1: "m", 2: "n"}},
                                 source, sha, key))  # fmt: skip
    return files


def _disk_torch(source: Path) -> Any:
    from kornia.feature import DISK

    from wildnav.features.matchers import load_checkpoint, load_into

    state = load_checkpoint(source)
    model = DISK()
    load_into(model, state.get("extractor", state), source)
    return model.eval()


def _precise_instance_norms(module: Any) -> None:
    """Replace the ``nn.InstanceNorm2d`` (no affine, no running statistics) inside ``module`` by the same
    normalisation with its mean and variance reduced over the width, then the height: exported as one
    ``InstanceNormalization`` (or one ``ReduceMean`` over ``H x W``), ONNX Runtime's float32 statistics of a whole
    336 x 400 map put DISK's heatmap 0.04 off the float64 reference (torch: 1e-3); reduced in two steps, 1.2e-3."""
    _, nn = _torch_modules()

    class InstanceNorm(nn.Module):
        def __init__(self, eps: float) -> None:
            super().__init__()
            self.eps = eps

        def forward(self, x: Any) -> Any:
            c = x - x.mean(dim=3, keepdim=True).mean(dim=2, keepdim=True)
            return c / ((c * c).mean(dim=3, keepdim=True).mean(dim=2, keepdim=True) + self.eps).sqrt()

    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.InstanceNorm2d):
                if child.affine or child.track_running_stats:
                    raise WeightsError("cannot export DISK: its U-Net has an affine or tracking instance norm")
                setattr(parent, name, InstanceNorm(child.eps))


def export_disk(out: Path, source: Path, sha: str) -> list[Path]:
    """Export DISK's U-Net into ``out/disk-depth.onnx``: from the uint8 ``H x W x 3`` image (scaled to ``[0, 1]``
    and zero-padded at the bottom and right to a multiple of 16, as ``pad_if_not_divisible`` does) to the heatmap
    ``(1, 1, H, W)`` and the dense, unnormalised descriptors ``(1, 128, H, W)``, cropped back to the image. The
    keypoint selection and the descriptor sampling run in numpy (:mod:`wildnav.features.disk_onnx`)."""
    torch, nn = _torch_modules()
    fn = torch.nn.functional
    model = _disk_torch(source)
    dim = model.desc_dim
    unet = copy.deepcopy(model.unet)  # kornia's own stays the reference below
    _precise_instance_norms(unet)

    class Dense(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.unet = unet

        def forward(self, image: Any) -> tuple[Any, Any]:
            x = image.permute(2, 0, 1)[None].float() / 255.0
            h, w = x.shape[-2], x.shape[-1]
            x = fn.pad(x, (0, (16 - w % 16) % 16, 0, (16 - h % 16) % 16))
            y = self.unet(x)
            return y[:, dim:, :h, :w], y[:, :dim, :h, :w]

    path = out / f"{DISK_WEIGHTS}.onnx"
    with torch.inference_mode(False), torch.no_grad():
        image = torch.randint(0, 256, (90, 125, 3), dtype=torch.uint8)
        x = fn.pad(image.permute(2, 0, 1)[None].float() / 255.0, (0, 3, 0, 6))
        heat, desc = model.heatmap_and_dense_descriptors(x)
        heat2, desc2 = Dense()(image)
        for got, want in ((heat2, heat[..., :90, :125]), (desc2, desc[..., :90, :125])):
            if (got - want).abs().max() > 1e-5 * max(1.0, float(want.abs().max())):
                raise WeightsError("disk-depth: the export's form of the network differs from kornia's")
        _export(Dense(), (image,), path, ["image"], ["heatmap", "descriptors"],
                {"image": {0: "height", 1: "width"}, "heatmap": {2: "height", 3: "width"},
                 "descriptors": {2: "height", 3: "width"}}, source, sha, DISK_WEIGHTS)  # fmt: skip
    return [path]


def export_models(out: str | Path, *, variants: tuple[str, ...] = ("aliked-n16",), force: bool = False,
                  ) -> list[ExportReport]:
    """Export the extractors ``variants`` (ALIKED variants, ``disk-depth``) and the LightGlue of each one's
    features into ``out`` (made if missing).

    An export already there whose recorded source sha256 equals that of the weights found now (and whose files are
    all present) is kept unless ``force``; one with another sha256 is redone.
    """
    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    lightglues = tuple(LIGHTGLUE_KEYS.values())
    for key in variants:
        if key not in EXTRACTOR_KEYS and key not in lightglues:
            raise WeightsError(f"cannot export {key!r}: exportable models are {', '.join(EXTRACTOR_KEYS + lightglues)}")
    keys = list(dict.fromkeys([*variants, *(lightglue_key_for(v) for v in variants if v in EXTRACTOR_KEYS)]))
    reports = []
    for key in keys:
        source = require_weights(key)
        sha = weights_sha256(source)
        paths = exported_files(out, key)
        t0 = time.perf_counter()
        if not force and _up_to_date(paths, sha):
            reports.append(ExportReport(key, sha, paths, False, 0.0))
            continue
        for p in paths:  # a stale export must not be half-read while it is redone
            p.with_suffix(".json").unlink(missing_ok=True)
        if key in LIGHTGLUE_KEYS.values():
            features = next(f for f, k in LIGHTGLUE_KEYS.items() if k == key)
            files = export_lightglue(features, out, source, sha, key)
        elif key == DISK_WEIGHTS:
            files = export_disk(out, source, sha)
        else:
            files = export_aliked(key, out, source, sha)
        log.info("exported %s (%s) to %s in %.1f s", key, source.name, out, time.perf_counter() - t0)
        reports.append(ExportReport(key, sha, files, True, time.perf_counter() - t0))
    return reports


def _up_to_date(paths: list[Path], sha: str) -> bool:
    for p in paths:
        if not p.is_file():
            return False
        try:
            meta = read_meta(p)
        except WeightsError:
            return False
        if meta.get("format") != EXPORT_FORMAT:
            log.info("%s is of export format %s, not %s: exporting again", p, meta.get("format"), EXPORT_FORMAT)
            return False
        if meta.get("source_sha256") != sha:
            log.info("%s was exported from weights with sha256 %s, not %s: exporting again", p,
                     str(meta.get("source_sha256"))[:12], sha[:12])  # fmt: skip
            return False
    return True


def describe(reports: list[ExportReport]) -> str:
    """One line per exported model."""
    lines = []
    for r in reports:
        what = f"exported in {r.seconds:.1f} s" if r.exported else "up to date (same source sha256), kept"
        lines.append(f"{r.key}: {len(r.files)} file(s) in {r.files[0].parent}, source sha256 {r.source_sha256[:12]}: "
                     f"{what}")
    return "\n".join(lines)


