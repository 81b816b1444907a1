"""A merged model against the simulator's truth: distances both ways and coverage."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..registration.mesh import Mesh
from ..registration.meshing import distances_to_mesh, surface_samples
from ..simulate.ground_truth import GroundTruth


@dataclass
class ModelScore:
    """Distances in mm. ``to_truth_*``: samples of the model to the true mesh; ``from_truth_*``:
    the true surface the views saw to the model; ``mean`` and ``p95`` over both sets of
    samples together (the symmetric measure); ``coverage``: the share of the seen true
    surface within ``cover_distance`` of the model; ``samples`` per direction."""

    mean: float
    p95: float
    to_truth_mean: float
    to_truth_p95: float
    from_truth_mean: float
    from_truth_p95: float
    coverage: float
    cover_distance: float
    samples: int

    def as_dict(self) -> dict:
        return asdict(self)


def seen_truth(truths: list[GroundTruth]) -> np.ndarray:
    """The true surface points every view saw and lit (not mixed pixels), in the common
    frame (each view's ground-truth pose), N×3."""
    parts = []
    for gt in truths:
        keep = gt.lit_mask & ~gt.mixed_mask & np.all(np.isfinite(gt.points), axis=-1)
        parts.append(gt.world_points[keep])
    return np.concatenate(parts)


def model_distances(
    model: Mesh | np.ndarray, points: np.ndarray, chunk: int = 200_000
) -> np.ndarray:
    """Distance of ``points`` to the model: to its surface for a mesh, to the nearest model
    point for a point model (N×3 array)."""
    if isinstance(model, Mesh):
        return distances_to_mesh(points, model)
    d, _ = cKDTree(model).query(points, workers=-1)
    return d


def score_model(
    model: Mesh | np.ndarray,
    truth: Mesh,
    seen: np.ndarray,
    samples: int = 200_000,
    cover_distance: float = 0.5,
    seed: int = 0,
) -> ModelScore:
    """Compare a merged model (mesh, or N×3 points) with the true mesh, both directions."""
    rng = np.random.default_rng(seed)
    if isinstance(model, Mesh):
        own = surface_samples(model, samples, seed)
    else:
        own = model[rng.choice(len(model), min(samples, len(model)), replace=False)]
    to_truth = distances_to_mesh(own, truth)
    probe = seen[rng.choice(len(seen), min(samples, len(seen)), replace=False)]
    from_truth = model_distances(model, probe)
    both = np.concatenate([to_truth, from_truth])
    return ModelScore(
        mean=float(both.mean()),
        p95=float(np.percentile(both, 95)),
        to_truth_mean=float(to_truth.mean()),
        to_truth_p95=float(np.percentile(to_truth, 95)),
        from_truth_mean=float(from_truth.mean()),
        from_truth_p95=float(np.percentile(from_truth, 95)),
        coverage=float(np.mean(from_truth <= cover_distance)),
        cover_distance=cover_distance,
        samples=len(own),
    )
