"""The benchmarked network: a recipe's pose section with random weights, and synthetic batches.

``paper`` is ``recipes/housecat.yaml`` (DINOv2 ViT-S/14 at 224, 1024 points, 96 keypoints,
the ``instance_semantic`` prior with the ``gce_key`` fusion: paper §3-4), ``demo`` is
``recipes/synthcat.yaml``; any recipe file works. Nothing is downloaded: DINOv2 gets seeded
random weights (``allow_random_init``; real ones when ``GCE_DINOV2_WEIGHTS`` is set, which
changes no cost), and the prior is bound to a random shape bank of the recipe's stage sizes
(I prototype points, D basis vectors, stage 2's regressor, c_sem of the prior's width), so the
stage-2 reconstruction and the fusion's geometry encoder run at their real sizes.

Batches follow the data format of :mod:`gce.data.sample` at the recipe's ``num_points``,
``image_size`` and ``model_points``: object-like clouds (an ellipsoid surface of random size,
pose and category, ~1 m from the camera) and random image crops, augmented by the recipe's
training augmentation (:class:`gce.data.augment.BatchAugmenter`) for training steps.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gce.categories import HOUSECAT6D_CATEGORIES, NOCS_CATEGORIES
from gce.errors import UserError

PRESETS: dict[str, str] = {
    "paper": "housecat.yaml",
    "demo": "synthcat.yaml",
    "agpose": "agpose_housecat.yaml",
}
"""``--config`` names and their recipe files under ``recipes/``."""


def recipe_path(config: str) -> Path:
    """The recipe file of a preset name, or ``config`` itself when it names a file.

    Raises:
        UserError: Neither a preset nor an existing file.
    """
    if config not in PRESETS:
        path = Path(config)
        if path.is_file():
            return path
        raise UserError(
            f"--config {config!r} is neither a preset ({', '.join(PRESETS)}) nor a recipe file. "
            "Pass --config paper, --config demo or the path of a recipe YAML."
        )
    name = PRESETS[config]
    for root in (Path(__file__).resolve().parents[2], Path.cwd()):
        if (root / "recipes" / name).is_file():
            return root / "recipes" / name
    raise UserError(
        f"recipes/{name} (the {config!r} preset) was not found next to the gce package or in "
        "the current directory. Run gce bench from the repository root, or pass the recipe's "
        "path as --config."
    )


@functools.lru_cache(maxsize=4)
def load_bench_recipe(config: str, overrides: tuple[str, ...] = ()) -> Any:
    """Load a preset or recipe; a DINOv2 encoder gets ``allow_random_init`` (no weights needed).

    Raises:
        UserError: The recipe has no pose section, or does not load.
    """
    from gce.config.recipe import compose, load_recipe

    path = recipe_path(config)
    composed, _ = compose(path)
    extra = list(overrides)
    name = str(composed.get("pose", {}).get("image_encoder", {}).get("name", "dinov2_vits14"))
    if name.startswith("dinov2_"):
        extra.insert(0, "pose.image_encoder.allow_random_init=true")
    loaded = load_recipe(path, extra)
    if loaded.recipe.pose is None:
        raise UserError(f"{path}: gce bench needs a recipe with a 'pose' section.")
    return loaded


def num_categories(loaded: Any) -> int:
    """Classes of the recipe's dataset format (HouseCat6D / SynthCat 10, NOCS 6)."""
    data = loaded.recipe.data.config
    return len(NOCS_CATEGORIES if data.format == "nocs" else HOUSECAT6D_CATEGORIES)


def random_shape_bank(loaded: Any, categories: int, semantic_dim: int, seed: int = 0) -> Any:
    """A shape bank of the recipe's stage sizes with random prototypes, bases and regressor."""
    from gce.config.stage_configs import ShapeStage1Config, ShapeStage2Config
    from gce.pipeline.stages.shape_stage2 import encoder_node
    from gce.ssr.shape_bank import ShapeBank
    from gce.ssr.stage2_artifact import build_regressor

    recipe = loaded.recipe
    stage1 = recipe.shape_stage1 or ShapeStage1Config()
    stage2 = recipe.shape_stage2 or ShapeStage2Config()
    generator = torch.Generator().manual_seed(seed)
    points, basis = stage1.num_points, stage1.num_basis
    prototypes = torch.nn.functional.normalize(
        torch.randn(categories, points, 3, generator=generator), dim=-1
    ) * (0.2 + 0.2 * torch.rand(categories, 1, 3, generator=generator))
    bases = 0.01 * torch.randn(categories, basis, points, 3, generator=generator)
    semantics = torch.randn(categories, points, semantic_dim, generator=generator)
    torch.manual_seed(seed)
    regressor = build_regressor(
        encoder_node(stage2.encoder, loaded.registry),
        categories,
        basis,
        stage2.head_hidden,
        stage1.scale_parametrisation,
        stage2.shared_encoder,
        loaded.registry,
    )
    return ShapeBank(prototypes, bases, regressor, semantics if semantic_dim else None)


