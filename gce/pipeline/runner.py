"""Run a recipe's stages in order, handing each the artifacts of the stages before it.

The stages of GCE-Pose (paper §3): ``shape_stage1`` -> ``prototypes`` -> ``shape_stage2`` ->
``pose``. Each stage is a :class:`Stage` subclass named in :data:`STAGES` and imported only
when it runs. For each stage the pipeline

1. computes the artifact hash from the stage's config section, the hashes of the artifacts it
   consumes, the fingerprint of its data's content (:mod:`gce.pipeline.store`) and the code
   that computes it: the stage's :attr:`Stage.code_version` and the version of every
   third-party plugin it uses (:mod:`gce.pipeline.provenance`);
2. skips the stage, saying so, when that artifact exists (unless ``force``);
3. otherwise creates the run directory ``<runs>/<recipe>/<stage>/<run-id>/`` holding the
   resolved recipe, seeds the stage with its own seed, and runs it into a temporary artifact
   directory that is renamed into the store when the stage returns.

With ``resume`` (``gce fit --resume``) a stage without its artifact continues the newest run
directory of the same artifact hash that holds ``checkpoints/last.ckpt`` (the epoch-boundary
checkpoint: :attr:`StageContext.resume_from`, handed to ``Trainer.fit(ckpt_path=...)``). An
:class:`~gce.tasks.interrupt.Interrupted` passing a stage is tagged with the stage and its run
directory, for the message of ``gce fit``.

Concurrency: a stage that has to train takes the lock of its artifact hash first
(:func:`gce.pipeline.lock.artifact_lock`, a lock file that also works on a shared
filesystem). A second ``gce fit`` of the same artifact waits, saying who holds it (or fails
at once with ``wait=False``, ``gce fit --no-wait``); once it holds the lock it looks in the
store again and reuses the artifact the holder finished.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import errno
import importlib
import json
import os
import shlex
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from gce.config.recipe import LoadedRecipe
from gce.config.recipe_schema import STAGE_NAMES
from gce.errors import RecipeError, UserError
from gce.pipeline import naming
from gce.pipeline.lock import artifact_lock, is_rank_zero
from gce.pipeline.manifest import DamagedArtifactError
from gce.pipeline.provenance import component_keys, plugin_code, plugin_records
from gce.pipeline.store import (
    FINGERPRINT_CACHE,
    Artifact,
    ArtifactStore,
    artifact_hash,
    fingerprint_data,
    without_locations,
)
from gce.tasks.interrupt import Interrupted
from gce.write_errors import WRITE_ERRNOS, write_failure

STAGES: dict[str, str] = {
    "shape_stage1": "gce.pipeline.stages.shape_stage1:ShapeStage1Stage",
    "shape_stage2": "gce.pipeline.stages.shape_stage2:ShapeStage2Stage",
    "prototypes": "gce.pipeline.stages.prototypes:PrototypesStage",
    "pose": "gce.pipeline.stages.pose:PoseStage",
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
        resume_from: The checkpoint to continue training from (``gce fit --resume``), or
            None for a fresh run; stages pass it to ``Trainer.fit(ckpt_path=...)``.
    """

    loaded: LoadedRecipe
    artifact_dir: Path
    inputs: dict[str, Artifact]
    run_dir: Path
    run_name: str
    seed: int
    log: Callable[[str], None]
    resume_from: Path | None = None


class Stage(ABC):
    """One stage of the pipeline.

    Subclasses set ``name`` and ``consumes`` and implement :meth:`config`,
    :meth:`data_paths` and :meth:`run`.

    Args:
        loaded: The validated recipe.
    """

    name: ClassVar[str]
    consumes: ClassVar[tuple[str, ...]] = ()
    requires: ClassVar[tuple[str, ...]] = ()
    """Top-level recipe sections the stage cannot run without (checked before any stage)."""
    code_version: ClassVar[int] = 1
    """gce's code / format version of this stage: bump it when gce changes what the stage
    computes (a loss, the sampling, the artifact's format), so stored artifacts of the old code
    are not reused. It enters the artifact hash (:mod:`gce.pipeline.provenance`)."""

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

    def components(self) -> list[tuple[str, str]]:
        """The ``(group, name)`` of every plugin component the stage runs.

        Default: the recipe's dataset node (every stage reads the dataset through it) and every
        component inside :meth:`config`. A stage that holds a component as a plain node
        overrides this.
        """
        data = self.loaded.recipe.data
        found = component_keys(data) if data is not None else []
        return [*found, *(key for key in component_keys(self.config()) if key not in found)]

    def preflight(self) -> None:
        """Check, before any stage of the run trains, what would make this stage fail later.

        Called for every stage that is about to run (its artifact is missing, or ``--force``),
        before the first one starts. Default: nothing to check.

        Raises:
            UserError: Naming what to fix.
        """
        return None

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


