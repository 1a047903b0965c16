"""Reader of NOCS CAMERA25 / REAL275 in the DPDN/SPD-preprocessed layout.

See docs/reference-behaviour.md#nocs-layout.

::

    ROOT/
      camera/{train,val}/<5-digit>/<4-digit>_{color,depth,mask,coord}.png, _meta.txt, _label.pkl
      camera/train_list.txt, camera/val_list.txt       lines "train/00000/0000"
      camera_full_depths/{train,val}/<5-digit>/<4-digit>_composed.png   (CAMERA depth)
      real/{train,test}/scene_<n>/<4-digit>_*           same files as camera
      real/train_list.txt, real/test_list.txt          lines "test/scene_1/0000"
      obj_models/{camera_train,camera_val,real_train,real_test}.pkl   {model_id: (1024,3)}
      obj_models/mug_meta.pkl                          {model_id: [shift (3,), scale]}
      obj_models/{real_train,real_test}/<model_id>.{obj,txt}   REAL meshes (metric) + extents
      obj_models/{train,val}/<synset>/<model_id>/model.obj     CAMERA meshes (prototypes stage)
      segmentation_results/{REAL275,CAMERA25}/results_*.pkl   test-time Mask R-CNN masks

Splits: ``train`` = ``<source>/train_list.txt``; ``test`` = REAL275 (real/test) or CAMERA25
(camera/val). Intrinsics are fixed per source (CAMERA 577.5/577.5/319.5/239.5, REAL
591.0125/590.16775/322.525/244.11084). CAMERA depth is the composed depth under
``camera_full_depths`` (the ``_depth.png`` holds only the rendered objects); both a 16-bit
and NOCS' 3-channel encoded depth are read. Categories: bottle, bowl, camera, can, laptop, mug;
symmetric: bottle, bowl, can.

Labels: ``scales`` (NOCS→metric factor), ``sizes`` / ``size`` (NOCS-unit extents); the metric
size is ``scales · sizes`` (AG-Pose). The instance's model cloud (NOCS-normalised, from the
``obj_models`` pickles) times ``scales`` is the metric model.

Test with ``test_masks="segmentation"`` (AG-Pose): one item per detection with more than 16
valid pixels (mask from ``pred_masks``, box ``pred_bboxes``, class ``pred_class_ids``, score
``pred_scores``), detections carry no GT pose; the frame's GT for result files comes from the
same pickle (``gt_RTs`` = [s·R | t], ``gt_scales``, ``gt_class_ids``, ``gt_bboxes``,
``gt_handle_visibility``) unchanged. With ``test_masks="gt"`` the GT masks and labels are used.

Mugs (SPD ``mug_meta``): the model pickles hold mugs in SPD's frame (origin moved onto the
symmetry axis by the shift T0 and rescaled by s0: ``p_spd = s0·(p_nocs + T0)``). SPD/DPDN
re-label the *training* poses into that frame (``t' = t − s·R·T0``, ``s' = s / s0``); DPDN's
test labels stay in the NOCS frame. ``mug_frame`` picks the frame the reader returns mug
poses **and** model clouds in, ``mug_test_labels`` says which frame the test labels are in;
every pose is converted, so model, pose and the object-aware mask always agree. A mug's
metric size is recomputed as ``2·max|model| · s`` in the returned frame (``spd``: as SPD's test
``size``). The result-file GT from the segmentation pickles is never converted (the
benchmark's own GT).
"""

from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import trimesh

from gce import safe_pickle
from gce.categories import NOCS_CATEGORIES, NOCS_SYMMETRIC, symmetric_ids
from gce.data.label_arrays import integer_ids, label_entry, object_count
from gce.data.models import load_mesh
from gce.data.reader import DatasetReader
from gce.data.records import (
    CheckReport,
    FrameRecord,
    InstanceLabel,
    as_bbox,
    check_depth_png,
    layout_error,
)
from gce.errors import DataError, UserError
from gce.geometry.camera import Intrinsics

__all__ = ["CAMERA_INTRINSICS", "NOCS", "REAL_INTRINSICS"]

CAMERA_INTRINSICS = Intrinsics(577.5, 577.5, 319.5, 239.5)
REAL_INTRINSICS = Intrinsics(591.0125, 590.16775, 322.525, 244.11084)
MUG = 5  # 0-based id of mug
_SYNSETS = {
    "02876657": 0,
    "02880940": 1,
    "02942699": 2,
    "03642806": 4,
    "02946921": 3,
    "03797390": 5,
}
_TRAIN_SOURCES = ("camera", "real")
"""Sources whose ``<source>_train.pkl`` may list training instances."""

