"""Scenes trained elsewhere (issue 20 item 1): SH rotation, .ply import, nerfstudio's frame,
the registration check, and the ``import_scene`` stage in a pipeline that stylises with semantics."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.importers import (
    Similarity,
    import_scene,
    nerfstudio_to_dataset,
)
from fpgs_flow.gaussians.layout import SH_C0
from fpgs_flow.gaussians.ply import export_ply
from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.render.sh import eval_sh
from fpgs_flow.gaussians.sh_rotation import rotate_sh_rest
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.synthetic import random_gaussians
from fpgs_flow.gaussians.tensors import GaussianTensors

FIELDS = ["means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"]


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10 * torch.log10(((a.double() - b.double()) ** 2).mean().clamp_min(1e-20)))


# ---------------------------------------------------------------------------
# SH rotation


def _eval(sh: np.ndarray, dirs: np.ndarray, degree: int) -> np.ndarray:
    return eval_sh(torch.from_numpy(sh).double(), torch.from_numpy(dirs).double(), degree).numpy()


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_rotated_sh_evaluate_as_the_old_ones_along_rotated_directions(degree):
    k = (degree + 1) ** 2
    sh = np.random.default_rng(degree).normal(size=(64, k, 3)).astype(np.float32)
    dirs = np.random.default_rng(7).normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    reflection = np.diag([1.0, -1.0, 1.0])
    for r in [Rotation.random(random_state=s).as_matrix() for s in range(3)] + [reflection @ Rotation.random(random_state=9).as_matrix()]:
        moved = np.concatenate([sh[:, :1], rotate_sh_rest(sh[:, 1:], r)], axis=1)
        # colour along d in the rotated scene == colour along R^T d before
        np.testing.assert_allclose(_eval(moved, dirs, degree), _eval(sh, dirs @ r, degree), atol=1e-5)
    assert not np.allclose(_eval(moved, dirs, degree), _eval(sh, dirs, degree), atol=1e-3)  # it did change


def test_sh_rotations_compose_and_refuse_non_rotations():
    rest = np.random.default_rng(0).normal(size=(32, 15, 3)).astype(np.float32)
    r1, r2 = Rotation.random(random_state=1).as_matrix(), Rotation.random(random_state=2).as_matrix()
    np.testing.assert_allclose(rotate_sh_rest(rotate_sh_rest(rest, r1), r2), rotate_sh_rest(rest, r2 @ r1), atol=1e-5)
    np.testing.assert_allclose(rotate_sh_rest(rest, np.eye(3)), rest, atol=1e-6)
    np.testing.assert_allclose(rotate_sh_rest(rotate_sh_rest(rest, r1), r1.T), rest, atol=1e-5)
    pytest.raises(ValueError, rotate_sh_rest, rest, 2 * np.eye(3)).match("not orthogonal")
    assert rotate_sh_rest(np.zeros((4, 0, 3), np.float32), r1).shape == (4, 0, 3)


# ---------------------------------------------------------------------------
# .ply import: any property order, extra properties, SH degree 0..3


def _shuffled_ply(src: Path, dst: Path, seed: int) -> None:
    """``src`` rewritten with its properties in a random order plus extra ones."""
    from plyfile import PlyData, PlyElement

    vert = PlyData.read(str(src))["vertex"].data
    names = list(vert.dtype.names)
    np.random.default_rng(seed).shuffle(names)
    out = np.empty(len(vert), dtype=[(n, "f4") for n in names] + [("segment_id", "u1"), ("confidence", "f4")])
    for n in names:
        out[n] = vert[n]
    out["segment_id"], out["confidence"] = 7, 0.5  # extra properties, one not a float
    PlyData([PlyElement.describe(out, "vertex")]).write(str(dst))


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_ply_import_reads_by_name_any_order_extra_properties_and_sh_degree(tmp_path, degree):
    g = random_gaussians(300, sh_degree=degree, seed=degree)
    original = g.to_store(tmp_path / "orig")
    for fmt, normals in (("inria", True), ("gsplat", False)):
        export_ply(original, tmp_path / f"{fmt}.ply", normals=normals)
        _shuffled_ply(tmp_path / f"{fmt}.ply", tmp_path / f"{fmt}_shuffled.ply", seed=degree)
        res = import_scene(tmp_path / f"{fmt}_shuffled.ply", tmp_path / f"{fmt}_store", fmt)
        assert (res.n, res.sh_degree, res.sh_rotated, res.frame) == (300, degree, False, None)
        got, want = res.store.read(FIELDS), original.read(FIELDS)
        for f in FIELDS:
            np.testing.assert_array_equal(got[f], want[f], err_msg=f"{fmt} {f}")
        assert res.store.attrs["imported"] == {"format": fmt, "sh_rotated": False, "transforms": None}


def test_import_errors_are_one_line_and_name_the_file(tmp_path):
    g = random_gaussians(10, sh_degree=1).to_store(tmp_path / "s")
    export_ply(g, tmp_path / "a.ply")
    bad = tmp_path / "dataparser_transforms.json"
    cases = [("{not json", "not a JSON file"), (json.dumps({"transform": [[1, 0, 0]], "scale": 1.0}), "field 'transform'"),
             (json.dumps({"transform": np.eye(4)[:3].tolist(), "scale": -2}), "field 'scale'"),
             (json.dumps({"transform": (2 * np.eye(4))[:3].tolist(), "scale": 1}), "not a rotation"),
             (json.dumps({"scale": 1}), "needs 'transform' and 'scale'")]
    for text, what in cases:
        bad.write_text(text)
        with pytest.raises(UserInputError) as err:
            import_scene(tmp_path / "a.ply", tmp_path / "o", "nerfstudio", bad)
        assert what in str(err.value) and str(bad) in str(err.value) and "\n" not in str(err.value)
    pytest.raises(UserInputError, import_scene, tmp_path / "a.ply", tmp_path / "o", "inria", bad).match("nerfstudio exports only")
    pytest.raises(FileNotFoundError, import_scene, tmp_path / "a.ply", tmp_path / "o", "nerfstudio",
                  tmp_path / "missing.json").match("missing.json")


# ---------------------------------------------------------------------------
# nerfstudio's frame


def _similarity(seed: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    """A known rotation, translation and scale (nerfstudio-like: shrinks)."""
    return Rotation.random(random_state=seed).as_matrix(), np.array([0.4, -1.5, 2.0]), 0.05


def _write_nerfstudio(store: GaussianStore, folder: Path, rot: np.ndarray, trans: np.ndarray, scale: float) -> tuple[Path, Path]:
    """The store moved into nerfstudio's frame ``x_ns = scale (R x + t)``,
    exported as a .ply, with its dataparser_transforms.json."""
    folder.mkdir(parents=True, exist_ok=True)
    forward = Similarity(rot, scale * trans, scale)
    moved = store.copy_to(folder / "ns_store", overrides={f: (lambda s, e, c, f=f: forward.apply(c)[f])
                                                          for f in ("means", "log_scales", "quats", "sh_rest")})
    export_ply(moved, folder / "splat.ply")
    tf = folder / "dataparser_transforms.json"
    tf.write_text(json.dumps({"transform": np.concatenate([rot, trans[:, None]], 1).tolist(), "scale": scale}))
    return folder / "splat.ply", tf


def _moved_camera(cam: Camera, rot: np.ndarray, trans: np.ndarray, scale: float) -> Camera:
    c2w = cam.cam_to_world.copy()
    c2w[:3, :3] = rot @ c2w[:3, :3]
    c2w[:3, 3] = scale * (rot @ c2w[:3, 3] + trans)
    return Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, c2w)


def test_moving_scene_and_camera_together_renders_the_same_and_import_maps_back(tmp_path):
    g = random_gaussians(400, sh_degree=3, seed=1, extent=1.0)
    g.sh[:, 1:] *= 3  # strong view-dependent colour: a wrong SH rotation shows
    store = g.to_store(tmp_path / "orig")
    rot, trans, scale = _similarity()
    ply, tf = _write_nerfstudio(store, tmp_path / "ns", rot, trans, scale)
    cam = Camera.look_at((0.3, -0.5, -3.2), (0, 0, 0), width=64, height=48)
    with torch.no_grad():
        want = render(g, cam).rgb
        # the forward map on its own: the moved scene seen by the moved camera is the same image
        moved = GaussianTensors.from_store(tmp_path / "ns" / "ns_store")
        assert psnr(render(moved, _moved_camera(cam, rot, trans, scale)).rgb, want) >= 50
        no_sh = GaussianTensors.from_store(tmp_path / "ns" / "ns_store")
        no_sh.sh[:, 1:] = torch.from_numpy(store.read(["sh_rest"])["sh_rest"])  # unrotated SH: visibly wrong
        assert psnr(render(no_sh, _moved_camera(cam, rot, trans, scale)).rgb, want) < 35
    res = import_scene(ply, tmp_path / "back", "nerfstudio", tf)
    assert res.sh_rotated and res.sh_degree == 3
    back, orig = res.store.read(FIELDS), store.read(FIELDS)
    for f in ("means", "log_scales", "sh_rest"):
        np.testing.assert_allclose(back[f], orig[f], atol=2e-4, err_msg=f)
    unit = [q / np.linalg.norm(q, axis=1, keepdims=True) for q in (back["quats"], orig["quats"])]
    np.testing.assert_allclose(np.abs((unit[0] * unit[1]).sum(1)), 1.0, atol=1e-5)  # the same rotations (q ~ -q)
    with torch.no_grad():
        assert psnr(render(GaussianTensors.from_store(res.store), cam).rgb, want) >= 50


def test_applied_transform_is_undone_after_the_dataparser_transform(tmp_path):
    applied = tmp_path / "transforms.json"  # ns-process-data's axis swap for COLMAP data
    a = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])
    applied.write_text(json.dumps({"applied_transform": a.tolist(), "frames": []}))
    rot, trans, scale = _similarity()
    tf = tmp_path / "dataparser_transforms.json"
    tf.write_text(json.dumps({"transform": np.concatenate([rot, trans[:, None]], 1).tolist(), "scale": scale}))
    x = np.random.default_rng(0).normal(size=(5, 3))
    x_ns = scale * ((x @ a[:, :3].T + a[:, 3]) @ rot.T + trans)  # COLMAP -> transforms.json -> nerfstudio
    sim = nerfstudio_to_dataset(tf, applied)
    np.testing.assert_allclose(sim.scale * x_ns @ sim.rotation.T + sim.translation, x, atol=1e-9)
    no_applied = nerfstudio_to_dataset(tf)
    assert not np.allclose(no_applied.scale * x_ns @ no_applied.rotation.T + no_applied.translation, x, atol=1e-3)


def test_dataset_manifest_scene_block(tmp_path):
    import stages._dimensions  # noqa: F401  (registers the dataset loader and its unkeyed names)
    from fpgs_flow.data.dataset_spec import load_dataset_spec
    from fpgs_flow.engine.partitions import dataset_identity

    (tmp_path / "data").mkdir()
    base = "name: x\nreader: colmap\nroot: data\n"
    (tmp_path / "a.yaml").write_text(base)
    assert "scene" not in load_dataset_spec(tmp_path / "a.yaml")  # keys of manifests without one unchanged
    (tmp_path / "b.yaml").write_text(base + "scene: {ply: trained/s.ply, format: nerfstudio, transforms: t/d.json}\n")
    spec = load_dataset_spec(tmp_path / "b.yaml")
    assert spec["scene"] == {"ply": str(tmp_path / "trained" / "s.ply"), "format": "nerfstudio",
                             "transforms": str(tmp_path / "t" / "d.json")}
    assert dataset_identity(spec)["scene"] == {"format": "nerfstudio"}  # where the files are is not keyed
    (tmp_path / "c.yaml").write_text(base + "scene: {ply: s.ply, format: splat}\n")
    with pytest.raises(UserInputError, match=r"c.yaml line 4: field 'scene.format'"):
        load_dataset_spec(tmp_path / "c.yaml")


# ---------------------------------------------------------------------------
# The Must-show: a tiny city's scene moved into nerfstudio's frame, imported
# by a pipeline, stylised with semantics; without its transforms, refused.


def splatted_scene(root: Path, manifest: Path, stride: int = 2) -> GaussianTensors:
    """A trained-like scene of a synthetic city: every other training view's
    pixels splatted at their depth (sky far away), with small random SH of
    degree 3 so that rotating them matters."""
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.recon.views import load_image

    m = load_manifest(manifest)
    rng = np.random.default_rng(0)
    means, log_scales, colors = [], [], []
    for r in m.frame_rows("train")[::2]:
        cam = Camera.from_row(r)
        img = load_image(m.image_file(r), cam, None, 1.0)
        v, u = np.mgrid[0:cam.height:stride, 0:cam.width:stride]
        z = np.load(root / "depths" / f"{Path(r['image_path']).stem}.npy")[v, u].astype(np.float64)
        z = np.where(z > 0, z, 150.0)
        pts = np.stack([(u + 0.5 - cam.cx) / cam.fx * z, (v + 0.5 - cam.cy) / cam.fy * z, z, np.ones_like(z)], -1)
        means.append((pts.reshape(-1, 4) @ cam.cam_to_world.T)[:, :3])
        log_scales.append(np.log(z.reshape(-1) * stride / cam.fx * 0.4))
        colors.append(img[v, u].reshape(-1, 3))
    n = sum(len(x) for x in means)
    sh = np.zeros((n, 16, 3), np.float32)
    sh[:, 0] = (np.concatenate(colors) - 0.5) / SH_C0
    sh[:, 1:] = rng.normal(0, 0.03, (n, 15, 3))
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return GaussianTensors(means=f32(np.concatenate(means)), quats=f32(rng.normal(size=(n, 4))),
                           log_scales=f32(np.repeat(np.concatenate(log_scales)[:, None], 3, 1)),
                           opacity_logits=torch.full((n,), 5.0), sh=torch.from_numpy(sh))


PIPELINE = """\
workspace: ws
dataset: city.yaml
styles: {{sunset: ["{refs}"]}}
stages:
  - {{name: ingest, uses: ingest}}
  - {{name: import_scene, uses: import_scene, inputs: {{manifest: ingest.manifest}}}}
  - {{name: features, uses: features, inputs: {{manifest: ingest.manifest}}, params: {{encoder: {{name: labels}}}}}}
  - name: autoencoder
    uses: autoencoder
    inputs: {{features: features}}
    params: {{epochs: 1, min_steps: 30, pixels_per_frame: 1024, max_pixels_per_step: 1024}}
  - name: lift
    uses: lift
    inputs: {{gaussians: import_scene.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}}
    params: {{method: average, debug: false}}
  - {{name: scene_cache, uses: style_scene_cache, inputs: {{store: lift.store, autoencoder: autoencoder}}}}
  - {{name: dictionary, uses: style_dictionary, partition: style, params: {{encoder: {{name: labels}}, clusters: 4}}}}
  - name: stylize
    uses: stylize
    partition: style
    inputs: {{store: lift.store, dictionary: dictionary, scene_cache: scene_cache}}
    params: {{iterations: 1}}
