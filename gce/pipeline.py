"""Run a recipe's stages in order, handing each the artifacts of the stages before it.

The stages of GCE-Pose (paper §3): ``shape_stage1`` -> ``prototypes`` -> ``shape_stage2`` ->
``pose``. Each stage is a :class:`Stage` subclass named in :data:`STAGES` and imported only
when it runs. For each stage the pipeline

1. computes the artifact hash from the stage's config section, the hashes of the artifacts it
   consumes and the fingerprint of its data (:mod:`gce.artifacts`);
2. skips the stage, saying so, when that artifact exists (unless ``force``);
3. otherwise creates the run directory ``<runs>/<recipe>/<stage>/<run-id>/`` holding the
   resolved recipe, seeds the stage with its own seed, and runs it into a temporary artifact
   directory that is renamed into the store when the stage returns.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from gce.artifacts import Artifact, ArtifactStore, artifact_hash, fingerprint_data
from gce.errors import RecipeError, UserError
from gce.recipe import LoadedRecipe
from gce.recipe_schema import STAGE_NAMES

STAGES: dict[str, str] = {
    "shape_stage1": "gce.stages.shape_stage1:ShapeStage1Stage",
    "shape_stage2": "gce.stages.shape_stage2:ShapeStage2Stage",
    "prototypes": "gce.stages.prototypes:PrototypesStage",
    "pose": "gce.stages.pose:PoseStage",
}
"""Stage name -> ``module:Class`` of its :class:`Stage` (imported lazily)."""


@dataclasses.dataclass
class StageContext:
    """What a running stage gets.

    Attributes:
        loaded: The validated recipe.
        artifact_dir: Temporary directory to write the artifact into.
        inputs: Artifacts of the consumed stages, by stage name.
        run_dir: This run's log directory (resolved recipe, logs, checkpoints).
        run_name: Name for loggers (recipe name + overrides).
        seed: The stage's seed.
        log: Prints one line to the console.
    """

    loaded: LoadedRecipe
    artifact_dir: Path
    inputs: dict[str, Artifact]
    run_dir: Path
    run_name: str
    seed: int
    log: Callable[[str], None]


class Stage(ABC):
    """One stage of the pipeline.

    Subclasses set ``name`` and ``consumes`` and implement :meth:`config`,
    :meth:`data_paths` and :meth:`run`.

    Args:
        loaded: The validated recipe.
    """

    name: ClassVar[str]
    consumes: ClassVar[tuple[str, ...]] = ()

    def __init__(self, loaded: LoadedRecipe) -> None:
        self.loaded = loaded

    @abstractmethod
    def config(self) -> Any:
        """Return the stage's config section: everything that changes its artifact."""

    def seed(self) -> int:
        """Return the stage's own seed (default: ``seed`` of its config section)."""
        config = self.config()
        default = self.loaded.recipe.seed
        if isinstance(config, Mapping):
            return int(config.get("seed", default))
        return int(getattr(config, "seed", default))

    @abstractmethod
    def data_paths(self) -> list[Path]:
        """Return the files or directories whose content the artifact depends on."""

    @abstractmethod
    def run(self, context: StageContext) -> dict[str, Any]:
        """Train or compute; write the artifact into ``context.artifact_dir``.

        Returns:
            Extra fields for the artifact record (e.g. summary metrics).
        """


@dataclasses.dataclass(frozen=True)
class StageResult:
    """What happened to one stage: its artifact and whether it ran or was reused."""

    stage: str
    artifact: Artifact
    skipped: bool
    run_dir: Path | None


def stage_class(name: str) -> type[Stage]:
    """Import and return the :class:`Stage` class of ``name``.

    Raises:
        RecipeError: The stage is not available.
    """
    target = STAGES.get(name)
    if target is None:
        available = ", ".join(STAGES) or "none"
        raise RecipeError(
            f"stage '{name}' is not available in this version of gce (available: {available}). "
            "Remove it from the recipe's 'stages:' list."
        )
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


def run_name(loaded: LoadedRecipe) -> str:
    """Return a readable run name: the recipe name and its overrides."""
    return " ".join([loaded.recipe.name, *loaded.overrides])