RUN_RECORD = "run.json"
"""In every run directory: the stage and the full artifact hash it trains (for ``--resume``)."""
LAST_CHECKPOINT = Path("checkpoints") / "last.ckpt"
"""A run directory's epoch-boundary checkpoint (see :func:`gce.tasks.trainer.build_trainer`)."""


RUN_NAME_ENV = "GCE_RUN_NAME"
"""Set by ``gce sweep`` to the point's name, which carries the grid's own value labels."""


def run_name(loaded: LoadedRecipe) -> str:
    """Return a short readable run name: ``GCE_RUN_NAME``, else recipe name + labelled overrides.

    A whole-node override shows as its component name (:func:`gce.pipeline.naming.run_name`).
    """
    return os.environ.get(RUN_NAME_ENV) or naming.run_name(loaded.recipe.name, loaded.overrides)


_MISSING_SECTION_HINTS = {
    "data": "every stage reads a dataset: add one such as data: {name: synthcat, root: "
    "data/synthcat}",
    "pose": "add one (its image_encoder, point_encoder, prior and fusion) or drop pose from "
    "'stages:'",
}


def check_runnable(loaded: LoadedRecipe, stages: Mapping[str, type[Stage]]) -> None:
    """Refuse a recipe whose stages lack the sections they read (:attr:`Stage.requires`).

    A recipe validates with every section left out (each has defaults), but a stage cannot
    train without a dataset, and the pose stage has no network to fall back on.

    Raises:
        RecipeError: Naming the recipe, each missing key and an example to copy.
    """
    recipe = loaded.recipe
    problems = [] if recipe.stages else ["'stages:' is empty, so there is nothing to run"]
    missing: dict[str, list[str]] = {}
    for name, stage in stages.items():
        for key in stage.requires:
            if getattr(recipe, key, None) is None:
                missing.setdefault(key, []).append(name)
    for key, needing in missing.items():
        hint = _MISSING_SECTION_HINTS.get(key, f"add a '{key}:' section")
        problems.append(f"there is no '{key}:' section, which {', '.join(needing)} reads: {hint}")
    if problems:
        raise RecipeError(
            f"{loaded.source}: the recipe cannot run: {'; '.join(problems)}. "
            "recipes/synthcat.yaml is a complete recipe to start from (`extends:` it)."
        )


