"""The shape bank: the trained shape stages as the pose priors read them (paper §3.2-3.3).

:class:`ShapeBank` implements :class:`gce.models.priors.ShapeBank` as an ``nn.Module`` whose
tensors are buffers (``.to(device)`` moves it):

- ``mean_shape(category)``: the stage-1 prototype c^k, ``(B, I, 3)``;
- ``reconstruct(observed_xyz, category)``: the stage-2 reconstruction
  ``U = s ⊙ (c + Σ a_d v_d)`` with (a, s) regressed from the observed partial cloud, no grad;
- ``semantic(category)``: the semantic prototype c_sem^k ``(B, I, Cs)`` of the prototypes
  stage; the reconstruction inherits it point by point (eq. 4), because U's point i is the
  deformed point i of c^k.

**Frame.** Points are in the stage-1 frame: canonical object axes, and with the default
``nocs`` frame NOCS-normalised (the training shapes were divided by their box diagonal;
with the default ``fold_mean_scale`` the prototype has the category's mean NOCS size). The
paper feeds P_global in the canonical object frame, and the GCE fusion gives each frame its
own positional encoding (eqs. 10-14), so the normalised frame needs no metric rescaling.

Every method answers on the device of its inputs (the bank moves there on first use: a prior
keeps it outside the network's module tree, so the network's ``.to`` does not reach it).

Input convention of ``reconstruct``: the observed cloud **centred, in metres, in camera
orientation** (what stage 2 trained on; the pose network passes its un-augmented centred
cloud). :meth:`ShapeBank.semantic_reconstruct` is the user-facing API,
``(partial points, category) → (points I × 3, semantic features I × C)``; it centres its input.

:func:`load_shape_bank` builds the bank from the pipeline's input artifacts;
:func:`bank_state` turns those artifacts into weights-only plain data (tensors, str, int, float,
bool, lists, dicts) for the model file of ``gce export`` and :func:`bank_from_state` rebuilds
the same bank from it, with no artifact store behind it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from gce.errors import DataError, UserError
from gce.models.shape_regressor import ShapeRegressor
from gce.ssr.stage1_artifact import Stage1Artifact, load_stage1_artifact

__all__ = [
    "BANK_STATE_VERSION",
    "ShapeBank",
    "bank_from_state",
    "bank_state",
    "load_semantic_prototypes",
    "load_shape_bank",
]

BANK_STATE_VERSION = 1
"""Version of the plain-data bank :func:`bank_state` writes (inside a ``gce export`` file)."""


class ShapeBank(nn.Module):
    """Prototypes, bases, the stage-2 regressor and the semantic prototypes of every category.

    Args:
        prototypes: ``(K, I, 3)`` stage-1 prototypes c.
        basis: ``(K, D, I, 3)`` stage-1 bases V.
        regressor: The stage-2 regressor (frozen, kept in eval mode), or ``None`` when no
            stage-2 artifact is bound (``reconstruct`` then raises).
        semantics: ``(K, I, Cs)`` semantic prototypes, or ``None`` (``semantic_dim`` 0).
        category_names: Names of the K categories.
        trained: Category ids with a stage-1 model (others raise).
        frame: The stage-1 frame of the points (``nocs`` or ``metric``).
    """

    def __init__(
        self,
        prototypes: Tensor,
        basis: Tensor,
        regressor: ShapeRegressor | None = None,
        semantics: Tensor | None = None,
        category_names: list[str] | None = None,
        trained: list[int] | None = None,
        frame: str = "nocs",
    ) -> None:
        super().__init__()
        k, i = prototypes.shape[:2]
        if semantics is not None and tuple(semantics.shape[:2]) != (k, i):
            raise DataError(
                f"semantic prototypes are {tuple(semantics.shape)} but the stage-1 prototypes "
                f"are {tuple(prototypes.shape)}: c_sem must be (K={k}, I={i}, C). Rebuild the "
                "prototypes stage on this stage-1 artifact."
            )
        self.prototypes: Tensor
        self.basis: Tensor
        self.semantics: Tensor
        self.register_buffer("prototypes", prototypes.detach().float().clone())
        self.register_buffer("basis", basis.detach().float().clone())
        semantic = semantics if semantics is not None else prototypes.new_zeros(k, i, 0)
        self.register_buffer("semantics", semantic.detach().float().clone())
        self.regressor = regressor
        if regressor is not None:
            regressor.eval().requires_grad_(False)
        self.category_names = list(category_names or [str(c) for c in range(k)])
        self.trained = sorted(trained) if trained is not None else list(range(k))
        self.frame = frame
        self.num_points = int(i)
        self.semantic_dim = int(self.semantics.shape[-1])

    @classmethod
    def from_artifacts(
        cls,
        stage1: Stage1Artifact,
        regressor: ShapeRegressor | None = None,
        semantics: Tensor | None = None,
    ) -> ShapeBank:
        """The bank of a stage-1 artifact, a stage-2 regressor and semantic prototypes."""
        if regressor is not None and (
            regressor.num_categories != len(stage1.category_names)
            or regressor.num_basis != stage1.num_basis
        ):
            raise DataError(
                f"the stage-2 regressor predicts {regressor.num_basis} codes for "
                f"{regressor.num_categories} categories but the stage-1 model has "
                f"{stage1.num_basis} basis vectors and {len(stage1.category_names)} categories; "
                "retrain stage 2 on this stage-1 artifact."
            )
        return cls(
            stage1.prototypes,
            stage1.basis,
            regressor,
            semantics,
            stage1.category_names,
            stage1.trained_categories(),
            stage1.frame,
        )

    def train(self, mode: bool = True) -> ShapeBank:
        """Keep the frozen regressor in eval mode whatever the caller's mode."""
        super().train(mode)
        if self.regressor is not None:
            self.regressor.eval()
        return self

    def _follow(self, device: torch.device) -> None:
        # the prior binds the bank outside the network's module tree: follow the caller
        if self.prototypes.device != device:
            self.to(device)

    def _check(self, category: Tensor) -> Tensor:
        self._follow(category.device)
        category = category.long()
        bad = sorted(set(category.tolist()) - set(self.trained))
        if bad:
            names = [
                self.category_names[c] if 0 <= c < len(self.category_names) else c for c in bad
            ]
            raise DataError(
                f"categories {names} have no stage-1 shape model (trained: "
                f"{[self.category_names[c] for c in self.trained]}); add their CAD models to the "
                "training split, or leave them out."
            )
        return category.to(self.prototypes.device)

    def decode(self, category: Tensor, codes: Tensor, scale: Tensor) -> Tensor:
        """``U = s ⊙ (c + Σ a_d V[d])`` ``(B, I, 3)`` for codes ``(B, D)`` and scales ``(B, 3)``."""
        self._follow(codes.device)
        category = category.long().to(self.prototypes.device)
        points = self.prototypes[category] + torch.einsum(
            "bd,bdic->bic", codes.to(self.basis), self.basis[category]
        )
        return points * scale.to(points).unsqueeze(1)

    def mean_shape(self, category: Tensor) -> Tensor:
        """The prototypes c^k ``(B, I, 3)`` of ``category (B,)``, stage-1 frame."""
        return self.prototypes[self._check(category)]

    @torch.no_grad()
    def predict_codes(self, observed_xyz: Tensor, category: Tensor) -> tuple[Tensor, Tensor]:
        """Regressed ``codes (B, D)`` and ``scale (B, 3)`` of centred metric partial clouds."""
        if self.regressor is None:
            raise UserError(
                "this shape bank has no stage-2 regressor: an `instance` prior needs the "
                "shape_stage2 artifact. Add shape_stage2 to the recipe's stages."
            )
        self._follow(observed_xyz.device)
        category = self._check(category)
        self.regressor.eval()
        return self.regressor(observed_xyz.to(self.prototypes), category)

    @torch.no_grad()
    def reconstruct(self, observed_xyz: Tensor, category: Tensor) -> Tensor:
        """Stage-2 reconstructions ``(B, I, 3)`` (stage-1 frame) from centred partial clouds.

        Args:
            observed_xyz: ``(B, N, 3)`` observed partial clouds, centred, metres, camera
                orientation (never canonicalised).
            category: ``(B,)`` category ids.
        """
        codes, scale = self.predict_codes(observed_xyz, category)
        return self.decode(category, codes, scale)

    def semantic(self, category: Tensor) -> Tensor:
        """The semantic prototypes ``(B, I, Cs)`` of ``category`` (``Cs = 0``: none bound)."""
        return self.semantics[self._check(category)]

    @torch.no_grad()
    def semantic_reconstruct(
        self, partial_points: Tensor, category: int | Tensor
    ) -> tuple[Tensor, Tensor]:
        """The semantic shape of partial clouds: reconstructed points and their features.

        Args:
            partial_points: ``(N, 3)`` or ``(B, N, 3)`` observed points in metres, camera
                orientation; they are centred on their centroid here.
            category: The category id (an int, or ``(B,)`` ids for a batch).

        Returns:
            ``points (I, 3)`` in the canonical stage-1 frame and ``features (I, Cs)`` (with a
            leading ``B`` for batched input); ``Cs = 0`` without semantic prototypes.
        """
        single = partial_points.ndim == 2
        points = partial_points[None] if single else partial_points
        points = points.float()
        points = points - points.mean(dim=1, keepdim=True)
        ids = torch.as_tensor(category, dtype=torch.long, device=points.device).reshape(-1)
        if ids.numel() == 1 and points.shape[0] > 1:
            ids = ids.expand(points.shape[0])
        xyz = self.reconstruct(points, ids)
        features = self.semantic(ids)
        return (xyz[0], features[0]) if single else (xyz, features)


