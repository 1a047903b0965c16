"""The plugin registry: entry-point discovery for encoders, fusions, priors and datasets.

There is one door: gce's own built-ins are declared as entry points in gce's
``pyproject.toml``, in the same groups a third-party distribution uses. Nothing is registered
by an import side effect, and a component's module is imported only when it is named (in a
recipe or on the command line) or listed (``gce plugins``).

Discovery follows pluggy / pytest conventions:

- ``GCE_PLUGINS_AUTOLOAD=0`` turns third-party discovery off; gce's built-ins stay, and a
  recipe's ``plugins: [distribution, ...]`` enables named distributions again.
- Two distributions claiming one name in a group is an error naming both.
- A plugin that fails to import is an error naming its distribution and the original exception.

Example:
    >>> from gce.registry import get_registry
    >>> registry = get_registry()
    >>> fusion = registry.build("gce.fusions", {"name": "gce_key"})  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import difflib
import os
from collections.abc import Iterable, Mapping
from importlib import metadata
from typing import Any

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


@dataclasses.dataclass(frozen=True)
class _Entry:
    info: PluginInfo
    entry_point: metadata.EntryPoint


def _autoload_enabled() -> bool:
    return os.environ.get(AUTOLOAD_ENV, "1").strip().lower() not in {"0", "false", "no", "off"}


def _installed_entries(group: str) -> list[tuple[metadata.EntryPoint, str, str]]:
    found = []
    seen: set[tuple[str, str, str]] = set()
    for entry_point in metadata.entry_points(group=group):
        dist = entry_point.dist
        dist_name = dist.metadata["Name"] if dist is not None else "<unknown>"
        version = dist.version if dist is not None else "?"
        key = (entry_point.name, entry_point.value, dist_name)
        if key in seen:  # one distribution visible twice on sys.path (editable installs)
            continue
        seen.add(key)
        found.append((entry_point, dist_name, version))
    return found


def _normalise(distribution: str) -> str:
    return distribution.lower().replace("_", "-")


def nearest(name: str, candidates: Iterable[str]) -> str | None:
    """Return the candidate closest to ``name`` (difflib ratio >= 0.5), or None."""
    matches = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.5)
    return matches[0] if matches else None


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
        self._groups: dict[str, dict[str, _Entry]] = {}
        self._loaded: dict[tuple[str, str], type] = {}

    def _admits(self, distribution: str) -> bool:
        normalised = _normalise(distribution)
        return normalised == BUILTIN_DISTRIBUTION or self._autoload or normalised in self._enabled

    def _group(self, group: str) -> dict[str, _Entry]:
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
        entries: dict[str, _Entry] = {}
        for entry_point, distribution, version in raw:
            if not self._admits(distribution):
                continue
            info = PluginInfo(entry_point.name, group, distribution, version, entry_point.value)
            previous = entries.get(entry_point.name)
            if previous is not None and previous.info.distribution != distribution:
                raise PluginError(
                    f"the name '{entry_point.name}' in group '{group}' is claimed by two "
                    f"distributions: '{previous.info.distribution}' ({previous.info.target}) "
                    f"and '{distribution}' ({entry_point.value}). Uninstall one of them, or "
                    f"set {AUTOLOAD_ENV}=0 and list the one you want under 'plugins:' in the "
                    "recipe."
                )
            entries[entry_point.name] = _Entry(info, entry_point)
        self._groups[group] = entries
        return entries

    def names(self, group: str) -> list[str]:
        """Return the sorted registered names of ``group``."""
        return sorted(self._group(group))

    def infos(self, group: str | None = None) -> list[PluginInfo]:
        """Return provenance of every registered name (of one group, or of all groups)."""
        groups = [group] if group is not None else list(GROUPS)
        return [entry.info for g in groups for _, entry in sorted(self._group(g).items())]

    def info(self, group: str, name: str) -> PluginInfo:
        """Return provenance of one registered name."""
        return self._entry(group, name).info

    def _entry(self, group: str, name: str) -> _Entry:
        entries = self._group(group)
        if name in entries:
            return entries[name]
        suggestion = nearest(name, entries)
        hint = f" Did you mean '{suggestion}'?" if suggestion else ""
        available = ", ".join(sorted(entries)) or "(none installed)"
        raise PluginError(
            f"unknown name '{name}' in group '{group}'.{hint} Available: {available}. "
            "`gce plugins` lists every registered name with the distribution that provides it."
        )

    def get(self, group: str, name: str) -> type[Any]:
        """Import and return the class registered as ``name`` in ``group``.

        Raises:
            PluginError: The name is unknown, or its module fails to import.
        """
        key = (group, name)
        if key in self._loaded:
            return self._loaded[key]
        entry = self._entry(group, name)
        try:
            target = entry.entry_point.load()
        except Exception as error:
            raise PluginError(
                f"plugin '{name}' (group '{group}') from distribution "
                f"'{entry.info.distribution}' {entry.info.version} failed to import "
                f"'{entry.info.target}': {type(error).__name__}: {error}. Fix or reinstall that "
                "distribution, or uninstall it."
            ) from error
        config_type = getattr(target, "Config", None)
        if not (isinstance(target, type) and dataclasses.is_dataclass(config_type)):
            raise PluginError(
                f"plugin '{name}' (group '{group}') from '{entry.info.distribution}' points at "
                f"'{entry.info.target}', which is not a component class with a dataclass "
                "`Config` attribute (see gce.models.interfaces)."
            )
        self._loaded[key] = target
        return target

    def instantiate(self, group: str, name: str, config: Any) -> Any:
        """Build the component ``name`` of ``group`` from its validated ``config``.

        A third-party plugin whose constructor raises (anything but a
        :class:`~gce.errors.UserError`, which already says what to fix) is reported as a
        :class:`PluginError` naming the plugin and its distribution; a built-in component's
        failure is a bug in gce and propagates unchanged.

        Raises:
            PluginError: The name is unknown, its module fails to import, or a third-party
                constructor raised.
        """
        target = self.get(group, name)
        info = self._entry(group, name).info
        try:
            return target(config)
        except Exception as error:
            if info.distribution == BUILTIN_DISTRIBUTION or isinstance(error, UserError):
                raise
            raise PluginError(
                f"plugin '{name}' (group '{group}') from distribution '{info.distribution}' "
                f"{info.version} failed while building ({info.target}): "
                f"{type(error).__name__}: {error}. Its recipe parameters validated, so the fault "
                "is in the plugin or its environment: upgrade or reinstall that distribution, "
                "or choose another component in the recipe (`gce plugins` lists them)."
            ) from error

    def validate(self, group: str, node: Mapping[str, Any], path: str = "") -> Any:
        """Validate a component node ``{name: ..., **params}`` and return its config instance.

        Args:
            group: Entry-point group the name is looked up in.
            node: The recipe node.
            path: Dotted key path of the node, for error messages.

        Raises:
            RecipeError: A parameter is unknown, missing or has the wrong type.
            PluginError: The name is unknown or fails to import.
        """
        from gce.config.schema import validate_dataclass

        params = dict(node)
        name = params.pop("name", None)
        if not isinstance(name, str):
            raise PluginError(f"{path or 'component'}: a component node needs a string 'name'.")
        cls = self.get(group, name)
        return validate_dataclass(cls.Config, params, path=path)

    def build(self, group: str, node: Mapping[str, Any], path: str = "") -> Any:
        """Validate a component node and instantiate it."""
        cls = self.get(group, str(node.get("name")))
        config = self.validate(group, node, path=path)
        return cls(config)


def component_node(name: str, config: Any) -> dict[str, Any]:
    """Return the recipe node ``{name, **fields}`` that rebuilds a component's config."""
    return {"name": name, **dataclasses.asdict(config)}


_default: dict[frozenset[str], Registry] = {}


def get_registry(enabled_distributions: Iterable[str] = ()) -> Registry:
    """Return the process-wide registry for the given enabled distributions (cached)."""
    key = frozenset(_normalise(name) for name in enabled_distributions)
    if key not in _default:
        _default[key] = Registry(key)
    return _default[key]


def clear_cache() -> None:
    """Forget cached registries (after installing a plugin in the same process, or in tests)."""
    _default.clear()
