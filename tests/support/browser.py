"""The viewer in Debian's headless Chromium (WebGL through SwiftShader):
a client connected to a running :class:`SceneViewer`, and settled
screenshots of its view to compare with fpgs-flow's CPU renders."""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator

import numpy as np
import pytest

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
#: the width screenshots are taken at (the height follows the canvas's aspect)
SHOT_WIDTH = 160


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-12))


@contextlib.contextmanager
def chromium_client(viewer, timeout: float = 40.0) -> Iterator:
    """The viser client of a headless Chromium tab opened at ``viewer.url``
    (the test is skipped where Chromium is not installed); closed after."""
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium)")
    profile = tempfile.mkdtemp(prefix="fpgs-chromium-")
    proc = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                             "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1280,800",
                             "--remote-debugging-port=0", viewer.url], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + timeout
        while not viewer.server.get_clients() and time.time() < deadline:
            time.sleep(0.1)
        clients = list(viewer.server.get_clients().values())
        assert clients, "headless chromium did not connect to the viewer"
        yield clients[0]
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        shutil.rmtree(profile, ignore_errors=True)


def shot_size(client) -> tuple[int, int]:
    """SHOT_WIDTH wide at the browser canvas's aspect: viser projects the
    splats of a render with the canvas's aspect, whatever size is asked for."""
    return SHOT_WIDTH, int(round(SHOT_WIDTH * client.camera.image_height / client.camera.image_width))


def screenshot(client, tries: int = 8) -> np.ndarray:
    """The client's view over black (viser's PNG is RGBA, transparent
    background), once it has settled: a new splat buffer reaches the
    browser's sorter and textures a few frames after the message."""
    w, h = shot_size(client)
    prev = None
    for _ in range(tries):
        time.sleep(0.3)
        rgba = client.get_render(h, w, transport_format="png", timeout=30).astype(np.float64) / 255.0
        shot = rgba[..., :3] * rgba[..., 3:4]
        if prev is not None and psnr(shot, prev) > 45:
            break
        prev = shot
    return shot
