"""Streamed LOD export (issue 38): ``lod-meta.json`` and compressed .ply
files, checked against the store within the format's quantisation
through our reader and through @playcanvas/splat-transform, and the meta
file read by the PlayCanvas engine's own LOD reader (the engine is
splat-transform's peer dependency; both from npm, skipped with the reason
where node or npm is missing)."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from support.export_pipelines import export_project
from support.splat_transform import convert, engine_sources, ply_fields
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.compressed_ply import CHUNK, SH_C0, read_compressed_ply
from fpgs_flow.gaussians.lod import META_NAME, export_lod, importance
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.tensors import GaussianTensors

LEVELS = 3


def _scene(n: int = 3000, degree: int = 3, seed: int = 0, extent: float = 30.0) -> GaussianTensors:
    """Random Gaussians with a zero and a negative-w quaternion in the first rows."""
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    quats[0] = 0.0
    quats[1] = [-0.9, 0.1, -0.3, 0.2]
    sh = (rng.normal(size=(n, (degree + 1) ** 2, 3)) * 0.3).astype(np.float32)
    sh[:, 0] *= 3.0
    return GaussianTensors(means=torch.tensor(rng.uniform(-extent, extent, (n, 3)).astype(np.float32)),
                           quats=torch.tensor(quats), log_scales=torch.tensor(rng.uniform(-6, 1, (n, 3)).astype(np.float32)),
                           opacity_logits=torch.tensor((rng.normal(size=n) * 3).astype(np.float32)), sh=torch.tensor(sh))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> GaussianStore:
    return _scene().to_store(tmp_path_factory.mktemp("lod") / "scene.zarr", chunk_rows=1024)


@pytest.fixture(scope="module")
def lod(store, tmp_path_factory):
    """A small-chunked export: several leaves and several files a level."""
    out = tmp_path_factory.mktemp("lod_out") / "lod"
    return out, export_lod(store, out, levels=LEVELS, keep=0.5, chunk_count=600, chunk_extent=15.0, keep_rows=True)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def _unit(q: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(norm > 0, q / np.maximum(norm, 1e-30), np.array([1.0, 0, 0, 0]))


def _block_span(values: np.ndarray) -> np.ndarray:
    """Each row's 256-block range (max - min), per column: the block's step."""
    n = len(values)
    pad = np.concatenate([values, np.repeat(values[-1:], -n % CHUNK, axis=0)]).reshape(-1, CHUNK, values.shape[1])
    return np.repeat(pad.max(axis=1) - pad.min(axis=1), CHUNK, axis=0)[:n]


def assert_within_quantisation(got: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> None:
    """``got`` (a compressed .ply read back) equals the store rows ``ref``
    within half a step of each attribute (plus float slack): 11 10 11 bits
    over the block's range for positions and log scales, 8 bits for the
    colours over theirs and for the alpha, 10 bits a rotation component,
    8/256 an SH coefficient."""
    steps = np.array([2047.0, 1023.0, 2047.0])
    for name in ("means", "log_scales"):
        span = _block_span(ref[name].astype(np.float64))
        assert (np.abs(got[name] - ref[name]) <= 0.5 * span / steps + 1e-5 * (1 + span)).all(), name
    colour = ref["sh_dc"].astype(np.float64) * SH_C0 + 0.5
    span = _block_span(colour)
    assert (np.abs(got["sh_dc"] * SH_C0 + 0.5 - colour) <= 0.5 * span / 255 + 1e-5).all()
    assert np.abs(_sigmoid(got["opacity_logits"]) - _sigmoid(ref["opacity_logits"])).max() <= 0.5 / 255 + 1e-6
    assert 1.0 - np.abs((_unit(got["quats"]) * _unit(ref["quats"])).sum(axis=1)).min() <= 2e-5
    if ref["sh_rest"].shape[1]:
        assert np.abs(got["sh_rest"] - np.clip(ref["sh_rest"], -4, 4)).max() <= 4 / 256 + 1e-6


def _leaves(node: dict) -> list[dict]:
    return [node] if "lods" in node else [leaf for c in node["children"] for leaf in _leaves(c)]


def _vertex_count(path: Path) -> int:
    with open(path, "rb") as f:
        header = f.read(4096).split(b"end_header")[0].decode()
    return next(int(ln.split()[2]) for ln in header.splitlines() if ln.startswith("element vertex"))


# ----------------------------------------------------------------------------- own reader, no npm


def test_levels_are_nested_and_decreasing(store, lod):
    out, result = lod
    assert result.counts[0] == store.n and all(a > b for a, b in zip(result.counts, result.counts[1:]))
    assert result.leaves > 4 and len(result.files) > LEVELS
    by_level = [np.concatenate([r for f, r in zip(result.files, result.rows) if f.startswith(f"{lv}_")])
                for lv in range(LEVELS)]
    assert np.array_equal(np.sort(by_level[0]), np.arange(store.n))  # level 0: every Gaussian once
    for finer, coarser, count in zip(by_level, by_level[1:], result.counts[1:]):
        assert len(coarser) == count and len(np.unique(coarser)) == count and np.isin(coarser, finer).all()
    # each leaf keeps ceil(n * 0.5^level), its most important first
    meta = json.loads((out / META_NAME).read_text())
    score = importance(store.read(["log_scales"])["log_scales"], store.read(["opacity_logits"])["opacity_logits"])
    for leaf in _leaves(meta["tree"]):
        full = leaf["lods"]["0"]["count"]
        rows = [result.rows[leaf["lods"][str(lv)]["file"]][leaf["lods"][str(lv)]["offset"]:][:leaf["lods"][str(lv)]["count"]]
                for lv in range(LEVELS)]
        for lv in range(1, LEVELS):
            assert len(rows[lv]) == max(1, math.ceil(full * 0.5 ** lv))
            dropped = np.setdiff1d(rows[0], rows[lv])
            assert not len(dropped) or score[rows[lv]].min() >= score[dropped].max()


def test_meta_file_is_what_the_reader_expects(store, lod):
    out, result = lod
    meta = json.loads((out / META_NAME).read_text())
    assert meta["version"] == 1 and meta["lodLevels"] == LEVELS and meta["counts"] == result.counts
    assert meta["count"] == sum(result.counts) and meta["filenames"] == result.files
    sizes = [_vertex_count(out / name) for name in meta["filenames"]]
    # the leaves' ranges tile every file exactly, each file holding one level
    spans: dict[int, list[tuple[int, int]]] = {}
    for leaf in _leaves(meta["tree"]):
        assert set(leaf["lods"]) == {str(lv) for lv in range(LEVELS)}
        for lv, entry in leaf["lods"].items():
            assert meta["filenames"][entry["file"]].startswith(f"{lv}_") and entry["count"] > 0
            spans.setdefault(entry["file"], []).append((entry["offset"], entry["count"]))
        rows = result.rows[leaf["lods"]["0"]["file"]][leaf["lods"]["0"]["offset"]:][:leaf["lods"]["0"]["count"]]
        means = store.read(["means"])["means"][rows]
        assert (means >= np.array(leaf["bound"]["min"]) - 1e-4).all() and (means <= np.array(leaf["bound"]["max"]) + 1e-4).all()
        assert np.ptp(means, axis=0).max() <= 15.0 and len(rows) <= 600
    for file, ranges in spans.items():
        ranges.sort()
        assert ranges[0][0] == 0 and all(a + n == b for (a, n), (b, _) in zip(ranges, ranges[1:]))
        assert ranges[-1][0] + ranges[-1][1] == sizes[file] == len(result.rows[file])


def test_files_read_back_within_quantisation(store, lod):
    out, result = lod
    ref = store.read()
    for name, rows in zip(result.files, result.rows):
        assert_within_quantisation(read_compressed_ply(out / name), {k: v[rows] for k, v in ref.items()})
    assert result.bytes == sum(p.stat().st_size for p in out.iterdir())


def test_degree_0_and_one_leaf(tmp_path):
    dc = _scene(700, degree=0, seed=1).to_store(tmp_path / "dc.zarr")
    result = export_lod(dc, tmp_path / "lod", levels=2, chunk_extent=1000.0, keep_rows=True)
    assert result.counts == [700, 350] and result.leaves == 1 and result.files == ["0_0.compressed.ply", "1_0.compressed.ply"]
    back = read_compressed_ply(tmp_path / "lod" / "0_0.compressed.ply")
    assert back["sh_rest"].shape == (700, 0, 3)
    assert_within_quantisation(back, {k: v[result.rows[0]] for k, v in dc.read().items()})


def test_bad_input_names_the_store_or_value(tmp_path):
    g = _scene(300, seed=2)
    g.means[41, 2] = float("nan")
    bad = g.to_store(tmp_path / "bad.zarr")
    with pytest.raises(UserInputError, match="bad.zarr: means of Gaussian 41 is not finite"):
        export_lod(bad, tmp_path / "lod")
    with pytest.raises(UserInputError, match="levels 0"):
        export_lod(bad, tmp_path / "lod", levels=0)
    with pytest.raises(UserInputError, match="keep 1.5"):
        export_lod(bad, tmp_path / "lod", keep=1.5)


def test_cli_export_lod(store, tmp_path):
    out = tmp_path / "lod"
    res = CliRunner().invoke(app, ["export", store.path, "--lod", str(out), "--lod-levels", "3"])
    assert res.exit_code == 0, res.output
    meta = json.loads((out / META_NAME).read_text())
    assert f"wrote 3 levels ({', '.join(map(str, meta['counts']))} Gaussians)" in res.output
    assert meta["counts"][0] == store.n and not list(tmp_path.glob(".lod*"))
    res = CliRunner().invoke(app, ["export", store.path, "--lod", str(out), "--lod-levels", "2"])
    assert res.exit_code == 0 and json.loads((out / META_NAME).read_text())["lodLevels"] == 2  # our folder: replaced
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    res = CliRunner().invoke(app, ["export", store.path, "--lod", str(other)])
    assert res.exit_code != 0 and "refusing to write over it" in res.output and (other / "notes.txt").exists()
    g = _scene(200, seed=3)
    g.log_scales[9, 0] = float("inf")
    bad = g.to_store(tmp_path / "bad.zarr")
    res = CliRunner().invoke(app, ["export", bad.path, "--lod", str(tmp_path / "bad_lod")])
    assert res.exit_code == 1 and "log_scales of Gaussian 9 is not finite" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "bad_lod").exists() and not list(tmp_path.glob(".bad_lod*"))


# ----------------------------------------------------------------------------- the export_lod stage


def test_pipeline_publishes_the_lod_folder_per_style(tmp_path):
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    pipeline = export_project(tmp_path, 900, "{name: lod, uses: export_lod, partition: style, inputs: {store: scene.store}, "
                          "params: {levels: 3, chunk_count: 256, chunk_extent: 4.0}}", "outputs/lod_{style}: lod.lod")
    result = run_pipeline(load_pipeline(pipeline))
    assert result.ok, result.statuses
    for style in ("red", "blue"):
        published = tmp_path / "outputs" / f"lod_{style}"
        assert published.is_symlink()
        meta = json.loads((published / META_NAME).read_text())
        assert meta["counts"][0] == 900 and meta["counts"][0] > meta["counts"][1] > meta["counts"][2] >= 225
        assert len(meta["filenames"]) > 3
        for name in meta["filenames"]:
            assert read_compressed_ply(published / name)["means"].shape[1] == 3
    again = run_pipeline(load_pipeline(pipeline))
    assert not again.ids("executed")  # cached: nothing is written twice


# ----------------------------------------------------------------------------- splat-transform and the engine (npm)


def test_splat_transform_reads_each_file(store, lod, tmp_path, splat_transform):
    """Every file converted to .ply by splat-transform (its own compressed
    .ply decoder) is the store within quantisation, in our row order, and
    what our reader decodes."""
    out, result = lod
    ref = store.read()
    for name, rows in zip(result.files, result.rows):
        ply = tmp_path / f"{name}.ply"
        convert(splat_transform, out / name, ply)
        theirs = ply_fields(ply)
        assert_within_quantisation(theirs, {k: v[rows] for k, v in ref.items()})
        ours = read_compressed_ply(out / name)
        for field in ("means", "log_scales", "sh_dc", "sh_rest"):
            assert np.abs(theirs[field] - ours[field]).max() <= 1e-4, (name, field)


ENGINE_SCRIPT = """\
import { readFileSync } from 'node:fs';
import { pathToFileURL } from 'node:url';
const [src, meta] = process.argv.slice(2);
const { GSplatOctree } = await import(pathToFileURL(src + '/scene/gsplat-unified/gsplat-octree.js').href);
const octree = new GSplatOctree(meta, JSON.parse(readFileSync(meta, 'utf8')));
console.log(JSON.stringify({ lodLevels: octree.lodLevels, files: octree.files,
    nodes: octree.nodes.map(n => n.lods.map(l => [l.fileIndex, l.offset, l.count])) }));
