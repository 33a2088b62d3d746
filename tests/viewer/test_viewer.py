"""`fpgs-flow view`: the budget, what a pipeline shows, and the viser viewer
in Debian's headless Chromium (SwiftShader WebGL) against fpgs-flow's CPU
render: a test camera, a style switch and a 4D frame with a moving car.

The tiny pipeline (a plugin of three stages written below) has an ingest
manifest of three cameras, a scene of a coloured wall and one car moving in
front of it (instance 7, boxes over frames 0..2), and two styles."""

from __future__ import annotations

import http.client
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support.browser import chromium_client, psnr, screenshot, shot_size

W, H = 160, 120
CAR = 7

PLUGIN = '''
import numpy as np
from fpgs_flow.engine import StageContext, stage

W, H = 160, 120


def scene_arrays():
    """A 48 x 36 wall of Gaussians about z = 0 and a 400-Gaussian car in its box cube."""
    u, v = np.meshgrid(np.linspace(-1.5, 1.5, 48), np.linspace(-1.1, 1.1, 36))
    rng = np.random.default_rng(0)
    # depths spread a little: at one depth the order of overlapping splats is a tie either renderer may break
    wall = np.stack([u.ravel(), v.ravel(), rng.uniform(-0.1, 0.1, u.size)], 1)
    rgb = np.stack([0.5 + 0.4 * np.sin(3 * wall[:, 0]), 0.5 + 0.4 * np.cos(4 * wall[:, 1]),
                    ((np.floor(u.ravel() * 3) + np.floor(v.ravel() * 3)) % 2) * 0.6 + 0.2], 1)
    car = rng.uniform(-0.5, 0.5, (400, 3))
    means = np.concatenate([wall, car]).astype(np.float32)
    n = len(means)
    log_scales = np.full((n, 3), np.log(0.045), np.float32)
    log_scales[len(wall):] = np.log(0.12)  # box space: the box scales them
    colours = np.concatenate([rgb, np.tile([[0.95, 0.85, 0.1]], (400, 1))])
    return {"means": means, "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)), "log_scales": log_scales,
            "opacity_logits": np.full(n, 4.0, np.float32), "sh_dc": ((colours - 0.5) / 0.28209479177387814).astype(np.float32),
            "sh_rest": np.zeros((n, 0, 3), np.float32), "instance_id": np.r_[np.full(len(wall), -1), np.full(400, 7)].astype(np.int32),
            "block_id": np.zeros(n, np.int32)}


def car_box(frame):
    m = np.diag([0.7, 0.45, 0.35, 1.0])
    m[:3, 3] = [-0.9 + 0.9 * frame, 0.3, -0.6]
    return m


@stage("v_ingest", version="1", outputs={"manifest": "manifest"})
def v_ingest(ctx: StageContext) -> None:
    from fpgs_flow.data.manifest import IngestResult, write_manifest

    frames = []
    for i in range(3):
        c2w = np.eye(4)
        c2w[:3, 3] = [-0.6 + 0.6 * i, 0.0, -4.0]
        frames.append({"frame_id": f"f{i}", "sequence": "s0", "camera": "00", "frame_index": i, "timestamp": 0.1 * i,
                       "image_path": f"f{i}.png", "width": W, "height": H, "camera_model": "PINHOLE",
                       "fx": 150.0, "fy": 150.0, "cx": W / 2, "cy": H / 2, "distortion": [],
                       "cam_to_world": c2w.ravel().tolist(), "split": "train"})
    write_manifest(IngestResult("test", ctx.out_dir, frames, ["s0"]), ctx.output("manifest"))


@stage("v_scene", version="1", inputs={"manifest": "manifest"}, outputs={"store": "gaussians", "boxes.json": "boxes"})
def v_scene(ctx: StageContext) -> None:
    from fpgs_flow.dynamic.boxes import BoxTracks, InstanceTrack
    from fpgs_flow.gaussians.store import GaussianStore

    data = scene_arrays()
    store = GaussianStore.create(ctx.output("store"), len(data["means"]), sh_degree=0, chunk_rows=512)
    store.write_rows(0, data)
    track = InstanceTrack(7, 26, "car", np.arange(3), np.stack([car_box(f) for f in range(3)]))
    BoxTracks("s0", {7: track}, {}).save(ctx.output("boxes.json"))


TINTS = {"red": [1.0, 0.25, 0.15], "blue": [0.15, 0.35, 1.0]}


@stage("v_stylize", version="1", inputs={"store": "gaussians"}, outputs={"store": "gaussians"}, partitioning=("style",))
def v_stylize(ctx: StageContext) -> None:
    """Recolour: the luminance of each Gaussian times the style's tint."""
    store = ctx.load("store")
    out = store.clone_for_rewrite(ctx.output("store"), ["sh_dc"])
    rgb = 0.28209479177387814 * store.read(["sh_dc"])["sh_dc"] + 0.5
    lum = rgb @ np.float32([0.3, 0.6, 0.1])
    new = np.clip(lum[:, None] * np.float32(TINTS[ctx.partition["style"]]) * 1.2, 0, 1)
    out.write_rows(0, {"sh_dc": ((new - 0.5) / 0.28209479177387814).astype(np.float32)})
'''

