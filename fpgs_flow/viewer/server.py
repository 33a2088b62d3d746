"""The viewer server: a viser scene of the original and stylised Gaussians,
the dataset cameras as clickable frusta, the block layout as boxes and, for
a 4D scene, a time slider; all controlled from viser's GUI panel.

Everything reaches the browser over viser's websocket: its HTTP server
serves only viser's own client files (the wheel's ``client/build``),
refusing ``..`` in any path, so no file of the workspace or elsewhere can
be requested by URL.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
from pathlib import Path

import numpy as np

from .budget import DEFAULT_BUDGET, SplatRows, colours_at, open_scene, select
from .cameras import ViewerPose, move_client
from .discover import ViewerContent
from .splats import SplatArrays, dynamic_splats, static_splats


class SceneViewer:
    """A running viewer of ``content``; :attr:`url` is where to open it."""

    def __init__(self, content: ViewerContent, *, host: str = "127.0.0.1", port: int = 8080,
                 budget: int = DEFAULT_BUDGET) -> None:
        import viser

        from fpgs_flow.engine import get_kind
        from fpgs_flow.engine.discovery import load_entry_points

        load_entry_points()  # the artifact kinds (manifest, boxes, blocks) register with the stage modules
        self.content = content
        self.budget = budget
        self.cameras = self._load_cameras(get_kind)
        self.tracks = get_kind("boxes").load(content.boxes) if content.boxes is not None else None
        self.layout = get_kind("blocks").load(content.blocks).layout() if content.blocks is not None else None
        centres = np.array([c.center for c in self.cameras]) if self.cameras else None
        self._camera_centres = centres
        self.rows = select(open_scene(content.original), budget, centres)
        self._colours: dict[str, np.ndarray | SplatRows | None] = {next(iter(content.scenes)): None}
        self._lock = threading.RLock()
        # the websocket library logs every closed browser tab as an error with a traceback
        logging.getLogger("websockets").setLevel(logging.CRITICAL)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; `fpgs-flow view` prints the URL
            self.server = viser.ViserServer(host=host, port=port, label="fpgs-flow view", verbose=False)
        self.shown = next(iter(content.scenes))
        self.frame: float | None = None
        self._static = self._moving = None
        self._build_scene()
        self._build_gui()
        self.show(self.shown)
        if self.tracks is not None:
            self.set_frame(self.frame_control.value)

    # ------------------------------------------------------------------ loading
    def _load_cameras(self, get_kind) -> list:
        from fpgs_flow.gaussians.camera import Camera

        if self.content.manifest is None:
            return []
        rows = get_kind("manifest").load(self.content.manifest).frame_rows()
        seq = self.content.sequence
        return [Camera.from_row(r) for r in rows if seq is None or r.get("sequence") in (None, seq)]

    def scene_rows(self, name: str) -> tuple[SplatRows, np.ndarray | None]:
        """The kept rows of scene ``name`` and its colours at them (None: the
        rows' own). A stylised store with the scene's row count shares its
        geometry (stylize rewrites colours only): only its colours are read."""
        if name not in self._colours:
            source = open_scene(self.content.scenes[name])
            if source.n == self.rows.total:
                self._colours[name] = colours_at(source, self.rows.index)
            else:
                self._colours[name] = select(source, self.budget, self._camera_centres)
        got = self._colours[name]
        return (got, None) if isinstance(got, SplatRows) else (self.rows, got)

    # ------------------------------------------------------------------ scene
    def _build_scene(self) -> None:
        from fpgs_flow.evaluation.overview import scene_axes

        scene = self.server.scene
        self._c2w = np.stack([c.cam_to_world for c in self.cameras]) if self.cameras else None
        if self._c2w is not None:
            scene.set_up_direction(scene_axes(self._c2w)[0])
        self._frustum = scale = self._frustum_scale()
        self.poses = [ViewerPose.of(c) for c in self.cameras]
        self.frusta = []
        for i, (cam, pose) in enumerate(zip(self.cameras, self.poses)):
            h = scene.add_camera_frustum(f"/cameras/{i:05d}", pose.fov, pose.aspect, scale=scale,
                                         wxyz=pose.wxyz, position=pose.position, color=(230, 120, 20))
            h.on_click(lambda ev, i=i: self.go_to(ev.client, i))
            self.frusta.append(h)
        self.boxes = [scene.add_box(f"/blocks/{b.block_id}", color=(40, 120, 255), dimensions=dims, wireframe=True,
                                    wxyz=wxyz, position=centre) for b, centre, wxyz, dims in self._block_boxes()]

    def _frustum_scale(self) -> float:
        if len(self.cameras) < 2:
            return 0.3
        from scipy.spatial import cKDTree

        d, _ = cKDTree(self._camera_centres).query(self._camera_centres, k=2)
        return float(np.clip(0.5 * np.median(d[:, 1]), 1e-3, 10.0))

    def _block_boxes(self):
        """(block, centre, wxyz, dimensions) of each block's core, in world
        space (outer sides, unbounded in the layout, end at the expanded region)."""
        from fpgs_flow.gaussians.importers import rotation_to_quat

        if self.layout is None:
            return []
        f = self.layout.frame
        rot = np.stack([f.u, f.v, f.up], axis=1)  # ground axes as columns
        out = []
        for b in self.layout.blocks:
            lo = np.where(np.isfinite(b.core_min), b.core_min, b.expanded_min)
            hi = np.where(np.isfinite(b.core_max), b.core_max, b.expanded_max)
            h0, h1 = b.height_range
            mid = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (h0 + h1) / 2])
            dims = (float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(max(h1 - h0, 1e-3)))
            out.append((b, f.origin + rot @ mid, rotation_to_quat(rot), dims))
        return out

    def _send(self, name: str, splats: SplatArrays, handle):
        if handle is not None:
            handle.remove()
        if splats.n == 0:
            return None
        return self.server.scene.add_gaussian_splats(name, splats.centers, splats.covariances, splats.rgbs,
                                                     splats.opacities)

    # ------------------------------------------------------------------ actions
    def show(self, name: str) -> None:
        """Draw scene ``name`` (the original or a style) in every client."""
        with self._lock:
            rows, dc = self.scene_rows(name)
            self.shown = name
            self._static = self._send("/scene/static", static_splats(rows, dc), self._static)
            if self.tracks is not None and self.frame is not None:
                self._place_moving(self.frame)
            if self.style_control.value != name:
                self.style_control.value = name

    def set_frame(self, frame: float) -> None:
        """Place the moving instances at ``frame`` (a 4D scene)."""
        with self._lock:
            self.frame = float(frame)
            self._place_moving(self.frame)
            if self.frame_control.value != frame:
                self.frame_control.value = frame

    def _place_moving(self, frame: float) -> None:
        rows, dc = self.scene_rows(self.shown)
        self._moving = self._send("/scene/moving", dynamic_splats(rows, self.tracks.transforms_at(frame), dc),
                                  self._moving)

    def pick(self, name: str) -> None:
        """Show ``name`` from the panel; B becomes the scene left when it was
        ``name`` (so that A/B always swaps two different scenes)."""
        with self._lock:
            before = self.shown
            self.show(name)
            if self.b_control.value == name:
                self.b_control.value = before

    def toggle_ab(self) -> None:
        """Swap the shown scene with the one chosen as B."""
        with self._lock:
            a, b = self.shown, self.b_control.value
            self.b_control.value = a
            self.show(b)

    def open_view(self, client) -> None:
        """Move ``client`` to the opening view, the camera of the report's still
        (framed on the scene's ground content, above the capture's camera
        paths: :func:`fpgs_flow.evaluation.overview.opening_view`), computed
        once from the whole original scene, as the still is."""
        from fpgs_flow.evaluation.overview import framing_points, opening_view

        if self.rows.n == 0:
            return
        if getattr(self, "_opening", None) is None:
            points = framing_points(open_scene(self.content.original))
            self._opening = opening_view(points if len(points) else self.rows.means, self._c2w, 960, 540)
        cam, target = self._opening
        move_client(client, ViewerPose.of(cam), look_distance=float(np.linalg.norm(cam.center - target)))

    def go_to(self, client, index: int) -> None:
        """Move ``client``'s view to dataset camera ``index`` (a bookmark)."""
        move_client(client, self.poses[index], look_distance=max(self._frustum * 4, 1e-2))

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        names = list(self.content.scenes)
        with gui.add_folder("Scene"):
            self.style_control = gui.add_dropdown("style", names, initial_value=self.shown,
                                                  hint="the original scene or a stylised one")
            self.b_control = gui.add_dropdown("B", names, initial_value=names[min(1, len(names) - 1)],
                                              hint="the scene the A/B button swaps in")
            ab = gui.add_button("A/B", hint="swap the shown scene with B")
            shown, total = self.rows.n, self.rows.total
            gui.add_markdown(f"{shown:,} of {total:,} Gaussians (budget {self.budget:,}); colours at SH degree 0")
        self.style_control.on_update(lambda _: self.style_control.value != self.shown and self.pick(self.style_control.value))
        ab.on_click(lambda _: self.toggle_ab())
        if self.cameras:
            with gui.add_folder("Cameras"):
                labels = [c.frame_id or f"camera {i}" for i, c in enumerate(self.cameras)]
                self.camera_control = gui.add_dropdown("camera", labels, hint="a dataset camera")
                go = gui.add_button("go to camera", hint="or click a frustum in the scene")
                self.frusta_control = gui.add_checkbox("show cameras", True)
            go.on_click(lambda ev: self.go_to(ev.client, labels.index(self.camera_control.value)))
            self.frusta_control.on_update(lambda _: [setattr(h, "visible", self.frusta_control.value) for h in self.frusta])
        if self.boxes:
            show_blocks = self.server.gui.add_checkbox("show blocks", True)
            show_blocks.on_update(lambda _: [setattr(h, "visible", show_blocks.value) for h in self.boxes])
        if self.tracks is not None:
            lo, hi = self._frame_range()
            with gui.add_folder("Time"):
                self.frame_control = gui.add_slider("frame", lo, hi, 1, lo, hint="places the moving instances")
            self.frame_control.on_update(lambda _: self.frame_control.value != self.frame and self.set_frame(self.frame_control.value))
        # a new tab starts at the opening view (the report's still);
        # viser's client sorts (and so draws) splats only once its camera moves
        self.server.on_client_connect(self.open_view)

    def _frame_range(self) -> tuple[int, int]:
        idx = [c.frame_index for c in self.cameras if c.frame_index is not None]
        if not idx:
            idx = [f for t in self.tracks.tracks.values() for f in t.span]
        return (int(min(idx)), int(max(idx))) if idx else (0, 0)

    # ------------------------------------------------------------------ server
    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{self.server.get_port()}/"

    def stop(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped"
            self.server.stop()


def local_content(scenes: list[Path], manifest: Path | None = None) -> ViewerContent:
    """What ``fpgs-flow view --scene A --scene B ... [--manifest M]`` shows:
    each store or .ply by its name, the first as the scene the others are
    compared with."""
    names: dict[str, Path] = {}
    for s in scenes:
        path = Path(s)
        stem = path.stem if path.suffix.lower() == ".ply" else path.name
        if stem in ("store", "scene") and path.parent.name:  # `fpgs-flow stylize --out NAME` writes NAME/store
            stem = path.parent.name
        name, k = stem, 2
        while name in names:  # two files of one name: number them
            name, k = f"{stem} ({k})", k + 1
        names[name] = Path(s)
    first = next(iter(names))
    return ViewerContent(names.pop(first), first, styles=names, manifest=manifest)
