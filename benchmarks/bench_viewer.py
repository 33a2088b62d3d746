"""Time to first frame of ``fpgs-flow view`` in Debian's headless Chromium
(WebGL through SwiftShader, i.e. on the CPU). Prints JSON.

    .venv/bin/python benchmarks/bench_viewer.py [--gaussians 1000000] [--budget 1000000]
        [--scene STORE|PLY --manifest MANIFEST] [--workdir /tmp/bench_viewer] [--png viewer.png]

Without ``--scene`` the scene is N random Gaussians (SH degree 0, uniform
in [-1, 1]^3, written once to WORKDIR as a store); with it, any store or
.ply (``--manifest`` adds its cameras and the view starts at the first).
Phases, from one clock started before the server:

- ``ready_s``: the server listening (:class:`SceneViewer`; the scene is
  read in the background from then on); ``first_sent_s``: the first level
  (the ``--first`` most important Gaussians of a quick pass) queued;
- ``connected_s``: Chromium started, page and client code loaded, the
  websocket open;
- ``first_frame_s``: the first frame the browser draws with the first level
  on it (``client.get_render`` polled by the viewer until at least 1 % of
  the pixels are covered: :attr:`SceneViewer.progress`);
- ``full_s``: every level of the budget drawn (each is sent once the tab has
  drawn the one before); ``levels``: each level's rows and when it was sent
  and drawn.

``--png`` also saves a screenshot of the whole page (3D view and control
panel) through the DevTools protocol, as docs/viewer.png is made.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np


def random_store(path: Path, n: int, chunk: int = 1_000_000):
    """N random Gaussians at SH degree 0, written once (reused when present)."""
    from fpgs_flow.gaussians.store import GaussianStore

    try:
        s = GaussianStore.open(path)
        if s.n == n:
            return path
    except Exception:  # absent or not a store: write it
        pass
    store = GaussianStore.create(path, n, sh_degree=0, force=True)
    for start in range(0, n, chunk):
        m = min(chunk, n - start)
        rng = np.random.default_rng(start)
        store.write_rows(start, {
            "means": rng.uniform(-1, 1, (m, 3)).astype(np.float32),
            "quats": rng.standard_normal((m, 4), dtype=np.float32),
            "log_scales": rng.uniform(-5.5, -4.0, (m, 3)).astype(np.float32),
            "opacity_logits": rng.standard_normal(m, dtype=np.float32),
            "sh_dc": (rng.standard_normal((m, 3), dtype=np.float32) * 0.9),
        })
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def page_screenshot(devtools_port: int, out: Path) -> None:
    """A PNG of the whole page through the DevTools protocol."""
    import base64

    from websockets.sync.client import connect

    pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{devtools_port}/json", timeout=10).read())
    url = next(p["webSocketDebuggerUrl"] for p in pages if p.get("type") == "page")
    with connect(url, max_size=None, open_timeout=20) as ws:
        # close viser's "software WebGL" notice: it would cover the view
        ws.send(json.dumps({"id": 2, "method": "Runtime.evaluate", "params": {
            "expression": "document.querySelectorAll('[class*=Notification] button').forEach(b => b.click())"}}))
        time.sleep(1.0)
        ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
        while True:
            msg = json.loads(ws.recv(timeout=300))
            if msg.get("id") == 1:
                out.write_bytes(base64.b64decode(msg["result"]["data"]))
                return


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gaussians", type=int, default=1_000_000, help="random scene size (without --scene)")
    ap.add_argument("--scene", type=Path, action="append", default=[], help="store or .ply (repeatable: styles)")
    ap.add_argument("--manifest", type=Path)
    ap.add_argument("--budget", type=int, default=None, help="default: the viewer's")
    ap.add_argument("--first", type=int, default=None, help="the first level's Gaussians (default: the viewer's)")
    ap.add_argument("--first-only", action="store_true", help="stop after the first frame (no full_s)")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench_viewer"))
    ap.add_argument("--size", default="1280x800", help="browser window")
    ap.add_argument("--png", type=Path, help="save a page screenshot here")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds to wait after the first frame before --png")
    ap.add_argument("--show", help="with --png: the scene (style) to show in it")
    ap.add_argument("--pull-back", type=float, default=0.0, help="with --png: view from this far behind camera 0")
    args = ap.parse_args()

    from fpgs_flow.viewer.budget import DEFAULT_BUDGET
    from fpgs_flow.viewer.progressive import DEFAULT_FIRST
    from fpgs_flow.viewer.cameras import rotation_of
    from fpgs_flow.viewer.discover import local_content
    from fpgs_flow.viewer.server import SceneViewer

    chromium = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    if chromium is None:
        raise SystemExit("chromium is not installed")
    args.workdir.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    scenes = args.scene or [random_store(args.workdir / f"random_{args.gaussians}", args.gaussians)]
    scene_write_s = time.perf_counter() - t
    budget = args.budget or DEFAULT_BUDGET
    width, height = (int(v) for v in args.size.split("x"))

    t0 = t_start = time.perf_counter()
    first_level = args.first or DEFAULT_FIRST
    viewer = SceneViewer(local_content(scenes, args.manifest), port=0, budget=budget, first=first_level)
    ready = time.perf_counter() - t0
    profile = tempfile.mkdtemp(prefix="fpgs-bench-chromium-")
    devtools = free_port()
    proc = subprocess.Popen([chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                             "--disable-dev-shm-usage", "--hide-scrollbars", f"--user-data-dir={profile}",
                             f"--window-size={width},{height}", f"--remote-debugging-port={devtools}", viewer.url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.perf_counter() + 1800
        while not viewer.server.get_clients() and time.perf_counter() < deadline:
            time.sleep(0.05)
        clients = list(viewer.server.get_clients().values())
        if not clients:
            raise SystemExit("chromium did not connect")
        connected = time.perf_counter() - t0
        print(f"ready {ready:.1f} s, connected {connected:.1f} s", file=sys.stderr, flush=True)
        client = clients[0]
        # the viewer's own record: its first level drawn (a render with splats
        # on 1 % of it), each later level sent once the one before is drawn;
        # a second poller here would only slow the browser down
        drawn = lambda: bool(viewer.progress) and "drawn_at" in viewer.progress[0]  # noqa: E731
        while not drawn() and not viewer.refined.is_set() and time.perf_counter() < deadline:
            time.sleep(0.05)
        if not drawn():
            raise SystemExit(f"the first level was not drawn ({viewer.refine_error or 'timed out'})")
        first = viewer.progress[0]["drawn_at"] - t0
        print(f"first frame {first:.1f} s", file=sys.stderr, flush=True)
        if not args.first_only:
            viewer.refined.wait(timeout=max(1.0, deadline - time.perf_counter()))
        drawn = viewer.progress[-1].get("drawn_at") if viewer.refined.is_set() else None
        full = None if drawn is None else drawn - t_start
        print(f"full budget drawn {full:.1f} s" if full is not None else "full budget not drawn", file=sys.stderr, flush=True)
        if args.png:
            if args.show:
                viewer.show(args.show)
            if viewer.cameras and args.pull_back > 0:  # behind and above camera 0: its frustum in view
                r, pos = rotation_of(viewer.poses[0].wxyz), viewer.poses[0].position
                with client.atomic():
                    client.camera.position = pos - r[:, 2] * args.pull_back - r[:, 1] * 0.4 * args.pull_back
                    client.camera.look_at = pos + r[:, 2] * 4 * args.pull_back
            time.sleep(args.settle)
            page_screenshot(devtools, args.png)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        viewer.stop()
        shutil.rmtree(profile, ignore_errors=True)

    print(json.dumps({
        "scene": [str(s) for s in scenes], "gaussians": viewer.rows.total, "budget": budget,
        "sent": viewer.rows.n, "splat_buffer_mb": round(32 * viewer.rows.n / 1e6, 1),
        "scene_write_s": round(scene_write_s, 2), "ready_s": round(ready, 2), "connected_s": round(connected, 2),
        "first_sent_s": round(viewer.progress[0]["sent_at"] - t_start, 2), "first_frame_s": round(first, 2),
        "first_level": first_level, "full_s": None if full is None else round(full, 2), "refine_error": viewer.refine_error,
        "levels": [{"rows": p["rows"], "sent_s": round(p["sent_at"] - t_start, 2),
                    "drawn_s": round(p["drawn_at"] - t_start, 2) if "drawn_at" in p else None} for p in viewer.progress],
        "python_peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 2),
        "window": args.size, "webgl": "SwiftShader (CPU)", "cpus": os.cpu_count(), "machine": platform.machine(),
        "png": str(args.png) if args.png else None,
    }, indent=1))


if __name__ == "__main__":
    main()