"""


def _dataset_yaml(project: Path, root: Path, transforms: bool) -> None:
    tf = "\n  transforms: trained/dataparser_transforms.json" if transforms else ""
    (project / "city.yaml").write_text(
        f"name: tiny_city\nreader: colmap\nroot: {os.path.relpath(root, project)}\ntest_every: 8\n"
        f"scene:\n  ply: trained/splat.ply\n  format: nerfstudio{tf}\n")


@pytest.fixture(scope="module")
def city_scene(tiny_city, tmp_path_factory):
    """The tiny city ingested, and its splatted scene as a store."""
    from fpgs_flow.data.ingest import ingest

    tmp = tmp_path_factory.mktemp("import_scene")
    ingest("colmap", tiny_city, tmp / "manifest")
    original = splatted_scene(tiny_city, tmp / "manifest").to_store(tmp / "original")
    return tmp, tmp / "manifest", original


def test_registration_check_accepts_the_scene_and_names_the_cause_of_a_misfit(city_scene):
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.gaussians.registration import (
        check_registration,
        refusal,
        select_views,
    )

    _, manifest, original = city_scene
    m = load_manifest(manifest)
    picked = select_views(m.frame_rows("train"), 4)
    assert len(picked) == 4 and picked[0] == m.frame_rows("train")[0] and picked[-1] == m.frame_rows("train")[-1]
    g = GaussianTensors.from_store(original)
    good = check_registration(g, m, 4)
    assert good.ok and good.gain_db >= 1.0 and good.scale_ratio == pytest.approx(1.0, abs=0.3)
    turned = Similarity(Rotation.from_euler("z", 90, degrees=True).as_matrix(), np.zeros(3), 1.0)
    grown = Similarity(np.eye(3), np.zeros(3), 8.0)
    for sim, cause in ((turned, "wrong frame"), (grown, "wrong scale (the scene is 8x larger")):
        arrays = sim.apply({"means": g.means.numpy(), "log_scales": g.log_scales.numpy(), "quats": g.quats.numpy(),
                            "sh_rest": g.sh[:, 1:].numpy()})
        moved = GaussianTensors(means=torch.from_numpy(arrays["means"]), quats=torch.from_numpy(arrays["quats"]),
                                log_scales=torch.from_numpy(arrays["log_scales"]), opacity_logits=g.opacity_logits,
                                sh=torch.cat([g.sh[:, :1], torch.from_numpy(arrays["sh_rest"])], 1))
        bad = check_registration(moved, m, 4)
        print(f"\n{cause}: PSNR {bad.pooled_psnr:.2f} dB, gain {bad.gain_db:+.2f} dB (registered: {good.gain_db:+.2f})")
        assert not bad.ok and bad.gain_db < 0, bad.to_dict()
        line = refusal(bad, "scene.ply", "inria", False)
        assert cause in line and "\n" not in line and f"PSNR {bad.pooled_psnr:.1f} dB" in line
    assert not check_registration(g, m, 4, min_psnr=40.0).ok  # the optional absolute floor


@pytest.fixture(scope="module")
def project(city_scene, tiny_city):
    from fpgs_flow.style.weights import find_weights_folder

    weights = find_weights_folder()
    if weights is None:
        pytest.skip("published weights folder absent (stylize needs the style networks)")
    tmp, _, original = city_scene
    project = tmp / "project"
    _write_nerfstudio(original, project / "trained", *_similarity())
    _dataset_yaml(project, tiny_city, transforms=True)
    refs = str(tiny_city / "styles" / "sunset" / "images" / "*.png")
    (project / "pipeline.yaml").write_text(PIPELINE.format(refs=refs))
    with pytest.MonkeyPatch.context() as mp:  # the runs here and their subprocess find the weights
        mp.setenv("FPGS_FLOW_WEIGHTS", str(weights))
        yield project, original, tmp / "manifest"


def test_pipeline_imports_a_nerfstudio_scene_stylizes_it_and_refuses_it_without_transforms(project):
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline
    from fpgs_flow.engine.runrecord import latest_record

    folder, original, manifest = project
    res = run_pipeline(load_pipeline(folder / "pipeline.yaml"))
    assert res.ok, res.errors
    rec = json.loads((res.artifacts["import_scene[_]"] / "_meta.json").read_text())["record"]
    assert rec["format"] == "nerfstudio" and rec["sh_rotated"] is True and rec["sh_degree"] == 3
    assert rec["n_gaussians"] == original.n and rec["source"] == "splat.ply"
    assert rec["transforms"] == "dataparser_transforms.json" and len(rec["registration_psnr"]) == 4
    assert rec["registration_pooled_psnr"] >= rec["registration_flat_psnr"] + 0.5
    assert str(folder) not in json.dumps(rec) and "/" not in json.dumps({k: rec[k] for k in ("source", "transforms")})
    print(f"\nregistration PSNR (4 training views): {rec['registration_pooled_psnr']:.2f} dB, "
          f"their flat mean colour {rec['registration_flat_psnr']:.2f} dB")
    imported, want = GaussianTensors.from_store(res.artifacts["import_scene[_]"] / "store"), GaussianTensors.from_store(original)
    tests = load_manifest(manifest).frame_rows("test")
    with torch.no_grad():
        values = [psnr(render(imported, Camera.from_row(r)).rgb, render(want, Camera.from_row(r)).rgb) for r in tests]
    print(f"imported vs original renders of the {len(tests)} test cameras: PSNR {', '.join(f'{v:.1f}' for v in values)} dB")
    assert len(tests) >= 2 and min(values) >= 50
    styl = json.loads((res.artifacts["stylize[style=sunset]"] / "_meta.json").read_text())["record"]
    assert styl["semantic"] is True
    assert GaussianStore.open(res.artifacts["stylize[style=sunset]"] / "store").n == original.n
    # the same .ply without its dataparser_transforms.json: refused, in one line, through the CLI
    _dataset_yaml(folder, Path(load_pipeline(folder / "pipeline.yaml").dataset["root"]), transforms=False)
    run = subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "run", str(folder / "pipeline.yaml"), "--no-progress"],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "FPGS_FLOW_VERBOSE": "", "COLUMNS": "1000"})  # no soft wrapping
    out = run.stdout + run.stderr
    assert run.returncode == 1 and "Traceback" not in out, out
    # the task's error, as it happens and in the run's summary: each time one whole line
    summary = [ln for ln in out.splitlines() if ln.startswith("  failed import_scene[_]: StageError: ")]
    assert len(summary) == 1, out
    message = summary[0].split("StageError: ", 1)[1]
    assert [ln for ln in out.splitlines() if "does not line up" in ln and not ln.endswith(message)] == [], out
    print(message)
    assert message.startswith("import_scene: splat.ply does not line up") and "PSNR" in message
    assert "wrong scale" in message and message.endswith("give its dataparser_transforms.json")
    tasks = latest_record(folder / "ws")["tasks"]
    assert tasks["import_scene[_]"]["status"] == "failed" and "does not line up" in tasks["import_scene[_]"]["error"]
    assert tasks["ingest[_]"]["status"] == "cached" and tasks["features[_]"]["status"] == "cached"


def test_cli_import_ply_from_nerfstudio_checks_registration(project, tmp_path):
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app

    folder, original, manifest = project
    ply, tf = folder / "trained" / "splat.ply", folder / "trained" / "dataparser_transforms.json"
    runner = CliRunner()
    r = runner.invoke(app, ["import-ply", "--from", "nerfstudio", str(ply), "--out", str(tmp_path / "bad"),
                            "--manifest", str(manifest)])
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit), r.output  # no escaped exception
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: splat.ply does not line up"), r.output
    assert not (tmp_path / "bad").exists()
    r = runner.invoke(app, ["import-ply", "--from", "nerfstudio", "--transforms", str(tf), str(ply),
                            "--out", str(tmp_path / "good"), "--manifest", str(manifest)])
    assert r.exit_code == 0, r.output
    assert "SH rotated" in r.output and "registration: PSNR" in r.output and "warning" not in r.output
    r = runner.invoke(app, ["import-ply", "--from", "nerfstudio", str(ply), "--out", str(tmp_path / "as_is")])
    assert r.exit_code == 0 and "warning: splat.ply: no dataparser_transforms.json given" in r.output, r.output
    np.testing.assert_allclose(GaussianStore.open(tmp_path / "good").read(["means"])["means"],
                               original.read(["means"])["means"], atol=2e-3)
    assert runner.invoke(app, ["import-ply", "--from", "splat", str(ply), "--out", str(tmp_path / "x")]).exit_code == 2


@pytest.mark.parametrize("source", ["inria", "gsplat", "nerfstudio"])
@pytest.mark.parametrize("check", [False, True], ids=["no-manifest", "manifest"])
def test_cli_import_ply_gives_the_transforms_hint_whichever_options(city_scene, tmp_path, source, check):
    """A scene in nerfstudio's normalised frame imported without its dataparser_transforms.json: the
    hint to give it is printed with or without --manifest, and whichever format was named (an
    inria or gsplat import of a nerfstudio export misfits the same way). Without a check, only a
    nerfstudio import knows that something may be missing."""
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app

    _, manifest, original = city_scene
    ply, tf = _write_nerfstudio(original, tmp_path / "trained", *_similarity())
    argv = ["import-ply", "--from", source, str(ply), "--out", str(tmp_path / "out")]
    r = CliRunner().invoke(app, argv + (["--manifest", str(manifest)] if check else []))
    hinted = "give format nerfstudio and its dataparser_transforms.json" if source != "nerfstudio" \
        else "give its dataparser_transforms.json"
    if check:  # refused, in one line that ends with the hint
        lines = r.output.strip().splitlines()
        assert r.exit_code == 1 and len(lines) == 1 and lines[0].startswith("error: splat.ply does not line up"), r.output
        assert lines[0].endswith(hinted) and "wrong scale" in lines[0], r.output
        assert not (tmp_path / "out").exists()
    elif source == "nerfstudio":
        assert r.exit_code == 0 and hinted in r.output and r.output.startswith("warning: splat.ply: "), r.output
    else:  # nothing checked and nothing known to be missing: imported as asked
        assert r.exit_code == 0 and "dataparser" not in r.output and "warning" not in r.output, r.output
    if source == "nerfstudio" and check:  # a transforms file of another export: its own hint
        tf.write_text(json.dumps({"transform": np.eye(4)[:3].tolist(), "scale": 1.0}))
        r = CliRunner().invoke(app, argv + ["--transforms", str(tf), "--manifest", str(manifest)])
        assert r.exit_code == 1 and "check that the dataparser_transforms.json belongs to this export" in r.output, r.output
