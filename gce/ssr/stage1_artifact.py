"""The stage-1 artifact: per-category shape models and the per-instance code table.

The stored form of the codes (docs/reference-behaviour.md#per-instance-codes): per category the
frozen prototype c (I × 3) and basis
V (D × I × 3, parametric fields evaluated once), the scale parametrisation, and the table
instance → (ā ∈ R^D, s̄ ∈ R³, chamfer). It is read without Lightning by the prototypes step,
stage 2 and the priors.

On-disk format (a directory), version :data:`FORMAT_VERSION` = 1:

- ``format.json``: ``{"format": "gce.shape_stage1", "version": 1, "frame": "nocs" | "metric",
  "num_points": I, "num_basis": D, "category_names": [...], "scale_parametrisation": "exp" |
  "softplus", "basis_kind": "pointwise" | "parametric" (what was trained; the stored V is
  always explicit), "basis_convention": "unit_rms" | "raw", "mean_code_folded": bool,
  "mean_scale_folded": bool, "config": {stage config}}``.
- ``shape_models.safetensors``: ``prototypes`` float32 (K, I, 3) and ``basis`` float32
  (K, D, I, 3), category k at index k.
- ``instances.json``: a list, in training-table order, of ``{"model_id", "category" (int),
  "codes" (D floats, ā), "scale" (3 positive floats, s̄ itself, not the raw parameter),
  "chamfer" (squared two-way mean chamfer of the reconstruction, in NOCS space)}``.
- ``schedule.json``: per category name, the curriculum's phase records (phase, start_epoch,
  end_epoch, reason, end_loss, best_loss).

Reconstruction of instance j of category k: ``U = s̄ ⊙ (c_k + Σ_d ā_d V_k[d])``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from gce.errors import DataError, UserError
from gce.models.shape_model import DeepLinearShapeModel

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "InstanceCode",
    "Stage1Artifact",
    "load_stage1_artifact",
    "save_stage1_artifact",
]

FORMAT_NAME = "gce.shape_stage1"
FORMAT_VERSION = 1


@dataclasses.dataclass
class InstanceCode:
    """One training instance's stage-1 codes.

    Attributes:
        model_id: The instance's model id (dataset instance name).
        category: 0-based category id.
        codes: ā, D floats.
        scale: s̄, 3 positive floats along the canonical axes.
        chamfer: Squared two-way mean chamfer of its reconstruction, NOCS space.
    """

    model_id: str
    category: int
    codes: list[float]
    scale: list[float]
    chamfer: float


@dataclasses.dataclass
class Stage1Artifact:
    """A trained stage 1: per-category models and the per-instance code table.

    Attributes:
        category_names: K names; category id k is index k. Categories without training
            instances keep a zero prototype and basis: see :meth:`trained_categories`.
        prototypes: ``(K, I, 3)`` float32 prototypes c.
        basis: ``(K, D, I, 3)`` float32 basis V.
        instances: The code table, training-table order.
        scale_parametrisation: ``exp`` or ``softplus``: how a regressor's raw output maps to s.
        frame: Frame of the clouds trained on: ``nocs`` (unit box diagonal) or ``metric``.
        basis_kind: What was trained: ``pointwise`` or ``parametric``.
        basis_convention: ``unit_rms`` (each V_k[d] has unit RMS point norm) or ``raw``.
        mean_code_folded: Whether the mean code was folded into c (codes then have zero mean).
        mean_scale_folded: Whether the per-axis geometric mean scale was folded into c and V
            (scales then have geometric mean 1 per category).
        schedule: Per category name, the curriculum's phase records.
        config: The stage config it was trained with.
    """

    category_names: list[str]
    prototypes: Tensor
    basis: Tensor
    instances: list[InstanceCode]
    scale_parametrisation: str = "exp"
    frame: str = "nocs"
    basis_kind: str = "pointwise"
    basis_convention: str = "unit_rms"
    mean_code_folded: bool = False
    mean_scale_folded: bool = False
    schedule: dict[str, list[dict[str, Any]]] = dataclasses.field(default_factory=dict)
    config: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_points(self) -> int:
        """I."""
        return int(self.prototypes.shape[1])

    @property
    def num_basis(self) -> int:
        """D."""
        return int(self.basis.shape[1])

    def category_instances(self, category: int) -> list[int]:
        """Row indices of ``instances`` that belong to ``category``."""
        return [i for i, item in enumerate(self.instances) if item.category == category]

    def trained_categories(self) -> list[int]:
        """Category ids with at least one training instance (the others have no model)."""
        return sorted({item.category for item in self.instances})

    def check_category(self, category: int) -> None:
        """Raise :class:`~gce.errors.DataError` unless ``category`` has a trained model."""
        if category not in self.trained_categories():
            name = (
                self.category_names[category]
                if 0 <= category < len(self.category_names)
                else category
            )
            raise DataError(
                f"category {name!r} has no stage-1 shape model: no training instance of it "
                "reached stage 1. Add its CAD models to the training split, or leave it out."
            )

    def instance_index(self) -> dict[str, int]:
        """Row of every model id in the code table."""
        return {item.model_id: row for row, item in enumerate(self.instances)}

    def code_table(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(category (J,), codes (J, D), scale (J, 3), chamfer (J,))`` of every instance."""
        category = torch.tensor([item.category for item in self.instances], dtype=torch.int64)
        codes = torch.tensor([item.codes for item in self.instances], dtype=torch.float32)
        scale = torch.tensor([item.scale for item in self.instances], dtype=torch.float32)
        chamfer = torch.tensor([item.chamfer for item in self.instances], dtype=torch.float64)
        return category, codes.reshape(-1, self.num_basis), scale.reshape(-1, 3), chamfer

    def reconstruct(self, category: Tensor, codes: Tensor, scale: Tensor) -> Tensor:
        """``U = s ⊙ (c + Σ a_d V[d])``: ``category (B,)``, ``codes (B, D)``, ``scale (B, 3)``."""
        points = self.prototypes[category] + torch.einsum(
            "bd,bdic->bic", codes, self.basis[category]
        )
        return points * scale.unsqueeze(1)

    def reconstruct_instances(self) -> Tensor:
        """The reconstruction ``(J, I, 3)`` of every training instance, table order."""
        category, codes, scale, _ = self.code_table()
        return self.reconstruct(category, codes, scale)

    def to_model(self) -> DeepLinearShapeModel:
        """A :class:`DeepLinearShapeModel` holding c and V (point-wise), every phase active."""
        model = DeepLinearShapeModel(
            len(self.category_names),
            self.num_points,
            self.num_basis,
            basis="pointwise",
            scale_parametrisation=self.scale_parametrisation,
        )
        with torch.no_grad():
            model.prototypes.copy_(self.prototypes)
            assert model.basis_vectors is not None
            model.basis_vectors.copy_(self.basis)
        model.activate_all()
        return model