class Pipeline:
    """Runs a recipe's stages against the artifact store.

    Args:
        loaded: The validated recipe.
        log: Console printer (default: ``print``).
        verify: Check the sha256 of every file of every reused artifact (``--verify``), not
            only on its first reuse.
    """

    def __init__(
        self, loaded: LoadedRecipe, log: Callable[[str], None] = print, verify: bool = False
    ) -> None:
        self.loaded = loaded
        self.log = log
        recipe = loaded.recipe
        self.runs_root = Path(recipe.paths.runs)
        self.store = ArtifactStore(
            recipe.paths.artifacts or self.runs_root / "artifacts", verify=verify
        )
        check_runnable(loaded, {name: stage_class(name) for name in recipe.stages})
        data = recipe.data
        if data is not None:  # e.g. SynthCat generates itself before anything is hashed
            prepare = getattr(data.build_class(loaded.registry), "prepare", None)
            if prepare is not None:
                prepare(data.config, log)
        self._stages: dict[str, Stage] = {name: stage_class(name)(loaded) for name in recipe.stages}
        self._hashes: dict[str, str] = {}

    def artifact_hash(self, name: str) -> str:
        """Return the artifact hash of stage ``name`` (computed once)."""
        if name not in self._hashes:
            stage = self._stage(name)
            inputs = {dep: self.artifact_hash(dep) for dep in stage.consumes}
            paths = stage.data_paths()
            data = fingerprint_data(
                paths,
                cache=self.store.root / FINGERPRINT_CACHE,
                exclude=[self.runs_root, self.store.root],
            )
            config = without_locations(stage.config(), paths)  # content only: no data root
            self._hashes[name] = artifact_hash(name, config, inputs, data, self.code(name))
        return self._hashes[name]

    def code(self, name: str) -> dict[str, Any]:
        """What code computes stage ``name``: gce's stage code version and its plugins."""
        stage = self._stage(name)
        return {
            "gce_stage_version": stage.code_version,
            "plugins": plugin_code(self.loaded.registry, stage.components()),
        }

    def plugins(self, name: str) -> list[dict[str, Any]]:
        """Provenance of every component stage ``name`` runs (for ``artifact.json``)."""
        return plugin_records(self.loaded.registry, self._stage(name).components())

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
        """Return the stored artifact of stage ``name`` for this recipe, if it exists.

        Raises:
            DamagedArtifactError: It exists but does not match its manifest; the message names
                the ``gce fit ... --stage NAME --force`` that rebuilds it.
        """
        try:
            return self.store.get(name, self.artifact_hash(name))
        except DamagedArtifactError as error:
            command = shlex.join(
                ["gce", "fit", str(self.loaded.source), *self.loaded.overrides, "--stage", name]
            )
            raise error.with_fix(f"`{command} --force` rebuilds it") from None

    def resumable_run(self, name: str, strict: bool = False) -> Path | None:
        """The newest unfinished run directory of stage ``name``'s artifact with a ``last.ckpt``.

        Args:
            name: The stage.
            strict: Refuse a candidate whose ``run.json`` is unreadable (``--resume``: which
                run to continue must not be guessed) instead of passing over it.

        Raises:
            UserError: With ``strict``, a candidate's ``run.json`` is malformed.
        """
        digest = self.artifact_hash(name)
        stage_dir = self.runs_root / self.loaded.recipe.name / name
        candidates = [*stage_dir.glob(f"*-{digest[:6]}"), *stage_dir.glob(f"*-{digest[:6]}-*")]
        for run_dir in sorted(candidates, key=_started, reverse=True):
            try:
                record = json.loads((run_dir / RUN_RECORD).read_text())
                if not isinstance(record, dict):
                    raise ValueError(f"a JSON {type(record).__name__}, not an object")
            except FileNotFoundError:
                continue
            except (OSError, ValueError) as error:
                if strict:
                    raise UserError(
                        f"{run_dir / RUN_RECORD}: cannot read the run record ({error}); --resume "
                        f"cannot tell whether {run_dir} is a run of this artifact to continue. "
                        'Restore it ({"stage": ..., "hash": ..., "finished": false}), delete '
                        "that run directory, or run without --resume to start the stage afresh."
                    ) from error
                continue
            if (
                record.get("hash") == digest
                and not record.get("finished")
                and (run_dir / LAST_CHECKPOINT).is_file()
            ):
                return run_dir
        return None

    def run(
        self,
        only: Sequence[str] = (),
        force: bool = False,
        resume: bool = False,
        wait: bool = True,
    ) -> list[StageResult]:
        """Run the recipe's stages (or only the named ones) in pipeline order.

        Args:
            only: Stages to run; their inputs must already be in the store.
            force: Rerun stages whose artifact exists.
            resume: Continue a stage from the ``last.ckpt`` of its newest unfinished run
                directory (:meth:`resumable_run`) instead of starting it afresh (ignored
                with ``force``).
            wait: Wait while another process trains the same artifact; False raises
                :class:`~gce.pipeline.lock.LockHeldError` instead (``gce fit --no-wait``).

        Raises:
            UserError: A named stage is not in the recipe, or an input artifact is missing.
            LockHeldError: ``wait`` is False and another process trains a stage's artifact.
        """
        for name in only:
            if name not in self._stages:
                raise RecipeError(
                    f"--stage {name}: the recipe's stages are {', '.join(self._stages)}."
                )
        selected = [n for n in STAGE_NAMES if n in self._stages and (not only or n in only)]
        to_run = []
        for name in selected:
            with self._writing(name):  # hashing writes the store's fingerprint cache
                if force or self.artifact(name) is None:
                    to_run.append(name)
        for name in to_run:  # fail before stage 1 trains, not after stage 2
            self._stages[name].preflight()
        if to_run:
            self.check_data(to_run)
        results = []
        for name in selected:
            with self._writing(name):
                results.append(self._run_stage(name, force, resume, wait))
        return results

    @contextlib.contextmanager
    def _writing(self, stage: str) -> Iterator[None]:
        """Turn a failed write into the runs folder or the store into a user error."""
        try:
            yield
        except OSError as error:
            failure = self._storage_failure(error, stage)
            if failure is None:
                raise
            raise failure from error

    def check_data(self, stages: Sequence[str]) -> None:
        """Read the first frame of every scene of each split ``stages`` will read.

        The shape stages read the training split; the pose stage also validates and tests.
        A dataset plugin without a ``reader`` is not checked.

        Raises:
            DataError: A checked frame is unusable (see :func:`gce.data.frame_check.preflight`).
        """
        data = self.loaded.recipe.data
        if data is None:
            return
        reader = getattr(data.build(self.loaded.registry), "reader", None)
        if reader is None:
            return
        from gce.data.frame_check import preflight

        config = data.config
        splits = ["train"]
        if "pose" in stages:
            for key in ("val_split", "test_split"):
                split = getattr(config, key, None)
                splits += [split] if split else []
        preflight(reader, splits, skip_bad=bool(getattr(config, "skip_bad", False)))

    def _storage_failure(self, error: OSError, stage: str) -> UserError | None:
        """A failed write into the runs folder or the store as a user error, else None.

        A read-only file system, a full disk or a missing permission under ``paths.runs`` /
        ``paths.artifacts`` is where the recipe points, not a bug: the message names the
        folder and how to point the recipe elsewhere.
        """
        if error.errno not in WRITE_ERRNOS:
            return None
        folders = [self.store.root, self.runs_root]
        target = Path(error.filename).absolute() if error.filename else None
        folder = next((f for f in folders if target and target.is_relative_to(f.absolute())), None)
        if folder is None:
            if target is not None or error.errno not in (errno.ENOSPC, errno.EROFS):
                return None
            folder = self.runs_root
        # the store lies under paths.runs unless the recipe sets paths.artifacts
        own_store = self.loaded.recipe.paths.artifacts and folder == self.store.root
        key = "paths.artifacts" if own_store and folder != self.runs_root else "paths.runs"
        source = self.loaded.source
        fix = (
            f"Stage '{stage}' wrote no artifact (finished stages are kept). Free space or choose "
            f"a folder you can write to: `gce fit {source} {key}=/path/with/space`; `--resume` "
            "continues from the last checkpoint if one was written"
        )
        return write_failure(error, folder, f"write the '{stage}' run ({key})", fix)

    def _run_stage(
        self, name: str, force: bool, resume: bool = False, wait: bool = True
    ) -> StageResult:
        digest = self.artifact_hash(name)
        existing = None if force else self.artifact(name)  # --force replaces a damaged one
        if existing is not None:
            self.log(
                f"[{name}] skipped: artifact {digest} exists ({existing.path}); --force reruns it"
            )
            return StageResult(name, existing, True, None)
        if not is_rank_zero():  # DDP ranks > 0 follow rank 0, which holds the lock
            return self._train_stage(name, digest, force, resume)
        lock = artifact_lock(self.store.root, name, digest)
        with lock.hold(wait, log=lambda line: self.log(f"[{name}] {line}")):
            existing = None if force else self.artifact(name)  # the holder may have finished
            if existing is not None:
                self.log(
                    f"[{name}] reused: artifact {digest} was finished by the process this one "
                    f"waited for ({existing.path})"
                )
                return StageResult(name, existing, True, None)
            return self._train_stage(name, digest, force, resume)

    def _train_stage(self, name: str, digest: str, force: bool, resume: bool) -> StageResult:
        stage = self._stages[name]
        inputs = self.inputs(name)
        run_dir = None if force else self.resumable_run(name, strict=resume)
        if run_dir is not None and resume:
            resume_from = run_dir / LAST_CHECKPOINT
            check_checkpoint(resume_from)
            self.log(f"[{name}] resuming from {resume_from}")
            _keep_metrics_log(run_dir)
        else:
            if run_dir is not None:
                self.log(
                    f"[{name}] {run_dir} holds an unfinished run of this artifact; --resume "
                    "would continue it from its last checkpoint"
                )
            elif resume:
                self.log(f"[{name}] no checkpoint of artifact {digest} to resume; starting it")
            run_dir = _new_run_dir(self.runs_root / self.loaded.recipe.name / name, digest)
            resume_from = None
        self.loaded.save(run_dir)
        _write_run_record(run_dir, name, digest, finished=False)
        self.log(f"[{name}] running: artifact {digest}, logs in {run_dir}")
        record = {
            "recipe": str(self.loaded.source),
            "overrides": self.loaded.overrides,
            "run_dir": str(run_dir),
            "inputs": {dep: artifact.hash for dep, artifact in inputs.items()},
            "config": stage.config(),
            "code_version": stage.code_version,
            "plugins": self.plugins(name),
        }
        seed = stage.seed()
        # not part of the hash, yet it changes float results: say what the stage ran with
        record["torch_threads"] = _set_threads(self.loaded.recipe.trainer.threads)
        _seed_everything(seed)
        try:
            with self.store.write(name, digest, record) as tmp:
                context = StageContext(
                    self.loaded, tmp, inputs, run_dir, run_name(self.loaded), seed, self.log
                )
                extra = stage.run(dataclasses.replace(context, resume_from=resume_from))
                if extra:
                    record.update(extra)
        except Interrupted as interrupted:
            interrupted.stage, interrupted.run_dir = name, run_dir
            raise
        artifact = Artifact(name, digest, self.store.path(name, digest))  # its first reuse
        _write_run_record(run_dir, name, digest, finished=True)
        self.log(f"[{name}] done: {artifact.path}")
        return StageResult(name, artifact, False, run_dir)