def load_semantic_prototypes(
    directory: Path | str, stage1: Stage1Artifact, token_type: str | None = None
) -> Tensor:
    """``c_sem (K, I, C)`` of a prototypes artifact (:func:`gce.ssr.prototypes.load_prototypes`).

    Args:
        directory: The prototypes artifact.
        stage1: The stage-1 artifact the bank uses: c_sem's rows must belong to its
            prototype points.
        token_type: The token type the fusion expects (checked when given).

    Raises:
        DataError: The prototypes were built for other categories, another stage-1
            artifact or another token type.
    """
    from gce.ssr.prototypes import load_prototypes

    prototypes = load_prototypes(directory)
    if prototypes.category_names != stage1.category_names:
        raise DataError(
            f"{directory}: prototype categories {prototypes.category_names} differ from the "
            f"stage-1 artifact's {stage1.category_names}; rebuild the prototypes stage."
        )
    if token_type is not None and prototypes.token_type != token_type:
        raise DataError(
            f"{directory}: the semantic prototypes hold {prototypes.token_type!r} tokens but the "
            f"fusion reads {token_type!r} ones; set the prototypes stage's token type to "
            f"{token_type!r} (or choose the matching fusion)."
        )
    trained = stage1.trained_categories()
    if tuple(prototypes.points.shape) != tuple(stage1.prototypes.shape) or not torch.allclose(
        prototypes.points[trained], stage1.prototypes[trained], atol=1e-5
    ):
        raise DataError(
            f"{directory}: the semantic prototypes belong to other stage-1 prototype points "
            "(rows are tied to points); rebuild the prototypes stage on this stage-1 artifact."
        )
    return prototypes.c_sem.float()


