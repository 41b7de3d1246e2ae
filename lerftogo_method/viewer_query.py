"""The browser viewer's language query box and the DINO PCA colour output.

``ns-viewer`` (and ``ns-train --vis viewer``) collects the :class:`~nerfstudio.viewer.viewer_elements.ViewerElement`
attributes of the model into its "Custom Elements" panel. A model with a language field gets three:

* a text box for ``object; part`` (or one phrase);
* a "Run query" button — the submit: viser's text input reports every keystroke, and running a
  CLIP scale search per keystroke would stall a CPU viewer, so the query runs on the button;
* a status line (markdown, so it wraps instead of being cut off) naming the outputs
  (``relevancy_0: blue mug | relevancy_1: handle on blue mug``), the state of the render, or the reason
  a query was refused.

Submitting calls :meth:`ViewerQuery.submit`, which parses the text (:func:`parse_query`), calls
``model.set_positives`` so that renders gain ``relevancy_<i>`` (offered by the viewer's output
dropdown beside rgb/depth), and resets the DINO PCA. An empty query clears the relevancy outputs.
With ``object; part``, ``relevancy_1`` is the part *on that object* (the paper's conditional part query;
in a view: :func:`object_region_in_view`), not the part wherever it appears.

Staying responsive: nerfstudio runs element callbacks under the lock its render thread holds for a
whole frame, so a callback pressed during a slow render would wait for it (minutes at a high *Max res*
on a CPU). The button therefore also has a callback outside that lock, run first, which sets the status
to "running…" and interrupts the render in progress; the query itself then runs under the lock, and
nerfstudio's re-render is progressive (a coarse frame, then *Max res*). Each finished frame writes its
size and time to the status line, with a hint to lower *Max res* when a full frame would be slow.

``dino_pca`` (:class:`StableDinoPca`): the rendered 128-d DINO as RGB in [0, 1], the first three
principal components fitted on the first render after a reset (each query) and then kept, so colours
do not flicker as the camera moves (nerfstudio's own ``pca`` colormap refits on every frame).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import torch
from jaxtyping import Bool, Float
from nerfstudio.utils.rich_utils import CONSOLE
from nerfstudio.viewer.viewer_elements import ViewerButton, ViewerControl, ViewerElement, ViewerText
from torch import Tensor

from lerftogo_method.features.pca import fit_pca
from lerftogo_method.query_text import MAX_QUERY_PHRASES, QUERY_SEPARATOR, QueryError, parse_query  # noqa: F401  (the viewer's query rules)

if TYPE_CHECKING:
    from lerftogo_method.lerftogo_model import LerfTogoModel

SLOW_FRAME_S = 10.0
"""A full-resolution frame slower than this gets the hint to lower *Max res*."""


def describe_outputs(phrases: List[str]) -> str:
    """The status line: which ``relevancy_<i>`` output shows which phrase (a part: on its object)."""
    if not phrases:
        return "no query: relevancy outputs cleared"
    names = list(phrases) if len(phrases) < 2 else [phrases[0], f"{phrases[1]} on {phrases[0]}"]
    return " | ".join(f"relevancy_{i}: {p}" for i, p in enumerate(names))


MAX_SURFACE_ANGLE_DEG = 80.0
"""Neighbouring pixels lie on one surface unless the step between their points is steeper than this from
facing the camera (a depth discontinuity: one object in front of another)."""


def object_region_in_view(object_relevancy: Float[Tensor, "H W"], valid: Bool[Tensor, "H W"],
                          points: Optional[Float[Tensor, "H W 3"]] = None,
                          origin: Optional[Float[Tensor, "3"]] = None) -> Bool[Tensor, "H W"]:
    """The pixels of the queried object in one rendered view, for a part query conditioned on it.

    The object's best pixel, grown over the 8-connected pixels whose relevancy is at least halfway from
    0.5 (no closer to the phrase than the canonical negatives) to that best value and, given the pixels'
    surface ``points`` and the camera ``origin``, without crossing a depth discontinuity (a step between
    neighbours steeper than :data:`MAX_SURFACE_ANGLE_DEG`): one object, not every object that resembles the
    phrase, even where two of them overlap in the image. Empty when nothing beats 0.5.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rel = object_relevancy.detach().float().cpu().numpy()
    ok = valid.detach().cpu().numpy().astype(bool)
    h, w = rel.shape
    empty = torch.zeros(h, w, dtype=torch.bool, device=object_relevancy.device)
    if not ok.any():
        return empty
    best_value = float(rel[ok].max())
    if best_value <= 0.5:
        return empty
    candidates = ok & (rel >= 0.5 + 0.5 * (best_value - 0.5))
    best = int(np.argmax(np.where(ok, rel, -np.inf)))
    pts = None if points is None else points.detach().double().cpu().numpy().reshape(h, w, 3)
    if pts is not None:
        o = np.zeros(3) if origin is None else origin.detach().double().cpu().numpy().reshape(3)
        dist = np.linalg.norm(pts - o, axis=-1)
        unit = (pts - o) / np.maximum(dist, 1e-12)[..., None]
    index = np.arange(h * w).reshape(h, w)
    rows, cols = [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ys = slice(0, h - dy)
        xa, xb = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        a, b = index[ys, xa], index[dy:, xb]
        edge = candidates[ys, xa] & candidates[dy:, xb]
        if pts is not None:
            # the angle between the two rays, and the step between the points: a surface facing the camera
            # within MAX_SURFACE_ANGLE_DEG steps at most dist * angle / cos(MAX_SURFACE_ANGLE_DEG)
            cos_rays = np.clip(np.einsum("hwc,hwc->hw", unit[ys, xa], unit[dy:, xb]), -1.0, 1.0)
            limit = np.minimum(dist[ys, xa], dist[dy:, xb]) * np.arccos(cos_rays) / np.cos(np.radians(MAX_SURFACE_ANGLE_DEG))
            edge &= np.linalg.norm(pts[ys, xa] - pts[dy:, xb], axis=-1) <= limit
        rows.append(a[edge])
        cols.append(b[edge])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(h * w, h * w))
    _, labels = connected_components(graph, directed=False)
    region = (labels == labels[best]).reshape(h, w) & candidates
    return torch.from_numpy(region).to(object_relevancy.device)