@dataclasses.dataclass
class BenchModel:
    """The network of a recipe with random weights, and what its batches look like.

    Attributes:
        loaded: The loaded recipe.
        network: The :class:`~gce.models.gce_pose.GCEPoseNet` (prior bound).
        bank: The random shape bank bound to the prior (``None`` for priors without one).
        categories: K.
        device: ``cpu`` or ``cuda``.
    """

    loaded: Any
    network: Any
    bank: Any
    categories: int
    device: str

    @property
    def data(self) -> Any:
        """The recipe's data config."""
        return self.loaded.recipe.data.config

    def trainable_parameters(self) -> int:
        """Parameters the optimiser updates (the frozen image encoder excluded)."""
        return sum(p.numel() for p in self.network.parameters() if p.requires_grad)

    def parameters_by_module(self) -> dict[str, dict[str, int]]:
        """Trainable and total parameters of each top-level module."""
        out = {}
        for name, child in self.network.named_children():
            params = list(child.parameters())
            out[name] = {
                "trainable": sum(p.numel() for p in params if p.requires_grad),
                "total": sum(p.numel() for p in params),
            }
        return out

    def batch(self, size: int, train: bool = False, seed: int = 0) -> dict[str, Any]:
        """A synthetic batch of ``size`` objects, augmented (``train``) or not, on the device."""
        from gce.data.augment import AugmentConfig, BatchAugmenter

        batch = synthetic_batch(
            size,
            self.data.num_points,
            self.data.image_size,
            self.data.model_points or self.data.num_points,
            self.categories,
            self.network.image_encoder,
            seed,
        )
        batch = {k: v.to(self.device) if isinstance(v, Tensor) else v for k, v in batch.items()}
        config = self.data.augment_train if train else AugmentConfig.off()
        return BatchAugmenter(config, seed).__call__(batch)


def build_bench_model(
    config: str, device: str = "cpu", seed: int = 0, overrides: tuple[str, ...] = ()
) -> BenchModel:
    """Build the network of a preset or recipe (plus ``key=value`` overrides) on ``device``."""
    from gce.models.priors import ShapePrior
    from gce.pipeline.stages.pose import build_network

    loaded = load_bench_recipe(config, tuple(overrides))
    categories = num_categories(loaded)
    torch.manual_seed(seed)
    network = build_network(loaded.recipe.pose, categories, loaded.registry)
    bank = None
    prior = network.prior
    if isinstance(prior, ShapePrior) and prior.points is not None:
        bank = random_shape_bank(loaded, categories, prior.semantic_dim, seed)
        prior.bind(bank)
        bank.to(device)
    return BenchModel(loaded, network.to(device), bank, categories, device)


def _encoder_input(encoder: Any, batch: int, side: int, generator: torch.Generator) -> Tensor:
    """A ``(B, C, side, side)`` input drawn like the encoder's own example inputs."""
    if getattr(encoder, "input_key", "rgb") == "rgb":
        return torch.randn(batch, encoder.in_channels, side, side, generator=generator)
    example = encoder.example_inputs(batch)[0]  # e.g. part-id maps: keep the value range
    reps = -(-side // example.shape[-1])
    tiled = example.repeat(1, 1, reps, reps)[..., :side, :side]
    return tiled[torch.randperm(batch, generator=generator) % tiled.shape[0]].contiguous()


def _rotations(batch: int, generator: torch.Generator) -> Tensor:
    q = torch.nn.functional.normalize(torch.randn(batch, 4, generator=generator), dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).view(batch, 3, 3)  # fmt: skip


def synthetic_batch(
    batch: int,
    num_points: int,
    image_size: int,
    model_points: int,
    categories: int,
    encoder: Any,
    seed: int = 0,
) -> dict[str, Any]:
    """An un-augmented batch in the format of :mod:`gce.data.sample` (collated).

    Observed points are the camera-facing half of an ellipsoid surface (the object's size
    along its axes) in a random pose 0.6-1.0 m in front of the camera, with 1 mm noise.
    """
    g = torch.Generator().manual_seed(seed)
    size = 0.05 + 0.2 * torch.rand(batch, 3, generator=g)
    rotation = _rotations(batch, g)
    lateral = 0.2 * torch.rand(batch, 2, generator=g) - 0.1
    translation = torch.cat((lateral, 0.6 + 0.4 * torch.rand(batch, 1, generator=g)), dim=1)
    unit = torch.nn.functional.normalize(torch.randn(batch, 4 * num_points, 3, generator=g), dim=-1)
    surface = unit * size[:, None] / 2  # canonical frame, metres
    camera = surface @ rotation.transpose(1, 2) + translation[:, None]
    facing = ((camera - translation[:, None]) * -camera).sum(-1)  # toward the camera first
    order = facing.argsort(dim=1, descending=True)[:, :num_points]
    points = torch.gather(camera, 1, order[..., None].expand(-1, -1, 3))
    points = points + 0.001 * torch.randn(points.shape, generator=g)
    model = torch.nn.functional.normalize(
        torch.randn(batch, model_points, 3, generator=g), dim=-1
    ) * (size[:, None] / 2)
    category = torch.randint(0, categories, (batch,), generator=g)
    out: dict[str, Any] = {
        "points": points.float(),
        "choose": torch.randint(0, image_size * image_size, (batch, num_points), generator=g),
        "category": category,
        "rotation": rotation.float(),
        "translation": translation.float(),
        "size": size.float(),
        "model_points": model.float(),
        "symmetric": torch.zeros(batch, dtype=torch.bool),
        "index": torch.arange(batch),
        "epoch": torch.zeros(batch, dtype=torch.int64),
    }
    out[getattr(encoder, "input_key", "rgb")] = _encoder_input(encoder, batch, image_size, g)
    if "rgb" not in out:  # the augmenter reads the RGB crop whatever the encoder's input
        out["rgb"] = torch.randn(batch, 3, image_size, image_size, generator=g)
    return out
