"""The interface of a dataset reader, shared by HouseCat6D and NOCS.

A reader knows a dataset's layout and nothing about training: it lists frames per split,
fills their labels on demand, lists the training instances (the only ones the shape stages
and prototypes may use, so test instances never leak), gives each CAD model's complete cloud,
validates the layout (``gce data check``) and counts frames and instances (``gce data stats``).
"""

from __future__ import annotations

import zlib
from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

import numpy as np

from gce.data.models import farthest_point_sample
from gce.data.records import CheckReport, FrameRecord
from gce.errors import UserError

__all__ = ["DatasetReader", "SplitStats"]

SplitStats = dict[str, dict[str, int]]
"""``{category: {"frames": n, "instances": n, "objects": n}}`` for one split."""


class DatasetReader(ABC):
    """Base of the dataset readers.

    Attributes:
        format: Layout name (``housecat6d``, ``nocs``), used in messages and ``--format``.
        categories: Class names in the dataset's id order (0-based index = category id).
        symmetric: 0-based ids of the classes symmetric about y (max-trace labels).
        splits: The split names this reader serves.

    Args:
        root: The dataset root folder.
    """

    format: ClassVar[str]
    categories: ClassVar[tuple[str, ...]]
    symmetric: ClassVar[frozenset[int]]
    splits: ClassVar[tuple[str, ...]] = ("train", "val", "test")

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._clouds: dict[tuple[str, int], np.ndarray] = {}

    @abstractmethod
    def frames(self, split: str) -> list[FrameRecord]:
        """The split's frames, in a deterministic order, labels not loaded yet."""

    @abstractmethod
    def load_labels(self, record: FrameRecord) -> FrameRecord:
        """Fill ``record.instances`` and ``record.gt`` from the label files; returns it."""

    @abstractmethod
    def training_instances(self) -> list[tuple[str, int]]:
        """``(model_id, category)`` of every training instance, sorted by category then id."""

    @abstractmethod
    def _dense_samples(self, model_id: str, count: int, seed: int) -> np.ndarray:
        """Dense surface samples ``(count or fewer, 3)`` of the model, stored model frame."""

    @abstractmethod
    def model_size(self, model_id: str) -> np.ndarray:
        """Box extents ``(3,)`` of the model in the stored model frame."""

    @abstractmethod
    def check(self) -> CheckReport:
        """Validate the layout: every file a split needs exists and parses."""

    def frames_exist(self, split: str) -> bool:
        """Whether ``split`` has at least one frame (``False`` when its folders are absent)."""
        try:
            return bool(self.frames(split))
        except UserError:
            return False

    def dense_cloud(self, model_id: str, count: int = 10000) -> np.ndarray:
        """Dense area-weighted surface samples of the model, stored frame (cached, seeded).

        HouseCat6D meshes are metric; NOCS model clouds are NOCS-normalised (multiply by the
        instance's ``model_scale`` for metres).
        """
        key = (model_id, -count)
        if key not in self._clouds:
            seed = zlib.crc32(model_id.encode())
            self._clouds[key] = self._dense_samples(model_id, count, seed)
        return self._clouds[key]

    def model_cloud(
        self, model_id: str, npoint: int = 1024, dense: int = 10000, shuffle_seed: int | None = None
    ) -> np.ndarray:
        """The model's complete cloud ``(npoint, 3)``: FPS over :meth:`dense_cloud`.

        Args:
            model_id: The model.
            npoint: Points of the returned cloud.
            dense: Dense samples FPS draws from.
            shuffle_seed: ``None`` for the fixed, cached cloud; otherwise the dense samples are
                shuffled with this seed first (a different FPS start, as the shape stage's
                per-epoch resampling).
        """
        key = (model_id, npoint)
        if shuffle_seed is None and key in self._clouds:
            return self._clouds[key]
        samples = self.dense_cloud(model_id, dense)
        seed = zlib.crc32(model_id.encode()) if shuffle_seed is None else shuffle_seed
        samples = samples[np.random.default_rng(seed).permutation(len(samples))]
        if len(samples) > npoint:
            cloud = samples[farthest_point_sample(samples, npoint)]
        elif len(samples) == npoint:
            cloud = samples
        else:
            cloud = samples[np.random.default_rng(seed).choice(len(samples), npoint)]
        if shuffle_seed is None:
            self._clouds[key] = cloud
        return cloud

    def stats(self) -> dict[str, SplitStats]:
        """Frames, object annotations and distinct instances per category and split."""
        result: dict[str, SplitStats] = {}
        for split in self.splits:
            per_cat: SplitStats = {}
            models: dict[str, set[str]] = {}
            for record in self.frames(split):
                self.load_labels(record)
                seen: set[str] = set()
                for inst in record.gt or []:
                    name = self.categories[inst.category]
                    entry = per_cat.setdefault(name, {"frames": 0, "objects": 0, "instances": 0})
                    entry["objects"] += 1
                    if name not in seen:
                        entry["frames"] += 1
                        seen.add(name)
                    if inst.model_id:
                        models.setdefault(name, set()).add(inst.model_id)
            for name, ids in models.items():
                per_cat[name]["instances"] = len(ids)
            result[split] = per_cat
        return result