@torch.no_grad()
def run_query(model: "LerfTogoModel", text: str) -> List[str]:
    """Parse ``text``, set the model's positives and reset its DINO PCA; returns the phrases.

    Raises :class:`QueryError` if the text does not parse or the model cannot encode text.
    """
    phrases = parse_query(text)
    if phrases and model.language_field is None:
        raise QueryError("this model has no language field (it was trained geometry-only)")
    try:
        model.set_positives(phrases, part_of_object=len(phrases) == 2)
    except RuntimeError as err:  # no text encoder
        raise QueryError(str(err)) from err
    model.dino_pca.reset()
    return phrases


def _markdown_text(text: str) -> str:
    """``text`` shown literally in markdown (phrases may hold ``*``, ``_`` …)."""
    return "".join(f"\\{c}" if c in "\\`*_{}[]()#+-.!|<>" else c for c in text)


class StatusLine(ViewerElement[str]):
    """A read-only line of text that wraps (viser markdown): a disabled text box cuts long text off."""

    def __init__(self, name: str, default_value: str) -> None:
        super().__init__(name)
        self._value = default_value

    def _create_gui_handle(self, viser_server) -> None:
        self.gui_handle = viser_server.gui.add_markdown(self._content(self._value))

    def install(self, viser_server) -> None:
        self._create_gui_handle(viser_server)

    def _content(self, value: str) -> str:
        return f"**{_markdown_text(self.name)}:** {_markdown_text(value)}"

    @property
    def value(self) -> str:
        return self._value

    @value.setter
    def value(self, value: str) -> None:
        self._value = value
        if self.gui_handle is not None:
            self.gui_handle.content = self._content(value)  # type: ignore[union-attr]


class _RunQueryButton(ViewerButton):
    """A button with a second callback, ``on_press``, that runs before ``cb_hook`` and outside the lock
    nerfstudio wraps ``cb_hook`` in (see the module docstring)."""

    def __init__(self, name: str, cb_hook: Callable[[ViewerButton], Any], on_press: Callable[[], None]) -> None:
        super().__init__(name, cb_hook=cb_hook)
        self.on_press = on_press

    def install(self, viser_server) -> None:
        self._create_gui_handle(viser_server)
        assert self.gui_handle is not None
        self.gui_handle.on_click(lambda _: self.on_press())  # viser runs a button's callbacks in order
        self.gui_handle.on_click(lambda _: self.cb_hook(self))