"""


@pytest.mark.parametrize("levels, extent", [(LEVELS, 15.0), (2, 1000.0)])
def test_playcanvas_engine_reads_the_meta(store, tmp_path, splat_transform, levels, extent):
    """The engine's own LOD reader (GSplatOctree, as the SuperSplat viewer
    streams with it) takes our meta file: it finds every file at its
    level, and over its nodes each level's ranges are disjoint, inside
    their files and hold all of the level's Gaussians."""
    out = tmp_path / "lod"
    result = export_lod(store, out, levels=levels, chunk_count=600, chunk_extent=extent)
    script = tmp_path / "octree.mjs"
    script.write_text(ENGINE_SCRIPT)
    proc = subprocess.run(["node", str(script), str(engine_sources(splat_transform)), str(out / META_NAME)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    octree = json.loads(proc.stdout)
    assert octree["lodLevels"] == levels
    assert [(Path(f["url"]).name, f["lodLevel"]) for f in octree["files"]] == \
        [(name, int(name.split("_")[0])) for name in result.files]
    sizes = [_vertex_count(out / name) for name in result.files]
    for level in range(levels):
        held = sorted((f, o, n) for node in octree["nodes"] for f, o, n in [node[level]] if f >= 0)
        assert sum(n for _, _, n in held) == result.counts[level]
        assert all(octree["files"][f]["lodLevel"] == level and o + n <= sizes[f] for f, o, n in held)
        assert all(a[0] != b[0] or a[1] + a[2] <= b[1] for a, b in zip(held, held[1:]))


def test_slabs_give_the_same_file(store, tmp_path):
    """Packed a slab at a time or whole, in any row order: the same bytes."""
    from fpgs_flow.gaussians.compressed_ply import write_compressed_ply

    f = store.read()
    rows = np.random.default_rng(4).permutation(store.n)[:1000]
    sizes = [write_compressed_ply(f, tmp_path / f"{slab}.ply", rows, slab=slab) for slab in (256, 700, 1 << 20)]
    files = {(tmp_path / f"{slab}.ply").read_bytes() for slab in (256, 700, 1 << 20)}  # 700: 512 a slab
    assert len(set(sizes)) == 1 and len(files) == 1


def test_engine_renders_the_levels_in_chromium(tmp_path, splat_transform):
    """The PlayCanvas engine streams our LOD and draws it: with its default
    budget (1M splats) all of level 0, as its render of the store's .ply
    within the compressed .ply's quantisation; with a 6,000-splat budget
    coarser levels, a sparser picture of the same scene."""
    from support.engine_page import render

    from fpgs_flow.gaussians.ply import export_ply

    rng = np.random.default_rng(5)
    n = 20_000
    sh = (rng.normal(size=(n, 16, 3)) * 0.1).astype(np.float32)
    sh[:, 0] = rng.uniform(-1.5, 1.5, (n, 3))
    g = GaussianTensors(means=torch.tensor(rng.uniform(-4, 4, (n, 3)).astype(np.float32)),
                        quats=torch.tensor(rng.normal(size=(n, 4)).astype(np.float32)),
                        log_scales=torch.tensor(rng.uniform(-4, -2, (n, 3)).astype(np.float32)),
                        opacity_logits=torch.tensor((rng.normal(size=n) + 1).astype(np.float32)), sh=torch.tensor(sh))
    scene = g.to_store(tmp_path / "scene.zarr")
    result = export_lod(scene, tmp_path / "lod", levels=3, chunk_count=4096, chunk_extent=2.0)
    assert result.leaves > 50 and result.counts[2] < 6_000 < result.counts[1]
    export_ply(scene, tmp_path / "scene.ply")
    build = engine_sources(splat_transform).parents[1] / "playcanvas.mjs"
    ply = render(build, tmp_path, "scene.ply", (0.0, 0.0, 12.0))
    full = render(build, tmp_path, f"lod/{META_NAME}", (0.0, 0.0, 12.0))
    coarse = render(build, tmp_path, f"lod/{META_NAME}", (0.0, 0.0, 12.0), budget=6_000)

    def psnr(a: np.ndarray, b: np.ndarray) -> float:
        return float(10 * np.log10(1.0 / max(float(np.mean((a - b) ** 2)), 1e-12)))

    assert ply.mean() > 0.1  # the scene is in view
    assert psnr(full, ply) > 40.0
    assert 12.0 < psnr(coarse, ply) < 30.0 and coarse.mean() < full.mean()
