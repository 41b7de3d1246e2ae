"""``lerftogo-grasp-viewer``: a browser app (viser) for ``"object; part"`` grasp queries on a loaded scene.

Example: lerftogo-grasp-viewer --scene-gt outputs/capture --query "mug; handle"
(or ``--load-config outputs/.../config.yml`` for a trained model), then open http://127.0.0.1:8080.

The scene and its point cloud are built once at start; each query runs the whole grasping stage
(:func:`grasping.grasp_query.run_grasp_query`) on that cloud. The page shows the cloud (RGB, or coloured
by the part relevancy after a query), the object mask as a highlighted cloud, and the top-K grasps as
parallel-jaw gripper meshes coloured by score. The semantic-weight slider re-ranks the last query's grasps
from their stored semantic and geometric parts (``s = w sem + (1 - w) geom``) without re-running it.

All app logic lives in :class:`GraspViewer`; the GUI callbacks call its public methods and nothing else,
so tests drive the same code paths headless.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import tyro
import viser
from jaxtyping import Float, Int
from rich.console import Console
from rich.markup import escape
from typing_extensions import Annotated

from robot.hardware.grasp_row import check_grasps, depths, rotations, translations, widths, with_scores
from grasping.grasp_query import GraspQueryConfig, GraspQueryResult, NoGraspError, run_grasp_query
from grasping.object_extraction import ObjectNotFoundError
from grasping.ranking import RankedGrasps, RankingConfig
from grasping.scene import GraspScene, load_grasp_scene
from lerftogo_method.query_text import parse_object_part
from grasping.scene_cloud import SceneCloud, cached_scene_cloud
from robot.cli_exit import exit_with
from robot.hardware.gripper import DEFAULT_GRIPPER, ParallelGripper

__all__ = [
    "CLOUD_NODE",
    "GRASP_NODE_PREFIX",
    "MASK_NODE",
    "GraspViewer",
    "GraspViewerCliArgs",
    "GraspViewerConfig",
    "QuerySummary",
    "entrypoint",
    "gripper_mesh",
    "rerank",
]

CLOUD_NODE = "/scene/cloud"
MASK_NODE = "/scene/object_mask"
GRASP_NODE_PREFIX = "/grasps/"
"""Grasp meshes are ``/grasps/000``, ``/grasps/001``, ... by displayed rank: re-using names lets viser's
persistent message buffer replace old meshes instead of growing with every query."""


# -- geometry -----------------------------------------------------------------------------------


_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
    dtype=np.int64,
)
"""Outward-facing (counter-clockwise seen from outside) triangles of the corners made by :func:`_box`."""


def _box(lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
    """The 8 corners of an axis-aligned box: bottom face (z = lo) then top face, counter-clockwise from above."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                     [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)


def gripper_mesh(
    grasp: Float[np.ndarray, "17"], gripper: ParallelGripper = DEFAULT_GRIPPER
) -> Tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]:
    """World-frame vertices and faces of the robot's gripper (:mod:`robot.hardware.gripper`: pads, finger
    links, palm, body), open for one grasp row: the boxes the sampler and the motion planner check."""
    g = check_grasps(np.asarray(grasp).reshape(1, -1))
    boxes = gripper.grasp_boxes(float(widths(g)[0]), float(depths(g)[0]))
    local = np.concatenate([_box(b.lo, b.hi) for b in boxes])
    faces = np.concatenate([_BOX_FACES + 8 * i for i in range(len(boxes))])
    return local @ rotations(g)[0].T + translations(g)[0], faces


def rerank(ranked: RankedGrasps, ranking: RankingConfig) -> Tuple[Float[np.ndarray, "N 17"], Float[np.ndarray, "N"], Int[np.ndarray, "N"]]:
    """Re-sort a query's grasps under other weights from their stored parts, without re-running the query.

    Returns the grasps with the new combined score in column 0 (best first), those scores, and the
    indices into ``ranked``'s arrays; ties keep ``ranked``'s order, as :func:`grasping.ranking.rank_grasps`.
    """
    score = ranking.semantic_weight * ranked.semantic + ranking.geometric_weight * ranked.geometric
    order = np.argsort(-score, kind="stable")
    return with_scores(ranked.grasps, score)[order], score[order], order


