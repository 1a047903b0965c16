"""Import an official AG-Pose checkpoint into gce's ``none``-prior network.

AG-Pose (Leeiieeo/AG-Pose @ 09daeee, ``utils/solver.py``; docs/reference-behaviour.md#checkpoints)
saves ``model.state_dict()`` after every epoch: a bare ``OrderedDict`` of 641 tensors, frozen
DINOv2 included (``docs/agpose-checkpoint-format.json``). :func:`import_agpose` rebuilds the same
function as a :class:`gce.models.gce_pose.GCEPoseNet` with prior ``none`` and fusion ``none``
(Table 2 row 0) and AG-Pose's switches:

- image encoder ``dinov2_vits14`` with ``prenorm`` observation tokens (``x_prenorm``, CLS
  dropped) and DINOv2's position-table resize (``interpolate_offset`` 0.1);
- ``image_projection_order: sample_first``: bilinear upsampling before the 384 -> 128
  projection, AG-Pose's order of operations (evaluated at the chosen pixels only);
- point encoder ``pointnet2_msg`` with ``exclude_near_origin: true`` (the CUDA FPS kernel's
  near-origin exclusion, docs/reference-behaviour.md#fps-near-origin-exclusion),
  ``fps_tie_rule: kernel`` (the kernel's choice among tied points, which small objects reach
  once the eligible points run out, docs/reference-behaviour.md#fps-tie-rule) and
  ``layout: conv2d`` (AG-Pose's grouping-first
  arithmetic; ``channels_last`` takes the same weights);
- GAFA keypoint detach and pose-head NOCS detach (the network's defaults,
  docs/reference-behaviour.md#gradient-stops);
- loss variant ``agpose`` (object-aware reconstruction mask on REAL275 only,
  docs/reference-behaviour.md#ag-pose-loss-quirks),
  for fine-tuning.

Key mapping (AG-Pose -> gce; 641 tensors consumed, 640 loaded, shapes checked):

- ``rgb_extractor.*`` -> ``image_encoder.vit.*`` (174 tensors, official DINOv2 names, no
  reshape); ``rgb_extractor.mask_token`` is consumed and dropped (DINOv2's pretraining-only
  mask token, which AG-Pose never uses and gce's ViT does not have).
- ``feature_mlp.0.{weight,bias}`` -> ``feature_mlp.proj.{weight,bias}``: Conv1d weight
  ``(128, 384, 1)`` -> Linear ``(128, 384)``.
- ``pts_extractor.*`` -> ``point_encoder.*`` (192 tensors, same relative names):
  ``*.conv.weight`` Conv2d 1x1 ``(o, i, 1, 1)`` -> ``(o, i)``; BatchNorm tensors unchanged.
- ``IAKD.*``, ``GAFA.*``, ``nocs_predictor.*``, ``estimator.*``, ``reconstructor.*`` -> the
  same names (73 + 98 + 51 + 34 + 16 tensors, no reshape; :mod:`gce.models.agpose_keys`).

As AG-Pose's own loader (gorilla-core ``load_checkpoint``), a ``{"model": ...}`` or
``{"state_dict": ...}`` wrapper and a DataParallel ``module.`` prefix are accepted, and missing
``*.num_batches_tracked`` counters are tolerated (the network's own are kept; they only matter
for ``momentum=None`` BatchNorm). Anything else that does not match is a
:class:`gce.errors.UserError` naming the first offending key.

The written file (:func:`save_import`) is the model file ``gce export`` writes
(:mod:`gce.delivery.export`, format ``gce-model``), so ``gce predict``, ``gce.load_model`` and
``gce test`` read it like any trained gce model. Its recipe (:func:`agpose_recipe`) is the
pose-only recipe of AG-Pose's config: the ``pose`` section of :func:`agpose_pose_section`
(component nodes ``{name, **Config}``), the dataset reader and sample options AG-Pose uses
(1,024 points, 224-pixel crops) and the benchmark's protocol. The image encoder node says
``allow_random_init: true`` and the ViT weights are embedded in the file: no DINOv2 file is
read. To score the imported model on a dataset with gce's protocol code::

    gce import-agpose epoch_150.pt --dataset housecat6d --out agpose.pt
    gce test agpose.pt data.root=/path/to/housecat6d
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from gce.errors import UserError
from gce.models.agpose_keys import AGPOSE_CORE_PREFIXES
from gce.models.interfaces import ImageEncoder

__all__ = [
    "AGPOSE_DATASETS",
    "LEGACY_FORMAT",
    "ImportReport",
    "agpose_categories",
    "agpose_pose_section",
    "agpose_recipe",
    "build_agpose_network",
    "convert_state_dict",
    "import_agpose",
    "load_import",
    "read_agpose_checkpoint",
    "save_import",
    "unwrap_state_dict",
]

LEGACY_FORMAT = "gce-agpose-import"
"""``format`` of the files earlier versions of ``gce import-agpose`` wrote (re-import them)."""

AGPOSE_DATASETS: dict[str, int] = {"housecat6d": 10, "real275": 6}
"""Datasets AG-Pose ships configs for and their class counts (``cat_num``): HouseCat6D
(``config/HouseCat6D/housecat6d.yaml``) and CAMERA+REAL evaluated on REAL275
(``config/REAL/camera_real.yaml``)."""

PREFIXES: tuple[tuple[str, str], ...] = (
    ("rgb_extractor.", "image_encoder.vit."),
    ("feature_mlp.0.", "feature_mlp.proj."),
    ("pts_extractor.", "point_encoder."),
    *((prefix, prefix) for prefix in AGPOSE_CORE_PREFIXES),
)
"""AG-Pose prefix -> gce prefix, for every tensor of the checkpoint (see the module table)."""

DROPPED_KEYS: dict[str, str] = {
    "rgb_extractor.mask_token": (
        "DINOv2's masked-image-modelling token, used in pretraining only; AG-Pose never masks"
    ),
}
"""AG-Pose keys that are consumed without a gce counterpart, and why."""

_DINOV2_ENV = "GCE_DINOV2_WEIGHTS"


@dataclasses.dataclass(frozen=True)
class ImportReport:
    """What an import consumed.

    Attributes:
        source: The AG-Pose checkpoint path.
        dataset: ``housecat6d`` or ``real275``.
        keys_consumed: AG-Pose tensors consumed (loaded or deliberately dropped).
        keys_dropped: AG-Pose keys consumed without a gce counterpart (``mask_token``).
        counters_missing: ``*.num_batches_tracked`` keys the checkpoint lacked (tolerated).
        parameters: Parameters of the imported network.
        trainable_parameters: Its trainable parameters (frozen ViT excluded).
    """

    source: str
    dataset: str
    keys_consumed: int
    keys_dropped: tuple[str, ...]
    counters_missing: tuple[str, ...]
    parameters: int
    trainable_parameters: int


# ------------------------------------------------------------------------------ network


def agpose_pose_section(dataset: str) -> dict[str, Any]:
    """The recipe ``pose`` overrides that give AG-Pose's network for ``dataset``.

    Only the keys that differ from gce's defaults; :func:`build_agpose_network` validates and
    completes them.

    Raises:
        UserError: For a dataset AG-Pose has no config for.
    """
    _check_dataset(dataset)
    return {
        "image_encoder": {
            "name": "dinov2_vits14",
            "token_type": "prenorm",
            "frozen": True,
            "pretrain_image_size": 518,
            "interpolate_offset": 0.1,
            "allow_random_init": True,  # the ViT weights come from the checkpoint
        },
        "observation_tokens": "prenorm",
        "point_encoder": {
            "name": "pointnet2_msg",
            "exclude_near_origin": True,
            "fps_tie_rule": "kernel",
            "layout": "conv2d",
        },
        "prior": {"name": "none"},
        "fusion": {"name": "none"},
        "network": {"image_projection_order": "sample_first"},
        "loss": {"variant": "agpose", "object_aware": dataset == "real275"},
    }


def build_agpose_network(
    section: Mapping[str, Any], num_categories: int
) -> tuple[nn.Module, dict[str, Any]]:
    """Validate a pose section and build its network with random weights.

    The section goes through the recipe validator and the pose stage's ``build_network``, so
    the network is the one ``gce fit`` builds from the same ``pose`` section. No DINOv2 file is
    read (``$GCE_DINOV2_WEIGHTS`` is ignored here): the weights are loaded afterwards.

    Args:
        section: A recipe ``pose`` section (as :func:`agpose_pose_section` or a file's
            ``network_config``).
        num_categories: Classes of the per-category NOCS head.

    Returns:
        The network and the fully resolved section (plain lists, dicts and scalars).
    """
    from gce.config.recipe import validate
    from gce.pipeline.stages.pose import build_network

    recipe, registry = validate(
        {"name": "agpose-import", "stages": ["pose"], "pose": dict(section)},
        {},
        "the AG-Pose import settings",
    )
    pose = recipe.pose
    assert pose is not None
    with _without_env(_DINOV2_ENV):
        network = build_network(pose, num_categories, registry)
    resolved = {
        "image_encoder": pose.image_encoder.node(),
        "observation_tokens": pose.observation_tokens,
        "point_encoder": pose.point_encoder.node(),
        "prior": pose.prior.node(),
        "fusion": pose.fusion.node(),
        "network": dataclasses.asdict(pose.network),
        "loss": dataclasses.asdict(pose.loss),
    }
    return network, _plain(resolved)


# ------------------------------------------------------------------------------ reading


def unwrap_state_dict(obj: Any, source: str) -> dict[str, Tensor]:
    """The flat tensor mapping inside a loaded AG-Pose checkpoint.

    Accepts a bare state dict (what AG-Pose writes), a ``{"model": ...}`` or
    ``{"state_dict": ...}`` wrapper, and strips a ``module.`` prefix carried by every key.

    Args:
        obj: What ``torch.load`` returned.
        source: The file, for messages.

    Raises:
        UserError: If there is no mapping of names to tensors.
    """
    for wrapper in ("model", "state_dict"):
        if isinstance(obj, Mapping) and isinstance(obj.get(wrapper), Mapping):
            obj = obj[wrapper]
            break
    if not isinstance(obj, Mapping) or not obj:
        raise UserError(
            f"AG-Pose checkpoint {source} holds {type(obj).__name__}, not a state dict. Expected "
            "the epoch_<N>.pt that AG-Pose's solver writes (torch.save(model.state_dict()))."
        )
    bad = next(
        (k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, Tensor)), None
    )
    if bad is not None:
        raise UserError(
            f"AG-Pose checkpoint {source}: entry {bad!r} is {type(obj[bad]).__name__}, not a "
            "tensor. Expected a flat state dict (an optimizer or training-state file is not one)."
        )
    state = dict(obj)
    if all(k.startswith("module.") for k in state):
        state = {k.removeprefix("module."): v for k, v in state.items()}
    return state


def read_agpose_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """Load an AG-Pose checkpoint on the CPU with ``weights_only=True`` and unwrap it.

    Raises:
        UserError: If the file is missing, unreadable or holds no state dict.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"AG-Pose checkpoint {path} does not exist. Pass the epoch_<N>.pt from AG-Pose's "
            "log/<config>/ckpt/ (e.g. log/housecat6d/ckpt/epoch_150.pt)."
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise UserError(
            f"AG-Pose checkpoint {path} holds Python objects beyond tensors and containers, "
            f"which gce does not unpickle ({exc}). Re-save it as torch.save(model.state_dict())."
        ) from exc
    except Exception as exc:
        raise UserError(
            f"cannot read AG-Pose checkpoint {path}: {type(exc).__name__}: {exc}"
        ) from exc
    return unwrap_state_dict(obj, str(path))