def check_checkpoint(path: Path) -> None:
    """Refuse a truncated or corrupt ``last.ckpt`` before Lightning tries to restore it.

    torch writes checkpoints as zip archives, whose directory is at the end: a file cut short
    (a full disk, a copy interrupted) has none, which opening the archive finds at once.

    Raises:
        UserError: Naming the checkpoint and how to continue without it.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (OSError, zipfile.BadZipFile) as error:
        reason = str(error) or type(error).__name__
    else:
        if any(n.endswith("data.pkl") for n in names):
            return
        reason = "no data.pkl in the archive"
    raise UserError(
        f"{path}: the checkpoint to resume from is truncated or corrupt ({reason}). Delete it "
        f"(or its run directory {path.parent.parent}) and run `--resume` again to continue an "
        "older run or start the stage afresh, or run without --resume."
    )


def _new_run_dir(stage_dir: Path, digest: str) -> Path:
    """Create ``<stamp>-<hash[:6]>`` (``-2``, ``-3``... when a run started in the same second)."""
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    stage_dir.mkdir(parents=True, exist_ok=True)
    base, count = f"{stamp}-{digest[:6]}", 1
    while True:
        run_dir = stage_dir / (base if count == 1 else f"{base}-{count}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            count += 1


def _started(run_dir: Path) -> tuple[str, int]:
    """Sort key of run directories: start stamp, then the same-second counter."""
    parts = run_dir.name.split("-")  # <date>-<time>-<hash[:6]>[-<counter>]
    counter = int(parts[3]) if len(parts) > 3 and parts[3].isdigit() else 1
    return "-".join(parts[:2]), counter


def _keep_metrics_log(run_dir: Path) -> None:
    """Keep the interrupted part's ``metrics.csv`` (Lightning's CSV logger deletes it)."""
    log = run_dir / "metrics.csv"
    if log.is_file():
        parts = len(list(run_dir.glob("metrics-part*.csv")))
        with contextlib.suppress(FileNotFoundError):  # another DDP rank was first
            log.rename(run_dir / f"metrics-part{parts + 1}.csv")


def _write_run_record(run_dir: Path, stage: str, digest: str, finished: bool) -> None:
    record = {"stage": stage, "hash": digest, "finished": finished}
    (run_dir / RUN_RECORD).write_text(json.dumps(record))


def _set_threads(threads: int) -> int:
    """Set torch's intra-op thread count for the stage (0: leave its default); return it."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def _seed_everything(seed: int) -> None:
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
