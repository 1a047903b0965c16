"""The self-contained model file: ``gce export`` writes it, ``gce.load_model`` reads it.

See docs/experiments.md. ``gce import-agpose`` writes the same file for an official AG-Pose
checkpoint (:mod:`gce.delivery.agpose_import`), so ``gce predict``, ``gce.load_model`` and
``gce test`` read both alike. The file is a ``torch.save`` of plain data, so it loads with
``torch.load(weights_only=True)`` (tensors, str, int, float, bool, None, lists and dicts)::

    {
      "format": "gce-model", "version": 1, "gce_version": "0.1.0",
      "recipe": "<resolved recipe YAML>", "recipe_source": str, "overrides": [str],
      "plugin_versions": ["pose.prior: gce.priors/none from built-in 0.1.0", ...],
      "categories": [str], "symmetric": [int], "protocol": str,
      "sample": {field: value},             # gce.data.sample.SampleConfig of the recipe's data
      "network": {name: Tensor},            # GCEPoseNet state dict, see "image_encoder"
      "image_encoder": {"class": str, "embedded": bool,
                        "weights_file": str | None, "weights_sha256": str | None},
      "extra_state": {name: {key: plain data}}, # filled by the extra-state providers below
      "source": {"kind": "artifact" | "checkpoint" | "agpose-checkpoint", "path": str,
                 "hash": str | None},
      "test_metrics": {name: float} | None,
    }

The DINOv2 weights are not embedded: a :class:`~gce.models.encoders.dinov2.DINOv2Encoder`
with a weights file is stored as its file name and sha256, and ``network.image_encoder.*``
tensors are left out; loading rebuilds the encoder from the local file (the recipe's path,
``$GCE_DINOV2_WEIGHTS`` or ``dinov2_weights=``) after checking the sha256. Every other encoder
(the seeded demo encoders, a randomly initialised DINOv2) keeps its tensors in the file: they
are small, and embedding them makes the file independent of the seeding code's version.

Shape-stage state (the shape bank: stage-1 models, stage-2 regressors, c_sem, paper §3.2) is
not part of the network's state dict (:meth:`~gce.models.priors.ShapePrior.bind` keeps the
bank outside). It travels in ``extra_state``, written and read by the
:class:`ExtraStateProvider` objects in :data:`EXTRA_STATE_PROVIDERS`; the built-in
``shape_bank`` provider delegates to ``gce.ssr.shape_bank`` (see :class:`ShapeBankProvider`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor

from gce import __version__
from gce.errors import UserError

__all__ = [
    "EXTRA_STATE_PROVIDERS",
    "FORMAT",
    "VERSION",
    "ExportSource",
    "ExtraStateProvider",
    "ShapeBankProvider",
    "build_export",
    "export_model",
    "read_export",
    "register_extra_state",
    "resolve_source",
]

FORMAT = "gce-model"
VERSION = 1
ENCODER_PREFIX = "image_encoder."


@dataclasses.dataclass
class ExportSource:
    """What is exported: the trained network, its recipe and where they came from.

    Attributes:
        loaded: The validated recipe (:class:`~gce.config.recipe.LoadedRecipe`).
        network: The trained :class:`~gce.models.gce_pose.GCEPoseNet`, weights loaded.
        categories: Class names in id order.
        symmetric: 0-based ids of the y-symmetric classes.
        inputs: Artifacts of the stages the pose stage consumed (shape stages), by stage name.
        kind: ``artifact`` or ``checkpoint``.
        path: The artifact directory or checkpoint file.
        hash: The pose artifact's hash (None for a bare checkpoint).
        test_metrics: The artifact's headline test table, when known.
    """

    loaded: Any
    network: Any
    categories: list[str]
    symmetric: list[int]
    inputs: dict[str, Any]
    kind: str
    path: Path
    hash: str | None = None
    test_metrics: dict[str, float] | None = None


class ExtraStateProvider(Protocol):
    """Writes and restores state that lives outside the network's ``state_dict``.

    A provider is asked for every export; it returns ``None`` when it has nothing to store
    for this network (e.g. the shape bank with prior ``none``).
    """

    def collect(self, source: ExportSource) -> dict[str, Any] | None:
        """Return the tensors to store for ``source`` (or None: nothing to store)."""
        ...

    def restore(self, network: Any, state: dict[str, Any], path: Path) -> None:
        """Put ``state`` (read from the model file ``path``) back into ``network``."""
        ...


def _uses_shape_stages(network: Any) -> bool:
    return getattr(network.prior, "points", None) is not None


class ShapeBankProvider:
    """The shape stages' bank (stage-1 models, stage-2 regressors, c_sem) of a shape prior.

    Delegates to two functions of ``gce.ssr.shape_bank``:

    - ``bank_state(inputs, registry)``: everything the bank needs, read from the consumed
      shape-stage artifacts as weights-only plain data (tensors, str, int, float, bool, lists,
      dicts);
    - ``bank_from_state(state, prototype_tokens)``: the bank again, which is then bound with
      ``network.prior.bind(bank)``.

    Networks whose prior reads no shape stage (``none``) store nothing.
    """

    module = "gce.ssr.shape_bank"

    def _function(self, name: str) -> Any:
        try:
            module = importlib.import_module(self.module)
            return getattr(module, name)
        except (ImportError, AttributeError):
            raise UserError(
                f"this model's prior reads the shape stages, but {self.module}.{name} is not "
                "available in this gce installation, so the shape bank cannot be exported or "
                "restored. Update gce, or export a model trained with prior 'none'."
            ) from None

    def collect(self, source: ExportSource) -> dict[str, Any] | None:
        """The bank's tensors, or None when the prior reads no shape stage."""
        if not _uses_shape_stages(source.network):
            return None
        registry = getattr(source.loaded, "registry", None)
        return dict(self._function("bank_state")(source.inputs, registry))

    def restore(self, network: Any, state: dict[str, Any], path: Path) -> None:
        """Rebuild the bank and bind it to the network's prior."""
        tokens = getattr(network.fusion, "prototype_tokens", None)
        network.prior.bind(self._function("bank_from_state")(state, tokens))