PIPELINE = """\
workspace: ws
plugins: [viewer_stages]
styles: styles
stages:
  - {name: ingest, uses: v_ingest}
  - {name: scene, uses: v_scene, inputs: {manifest: ingest.manifest}}
  - {name: stylize, uses: v_stylize, inputs: {store: scene.store}, partition: style}
"""


def make_project(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "viewer_stages.py").write_text(PLUGIN)
    (folder / "styles").mkdir(exist_ok=True)
    for name in ("red", "blue"):
        (folder / "styles" / f"{name}.png").write_bytes(name.encode())
    (folder / "pipeline.yaml").write_text(PIPELINE)
    return folder / "pipeline.yaml"


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    path = make_project(tmp_path_factory.mktemp("viewer"))
    assert run_pipeline(load_pipeline(path)).ok
    return path


def cpu_render(store_path: Path, camera, frame: float, boxes: Path) -> np.ndarray:
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.tensors import GaussianTensors

    tf = BoxTracks.load(boxes).transforms_at(frame)
    res = render(GaussianTensors.from_store(store_path), camera, sh_degree=0, instance_transforms=tf, background=(0, 0, 0))
    return res.rgb.clamp(0, 1).numpy()


# ---------------------------------------------------------------- without a browser
def test_budget_keeps_the_most_important_streaming(tmp_path):
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.synthetic import random_gaussians
    from fpgs_flow.viewer.budget import importance, select

    g = random_gaussians(5000, sh_degree=0, seed=3)
    g.instance_ids = __import__("torch").where(__import__("torch").arange(5000) % 500 == 0, 4, -1)
    store = g.to_store(tmp_path / "s", chunk_rows=256)
    cams = np.array([[0.0, 0.0, -3.0], [2.0, 0.0, 0.0]])
    rows = select(store, 1000, cams, rows=256)
    from scipy.spatial import cKDTree

    full = store.read(["means", "log_scales", "opacity_logits", "instance_id"])
    score = importance(full, cKDTree(cams))
    best = np.sort(np.argsort(-score, kind="stable")[:1000])
    assert rows.n == 1000 and rows.total == 5000
    assert np.array_equal(rows.index, best)  # exactly the global top-1000, found chunk by chunk
    assert set(np.flatnonzero(full["instance_id"] >= 0)) <= set(rows.index.tolist())  # moving ones kept
    assert np.allclose(rows.means, full["means"][rows.index])
    every = select(GaussianStore.open(tmp_path / "s"), 10_000)
    assert every.n == 5000 and np.array_equal(every.index, np.arange(5000))
    with pytest.raises(ValueError, match="budget"):
        select(store, 10)


def test_ply_and_store_give_the_same_splats(tmp_path):
    from fpgs_flow.gaussians.ply import export_ply
    from fpgs_flow.gaussians.synthetic import random_gaussians
    from fpgs_flow.viewer.budget import open_scene, select

    store = random_gaussians(3000, sh_degree=1, seed=1).to_store(tmp_path / "s", chunk_rows=1024)
    export_ply(store, tmp_path / "s.ply")
    a, b = select(open_scene(tmp_path / "s"), 1000), select(open_scene(tmp_path / "s.ply"), 1000)
    assert np.array_equal(a.index, b.index) and np.allclose(a.sh_dc, b.sh_dc) and np.allclose(a.quats, b.quats)