def load_shape_bank(
    inputs: Mapping[str, Any], token_type: str | None = None, registry: Any = None
) -> ShapeBank:
    """Build the bank the pose prior binds from the pipeline's input artifacts.

    Args:
        inputs: Artifacts by stage name (:class:`gce.pipeline.store.Artifact`, or anything with a
            ``path``): ``shape_stage1`` (required), ``shape_stage2`` (for ``instance`` priors)
            and ``prototypes`` (for semantic priors).
        token_type: The fusion's prototype token type; ``None`` (no semantics) leaves the
            prototypes out, ``semantic_dim`` is then 0.
        registry: Plugin registry to rebuild the regressor's encoder with (default: the
            process-wide one; pass the recipe's when the encoder is a third-party plugin).

    Raises:
        UserError: The stage-1 artifact is missing.
        DataError: An artifact is malformed or they do not belong together.
    """
    from gce.ssr.stage2_artifact import load_stage2_artifact

    if "shape_stage1" not in inputs:
        raise UserError(
            "the shape bank needs the shape_stage1 artifact; add shape_stage1 to the recipe's "
            "stages."
        )
    stage1 = load_stage1_artifact(inputs["shape_stage1"].path)
    regressor = None
    if "shape_stage2" in inputs:
        stage2 = load_stage2_artifact(inputs["shape_stage2"].path, registry)
        if stage2.category_names != stage1.category_names:
            raise DataError(
                f"{inputs['shape_stage2'].path}: categories {stage2.category_names} differ from "
                f"the stage-1 artifact's {stage1.category_names}; retrain stage 2."
            )
        regressor = stage2.regressor
    semantics = None
    if token_type is not None and "prototypes" in inputs:
        semantics = load_semantic_prototypes(inputs["prototypes"].path, stage1, token_type)
    return ShapeBank.from_artifacts(stage1, regressor, semantics)