EXTRA_STATE_PROVIDERS: dict[str, ExtraStateProvider] = {"shape_bank": ShapeBankProvider()}
"""Extra-state providers by the ``extra_state`` key they own."""


def register_extra_state(name: str, provider: ExtraStateProvider) -> None:
    """Add (or replace) the provider of ``extra_state[name]``."""
    EXTRA_STATE_PROVIDERS[name] = provider


# ----------------------------------------------------------------------------- sources


def _pose_config(loaded: Any) -> Any:
    from gce.config.recipe_schema import PoseConfig

    pose = loaded.recipe.pose
    return pose if pose is not None else PoseConfig()


def build_from_recipe(loaded: Any) -> tuple[Any, list[str], list[int]]:
    """Build the (untrained) network of a recipe and its dataset's class names.

    Returns:
        ``(network, categories, symmetric)``.
    """
    from gce.pipeline.stages.pose import build_network

    datamodule = loaded.recipe.data.build(loaded.registry)
    reader = datamodule.reader
    categories = list(reader.categories)
    network = build_network(_pose_config(loaded), len(categories), loaded.registry)
    return network, categories, sorted(int(i) for i in reader.symmetric)


def _load_state(network: Any, state: Mapping[str, Tensor], where: str) -> None:
    """Load ``state`` into ``network``, naming the first parameter that does not fit.

    Raises:
        UserError: A parameter's shape differs, or names are missing or unexpected.
    """
    expected = network.state_dict()
    for name, value in state.items():
        if name in expected and tuple(expected[name].shape) != tuple(value.shape):
            raise UserError(
                f"{where}: the weights come from another configuration: parameter '{name}' is "
                f"{tuple(value.shape)} in the file but {tuple(expected[name].shape)} in the "
                "network the recipe builds. Pass the recipe the network was trained with (its "
                "run directory's recipe.yaml)."
            )
    missing, unexpected = network.load_state_dict(dict(state), strict=False)
    if missing or unexpected:
        first = (missing or unexpected)[0]
        raise UserError(
            f"{where}: the weights come from another configuration: parameter '{first}' is "
            f"{'missing from the file' if missing else 'not in the recipe network'} (missing: "
            f"{missing[:5]}, unexpected: {unexpected[:5]}). Pass the recipe the network was "
            "trained with (its run directory's recipe.yaml)."
        )


def _checkpoint_network_state(path: Path) -> dict[str, Tensor]:
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise UserError(
            f"{path}: cannot read the checkpoint with torch.load(weights_only=True) ({error}). "
            "Only Lightning checkpoints of gce's pose task and gce state dicts are accepted."
        ) from error
    state = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict):
        raise UserError(f"{path}: not a checkpoint (no state dict inside).")
    if any(k.startswith("network.") for k in state):
        return {k[len("network.") :]: v for k, v in state.items() if k.startswith("network.")}
    return dict(state)