def save_stage1_artifact(directory: Path | str, artifact: Stage1Artifact) -> Path:
    """Write ``artifact`` into ``directory`` (created; existing files are overwritten).

    The pipeline writes into a temporary directory and renames it when complete.

    Returns:
        The directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "frame": artifact.frame,
        "num_points": artifact.num_points,
        "num_basis": artifact.num_basis,
        "category_names": list(artifact.category_names),
        "scale_parametrisation": artifact.scale_parametrisation,
        "basis_kind": artifact.basis_kind,
        "basis_convention": artifact.basis_convention,
        "mean_code_folded": artifact.mean_code_folded,
        "mean_scale_folded": artifact.mean_scale_folded,
        "config": artifact.config,
    }
    tensors = {
        "prototypes": artifact.prototypes.detach().to("cpu", torch.float32).contiguous(),
        "basis": artifact.basis.detach().to("cpu", torch.float32).contiguous(),
    }
    save_file(tensors, str(directory / "shape_models.safetensors"))
    rows = [dataclasses.asdict(item) for item in artifact.instances]
    (directory / "instances.json").write_text(json.dumps(rows, indent=1) + "\n")
    (directory / "schedule.json").write_text(json.dumps(artifact.schedule, indent=1) + "\n")
    (directory / "format.json").write_text(json.dumps(header, indent=1) + "\n")
    return directory


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DataError(
            f"{path}: missing from the stage-1 artifact. The directory is not a complete "
            "shape_stage1 artifact; rerun `gce fit RECIPE --stage shape_stage1 --force`."
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DataError(f"{path}: not valid JSON ({error}); rerun stage 1 with --force.") from error


def load_stage1_artifact(directory: Path | str) -> Stage1Artifact:
    """Read a stage-1 artifact written by :func:`save_stage1_artifact`.

    Raises:
        UserError: The directory holds another format or an unknown version.
        DataError: A file is missing or malformed, or the shapes disagree.
    """
    directory = Path(directory)
    header = _read_json(directory / "format.json")
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise UserError(
            f"{directory / 'format.json'}: not a stage-1 shape artifact (format "
            f"{header.get('format') if isinstance(header, dict) else header!r}, expected "
            f"{FORMAT_NAME!r}). Point the recipe at a shape_stage1 artifact."
        )
    if header.get("version") != FORMAT_VERSION:
        raise UserError(
            f"{directory / 'format.json'}: stage-1 artifact format version "
            f"{header.get('version')!r}; this gce reads version {FORMAT_VERSION}. Rerun "
            "`gce fit RECIPE --stage shape_stage1 --force`, or use the gce release that wrote it."
        )
    weights = directory / "shape_models.safetensors"
    if not weights.is_file():
        raise DataError(
            f"{weights}: missing from the stage-1 artifact; rerun stage 1 with --force."
        )
    tensors = load_file(str(weights))
    rows = _read_json(directory / "instances.json")
    schedule_path = directory / "schedule.json"
    schedule = _read_json(schedule_path) if schedule_path.exists() else {}
    try:
        instances = [InstanceCode(**row) for row in rows]
        artifact = Stage1Artifact(
            category_names=list(header["category_names"]),
            prototypes=tensors["prototypes"],
            basis=tensors["basis"],
            instances=instances,
            scale_parametrisation=header["scale_parametrisation"],
            frame=header["frame"],
            basis_kind=header["basis_kind"],
            basis_convention=header["basis_convention"],
            mean_code_folded=bool(header["mean_code_folded"]),
            mean_scale_folded=bool(header["mean_scale_folded"]),
            schedule=schedule,
            config=header.get("config", {}),
        )
    except (KeyError, TypeError) as error:
        raise DataError(
            f"{directory}: malformed stage-1 artifact ({error!r}); rerun stage 1 with --force."
        ) from error
    k, i = len(artifact.category_names), int(header["num_points"])
    d = int(header["num_basis"])
    if tuple(artifact.prototypes.shape) != (k, i, 3) or tuple(artifact.basis.shape) != (k, d, i, 3):
        raise DataError(
            f"{weights}: prototypes {tuple(artifact.prototypes.shape)} / basis "
            f"{tuple(artifact.basis.shape)} disagree with format.json (K={k}, I={i}, D={d})."
        )
    for item in instances:
        if not 0 <= item.category < k or len(item.codes) != d or len(item.scale) != 3:
            raise DataError(
                f"{directory / 'instances.json'}: instance {item.model_id!r} has category "
                f"{item.category}, {len(item.codes)} codes and {len(item.scale)} scales; "
                f"expected a category in [0, {k}), {d} codes and 3 scales."
            )
    return artifact