def _colormap(name: str, values: np.ndarray) -> np.ndarray:
    """uint8 RGB of ``values`` in [0, 1] through a matplotlib colormap."""
    import matplotlib

    return (np.asarray(matplotlib.colormaps[name](np.clip(values, 0.0, 1.0)))[..., :3] * 255).astype(np.uint8)


def _normalise(values: np.ndarray) -> np.ndarray:
    """Min-max to [0, 1]; all ones when the values are (nearly) equal, so a single grasp reads as best."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return values
    lo, hi = float(values.min()), float(values.max())
    return np.ones_like(values) if hi - lo < 1e-12 else (values - lo) / (hi - lo)


# -- the app ------------------------------------------------------------------------------------


@dataclass
class GraspViewerConfig:
    _target: type = field(default_factory=lambda: GraspViewer)
    host: str = "127.0.0.1"
    port: int = 8080
    """Viser moves on to the next free port when this one is taken; the app reports the one it got."""
    grasp: GraspQueryConfig = field(default_factory=GraspQueryConfig)
    """How each query runs; its ``cloud`` settings build the scene cloud and its ranking weights are
    replaced by the slider's."""
    semantic_weight: float = 0.95
    """Initial slider value; the geometric weight is ``1 - semantic_weight`` (the paper's 0.95 / 0.05)."""
    top_k: int = 10
    """Grasps drawn initially."""
    max_top_k: int = 50
    """Upper end of the "grasps shown" slider (each grasp is one mesh sent to the browser)."""
    gripper: ParallelGripper = field(default_factory=lambda: DEFAULT_GRIPPER)
    """The gripper drawn at each grasp (the robot's, by default)."""
    point_size: float = 0.004
    """Scene-cloud point size in metres (about the cloud's voxel spacing)."""
    mask_color: Tuple[int, int, int] = (255, 0, 200)
    grasp_colormap: str = "RdYlGn"
    """Scores are min-max normalised over all of a query's grasps, not only the shown ones, so colours stay put as K changes."""
    relevancy_colormap: str = "turbo"
    """The part relevancy, min-max normalised over the object's points; other points are dimmed RGB."""
    verbose: bool = False
    """Let viser print each browser connection."""

    def setup(self, scene: GraspScene, cloud: Optional[SceneCloud] = None) -> "GraspViewer":
        return self._target(self, scene, cloud)


@dataclass(frozen=True)
class QuerySummary:
    """What one press of Run did: the status line and the best grasp's score parts."""

    query: str
    ok: bool
    status: str
    """The status line shown in the page (the error message when ``ok`` is False)."""
    object_phrase: Optional[str] = None
    part_phrase: Optional[str] = None
    num_grasps: int = 0
    num_object_points: int = 0
    best_score: Optional[float] = None
    best_semantic: Optional[float] = None
    best_geometric: Optional[float] = None
    seconds: float = 0.0


