"""The interfaces every pluggable component implements (groups of the plugin registry).

A component is an ``nn.Module`` subclass with

- a class attribute ``Config``: a dataclass whose fields are the component's recipe
  parameters (a recipe node ``{name: <registered name>, **fields}`` is validated against it);
- ``__init__(self, config: Config)``: builds the module from a validated config instance and
  keeps it as ``self.config`` (so ``registry.build`` -> ``.config`` -> ``registry.build`` is a
  round trip);
- the attributes and ``forward`` contract of its group, stated below;
- ``example_inputs(batch_size)``: tensors that satisfy the contract, used by
  :mod:`gce.testing` for the plugin contract checks;
- for a third-party component, ``plugin_api``: the range of gce plugin APIs it was written for
  (e.g. ``">=1,<2"``; :data:`gce.registry.PLUGIN_API_VERSION`).

The widths an interface exchanges (``out_dim``, ``feature_dim``, ``global_feature_dim``,
``semantic_dim``, ``min_points``, ...; :data:`gce.registry.INTERFACE_WIDTHS`) are attributes of
the built component and are declared, from the config, by the component's
:class:`gce.registry.PluginSpec` (docs/plugins.md); the pose network checks every output
against its contract through :func:`run_component`.

The contracts (B = batch, N = observed points, K = keypoints, I = prior points):

- :class:`ImageEncoder` (``gce.encoders``): ``forward(images (B, in_channels, H, W), token_type)``
  -> feature map ``(B, out_dim, H // patch_size, W // patch_size)``.
- :class:`PointEncoder` (``gce.encoders``): ``forward(xyz (B, N, 3), features (B, N, in_features)
  or None)`` -> per-point features ``(B, N, out_dim)``.
- :class:`Fusion` (``gce.fusions``, paper §3.3, eqs. 10-14): ``forward(keypoint_xyz (B, K, 3),
  keypoint_features (B, K, C), global_xyz (B, I, 3) or None, global_features (B, I, Cg) or
  None)`` -> enhanced keypoint features ``(B, K, C)``.
- :class:`Prior` (``gce.priors``, paper §3.2-3.3 and Table 2): ``forward(observed_xyz (B, N, 3)
  centred in metres, category (B,) int64)`` -> :class:`PriorOutput` with canonical points
  ``(B, I, 3)`` and optional semantic features ``(B, I, Cs)``.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import Any, ClassVar, NamedTuple

import torch
from torch import Tensor, nn


@dataclasses.dataclass
class EmptyConfig:
    """Config of a component without parameters."""


class Component(nn.Module, ABC):
    """Base of every registered component: holds its validated config.

    Args:
        config: An instance of the subclass's ``Config`` dataclass.
    """

    Config: ClassVar[type] = EmptyConfig
    interface: ClassVar[str] = ""
    """Which interface the class implements (a key of ``gce.registry.INTERFACE_WIDTHS``)."""

    def __init__(self, config: Any) -> None:
        super().__init__()
        if not isinstance(config, self.Config):
            raise TypeError(
                f"{type(self).__name__} expects a {self.Config.__name__} config, got "
                f"{type(config).__name__}"
            )
        self.config: Any = config  # an instance of the subclass's own Config

    @abstractmethod
    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """Positional ``forward`` arguments that satisfy this component's contract."""


class ImageEncoder(Component):
    """Frozen or trainable image feature extractor (e.g. DINOv2, paper §3.1).

    Attributes:
        out_dim: Channels of the returned feature map.
        patch_size: Stride of the feature map relative to the input image.
        in_channels: Channels of the input image (3 for ImageNet-normalised RGB).
        input_key: Batch key holding the encoder's input (``"rgb"``; an oracle encoder may
            read another image, e.g. ``"parts"``).
        token_types: Token types ``forward`` accepts (e.g. ``prenorm``, ``key``, ``value``).
        pretrained: Whether the weights come from a pretrained checkpoint; demo encoders
            with random weights say ``False`` and runs report it.
    """

    interface = "image_encoder"
    out_dim: int
    patch_size: int
    in_channels: int = 3
    input_key: str = "rgb"
    token_types: tuple[str, ...] = ("default",)
    pretrained: bool = False

    @abstractmethod
    def forward(self, images: Tensor, token_type: str | None = None) -> Tensor:
        """Encode ``(B, in_channels, H, W)`` images to ``(B, out_dim, H/p, W/p)`` features."""

    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """A batch of random square images four patches wide."""
        side = 4 * self.patch_size
        return (torch.randn(batch_size, self.in_channels, side, side),)


class PointEncoder(Component):
    """Per-point feature extractor over a point cloud (e.g. PointNet++ MSG).

    Attributes:
        in_features: Channels of the optional per-point input features (0: xyz only).
        out_dim: Channels of the returned per-point features.
        min_points: Fewest points ``forward`` accepts (PointNet++: its first-level samples);
            a recipe's ``data.num_points`` must reach it.
    """

    interface = "point_encoder"
    in_features: int = 0
    out_dim: int
    min_points: int = 1

    @abstractmethod
    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        """Map ``(B, N, 3)`` points and ``(B, N, in_features)`` features to ``(B, N, out_dim)``."""

    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """256 random points (and features when the encoder takes them)."""
        xyz = torch.randn(batch_size, 256, 3) * 0.1
        features = torch.randn(batch_size, 256, self.in_features) if self.in_features else None
        return (xyz, features)