# ------------------------------------------------------------------------------ conversion


def _to_agpose_name(gce_key: str) -> str:
    for agpose, gce in PREFIXES:
        if gce_key.startswith(gce):
            return agpose + gce_key[len(gce) :]
    raise RuntimeError(f"gce parameter {gce_key!r} has no AG-Pose counterpart (importer bug)")


def _agpose_shape(gce_key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The AG-Pose layout of a gce tensor: 1x1 conv weights keep their trailing ones."""
    if gce_key == "feature_mlp.proj.weight":
        return (*shape, 1)  # Conv1d(384, 128, 1)
    if gce_key.startswith("point_encoder.") and gce_key.endswith(".conv.weight"):
        return (*shape, 1, 1)  # pointnet2 SharedMLP Conv2d 1x1
    return shape


def _shape_hint(key: str, shape: tuple[int, ...], dataset: str) -> str:
    if key.startswith("nocs_predictor.atten_mlp.4.") and shape and shape[0] % 192 == 0:
        classes = shape[0] // 192
        named = [name for name, count in AGPOSE_DATASETS.items() if count == classes]
        if named and named[0] != dataset:
            return (
                f" The checkpoint's NOCS head has {classes} classes: it is a {named[0]} model; "
                f"pass --dataset {named[0]}."
            )
        return (
            f" The checkpoint's NOCS head has {classes} classes, {dataset} has "
            f"{AGPOSE_DATASETS[dataset]}."
        )
    return ""


def _unexpected_hint(key: str, expected: Mapping[str, Any]) -> str:
    from gce.registry import nearest

    if key.startswith("rgb_extractor.model."):
        return (
            " It belongs to AG-Pose's ResNet image backbone; gce imports the DINOv2 variant "
            "(rgb_backbone: dino, both shipped configs)."
        )
    close = nearest(key, [k for k in expected if k.split(".")[0] == key.split(".")[0]] or expected)
    return f" Did you mean {close!r}?" if close else ""


def convert_state_dict(
    state: Mapping[str, Tensor],
    target: Mapping[str, Tensor],
    dataset: str,
    source: str = "the checkpoint",
) -> tuple[dict[str, Tensor], tuple[str, ...]]:
    """Rename and reshape an AG-Pose state dict to a gce network's keys, checking everything.

    Args:
        state: The AG-Pose tensors (after :func:`unwrap_state_dict`).
        target: The gce network's ``state_dict()`` (names, shapes, dtypes).
        dataset: ``housecat6d`` or ``real275``, for messages.
        source: The file, for messages.

    Returns:
        The tensors under gce's names, exactly ``target``'s keys (in its order and dtypes), and
        the ``num_batches_tracked`` keys that were missing (filled from ``target``).

    Raises:
        UserError: Naming the first offending key, for an AG-Pose key gce has no place for, a
            missing key, a shape mismatch or a float / integer mismatch.
    """
    expected = {_to_agpose_name(k): k for k in target}
    problems: list[str] = []
    converted: dict[str, Tensor] = {}
    for key, value in state.items():
        if key in DROPPED_KEYS:
            continue
        gce_key = expected.get(key)
        if gce_key is None:
            hint = _unexpected_hint(key, expected) if len(problems) < 4 else ""  # shown ones
            problems.append(
                f"unexpected key {key!r} {tuple(value.shape)}: no gce parameter corresponds to "
                f"it.{hint}"
            )
            continue
        want = target[gce_key]
        layout = _agpose_shape(gce_key, tuple(want.shape))
        if tuple(value.shape) != layout:
            problems.append(
                f"key {key!r} has shape {tuple(value.shape)}, expected {layout} (gce "
                f"{gce_key!r}).{_shape_hint(key, tuple(value.shape), dataset)}"
            )
            continue
        if value.is_floating_point() != want.is_floating_point():
            problems.append(
                f"key {key!r} has dtype {value.dtype}, expected {want.dtype} (gce {gce_key!r})"
            )
            continue
        converted[gce_key] = value.detach().reshape(want.shape).to(want.dtype).clone()
    counters = []
    for agpose_key, gce_key in expected.items():
        if gce_key in converted:
            continue
        if agpose_key in state:  # reported above
            continue
        if agpose_key.endswith(".num_batches_tracked"):
            counters.append(agpose_key)  # AG-Pose's loader tolerates these too
            converted[gce_key] = target[gce_key].detach().clone()
            continue
        hint = ""
        if agpose_key.startswith("rgb_extractor.") and not any(
            k.startswith("rgb_extractor.") for k in state
        ):
            hint = " (the checkpoint holds no DINOv2 weights at all: no rgb_extractor.* key)"
        problems.append(
            f"missing key {agpose_key!r}, expected shape "
            f"{_agpose_shape(gce_key, tuple(target[gce_key].shape))} (gce {gce_key!r}){hint}"
        )
    if problems:
        problems = [p.rstrip(".") for p in problems]
        others = ""
        if len(problems) > 1:
            more = "; ".join(problems[1:4]) + ("; ..." if len(problems) > 4 else "")
            others = f" ({len(problems) - 1} more problem(s): {more})"
        raise UserError(
            f"AG-Pose checkpoint {source} does not match AG-Pose's DINOv2 network for {dataset} "
            f"({AGPOSE_DATASETS[dataset]} classes): {problems[0]}{others}. Pass an official "
            "AG-Pose epoch_<N>.pt (rgb_backbone: dino) trained with the matching --dataset "
            "config; the expected layout is documented in gce.delivery.agpose_import."
        )
    return {k: converted[k] for k in target}, tuple(counters)


# ------------------------------------------------------------------------------ entry points


def import_agpose(checkpoint_path: str | Path, dataset: str) -> tuple[nn.Module, dict[str, Any]]:
    """Load an official AG-Pose checkpoint into gce's AG-Pose-compatible network.

    Args:
        checkpoint_path: AG-Pose's ``epoch_<N>.pt`` (e.g. ``log/housecat6d/ckpt/epoch_150.pt``).
        dataset: ``housecat6d`` (10 classes) or ``real275`` (6 classes, AG-Pose's
            CAMERA+REAL config).

    Returns:
        The :class:`~gce.models.gce_pose.GCEPoseNet` in eval mode with every weight from the
        checkpoint (its ``import_report`` attribute is an :class:`ImportReport`), and the
        resolved recipe ``pose`` section that rebuilds it (see the module docstring).

    Raises:
        UserError: For an unknown dataset, an unreadable file, or any key / shape mismatch.
    """
    _check_dataset(dataset)
    path = Path(checkpoint_path)
    state = read_agpose_checkpoint(path)
    network, section = build_agpose_network(agpose_pose_section(dataset), AGPOSE_DATASETS[dataset])
    converted, counters = convert_state_dict(state, network.state_dict(), dataset, str(path))
    network.load_state_dict(converted, strict=True)
    _mark_pretrained(network)
    network.import_report = ImportReport(  # type: ignore[assignment]  # attached for callers
        source=str(path),
        dataset=dataset,
        keys_consumed=len(state),
        keys_dropped=tuple(k for k in DROPPED_KEYS if k in state),
        counters_missing=counters,
        parameters=sum(p.numel() for p in network.parameters()),
        trainable_parameters=sum(p.numel() for p in network.parameters() if p.requires_grad),
    )
    return network.eval(), section


def agpose_recipe(dataset: str, section: Mapping[str, Any]) -> dict[str, Any]:
    """The pose-only recipe of AG-Pose's config for ``dataset``, with the network ``section``.

    The data node is the reader of the benchmark AG-Pose was trained for, at AG-Pose's sample
    sizes (1,024 points, 224-pixel crops, gce's defaults); its root is the default one, which
    ``gce test MODEL data.root=...`` replaces. The protocol is the benchmark's: HouseCat6D
    with both IoU variants, REAL275 with the legacy IoU of every published number and the
    shipped Mask R-CNN masks.
    """
    _check_dataset(dataset)
    if dataset == "housecat6d":
        data = {"name": "housecat6d", "root": "data/housecat6d", "val_split": None}
        evaluation = {"protocol": "housecat6d", "iou": "both"}
    else:
        data = {
            "name": "nocs",
            "root": "data/nocs",
            "source": "camera+real",
            "test_masks": "segmentation",
            "val_split": None,
        }
        evaluation = {"protocol": "nocs", "iou": "legacy"}
    return {
        "name": f"agpose_{dataset}",
        "description": f"AG-Pose (DINO) imported from its official checkpoint, {dataset}",
        "stages": ["pose"],
        "data": data,
        "evaluation": evaluation,
        "pose": _plain(dict(section)),
    }


def agpose_categories(dataset: str) -> tuple[list[str], list[int]]:
    """Class names in id order and the 0-based ids of the y-symmetric classes of ``dataset``."""
    from gce.categories import (
        HOUSECAT6D_CATEGORIES,
        HOUSECAT6D_SYMMETRIC,
        NOCS_CATEGORIES,
        NOCS_SYMMETRIC,
        symmetric_ids,
    )

    _check_dataset(dataset)
    names, symmetric = (
        (HOUSECAT6D_CATEGORIES, HOUSECAT6D_SYMMETRIC)
        if dataset == "housecat6d"
        else (NOCS_CATEGORIES, NOCS_SYMMETRIC)
    )
    return list(names), sorted(symmetric_ids(names, symmetric))


def save_import(
    network: nn.Module, section: Mapping[str, Any], dataset: str, source: str, out: str | Path
) -> Path:
    """Write an imported network as a gce model file (atomically), as ``gce export`` does.

    Args:
        network: The network :func:`import_agpose` returned.
        section: Its resolved pose section.
        dataset: ``housecat6d`` or ``real275``.
        source: The AG-Pose checkpoint it came from.
        out: Destination (``model.pt``).

    Returns:
        The written path.
    """
    from gce.config.recipe import LoadedRecipe, validate
    from gce.delivery.export import ExportSource, build_export

    data = agpose_recipe(dataset, section)
    recipe, registry = validate(data, {}, "the AG-Pose import recipe")
    loaded = LoadedRecipe(Path(source), [], data, recipe, registry)
    categories, symmetric = agpose_categories(dataset)
    content = build_export(
        ExportSource(loaded, network, categories, symmetric, {}, "agpose-checkpoint", Path(source))
    )
    content["agpose"] = {"dataset": dataset, "num_categories": AGPOSE_DATASETS[dataset]}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    torch.save(content, partial)
    os.replace(partial, out)
    return out


def load_import(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the network from a file :func:`save_import` wrote (:func:`gce.load_model`).

    Returns:
        The network in eval mode and the file's fields except the weights.

    Raises:
        UserError: If the file is not a gce model file of a known version.
    """
    from gce.delivery.predict import load_model

    model = load_model(path)
    _mark_pretrained(model.network)
    return model.network.eval(), dict(model.info)


# ------------------------------------------------------------------------------ helpers


def _check_dataset(dataset: str) -> None:
    if dataset not in AGPOSE_DATASETS:
        raise UserError(
            f"unknown AG-Pose dataset {dataset!r}; AG-Pose ships configs for "
            f"{', '.join(AGPOSE_DATASETS)} (real275 = its CAMERA+REAL config)"
        )


def _mark_pretrained(network: nn.Module) -> None:
    """Record that the ViT holds real (checkpoint) weights, for run logs.

    ``weights_path`` stays ``None``: there is no DINOv2 file behind these weights (they live in
    the state dict), so ``gce export`` embeds them instead of pointing at a file.
    """
    cast(ImageEncoder, network.image_encoder).pretrained = True


@contextlib.contextmanager
def _without_env(name: str) -> Iterator[None]:
    """Hide an environment variable (the encoder must not read a DINOv2 file here)."""
    saved = os.environ.pop(name, None)
    try:
        yield
    finally:
        if saved is not None:
            os.environ[name] = saved


def _plain(value: Any) -> Any:
    """Lists for tuples, recursively: what ``torch.load(weights_only=True)`` and YAML both keep."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
