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
import time

import numpy as np

from .budget import DEFAULT_BUDGET, SplatRows, colours_at, concat_rows, open_scene, select
from .cameras import ViewerPose, block_boxes, move_client
from .discover import ViewerContent
from .progressive import DEFAULT_FACTOR, DEFAULT_FIRST, first_level, refinement_levels
from .splats import SplatArrays, dynamic_splats, rgb_of, static_splats


class SceneViewer:
    """A running viewer of ``content``; :attr:`url` is where to open it.

    The server listens at once, while the scene is read. It goes out in
    levels (:mod:`.progressive`): ``first`` Gaussians as soon as they are
    picked (:attr:`first_sent` is set then), then the rest of ``budget`` in
    levels ``factor`` times larger, each sent once the first browser tab has
    drawn the one before (:attr:`progress` records when). :attr:`refined`
    is set when all are."""

    def __init__(self, content: ViewerContent, *, host: str = "127.0.0.1", port: int = 8080,
                 budget: int = DEFAULT_BUDGET, first: int = DEFAULT_FIRST, factor: int = DEFAULT_FACTOR) -> None:
        import viser

        from fpgs_flow.engine import get_kind
        from fpgs_flow.engine.discovery import load_entry_points

        load_entry_points()  # the artifact kinds (manifest, boxes, blocks) register with the stage modules
        self.content = content
        self.budget, self.factor = budget, factor
        self.cameras = self._load_cameras(get_kind)
        self.tracks = get_kind("boxes").load(content.boxes) if content.boxes is not None else None
        self.layout = get_kind("blocks").load(content.blocks).layout() if content.blocks is not None else None
        centres = np.array([c.center for c in self.cameras]) if self.cameras else None
        self._camera_centres = centres
        self.progress: list[dict[str, float | int]] = []  # per level: rows, sent_at, drawn_at (time.perf_counter)
        source = open_scene(content.original)  # a missing or unreadable scene fails here, in one line
        self.total = int(source.n)
        self.levels: list[SplatRows] = []
        self._first = first
        self.first_sent = threading.Event()
        self._rows: SplatRows | None = None
        self._colours: dict[tuple[str, int], np.ndarray] = {}  # (style, level) -> its colours at the level's rows
        self._own: dict[str, SplatRows | None] = {}  # a scene with geometry of its own: its selection
        self._gathered: dict = {}  # scene_rows' colours of a style over every level, for one (style, level count)
        self._lock = threading.RLock()
        self._stopping = threading.Event()
        self.refined = threading.Event()
        self.refine_error: str | None = None
        self._opening_ready = threading.Event()
        self._opening = None
        # the websocket library logs every closed browser tab as an error with a traceback
        logging.getLogger("websockets").setLevel(logging.CRITICAL)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; `fpgs-flow view` prints the URL
            self.server = viser.ViserServer(host=host, port=port, label="fpgs-flow view", verbose=False)
        self.shown = next(iter(content.scenes))
        self.frame: float | None = None
        self._nodes: list = []  # the static splat group of each level (None: nothing static in it)
        self._node_geometry: str | None = None  # "" for the levels' rows, else the scene with rows of its own
        self._moving = None
        self._build_scene()
        self._build_gui()
        # the opening view and the first level are read side by side, while a tab loads the page
        threading.Thread(target=self._frame_opening, name="fpgs-view-opening", daemon=True).start()
        threading.Thread(target=self._refine, name="fpgs-view-refine", daemon=True).start()

    @property
    def rows(self) -> SplatRows:
        """Every Gaussian sent so far, ascending by row (waits for the first level)."""
        self._wait_first()
        with self._lock:
            if self._rows is None:
                self._rows = concat_rows(self.levels)
            return self._rows

    # ------------------------------------------------------------------ loading
    def _load_cameras(self, get_kind) -> list:
        from fpgs_flow.gaussians.camera import Camera

        if self.content.manifest is None:
            return []
        rows = get_kind("manifest").load(self.content.manifest).frame_rows()
        seq = self.content.sequence
        return [Camera.from_row(r) for r in rows if seq is None or r.get("sequence") in (None, seq)]

    def own_rows(self, name: str) -> SplatRows | None:
        """The selection of scene ``name`` when it has geometry of its own;
        None when it shares the original's (a stylised store with the scene's
        row count: stylize rewrites colours only), whose levels it is drawn by."""
        if name == self._original_name:
            return None
        if name not in self._own:
            source = open_scene(self.content.scenes[name])
            shares = source.n == self.levels[0].total
            self._own[name] = None if shares else select(source, self.budget, self._camera_centres)
        return self._own[name]

    def level_colours(self, name: str, k: int) -> np.ndarray | None:
        """The colours of scene ``name`` at level ``k``'s rows (None: the rows'
        own); only colours are read of a scene that shares the geometry."""
        if name == self._original_name:
            return None
        if (name, k) not in self._colours:
            self._colours[name, k] = colours_at(open_scene(self.content.scenes[name]), self.levels[k].index)
        return self._colours[name, k]

    def scene_rows(self, name: str) -> tuple[SplatRows, np.ndarray | None]:
        """All rows of scene ``name`` sent so far and its colours at them
        (None: the rows' own)."""
        own = self.own_rows(name)
        if own is not None:
            return own, None
        if name == self._original_name:
            return self.rows, None
        key = (name, len(self.levels))  # the time slider asks again at every frame: gathered once per level count
        if self._gathered.get("key") != key:
            dc = [self.level_colours(name, k) for k in range(len(self.levels))]
            order = np.argsort(np.concatenate([lv.index for lv in self.levels]), kind="stable")
            self._gathered = {"key": key, "dc": np.concatenate(dc)[order]}
        return self.rows, self._gathered["dc"]

    @property
    def _original_name(self) -> str:
        return next(iter(self.content.scenes))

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
                                    wxyz=wxyz, position=centre) for b, centre, wxyz, dims in block_boxes(self.layout)]

    def _frustum_scale(self) -> float:
        if len(self.cameras) < 2:
            return 0.3
        from scipy.spatial import cKDTree

        d, _ = cKDTree(self._camera_centres).query(self._camera_centres, k=2)
        return float(np.clip(0.5 * np.median(d[:, 1]), 1e-3, 10.0))

    def _send(self, name: str, splats: SplatArrays, handle):
        if handle is not None:
            handle.remove()
        if splats.n == 0:
            return None
        return self.server.scene.add_gaussian_splats(name, splats.centers, splats.covariances, splats.rgbs,
                                                     splats.opacities)

    # ------------------------------------------------------------------ actions
    def _wait_first(self, timeout: float = 600.0) -> None:
        if threading.current_thread().name != "fpgs-view-refine" and not self.first_sent.wait(timeout):
            raise TimeoutError(f"the first level of {self.content.original} was not read in {timeout:g} s")

    def show(self, name: str) -> None:
        """Draw scene ``name`` (the original or a style) in every client. A
        style of the same geometry only recolours the splat groups sent."""
        self._wait_first()
        with self._lock:
            self.shown = name
            own = self.own_rows(name)
            parts = [(own, None)] if own is not None else [(lv, self.level_colours(name, k)) for k, lv in enumerate(self.levels)]
            geometry = "" if own is None else name
            self._nodes += [None] * (len(parts) - len(self._nodes))
            for k, (rows, dc) in enumerate(parts):
                node = self._nodes[k]
                if node is not None and geometry == self._node_geometry:
                    node.rgbs = rgb_of((rows.sh_dc if dc is None else dc)[rows.instance_id < 0])
                else:
                    self._nodes[k] = self._send(f"/scene/static/{k}", static_splats(rows, dc), node)
            for node in self._nodes[len(parts):]:
                if node is not None:
                    node.remove()
            del self._nodes[len(parts):]
            self._node_geometry = geometry
            if self.tracks is not None and self.frame is not None:
                self._place_moving(self.frame)
            if self.style_control.value != name:
                self.style_control.value = name

    def set_frame(self, frame: float) -> None:
        """Place the moving instances at ``frame`` (a 4D scene)."""
        self._wait_first()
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
        self._opening_ready.wait(timeout=120)
        if self._opening is not None:
            cam, target = self._opening
            move_client(client, ViewerPose.of(cam), look_distance=float(np.linalg.norm(cam.center - target)))

    def _frame_opening(self) -> None:
        from fpgs_flow.evaluation.overview import framing_points, opening_view

        try:
            points = framing_points(open_scene(self.content.original))
            means = points if len(points) else self.rows.means
            if len(means):
                self._opening = opening_view(means, self._c2w, 960, 540)
        except Exception as exc:  # a tab then opens at viser's default camera
            import sys

            print(f"viewer: no opening view for {self.content.original}: {type(exc).__name__}: {exc}", file=sys.stderr)
        finally:
            self._opening_ready.set()

    # ------------------------------------------------------------------ levels
    def _refine(self) -> None:
        """The first level, then the levels after it (see the class doc),
        each once the previous one is drawn; a failure keeps what is
        shown and says why in :attr:`refine_error`."""
        import sys

        try:
            level = first_level(open_scene(self.content.original), self._first, self.budget, self._camera_centres)
            with self._lock:
                self.levels.append(level)
                self._rows = None
                self.show(self.shown)
                if self.tracks is not None:
                    self.set_frame(self.frame_control.value)
                self._mark_sent(0)
                self._count.content = self._count_text()
            self.first_sent.set()
            self._wait_drawn(0)  # the pass over the whole scene would slow the first frame: it comes after
            first, rest = self.levels[0], []
            if first.n < min(self.budget, first.total):
                full = select(open_scene(self.content.original), self.budget, self._camera_centres)
                rest = refinement_levels(full, first, self.budget, self.factor)
            for level in rest:
                if self._stopping.is_set():
                    return
                self._add_level(level)
                self._wait_drawn(len(self.levels) - 1)
        except Exception as exc:  # the viewer keeps showing the levels it has
            self.refine_error = f"{type(exc).__name__}: {exc}"
            sent = sum(lv.n for lv in self.levels)
            print(f"viewer: reading {self.content.original} stopped at {sent:,} Gaussians sent: {self.refine_error}",
                  file=sys.stderr)
        finally:
            self.first_sent.set()  # nothing more comes: nobody waits for it
            self.refined.set()

    def _mark_sent(self, k: int) -> None:
        self.progress.append({"level": k, "rows": self.levels[k].n, "sent_at": time.perf_counter()})

    def _add_level(self, level: SplatRows) -> None:
        with self._lock:
            self.levels.append(level)
            self._rows = None
            self._mark_sent(k := len(self.levels) - 1)
            if self.own_rows(self.shown) is None:  # drawn by the levels: only the new group goes out
                self._nodes.append(self._send(f"/scene/static/{k}", static_splats(level, self.level_colours(self.shown, k)), None))
                if self.tracks is not None and self.frame is not None and (level.instance_id >= 0).any():
                    self._place_moving(self.frame)
            self._count.content = self._count_text()

    def _wait_drawn(self, k: int, patience: float = 120.0) -> None:
        """Until the first connected tab has drawn level ``k``: for the first,
        a render it returns with splats on 1 % of it (viser draws a group
        once its camera has moved and the sort is done; after ``patience`` s
        without one, the next level goes out anyway); for a later one, the
        second render returned after the level was sent (the client mounts a
        new group a frame after its message; software WebGL may take minutes
        over a million splats, so it is waited for as long as the tab is open)."""
        returned, deadline = 0, time.perf_counter() + patience
        while not self._stopping.is_set() and (k or time.perf_counter() < deadline):
            clients = list(self.server.get_clients().values())
            if not clients:
                deadline = time.perf_counter() + patience  # nobody is looking yet: wait for a tab
                time.sleep(0.1)
                continue
            try:  # smaller renders than this come back empty from viser's client
                rgba = clients[0].get_render(120, 160, transport_format="png", timeout=3600)
            except Exception:  # the tab closed or timed out: ask the next one
                time.sleep(0.1)
                continue
            returned += 1
            if (returned >= 2 if k else (rgba[..., 3] > 0).mean() >= 0.01):
                self.progress[k]["drawn_at"] = time.perf_counter()
                return
            time.sleep(0.05)

    def _count_text(self) -> str:
        sent = sum(lv.n for lv in self.levels)
        more = "" if self.refined.is_set() or sent >= min(self.budget, self.total) else ", more on the way"
        return f"{sent:,} of {self.total:,} Gaussians (budget {self.budget:,}{more}); colours at SH degree 0"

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
            self._count = gui.add_markdown(self._count_text())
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
        self._stopping.set()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped"
            self.server.stop()

