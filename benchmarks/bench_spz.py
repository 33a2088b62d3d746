"""The .spz export (issue 38) on a scene of the synthetic town: its size
against the .ply, the time to write and read it, and renders of the scene
read back from the .spz against the store's own renders (PSNR) from the
town's test cameras. Prints JSON (and writes it with --out).

    python benchmarks/bench_spz.py --gaussians 100000 --data /tmp/bench_spz

The scene is the town's surfel stand-in of ``--gaussians`` (``fpgs-flow synth
surfels``, SH degree 0), or ``--scene`` (a Gaussian store or a 3DGS .ply, e.g.
a stylised store of the sample pipeline, SH degree 3) seen from the test
cameras of ``--dataset`` (the town it was made from). With
``--splat-transform CLI`` (the ``bin/cli.mjs`` of an npm-installed
@playcanvas/splat-transform) the .spz is also converted back to .ply by
splat-transform and that scene rendered too, e.g.

    python benchmarks/bench_spz.py --scene workspace/run/artifacts/stylize/.../store \\
        --dataset workspace/datasets/sample_city --splat-transform node_modules/@playcanvas/splat-transform/bin/cli.mjs
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _seconds(t0: float) -> float:
    return round(time.perf_counter() - t0, 3)


def _scene_store(a: argparse.Namespace, data: Path, town: Path, facts: dict[str, Any]):  # type: ignore[no-untyped-def]
    """The Gaussian store to export: ``--scene`` (a store, or a .ply
    imported) or the town's surfel scene of ``--gaussians``."""
    from fpgs_flow.gaussians.ply import import_ply
    from fpgs_flow.gaussians.store import GaussianStore, is_gaussian_store

    if a.scene is not None and is_gaussian_store(a.scene):
        return GaussianStore.open(a.scene)
    ply = a.scene or data / f"surfels_{town.name}_{a.gaussians}.ply"
    if not ply.is_file():
        cmd = [sys.executable, "-m", "fpgs_flow.cli", "synth", "surfels", "--dataset", str(town),
               "--gaussians", str(a.gaussians), "--out", str(ply)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        facts["surfels"] = {"command": " ".join(["fpgs-flow", *cmd[3:]]), "seconds": _seconds(t0)}
    return import_ply(ply, data / f"store_{ply.stem}")


def _splat_transform_scene(path: Path):  # type: ignore[no-untyped-def]
    """GaussianTensors of splat-transform's .ply, read by property name.
    Niantic's decoder turns an alpha of 0 or 255 into an infinite logit
    (which import-ply refuses); here it is put half a step inside, as
    read_spz does."""
    from plyfile import PlyData

    from fpgs_flow.gaussians.tensors import GaussianTensors

    v = PlyData.read(str(path))["vertex"].data
    cols = lambda names: np.stack([np.asarray(v[nm], np.float32) for nm in names], axis=1)  # noqa: E731
    k = sum(1 for nm in v.dtype.names if nm.startswith("f_rest_")) // 3
    rest = cols([f"f_rest_{i}" for i in range(3 * k)]) if k else np.zeros((len(v), 0), np.float32)
    edge = float(np.log(254.5 / 0.5))
    return GaussianTensors.from_arrays({
        "means": cols("xyz"), "quats": cols([f"rot_{i}" for i in range(4)]),
        "log_scales": cols([f"scale_{i}" for i in range(3)]),
        "opacity_logits": np.clip(np.asarray(v["opacity"], np.float32), -edge, edge),
        "sh_dc": cols([f"f_dc_{i}" for i in range(3)]), "sh_rest": rest.reshape(len(v), 3, k).transpose(0, 2, 1)})


def _render_all(g, cams: list[dict], backend: str) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    import torch

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render

    out = []
    with torch.no_grad():
        for c in cams:
            cam = Camera(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"], np.asarray(c["cam_to_world"]))
            out.append(render(g, cam, backend=backend).rgb.clamp(0, 1).cpu().numpy())
    return out


def _against(images: list[np.ndarray], reference: list[np.ndarray]) -> dict[str, float]:
    from fpgs_flow.evaluation.metrics import psnr

    values = [psnr(x, r) for x, r in zip(images, reference)]
    return {"mean_psnr_db": round(float(np.mean(values)), 2), "min_psnr_db": round(float(np.min(values)), 2),
            "max_abs_error": round(float(max(np.abs(x - r).max() for x, r in zip(images, reference))), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaussians", type=int, default=100_000, help="surfel scene size (without --scene)")
    ap.add_argument("--scene", type=Path, default=None, help="a Gaussian store or 3DGS .ply instead of surfels")
    ap.add_argument("--dataset", type=Path, default=None, help="the synthetic town of the cameras (default: made in --data)")
    ap.add_argument("--size", default="small", help="town size when it is made here")
    ap.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "bench_spz")
    ap.add_argument("--views", type=int, default=8, help="test cameras rendered (at most)")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--splat-transform", type=Path, default=None, help="bin/cli.mjs of @playcanvas/splat-transform")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()

    from fpgs_flow.gaussians.ply import export_ply
    from fpgs_flow.gaussians.spz import export_spz, read_spz
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.samples.surfels import _read_rgb, dataset_cameras

    data = a.data.resolve()
    data.mkdir(parents=True, exist_ok=True)
    facts: dict[str, Any] = {"cpus": os.cpu_count()}
    town = a.dataset or data / f"town_{a.size}"
    if not (town / "scene.json").is_file():
        from fpgs_flow.samples.city import generate_city

        t0 = time.perf_counter()
        generate_city(town, a.size, 0)
        facts["town_seconds"] = _seconds(t0)
    store = _scene_store(a, data, town, facts)
    facts.update(scene=str(a.scene or "surfels"), town=str(town), gaussians=store.n, sh_degree=store.sh_degree)

    out = data / "out"
    out.mkdir(exist_ok=True)
    ply, ply_bare, spz = out / "scene.ply", out / "scene_no_normals.ply", out / "scene.spz"
    t0 = time.perf_counter()
    export_ply(store, ply)
    facts["ply_seconds"] = _seconds(t0)
    export_ply(store, ply_bare, normals=False)
    t0 = time.perf_counter()
    written = export_spz(store, spz)
    facts["spz_seconds"] = _seconds(t0)
    t0 = time.perf_counter()
    back = read_spz(spz)
    facts["spz_read_seconds"] = _seconds(t0)
    sizes = {"ply_bytes": ply.stat().st_size, "ply_no_normals_bytes": ply_bare.stat().st_size,
             "spz_bytes": spz.stat().st_size}
    facts.update(sizes, spz_version=written.version, fractional_bits=written.fractional_bits, clamped=written.clamped,
                 ply_over_spz=round(sizes["ply_bytes"] / sizes["spz_bytes"], 2),
                 ply_no_normals_over_spz=round(sizes["ply_no_normals_bytes"] / sizes["spz_bytes"], 2))

    cams = dataset_cameras(town, "test")[: a.views]
    t0 = time.perf_counter()
    stored = _render_all(GaussianTensors.from_store(store), cams, a.backend)
    from_spz = _render_all(GaussianTensors.from_arrays(back.fields), cams, a.backend)
    truth = [_read_rgb(town / "images" / c["name"]) for c in cams]
    facts["views"] = [c["name"] for c in cams]
    facts["spz_vs_store"] = _against(from_spz, stored)
    facts["store_vs_ground_truth"] = _against(stored, truth)
    facts["spz_vs_ground_truth"] = _against(from_spz, truth)
    if a.splat_transform is not None:  # the .spz through Niantic's decoder (splat-transform) back to a .ply
        st_ply = out / "splat_transform.ply"
        t1 = time.perf_counter()
        subprocess.run(["node", str(a.splat_transform), "-w", str(spz), str(st_ply)], check=True,
                       stdout=subprocess.DEVNULL)
        facts["splat_transform_seconds"] = _seconds(t1)
        facts["splat_transform_vs_store"] = _against(_render_all(_splat_transform_scene(st_ply), cams, a.backend), stored)
    facts["render_seconds"] = _seconds(t0)
    text = json.dumps(facts, indent=1)
    print(text)
    if a.out is not None:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
