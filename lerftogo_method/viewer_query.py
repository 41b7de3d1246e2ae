"""The browser viewer's language query box and the DINO PCA colour output.

``ns-viewer`` (and ``ns-train --vis viewer``) collects the :class:`~nerfstudio.viewer.viewer_elements.ViewerElement`
attributes of the model into its "Custom Elements" panel. A model with a language field gets three:

* a text box for ``object; part`` (or one phrase);
* a "Run query" button — the submit: viser's text input reports every keystroke, and running a
  CLIP scale search per keystroke would stall a CPU viewer, so the query runs on the button;
* a read-only status line naming the outputs (``relevancy_0: blue mug | relevancy_1: handle``) or the
  reason a query was refused.

Submitting calls :meth:`ViewerQuery.submit`, which parses the text (:func:`parse_query`), calls
``model.set_positives`` so that renders gain ``relevancy_<i>`` (offered by the viewer's output
dropdown beside rgb/depth), and resets the DINO PCA. An empty query clears the relevancy outputs.

``dino_pca`` (:class:`StableDinoPca`): the rendered 128-d DINO as RGB in [0, 1], the first three
principal components fitted on the first render after a reset (each query) and then kept, so colours
do not flicker as the camera moves (nerfstudio's own ``pca`` colormap refits on every frame).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, List, Optional, Tuple

import numpy as np
import torch
from jaxtyping import Float
from nerfstudio.utils.rich_utils import CONSOLE
from nerfstudio.viewer.viewer_elements import ViewerButton, ViewerText
from torch import Tensor

from lerftogo_method.features.pca import fit_pca

if TYPE_CHECKING:
    from lerftogo_method.lerftogo_model import LerfTogoModel

QUERY_SEPARATOR = ";"
MAX_QUERY_PHRASES = 2
"""``object; part``: the object phrase, then optionally the part phrase."""


class QueryError(ValueError):
    """A query the model cannot run; the message is one sentence for the viewer's status line."""


def parse_query(text: str, max_phrases: int = MAX_QUERY_PHRASES) -> List[str]:
    """``"blue mug; handle"`` -> ``["blue mug", "handle"]``; ``"mug"`` -> ``["mug"]``; blank -> ``[]`` (clears).

    Whitespace around phrases is dropped and inner runs of whitespace collapse to one space. Raises
    :class:`QueryError` for an empty phrase (``"mug;"``, ``"; handle"``) or more than ``max_phrases``.
    """
    if not text or not text.strip():
        return []
    phrases = [" ".join(part.split()) for part in text.split(QUERY_SEPARATOR)]
    if any(not p for p in phrases):
        raise QueryError(f"query {text.strip()!r} has an empty phrase; write 'object' or 'object; part'")
    if len(phrases) > max_phrases:
        raise QueryError(f"query {text.strip()!r} has {len(phrases)} phrases; at most {max_phrases} "
                         f"('object; part') are allowed")
    return phrases


def describe_outputs(phrases: List[str]) -> str:
    """The status line: which ``relevancy_<i>`` output shows which phrase."""
    if not phrases:
        return "no query: relevancy outputs cleared"
    return " | ".join(f"relevancy_{i}: {p}" for i, p in enumerate(phrases))


@torch.no_grad()
def run_query(model: "LerfTogoModel", text: str) -> List[str]:
    """Parse ``text``, set the model's positives and reset its DINO PCA; returns the phrases.

    Raises :class:`QueryError` if the text does not parse or the model cannot encode text.
    """
    phrases = parse_query(text)
    if phrases and model.language_field is None:
        raise QueryError("this model has no language field (it was trained geometry-only)")
    try:
        model.set_positives(phrases)
    except RuntimeError as err:  # no text encoder
        raise QueryError(str(err)) from err
    model.dino_pca.reset()
    return phrases


class ViewerQuery:
    """The query box, its submit button and status line, bound to one model.

    The model keeps the three elements as attributes (that is where the viewer finds them); this object
    keeps the callback. Create it only for a model with a language field.
    """

    def __init__(self, model: "LerfTogoModel", default_query: str = "") -> None:
        self._model = model
        self.text = ViewerText("Query (object; part)", default_query,
                               hint="One phrase, or 'object; part'; press 'Run query'. Empty clears.")
        self.button = ViewerButton("Run query", cb_hook=lambda _: self.submit(self.text.value))
        self.status = ViewerText("Query status", "no query", disabled=True,
                                 hint="Which relevancy_<i> output shows which phrase")

    @property
    def elements(self) -> Tuple[ViewerText, ViewerButton, ViewerText]:
        return self.text, self.button, self.status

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
        self.status.value = describe_outputs(phrases)
        return phrases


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