def test_pipeline_content_through_the_engine(project, tmp_path):
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.viewer.discover import find_content

    c = find_content(project)
    assert c.original_label == "scene" and c.original.name == "store" and "/scene/" in str(c.original)
    assert sorted(c.styles) == ["blue", "red"] and all(p.parent.parent.name.startswith("style=") for p in c.styles.values())
    assert c.manifest is not None and c.boxes is not None and c.boxes.name == "boxes.json"
    fresh = make_project(tmp_path / "fresh")  # planned, never run: nothing cached
    with pytest.raises(UserInputError, match="run `fpgs-flow run .*` first"):
        find_content(fresh)


def test_camera_conversion_round_trip():
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.viewer.cameras import ViewerPose

    cam = Camera.look_at((0.3, -0.2, -3.5), (0, 0, 0), width=W, height=H, fov_x_deg=60)
    pose = ViewerPose.of(cam)
    assert pose.fov == pytest.approx(2 * np.arctan(0.5 * H / cam.fy)) and pose.aspect == pytest.approx(W / H)
    back = pose.camera(W, H)
    assert np.allclose(back.cam_to_world, cam.cam_to_world) and back.fx == pytest.approx(cam.fx)


# ---------------------------------------------------------------- in Chromium
@pytest.fixture(scope="module")
def browser_viewer(project):
    from fpgs_flow.viewer.discover import find_content
    from fpgs_flow.viewer.server import SceneViewer

    viewer = SceneViewer(find_content(project), port=0)
    try:
        with chromium_client(viewer) as client:
            assert viewer._opening_ready.wait(40) and viewer._opening is not None
            deadline = time.time() + 40
            while not np.allclose(client.camera.position, viewer._opening[0].center, atol=1e-4) and time.time() < deadline:
                time.sleep(0.1)  # the connect callback puts a new client at the opening view
            assert np.allclose(client.camera.position, viewer._opening[0].center, atol=1e-4)
            yield viewer, client
    finally:
        viewer.stop()


@pytest.mark.chromium
def test_viewer_matches_cpu_render_and_switches_style(browser_viewer):
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.viewer.cameras import ViewerPose, client_pose, move_client

    viewer, client = browser_viewer
    assert viewer.server.get_host() == "127.0.0.1"
    viewer.show("scene")
    viewer.set_frame(1)
    viewer.frusta_control.value = False  # the GUI checkbox: frusta would cover the view
    pose = ViewerPose.of(Camera.look_at((0.3, -0.2, -3.5), (0, 0, 0), width=W, height=H, fov_x_deg=60))
    move_client(client, pose)  # viser's own camera API
    got = client_pose(client)
    assert np.allclose(got.position, pose.position) and abs(abs(np.dot(got.wxyz, pose.wxyz)) - 1) < 1e-6
    cam = got.camera(*shot_size(client))
    shot1 = screenshot(client)
    content = viewer.content
    ref = {name: cpu_render(path, cam, 1, content.boxes) for name, path in content.scenes.items()}
    p1 = psnr(shot1, ref["scene"])
    viewer.style_control.value = "red"  # the GUI control: its callback switches the scene
    assert viewer.shown == "red"
    shot2 = screenshot(client)
    p2, p2_other = psnr(shot2, ref["red"]), psnr(shot2, ref["scene"])
    print(f"\nviewer vs CPU render, SH degree 0: original {p1:.2f} dB; after switching to 'red': "
          f"{p2:.2f} dB to red's render, {p2_other:.2f} dB to the original's")
    assert p1 >= 20 and p2 >= 20
    assert p2 > p2_other + 3 and psnr(shot1, shot2) < 25  # the switch changed the picture as the renders differ
    viewer.b_control.value = "blue"
    viewer.toggle_ab()
    assert viewer.shown == "blue" and viewer.b_control.value == "red"
    assert psnr(screenshot(client), ref["blue"]) >= 20


