"""Load, compose, override, resolve and validate recipes (OmegaConf + dataclass schemas).

``gce <verb> RECIPE [key=value ...]``:

1. **Compose**: the YAML file is loaded; ``extends:`` (a path or a list, relative to the file)
   names base recipes merged first, in order, later keys winning; the file itself wins last.
2. **Override**: Hydra-style dotted ``key=value`` arguments are merged on top (values parse as
   YAML: ``pose.epochs=3``, ``trainer.devices=[0,1]``, ``tracking.wandb=true``); an argument
   that names a YAML file (``recipes/tiny.yaml``) is a preset, composed like ``extends:`` and
   merged at its place among the overrides: ``gce fit recipes/synthcat.yaml recipes/tiny.yaml
   pose.epochs=2``.
3. **Resolve**: ``${...}`` and ``${oc.env:VAR,default}`` interpolations are resolved.
4. **Validate**, in two phases: (1) the skeleton (:class:`gce.config.recipe_schema.Recipe`) and the
   ``plugins:`` list; (2) each component node against the ``Config`` dataclass of the plugin
   its ``name`` selects. Every problem is reported at once with its key path, the file it came
   from and the nearest valid key. Nothing runs before validation passes.

Example:
    >>> from gce.config.recipe import load_recipe
    >>> loaded = load_recipe("recipes/synthcat.yaml", ["pose.epochs=2"])  # doctest: +SKIP
    >>> loaded.recipe.pose.epochs  # doctest: +SKIP
    2
"""

from __future__ import annotations

import codecs
import dataclasses
import io
from collections.abc import Iterable, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any, cast

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from gce.config.recipe_schema import Recipe
from gce.config.schema import ValidationContext, validate_dataclass
from gce.config.wiring import wire_pose
from gce.errors import RecipeError
from gce.registry import DISTRIBUTION_KEY, Registry, component_node, get_registry

COMMAND_LINE = "command line"


@dataclasses.dataclass(frozen=True)
class ComponentSpec:
    """A validated component node: which plugin, and its typed config.

    Attributes:
        group: Entry-point group.
        name: Registered name.
        config: Instance of the plugin's ``Config`` dataclass.
        distribution: The distribution chosen with ``distribution:`` in the node, when two
            register the name (None: the only one).
    """

    group: str
    name: str
    config: Any
    distribution: str | None = None

    def node(self) -> dict[str, Any]:
        """Return the plain recipe node that selects this component."""
        return component_node(self.name, self.config, self.distribution)

    def build_class(self, registry: Registry | None = None) -> type:
        """The component's class."""
        return (registry or get_registry()).get(self.group, self.name, self.distribution)

    def build(self, registry: Registry | None = None, config: Any = None) -> Any:
        """Instantiate the component (from ``config`` instead of its own, when given)."""
        return (registry or get_registry()).instantiate(
            self.group, self.name, self.config if config is None else config, self.distribution
        )