class GraspViewer:
    """A viser server over one scene: query box, Run button, weight and K sliders, cloud and grasp meshes.

    A failed query (bad syntax, object not found, no grasp) clears the previous query's drawings, so
    the scene never shows grasps for a query other than the one in the status line.
    """

    def __init__(self, config: GraspViewerConfig, scene: GraspScene, cloud: Optional[SceneCloud] = None) -> None:
        if not 0.0 <= config.semantic_weight <= 1.0:
            raise ValueError(f"semantic_weight must lie in [0, 1], got {config.semantic_weight}")
        if not 1 <= config.top_k <= config.max_top_k:
            raise ValueError(f"top_k must lie in [1, max_top_k={config.max_top_k}], got {config.top_k}")
        self.config = config
        self.scene = scene
        self.cloud = cloud if cloud is not None else cached_scene_cloud(scene, config.grasp.cloud)[0]
        self.result: Optional[GraspQueryResult] = None
        self.last_summary: Optional[QuerySummary] = None
        self.semantic_weight = float(config.semantic_weight)
        self.top_k = int(config.top_k)
        self._state_lock = threading.RLock()  # scene state and drawing
        self._query_lock = threading.Lock()  # one query at a time
        self._grasps = np.zeros((0, 17))
        self._colors = np.zeros((0, 3), np.uint8)
        self._grasp_handles: List[viser.MeshHandle] = []
        self._mask_handle: Optional[viser.PointCloudHandle] = None

        self.server = viser.ViserServer(host=config.host, port=config.port, label="LERF-TOGO grasps", verbose=config.verbose)
        self.server.scene.set_up_direction("+z")
        self.server.on_client_connect(self._on_connect)
        gui = self.server.gui
        self.gui_query = gui.add_text("object; part", initial_value="", hint="e.g. 'mug; handle'; press Enter or Run")
        self.gui_run = gui.add_button("Run")
        self.gui_weight = gui.add_slider("semantic weight", min=0.0, max=1.0, step=0.01, initial_value=self.semantic_weight,
                                         hint="s = w semantic + (1 - w) geometric; re-ranks without re-running")
        self.gui_top_k = gui.add_slider("grasps shown", min=1, max=config.max_top_k, step=1, initial_value=self.top_k)
        self.gui_relevancy = gui.add_checkbox("relevancy colours", initial_value=True)
        self.gui_mask = gui.add_checkbox("object mask", initial_value=False)
        gui.add_markdown(f"scene **{_escape_md(scene.name)}**, {len(self.cloud)} points; features: {_escape_md(scene.feature_source)}"
                         + enter_presses_button_mdx(self.gui_query, self.gui_run))
        self.gui_status = gui.add_markdown(IDLE_STATUS)
        # Viser text inputs fire on every keystroke, so a query runs on Run, or Enter (which presses Run).
        self.gui_run.on_click(lambda _: self.run_query(self.gui_query.value))
        self.gui_query.on_update(self._on_query_edited)
        self.gui_weight.on_update(lambda event: self.set_semantic_weight(event.target.value))
        self.gui_top_k.on_update(lambda event: self.set_top_k(event.target.value))
        self.gui_relevancy.on_update(lambda _: self._draw_cloud())
        self.gui_mask.on_update(lambda _: self._draw_mask())
        self._draw_cloud()

    # -- public API (what the GUI callbacks call) -----------------------------------------------
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.port}"

    @property
    def ranking(self) -> RankingConfig:
        return replace(self.config.grasp.ranking, semantic_weight=self.semantic_weight, geometric_weight=1.0 - self.semantic_weight)

    @property
    def grasps(self) -> Float[np.ndarray, "N 17"]:
        """The last query's grasps under the current weights (best first, combined score in column 0)."""
        with self._state_lock:
            return self._grasps.copy()

    @property
    def shown_grasps(self) -> Float[np.ndarray, "K 17"]:
        with self._state_lock:
            return self._grasps[: len(self._grasp_handles)].copy()

    def grasp_node_names(self) -> List[str]:
        """Scene node names of the drawn grasp meshes, best first."""
        with self._state_lock:
            return [f"{GRASP_NODE_PREFIX}{i:03d}" for i in range(len(self._grasp_handles))]

    def run_query(self, text: str) -> QuerySummary:
        """Run ``"object; part"`` on the scene, draw the result and return its summary (errors included)."""
        if not self._query_lock.acquire(blocking=False):
            return QuerySummary(text, False, "a query is already running; wait for it to finish")
        start = time.perf_counter()
        try:
            self.gui_run.disabled = True
            if self.gui_query.value != text:  # a query from code (--query, tests) shows in the box too
                self.gui_query.value = text
            try:
                obj, part = parse_object_part(text)
                self._set_status(f"running *{_escape_md(text)}* ...")
                result = run_grasp_query(self.scene, obj, part, replace(self.config.grasp, ranking=self.ranking), cloud=self.cloud,
                                         progress=lambda stage: self._set_status(f"running *{_escape_md(text)}*: {_escape_md(stage.replace('_', ' '))} ..."))
            except (ValueError, ObjectNotFoundError, NoGraspError) as err:
                summary = QuerySummary(text, False, str(err), seconds=time.perf_counter() - start)
                with self._state_lock:
                    self.result = None
                    self._set_grasps(np.zeros((0, 17)))
                    self._draw_cloud()
                    self._draw_mask()
                    self._finish(summary, f"**error:** {_escape_md(str(err))}")
                return summary
            except Exception as err:  # a bug, not a user error: say so in the page, keep the traceback
                self._finish(QuerySummary(text, False, f"query failed: {type(err).__name__}: {err}"),
                             f"**query failed** ({type(err).__name__}): {_escape_md(str(err))}")
                raise
            with self._state_lock:
                self.result = result
                grasps, _, _ = rerank(result.ranked, self.ranking)
                self._set_grasps(grasps)
                self._draw_cloud()
                self._draw_mask()
                summary = self._summary(text, time.perf_counter() - start)
                self._finish(summary, _escape_md(summary.status))
            return summary
        finally:
            self.gui_run.disabled = False
            self._query_lock.release()

    def set_semantic_weight(self, weight: float) -> Float[np.ndarray, "N 17"]:
        """Re-rank the last query's grasps with ``s = w sem + (1 - w) geom`` and redraw; returns them."""
        w = float(weight)
        if not 0.0 <= w <= 1.0:
            raise ValueError(f"the semantic weight must lie in [0, 1], got {w}")
        with self._state_lock:
            if w == self.semantic_weight:  # e.g. the slider echoing a value set here
                return self._grasps.copy()
            self.semantic_weight = w
            if self.gui_weight.value != w:
                self.gui_weight.value = w
            if self.result is not None:
                grasps, _, _ = rerank(self.result.ranked, self.ranking)
                self._set_grasps(grasps)
                self._refresh_summary()
            return self._grasps.copy()

    def set_top_k(self, k: int) -> int:
        """Show the best ``k`` grasps (clipped to how many there are); returns how many are drawn."""
        k = int(k)
        if not 1 <= k <= self.config.max_top_k:
            raise ValueError(f"the number of grasps shown must lie in [1, {self.config.max_top_k}], got {k}")
        with self._state_lock:
            if k == self.top_k:
                return len(self._grasp_handles)
            self.top_k = k
            if self.gui_top_k.value != k:
                self.gui_top_k.value = k
            self._draw_grasps(changed_from=len(self._grasp_handles))
            self._refresh_summary()
            return len(self._grasp_handles)

    def stop(self) -> None:
        """Close the server's socket and its worker threads."""
        self.server.stop()

    # -- internals ----------------------------------------------------------------------------
    def _summary(self, text: str, seconds: float) -> QuerySummary:
        r = self.result
        assert r is not None
        _, score, order = rerank(r.ranked, self.ranking)
        n, best = len(score), int(order[0])
        sem, geom = float(r.ranked.semantic[best]), float(r.ranked.geometric[best])
        status = (f"{n} grasps on '{r.object_phrase}' ({int(r.object_mask.sum())} points), part '{r.part_phrase}'; best "
                  f"s = {score[0]:.3f} = {self.semantic_weight:.2f} x semantic {sem:.3f} + {1 - self.semantic_weight:.2f} x "
                  f"geometric {geom:.3f}; showing {min(self.top_k, n)}; {seconds:.1f} s")
        return QuerySummary(text, True, status, r.object_phrase, r.part_phrase, n, int(r.object_mask.sum()), float(score[0]),
                            sem, geom, seconds)

    def _on_query_edited(self, event: viser.GuiEvent) -> None:
        """Typing replaces the last query's status with what Enter would run, so the page never shows a
        result beside a query it is not for (the drawings stay until the next query replaces them)."""
        if event.client is None or self._query_lock.locked():  # set from code (run_query), or a query is running
            return
        text = str(self.gui_query.value)
        if self.last_summary is not None and text == self.last_summary.query:
            self._set_status(self._status_markdown(self.last_summary))
        else:
            self._set_status(f"press Enter or Run to query *{_escape_md(text)}*" if text.strip() else IDLE_STATUS)

    @staticmethod
    def _status_markdown(summary: QuerySummary) -> str:
        return _escape_md(summary.status) if summary.ok else f"**error:** {_escape_md(summary.status)}"

    def _refresh_summary(self) -> None:
        """Re-state the last successful query's summary under the current weight and K."""
        if self.result is not None and self.last_summary is not None and self.last_summary.ok:
            summary = self._summary(self.last_summary.query, self.last_summary.seconds)
            self._finish(summary, _escape_md(summary.status))

    def _finish(self, summary: QuerySummary, markdown: str) -> None:
        self.last_summary = summary
        self._set_status(markdown)

    def _set_status(self, markdown: str) -> None:
        self.gui_status.content = markdown

    def _set_grasps(self, grasps: np.ndarray) -> None:
        """New ranked grasps: colours from their scores, then redraw every shown mesh."""
        self._grasps = check_grasps(grasps)
        self._colors = _colormap(self.config.grasp_colormap, _normalise(self._grasps[:, 0]))
        self._draw_grasps(changed_from=0)

    def _draw_grasps(self, changed_from: int) -> None:
        """(Re)draw ranks ``changed_from`` .. K-1 and remove the meshes beyond K."""
        k = min(self.top_k, len(self._grasps))
        for i in range(changed_from, k):
            verts, faces = gripper_mesh(self._grasps[i], self.config.gripper)
            handle = self.server.scene.add_mesh_simple(f"{GRASP_NODE_PREFIX}{i:03d}", verts, faces, flat_shading=True,
                                                       color=tuple(int(c) for c in self._colors[i]), side="double")
            if i < len(self._grasp_handles):
                self._grasp_handles[i] = handle
            else:
                self._grasp_handles.append(handle)
        for handle in self._grasp_handles[k:]:
            handle.remove()
        del self._grasp_handles[k:]

    def _cloud_colors(self) -> np.ndarray:
        rgb = (np.clip(self.cloud.colors, 0.0, 1.0) * 255).astype(np.uint8)
        r = self.result
        if r is None or not self.gui_relevancy.value:
            return rgb
        out = (rgb * 0.4).astype(np.uint8)
        m = r.object_mask
        if m.any():
            out[m] = _colormap(self.config.relevancy_colormap, _normalise(r.scene_relevancy[m]))
        return out

    def _draw_cloud(self) -> None:
        with self._state_lock:
            self.server.scene.add_point_cloud(CLOUD_NODE, self.cloud.points.astype(np.float32), self._cloud_colors(),
                                              point_size=self.config.point_size, point_shape="rounded")

    def _draw_mask(self) -> None:
        with self._state_lock:
            r = self.result
            if r is None or not r.object_mask.any():
                if self._mask_handle is not None:
                    self._mask_handle.remove()
                    self._mask_handle = None
                return
            self._mask_handle = self.server.scene.add_point_cloud(
                MASK_NODE, self.cloud.points[r.object_mask].astype(np.float32), self.config.mask_color,
                point_size=1.5 * self.config.point_size, point_shape="rounded", visible=bool(self.gui_mask.value))

    def _on_connect(self, client: viser.ClientHandle) -> None:
        """Start each browser looking at the workspace from the front, 50 deg above the table."""
        lo, hi = self.scene.workspace()
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.05])
        elevation, distance = np.radians(50.0), 0.6
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = centre + distance * np.array([0.0, -np.cos(elevation), np.sin(elevation)])
        client.camera.look_at = centre


