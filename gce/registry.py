"""The plugin registry: entry-point discovery for encoders, fusions, priors and datasets.

There is one door: gce's own built-ins are declared as entry points in gce's
``pyproject.toml``, in the same groups a third-party distribution uses. Nothing is registered
by an import side effect. An entry point names either

- a :class:`PluginSpec`, a torch-free declaration (the config dataclass, the ``module:Class``
  of the implementation, the widths and traits it declares): validating a recipe and listing
  plugins read it without importing the implementation, so ``gce config`` and ``gce plugins``
  answer without loading torch (``docs/plugins.md``); or
- a component class with a dataclass ``Config`` attribute, imported when the name is used or
  listed (slower: the class's module and its imports load).

Discovery follows pluggy / pytest conventions:

- ``GCE_PLUGINS_AUTOLOAD=0`` turns third-party discovery off; gce's built-ins stay, and a
  recipe's ``plugins: [distribution, ...]`` enables named distributions again.
- Two distributions claiming one name in a group both stay registered (``gce plugins`` lists
  both); only a recipe that uses the name must choose one with ``distribution:`` in the
  component node.
- A plugin declares the plugin-API versions it was built for (``plugin_api``, a version
  specifier such as ``">=1,<2"``); one built for another API is refused with the range it
  needs. :data:`PLUGIN_API_VERSION` is the API this gce provides.
- A plugin that fails to import is an error naming its distribution and the original exception.

Example:
    >>> from gce.registry import get_registry
    >>> registry = get_registry()
    >>> fusion = registry.build("gce.fusions", {"name": "gce_key"})  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import importlib
import os
from collections.abc import Callable, Iterable, Mapping
from importlib import metadata
from typing import Any

from packaging.specifiers import InvalidSpecifier, SpecifierSet

from gce.errors import PluginError, UserError

GROUPS: dict[str, str] = {
    "gce.encoders": "image and point feature extractors",
    "gce.fusions": "how keypoint features take in the global context",
    "gce.priors": "the global context: canonical points and features",
    "gce.datasets": "DataModules that read a dataset layout",
}
"""Entry-point groups gce discovers, with what a plugin in each provides."""

BUILTIN_DISTRIBUTION = "gce"
AUTOLOAD_ENV = "GCE_PLUGINS_AUTOLOAD"

PLUGIN_API_VERSION = "1.0"
"""The plugin API this gce provides: interfaces, widths, traits (``docs/plugins.md``).

The major number changes when a plugin written for the previous one could break (a contract
or a required declaration changes); the minor number when something is added."""

DISTRIBUTION_KEY = "distribution"
"""Key of a component node that chooses between distributions registering the same name."""

INTERFACE_WIDTHS: dict[str, tuple[str, ...]] = {
    "image_encoder": ("out_dim", "patch_size"),
    "point_encoder": ("out_dim", "in_features", "min_points"),
    "fusion": ("feature_dim", "global_feature_dim"),
    "prior": ("semantic_dim",),
    "datamodule": (),
}
"""The widths each interface exchanges with the rest of the network.

