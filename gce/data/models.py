"""CAD model clouds: dense area-weighted surface samples, then farthest-point sampling.

The shape stages and the sample builder need each instance's complete cloud in its
canonical frame (paper appendix: about 10k area-weighted samples per mesh, then FPS to 1024).
Meshes are read with trimesh. FPS uses
:func:`gce.geometry.pointops.farthest_point_sample` when that module is importable, and a
small local loop otherwise (the same greedy algorithm, start index 0).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import trimesh

from gce.errors import DataError

__all__ = ["dense_surface_samples", "farthest_point_sample", "load_mesh", "model_cloud"]


def load_mesh(path: Path) -> trimesh.Trimesh:
    """Load a mesh file as one :class:`trimesh.Trimesh` (a multi-part file is concatenated).

    Raises:
        DataError: The file is missing, unreadable or has no triangles.
    """
    if not path.is_file():
        raise DataError(
            f"{path}: the CAD model is missing. Check the dataset's model folder (see "
            "docs/datasets.md) or run `gce data check`."
        )
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as error:
        raise DataError(f"{path}: cannot read the mesh ({error}).") from error
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise DataError(f"{path}: the mesh has no triangles.")
    return loaded


def dense_surface_samples(mesh: trimesh.Trimesh, count: int, seed: int) -> np.ndarray:
    """``count`` points drawn uniformly over the mesh surface (area-weighted), float32."""
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float32)


def _local_fps(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    b, n, _ = xyz.shape
    indices = torch.zeros(b, npoint, dtype=torch.int64)
    distance = torch.full((b, n), float("inf"), dtype=xyz.dtype)
    farthest = torch.zeros(b, dtype=torch.int64)
    rows = torch.arange(b)
    for i in range(npoint):
        indices[:, i] = farthest
        centre = xyz[rows, farthest].unsqueeze(1)
        distance = torch.minimum(distance, ((xyz - centre) ** 2).sum(-1))
        farthest = distance.argmax(-1)
    return indices


def farthest_point_sample(points: np.ndarray, npoint: int) -> np.ndarray:
    """Indices ``(npoint,)`` of a greedy farthest-point subset of ``points (N, 3)``.

    Starts at index 0, so shuffling ``points`` first gives a different subset. Uses
    :func:`gce.geometry.pointops.farthest_point_sample` when available.
    """
    xyz = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)).unsqueeze(0)
    fps: Callable[[torch.Tensor, int], torch.Tensor]
    try:
        from gce.geometry.pointops import farthest_point_sample as fps
    except ImportError:
        fps = _local_fps
    return fps(xyz, npoint)[0].cpu().numpy().astype(np.int64)


def model_cloud(
    mesh: trimesh.Trimesh, npoint: int = 1024, dense: int = 10000, seed: int = 0
) -> np.ndarray:
    """The complete cloud of a mesh: ``dense`` area-weighted samples, FPS to ``npoint``.

    Args:
        mesh: The CAD model in its canonical frame.
        npoint: Points in the returned cloud.
        dense: Area-weighted samples drawn first.
        seed: Seed of the surface sampling (and of the FPS start through a shuffle).

    Returns:
        ``(npoint, 3)`` float32 points in the mesh's frame and unit.
    """
    samples = dense_surface_samples(mesh, dense, seed)
    samples = samples[np.random.default_rng(seed).permutation(len(samples))]
    return samples[farthest_point_sample(samples, npoint)]
