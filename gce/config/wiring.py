"""Widths the pose network's components exchange: filled in, or checked, before it is built.

The GCE-Pose network (paper §3.3-3.4, Fig. 2) concatenates the point encoder's features
(width C1) with the projected image features (C2) into keypoint features of width
C = C1 + C2; the fusion reads keypoint features of width C and the prior's semantic features
(width Cs, eqs. 10-14); the point encoder samples ``npoints[0]`` centres from the
``data.num_points`` observed points. Each component declares its widths
(:class:`gce.registry.PluginSpec`, ``docs/plugins.md``); this module matches what one
component provides with what another needs, torch-free, so ``gce config`` reports a mismatch
(exit 2) naming both components, both widths and the recipe keys that set them. A width a
recipe leaves ``null`` is filled in from the component that provides it.

:func:`wire_pose` runs when a recipe is validated and again when the network is built;
:func:`check_built` compares the widths of built components that declared none in their
config (read from the component objects) the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from gce.registry import PluginSpec, Registry


@dataclasses.dataclass(frozen=True)
class Side:
    """One end of a width: who provides or needs it, its value and the keys that set it.

    Attributes:
        who: The component or recipe section, as messages name it.
        width: The width's name (``out_dim``, ``semantic_dim``, ...).
        value: Its value (None: unknown until the component is built).
        keys: Recipe keys that set it (empty: fixed by the component).
    """

    who: str
    width: str
    value: int | None
    keys: tuple[str, ...]

    def describe(self) -> str:
        """``who`` with ``width=value (set by keys)``."""
        where = f"set by {', '.join(self.keys)}" if self.keys else "fixed by the component itself"
        return f"{self.who} has {self.width}={self.value} ({where})"


def mismatch(provider: Side, consumer: Side, fix: str) -> str:
    """The message of two widths that must agree and do not."""
    return (
        f"width mismatch: {consumer.describe()}, but {provider.describe()}; they must be "
        f"equal. {fix}"
    )


@dataclasses.dataclass
class PoseWiring:
    """The pose section's component configs with filled-in widths, and what does not fit.

    Attributes:
        point_encoder: The point encoder's config (``out_dim`` filled in when ``null``).
        fusion: The fusion's config (``feature_dim`` / ``global_feature_dim`` filled in).
        problems: One message per mismatch.
    """

    point_encoder: Any
    fusion: Any
    problems: list[str]


def component_label(kind: str, node: Any, registry: Registry) -> str:
    """How messages name a validated component node: kind, name and where it comes from."""
    info = registry.info(node.group, node.name, node.distribution)
    origin = "built-in" if info.builtin else f"from {info.distribution} {info.version}"
    return f"{kind} '{node.name}' ({origin})"


def _spec(node: Any, registry: Registry, path: str) -> PluginSpec:
    return registry.spec(node.group, node.name, node.distribution, path)


def _side(who: str, spec: PluginSpec, config: Any, width: str, path: str) -> Side | None:
    declared = spec.width(width)
    if declared is None:
        return None
    return Side(who, width, declared.value(config), tuple(f"{path}.{k}" for k in declared.keys))


def _fill(config: Any, spec: PluginSpec, width: str, value: int) -> Any:
    declared = spec.width(width)
    if declared is None or not declared.fillable or declared.value(config) is not None:
        return config
    return dataclasses.replace(config, **{declared.keys[0]: value})


def semantic_side(prior_node: Any, registry: Registry, path: str = "pose.prior") -> Side:
    """The semantic width a prior provides (0 when it carries no semantics)."""
    spec = _spec(prior_node, registry, path)
    who = component_label("prior", prior_node, registry)
    if not spec.trait("semantic", False):
        return Side(who, "semantic_dim", 0, ())
    side = _side(who, spec, prior_node.config, "semantic_dim", path)
    return side if side is not None else Side(who, "semantic_dim", None, ())


def wire_pose(
    pose: Any, data: Any, registry: Registry, prototype_encoder: Any = None
) -> PoseWiring:
    """Fill in and check the widths of a validated pose section.

    Args:
        pose: The :class:`~gce.config.recipe_schema.PoseConfig`.
        data: The recipe's ``data`` component (its ``num_points``), or None.
        registry: Registry the recipe was validated with.
        prototype_encoder: The image-encoder node the semantic prototypes are built with
            (``prototypes.image_encoder``; None: the pose section's).

    Returns:
        The filled configs and the problems, each naming both components, both widths and
        the recipe keys.
    """
    network = pose.network
    problems: list[str] = []
    c1 = network.feature_dim - network.image_feature_dim
    net_keys = ("pose.network.feature_dim", "pose.network.image_feature_dim")

    point_spec = _spec(pose.point_encoder, registry, "pose.point_encoder")
    point_who = component_label("point encoder", pose.point_encoder, registry)
    point_config = _fill(pose.point_encoder.config, point_spec, "out_dim", c1)
    out = _side(point_who, point_spec, point_config, "out_dim", "pose.point_encoder")
    if out is not None and out.value is not None and out.value != c1:
        needed = Side("the network", "feature_dim - image_feature_dim", c1, net_keys)
        problems.append(
            mismatch(
                needed,
                out,
                f"Make the point encoder output {c1} channels, or set "
                f"pose.network.image_feature_dim to {network.feature_dim - out.value} (or "
                f"pose.network.feature_dim to {network.image_feature_dim + out.value}).",
            )
        )
    in_features = _side(point_who, point_spec, point_config, "in_features", "pose.point_encoder")
    if in_features is not None and in_features.value:
        key = in_features.keys[0] if in_features.keys else "its in_features"
        problems.append(
            f"{in_features.describe()}, but the pose network gives its point encoder xyz only "
            f"(no per-point input features). Set {key} to 0."
        )
    num_points = getattr(getattr(data, "config", None), "num_points", None)
    samples = _side(point_who, point_spec, point_config, "min_points", "pose.point_encoder")
    if (
        samples is not None
        and samples.value is not None
        and isinstance(num_points, int)
        and num_points < samples.value
    ):
        problems.append(
            f"too few points: data.num_points={num_points} but {samples.describe()} (it needs "
            f"at least that many points per sample). Raise data.num_points to "
            f"{samples.value} or lower {', '.join(samples.keys) or 'the encoder sampling'}."
        )

    fusion_spec = _spec(pose.fusion, registry, "pose.fusion")
    fusion_who = component_label("fusion", pose.fusion, registry)
    fusion_config = _fill(pose.fusion.config, fusion_spec, "feature_dim", network.feature_dim)
    feature = _side(fusion_who, fusion_spec, fusion_config, "feature_dim", "pose.fusion")
    if feature is not None and feature.value is not None and feature.value != network.feature_dim:
        provider = Side(
            "the network", "feature_dim", network.feature_dim, ("pose.network.feature_dim",)
        )
        problems.append(
            mismatch(
                provider,
                feature,
                f"Set {feature.keys[0] if feature.keys else 'the fusion width'} to "
                f"{network.feature_dim} (or leave it null so gce fills it in).",
            )
        )
    semantic = semantic_side(pose.prior, registry)
    prior_geometry = _spec(pose.prior, registry, "pose.prior").trait("geometry", False)
    if getattr(fusion_config, "use_geometry", False) is None:  # a switch that follows the prior
        fusion_config = dataclasses.replace(fusion_config, use_geometry=prior_geometry)
    if fusion_spec.trait("consumes_prior", True) and semantic.value is not None:
        fusion_config = _fill(fusion_config, fusion_spec, "global_feature_dim", semantic.value)
        consumed = _side(
            fusion_who, fusion_spec, fusion_config, "global_feature_dim", "pose.fusion"
        )
        if consumed is not None and consumed.value is not None and consumed.value != semantic.value:
            key = consumed.keys[0] if consumed.keys else "the fusion's global_feature_dim"
            problems.append(
                mismatch(
                    semantic,
                    consumed,
                    f"Set {key} to {semantic.value} (or leave it null so gce fills it in "
                    "from the prior), or choose a prior whose semantic width is "
                    f"{consumed.value}.",
                )
            )
    if semantic.value:
        problems.extend(_prototype_width(semantic, pose, registry, prototype_encoder))
    return PoseWiring(point_config, fusion_config, problems)


def _prototype_width(
    semantic: Side, pose: Any, registry: Registry, prototype_encoder: Any
) -> list[str]:
    """The prior's semantic width must equal the prototype image encoder's ``out_dim``."""
    node = prototype_encoder if prototype_encoder is not None else pose.image_encoder
    path = "prototypes.image_encoder" if prototype_encoder is not None else "pose.image_encoder"
    spec = _spec(node, registry, path)
    encoder = _side(
        component_label("image encoder", node, registry), spec, node.config, "out_dim", path
    )
    if encoder is None or encoder.value is None or encoder.value == semantic.value:
        return []
    return [
        mismatch(
            encoder,
            semantic,
            f"The semantic prototypes carry the image encoder's {encoder.value}-d features: "
            f"set pose.prior.semantic_dim to {encoder.value}.",
        )
    ]


def check_built(
    pose: Any,
    point_encoder: Any,
    prior: Any,
    fusion: Any,
    num_points: int | None,
    labels: Sequence[str],
) -> list[str]:
    """Compare the widths of built components (those a config did not declare).

    Args:
        pose: The pose section.
        point_encoder: The built point encoder.
        prior: The built prior.
        fusion: The built fusion.
        num_points: ``data.num_points`` (None: unknown).
        labels: How messages name the point encoder, prior and fusion.

    Returns:
        One message per mismatch.
    """
    network = pose.network
    point_who, prior_who, fusion_who = labels
    problems = []
    c1 = network.feature_dim - network.image_feature_dim
    out = getattr(point_encoder, "out_dim", None)
    if out != c1:
        problems.append(
            mismatch(
                Side(
                    "the network",
                    "feature_dim - image_feature_dim",
                    c1,
                    ("pose.network.feature_dim", "pose.network.image_feature_dim"),
                ),
                Side(point_who, "out_dim", out, ("pose.point_encoder",)),
                f"Make the point encoder output {c1} channels.",
            )
        )
    samples = getattr(point_encoder, "min_points", 1)
    if num_points is not None and num_points < samples:
        problems.append(
            f"too few points: data.num_points={num_points} but {point_who} needs at least "
            f"{samples} points per sample. Raise data.num_points to {samples}."
        )
    width = getattr(fusion, "feature_dim", None)
    if width != network.feature_dim:
        problems.append(
            mismatch(
                Side(
                    "the network", "feature_dim", network.feature_dim, ("pose.network.feature_dim",)
                ),
                Side(fusion_who, "feature_dim", width, ("pose.fusion",)),
                f"Set the fusion's feature_dim to {network.feature_dim}.",
            )
        )
    semantic = getattr(prior, "semantic_dim", 0) if getattr(prior, "semantic", False) else 0
    consumed = getattr(fusion, "global_feature_dim", 0)
    if getattr(fusion, "consumes_prior", True) and consumed != semantic:
        problems.append(
            mismatch(
                Side(prior_who, "semantic_dim", semantic, ("pose.prior",)),
                Side(fusion_who, "global_feature_dim", consumed, ("pose.fusion",)),
                f"Set the fusion's global_feature_dim to {semantic}.",
            )
        )
    return problems
