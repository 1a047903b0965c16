"""Reader of the HouseCat6D layout, exactly as published.

See docs/reference-behaviour.md#housecat6d-layout.

::

    ROOT/
      scene01/ ... scene34/        train   (glob ``scene*``)
      val_scene1/ ...              val     (glob ``val_scene*``)
      test_scene1/ ... test_scene5 test    (glob ``test_scene*``)
        rgb/XXXXXX.png             colour, 8-bit
        depth/XXXXXX.png           uint16 millimetres
        instance/XXXXXX.png        instance id in channel 2 (red)
        labels/XXXXXX_label.pkl    class_ids (1..10), instance_ids, bboxes [y1,x1,y2,x2],
                                   rotations, translations (m), gt_scales (metric extents),
                                   model_list (optional; else from meta.txt),
                                   visib_fract (SynthCat only: visible fraction per object)
        intrinsics.txt             3×3 K
        meta.txt                   "<instance_id> <class_id> <category>-<name>" per line
        parts/XXXXXX.png           (SynthCat only) part-id map, read when asked for
      obj_models_small_size_final/<category>/<category>-<name>.obj   metric meshes

Labels are untrusted pickles, read with :func:`gce.safe_pickle.load`. Image sizes are taken
from the files (the real release is 852×1096; SynthCat and test fixtures are smaller).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from gce import safe_pickle
from gce.categories import HOUSECAT6D_CATEGORIES, HOUSECAT6D_SYMMETRIC, symmetric_ids
from gce.data.label_arrays import integer_ids, label_entry, object_count
from gce.data.models import dense_surface_samples, load_mesh
from gce.data.reader import DatasetReader
from gce.data.records import (
    CheckReport,
    FrameRecord,
    InstanceLabel,
    as_bbox,
    check_depth_png,
    check_intrinsics,
    layout_error,
)
from gce.errors import DataError, UserError
from gce.geometry.camera import Intrinsics

__all__ = ["HouseCat6D"]

_SPLIT_GLOBS = {"train": "scene*", "val": "val_scene*", "test": "test_scene*"}
_LABEL_KEYS = ("class_ids", "instance_ids", "bboxes", "rotations", "translations", "gt_scales")
MODEL_DIR = "obj_models_small_size_final"


def read_meta(path: Path) -> dict[int, tuple[int, str]]:
    """Parse a scene's ``meta.txt``: ``{instance_id: (class_id 1-based, model_id)}``.

    Blank lines are ignored (a trailing newline adds no phantom object here), and so is a UTF-8
    byte-order mark (some Windows editors write one; the text is unambiguous either way).

    Raises:
        DataError: The file is missing, not UTF-8 text, or a line is not ``<int> <int> <name>``.
    """
    if not path.is_file():
        raise layout_error(path, "the scene's object list (meta.txt)", "housecat6d")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        bad_line = data[: error.start].count(b"\n") + 1
        raise DataError(
            f"{path}:{bad_line}: not UTF-8 text (byte 0x{data[error.start]:02x}). Save meta.txt as "
            "UTF-8 (plain ASCII is enough: '<instance_id> <class_id> <category>-<name>' per "
            "line), or run `gce data check` on the root to list every bad file."
        ) from error
    expected = "'<instance_id> <class_id> <category>-<name>' (two integers and a model name)"
    objects: dict[int, tuple[int, str]] = {}
    for number, line in enumerate(text.splitlines(), 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 3 or tokens[2].count("-") < 1:
            raise DataError(
                f"{path}:{number}: expected {expected}, got {line!r}. Fix the line or run "
                "`gce data check`."
            )
        try:
            instance_id, class_id = int(tokens[0]), int(tokens[1])
        except ValueError:
            raise DataError(
                f"{path}:{number}: expected {expected}, got {line!r}: the ids must be integers. "
                "Fix the line or run `gce data check`."
            ) from None
        if instance_id in objects:
            raise DataError(
                f"{path}:{number}: instance id {instance_id} is listed twice; every object of a "
                "scene needs its own id (the value of its pixels in instance/*.png)."
            )
        objects[instance_id] = (class_id, tokens[2])
    return objects


def read_intrinsics(path: Path) -> Intrinsics:
    """Read a scene's ``intrinsics.txt`` (a 3×3 matrix as text)."""
    if not path.is_file():
        raise layout_error(path, "the scene's camera matrix (intrinsics.txt)", "housecat6d")
    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except ValueError as error:
        raise DataError(f"{path}: not a 3×3 matrix of numbers ({error}).") from error
    if values.size != 9:
        raise DataError(f"{path}: expected 9 numbers (a 3×3 K), found {values.size}.")
    intrinsics = Intrinsics.from_matrix(values.reshape(3, 3))
    check_intrinsics(intrinsics, str(path))
    return intrinsics