IDLE_STATUS = "enter *object; part* and press Enter or Run"


def _escape_md(text: str) -> str:
    """Text shown verbatim in viser's markdown, which is MDX: besides markdown's ``*`` or ``_``, ``{`` starts
    a JavaScript expression and ``<`` a JSX tag; an unescaped one fails to render, and the page would go on
    showing the previous status."""
    return "".join("\\" + c if c in "\\`*_[]<>#|{}~" else c for c in str(text))


def enter_presses_button_mdx(text: viser.GuiInputHandle, button: viser.GuiButtonHandle) -> str:
    """An MDX expression for a viser markdown element that makes Enter in ``text`` press ``button``.

    viser 0.2.7's text input sends keystrokes, not Enter, and its markdown is MDX evaluated in the page, so
    a ``{...}`` expression can install one keydown listener (once per page). The input is found through
    its label (``label[for=<text id>]``, in the same row); the click waits 150 ms so that the input's last
    keystroke, sent through viser's 50 ms message throttle, reaches the server before the button press."""
    text_id, button_id = json.dumps(text._impl.id), json.dumps(button._impl.id)
    js = (
        "(() => { if (typeof document === 'undefined') return null; "
        f"const key = '__lerftogo_enter_' + {text_id}; if (window[key]) return null; window[key] = true; "
        "document.addEventListener('keydown', (event) => { "
        "if (event.key !== 'Enter' || event.isComposing || !event.target || event.target.tagName !== 'INPUT') return; "
        f"let row = document.querySelector('label[for=\"' + {text_id} + '\"]'); let depth = 0; "
        "while (row && depth !== 5 && !row.contains(event.target)) { row = row.parentElement; depth += 1; } "
        "if (!row || depth === 5 || row.querySelectorAll('input').length !== 1) return; "
        "event.preventDefault(); "
        f"setTimeout(() => {{ const b = document.getElementById({button_id}); if (b && !b.disabled) b.click(); }}, 150); "
        "}, true); return null; })()"
    )
    return "{" + js + "}"