- image encoder: ``out_dim`` channels at stride ``patch_size``;
- point encoder: ``out_dim`` channels per point from ``in_features`` input channels, given at
  least ``min_points`` points (e.g. PointNet++'s first-level samples);
- fusion: keypoint features of width ``feature_dim`` (C), prior features of width
  ``global_feature_dim`` (0: none);
- prior: semantic features of width ``semantic_dim`` (0: none).
"""

TRAITS: tuple[str, ...] = (
    "prototype_tokens",
    "consumes_prior",
    "points",
    "geometry",
    "semantic",
    "token_types",
    "input_key",
    "pretrained",
    "synthetic",
)
"""Class-level facts a component may declare, read when a recipe is validated."""


@dataclasses.dataclass(frozen=True)
class Width:
    """A width a component declares, computed from its config.

    Args:
        keys: The config fields that set it (named in error messages as recipe keys).
        compute: ``config -> int``; None: the value of the single field ``keys[0]``, which
            gce fills in when the recipe leaves it ``null``.
    """

    keys: tuple[str, ...]
    compute: Callable[[Any], int | None] | None = None

    def value(self, config: Any) -> int | None:
        """The width for ``config`` (None: not set, to be filled in)."""
        if self.compute is not None:
            return self.compute(config)
        return getattr(config, self.keys[0])

    @property
    def fillable(self) -> bool:
        """Whether gce may fill the width in by setting the field ``keys[0]``."""
        return self.compute is None and len(self.keys) == 1


def _as_width(declared: Width | str) -> Width:
    return Width((declared,)) if isinstance(declared, str) else declared


@dataclasses.dataclass(frozen=True)
class PluginSpec:
    """A torch-free declaration of a component, for an entry point to name.

    Args:
        config: The component's config dataclass (its recipe parameters); must live in a
            module that imports no torch.
        implementation: ``"module:Class"`` of the component, imported only to build it.
        interface: ``"image_encoder"``, ``"point_encoder"``, ``"fusion"``, ``"prior"`` or
            ``"datamodule"``.
        plugin_api: Version specifier of the plugin APIs it was built for (``">=1,<2"``).
        widths: Width name (:data:`INTERFACE_WIDTHS`) -> the config field that sets it, or a
            :class:`Width`. A width left out is read from a config field of the same name
            when there is one, else from the built component.
        traits: Class-level facts (:data:`TRAITS`), e.g. ``{"prototype_tokens": "key"}``.
        description: One line for ``gce plugins``.
    """

    config: type
    implementation: str
    interface: str
    plugin_api: str | None = None
    widths: Mapping[str, Width | str] = dataclasses.field(default_factory=dict)
    traits: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        if self.interface not in INTERFACE_WIDTHS:
            raise ValueError(
                f"PluginSpec for {self.implementation}: interface must be one of "
                f"{sorted(INTERFACE_WIDTHS)}, got {self.interface!r}"
            )

    @classmethod
    def from_class(cls, target: type) -> PluginSpec:
        """The declaration of a component class (its ``Config``, widths and traits)."""
        doc = (target.__doc__ or "").strip()
        return cls(
            config=target.Config,  # type: ignore[attr-defined]
            implementation=f"{target.__module__}:{target.__qualname__}",
            interface=getattr(target, "interface", "datamodule"),
            plugin_api=getattr(target, "plugin_api", None),
            widths=dict(getattr(target, "widths", {}) or {}),
            traits={name: getattr(target, name) for name in TRAITS if hasattr(target, name)},
            description=doc.splitlines()[0] if doc else "",
        )

    def width(self, name: str) -> Width | None:
        """How ``name`` is set: declared, or the config field of that name, else None."""
        if name in self.widths:
            return _as_width(self.widths[name])
        if dataclasses.is_dataclass(self.config) and any(
            field.name == name for field in dataclasses.fields(self.config)
        ):
            return Width((name,))
        return None

    def trait(self, name: str, default: Any = None) -> Any:
        """A declared trait, or ``default``."""
        return self.traits.get(name, default)

    def load(self) -> type:
        """Import and return the implementation class."""
        module_name, _, attribute = self.implementation.partition(":")
        target: Any = importlib.import_module(module_name)
        for part in attribute.split("."):
            target = getattr(target, part)
        return target


@dataclasses.dataclass(frozen=True)
class PluginInfo:
    """Where a registered name comes from.

    Attributes:
        name: The registered name a recipe uses.
        group: The entry-point group.
        distribution: The distribution (package) that declares it.
        version: That distribution's version.
        target: The ``module:attribute`` the entry point points at.
    """

    name: str
    group: str
    distribution: str
    version: str
    target: str

    @property
    def builtin(self) -> bool:
        """Whether gce itself provides it."""
        return _normalise(self.distribution) == BUILTIN_DISTRIBUTION


@dataclasses.dataclass(frozen=True)
class _Entry:
    info: PluginInfo
    entry_point: metadata.EntryPoint


def _autoload_enabled() -> bool:
    return os.environ.get(AUTOLOAD_ENV, "1").strip().lower() not in {"0", "false", "no", "off"}


_installed: dict[str, list[tuple[metadata.EntryPoint, str, str]]] | None = None


def _installed_entries(group: str) -> list[tuple[metadata.EntryPoint, str, str]]:
    """The installed entry points of ``group`` with their distribution's name and version.

    All distributions are scanned once per process (until :func:`clear_cache`), and only
    those declaring an entry point in a gce group have their metadata read: reading every
    installed distribution's metadata costs a large share of ``gce config``'s time.
    """
    global _installed
    if _installed is None:
        _installed = {name: [] for name in GROUPS}
        seen: set[tuple[str, str, str, str]] = set()
        for dist in metadata.distributions():
            points = [ep for ep in dist.entry_points if ep.group in _installed]
            if not points:
                continue
            dist_name, version = dist.metadata["Name"], dist.version
            for entry_point in points:
                key = (
                    entry_point.group,
                    entry_point.name,
                    entry_point.value,
                    _normalise(dist_name),
                )
                if key in seen:  # one distribution visible twice on sys.path (editable installs)
                    continue
                seen.add(key)
                _installed[entry_point.group].append((entry_point, dist_name, version))
    return list(_installed[group])


def _normalise(distribution: str) -> str:
    return distribution.lower().replace("_", "-")


def nearest(name: str, candidates: Iterable[str]) -> str | None:
    """Return the candidate closest to ``name`` (difflib ratio >= 0.5), or None."""
    matches = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.5)
    return matches[0] if matches else None


def check_plugin_api(required: str | None, who: str) -> None:
    """Refuse a plugin whose declared plugin-API range excludes :data:`PLUGIN_API_VERSION`.

    Args:
        required: The plugin's ``plugin_api`` specifier (None: it declares none).
        who: The plugin, as error messages name it.

    Raises:
        PluginError: The range is missing, malformed or excludes this gce's API.
    """
    major = PLUGIN_API_VERSION.split(".")[0]
    if required is None:
        raise PluginError(
            f"{who} declares no plugin API version. Components declare the gce plugin API "
            f'they were built for, e.g. plugin_api = ">={major},<{int(major) + 1}" on the '
            f"class or its PluginSpec (this gce provides {PLUGIN_API_VERSION}); see "
            "docs/plugins.md."
        )
    try:
        allowed = SpecifierSet(required)
    except InvalidSpecifier as error:
        raise PluginError(
            f"{who} declares plugin_api = {required!r}, not a version range such as "
            f"'>={major},<{int(major) + 1}': {error}."
        ) from error
    if PLUGIN_API_VERSION not in allowed:
        raise PluginError(
            f"{who} was built for gce plugin API {required}; this gce provides plugin API "
            f"{PLUGIN_API_VERSION}. Install a release of the plugin built for API "
            f"{PLUGIN_API_VERSION}, or a gce whose plugin API lies in {required}."
        )


class Registry:
    """Names of components, discovered from entry points.

    Args:
        enabled_distributions: Third-party distributions to load even when
            ``GCE_PLUGINS_AUTOLOAD=0`` (a recipe's ``plugins:`` list).
        entries: Explicit ``(entry_point, distribution, version)`` triples to use instead of
            the installed ones (for tests of the registry itself).
        autoload: Override the ``GCE_PLUGINS_AUTOLOAD`` environment variable.
    """

    def __init__(
        self,
        enabled_distributions: Iterable[str] = (),
        entries: Iterable[tuple[metadata.EntryPoint, str, str]] | None = None,
        autoload: bool | None = None,
    ) -> None:
        self._enabled = {_normalise(name) for name in enabled_distributions}
        self._explicit = list(entries) if entries is not None else None
        self._autoload = _autoload_enabled() if autoload is None else autoload
        self._groups: dict[str, dict[str, list[_Entry]]] = {}
        self._specs: dict[tuple[str, str, str], PluginSpec] = {}
        self._loaded: dict[tuple[str, str, str], type] = {}

    def _admits(self, distribution: str) -> bool:
        normalised = _normalise(distribution)
        return normalised == BUILTIN_DISTRIBUTION or self._autoload or normalised in self._enabled

    def _group(self, group: str) -> dict[str, list[_Entry]]:
        if group not in GROUPS:
            suggestion = nearest(group, GROUPS)
            hint = f" Did you mean '{suggestion}'?" if suggestion else ""
            raise PluginError(
                f"unknown plugin group '{group}'.{hint} Groups: {', '.join(sorted(GROUPS))}."
            )
        if group in self._groups:
            return self._groups[group]
        if self._explicit is not None:
            raw = [entry for entry in self._explicit if entry[0].group == group]
        else:
            raw = _installed_entries(group)
        entries: dict[str, list[_Entry]] = {}
        for entry_point, distribution, version in raw:
            if not self._admits(distribution):
                continue
            info = PluginInfo(entry_point.name, group, distribution, version, entry_point.value)
            providers = entries.setdefault(entry_point.name, [])
            if any(_normalise(p.info.distribution) == _normalise(distribution) for p in providers):
                continue  # one distribution seen twice: keep the first
            providers.append(_Entry(info, entry_point))
        self._groups[group] = entries
        return entries

    def names(self, group: str) -> list[str]:
        """Return the sorted registered names of ``group``."""
        return sorted(self._group(group))

    def infos(self, group: str | None = None) -> list[PluginInfo]:
        """Return provenance of every registration (of one group, or of all groups).

        A name two distributions register appears once per distribution.
        """
        groups = [group] if group is not None else list(GROUPS)
        return [
            entry.info
            for g in groups
            for _, providers in sorted(self._group(g).items())
            for entry in providers
        ]

    def providers(self, group: str, name: str) -> list[PluginInfo]:
        """Every distribution registering ``name`` in ``group`` (empty when none)."""
        return [entry.info for entry in self._group(group).get(name, [])]

    def info(self, group: str, name: str, distribution: str | None = None) -> PluginInfo:
        """Return provenance of one registered name."""
        return self._entry(group, name, distribution).info

    def _entry(
        self, group: str, name: str, distribution: str | None = None, path: str = ""
    ) -> _Entry:
        entries = self._group(group)
        where = f"{path}: " if path else ""
        if name not in entries:
            suggestion = nearest(name, entries)
            hint = f" Did you mean '{suggestion}'?" if suggestion else ""
            available = ", ".join(sorted(entries)) or "(none installed)"
            raise PluginError(
                f"{where}unknown name '{name}' in group '{group}'.{hint} Available: "
                f"{available}. `gce plugins` lists every registered name with the distribution "
                "that provides it."
            )
        providers = entries[name]
        dists = ", ".join(f"'{p.info.distribution}' ({p.info.target})" for p in providers)
        if distribution is not None:
            chosen = [
                p for p in providers if _normalise(p.info.distribution) == _normalise(distribution)
            ]
            if not chosen:
                raise PluginError(
                    f"{where}'{name}' in group '{group}' is not registered by distribution "
                    f"'{distribution}'; it is registered by {dists}. Set "
                    f"'{DISTRIBUTION_KEY}:' to one of them, or remove the key."
                )
            return chosen[0]
        if len(providers) > 1:
            key = f"{path}.{DISTRIBUTION_KEY}" if path else DISTRIBUTION_KEY
            first = providers[0].info.distribution
            raise PluginError(
                f"{where}the name '{name}' in group '{group}' is registered by "
                f"{len(providers)} distributions: {dists}. Choose one in the component node "
                f"with '{key}', e.g. {{name: {name}, {DISTRIBUTION_KEY}: {first}}}, or "
                "uninstall the one you do not want."
            )
        return providers[0]

    def spec(
        self, group: str, name: str, distribution: str | None = None, path: str = ""
    ) -> PluginSpec:
        """Return the declaration of ``name`` without importing its implementation.

        An entry point naming a :class:`PluginSpec` is read as is (no torch); one naming a
        class imports the class. A third-party plugin's plugin-API range is checked here.

        Raises:
            PluginError: The name is unknown or ambiguous, its module fails to import, it
                is neither a spec nor a component class, or it was built for another API.
        """
        entry = self._entry(group, name, distribution, path)
        info = entry.info
        key = (group, name, _normalise(info.distribution))
        if key in self._specs:
            return self._specs[key]
        target = self._load_entry_point(entry)
        if isinstance(target, PluginSpec):
            spec = target
        elif isinstance(target, type) and dataclasses.is_dataclass(getattr(target, "Config", None)):
            spec = PluginSpec.from_class(target)
            self._loaded[key] = target
        else:
            raise PluginError(
                f"plugin '{name}' (group '{group}') from '{info.distribution}' points at "
                f"'{info.target}', which is neither a gce.registry.PluginSpec nor a component "
                "class with a dataclass `Config` attribute (see docs/plugins.md)."
            )
        if not dataclasses.is_dataclass(spec.config):
            raise PluginError(
                f"plugin '{name}' (group '{group}') from '{info.distribution}': its config "
                f"{spec.config!r} is not a dataclass."
            )
        if not info.builtin:
            check_plugin_api(
                spec.plugin_api,
                f"plugin '{name}' (group '{group}') from distribution '{info.distribution}' "
                f"{info.version}",
            )
        self._specs[key] = spec
        return spec

    def _load_entry_point(self, entry: _Entry) -> Any:
        info = entry.info
        try:
            return entry.entry_point.load()
        except Exception as error:
            raise PluginError(
                f"plugin '{info.name}' (group '{info.group}') from distribution "
                f"'{info.distribution}' {info.version} failed to import '{info.target}': "
                f"{type(error).__name__}: {error}. Fix or reinstall that distribution, or "
                "uninstall it."
            ) from error

    def get(self, group: str, name: str, distribution: str | None = None) -> type[Any]:
        """Import and return the class registered as ``name`` in ``group``.

        Raises:
            PluginError: The name is unknown or ambiguous, its module fails to import, or its
                implementation does not match its declaration.
        """
        spec = self.spec(group, name, distribution)
        info = self._entry(group, name, distribution).info
        key = (group, name, _normalise(info.distribution))
        if key in self._loaded:
            return self._loaded[key]
        try:
            target = spec.load()
        except Exception as error:
            raise PluginError(
                f"plugin '{name}' (group '{group}') from distribution '{info.distribution}' "
                f"{info.version} failed to import its implementation '{spec.implementation}': "
                f"{type(error).__name__}: {error}. Fix or reinstall that distribution, or "
                "uninstall it."
            ) from error
        if not isinstance(target, type) or getattr(target, "Config", None) is not spec.config:
            raise PluginError(
                f"plugin '{name}' (group '{group}') from '{info.distribution}': its "
                f"implementation '{spec.implementation}' is not a class whose `Config` is the "
                f"declared config {spec.config.__module__}.{spec.config.__qualname__}."
            )
        self._loaded[key] = target
        return target

    def instantiate(
        self, group: str, name: str, config: Any, distribution: str | None = None
    ) -> Any:
        """Build the component ``name`` of ``group`` from its validated ``config``.

        A third-party plugin whose constructor raises (anything but a
        :class:`~gce.errors.UserError`, which already says what to fix) is reported as a
        :class:`PluginError` naming the plugin and its distribution; a built-in component's
        failure is a bug in gce and propagates unchanged. The built component carries its
        provenance as ``gce_plugin_info`` (a :class:`PluginInfo`), so the network can name
        the plugin when its ``forward`` breaks the contract.

        Raises:
            PluginError: The name is unknown, its module fails to import, or a third-party
                constructor raised.
        """
        target = self.get(group, name, distribution)
        info = self._entry(group, name, distribution).info
        try:
            component = target(config)
        except Exception as error:
            if info.builtin or isinstance(error, UserError):
                raise
            raise PluginError(
                f"plugin '{name}' (group '{group}') from distribution '{info.distribution}' "
                f"{info.version} failed while building ({info.target}): "
                f"{type(error).__name__}: {error}. Its recipe parameters validated, so the fault "
                "is in the plugin or its environment: upgrade or reinstall that distribution, "
                "or choose another component in the recipe (`gce plugins` lists them)."
            ) from error
        with contextlib.suppress(AttributeError):  # __slots__ or a read-only attribute
            component.gce_plugin_info = info
        return component

    def validate(self, group: str, node: Mapping[str, Any], path: str = "") -> Any:
        """Validate a component node ``{name: ..., **params}`` and return its config instance.

        Args:
            group: Entry-point group the name is looked up in.
            node: The recipe node (``distribution:`` chooses between providers of the name).
            path: Dotted key path of the node, for error messages.

        Raises:
            RecipeError: A parameter is unknown, missing or has the wrong type.
            PluginError: The name is unknown, ambiguous or fails to import.
        """
        from gce.config.schema import validate_dataclass

        params = dict(node)
        name = params.pop("name", None)
        distribution = params.pop(DISTRIBUTION_KEY, None)
        if not isinstance(name, str):
            raise PluginError(f"{path or 'component'}: a component node needs a string 'name'.")
        spec = self.spec(group, name, distribution, path)
        return validate_dataclass(spec.config, params, path=path)

    def build(self, group: str, node: Mapping[str, Any], path: str = "") -> Any:
        """Validate a component node and instantiate it."""
        config = self.validate(group, node, path=path)
        return self.instantiate(group, str(node.get("name")), config, node.get(DISTRIBUTION_KEY))


def declared_widths(spec: PluginSpec, config: Any) -> dict[str, int | None]:
    """The widths a component of ``spec`` built from ``config`` declares (None: unset)."""
    found: dict[str, int | None] = {}
    for name in INTERFACE_WIDTHS[spec.interface]:
        width = spec.width(name)
        if width is not None:
            found[name] = width.value(config)
    return found


def component_node(name: str, config: Any, distribution: str | None = None) -> dict[str, Any]:
    """Return the recipe node ``{name, **fields}`` that rebuilds a component's config."""
    chosen = {DISTRIBUTION_KEY: distribution} if distribution is not None else {}
    return {"name": name, **chosen, **dataclasses.asdict(config)}


_default: dict[frozenset[str], Registry] = {}


def get_registry(enabled_distributions: Iterable[str] = ()) -> Registry:
    """Return the process-wide registry for the given enabled distributions (cached)."""
    key = frozenset(_normalise(name) for name in enabled_distributions)
    if key not in _default:
        _default[key] = Registry(key)
    return _default[key]


def clear_cache() -> None:
    """Forget cached registries and the entry-point scan.

    Call it after installing a plugin in the same process (or in tests).
    """
    global _installed
    _default.clear()
    _installed = None