def _artifact_recipe(artifact_dir: Path, record: dict[str, Any]) -> Any:
    from gce.config.recipe import load_recipe

    resolved = Path(record.get("run_dir", "")) / "recipe.yaml"
    if record.get("run_dir") and resolved.is_file():
        loaded = load_recipe(resolved)
        loaded.source = Path(record.get("recipe", resolved))
        loaded.overrides = list(record.get("overrides", []))
        return loaded
    recipe = record.get("recipe")
    if not recipe or not Path(recipe).is_file():
        raise UserError(
            f"{artifact_dir}: neither the run's resolved recipe ({resolved}) nor the recipe "
            f"{recipe!r} exists any more. Export the checkpoint with --recipe RECIPE instead."
        )
    return load_recipe(recipe, record.get("overrides", []))


def _inputs(loaded: Any, record: dict[str, Any] | None, store_root: Path | None) -> dict[str, Any]:
    from gce.pipeline.store import ArtifactStore

    if record is not None and store_root is not None:
        store = ArtifactStore(store_root)
        found = {}
        for stage, digest in record.get("inputs", {}).items():
            artifact = store.get(stage, digest)
            if artifact is None:
                raise UserError(
                    f"the pose artifact consumed the {stage} artifact {digest}, which is not in "
                    f"{store_root} any more; re-run `gce fit` to rebuild it."
                )
            found[stage] = artifact
        return found
    from gce.pipeline.runner import Pipeline

    pipeline = Pipeline(loaded, log=lambda _: None)
    return {
        stage: artifact
        for stage in ("shape_stage1", "prototypes", "shape_stage2")
        if (artifact := pipeline.artifact(stage)) is not None
    }


def resolve_source(path: str | Path, recipe: str | Path | None = None) -> ExportSource:
    """Open a pose artifact directory, or a checkpoint with its recipe, for export.

    Args:
        path: ``<runs>/artifacts/pose/<hash>/`` (holding ``network.pt`` and ``artifact.json``)
            or a checkpoint file (Lightning ``last.ckpt`` or a ``network.pt`` state dict).
        recipe: The recipe the checkpoint was trained with (required for a checkpoint; for an
            artifact it replaces the recorded recipe).

    Raises:
        UserError: The path is neither, or the weights do not fit the recipe.
    """
    from gce.config.recipe import load_recipe

    path = Path(path)
    record: dict[str, Any] | None = None
    store_root: Path | None = None
    if path.is_dir():
        record_path, weights = path / "artifact.json", path / "network.pt"
        if not record_path.is_file() or not weights.is_file():
            raise UserError(
                f"{path}: not a pose artifact (expected artifact.json and network.pt inside, "
                "as in <runs>/artifacts/pose/<hash>/)."
            )
        from gce.pipeline.manifest import check

        check(path, contents=True)  # a truncated or replaced file is refused, not exported
        record = json.loads(record_path.read_text())
        if record.get("stage") != "pose":
            raise UserError(f"{path}: a {record.get('stage')!r} artifact, not a pose one.")
        loaded = load_recipe(recipe) if recipe else _artifact_recipe(path, record)
        state = _checkpoint_network_state(weights)
        store_root, kind = path.parent.parent, "artifact"
    elif path.is_file():
        if recipe is None:
            raise UserError(
                f"{path}: a checkpoint does not say which recipe built it; pass --recipe RECIPE "
                "(the run directory's recipe.yaml is the resolved one)."
            )
        loaded = load_recipe(recipe)
        state = _checkpoint_network_state(path)
        kind = "checkpoint"
    else:
        raise UserError(f"{path}: no such pose artifact directory or checkpoint file.")
    network, categories, symmetric = build_from_recipe(loaded)
    _load_state(network, state, str(path))
    inputs = _inputs(loaded, record, store_root) if _uses_shape_stages(network) else {}
    return ExportSource(
        loaded,
        network,
        categories,
        symmetric,
        inputs,
        kind,
        path,
        hash=record.get("hash") if record else None,
        test_metrics=record.get("test") if record else None,
    )


