"""The tile index's codec at 1,000 distinct tiles: ranking recall and cold-start fixes against the memory it takes.

    .venv/bin/python bench/bench_index_codec.py [--codecs SQ8,SQ4,PQ32] [--real-views 100] [--synthetic-views 100]

Runs on the scale benchmark's 1,000-tile map of distinct tiles (``bench/bench_scale.py --build-only`` makes it:
the synthetic ``map40`` in the middle, 946 distractor cells holding the four real satellite areas' 178 tiles and
768 generator-world tiles). For each codec the map's folder is hard-linked into ``bench/out/scale/codec/<codec>``
and indexed there by ``tilegen index --codec`` (the index a user gets), so every codec ranks the same tiles and
caches.

Queries, each extracted once and ranked by every codec's index:

* **real**: views rendered from the real-area tiles of the big map (``render_photo`` of the tile's GeoTIFF: H20T
  camera at 85-95 m, any heading, a few degrees of tilt, gain/gamma/colour cast, blur and noise). Their true
  cells are the big-map cells holding a real tile that contains the view's centre (cells are found by the hard
  link: the cache's inode).
* **synthetic**: the scale benchmark's random views of ``map40`` (its poses, seed 7).

Per codec: the codes' size, the index's recall of a true cell in the top 1 / 3 / 10 (views with >= 8 keypoints),
the recall after the exact re-ranking of the top 10 (its top 3 go to LightGlue), the index search's time with its
lists on disk (as a flight holds them, :mod:`wildnav.index.ondisk`) and in memory (and whether their votes
differ), and, with ``--localize N``, the
fixes of a cold-start ``localize`` (no prior, the index over all 1,000 tiles) on the first N real views. Prints the
table and records it in bench/RESULTS.md, section "index codec".
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

import bench.bench_scale as bs  # noqa: E402
from bench.common import WRONG_M, load_note, record  # noqa: E402

log = logging.getLogger("bench.index_codec")
OUT = bs.OUT / "codec"
BIN = Path(sys.executable).parent
MIN_KEYPOINTS = 8


def codec_folder(big: Path, variant: str) -> Path:
    """``big`` hard-linked into OUT/<variant> (map.json copied) and indexed as ``variant`` says (cached):
    ``CODEC`` or ``CODEC@N`` (``tilegen index --codec CODEC --max-per-tile N``; N defaults to the index's 1,024)."""
    codec, _, per_tile = variant.partition("@")
    folder = OUT / variant.replace("@", "_")
    meta = folder / "features" / bs.CONF / "index.json"
    if meta.is_file():
        saved = json.loads(meta.read_text())
        if saved.get("factory", "").endswith(f",{codec}") and (
                not per_tile or saved.get("settings", {}).get("max_per_tile") == int(per_tile)):
            return folder
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(big, folder, copy_function=os.link, ignore=shutil.ignore_patterns("index*"))
    (folder / "map.json").unlink()
    shutil.copy2(big / "map.json", folder / "map.json")
    extra = ["--max-per-tile", per_tile] if per_tile else []
    subprocess.run([str(BIN / "tilegen"), "index", "--map", str(folder), "--extractor", bs.CONF, "--codec", codec,
                    *extra], check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    return folder


def real_sources(big: Path) -> dict[int, str]:
    """inode of each big-map cache -> the cell's tile id."""
    out = {}
    for p in (big / "features" / bs.CONF).glob("*.npz"):
        out[p.stat().st_ino] = p.stem
    return out


def real_views(big: Path, count: int, seed: int = 5, season: str = "summer",
               ) -> list[tuple[str, np.ndarray, Any, set[str], tuple[float, float]]]:
    """(name, image, metadata, true cells, true lon/lat in the big map) of ``count`` views rendered from the big
    map's real-area tiles (``season``: :func:`wildnav.simulate.change.season_shift` of the view)."""
    from rasterio.transform import Affine

    from wildnav.camera import CameraPose
    from wildnav.geo import to_lonlat
    from wildnav.mapformat import MapFolder
    from wildnav.simulate.change import season_shift

    cells = real_sources(big)
    big_manifest = MapFolder(big).load()
    big_tiles = {t.id: t for t in big_manifest.tiles}
    rng = np.random.default_rng(seed)
    areas = [MapFolder(p) for p in sorted(bs.OUT.glob("area_*")) if (p / "map.json").is_file()]
    if not areas:
        raise SystemExit(f"no real-area maps in {bs.OUT}: run bench/bench_scale.py --build-only with ../shared")
    per_area = -(-count // len(areas))
    views = []
    for area in areas:
        manifest = area.load()
        tiles = [t for t in manifest.tiles if area.cache_path(bs.CONF, t.id).is_file()]
        made = 0
        for tile in rng.permutation(len(tiles)):
            if made >= per_area:
                break
            t = tiles[int(tile)]
            tr = Affine(*t.transform)
            cx, cy = tr * (t.width / 2 + rng.uniform(-130, 130), t.height / 2 + rng.uniform(-100, 100))
            pose = CameraPose(cx, cy, rng.uniform(85, 95), rng.uniform(0, 360), -90.0 + rng.normal(0, 3.0),
                              rng.normal(0, 2.0))  # fmt: skip
            image = bs.render_photo(area.tile_path(t), pose, rng)
            if (image.max(axis=2) < 8).mean() > 0.05:  # the tile's no-data edge in view
                continue
            image = season_shift(image, "winter" if season == "hard" else season)
            if season == "hard":  # winter, and a poor camera: blur, noise, a strong gamma
                image = cv2.GaussianBlur(image, (0, 0), 2.0).astype(np.float32) / 255.0
                image = np.clip(image ** 1.4 + rng.normal(0, 0.03, image.shape), 0, 1)
                image = (image * 255).astype(np.uint8)
            lon, lat = to_lonlat(manifest.crs, cx, cy)
            cell = big_tiles[cells[area.cache_path(bs.CONF, t.id).stat().st_ino]]  # where the big map put tile t
            at = Affine(*cell.transform) * (~tr * (cx, cy))
            truth = tuple(float(v) for v in to_lonlat(big_manifest.crs, *at))
            inside = bs._tiles_containing(manifest, float(lon), float(lat))
            true = {cells[ino] for s in inside if (ino := area.cache_path(bs.CONF, s).stat().st_ino) in cells}
            name = f"{area.root.name}_{t.id}_{season}.jpg"
            views.append((name, image, bs.metadata_for(name, pose, 0.0), true, truth))
            made += 1
    return views[:count]


def synthetic_views(real: Any, big_manifest: Any, count: int) -> list[tuple[str, np.ndarray, Any, set[str], Any]]:
    """The scale benchmark's random views of map40 and their true cells in the big map."""
    world = bs.OUT / "world_map40.tif"
    crs = bs._world_frame(world)[1]
    _, poses = bs.make_poses(real, crs, 0, count)
    rng = np.random.default_rng(99)
    out = []
    for i, pose in enumerate(poses):
        name = f"view_{i:03d}.jpg"
        lonlat = bs._lonlat(crs, pose.east, pose.north)
        out.append((name, bs.render_photo(world, pose, rng), bs.metadata_for(name, pose, 0.0),
                    bs._tiles_containing(big_manifest, *lonlat), lonlat))
    return out


def codes_mb(folder: Path) -> float:
    """The codes and ids of the folder's index as FAISS holds them (MB)."""
    from wildnav.index.meta import faiss_module

    faiss = faiss_module()
    index = faiss.read_index(str(folder / "features" / bs.CONF / "index.faiss"))
    ivf = faiss.extract_index_ivf(index)
    return ivf.ntotal * (ivf.code_size + 8) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--codecs", default="SQ8,SQ4,PQ64,PQ32,SQ8@512",
                    help="FAISS codecs (CODEC or CODEC@MAX_PER_TILE), the first one the baseline")
    ap.add_argument("--real-views", type=int, default=100)
    ap.add_argument("--synthetic-views", type=int, default=100)
    ap.add_argument("--localize", type=int, default=40, help="real views also localized cold (0: none)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    os.environ["WILDNAV_NUM_THREADS"] = str(args.threads)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    from wildnav.features import configure_threads
    from wildnav.geo import distance_m
    from wildnav.index import IndexConfig, TileIndex, set_threads
    from wildnav.mapformat import MapFolder

    configure_threads(args.threads)
    set_threads(args.threads)
    big = bs.OUT / "map1000"
    if not (big / "map.json").is_file():
        raise SystemExit(f"{big} is missing: run bench/bench_scale.py --build-only first")
    load_start = os.getloadavg()[0]
    t_start = time.perf_counter()
    codecs = [c.strip() for c in args.codecs.split(",") if c.strip()]
    folders = {c: codec_folder(big, c) for c in codecs}
    locs = {c: bs.make_localizer(MapFolder(f), index=True, lazy=True) for c, f in folders.items()}
    queries = {"real": real_views(big, args.real_views),
               "real winter": real_views(big, args.real_views, season="winter"),
               "real hard": real_views(big, args.real_views, season="hard"),
               "synthetic": synthetic_views(MapFolder(bs.OUT / "map40"), MapFolder(big).load(), args.synthetic_views)}
    log.info("%d real and %d synthetic views", len(queries["real"]), len(queries["synthetic"]))
    # the same indexes with their lists in memory: the search time against the flight's lists on disk, and its votes
    in_memory = {c: TileIndex.load(MapFolder(f), MapFolder(f).load(), locs[c][1].tile_index.meta.conf,
                                   locs[c][1].tile_index.meta.config_hash, config=IndexConfig(lists_on_disk=False))
                 for c, f in folders.items()}  # fmt: skip
    search_ms: dict[str, dict[str, list[float]]] = {c: {"disk": [], "memory": []} for c in codecs}
    votes_differ = dict.fromkeys(codecs, 0)
    base_loc = locs[codecs[0]][0]
    stats: dict[str, dict[str, dict[str, int]]] = {c: {} for c in codecs}
    for kind, views in queries.items():
        for _name, image, meta, true, _ in views:
            view = base_loc.plan_views(image, meta)[0]
            feats = base_loc.extract_view(view)
            if len(feats) < MIN_KEYPOINTS or not true:
                continue
            for c in codecs:
                rk = locs[c][1]
                s = stats[c].setdefault(kind, {"n": 0, "top1": 0, "top3": 0, "top10": 0, "exact1": 0, "exact3": 0})
                t0 = time.perf_counter()
                scores = rk.tile_index.scores(feats)
                t1 = time.perf_counter()
                scores_in_memory = in_memory[c].scores(feats)
                search_ms[c]["disk"].append(1e3 * (t1 - t0))
                search_ms[c]["memory"].append(1e3 * (time.perf_counter() - t1))
                votes_differ[c] += int(not np.array_equal(scores, scores_in_memory))
                is_true = np.array([t in true for t in rk.tile_index.tile_ids])
                s.setdefault("margins", []).append(float(scores[is_true].max() / max(scores[~is_true].max(), 1e-9)))
                ids = [t for t, _ in rk.tile_index.rank(feats, top_k=10)]
                exact = [x.tile for x in rk.exact(feats, ids)]
                s["n"] += 1
                for k in (1, 3, 10):
                    s[f"top{k}"] += bool(true & set(ids[:k]))
                for k in (1, 3):
                    s[f"exact{k}"] += bool(true & set(exact[:k]))
    fixes: dict[str, list[tuple[str, str, float]]] = {c: [] for c in codecs}
    for name, image, meta, _true, truth in queries["real hard"][: args.localize]:
        for c in codecs:
            res = locs[c][0].localize(image, meta, None, filename=name)
            err = (distance_m(res.guess_longitude, res.guess_latitude, *truth)
                   if res.guess_longitude is not None else float("nan"))  # fmt: skip
            fixes[c].append((name, res.status, err))
    table = format_table(codecs, folders, stats, fixes)
    table += ("\n\n| codec | index search ms, lists on disk (the flight's) / in memory: median of the views "
              "| views whose votes differ |\n|---|---|---|\n")
    table += "\n".join(f"| {c} | {np.median(search_ms[c]['disk']):.0f} / {np.median(search_ms[c]['memory']):.0f} | "
                       f"{votes_differ[c]} of {len(search_ms[c]['disk'])} |" for c in codecs)
    seconds = time.perf_counter() - t_start
    note = (f"`.venv/bin/python bench/bench_index_codec.py --codecs {args.codecs} --real-views {args.real_views} "
            f"--synthetic-views {args.synthetic_views} --localize {args.localize}` "
            f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average {load_start:.1f} at the start, "
            f"{load_note()} at the end; {seconds / 60:.0f} min)")
    print(note)
    print(table)
    base = {n: (s, e) for n, s, e in fixes[codecs[0]]}
    for c in codecs[1:]:
        moved = [(n, base[n], (s, e)) for n, s, e in fixes[c] if base[n][0] != s or
                 (s == "fix" and abs(base[n][1] - e) > 0.1)]  # fmt: skip
        print(f"{c}: {len(moved)} localizations differ from {codecs[0]}: {moved[:8]}")
    (OUT / "results.json").write_text(json.dumps({"stats": stats, "fixes": fixes}, indent=1))
    if not args.no_record:
        record("index codec", note + "\n\n" + table)


def format_table(codecs: list[str], folders: dict[str, Path], stats: dict[str, Any],
                 fixes: dict[str, list[tuple[str, str, float]]]) -> str:
    """The markdown table: per codec, its size, recall on each query kind and the cold-start fixes."""
    kinds = ("real", "real winter", "real hard", "synthetic")
    cols = [f"{k} views: index top-1 / 3 / 10 | {k}: exact top-1 / 3; votes of the true / the best other tile"
            for k in kinds]
    head = ("| codec | codes + ids MB | " + " | ".join(cols)
            + " | cold start on real hard views: fixes, wrong, median error m |")
    lines = [head, "|" + "---|" * (3 + 2 * len(kinds))]

    def pc(s: dict[str, int], k: str) -> str:
        return f"{100.0 * s[k] / max(1, s['n']):.1f}"

    for c in codecs:
        cells = [c, f"{codes_mb(folders[c]):.0f}"]
        for kind in kinds:
            s = stats[c].get(kind, {"n": 0, "top1": 0, "top3": 0, "top10": 0, "exact1": 0, "exact3": 0})
            cells.append(f"{pc(s, 'top1')} / {pc(s, 'top3')} / {pc(s, 'top10')} % (n={s['n']})")
            m = np.array(s.get("margins", [np.nan]))
            cells.append(f"{pc(s, 'exact1')} / {pc(s, 'exact3')} %; margin {np.median(m):.2f} "
                         f"(10th pct. {np.percentile(m, 10):.2f})")
        f = fixes[c]
        ok = [e for _, st, e in f if st == "fix" and e <= WRONG_M]
        wrong = sum(1 for _, st, e in f if st == "fix" and e > WRONG_M)
        cells.append(f"{len(ok) + wrong}/{len(f)}, {wrong}, {np.median(ok):.2f}" if ok else f"0/{len(f)}, {wrong}, -")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