@pytest.mark.chromium
def test_time_slider_puts_the_car_where_the_cpu_render_does(browser_viewer):
    from fpgs_flow.viewer.cameras import client_pose

    viewer, client = browser_viewer
    viewer.show("scene")
    viewer.go_to(client, 1)  # a dataset camera's bookmark
    assert np.allclose(client.camera.position, viewer.poses[1].position)
    viewer.frusta_control.value = False
    cam = client_pose(client).camera(*shot_size(client))  # camera 1's pose and vertical fov, the canvas's aspect
    assert np.allclose(cam.cam_to_world, viewer.cameras[1].cam_to_world) 
    assert cam.fy / cam.height == pytest.approx(viewer.cameras[1].fy / viewer.cameras[1].height, rel=1e-3)
    store = viewer.content.original
    cpu = {f: cpu_render(store, cam, f, viewer.content.boxes) for f in (0, 2)}
    car = np.abs(cpu[0] - cpu[2]).sum(-1) > 0.3  # pixels the car covers at one of the two frames
    assert 200 < car.sum() < 0.5 * car.size
    shots = {}
    for f in (0, 2):
        viewer.frame_control.value = f  # the time slider
        shots[f] = screenshot(client)
    for f, other in ((0, 2), (2, 0)):
        here, there = psnr(shots[f][car], cpu[f][car]), psnr(shots[f][car], cpu[other][car])
        print(f"\nframe {f}: car region {here:.2f} dB to the CPU render of frame {f}, {there:.2f} dB to frame {other}; "
              f"whole image {psnr(shots[f], cpu[f]):.2f} dB")
        assert here >= 20 and here > there + 5
    assert psnr(shots[2], cpu[2]) >= 20


@pytest.mark.chromium
def test_http_serves_no_file_outside_the_client(browser_viewer):
    viewer, _ = browser_viewer
    port = viewer.server.get_port()
    store_meta = (viewer.content.original / "zarr.json").resolve()
    assert store_meta.is_file()

    def get(path: str) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.read()

    status, body = get("/")
    assert status == 200 and b"<html" in body.lower()
    for path in ("/../../etc/passwd", "/%2e%2e/%2e%2e/%2e%2e/etc/passwd", "/..%2f..%2f..%2fetc%2fpasswd",
                 "/static/../../../../etc/passwd", "//etc/passwd", "/..\\..\\etc\\passwd", str(store_meta),
                 "/" + os.path.relpath(store_meta, "/")):
        status, body = get(path)
        assert status == 404 and b"root:" not in body and b"sh_degree" not in body, path


def test_cli_prints_the_url_and_stops_on_ctrl_c(project):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # Ctrl-C as a terminal sends it: a runner started in the background of a shell without job control
    # (nohup cmd &) ignores SIGINT, the child inherits that and Python then never raises KeyboardInterrupt
    proc = subprocess.Popen([sys.executable, "-m", "fpgs_flow.cli", "view", str(project), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first: list[str] = []
    reader = threading.Thread(target=lambda: first.append(proc.stdout.readline()), daemon=True)
    reader.start()
    try:
        reader.join(timeout=120)  # loading the scene; a hang fails here instead of blocking the run
        line = first[0] if first else ""
        assert line.startswith("viewer: http://127.0.0.1:"), f"first stdout line: {line!r}"
        port = int(line.rsplit(":", 1)[1].strip("/\n"))
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/")
        assert conn.getresponse().status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
        assert "viewer stopped" in proc.stderr.read()
        with pytest.raises(OSError):
            http.client.HTTPConnection("127.0.0.1", port, timeout=2).request("GET", "/")
    finally:
        if proc.poll() is None:
            proc.kill()


def test_cli_one_line_errors(project, tmp_path):
    fresh = make_project(tmp_path / "fresh")
    run = lambda *a: subprocess.run([sys.executable, "-m", "fpgs_flow.cli", "view", *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=60)
    r = run(str(fresh))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "fpgs-flow run" in r.stderr, r.stderr
    r = run("--scene", str(tmp_path / "missing"))
    assert r.returncode == 2 and r.stderr.startswith("error:") and "missing" in r.stderr and r.stderr.count("\n") == 1
    r = run(str(project), "--scene", str(tmp_path))
    assert r.returncode == 2 and "not both" in r.stderr