# -- command line -------------------------------------------------------------------------------


@dataclass
class GraspViewerCliArgs:
    load_config: Optional[Path] = None
    """config.yml of a trained lerftogo model (what ns-train wrote)."""
    scene_gt: Optional[Path] = None
    """Output directory of lerftogo-sim-capture: its ground truth stands in for a trained model."""
    query: Optional[str] = None
    """Query to run at start, e.g. "mug; handle"."""
    objects: Optional[str] = None
    """Comma-separated list of the scene's objects ('blue mug, white mug, teapot'): on a trained model, object
    extraction tells look-alike neighbours apart with them (a simulated capture's manifest lists its own)."""
    viewer: Annotated[GraspViewerConfig, tyro.conf.arg(name="")] = field(default_factory=GraspViewerConfig)


def main(args: GraspViewerCliArgs, console: Optional[Console] = None, serve_forever: bool = True) -> int:
    """Load, serve and (with ``serve_forever``) block until Ctrl-C. Exit status 2 on bad input; a start
    query that finds nothing is reported like one from the page, and the app keeps serving."""
    console = console or Console(width=120)
    from grasping.task_planner.cli import split_objects

    try:
        if args.query is not None:
            parse_object_part(args.query)  # fail before the slow loading
        with console.status("loading the scene"):
            scene = load_grasp_scene(args.load_config, args.scene_gt,
                                     split_objects(args.objects) if args.objects else None)
        with console.status("building the scene point cloud"):
            cloud, _ = cached_scene_cloud(scene, args.viewer.grasp.cloud, console=console)
        viewer = args.viewer.setup(scene, cloud)
    except (ValueError, FileNotFoundError) as err:
        console.print(f"[bold red]error:[/bold red] {escape(str(err))}", highlight=False, soft_wrap=True)
        return 2
    try:
        console.print(f"[bold green]serving[/bold green] {escape(scene.name)} ({len(cloud)} points) at {viewer.url}", highlight=False)
        if args.query is not None:
            with console.status(f"running {args.query!r}"):
                summary = viewer.run_query(args.query)
            style = "green" if summary.ok else "yellow"
            console.print(f"[{style}]{escape(args.query)}:[/{style}] {escape(summary.status)}", highlight=False, soft_wrap=True)
        while serve_forever:
            time.sleep(3600.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def entrypoint(argv: Optional[Sequence[str]] = None) -> None:
    exit_with(lambda: main(tyro.cli(GraspViewerCliArgs, args=argv, description=__doc__)))


if __name__ == "__main__":
    entrypoint()