class Fusion(Component):
    """How keypoint features take in the global context (paper §3.3).

    Attributes:
        prototype_tokens: Image-encoder token type the semantic prototype must be built from
            (``"key"``, ``"value"``, ...), or ``None`` for a fusion that uses no semantics.
        consumes_prior: Whether the fusion reads the prior at all (``none`` does not).
        feature_dim: C, the keypoint feature width (input and output).
        global_feature_dim: Cg, the width of the global features it consumes (0: none).
    """

    interface = "fusion"
    prototype_tokens: str | None = None
    consumes_prior: bool = True
    feature_dim: int
    global_feature_dim: int = 0

    @abstractmethod
    def forward(
        self,
        keypoint_xyz: Tensor,
        keypoint_features: Tensor,
        global_xyz: Tensor | None,
        global_features: Tensor | None,
    ) -> Tensor:
        """Return enhanced keypoint features ``(B, K, C)``."""

    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """8 keypoints and 64 prior points with random features."""
        keypoints, prior_points = 8, 64
        global_features = (
            torch.randn(batch_size, prior_points, self.global_feature_dim)
            if self.global_feature_dim
            else None
        )
        return (
            torch.randn(batch_size, keypoints, 3) * 0.1,
            torch.randn(batch_size, keypoints, self.feature_dim),
            torch.randn(batch_size, prior_points, 3) * 0.1,
            global_features,
        )


class PriorOutput(NamedTuple):
    """What a prior hands the fusion: canonical global points and their semantic features."""

    xyz: Tensor | None
    semantic: Tensor | None


class Prior(Component):
    """The global context: canonical points + features (paper §3.2-3.3, Table 2).

    Attributes:
        points: ``"instance"`` (stage-2 reconstruction), ``"mean_shape"`` (prototype c^k) or
            ``None`` (no prior).
        geometry: Whether the fusion encodes the prior points' geometry with PointNet++.
        semantic: Whether the prior carries semantic features c_sem.
        semantic_dim: Cs, width of the semantic features (0 when ``semantic`` is off).
    """

    interface = "prior"
    points: str | None = None
    geometry: bool = False
    semantic: bool = False
    semantic_dim: int = 0

    @abstractmethod
    def forward(self, observed_xyz: Tensor, category: Tensor) -> PriorOutput:
        """Return the prior for centred observed points ``(B, N, 3)`` of classes ``(B,)``."""

    def example_inputs(self, batch_size: int = 2) -> tuple[Any, ...]:
        """256 random centred points of class 0."""
        return (torch.randn(batch_size, 256, 3) * 0.1, torch.zeros(batch_size, dtype=torch.long))


GROUP_INTERFACES: dict[str, type] = {  # abstract interfaces, used with issubclass
    "gce.fusions": Fusion,
    "gce.priors": Prior,
}
"""Interface each model group's plugins must subclass (``gce.encoders`` admits either encoder)."""


def _shape(value: Any) -> Any:
    if isinstance(value, Tensor):
        return tuple(value.shape)
    if isinstance(value, tuple | list):
        return type(value)(_shape(item) for item in value)
    return None if value is None else type(value).__name__


def _fits(shape: tuple[int, ...], expected: tuple[int | None, ...]) -> bool:
    return len(shape) == len(expected) and all(
        want is None or got == want for got, want in zip(shape, expected, strict=True)
    )


def run_component(
    component: Component,
    role: str,
    expected: dict[str, tuple[int | None, ...]],
    *inputs: Any,
) -> Any:
    """Call a component and check its output shapes against the interface contract.

    A third-party plugin (built through the registry, so it carries ``gce_plugin_info``)
    whose ``forward`` raises or returns a wrong shape is reported as that plugin's
    :class:`~gce.errors.PluginError`, naming the expected and the returned shapes; the same
    fault in a built-in component is a bug in gce and raises ``RuntimeError``.

    Args:
        component: The component.
        role: What the network uses it as (``"point encoder"``, ``"fusion"``, ...).
        expected: Output name -> expected shape (None: any size on that axis). The name
            ``"output"`` is the returned tensor; other names are fields of a returned
            :class:`PriorOutput` (a ``None`` field is not checked).
        *inputs: The positional ``forward`` arguments.

    Returns:
        The component's output.
    """
    from gce.errors import PluginError, UserError

    info = getattr(component, "gce_plugin_info", None)
    third_party = info is not None and not info.builtin
    who = f"built-in {role} {type(component).__name__}"
    if info is not None and third_party:
        who = (
            f"{role} '{info.name}' from distribution '{info.distribution}' {info.version} "
            f"({info.target})"
        )
    try:
        output = component(*inputs)
    except UserError:
        raise
    except Exception as error:
        if not third_party:
            raise
        raise PluginError(
            f"{who} failed in forward on inputs of shapes {_shape(inputs)}: "
            f"{type(error).__name__}: {error}. The fault is in the plugin: run "
            "gce.testing.check_component on it, then upgrade or fix that distribution."
        ) from error
    for name, shape in expected.items():
        value = output if name == "output" else getattr(output, name, None)
        if name != "output" and value is None:
            continue
        if isinstance(value, Tensor) and _fits(tuple(value.shape), shape):
            continue
        wanted = tuple("*" if size is None else size for size in shape)
        message = (
            f"{who} returned {name} of shape {_shape(value)}, but the interface expects "
            f"{wanted} here (inputs {_shape(inputs)}); see gce.models.interfaces."
        )
        if third_party:
            raise PluginError(f"{message} The fault is in the plugin: upgrade or fix it.")
        raise RuntimeError(message)
    return output