# ----------------------------------------------------------------------------- writing


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for chunk in iter(lambda: stream.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _encoder_entry(encoder: Any) -> dict[str, Any]:
    from gce.models.encoders.dinov2 import DINOv2Encoder

    weights = getattr(encoder, "weights_path", None)
    if isinstance(encoder, DINOv2Encoder) and weights:
        return {
            "class": type(encoder).__name__,
            "embedded": False,
            "weights_file": Path(weights).name,
            "weights_sha256": sha256_file(weights),
        }
    return {
        "class": type(encoder).__name__,
        "embedded": True,
        "weights_file": None,
        "weights_sha256": None,
    }


def _cpu(value: Any) -> Any:
    """Tensors detached on the CPU; other (weights-only safe) values as they are."""
    return value.detach().cpu() if isinstance(value, Tensor) else value


def build_export(
    source: ExportSource, extra_state: Mapping[str, Mapping[str, Tensor]] | None = None
) -> dict[str, Any]:
    """The model file's content (see the module docstring).

    Args:
        source: What to export.
        extra_state: Extra state to store as is, on top of the registered providers'.
    """
    from gce.config.recipe import plugin_versions

    loaded, network = source.loaded, source.network
    encoder = _encoder_entry(network.image_encoder)
    state = {
        k: v.detach().cpu().clone()
        for k, v in network.state_dict().items()
        if encoder["embedded"] or not k.startswith(ENCODER_PREFIX)
    }
    extras: dict[str, dict[str, Any]] = {}
    for name, provider in EXTRA_STATE_PROVIDERS.items():
        collected = provider.collect(source)
        if collected is not None:
            extras[name] = {k: _cpu(v) for k, v in collected.items()}
    for name, tensors in (extra_state or {}).items():
        extras[name] = {k: _cpu(v) for k, v in tensors.items()}
    metrics = source.test_metrics
    sample_config = getattr(loaded.recipe.data.config, "sample_config", None)
    if sample_config is None:
        raise UserError(
            f"{loaded.source}: the data node's config has no sample_config(); gce export needs "
            "the sample options (points, crop size, depth filling) to predict as it was trained."
        )
    sample = {
        k: list(v) if isinstance(v, tuple) else v
        for k, v in dataclasses.asdict(sample_config()).items()
    }
    return {
        "format": FORMAT,
        "version": VERSION,
        "gce_version": __version__,
        "recipe": loaded.to_yaml(),
        "recipe_source": str(loaded.source),
        "overrides": [str(o) for o in loaded.overrides],
        "plugin_versions": plugin_versions(loaded.recipe, loaded.registry),
        "categories": list(source.categories),
        "symmetric": [int(i) for i in source.symmetric],
        "protocol": str(loaded.recipe.evaluation.protocol),
        "sample": sample,
        "network": state,
        "image_encoder": encoder,
        "extra_state": extras,
        "source": {"kind": source.kind, "path": str(source.path), "hash": source.hash},
        "test_metrics": None if metrics is None else {k: float(v) for k, v in metrics.items()},
    }


def export_model(
    path: str | Path,
    out: str | Path,
    recipe: str | Path | None = None,
    extra_state: Mapping[str, Mapping[str, Tensor]] | None = None,
) -> Path:
    """Write the self-contained model file of a pose artifact or checkpoint.

    Args:
        path: Pose artifact directory or checkpoint file (see :func:`resolve_source`).
        out: The model file to write (replaced atomically).
        recipe: The recipe of a checkpoint.
        extra_state: Extra state to store (see :func:`build_export`).

    Returns:
        ``out``.
    """
    content = build_export(resolve_source(path, recipe), extra_state)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    torch.save(content, tmp)
    tmp.replace(out)
    return out


# ----------------------------------------------------------------------------- reading


def read_export(path: str | Path) -> dict[str, Any]:
    """Read and check a model file (``weights_only=True``).

    Raises:
        UserError: The file is missing, not a gce model file, or of an unknown version.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such model file; write one with `gce export`.")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise UserError(
            f"{path}: cannot read the model file with torch.load(weights_only=True) ({error}). "
            "Re-export it with `gce export`."
        ) from error
    if isinstance(content, dict) and content.get("format") == "gce-agpose-import":
        raise UserError(
            f"{path}: written by an earlier `gce import-agpose` (format gce-agpose-import). "
            "Re-run `gce import-agpose CKPT --dataset ... --out MODEL` on the AG-Pose "
            "checkpoint: it now writes a gce model file."
        )
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise UserError(
            f"{path}: not a gce model file (no 'format: {FORMAT}' inside). `gce export "
            "ARTIFACT_OR_CKPT --out model.pt` writes one; a Lightning checkpoint goes to "
            "`gce export CKPT --recipe RECIPE` first."
        )
    version = content.get("version")
    if version != VERSION:
        raise UserError(
            f"{path}: gce model format version {version!r}, but this gce ({__version__}) reads "
            f"version {VERSION} only. Use the gce version that wrote it "
            f"({content.get('gce_version', 'unknown')}) or re-export the model with this one."
        )
    return content