_LABEL_KEYS = ("class_ids", "bboxes", "instance_ids", "model_list", "rotations", "translations")
_DROPPED_MUG = "b9be7cfe653740eb7633a2dd89cec754"


class NOCS(DatasetReader):
    """NOCS REAL275 / CAMERA25 reader.

    Args:
        root: The ``data`` folder of the layout above.
        source: ``real`` or ``camera``.
        test_masks: ``segmentation`` (shipped Mask R-CNN results) or ``gt``.
        mug_frame: Frame of returned mug poses and clouds: ``spd`` or ``nocs``.
        mug_test_labels: Frame of the test ``_label.pkl`` mug poses: ``nocs`` (DPDN) or ``spd``.
        shape_sources: Whose training models are the training instances (the shape stages,
            the prototypes and the instance table): ``("real",)``, ``("camera",)`` or both
            (``camera+real`` training, AG-Pose's REAL275 setting). Only the ``<source>_train``
            pickles are read for this, never ``real_test`` or ``camera_val``. Default: the
            frames' ``source``.
    """

    format: ClassVar[str] = "nocs"
    categories: ClassVar[tuple[str, ...]] = NOCS_CATEGORIES
    symmetric: ClassVar[frozenset[int]] = symmetric_ids(NOCS_CATEGORIES, NOCS_SYMMETRIC)
    splits: ClassVar[tuple[str, ...]] = ("train", "test")

    def __init__(
        self,
        root: str | Path,
        source: Literal["real", "camera"] = "real",
        test_masks: Literal["segmentation", "gt"] = "segmentation",
        mug_frame: Literal["spd", "nocs"] = "spd",
        mug_test_labels: Literal["nocs", "spd"] = "nocs",
        shape_sources: tuple[str, ...] | None = None,
    ) -> None:
        super().__init__(root)
        if source not in ("real", "camera"):
            raise UserError(f"NOCS source must be 'real' or 'camera', got {source!r}.")
        shape_sources = (source,) if shape_sources is None else tuple(shape_sources)
        bad = [s for s in shape_sources if s not in _TRAIN_SOURCES]
        if bad or not shape_sources or len(set(shape_sources)) != len(shape_sources):
            raise UserError(
                f"NOCS shape_sources must name 'camera' and/or 'real' once each, got "
                f"{list(shape_sources)}: the training instances come from camera_train.pkl and "
                "real_train.pkl only (real_test and camera_val hold evaluation models)."
            )
        self.shape_sources = tuple(sorted(shape_sources))
        self.source, self.test_masks = source, test_masks
        self.mug_frame, self.mug_test_labels = mug_frame, mug_test_labels
        self.intrinsics = REAL_INTRINSICS if source == "real" else CAMERA_INTRINSICS
        self._models: dict[str, np.ndarray] | None = None
        self._mug_meta: dict[str, Any] | None = None

    # layout -----------------------------------------------------------------------------

    def _subset(self, split: str) -> str:
        if split not in self.splits:
            raise UserError(f"unknown split {split!r}; NOCS has {list(self.splits)}.")
        if split == "train":
            return "train"
        return "test" if self.source == "real" else "val"

    def list_path(self, split: str) -> Path:
        """``<source>/<subset>_list.txt`` of a split."""
        return self.root / self.source / f"{self._subset(split)}_list.txt"

    def seg_dir(self) -> Path:
        """``segmentation_results/REAL275`` or ``.../CAMERA25``."""
        name = "REAL275" if self.source == "real" else "CAMERA25"
        return self.root / "segmentation_results" / name

    def _record(self, rel: str, split: str) -> FrameRecord:
        stem = self.root / self.source / rel
        if self.source == "camera":
            depth = self.root / "camera_full_depths" / f"{rel}_composed.png"
        else:
            depth = Path(f"{stem}_depth.png")
        return FrameRecord(
            key=f"{self.source}/{rel}",
            split=split,
            rgb_path=Path(f"{stem}_color.png"),
            depth_path=depth,
            mask_path=Path(f"{stem}_mask.png"),
            intrinsics=self.intrinsics,
        )

    def frames(self, split: str) -> list[FrameRecord]:
        """Frames of a split: the list file, or at test the segmentation-result pickles."""
        if not self.root.is_dir():
            raise layout_error(self.root, "the NOCS data folder", self.format)
        if split == "test" and self.test_masks == "segmentation":
            seg_dir = self.seg_dir()
            if not seg_dir.is_dir():
                raise layout_error(seg_dir, "the test segmentation results (results_*.pkl)", "nocs")
            records = []
            for path in sorted(seg_dir.glob("results_*.pkl")):
                record = self._record(self._seg_frame(path), split)
                record.mask_path, record.mask_kind = path, "stack"
                records.append(record)
            return records
        list_path = self.list_path(split)
        if not list_path.is_file():
            raise layout_error(list_path, f"the {split} frame list", self.format)
        lines = [line.strip() for line in list_path.read_text().splitlines() if line.strip()]
        return [self._record(line, split) for line in lines]

    def frames_without_segmentation(self) -> list[Path]:
        """Test frames of the list file that have no ``segmentation_results`` pickle.

        With ``test_masks="segmentation"`` the test frames are the pickles found, so a missing
        pickle silently drops its frame from the test; ``gce data check --deep`` reports it.
        Empty when the test does not use segmentation results or the files are absent.
        """
        list_path, seg_dir = self.list_path("test"), self.seg_dir()
        if self.test_masks != "segmentation" or not list_path.is_file() or not seg_dir.is_dir():
            return []
        covered = set()
        for path in seg_dir.glob("results_*.pkl"):
            with contextlib.suppress(DataError):
                covered.add(self._seg_frame(path))
        listed = [line.strip() for line in list_path.read_text().splitlines() if line.strip()]
        return [self.root / self.source / line for line in listed if line not in covered]

    def _seg_frame(self, path: Path) -> str:
        """The frame (relative to ``<source>/``) a segmentation pickle's name points at."""
        match = re.fullmatch(r"results_(?:test|val)_(.+)_(\d{4})", path.stem)
        if not match:
            raise DataError(f"{path}: expected a name results_<test|val>_<folder>_<XXXX>.pkl.")
        return f"{self._subset('test')}/{match.group(1)}/{match.group(2)}"

    # labels -----------------------------------------------------------------------------

    def models(self) -> dict[str, np.ndarray]:
        """All model clouds of ``obj_models/*.pkl`` (NOCS-normalised, SPD mug frame)."""
        if self._models is None:
            names = ("camera_train", "camera_val", "real_train", "real_test")
            found = [self.root / "obj_models" / f"{n}.pkl" for n in names]
            if not any(p.is_file() for p in found):
                raise layout_error(self.root / "obj_models", "the model pickles", self.format)
            loaded: dict[str, np.ndarray] = {}
            for path in found:
                if path.is_file():
                    loaded.update(safe_pickle.load(path))
            self._models = loaded
        return self._models

    def mug_meta(self) -> dict[str, Any]:
        """``obj_models/mug_meta.pkl``: ``{model_id: [shift T0 (3,), scale s0]}``."""
        if self._mug_meta is None:
            path = self.root / "obj_models" / "mug_meta.pkl"
            if not path.is_file():
                raise layout_error(path, "SPD's mug frame table", self.format)
            self._mug_meta = safe_pickle.load(path)
        return self._mug_meta

    def _mug_shift(self, model_id: str) -> tuple[np.ndarray, float]:
        meta = self.mug_meta()
        if model_id not in meta:
            raise DataError(f"mug model {model_id} is not in obj_models/mug_meta.pkl.")
        shift, scale = meta[model_id]
        return np.asarray(shift, dtype=np.float64).reshape(3), float(scale)

    def _convert_mug(self, inst: InstanceLabel, label_frame: str) -> None:
        """Move a mug's pose from ``label_frame`` into ``self.mug_frame`` (in place)."""
        shift, s0 = self._mug_shift(inst.model_id)
        r = inst.rotation.astype(np.float64)
        s, t = inst.model_scale, inst.translation.astype(np.float64)
        if label_frame == "nocs" and self.mug_frame == "spd":
            t, s = t - s * r @ shift, s / s0
        elif label_frame == "spd" and self.mug_frame == "nocs":
            s = s * s0
            t = t + s * r @ shift
        inst.translation, inst.model_scale = t.astype(np.float32), float(s)
        cloud = self._stored_to_frame(self.models()[inst.model_id], inst.model_id)
        inst.size = (2.0 * np.abs(cloud).max(axis=0) * s).astype(np.float32)

    def _stored_to_frame(self, cloud: np.ndarray, model_id: str) -> np.ndarray:
        """A stored (SPD-frame) cloud in the returned frame (only mugs differ)."""
        if self.mug_frame == "nocs" and model_id in self.mug_meta():
            shift, s0 = self._mug_shift(model_id)
            return (cloud / s0 - shift).astype(np.float32)
        return cloud

    def label_path(self, record: FrameRecord) -> Path:
        """``<stem>_label.pkl`` of a frame."""
        return Path(str(record.rgb_path)[: -len("_color.png")] + "_label.pkl")

    def load_labels(self, record: FrameRecord) -> FrameRecord:
        """Fill the instances (GT or detections) and the frame's GT."""
        if record.instances is not None:
            return record
        if record.mask_kind == "stack":
            self._load_segmentation(record)
            return record
        path = self.label_path(record)
        if not path.is_file():
            raise layout_error(path, "the frame's label pickle", self.format)
        labels = safe_pickle.load(path)
        record.gt = record.instances = self.parse_labels(labels, path, record.split)
        record.handle_visibility = self.handle_visibility(labels, path, len(record.gt))
        return record

    @staticmethod
    def handle_visibility(labels: Any, path: Path, count: int) -> list[int]:
        """Per-GT mug handle visibility of a ``_label.pkl`` (ones when the key is absent).

        SPD/DPDN test labels copy ``handle_visibility`` from the NOCS results; training labels
        have none (every handle counts as visible there).
        """
        values = labels.get("handle_visibility") if isinstance(labels, dict) else None
        if values is None:
            return [1] * count
        flat = [int(v) for v in np.asarray(values).reshape(-1)]
        if len(flat) != count:
            raise DataError(
                f"{path}: handle_visibility has {len(flat)} values for {count} instances; "
                "re-run the SPD/DPDN preprocessing of this frame."
            )
        return flat

    def parse_labels(self, labels: Any, path: Path, split: str) -> list[InstanceLabel]:
        """Turn a ``_label.pkl`` dict into instances (metric size, mug frame converted)."""
        if not isinstance(labels, dict):
            raise DataError(
                f"{path}: expected a dict of label arrays, got {type(labels).__name__}."
            )
        missing = [k for k in (*_LABEL_KEYS, "scales") if k not in labels]
        size_key = next((k for k in ("sizes", "size") if k in labels), None)
        if missing or size_key is None:
            raise DataError(
                f"{path}: label keys {missing + ([] if size_key else ['sizes'])} are missing; "
                "the frame was not preprocessed with the SPD/DPDN scripts (docs/datasets.md)."
            )
        n = object_count(labels, (*_LABEL_KEYS, "scales", size_key), path)
        instance_ids = integer_ids(labels, "instance_ids", path)
        class_ids = integer_ids(labels, "class_ids", path)
        label_frame = "spd" if split == "train" else self.mug_test_labels
        instances = []
        for i in range(n):
            scale = float(label_entry(labels, "scales", i, (-1,), path)[0])
            inst = InstanceLabel(
                mask_value=int(instance_ids[i]),
                category=int(class_ids[i]) - 1,
                bbox=as_bbox(label_entry(labels, "bboxes", i, (4,), path)),
                rotation=label_entry(labels, "rotations", i, (3, 3), path),
                translation=label_entry(labels, "translations", i, (3,), path),
                size=scale * label_entry(labels, size_key, i, (3,), path),
                model_id=str(labels["model_list"][i]),
                model_scale=scale,
                gt_index=i,
            )
            if not 0 <= inst.category < len(self.categories):
                raise DataError(f"{path}: class id {inst.category + 1} is outside 1..6.")
            if inst.category == MUG:
                self._convert_mug(inst, label_frame)
            instances.append(inst)
        return instances

    def _load_segmentation(self, record: FrameRecord) -> None:
        data = safe_pickle.load(record.mask_path)
        need = ("pred_class_ids", "pred_bboxes", "pred_scores", "gt_class_ids", "gt_RTs")
        missing = [k for k in need if k not in data]
        if missing:
            raise DataError(f"{record.mask_path}: segmentation-result keys {missing} are missing.")
        nan3, nan33 = np.full(3, np.nan, np.float32), np.full((3, 3), np.nan, np.float32)
        record.instances = [
            InstanceLabel(
                mask_value=j,
                category=int(data["pred_class_ids"][j]) - 1,
                bbox=as_bbox(np.asarray(data["pred_bboxes"][j]).reshape(4)),
                rotation=nan33,
                translation=nan3,
                size=nan3,
                model_id="",
                score=float(data["pred_scores"][j]),
            )
            for j in range(len(data["pred_class_ids"]))
        ]
        gt = []
        gt_scales = data.get("gt_scales")
        for g, srt in enumerate(np.asarray(data["gt_RTs"], dtype=np.float64)):
            s = float(np.cbrt(np.linalg.det(srt[:3, :3])))
            extents = np.ones(3) if gt_scales is None else np.asarray(gt_scales[g])
            bbox = data.get("gt_bboxes", np.zeros((len(data["gt_RTs"]), 4)))[g]
            gt.append(
                InstanceLabel(
                    mask_value=-1,
                    category=int(data["gt_class_ids"][g]) - 1,
                    bbox=as_bbox(np.asarray(bbox).reshape(4)),
                    rotation=(srt[:3, :3] / s).astype(np.float32),
                    translation=srt[:3, 3].astype(np.float32),
                    size=(extents * s).astype(np.float32),
                    model_id="",
                    model_scale=s,
                    gt_index=g,
                )
            )
        record.gt = gt
        visibility = data.get("gt_handle_visibility")
        record.handle_visibility = (
            [int(v) for v in visibility] if visibility is not None else [1] * len(gt)
        )

    # instances and models ---------------------------------------------------------------

    def training_model_pickles(self) -> list[Path]:
        """``obj_models/<source>_train.pkl`` of every shape source (never test or val)."""
        return [self.root / "obj_models" / f"{s}_train.pkl" for s in self.shape_sources]

    def _training_ids(self) -> list[str]:
        ids: set[str] = set()
        for path in self.training_model_pickles():
            if not path.is_file():
                raise layout_error(path, "the training model pickle", self.format)
            ids.update(m for m in safe_pickle.load(path) if m != _DROPPED_MUG)
        return sorted(ids)

    def training_instances(self) -> list[tuple[str, int]]:
        """The models of the ``<source>_train.pkl`` of :attr:`shape_sources`, by category and id.

        ``camera+real`` gets CAMERA's ShapeNet training models and REAL's training scans.
        """
        found = [(m, self._model_category(m)) for m in self._training_ids()]
        return sorted(found, key=lambda item: (item[1], item[0]))

    def _model_category(self, model_id: str) -> int:
        prefix = model_id.split("_")[0]
        if prefix in self.categories:
            return self.categories.index(prefix)
        for subset in ("train", "val"):
            for synset, category in _SYNSETS.items():
                if (self.root / "obj_models" / subset / synset / model_id).is_dir():
                    return category
        if model_id in self.mug_meta():
            return MUG
        raise DataError(
            f"cannot tell the category of model {model_id}: expected a REAL name prefix "
            "(bottle_, bowl_, ...) or obj_models/<train|val>/<synset>/<model_id>/."
        )

    def _dense_samples(self, model_id: str, count: int, seed: int) -> np.ndarray:
        models = self.models()
        if model_id not in models:
            raise DataError(f"model {model_id} is in no obj_models/*.pkl (see docs/datasets.md).")
        return self._stored_to_frame(np.asarray(models[model_id], dtype=np.float32), model_id)

    def has_meshes(self) -> bool:
        """Whether the ``obj_models`` mesh folders (not only the pickles) are present."""
        models = self.root / "obj_models"
        return any((models / d).is_dir() for d in ("real_train", "real_test", "train", "val"))

    def mesh_path(self, model_id: str) -> Path:
        """The CAD mesh of a model in the NOCS ``obj_models`` download.

        REAL: ``obj_models/{real_train,real_test}/<model_id>.obj`` (metric, extents in the
        sibling ``<model_id>.txt``); CAMERA:
        ``obj_models/{train,val}/<synset>/<model_id>/model.obj``.

        Raises:
            DataError: No mesh of that model is there.
        """
        models = self.root / "obj_models"
        candidates = [models / subset / f"{model_id}.obj" for subset in ("real_train", "real_test")]
        candidates += [
            models / subset / synset / model_id / "model.obj"
            for subset in ("train", "val")
            for synset in _SYNSETS
        ]
        for path in candidates:
            if path.is_file():
                return path
        raise DataError(
            f"no CAD mesh of model {model_id} under {models}: expected "
            f"real_train/{model_id}.obj (REAL) or train/<synset>/{model_id}/model.obj (CAMERA). "
            "The prototypes stage renders the meshes of the NOCS obj_models download; unpack it "
            "under the dataset root (docs/datasets.md)."
        )

    def model_mesh(self, model_id: str) -> trimesh.Trimesh:
        """The model's CAD mesh in the frame of its model cloud (:meth:`model_cloud`).

        As SPD's ``shape_data.py`` builds the clouds: REAL meshes are divided by the norm of
        their ``<model_id>.txt`` extents, CAMERA meshes get z negated (the face winding is
        reversed so normals stay outward); mugs then move into SPD's frame
        ``s0·(p + T0)`` when ``mug_frame`` is ``spd``.

        Raises:
            DataError: The mesh, its extents file or the mug's ``mug_meta`` entry is missing.
        """
        path = self.mesh_path(model_id)
        mesh = load_mesh(path)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces)
        if path.name == "model.obj":  # CAMERA: ShapeNet models, NOCS-normalised, z flipped
            vertices = vertices * np.array([1.0, 1.0, -1.0])
            faces = faces[:, ::-1]
        else:  # REAL: metric scans
            extents_file = path.with_suffix(".txt")
            if not extents_file.is_file():
                raise layout_error(extents_file, "the model's metric extents", self.format)
            try:
                extents = np.loadtxt(extents_file, dtype=np.float64).reshape(-1)
            except ValueError as error:
                raise DataError(f"{extents_file}: cannot read 3 extents ({error}).") from error
            norm = float(np.linalg.norm(extents))
            if extents.shape != (3,) or not np.isfinite(norm) or norm <= 0:
                raise DataError(f"{extents_file}: expected 3 positive extents, got {extents}.")
            vertices = vertices / norm
        if self.mug_frame == "spd" and self._model_category(model_id) == MUG:
            shift, s0 = self._mug_shift(model_id)
            vertices = s0 * (vertices + shift)
        return trimesh.Trimesh(vertices, faces, visual=mesh.visual, process=False)

    def model_size(self, model_id: str) -> np.ndarray:
        """``2·max|points|`` of the model cloud (SPD's test ``size``), NOCS units."""
        cloud = self._dense_samples(model_id, 0, 0)
        return (2.0 * np.abs(cloud).max(axis=0)).astype(np.float32)

    # check ------------------------------------------------------------------------------

    def _check_meshes(self, report: CheckReport) -> None:
        """Every training instance needs its CAD mesh (the prototypes stage renders them)."""
        try:
            ids = self._training_ids()
        except UserError:
            return  # the missing pickle is reported already
        for model_id in ids:
            report.count("training models")
            try:
                self.mesh_path(model_id)
            except DataError:
                report.add(
                    "missing CAD mesh (the prototypes stage renders it)",
                    self.root / "obj_models",
                    f"{model_id}: expected real_train/{model_id}.obj or "
                    f"train/<synset>/{model_id}/model.obj",
                )

    def check(self) -> CheckReport:
        """Validate lists, per-frame files, labels, model pickles and segmentation results."""
        report = CheckReport()
        if not self.root.is_dir():
            report.add("missing dataset root", self.root)
            return report
        pickles = [*self.training_model_pickles(), self.root / "obj_models" / "mug_meta.pkl"]
        for path in pickles:
            if not path.is_file():
                report.add("missing model pickle", path)
        self._check_meshes(report)
        for split in self.splits:
            try:
                records = self.frames(split)
            except DataError as error:
                report.add(f"missing {split} frames", self.root, str(error))
                continue
            for record in records:
                report.count(f"{split} frames")
                for path, kind in (
                    (record.rgb_path, "colour image"),
                    (record.depth_path, "depth image"),
                    (record.mask_path, "mask"),
                ):
                    if not path.is_file():
                        report.add(f"missing {kind}", path)
                    elif kind == "depth image":
                        try:
                            check_depth_png(path)
                        except DataError as error:
                            report.add("unsupported depth image", path, _detail(error))
                try:
                    self.load_labels(record)
                    report.count("objects", len(record.gt or []))
                except UserError as error:
                    report.add("bad labels", record.key, str(error))
        return report


def _detail(error: DataError) -> str:
    """The message of a file's error without its leading ``<file>: ``."""
    return str(error).split(": ", 1)[-1]
