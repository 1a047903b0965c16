"""Contract checks every encoder, fusion and prior plugin must pass (built-in or third-party).

A plugin author calls these from their own test suite, as timm's and scikit-learn's
registry-wide checks are used::

    from gce.testing import check_component
    from my_plugin import MyFusion

    def test_contract():
        check_component(MyFusion, MyFusion.Config(feature_dim=32), name="my_fusion")

:func:`check_component` verifies, on CPU:

1. the output shapes and dtypes of the interface contract (:mod:`gce.models.interfaces`),
   for every token type an image encoder declares;
2. forward + backward: outputs are finite and every trainable parameter that the outputs
   depend on receives a finite gradient;
3. state-dict round trip: a second instance built from the same config and loaded with the
   first one's state dict gives identical outputs;
4. config round trip: the config written as a recipe node, dumped to YAML, read back and
   validated against ``Config`` equals the original, and the component rebuilt from it gives
   identical outputs for identical weights;
5. the declaration: a third-party component states the plugin API it was built for
   (``plugin_api``) and this gce provides it; every width its declaration names
   (:data:`gce.registry.INTERFACE_WIDTHS`, from its ``PluginSpec`` or its config fields)
   equals the built component's attribute, so gce can check a recipe's widths before it
   builds anything;
6. when ``name`` is given, the registry resolves that name in the component's group to the
   same class, through the declaration the entry point names (``distribution`` picks one
   when two distributions register the name).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from typing import Any

import torch
import yaml
from torch import Tensor, nn

from gce import registry as _registry
from gce.config.schema import validate_dataclass
from gce.errors import PluginError
from gce.models.interfaces import Component, Fusion, ImageEncoder, PointEncoder, Prior, PriorOutput
from gce.registry import PluginSpec, check_plugin_api, declared_widths

_GROUP_OF: dict[type, str] = {  # abstract interfaces, used with issubclass
    ImageEncoder: "gce.encoders",
    PointEncoder: "gce.encoders",
    Fusion: "gce.fusions",
    Prior: "gce.priors",
}


class ContractError(AssertionError):
    """A component breaks the interface contract of its plugin group."""


def _interface(component: Component) -> type[Component]:
    for interface in _GROUP_OF:
        if isinstance(component, interface):
            return interface
    raise ContractError(
        f"{type(component).__name__} does not subclass any gce interface "
        f"({', '.join(i.__name__ for i in _GROUP_OF)}) from gce.models.interfaces"
    )


def _tensors(value: Any) -> list[Tensor]:
    if isinstance(value, Tensor):
        return [value]
    if isinstance(value, tuple | list):
        return [t for item in value for t in _tensors(item)]
    return []


def _expect(condition: bool, message: str) -> None:
    if not condition:
        raise ContractError(message)


def _check_shapes(component: Component, inputs: tuple[Any, ...], output: Any) -> None:
    name = type(component).__name__
    if isinstance(component, ImageEncoder):
        images = inputs[0]
        batch, _, height, width = images.shape
        patch = component.patch_size
        expected: tuple[Any, ...] = (batch, component.out_dim, height // patch, width // patch)
        _expect(
            isinstance(output, Tensor) and tuple(output.shape) == expected,
            f"{name}: image encoder output must be {expected}, got "
            f"{getattr(output, 'shape', type(output))}",
        )
    elif isinstance(component, PointEncoder):
        batch, points, _ = inputs[0].shape
        expected = (batch, points, component.out_dim)
        _expect(
            isinstance(output, Tensor) and tuple(output.shape) == expected,
            f"{name}: point encoder output must be {expected}, got "
            f"{getattr(output, 'shape', type(output))}",
        )
    elif isinstance(component, Fusion):
        expected = tuple(inputs[1].shape)
        _expect(
            isinstance(output, Tensor) and tuple(output.shape) == expected,
            f"{name}: fusion output must keep the keypoint feature shape {expected}, got "
            f"{getattr(output, 'shape', type(output))}",
        )
    elif isinstance(component, Prior):
        _expect(isinstance(output, PriorOutput), f"{name}: a prior must return PriorOutput")
        batch = inputs[0].shape[0]
        if component.points is None:
            _expect(output.xyz is None, f"{name}: points=None but the prior returned points")
        else:
            _expect(
                output.xyz is not None
                and output.xyz.shape[0] == batch
                and output.xyz.ndim == 3
                and output.xyz.shape[-1] == 3,
                f"{name}: prior points must be (B, I, 3)",
            )
        if component.semantic:
            _expect(
                output.semantic is not None
                and tuple(output.semantic.shape[::2]) == (batch, component.semantic_dim),
                f"{name}: semantic features must be (B, I, {component.semantic_dim})",
            )
        else:
            _expect(output.semantic is None, f"{name}: semantic=False but features returned")
    for tensor in _tensors(output):
        _expect(tensor.is_floating_point(), f"{name}: outputs must be floating point")
        _expect(bool(torch.isfinite(tensor).all()), f"{name}: outputs must be finite")


def _forwards(component: Component) -> list[Callable[[tuple[Any, ...]], Any]]:
    if isinstance(component, ImageEncoder):
        encoder = component

        def forward_as(token: str) -> Callable[[tuple[Any, ...]], Any]:
            return lambda inputs: encoder(*inputs, token_type=token)

        return [forward_as(token) for token in encoder.token_types]
    return [lambda inputs: component(*inputs)]


def _outputs(component: Component, inputs: tuple[Any, ...]) -> list[list[Tensor]]:
    with torch.no_grad():
        return [_tensors(forward(inputs)) for forward in _forwards(component)]


def _assert_same(a: list[list[Tensor]], b: list[list[Tensor]], what: str, atol: float) -> None:
    for out_a, out_b in zip(a, b, strict=True):
        for x, y in zip(out_a, out_b, strict=True):
            _expect(
                x.shape == y.shape and torch.allclose(x, y, atol=atol, rtol=0),
                f"{what}: outputs differ (max abs diff "
                f"{(x - y).abs().max().item() if x.shape == y.shape else 'shape mismatch'})",
            )


def _check_backward(component: Component, inputs: tuple[Any, ...]) -> None:
    name = type(component).__name__
    trainable = [(n, p) for n, p in component.named_parameters() if p.requires_grad]
    component.train()
    component.zero_grad(set_to_none=True)
    for forward in _forwards(component):
        loss = sum((t.float().square().mean() for t in _tensors(forward(inputs))), torch.zeros(()))
        if loss.requires_grad:
            loss.backward()
    component.eval()
    if not trainable:
        return
    with_grad = [(n, p.grad) for n, p in trainable if p.grad is not None]
    _expect(bool(with_grad), f"{name}: no trainable parameter received a gradient")
    for param_name, grad in with_grad:
        _expect(bool(torch.isfinite(grad).all()), f"{name}: non-finite gradient in {param_name}")


def _roundtrip_config(config: Any) -> Any:
    node = yaml.safe_load(yaml.safe_dump(_yaml_ready(dataclasses.asdict(config))))
    return validate_dataclass(type(config), node, source=f"{type(config).__name__} round trip")


def _yaml_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _yaml_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_yaml_ready(v) for v in value]
    return value


def check_component(
    component: type[Component] | Component,
    config: Any = None,
    *,
    name: str | None = None,
    distribution: str | None = None,
    batch_size: int = 2,
    atol: float = 1e-5,
    seed: int = 0,
) -> None:
    """Run every contract check on a component class or instance.

    Args:
        component: The component class (built from ``config``) or an instance.
        config: Config instance for a class; default ``cls.Config()``.
        name: Registered name to check against the entry-point registry.
        distribution: The distribution registering ``name``, when two do.
        batch_size: Batch size of the example inputs.
        atol: Tolerance of the round-trip output comparisons.
        seed: Seed for weights and example inputs.

    Raises:
        ContractError: Naming the first check that fails.
    """
    torch.manual_seed(seed)
    if isinstance(component, type):
        cls = component
        instance = cls(config if config is not None else cls.Config())
    else:
        cls, instance = type(component), component
    interface = _interface(instance)
    _expect(dataclasses.is_dataclass(cls.Config), f"{cls.__name__}.Config must be a dataclass")
    _expect(
        isinstance(instance.config, cls.Config),
        f"{cls.__name__} must keep its config as self.config",
    )
    instance.eval()
    inputs = instance.example_inputs(batch_size)
    for forward in _forwards(instance):
        with torch.no_grad():
            _check_shapes(instance, inputs, forward(inputs))
    reference = _outputs(instance, inputs)
    weights = copy.deepcopy(instance.state_dict())
    _check_backward(instance, inputs)
    instance.load_state_dict(weights)  # undo train-mode side effects (BatchNorm statistics)
    after_backward = _outputs(instance, inputs)
    _assert_same(reference, after_backward, f"{cls.__name__} forward is not deterministic", atol)

    twin = cls(copy.deepcopy(instance.config)).eval()
    twin.load_state_dict(instance.state_dict())
    _assert_same(reference, _outputs(twin, inputs), f"{cls.__name__} state-dict round trip", atol)

    restored = _roundtrip_config(instance.config)
    _expect(
        restored == instance.config,
        f"{cls.__name__} config round trip changed the config: {instance.config} -> {restored}",
    )
    rebuilt = cls(restored).eval()
    rebuilt.load_state_dict(instance.state_dict())
    _assert_same(reference, _outputs(rebuilt, inputs), f"{cls.__name__} config round trip", atol)

    spec = PluginSpec.from_class(cls)
    if name is not None:
        group = _GROUP_OF[interface]
        registry = _registry.get_registry()  # looked up now: tests may swap it
        try:
            spec = registry.spec(group, name, distribution)
            registered = registry.get(group, name, distribution)
        except PluginError as error:
            raise ContractError(f"'{name}' in {group}: {error}") from error
        _expect(
            registered is cls,
            f"'{name}' in {group} resolves to {registered.__module__}.{registered.__qualname__}, "
            f"not {cls.__module__}.{cls.__qualname__}",
        )
    _check_declaration(cls, instance, spec)


def _check_declaration(cls: type, instance: Component, spec: PluginSpec) -> None:
    if not cls.__module__.startswith("gce."):
        try:
            check_plugin_api(spec.plugin_api, cls.__qualname__)
        except PluginError as error:
            raise ContractError(str(error)) from error
    _expect(
        spec.interface == instance.interface,
        f"{cls.__name__}: declared as a {spec.interface} but implements {instance.interface}",
    )
    for width, value in declared_widths(spec, instance.config).items():
        actual = getattr(instance, width, None)
        _expect(
            value is None or value == actual,
            f"{cls.__name__}: its declaration gives {width}={value} for this config, but the "
            f"built component has {width}={actual}; declare the width as the config field "
            "that sets it, or a gce.registry.Width computing it (docs/plugins.md)",
        )


def check_image_encoder(
    component: type[ImageEncoder] | ImageEncoder, config: Any = None, **kwargs: Any
) -> None:
    """:func:`check_component` for an image encoder (every declared token type)."""
    _expect(_is(component, ImageEncoder), "not an ImageEncoder")
    check_component(component, config, **kwargs)


def check_point_encoder(
    component: type[PointEncoder] | PointEncoder, config: Any = None, **kwargs: Any
) -> None:
    """:func:`check_component` for a point encoder."""
    _expect(_is(component, PointEncoder), "not a PointEncoder")
    check_component(component, config, **kwargs)


def check_fusion(component: type[Fusion] | Fusion, config: Any = None, **kwargs: Any) -> None:
    """:func:`check_component` for a fusion."""
    _expect(_is(component, Fusion), "not a Fusion")
    check_component(component, config, **kwargs)


def check_prior(component: type[Prior] | Prior, config: Any = None, **kwargs: Any) -> None:
    """:func:`check_component` for a prior."""
    _expect(_is(component, Prior), "not a Prior")
    check_component(component, config, **kwargs)


def _is(component: type[nn.Module] | nn.Module, interface: type) -> bool:
    cls = component if isinstance(component, type) else type(component)
    return issubclass(cls, interface)
