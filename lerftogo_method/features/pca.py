"""PCA compression of DINO features to 128 dimensions, fitted once over a whole dataset.

The paper supervises LERF-TOGO's DINO head on 128-d PCA projections and, unlike N3F, does not
normalise them: the projections keep their scale (the first component, used for the top-down
foreground mask, carries most of the variance). One projection is fitted over all images of a
capture (a seeded subsample of at most ``max_samples`` feature vectors, spread over the images in
proportion to their size) so that every view lands in the same 128-d space.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Sequence, Union

import numpy as np
import torch
from jaxtyping import Float
from lerftogo_method.files import write_atomic


@dataclass
class PCAProjection:
    mean: Float[np.ndarray, "C"]
    components: Float[np.ndarray, "K C"]
    """Orthonormal rows, by decreasing explained variance."""
    explained_variance: Float[np.ndarray, "K"]

    @property
    def dims(self) -> int:
        return int(self.components.shape[0])

    @property
    def input_dim(self) -> int:
        return int(self.components.shape[1])

    def project(self, features: Union[np.ndarray, torch.Tensor]) -> Union[np.ndarray, torch.Tensor]:
        """(..., C) -> (..., K), centred, not normalised (float32; numpy in, numpy out)."""
        if isinstance(features, torch.Tensor):
            mean = torch.as_tensor(self.mean, device=features.device)
            comps = torch.as_tensor(self.components, device=features.device)
            return (features.float() - mean) @ comps.T
        return ((np.asarray(features, np.float32) - self.mean) @ self.components.T).astype(np.float32)

    def reconstruct(self, projected: np.ndarray) -> np.ndarray:
        return (np.asarray(projected, np.float32) @ self.components + self.mean).astype(np.float32)

    def to_arrays(self) -> Dict[str, np.ndarray]:
        return {"mean": self.mean, "components": self.components, "explained_variance": self.explained_variance}

    @classmethod
    def from_arrays(cls, arrays: Dict[str, np.ndarray]) -> "PCAProjection":
        proj = cls(np.asarray(arrays["mean"], np.float32), np.asarray(arrays["components"], np.float32),
                   np.asarray(arrays["explained_variance"], np.float32))
        k, c = proj.components.shape
        if proj.mean.shape != (c,) or proj.explained_variance.shape != (k,):
            raise ValueError(f"inconsistent PCA arrays: mean {proj.mean.shape}, components {proj.components.shape}, "
                             f"variance {proj.explained_variance.shape}")
        return proj

    def save(self, path: Path) -> None:
        """One ``.npz``, written atomically."""
        write_atomic(path, lambda f: np.savez(f, **self.to_arrays()))

    @classmethod
    def load(cls, path: Path) -> "PCAProjection":
        with np.load(path, allow_pickle=False) as data:
            return cls.from_arrays({k: data[k] for k in data.files})


def subsample_features(features: Sequence[np.ndarray], max_samples: int, seed: int = 0) -> Float[np.ndarray, "n C"]:
    """At most ``max_samples`` rows drawn without replacement, each image contributing by its size."""
    flats = [np.asarray(f).reshape(-1, np.asarray(f).shape[-1]) for f in features]
    total = sum(len(f) for f in flats)
    if total == 0:
        raise ValueError("no features to fit a PCA on")
    rng = np.random.default_rng(seed)
    if total <= max_samples:
        return np.concatenate(flats, axis=0).astype(np.float64)
    counts = np.floor(np.array([len(f) for f in flats]) * (max_samples / total)).astype(int)
    picks = [f[rng.choice(len(f), size=c, replace=False)] for f, c in zip(flats, counts) if c > 0]
    return np.concatenate(picks, axis=0).astype(np.float64)


def fit_pca(features: Union[np.ndarray, Sequence[np.ndarray]], dims: int = 128, max_samples: int = 100_000,
            seed: int = 0) -> PCAProjection:
    """Fit on (n, C) or on a list of (..., C) maps: eigen-decomposition of the float64 covariance."""
    samples = subsample_features([features] if isinstance(features, np.ndarray) else list(features), max_samples, seed)
    c = samples.shape[1]
    if dims > c:
        raise ValueError(f"cannot keep {dims} PCA dims of {c}-d features")
    mean = samples.mean(axis=0)
    centred = samples - mean
    cov = centred.T @ centred / max(len(samples) - 1, 1)
    # numpy's LAPACK: a 384x384 eigh takes milliseconds (torch's CPU eigh can stall for seconds on a busy machine).
    evals, evecs = np.linalg.eigh(cov)  # ascending
    order = np.argsort(evals)[::-1][:dims]
    comps = evecs[:, order].T
    # Deterministic signs: the largest-magnitude coordinate of every component is positive.
    signs = np.sign(comps[np.arange(dims), np.abs(comps).argmax(axis=1)])
    comps = comps * np.where(signs == 0, 1.0, signs)[:, None]
    variance = np.clip(evals[order], 0.0, None)
    return PCAProjection(mean.astype(np.float32), comps.astype(np.float32), variance.astype(np.float32))