@dataclasses.dataclass
class LoadedRecipe:
    """A recipe after composition, overrides, resolution and validation.

    Attributes:
        source: The recipe file.
        overrides: The command-line overrides applied.
        data: The fully resolved plain data (what ``--print-config`` prints).
        recipe: The validated, typed recipe.
        registry: The plugin registry the recipe was validated with.
    """

    source: Path
    overrides: list[str]
    data: dict[str, Any]
    recipe: Recipe
    registry: Registry

    def to_yaml(self) -> str:
        """Return the resolved recipe as YAML."""
        return to_yaml(self.data)

    def save(self, directory: str | Path) -> Path:
        """Write the resolved recipe (with plugin versions) to ``directory/recipe.yaml``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        target = directory / "recipe.yaml"
        header = (
            f"# resolved from {self.source}"
            + (f" with overrides: {' '.join(self.overrides)}" if self.overrides else "")
            + "\n"
            + "".join(f"# plugin {line}\n" for line in plugin_versions(self.recipe, self.registry))
        )
        target.write_text(header + self.to_yaml())
        return target


def to_yaml(data: Mapping[str, Any]) -> str:
    """Dump plain data as block-style YAML with keys in recipe order."""
    return yaml.safe_dump(_plain(data), sort_keys=False, default_flow_style=False)


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def read_recipe_text(path: Path) -> str:
    """Return a recipe file's text, refusing binary files and text that is not UTF-8.

    A UTF-8 byte-order mark is accepted (some Windows editors write one).

    Raises:
        RecipeError: The file cannot be read, is binary, or is UTF-16 / another encoding.
    """
    try:
        data = path.read_bytes()
    except OSError as error:
        raise RecipeError(
            f"{path}: cannot read the recipe ({error.strerror or error}). Check the path and "
            "its permissions."
        ) from error
    odd, even = data[1::2].count(0), data[::2].count(0)  # UTF-16 of ASCII: NULs on one side
    utf16 = data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) or (
        len(data) >= 4 and min(odd, even) == 0 and max(odd, even) > len(data) // 4
    )
    if utf16:
        raise RecipeError(
            f"{path}: the recipe is UTF-16 text; gce reads recipes as UTF-8. Save it as UTF-8 "
            f"(in the editor's encoding menu, or `iconv -f UTF-16 -t UTF-8 {path.name} > "
            f"{path.stem}-utf8.yaml`)."
        )
    if b"\x00" in data:
        raise RecipeError(
            f"{path}: not a text file (it holds NUL bytes), so not a YAML recipe. Pass a recipe "
            "such as recipes/synthcat.yaml."
        )
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        line = data[: error.start].count(b"\n") + 1
        raise RecipeError(
            f"{path}: line {line} is not UTF-8 text (byte 0x{data[error.start]:02x} at offset "
            f"{error.start}); gce reads recipes as UTF-8. Save the file as UTF-8, or pass a YAML "
            "recipe if this is some other file."
        ) from error


def _read_yaml(path: Path, included_from: Path | None) -> DictConfig:
    if not path.is_file():
        where = f" (named in 'extends:' of {included_from})" if included_from else ""
        raise RecipeError(
            f"recipe file {path} not found{where}. Recipes ship in the repository's recipes/ "
            "folder; `extends:` paths are relative to the file that names them."
        )
    text = read_recipe_text(path)
    try:
        loaded = OmegaConf.load(io.StringIO(text))
    except (yaml.YAMLError, OmegaConfBaseException) as error:
        raise RecipeError(
            f"{path}: not valid YAML: {error}. Fix the line it names (recipes/*.yaml are "
            "commented examples)."
        ) from error
    if not isinstance(loaded, DictConfig):
        raise RecipeError(f"{path}: a recipe must be a mapping of sections, got a list.")
    return loaded


def _record_origins(node: Any, prefix: str, source: str, origins: dict[str, str]) -> None:
    if isinstance(node, DictConfig):
        for key in node:
            name = str(key)
            path = f"{prefix}.{name}" if prefix else name
            origins[path] = source
            _record_origins(node._get_node(key), path, source, origins)
    elif isinstance(node, ListConfig):
        origins[prefix] = source


def compose(path: str | Path, _stack: tuple[Path, ...] = ()) -> tuple[DictConfig, dict[str, str]]:
    """Load a recipe file and merge its ``extends:`` bases (later keys win).

    Args:
        path: The recipe file.

    Returns:
        The merged (unresolved) config and the origin file of every key path.

    Raises:
        RecipeError: A file is missing or invalid, or ``extends`` forms a cycle.
    """
    path = Path(path).resolve()
    if path in _stack:
        cycle = " -> ".join(str(p) for p in (*_stack, path))
        raise RecipeError(f"'extends:' forms a cycle: {cycle}")
    config = _read_yaml(path, _stack[-1] if _stack else None)
    bases = config.pop("extends", None)
    if bases is None:
        bases = []
    elif isinstance(bases, str):
        bases = [bases]
    elif not isinstance(bases, ListConfig) or not all(isinstance(b, str) for b in bases):
        raise RecipeError(f"{path}: 'extends' must be a path or a list of paths, got {bases!r}")
    merged = OmegaConf.create({})
    origins: dict[str, str] = {}
    for base in bases:
        base_config, base_origins = compose(path.parent / base, (*_stack, path))
        merged = cast(DictConfig, OmegaConf.merge(merged, base_config))
        origins.update(base_origins)
    _record_origins(config, "", _display(path), origins)
    merged = cast(DictConfig, OmegaConf.merge(merged, config))
    return merged, origins


def _display(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def apply_overrides(
    config: DictConfig, overrides: Sequence[str], origins: dict[str, str]
) -> DictConfig:
    """Apply command-line overrides in order: ``key=value``, ``~key`` and preset files.

    ``key=value`` merges, ``~key`` deletes, and a ``*.yaml`` / ``*.yml`` path merges that preset
    file (with its own ``extends:``).

    A mapping value merges into the node it overrides (other keys stay); delete the node
    first to replace it whole: ``~pose.fusion 'pose.fusion={name: none, feature_dim: 128}'``.

    Raises:
        RecipeError: An override is malformed or deletes a key that does not exist.
    """
    for item in overrides:
        if "=" not in item and not item.startswith("~") and item.endswith((".yaml", ".yml")):
            preset, preset_origins = compose(item)
            origins.update(preset_origins)
            config = cast(DictConfig, OmegaConf.merge(config, preset))
            continue
        if item.startswith("~"):
            key = item[1:]
            parent_key, _, leaf = key.rpartition(".")
            parent = OmegaConf.select(config, parent_key) if parent_key else config
            if not key or "=" in key or not isinstance(parent, DictConfig) or leaf not in parent:
                raise RecipeError(
                    f"override '{item}': there is no key '{key}' to delete (~key deletes an "
                    "existing key, e.g. ~pose.fusion)."
                )
            del parent[leaf]
            for path in [p for p in origins if p == key or p.startswith(f"{key}.")]:
                del origins[path]
            continue
        key, sep, _ = item.partition("=")
        if not sep or not key or key.startswith(("+", "-")):
            raise RecipeError(
                f"override '{item}' is not of the form key=value or ~key (e.g. pose.epochs=5, "
                "tracking.wandb=true, ~pose.fusion), nor a preset file ending in .yaml "
                "(e.g. recipes/tiny.yaml)."
            )
        if any(not part.strip() for part in key.split(".")):
            raise RecipeError(
                f"override '{item}': the key '{key}' has an empty part; write dotted keys such "
                "as pose.epochs=5."
            )
        try:
            dotlist = OmegaConf.from_dotlist([item])
        except (OmegaConfBaseException, yaml.YAMLError) as error:
            detail = " ".join(str(error).split("\n")[:1]).strip()
            raise RecipeError(
                f"cannot parse the override '{item}' ({detail}): its value is read as YAML. "
                "Close every bracket and quote ('pose.fusion={name: none}', "
                "'trainer.devices=[0,1]'), and quote the whole argument for the shell."
            ) from error
        _record_origins(dotlist, "", COMMAND_LINE, origins)
        config = cast(DictConfig, OmegaConf.merge(config, dotlist))
    return config


def resolve(config: DictConfig, source: str) -> dict[str, Any]:
    """Resolve interpolations and return plain data.

    Raises:
        RecipeError: An interpolation refers to a missing key or fails.
    """
    try:
        data = OmegaConf.to_container(config, resolve=True, throw_on_missing=True)
    except OmegaConfBaseException as error:
        detail = str(error).splitlines()[0]
        key = getattr(error, "full_key", None)
        where = f" at '{key}'" if key else ""
        raise RecipeError(f"{source}: cannot resolve an interpolation{where}: {detail}") from error
    assert isinstance(data, dict)
    return cast(dict[str, Any], data)


def validate(
    data: Mapping[str, Any], origins: Mapping[str, str], source: str
) -> tuple[Recipe, Registry]:
    """Validate resolved recipe data in two phases and return the typed recipe.

    Raises:
        RecipeError: Listing every problem, each with key path, origin and suggestion.
    """
    skeleton = validate_dataclass(Recipe, data, context=ValidationContext(origins), source=source)
    registry = get_registry(skeleton.plugins)
    _check_plugin_distributions(skeleton.plugins, origins)

    def on_component(group: str, node: dict[str, Any], path: str) -> ComponentSpec:
        distribution = node.get(DISTRIBUTION_KEY)
        if distribution is not None and not isinstance(distribution, str):
            raise RecipeError(
                f"{path}.{DISTRIBUTION_KEY}: expected the name of a distribution (a string, "
                f"e.g. gce-plugin-example), got {distribution!r}"
            )
        spec = registry.spec(group, node["name"], distribution, path)
        config = validate_dataclass(
            spec.config,
            {k: v for k, v in node.items() if k not in ("name", DISTRIBUTION_KEY)},
            path=path,
            context=ValidationContext(origins),
        )
        return ComponentSpec(group, node["name"], config, distribution)

    recipe = validate_dataclass(
        Recipe, data, context=ValidationContext(origins, on_component=on_component), source=source
    )
    problems = check_pose_components(recipe, registry)
    if problems:
        count = len(problems)
        lines = "\n".join(f"  - {line}" for line in problems)
        raise RecipeError(
            f"invalid config in {source} ({count} problem{'s' if count != 1 else ''}):\n{lines}"
        )
    return recipe, registry


def check_pose_components(recipe: Recipe, registry: Registry) -> list[str]:
    """Return what does not fit in the pose section.

    That is: prior / fusion pairs that make no Table 2 row, an observation token type the
    image encoder lacks, and the widths the components exchange (:mod:`gce.config.wiring`).
    """
    pose = recipe.pose
    if pose is None:
        return []
    prior = registry.spec("gce.priors", pose.prior.name, pose.prior.distribution)
    fusion = registry.spec("gce.fusions", pose.fusion.name, pose.fusion.distribution)
    points = prior.trait("points")
    semantic = prior.trait("semantic", False)
    geometry = prior.trait("geometry", False)
    consumes_prior = fusion.trait("consumes_prior", True)
    names = f"prior '{pose.prior.name}' with fusion '{pose.fusion.name}'"
    problems = []
    if points is not None and not consumes_prior:
        problems.append(
            f"pose: {names}: this fusion ignores the prior; use prior 'none' "
            "(the AG-Pose baseline) or a fusion such as 'gce_key'."
        )
    if points is None and consumes_prior:
        problems.append(
            f"pose: {names}: this fusion needs a prior's global points; pick a "
            "prior (e.g. 'instance_semantic') or fusion 'none'."
        )
    if semantic and fusion.trait("prototype_tokens") is None:
        problems.append(
            f"pose: {names}: the prior carries semantic features but the fusion "
            "declares no prototype token type to build them from."
        )
    use_geometry = getattr(pose.fusion.config, "use_geometry", None)
    if use_geometry is not None and use_geometry != geometry:
        problems.append(
            f"pose.fusion.use_geometry: {use_geometry} contradicts prior "
            f"'{pose.prior.name}' (geometry={geometry}); leave it unset."
        )
    image = registry.spec("gce.encoders", pose.image_encoder.name, pose.image_encoder.distribution)
    token_types = image.trait("token_types")
    if (
        pose.observation_tokens is not None
        and token_types is not None
        and pose.observation_tokens not in token_types
    ):
        problems.append(
            f"pose.observation_tokens: {pose.observation_tokens!r} is not a token type of image "
            f"encoder '{pose.image_encoder.name}' (it offers {', '.join(token_types)})."
        )
    prototypes = recipe.prototypes.image_encoder if recipe.prototypes is not None else None
    problems.extend(wire_pose(pose, recipe.data, registry, prototypes).problems)
    return problems


def _check_plugin_distributions(names: Iterable[str], origins: Mapping[str, str]) -> None:
    for name in names:
        try:
            metadata.distribution(name)
        except metadata.PackageNotFoundError:
            origin = origins.get("plugins", "the recipe")
            raise RecipeError(
                f"plugins (from {origin}): distribution '{name}' is not installed. Install it "
                f"(pip install {name}) or remove it from 'plugins:'."
            ) from None


def load_recipe(path: str | Path, overrides: Sequence[str] = ()) -> LoadedRecipe:
    """Compose, override, resolve and validate a recipe.

    Args:
        path: The recipe YAML file.
        overrides: Dotted ``key=value`` overrides, applied before validation.

    Returns:
        The loaded recipe.

    Raises:
        RecipeError: The recipe cannot be loaded or does not validate.
    """
    source = Path(path)
    config, origins = compose(source)
    config = apply_overrides(config, overrides, origins)
    data = resolve(config, str(source))
    data.setdefault("name", source.stem)
    recipe, registry = validate(data, origins, str(source))
    return LoadedRecipe(source, list(overrides), data, recipe, registry)


def load_recipe_text(
    text: str, source: str | Path, overrides: Sequence[str] = (), name: str | None = None
) -> LoadedRecipe:
    """Override, resolve and validate a recipe held as YAML text (a model file's recipe).

    Args:
        text: The recipe YAML (already composed: ``extends:`` is not followed).
        source: Where the text comes from, for messages and the run record.
        overrides: Dotted ``key=value`` overrides and preset files, as for :func:`load_recipe`.
        name: The recipe name when the text sets none.

    Raises:
        RecipeError: The text is not a recipe mapping, or it does not validate.
    """
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise RecipeError(f"{source}: the stored recipe is not valid YAML: {error}") from error
    if not isinstance(raw, dict):
        raise RecipeError(f"{source}: the stored recipe is not a mapping of sections.")
    raw.pop("extends", None)
    config = OmegaConf.create(raw)
    origins: dict[str, str] = {}
    _record_origins(config, "", str(source), origins)
    config = apply_overrides(config, overrides, origins)
    data = resolve(config, str(source))
    data.setdefault("name", name or Path(source).stem)
    recipe, registry = validate(data, origins, str(source))
    return LoadedRecipe(Path(source), list(overrides), data, recipe, registry)


def component_specs(value: Any, path: str = "") -> list[tuple[str, ComponentSpec]]:
    """Return every :class:`ComponentSpec` inside a validated recipe, with its key path."""
    found: list[tuple[str, ComponentSpec]] = []
    if isinstance(value, ComponentSpec):
        found.append((path, value))
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for field in dataclasses.fields(value):
            child = f"{path}.{field.name}" if path else field.name
            found.extend(component_specs(getattr(value, field.name), child))
    return found


def plugin_versions(recipe: Recipe, registry: Registry) -> list[str]:
    """Return ``path: group/name from distribution version`` for every component used."""
    lines = []
    for path, spec in component_specs(recipe):
        info = registry.info(spec.group, spec.name, spec.distribution)
        origin = "built-in" if info.builtin else info.distribution
        lines.append(f"{path}: {spec.group}/{spec.name} from {origin} {info.version}")
    return lines