class HouseCat6D(DatasetReader):
    """HouseCat6D reader (real release, and SynthCat which is written in the same layout).

    Args:
        root: The dataset root (holding ``scene*``, ``test_scene*``, the model folder).
        extra_channels: Extra per-frame folders to attach when present (e.g. ``parts``).
    """

    format: ClassVar[str] = "housecat6d"
    categories: ClassVar[tuple[str, ...]] = HOUSECAT6D_CATEGORIES
    symmetric: ClassVar[frozenset[int]] = symmetric_ids(HOUSECAT6D_CATEGORIES, HOUSECAT6D_SYMMETRIC)

    def __init__(self, root: str | Path, extra_channels: tuple[str, ...] = ("parts",)) -> None:
        super().__init__(root)
        self.extra_channels = tuple(extra_channels)
        self._meta: dict[Path, dict[int, tuple[int, str]]] = {}
        self._intrinsics: dict[Path, Intrinsics] = {}
        self._sizes: dict[str, np.ndarray] = {}

    # layout -----------------------------------------------------------------------------

    def scenes(self, split: str) -> list[Path]:
        """The scene folders of ``split`` (sorted)."""
        if split not in _SPLIT_GLOBS:
            raise UserError(f"unknown split {split!r}; HouseCat6D has {sorted(_SPLIT_GLOBS)}.")
        if not self.root.is_dir():
            raise layout_error(self.root, "the HouseCat6D root folder", self.format)
        return sorted(p for p in self.root.glob(_SPLIT_GLOBS[split]) if p.is_dir())

    def meta(self, scene: Path) -> dict[int, tuple[int, str]]:
        """The scene's ``meta.txt`` (cached)."""
        if scene not in self._meta:
            self._meta[scene] = read_meta(scene / "meta.txt")
        return self._meta[scene]

    def intrinsics(self, scene: Path) -> Intrinsics:
        """The scene's intrinsics (cached)."""
        if scene not in self._intrinsics:
            self._intrinsics[scene] = read_intrinsics(scene / "intrinsics.txt")
        return self._intrinsics[scene]

    def model_path(self, model_id: str) -> Path:
        """``obj_models_small_size_final/<category>/<model_id>.obj``."""
        return self.root / MODEL_DIR / model_id.split("-")[0] / f"{model_id}.obj"

    def frames(self, split: str) -> list[FrameRecord]:
        """Every ``rgb/*.png`` of the split's scenes, sorted by scene then frame."""
        scenes = self.scenes(split)
        records = []
        for scene in scenes:
            rgb_dir = scene / "rgb"
            if not rgb_dir.is_dir():
                raise layout_error(rgb_dir, "the scene's colour frames (rgb/*.png)", self.format)
            intrinsics = self.intrinsics(scene)
            for rgb in sorted(rgb_dir.glob("*.png")):
                stem = rgb.stem
                extras = {
                    name: scene / name / f"{stem}.png"
                    for name in self.extra_channels
                    if (scene / name / f"{stem}.png").is_file()
                }
                records.append(
                    FrameRecord(
                        key=f"{scene.name}/{stem}",
                        split=split,
                        rgb_path=rgb,
                        depth_path=scene / "depth" / f"{stem}.png",
                        mask_path=scene / "instance" / f"{stem}.png",
                        intrinsics=intrinsics,
                        extra_paths=extras,
                    )
                )
        return records

    def label_path(self, record: FrameRecord) -> Path:
        """``labels/XXXXXX_label.pkl`` of a frame."""
        return record.rgb_path.parent.parent / "labels" / f"{record.rgb_path.stem}_label.pkl"

    def load_labels(self, record: FrameRecord) -> FrameRecord:
        """Read the frame's label pickle into :class:`InstanceLabel` objects (the GT)."""
        if record.instances is not None:
            return record
        path = self.label_path(record)
        if not path.is_file():
            raise layout_error(path, "the frame's label pickle", self.format)
        labels = safe_pickle.load(path)
        record.gt = record.instances = self.parse_labels(
            labels, path, record.rgb_path.parent.parent
        )
        return record

    def parse_labels(self, labels: Any, path: Path, scene: Path) -> list[InstanceLabel]:
        """Turn a label dict into instances, validating keys and lengths."""
        if not isinstance(labels, dict):
            raise DataError(
                f"{path}: expected a dict of label arrays, got {type(labels).__name__}."
            )
        missing = [k for k in _LABEL_KEYS if k not in labels]
        if missing:
            raise DataError(f"{path}: label keys {missing} are missing (see docs/datasets.md).")
        n = object_count(labels, _LABEL_KEYS, path)
        instance_ids = integer_ids(labels, "instance_ids", path)
        class_ids = integer_ids(labels, "class_ids", path)
        visib = labels.get("visib_fract")  # SynthCat's extra key; real HouseCat6D has none
        if visib is not None:
            visib = np.asarray(visib, dtype=np.float64).reshape(-1)
            if len(visib) != n or not np.all((visib >= 0) & (visib <= 1)):
                raise DataError(
                    f"{path}: 'visib_fract' must hold one visible fraction in [0, 1] per "
                    f"object ({n}), got {visib.tolist()}. Re-generate the dataset."
                )
        model_list = labels.get("model_list")
        meta = None if model_list is not None else self.meta(scene)
        instances = []
        for i in range(n):
            instance_id = int(instance_ids[i])
            if model_list is not None:
                model_id = str(model_list[i])
            elif meta is not None and instance_id in meta:
                model_id = meta[instance_id][1]
            else:
                raise DataError(
                    f"{path}: instance {instance_id} has no model_list entry and is not in "
                    f"{scene / 'meta.txt'}."
                )
            class_id = int(class_ids[i])
            if not 1 <= class_id <= len(self.categories):
                count = len(self.categories)
                raise DataError(
                    f"{path}: class id {class_id} of object {i} is outside 1..{count} "
                    f"('class_ids' are 1-based: {', '.join(self.categories)}). Fix the label "
                    "file, or run `gce data check` on the root to list every bad label."
                )
            instances.append(
                InstanceLabel(
                    mask_value=instance_id,
                    category=class_id - 1,
                    bbox=as_bbox(label_entry(labels, "bboxes", i, (4,), path)),
                    rotation=label_entry(labels, "rotations", i, (3, 3), path),
                    translation=label_entry(labels, "translations", i, (3,), path),
                    size=label_entry(labels, "gt_scales", i, (3,), path),
                    model_id=model_id,
                    gt_index=i,
                    visib_fract=None if visib is None else float(visib[i]),
                )
            )
        return instances

    def training_instances(self) -> list[tuple[str, int]]:
        """Instances named in the training scenes' ``meta.txt`` (never the test scenes')."""
        found: dict[str, int] = {}
        for scene in self.scenes("train"):
            for class_id, model_id in self.meta(scene).values():
                found[model_id] = class_id - 1
        return sorted(found.items(), key=lambda item: (item[1], item[0]))

    # models -----------------------------------------------------------------------------

    def _dense_samples(self, model_id: str, count: int, seed: int) -> np.ndarray:
        return dense_surface_samples(load_mesh(self.model_path(model_id)), count, seed)

    def model_size(self, model_id: str) -> np.ndarray:
        """Twice the per-axis maximum |vertex| (HouseCat6D vis_obj.py), metres."""
        if model_id not in self._sizes:
            vertices = np.asarray(load_mesh(self.model_path(model_id)).vertices)
            self._sizes[model_id] = (2.0 * np.abs(vertices).max(axis=0)).astype(np.float32)
        return self._sizes[model_id]

    # check ------------------------------------------------------------------------------

    def check(self) -> CheckReport:
        """Validate every scene: files per frame, labels, meta, intrinsics, meshes."""
        report = CheckReport()
        if not self.root.is_dir():
            report.add("missing dataset root", self.root)
            return report
        models: set[str] = set()
        for split in ("train", "val", "test"):
            scenes = self.scenes(split)
            if split != "val" and not scenes:
                report.add(f"no {split} scenes ({_SPLIT_GLOBS[split]})", self.root)
            for scene in scenes:
                report.count("scenes")
                self._check_scene(scene, report, models)
        for model_id in sorted(models):
            report.count("models")
            if not self.model_path(model_id).is_file():
                report.add("missing mesh", self.model_path(model_id))
        return report

    def _check_scene(self, scene: Path, report: CheckReport, models: set[str]) -> None:
        try:
            self.intrinsics(scene)
        except DataError as error:
            report.add("bad or missing intrinsics.txt", scene / "intrinsics.txt", str(error))
        try:
            meta = self.meta(scene)
            models.update(model_id for _, model_id in meta.values())
        except DataError as error:
            report.add("bad or missing meta.txt", scene / "meta.txt", str(error))
        rgb_dir = scene / "rgb"
        if not rgb_dir.is_dir():
            report.add("missing rgb/ folder", rgb_dir)
            return
        for rgb in sorted(rgb_dir.glob("*.png")):
            report.count("frames")
            stem = rgb.stem
            for folder, kind in (("depth", "depth image"), ("instance", "instance mask")):
                if not (scene / folder / f"{stem}.png").is_file():
                    report.add(f"missing {kind}", scene / folder / f"{stem}.png")
                elif folder == "depth":
                    depth = scene / folder / f"{stem}.png"
                    try:
                        check_depth_png(depth)
                    except DataError as error:
                        report.add("unsupported depth image", depth, _detail(error))
            label = scene / "labels" / f"{stem}_label.pkl"
            if not label.is_file():
                report.add("missing label pickle", label)
                continue
            try:
                instances = self.parse_labels(safe_pickle.load(label), label, scene)
                report.count("objects", len(instances))
                models.update(inst.model_id for inst in instances)
            except UserError as error:
                report.add("bad label pickle", label, str(error))


def _detail(error: DataError) -> str:
    """The message of a file's error without its leading ``<file>: ``."""
    return str(error).split(": ", 1)[-1]