class ViewerQuery:
    """The query box, its submit button and status line, bound to one model.

    The model keeps the elements as attributes (that is where the viewer finds them); this object keeps the
    callbacks. Create it only for a model with a language field. ``control`` is nerfstudio's handle on the
    viewer (set up by the viewer), used to interrupt a render in progress.
    """

    def __init__(self, model: "LerfTogoModel", default_query: str = "") -> None:
        self._model = model
        self.text = ViewerText("Query (object; part)", default_query,
                               hint="One phrase, or 'object; part'; press 'Run query'. Empty clears.")
        self.button = _RunQueryButton("Run query", cb_hook=lambda _: self.submit(self.text.value), on_press=self.pressed)
        self.status = StatusLine("Query status", "no query")
        self.control = ViewerControl()
        self._phrases: List[str] = []

    @property
    def elements(self) -> Tuple[ViewerText, ViewerButton, StatusLine]:
        return self.text, self.button, self.status

    @property
    def installed(self) -> bool:
        """True once a viewer has installed the elements (only then do renders report to the status line)."""
        return self.text.gui_handle is not None

    def _viewer(self):
        return getattr(self.control, "viewer", None)

    def pressed(self) -> None:
        """First, outside the render lock: show that the query runs and interrupt the frame in progress."""
        text = " ".join(str(self.text.value).split())
        self.status.value = f"running: {text!r}…" if text else "clearing the query…"
        viewer = self._viewer()
        if viewer is not None:
            viewer._trigger_rerender()  # a "move": nerfstudio interrupts a full-resolution frame in progress

    def submit(self, text: str) -> List[str]:
        """The button's callback: run ``text`` as the model's query; a bad query only updates the status.

        Returns the phrases now queried (``[]`` on a refused or empty query).
        """
        try:
            phrases = run_query(self._model, text)
        except QueryError as err:
            self.status.value = f"error: {err}"
            CONSOLE.print(f"[bold yellow]Query not run:[/bold yellow] {err}")
            return []
        self._phrases = phrases
        self.status.value = f"running: {describe_outputs(phrases)}, coarse frame first…" if phrases and self.installed \
            else describe_outputs(phrases)
        return phrases

    def _max_res(self) -> Optional[int]:
        viewer = self._viewer()
        try:
            return int(viewer.control_panel.max_res) if viewer is not None else None
        except AttributeError:
            return None

    def render_started(self, height: int, width: int) -> None:
        """Called by the model as a frame with relevancy starts (render thread)."""
        if self._phrases:
            self.status.value = f"running: {describe_outputs(self._phrases)}, rendering {width}x{height} px…"

    def render_finished(self, info: Dict[str, float]) -> None:
        """Called by the model as a frame with relevancy is done: what it showed, how long it took, and a
        hint to lower *Max res* when a full-resolution frame is slow."""
        if not self._phrases or not info:
            return
        h, w, seconds = int(info["height"]), int(info["width"]), float(info["seconds"])
        line = f"{describe_outputs(self._phrases)} ({w}x{h} px in {seconds:.1f} s)"
        max_res = self._max_res()
        if max_res is not None and seconds > 0:
            aspect = w / max(h, 1)
            full_rays = max_res * max_res * min(aspect, 1.0 / aspect)
            full_s = seconds * full_rays / max(w * h, 1)
            if full_s > SLOW_FRAME_S:
                line += (f"; a {max_res}-px frame takes about {full_s:.0f} s here: lower Max res "
                         f"(Render options) for faster updates")
        self.status.value = line


class StableDinoPca:
    """DINO features (..., C) -> RGB (..., 3) in [0, 1] through a PCA fitted once, then reused.

    The fit (first call after :meth:`reset`) keeps the top three components of a seeded subsample of
    the non-empty pixels and maps each component's 1st..99th percentile to [0, 1] (clamped). The fitted
    state is swapped as one tuple, so a reset racing a render never leaves a half-fitted projection.
    """

    def __init__(self, max_fit_samples: int = 20_000, percentile: float = 1.0, seed: int = 0) -> None:
        self.max_fit_samples = max_fit_samples
        self.percentile = percentile
        self.seed = seed
        self._fit: Optional[Tuple[Tensor, Tensor, Tensor, Tensor]] = None  # mean (C), components (3, C), low, high (3)

    @property
    def fitted(self) -> bool:
        return self._fit is not None

    def reset(self) -> None:
        """Refit on the next call."""
        self._fit = None

    def fit(self, features: Float[Tensor, "*bs C"]) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Fit (and keep) the projection on ``features``; returns mean, components, low, high."""
        flat = features.detach().reshape(-1, features.shape[-1]).float().cpu().numpy()
        nonzero = np.abs(flat).sum(axis=-1) > 1e-6  # rays that hit nothing render zero features
        if nonzero.sum() >= 3:
            flat = flat[nonzero]
        pca = fit_pca(flat, dims=3, max_samples=self.max_fit_samples, seed=self.seed)
        projected = pca.project(flat)
        low = np.percentile(projected, self.percentile, axis=0)
        high = np.maximum(np.percentile(projected, 100.0 - self.percentile, axis=0), low + 1e-6)
        fit = tuple(torch.as_tensor(np.asarray(a, np.float32)) for a in (pca.mean, pca.components, low, high))
        self._fit = fit  # type: ignore[assignment]
        return fit  # type: ignore[return-value]

    def __call__(self, features: Float[Tensor, "*bs C"]) -> Float[Tensor, "*bs 3"]:
        fit = self._fit
        if fit is None:
            fit = self.fit(features)
        mean, components, low, high = (t.to(features.device) for t in fit)
        projected = (features.float() - mean) @ components.T
        return ((projected - low) / (high - low)).clamp(0.0, 1.0)
