"""The stage-2 artifact: the trained shape-code regressor (paper §3.2).

See docs/reference-behaviour.md#stage-2.

Read without Lightning by the shape bank the pose priors use (:mod:`gce.ssr.shape_bank`).

On-disk format (a directory), version :data:`FORMAT_VERSION` = 1:

- ``regressor.json``: ``{"format": "gce.shape_stage2", "version": 1, "category_names": [...],
  "num_categories": K, "num_basis": D, "scale_parametrisation": "exp" | "softplus",
  "shared_encoder": bool, "head_hidden": [...], "encoder": {point-encoder node: name and every
  Config field}, "frame": stage-1 frame of the outputs ("nocs" | "metric"), "input": a
  description of the expected input, "config": {the stage config}}`` — everything needed to
  rebuild :class:`~gce.models.shape_regressor.ShapeRegressor`.
- ``regressor.safetensors``: its ``state_dict`` (float32 weights, BatchNorm statistics).

The regressor maps the observed partial cloud (centred, metres, camera orientation) of a
category to codes a and scale s of the stage-1 model: ``U = s ⊙ (c + Σ a_d V[d])``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

from safetensors.torch import load_file, save_file

from gce.errors import DataError
from gce.models.shape_regressor import CategoryLinear, ShapeRegressor
from gce.registry import Registry, get_registry
from gce.ssr.artifact_files import read_header

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "INPUT_CONVENTION",
    "Stage2Artifact",
    "build_regressor",
    "load_stage2_artifact",
    "save_stage2_artifact",
]

FORMAT_NAME = "gce.shape_stage2"
FORMAT_VERSION = 1
INPUT_CONVENTION = (
    "observed partial cloud (B, N, 3), centred on its centroid, metres, camera orientation"
)


def build_regressor(
    encoder: Mapping[str, Any],
    num_categories: int,
    num_basis: int,
    head_hidden: Sequence[int],
    scale_parametrisation: str,
    shared_encoder: bool,
    registry: Registry | None = None,
) -> ShapeRegressor:
    """Build a regressor whose encoders come from the ``gce.encoders`` node ``encoder``."""
    registry = registry or get_registry()
    node = dict(encoder)
    return ShapeRegressor(
        lambda: registry.build("gce.encoders", node, path="shape_stage2.encoder"),
        num_categories,
        num_basis,
        tuple(head_hidden),
        scale_parametrisation,
        shared_encoder,
    )


@dataclasses.dataclass
class Stage2Artifact:
    """A trained stage 2.

    Attributes:
        regressor: The regressor (eval mode after loading).
        category_names: K names; category id k is index k.
        encoder: The point-encoder node it was built from.
        frame: Frame of the reconstructions (the stage-1 frame).
        config: The stage config it was trained with.
    """

    regressor: ShapeRegressor
    category_names: list[str]
    encoder: dict[str, Any]
    frame: str = "nocs"
    config: dict[str, Any] = dataclasses.field(default_factory=dict)


def save_stage2_artifact(directory: Path | str, artifact: Stage2Artifact) -> Path:
    """Write ``artifact`` into ``directory`` (created; existing files are overwritten).

    Returns:
        The directory.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    regressor = artifact.regressor
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "category_names": list(artifact.category_names),
        "num_categories": regressor.num_categories,
        "num_basis": regressor.num_basis,
        "scale_parametrisation": regressor.scale_parametrisation,
        "shared_encoder": regressor.shared_encoder,
        "head_hidden": [
            cast(CategoryLinear, layer).weight.shape[1] for layer in regressor.code_head.layers[:-1]
        ],
        "encoder": artifact.encoder,
        "frame": artifact.frame,
        "input": INPUT_CONVENTION,
        "config": artifact.config,
    }
    state = {k: v.detach().to("cpu").contiguous() for k, v in regressor.state_dict().items()}
    save_file(state, str(directory / "regressor.safetensors"))
    (directory / "regressor.json").write_text(json.dumps(header, indent=1) + "\n")
    return directory


def load_stage2_artifact(directory: Path | str, registry: Registry | None = None) -> Stage2Artifact:
    """Read a stage-2 artifact written by :func:`save_stage2_artifact` (eval mode, CPU).

    Raises:
        UserError: Another format or an unknown version.
        DataError: A file is missing or malformed, or the weights do not fit the header.
    """
    directory = Path(directory)
    header_path, weights = directory / "regressor.json", directory / "regressor.safetensors"
    header = read_header(
        header_path,
        [weights],
        FORMAT_NAME,
        FORMAT_VERSION,
        "stage-2 regressor artifact",
        "gce fit RECIPE --stage shape_stage2 --force",
    )
    try:
        regressor = build_regressor(
            header["encoder"],
            int(header["num_categories"]),
            int(header["num_basis"]),
            header["head_hidden"],
            header["scale_parametrisation"],
            bool(header["shared_encoder"]),
            registry,
        )
        regressor.load_state_dict(load_file(str(weights)))
    except (KeyError, TypeError, RuntimeError) as error:
        raise DataError(
            f"{directory}: malformed stage-2 artifact ({error}); rerun stage 2 with --force."
        ) from error
    regressor.eval()
    return Stage2Artifact(
        regressor=regressor,
        category_names=list(header["category_names"]),
        encoder=dict(header["encoder"]),
        frame=str(header.get("frame", "nocs")),
        config=header.get("config", {}),
    )
