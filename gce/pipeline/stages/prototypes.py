"""The ``prototypes`` stage: build each category's semantic prototype c_sem (paper §3.2).

Consumes the stage-1 artifact (the instances' reconstructions U_j and the prototypes c^k the
rows belong to) and renders the training CAD models through the dataset reader; the
computation is :mod:`gce.ssr.prototypes`. The artifact hash covers the render and aggregation
settings, the image encoder node, its weights file and the token type, so there is one
prototype artifact per (encoder, weights, token type): the paper's key-vs-value ablation
(Table 3) is a recipe switch (``pose.fusion: gce_value`` or ``prototypes.token_type: value``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from gce.config.recipe_schema import PoseConfig
from gce.config.stage_configs import PrototypesConfig
from gce.errors import RecipeError
from gce.pipeline.runner import Stage, StageContext
from gce.pipeline.stages.shape_stage1 import data_identity

DEFAULT_TOKEN_TYPE = "key"
"""The paper's prototype tokens (Table 3, appendix), for a pose fusion that declares none."""


def encoder_weights_file(spec: Any, registry: Any) -> str | None:
    """The weights file an image encoder node reads, or None.

    DINOv2 encoders resolve the recipe path or ``$GCE_DINOV2_WEIGHTS`` (a folder is searched
    for the variant's file); any other encoder's ``weights`` value is taken as is.
    """
    weights = getattr(spec.config, "weights", None)
    cls = spec.build_class(registry)
    variant = getattr(cls, "variant", "")
    if variant:
        from gce.models.encoders.dinov2 import resolve_weights_path

        path = resolve_weights_path(weights, variant)
        return None if path is None else str(path.resolve())
    return None if weights is None else str(weights)


class PrototypesStage(Stage):
    """Render, encode and lift the training CAD models into per-category c_sem."""

    name = "prototypes"
    consumes = ("shape_stage1",)
    requires = ("data",)

    def __init__(self, loaded: Any) -> None:
        super().__init__(loaded)
        if loaded.recipe.data is not None:  # fail before stage 1 trains, not after
            from gce.ssr.prototypes import no_meshes_error, reader_has_meshes

            reader = self.reader()
            if not reader_has_meshes(reader):
                raise no_meshes_error(reader)

    def reader(self) -> Any:
        """The dataset reader of the recipe's data node (its DataModule's ``reader``)."""
        return self.loaded.recipe.data.build(self.loaded.registry).reader

    @property
    def section(self) -> PrototypesConfig:
        """The recipe's ``prototypes`` section (defaults when absent)."""
        return self.loaded.recipe.prototypes or PrototypesConfig()

    @property
    def _pose(self) -> PoseConfig | None:
        return self.loaded.recipe.pose

    def encoder_spec(self) -> Any:
        """The image encoder node: the section's, else the pose section's (paper §3.2).

        Raises:
            RecipeError: Neither section names one.
        """
        if self.section.image_encoder is not None:
            return self.section.image_encoder
        if self._pose is None:
            raise RecipeError(
                "prototypes: no image encoder: the recipe has no 'pose' section to take "
                "pose.image_encoder from. Set prototypes.image_encoder (e.g. "
                "{name: dinov2_vits14, weights: ...})."
            )
        return self._pose.image_encoder

    def token_type(self) -> tuple[str, str]:
        """The token type and where it came from (for the log).

        Raises:
            RecipeError: The encoder does not expose it.
        """
        section, pose = self.section, self._pose
        if section.token_type is not None:
            token, origin = section.token_type, "prototypes.token_type"
        elif pose is None:
            token, origin = DEFAULT_TOKEN_TYPE, "the paper's default (no pose section)"
        else:
            fusion = self.loaded.registry.get("gce.fusions", pose.fusion.name)
            declared = getattr(fusion, "prototype_tokens", None)
            if declared is not None:
                token, origin = declared, f"pose.fusion {pose.fusion.name}"
            else:
                token = DEFAULT_TOKEN_TYPE
                origin = f"the paper's default (pose.fusion {pose.fusion.name} declares none)"
        spec = self.encoder_spec()
        known = tuple(getattr(spec.build_class(self.loaded.registry), "token_types", ()))
        if known and token not in known:
            raise RecipeError(
                f"prototypes: token type {token!r} (from {origin}) is not one image encoder "
                f"'{spec.name}' exposes ({', '.join(known)}). Set prototypes.token_type."
            )
        return token, origin

    def weights_path(self) -> str | None:
        """The encoder's weights file (DINOv2: the recipe path or ``$GCE_DINOV2_WEIGHTS``)."""
        return encoder_weights_file(self.encoder_spec(), self.loaded.registry)

    def config(self) -> Any:
        """The hashed settings, the resolved encoder node, weights and token type, the data."""
        from gce.ssr.prototypes import hashed_settings

        section = self.section
        return {
            "seed": section.seed,
            "stage": hashed_settings(section),
            "image_encoder": self.encoder_spec(),
            "weights": self.weights_path(),
            "token_type": self.token_type()[0],
            "data": data_identity(self.loaded.recipe.data),
        }

    def data_paths(self) -> list[Path]:
        """The dataset root (the meshes) and the encoder's weights file, if any."""
        paths = [Path(self.loaded.recipe.data.config.root)]
        weights = self.weights_path()
        if weights is not None:
            paths.append(Path(weights))
        return paths

    def run(self, context: StageContext) -> dict[str, Any]:
        """Compute c_sem, write the artifact and its visualisations."""
        from gce.ssr.prototypes import (
            VIZ_DIR,
            build_prototypes,
            load_instance_mesh,
            save_prototypes,
            write_visualisations,
        )
        from gce.ssr.stage1_artifact import load_stage1_artifact

        section = self.section
        stage1_input = context.inputs["shape_stage1"]
        stage1 = load_stage1_artifact(stage1_input.path)
        reader = self.reader()
        spec = self.encoder_spec()
        token, origin = self.token_type()
        encoder = spec.build(self.loaded.registry)
        pretrained = bool(getattr(encoder, "pretrained", False))
        weights_note = "pretrained" if pretrained else "NOT pretrained"
        context.log(
            f"[prototypes] encoder {spec.name} ({weights_note}), {token} tokens (from "
            f"{origin}), {len(stage1.instances)} instances, 8 views of {section.image_size}² "
            f"px, k = {section.knn}"
        )

        def mesh_of(model_id: str, category: int) -> Any:
            return load_instance_mesh(reader, model_id, category, stage1.frame)

        prototypes = build_prototypes(
            stage1,
            mesh_of,
            encoder,
            token,
            section,
            encoder_name=spec.name,
            encoder_config=dataclasses.asdict(spec.config),
            weights=self.weights_path(),
            stage1_hash=stage1_input.hash,
            log=context.log,
        )
        save_prototypes(context.artifact_dir, prototypes)
        if section.visualise:
            write_visualisations(prototypes, context.artifact_dir / VIZ_DIR)
        names = prototypes.category_names
        return {
            "token_type": token,
            "encoder": spec.name,
            "pretrained": pretrained,
            "feature_dim": prototypes.feature_dim,
            "instance_counts": {
                names[k]: prototypes.instance_counts[k] for k in prototypes.trained_categories()
            },
            "seconds_per_instance": prototypes.seconds_per_instance,
        }
