"""Map-style datasets over a reader: pose samples, complete CAD clouds, the epoch sampler.

- :class:`PoseDataset`: training draws **one random instance per image** per epoch (AG-Pose
  ``provider/housecat6d_dataset.py``); evaluation has one item per (frame, instance) with more than
  ``min_pixels`` valid
  depth pixels in its crop, filtered when the index is built so batches stay full (the
  filtered instances stay in ``frame_ground_truth`` as misses).
- :class:`ShapeCloudDataset`: stage-1 complete clouds of the training instances, a fresh FPS
  subset per epoch (docs/reference-behaviour.md#stage-1-data).
- :class:`EpochSampler`: yields ``(epoch, index)`` so every sample's randomness is seeded
  from (seed, epoch, index) inside worker processes, and resume is exact.

Bad data: a :class:`~gce.errors.DataError` propagates, or with ``skip_bad`` the item becomes
a :class:`Skipped` marker that :func:`collate` drops and reports in ``batch["skipped"]``.
A bad sample is never replaced by another one.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, default_collate

from gce.data.reader import DatasetReader
from gce.data.records import FrameRecord, InstanceLabel
from gce.data.sample import LoadedFrame, SampleConfig, build_sample, instance_pixels, load_frame
from gce.errors import DataError

__all__ = [
    "EpochSampler",
    "MixedPoseDataset",
    "PoseDataset",
    "ShapeCloudDataset",
    "Skipped",
    "collate",
]


@dataclasses.dataclass
class Skipped:
    """A sample left out with ``skip_bad``: which one and why."""

    key: str
    reason: str


def collate(samples: list[dict[str, Any] | Skipped]) -> dict[str, Any]:
    """Default collate over the good samples; ``skipped`` lists the left-out ones."""
    kept = [s for s in samples if not isinstance(s, Skipped)]
    batch: dict[str, Any] = default_collate(kept) if kept else {}
    batch["skipped"] = [f"{s.key}: {s.reason}" for s in samples if isinstance(s, Skipped)]
    return batch


def _unpack(key: int | tuple[int, ...]) -> tuple[int, int]:
    if isinstance(key, tuple):
        return int(key[0]), int(key[1])
    return 0, int(key)


class EpochSampler(Sampler):
    """Yields ``(epoch, index)``; shuffled per epoch from (seed, epoch) when asked.

    Lightning calls :meth:`set_epoch` at every epoch start. Under ``torch.distributed`` the
    order is sharded by rank (pad by wrapping), so run the Trainer with
    ``use_distributed_sampler=False``.

    Args:
        length: Dataset length.
        shuffle: Permute the order each epoch.
        seed: Base seed.
    """

    def __init__(self, length: int, shuffle: bool, seed: int = 0) -> None:
        self.length, self.shuffle, self.seed, self.epoch = length, shuffle, seed, 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order and sample draws follow."""
        self.epoch = int(epoch)

    def _shard(self) -> tuple[int, int]:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def __iter__(self) -> Iterator[tuple[int, int]]:
        order = np.arange(self.length)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.length)
        rank, world = self._shard()
        if world > 1:
            total = -(-self.length // world) * world
            order = np.resize(order, total)[rank::world]
        for index in order:
            yield self.epoch, int(index)

    def __len__(self) -> int:
        _, world = self._shard()
        return -(-self.length // world)


class PoseDataset(Dataset):
    """Pose samples of one split of a reader.

    Args:
        reader: The dataset reader.
        split: ``train``, ``val`` or ``test``.
        config: Sample options.
        train: Draw one random instance per image (training) instead of every instance.
        seed: Base seed of the per-sample randomness.
        skip_bad: Skip unreadable samples instead of raising.
        instance_table: Training model ids in table order (gives ``instance_id``).
        min_pixels: Evaluation keeps instances with more than this many valid pixels.
        frame_cache: Loaded frames kept in memory, least recently used out (>= 1).
    """

    def __init__(
        self,
        reader: DatasetReader,
        split: str,
        config: SampleConfig,
        train: bool,
        seed: int = 0,
        skip_bad: bool = False,
        instance_table: list[str] | None = None,
        min_pixels: int = 16,
        frame_cache: int = 1,
    ) -> None:
        if frame_cache < 1:
            raise ValueError(f"frame_cache must be >= 1, got {frame_cache}")
        self.reader, self.split, self.config, self.train = reader, split, config, train
        self.seed, self.skip_bad, self.min_pixels = seed, skip_bad, min_pixels
        self.instance_index = {m: i for i, m in enumerate(instance_table or [])}
        self.frames: list[FrameRecord] = reader.frames(split)
        self.index_skipped: list[str] = []
        self.frame_cache = frame_cache
        self._cache: OrderedDict[str, LoadedFrame] = OrderedDict()
        self._by_key: dict[str, FrameRecord] | None = None
        if train:
            self.items: list[tuple[int, int]] = [(f, -1) for f in range(len(self.frames))]
        else:
            self.items = self._build_eval_index()

    def _frame(self, record: FrameRecord) -> LoadedFrame:
        frame = self._cache.get(record.key)
        if frame is None:
            frame = load_frame(record, self.config)
            self._cache[record.key] = frame
            while len(self._cache) > self.frame_cache:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(record.key)
        return frame

    def _build_eval_index(self) -> list[tuple[int, int]]:
        items = []
        for f, record in enumerate(self.frames):
            try:
                self.reader.load_labels(record)
                frame = self._frame(record)
            except DataError as error:
                if not self.skip_bad:
                    raise
                self.index_skipped.append(f"{record.key}: {error}")
                continue
            for i, instance in enumerate(record.instances or []):
                if len(instance_pixels(frame, instance, self.config)[1]) > self.min_pixels:
                    items.append((f, i))
        self._cache.clear()
        return items

    def __len__(self) -> int:
        return len(self.items)

    def frame_ground_truth(self, key: str) -> list[InstanceLabel]:
        """Every GT object of a frame, including those filtered out of the index."""
        if self._by_key is None:
            self._by_key = {record.key: record for record in self.frames}
        return list(self.reader.load_labels(self._by_key[key]).gt or [])

    def frame_handle_visibility(self, key: str) -> list[int]:
        """Per-GT mug handle visibility of a frame (in ``frame_ground_truth`` order).

        NOCS gives it (test labels and segmentation results); every other reader, ones.
        """
        ground_truth = self.frame_ground_truth(key)  # loads the labels, builds the key index
        visibility = self._by_key[key].handle_visibility  # type: ignore[index]
        if visibility is None:
            return [1] * len(ground_truth)
        return [int(v) for v in visibility]

    def __getitem__(self, key: int | tuple[int, ...]) -> dict[str, Any] | Skipped:
        epoch, index = _unpack(key)
        frame_index, instance_index = self.items[index]
        record = self.frames[frame_index]
        # a third key element distinguishes repeated draws of one item within an epoch
        rng = np.random.default_rng(
            [self.seed, epoch, index, *key[2:]]
            if isinstance(key, tuple)
            else [self.seed, epoch, index]
        )
        try:
            self.reader.load_labels(record)
            frame = self._frame(record)
            instances = record.instances or []
            if self.train:
                valid = [
                    inst
                    for inst in instances
                    if len(instance_pixels(frame, inst, self.config)[1]) > 0
                ]
                if not valid:
                    return Skipped(record.key, "no instance with valid depth in this frame")
                instance = valid[int(rng.integers(len(valid)))]
            else:
                instance = instances[instance_index]
            cloud = None
            if self.config.model_points and instance.model_id and instance.gt_index >= 0:
                cloud = self.reader.model_cloud(instance.model_id, self.config.model_points)
            sample = build_sample(
                frame,
                instance,
                rng,
                self.config,
                train=self.train,
                model_points=cloud,
                symmetric=instance.category in self.reader.symmetric,
                instance_id=self.instance_index.get(instance.model_id, -1),
            )
        except DataError as error:
            if not self.skip_bad:
                raise
            return Skipped(record.key, str(error))
        sample["index"] = torch.tensor(index, dtype=torch.int64)
        sample["epoch"] = torch.tensor(epoch, dtype=torch.int64)
        return sample


class MixedPoseDataset(Dataset):
    """A fixed per-batch mix of training datasets (AG-Pose CAMERA+REAL).

    See docs/reference-behaviour.md#mixed-batches.

    Item ``i`` of an epoch belongs to batch ``i // sum(mix)``; its position in the batch picks
    the part (the first ``mix[0]`` positions part 0, ...). Each epoch every part draws
    ``batches · mix[k]`` frames at random from (seed, epoch, k): without replacement when the
    part has enough frames, with replacement otherwise (REAL, ≈4.3k frames, in AG-Pose).
    Use a sequential sampler and ``batch_size == sum(mix)`` so every batch has the mix; the
    sample's ``mix_part`` says which part it came from (for the per-part loss weighting).

    Args:
        parts: Training :class:`PoseDataset` objects.
        mix: Samples of each part per batch (AG-Pose: 30 CAMERA + 10 REAL).
        batches: Batches per epoch (AG-Pose: 4000).
        seed: Base seed of the draws.
    """

    def __init__(
        self, parts: list[PoseDataset], mix: tuple[int, ...], batches: int, seed: int = 0
    ) -> None:
        if len(parts) != len(mix):
            raise DataError(f"{len(parts)} datasets but a mix of {len(mix)} numbers {mix}.")
        self.parts, self.mix, self.batches, self.seed = parts, tuple(mix), batches, seed
        self.offsets = np.cumsum((0, *self.mix))
        self._draws: tuple[int, list[np.ndarray]] | None = None

    def __len__(self) -> int:
        return self.batches * int(self.offsets[-1])

    def draws(self, epoch: int) -> list[np.ndarray]:
        """The frames each part draws in ``epoch`` (cached for the current epoch)."""
        if self._draws is None or self._draws[0] != epoch:
            out = []
            for k, (part, per_batch) in enumerate(zip(self.parts, self.mix, strict=True)):
                need, n = self.batches * per_batch, len(part)
                rng = np.random.default_rng([self.seed, epoch, k])
                out.append(rng.permutation(n)[:need] if n >= need else rng.choice(n, need))
            self._draws = (epoch, out)
        return self._draws[1]

    def __getitem__(self, key: int | tuple[int, ...]) -> dict[str, Any] | Skipped:
        epoch, index = _unpack(key)
        batch, slot = divmod(index, int(self.offsets[-1]))
        k = int(np.searchsorted(self.offsets, slot, side="right") - 1)
        position = batch * self.mix[k] + slot - int(self.offsets[k])
        sample = self.parts[k][(epoch, int(self.draws(epoch)[k][position]), position)]
        if not isinstance(sample, Skipped):
            sample["mix_part"] = torch.tensor(k, dtype=torch.int64)
            sample["index"] = torch.tensor(index, dtype=torch.int64)
        return sample


class ShapeCloudDataset(Dataset):
    """Stage-1 complete clouds of the training instances (canonical frame).

    Args:
        reader: The dataset reader.
        instances: ``(model_id, category)`` in table order (their index is ``instance_id``).
        points: Points per cloud.
        dense: Dense area-weighted samples FPS draws from.
        frame: ``nocs`` (divided by the model's box diagonal, as the paper's NOCS space) or
            ``metric`` (the stored frame; metric for HouseCat6D).
        seed: Base seed; each epoch shuffles the dense samples before FPS.
        skip_bad: Skip unreadable models instead of raising.
    """

    def __init__(
        self,
        reader: DatasetReader,
        instances: list[tuple[str, int]],
        points: int = 1024,
        dense: int = 10000,
        frame: str = "nocs",
        seed: int = 0,
        skip_bad: bool = False,
    ) -> None:
        self.reader, self.instances, self.points, self.dense = reader, instances, points, dense
        self.frame, self.seed, self.skip_bad = frame, seed, skip_bad

    def __len__(self) -> int:
        return len(self.instances)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any] | Skipped:
        epoch, index = _unpack(key)
        model_id, category = self.instances[index]
        try:
            shuffle_seed = int(np.random.default_rng([self.seed, epoch, index]).integers(2**31))
            cloud = self.reader.model_cloud(model_id, self.points, self.dense, shuffle_seed)
            if self.frame == "nocs":
                cloud = cloud / float(np.linalg.norm(self.reader.model_size(model_id)))
        except DataError as error:
            if not self.skip_bad:
                raise
            return Skipped(model_id, str(error))
        return {
            "points": torch.from_numpy(np.ascontiguousarray(cloud, dtype=np.float32)),
            "category": torch.tensor(category, dtype=torch.int64),
            "instance_id": torch.tensor(index, dtype=torch.int64),
            "model_id": model_id,
            "index": torch.tensor(index, dtype=torch.int64),
            "epoch": torch.tensor(epoch, dtype=torch.int64),
        }
