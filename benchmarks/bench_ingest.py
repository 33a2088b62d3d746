"""Ingest throughput on the synthetic `small` city (COLMAP) and drive (KITTI-360).

Prints one JSON object: per dataset the cold ingest time (fresh manifest
folder: every image decoded), the warm re-run time (same folder: unchanged
images are not decoded again), and, as a reference measured in the same run,
the time to merely decode every image once with OpenCV. Target: cold ingest
of each `small` dataset under 30 s on 2 cores.

    .venv/bin/python benchmarks/bench_ingest.py [--data DIR] [--size small]

Datasets are generated into --data (default a temporary folder) when absent.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def _decode_all(files: list[Path]) -> float:
    import cv2

    t = time.perf_counter()
    for f in files:
        if cv2.imread(str(f), cv2.IMREAD_UNCHANGED) is None:
            raise RuntimeError(f"{f}: unreadable")
    return time.perf_counter() - t


def _bench(name: str, reader: str, root: Path, work: Path, image_glob: str, **opts) -> dict:
    from fpgs_flow.data.ingest import ingest

    out = work / f"manifest_{name}"
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    m = ingest(reader, root, out, **opts)
    cold = time.perf_counter() - t
    t = time.perf_counter()
    m2 = ingest(reader, root, out, **opts)
    warm = time.perf_counter() - t
    images = sorted(root.glob(image_glob))
    ref = _decode_all(images)
    return {
        "dataset": name,
        "reader": reader,
        "frames": m.n_frames,
        "images_on_disk": len(images),
        "objects_rows": m.objects.num_rows if m.objects is not None else 0,
        "points": m.points.num_rows if m.points is not None else 0,
        "cold_ingest_s": round(cold, 3),
        "warm_reingest_s": round(warm, 3),
        "warm_images_decoded": m2.info["images_decoded"],
        "reference_decode_all_images_s": round(ref, 3),
        "cold_over_reference": round(cold / ref, 2) if ref > 0 else None,
        "target_s": 30.0,
        "meets_target": cold < 30.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="folder holding (or receiving) the generated datasets")
    ap.add_argument("--size", default="small", choices=["tiny", "small", "medium"])
    args = ap.parse_args()

    import os

    from fpgs_flow.samples.city import generate_city
    from fpgs_flow.samples.drive import SEQUENCE, generate_drive

    tmp = None
    data = args.data
    if data is None:
        tmp = tempfile.mkdtemp(prefix="bench_ingest_")
        data = Path(tmp)
    data.mkdir(parents=True, exist_ok=True)
    gen = {}
    city, drive = data / f"city_{args.size}", data / f"drive_{args.size}"
    if not (city / "scene.json").is_file():
        t = time.perf_counter()
        generate_city(city, args.size, 0)
        gen["city_generate_s"] = round(time.perf_counter() - t, 2)
    if not (drive / "drive.json").is_file():
        t = time.perf_counter()
        generate_drive(drive, args.size, 0)
        gen["drive_generate_s"] = round(time.perf_counter() - t, 2)
    work = Path(tempfile.mkdtemp(prefix="bench_ingest_out_"))
    try:
        results = [
            _bench("city", "colmap", city, work, "images/*.png"),
            _bench("drive", "kitti360", drive, work, f"data_2d_raw/{SEQUENCE}/image_0*/data_rect/*.png", sequence=SEQUENCE),
        ]
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"benchmark": "ingest", "size": args.size, "cpus": os.cpu_count(), **gen, "results": results}, indent=1))


if __name__ == "__main__":
    main()