class Pipeline:
    """Runs a recipe's stages against the artifact store.

    Args:
        loaded: The validated recipe.
        log: Console printer (default: ``print``).
    """

    def __init__(self, loaded: LoadedRecipe, log: Callable[[str], None] = print) -> None:
        self.loaded = loaded
        self.log = log
        recipe = loaded.recipe
        self.runs_root = Path(recipe.paths.runs)
        self.store = ArtifactStore(recipe.paths.artifacts or self.runs_root / "artifacts")
        data = recipe.data
        if data is not None:  # e.g. SynthCat generates itself before anything is hashed
            prepare = getattr(data.build_class(loaded.registry), "prepare", None)
            if prepare is not None:
                prepare(data.config, log)
        self._stages = {name: stage_class(name)(loaded) for name in recipe.stages}
        self._hashes: dict[str, str] = {}

    def artifact_hash(self, name: str) -> str:
        """Return the artifact hash of stage ``name`` (computed once)."""
        if name not in self._hashes:
            stage = self._stage(name)
            inputs = {dep: self.artifact_hash(dep) for dep in stage.consumes}
            data = fingerprint_data(stage.data_paths())
            self._hashes[name] = artifact_hash(name, stage.config(), inputs, data)
        return self._hashes[name]

    def stage(self, name: str) -> Stage:
        """The recipe's stage ``name``.

        Raises:
            RecipeError: The recipe does not list it.
        """
        return self._stage(name)

    def inputs(self, name: str) -> dict[str, Artifact]:
        """The stored artifacts stage ``name`` consumes.

        Raises:
            UserError: One of them is not in the store yet.
        """
        found = {}
        for dep in self._stage(name).consumes:
            artifact = self.artifact(dep)
            if artifact is None:
                raise UserError(
                    f"stage '{name}' needs the '{dep}' artifact {self.artifact_hash(dep)}, which "
                    f"is not in {self.store.root}. Run `gce fit {self.loaded.source}` without "
                    f"--stage (or with --stage {dep}) first."
                )
            found[dep] = artifact
        return found

    def _stage(self, name: str) -> Stage:
        if name not in self._stages:
            raise RecipeError(
                f"a stage needs the artifact of '{name}', which the recipe's 'stages:' "
                f"({', '.join(self.loaded.recipe.stages)}) does not list. Add '{name}' to it."
            )
        return self._stages[name]

    def artifact(self, name: str) -> Artifact | None:
        """Return the stored artifact of stage ``name`` for this recipe, if it exists."""
        return self.store.get(name, self.artifact_hash(name))

    def run(self, only: Sequence[str] = (), force: bool = False) -> list[StageResult]:
        """Run the recipe's stages (or only the named ones) in pipeline order.

        Args:
            only: Stages to run; their inputs must already be in the store.
            force: Rerun stages whose artifact exists.

        Raises:
            UserError: A named stage is not in the recipe, or an input artifact is missing.
        """
        for name in only:
            if name not in self._stages:
                raise RecipeError(
                    f"--stage {name}: the recipe's stages are {', '.join(self._stages)}."
                )
        selected = [n for n in STAGE_NAMES if n in self._stages and (not only or n in only)]
        results = []
        for name in selected:
            results.append(self._run_stage(name, force))
        return results

    def _run_stage(self, name: str, force: bool) -> StageResult:
        stage = self._stages[name]
        digest = self.artifact_hash(name)
        existing = self.store.get(name, digest)
        if existing is not None and not force:
            self.log(
                f"[{name}] skipped: artifact {digest} exists ({existing.path}); --force reruns it"
            )
            return StageResult(name, existing, True, None)
        inputs = self.inputs(name)
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
        run_dir = self.runs_root / self.loaded.recipe.name / name / f"{stamp}-{digest[:6]}"
        self.loaded.save(run_dir)
        self.log(f"[{name}] running: artifact {digest}, logs in {run_dir}")
        record = {
            "recipe": str(self.loaded.source),
            "overrides": self.loaded.overrides,
            "run_dir": str(run_dir),
            "inputs": {dep: artifact.hash for dep, artifact in inputs.items()},
            "config": stage.config(),
        }
        seed = stage.seed()
        _seed_everything(seed)
        with self.store.write(name, digest, record) as tmp:
            extra = stage.run(
                StageContext(
                    self.loaded, tmp, inputs, run_dir, run_name(self.loaded), seed, self.log
                )
            )
            if extra:
                record.update(extra)
        artifact = self.store.get(name, digest)
        assert artifact is not None
        self.log(f"[{name}] done: {artifact.path}")
        return StageResult(name, artifact, False, run_dir)


def _seed_everything(seed: int) -> None:
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
