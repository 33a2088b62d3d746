"""A splat file rendered by the PlayCanvas engine (the npm build beside
splat-transform) in Debian's headless Chromium (WebGL2 through
SwiftShader): a page served from a temporary folder loads the file as a
gsplat asset (a ``lod-meta.json`` streams its levels), renders a fixed
camera for a number of frames and posts the canvas back as a PNG."""

from __future__ import annotations

import base64
import http.server
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)

PAGE = """<!DOCTYPE html><html><body style="margin:0"><canvas id="c" width="{w}" height="{h}"></canvas>
<script type="module">
import * as pc from './playcanvas.mjs';
const post = (body) => fetch('/result', {{method: 'POST', body}});
window.onerror = (m) => post('error: ' + m);
const canvas = document.getElementById('c');
const app = new pc.Application(canvas, {{graphicsDeviceOptions: {{antialias: false, preserveDrawingBuffer: true,
                                                               deviceTypes: ['webgl2']}}}});
app.setCanvasFillMode(pc.FILLMODE_NONE);
app.setCanvasResolution(pc.RESOLUTION_FIXED, {w}, {h});
{budget}
app.start();
const cam = new pc.Entity('camera');
cam.addComponent('camera', {{clearColor: new pc.Color(0, 0, 0, 1), fov: 60, nearClip: 0.1, farClip: 1000}});
cam.setPosition({cx}, {cy}, {cz});
app.root.addChild(cam);
const asset = new pc.Asset('scene', 'gsplat', {{url: '{src}'}});
asset.on('error', (e) => post('error: ' + e));
asset.on('load', () => {{
    const e = new pc.Entity('splats');
    e.addComponent('gsplat', {{asset, unified: true}});
    app.root.addChild(e);
    let frames = 0;
    app.on('frameend', () => {{ if (++frames === {frames}) post(canvas.toDataURL('image/png')); }});
}});
app.assets.add(asset);
app.assets.load(asset);
</script></body></html>
"""


def render(engine_build: Path, folder: Path, src: str, camera: tuple[float, float, float], size: tuple[int, int] = (160, 120),
           budget: int | None = None, frames: int = 90, timeout: float = 120.0) -> np.ndarray:
    """RGB floats (h, w, 3) of ``folder/src`` seen from ``camera`` (looking
    down -z), ``budget`` splats at most (the engine's default: 1M)."""
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium): the engine render check is skipped")
    shutil.copy(engine_build, folder / "playcanvas.mjs")
    w, h = size
    limit = "" if budget is None else f"app.scene.gsplat.splatBudget = {budget};"
    (folder / "index.html").write_text(PAGE.format(w=w, h=h, budget=limit, cx=camera[0], cy=camera[1], cz=camera[2],
                                                   src=src, frames=frames))
    posted: dict[str, str] = {}

    class Handler(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, directory=str(folder), **kwargs)

        def log_message(self, *args) -> None:  # quiet
            pass

        def do_POST(self) -> None:
            posted["body"] = self.rfile.read(int(self.headers["Content-Length"])).decode()
            self.send_response(200)
            self.end_headers()

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    profile = tempfile.mkdtemp(prefix="fpgs-chromium-")
    proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                             "--disable-dev-shm-usage", f"--user-data-dir={profile}", f"--window-size={w + 40},{h + 40}",
                             "--remote-debugging-port=0", f"http://127.0.0.1:{server.server_address[1]}/index.html"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + timeout
        while "body" not in posted and time.time() < deadline:
            time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        server.shutdown()
        shutil.rmtree(profile, ignore_errors=True)
    body = posted.get("body", f"no image within {timeout:.0f} s")
    assert body.startswith("data:image/png;base64,"), f"the engine page failed: {body[:300]}"
    png = np.frombuffer(base64.b64decode(body.split(",", 1)[1]), np.uint8)
    return cv2.imdecode(png, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float64) / 255.0