def bank_state(inputs: Mapping[str, Any], registry: Any = None) -> dict[str, Any]:
    """The shape bank of the pipeline's input artifacts as weights-only plain data.

    Everything :func:`load_shape_bank` reads, so that :func:`bank_from_state` rebuilds the
    same bank: ``{"version": 1, "category_names", "trained", "frame", "prototypes" (K, I, 3),
    "basis" (K, D, I, 3), "regressor": None | {"encoder": node, "num_categories",
    "num_basis", "head_hidden", "scale_parametrisation", "shared_encoder",
    "state": {name: Tensor}}, "semantics": None | (K, I, C), "semantic_token_type":
    None | str}``. The prototypes stage's c_sem is kept whatever its token type;
    :func:`bank_from_state` checks it against the fusion's.

    Args:
        inputs: Artifacts by stage name, as :func:`load_shape_bank` takes them.
        registry: Plugin registry to rebuild the stage-2 encoder with (checks the artifact).

    Raises:
        UserError: The stage-1 artifact is missing.
        DataError: An artifact is malformed or they do not belong together.
    """
    import json

    from gce.ssr.prototypes import load_prototypes
    from gce.ssr.stage2_artifact import load_stage2_artifact

    if "shape_stage1" not in inputs:
        raise UserError(
            "the shape bank needs the shape_stage1 artifact; add shape_stage1 to the recipe's "
            "stages."
        )
    stage1 = load_stage1_artifact(inputs["shape_stage1"].path)
    state: dict[str, Any] = {
        "version": BANK_STATE_VERSION,
        "category_names": list(stage1.category_names),
        "trained": [int(c) for c in stage1.trained_categories()],
        "frame": str(stage1.frame),
        "prototypes": stage1.prototypes.detach().float().cpu().clone(),
        "basis": stage1.basis.detach().float().cpu().clone(),
        "regressor": None,
        "semantics": None,
        "semantic_token_type": None,
    }
    if "shape_stage2" in inputs:
        directory = Path(inputs["shape_stage2"].path)
        stage2 = load_stage2_artifact(directory, registry)
        if stage2.category_names != stage1.category_names:
            raise DataError(
                f"{directory}: categories {stage2.category_names} differ from the stage-1 "
                f"artifact's {stage1.category_names}; retrain stage 2."
            )
        header = json.loads((directory / "regressor.json").read_text())
        state["regressor"] = {
            "encoder": dict(stage2.encoder),
            "num_categories": int(header["num_categories"]),
            "num_basis": int(header["num_basis"]),
            "head_hidden": [int(w) for w in header["head_hidden"]],
            "scale_parametrisation": str(header["scale_parametrisation"]),
            "shared_encoder": bool(header["shared_encoder"]),
            "state": {
                k: v.detach().cpu().clone() for k, v in stage2.regressor.state_dict().items()
            },
        }
    if "prototypes" in inputs:
        directory = Path(inputs["prototypes"].path)
        state["semantics"] = load_semantic_prototypes(directory, stage1).cpu().clone()
        state["semantic_token_type"] = str(load_prototypes(directory).token_type)
    return state


def bank_from_state(
    state: Mapping[str, Any], prototype_tokens: str | None, registry: Any = None
) -> ShapeBank:
    """Rebuild the bank :func:`bank_state` described.

    Args:
        state: What :func:`bank_state` returned (read back from a model file).
        prototype_tokens: The fusion's prototype token type; ``None`` leaves the semantic
            prototypes out (``semantic_dim`` 0), as :func:`load_shape_bank` does.
        registry: Plugin registry to rebuild the stage-2 encoder with (default: the
            process-wide one).

    Raises:
        UserError: Another bank-state version, or the stage-2 encoder's plugin is missing.
        DataError: The state is malformed, or its semantic prototypes hold other tokens than
            the fusion reads.
    """
    from gce.ssr.stage2_artifact import build_regressor

    version = state.get("version")
    if version != BANK_STATE_VERSION:
        raise UserError(
            f"the model file's shape bank has version {version!r}; this gce reads version "
            f"{BANK_STATE_VERSION}. Re-export the model with this gce (`gce export`)."
        )
    try:
        regressor = None
        entry = state.get("regressor")
        if entry is not None:
            regressor = build_regressor(
                entry["encoder"],
                int(entry["num_categories"]),
                int(entry["num_basis"]),
                entry["head_hidden"],
                entry["scale_parametrisation"],
                bool(entry["shared_encoder"]),
                registry,
            )
            regressor.load_state_dict(dict(entry["state"]))
        semantics = None
        if prototype_tokens is not None and state.get("semantics") is not None:
            stored = state.get("semantic_token_type")
            if stored != prototype_tokens:
                raise DataError(
                    f"the model file's semantic prototypes hold {stored!r} tokens but the "
                    f"fusion reads {prototype_tokens!r} ones; the file does not belong to this "
                    "network. Re-export it from the pose artifact it was trained as."
                )
            semantics = state["semantics"]
        return ShapeBank(
            state["prototypes"],
            state["basis"],
            regressor,
            semantics,
            list(state["category_names"]),
            [int(c) for c in state["trained"]],
            str(state["frame"]),
        )
    except (KeyError, TypeError, RuntimeError) as error:
        raise DataError(
            f"the model file's shape bank is malformed ({type(error).__name__}: {error}); "
            "re-export the model with `gce export`."
        ) from error
