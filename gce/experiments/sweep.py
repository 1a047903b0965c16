"""Grid sweeps over a recipe: one ``gce fit`` process per grid point, resumable, shared artifacts.

``gce sweep RECIPE key=a,b other=x,y --seeds 0,1`` (docs/experiments.md) expands Hydra-style comma
lists into their cartesian product, times the seeds. Every grid point's recipe is validated
in-process before anything launches, so a typo in a grid value fails at once, naming the
point's overrides. Each point then runs as its own process
(``python -m gce fit RECIPE overrides...``) with ``GCE_WANDB_GROUP`` set to the sweep name, so
all points share one wandb group (:mod:`gce.tasks.tracking`).

Seeds: ``--seeds S`` sets ``seed=S`` and the seed of the recipe's **last** stage
(``pose.seed=S`` for the GCE-Pose pipeline; :func:`default_seed_keys`). The upstream stages
keep their own seeds, so their artifacts (the shape stages, paper §3.2) hash the same for
every seed and are trained once per sweep by the content-addressed store
(:mod:`gce.pipeline.store`). ``--seed-keys`` changes the keys a seed sets.

Labels and names: a grid value may carry a label, ``LABEL:VALUE``
(``pose.fusion=key:{name: gce_key},value:{name: gce_value}``); the label starts with a
letter or ``_`` and the value follows the colon without a space (quote a value that must keep
such a prefix: ``'a:b'``). A point is named by its grid keys and value labels
(``pose.fusion=key+seed=0``); a value without a label shows as a short label of its own
(a component node as its ``name``, :func:`gce.pipeline.naming.value_label`), with a hash
suffix only where two values of one axis would otherwise look the same. That name is also
the point's run name (``GCE_RUN_NAME``) for loggers and wandb.

Resuming: a point is done when its last stage's artifact is in the store; rerunning the same
command skips done points and reruns the others; a point that was interrupted (or failed)
after it started is rerun with ``gce fit --resume``, so it continues from its last
epoch-boundary checkpoint. With ``--jobs N`` a point waits while a running point is still
training an upstream artifact it needs, so a shared artifact is never trained twice
concurrently. A point whose artifacts are locked by a live process (an orphan of an earlier
sweep, another ``gce fit``, a SLURM job; :mod:`gce.pipeline.lock`) is not started beside it:
the sweep waits for the lock, then reuses what that process finished.

Stopping: SIGINT / SIGTERM stop the sweep's running points (their whole process groups, with
SIGTERM: ``gce fit`` keeps its checkpoint), record them as ``interrupted`` and exit with 128 +
the signal number; a sweep killed outright takes its children with it
(:mod:`gce.experiments.launch`).

State lives in ``<paths.runs>/sweeps/<name>/``: ``sweep.json`` (grid, per-point status
pending / running / done / failed / interrupted, exit code, error tail, attempts, launcher and
job id, artifact hash and path per stage, wall time; rewritten atomically after every change)
and ``logs/<point>.log`` (each point's full output, one section per attempt).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import itertools
import json
import os
import re
import shlex
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gce.config.recipe import LoadedRecipe, load_recipe
from gce.errors import DataError, RecipeError, UserError
from gce.experiments.launch import (
    INTERRUPTED_CODES,
    Handle,
    Launcher,
    ThreadHandle,
    launch_subprocess,
)
from gce.pipeline import naming
from gce.pipeline.lock import FileLock, Holder, LockHeldError, artifact_lock
from gce.pipeline.manifest import DamagedArtifactError
from gce.pipeline.runner import RUN_NAME_ENV
from gce.tasks.interrupt import Interrupted, deferred, stop_on_signals

SWEEP_FILE = "sweep.json"
SWEEP_LOCK = ".sweep.lock"
"""Held by the ``gce sweep`` process coordinating a sweep (one coordinator per sweep)."""
LOGS_DIR = "logs"
ERROR_TAIL_LINES = 30
GROUP_ENV = "GCE_WANDB_GROUP"  # read by gce.tasks.tracking
STATUSES = ("pending", "running", "done", "failed", "interrupted")
_NAME_CHARS = re.compile(r"[^A-Za-z0-9._=+-]+")
_LABEL = re.compile(r"([A-Za-z_][A-Za-z0-9_.-]*):(?=\S)(.+)", re.DOTALL)
_CARRIED = (
    "status",
    "returncode",
    "error",
    "started",
    "finished",
    "wall_s",
    "artifacts",
    "attempts",
    "resumed",
    "launcher",
    "job_id",
)


# ----------------------------------------------------------------------------- grid
def split_values(text: str) -> list[str]:
    r"""Split a grid value list on top-level commas (not in ``[]``, ``{}``, ``()`` or quotes).

    ``a,b`` -> ``["a", "b"]``; ``[0,1],[2]`` -> ``["[0,1]", "[2]"]``; ``\,`` is a literal comma.
    """
    values: list[str] = []
    current: list[str] = []
    depth = 0
    quote: str | None = None
    escaped = False
    for char in text:
        if escaped:
            current.append(char if char == "," else "\\" + char)
            escaped = False
        elif char == "\\":
            escaped = True
        elif quote:
            current.append(char)
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
            current.append(char)
        elif char in "[{(":
            depth += 1
            current.append(char)
        elif char in "]})":
            depth -= 1
            current.append(char)
        elif char == "," and depth == 0:
            values.append("".join(current))
            current = []
        else:
            current.append(char)
    values.append("".join(current) + ("\\" if escaped else ""))
    return values


def parse_grid(arguments: Sequence[str]) -> tuple[list[str], dict[str, list[str]]]:
    """Split ``key=value`` arguments into fixed overrides and grid axes.

    Args:
        arguments: ``key=v`` (fixed, applied to every point), ``key=a,b,...`` (an axis) or
            ``~key`` (fixed: delete the node before the points' overrides, e.g. to replace a
            component whole: ``~pose.fusion 'pose.fusion={name: none, feature_dim: 128}'``).

    Returns:
        The fixed overrides and the axes (key -> values, in command-line order).

    Raises:
        RecipeError: An argument is not ``key=value``, a key repeats, or a value is empty.
    """
    fixed: list[str] = []
    axes: dict[str, list[str]] = {}
    seen: set[str] = set()
    for item in arguments:
        if item.startswith("~") and "=" not in item and len(item) > 1:
            fixed.append(item)
            continue
        key, sep, value = item.partition("=")
        if not sep or not key or key.startswith(("+", "~", "-")):
            raise RecipeError(
                f"sweep argument '{item}' is not of the form key=value, key=a,b,... or ~key "
                "(e.g. pose.fusion=gce_key,gce_value). Options such as --jobs go before it."
            )
        if key in seen:
            raise RecipeError(
                f"sweep argument '{item}': '{key}' is given twice; list all its values in one "
                f"argument ({key}=a,b)."
            )
        seen.add(key)
        values = split_values(value)
        if len(values) == 1:
            fixed.append(item)
            continue
        if any(v == "" for v in values):
            raise RecipeError(
                f"sweep argument '{item}': empty value in the list; remove the stray comma "
                "(write \\, for a literal comma)."
            )
        axes[key] = values
    return fixed, axes


def default_seed_keys(loaded: LoadedRecipe) -> list[str]:
    """The keys ``--seeds`` sets: the global ``seed`` and the last stage's ``<stage>.seed``."""
    return ["seed", f"{loaded.recipe.stages[-1]}.seed"]


def split_label(value: str) -> tuple[str | None, str]:
    """Split a grid value into its label and the value: ``key:{name: x}`` -> ``("key", ...)``.

    A label starts with a letter or ``_``, holds letters, digits, ``_ . -``, and is followed by
    ``:`` and the value without a space; anything else has no label (``{a: 1}``, ``'a:b'``,
    ``12:30``, ``a: b``).
    """
    match = _LABEL.fullmatch(value)
    return (match.group(1), match.group(2)) if match else (None, value)


def axis_labels(key: str, values: Sequence[str]) -> list[str]:
    """The label of each value of one axis: its own, else a short one, made unique by hash.

    Raises:
        RecipeError: Two values carry the same explicit label.
    """
    split = [split_label(v) for v in values]
    given = [label for label, _ in split if label is not None]
    repeated = sorted({label for label in given if given.count(label) > 1})
    if repeated:
        raise RecipeError(
            f"grid axis '{key}': the label '{repeated[0]}' is given to two values; give each "
            "value its own label (label:value)."
        )
    labels = [label or naming.value_label(value) for label, value in split]
    for index, ((label, value), shown) in enumerate(zip(split, labels, strict=True)):
        if label is None and labels.count(shown) > 1:
            labels[index] = f"{shown}-{naming.value_hash(value)}"
    return labels


def point_name(overrides: Sequence[str]) -> str:
    """A file-name-safe name for a grid point, from its overrides (``base`` when none).

    ``["pose.fusion={name: gce_key}", "seed=0"]`` -> ``pose.fusion=gce_key+seed=0``: each
    value shows as its short label (:func:`gce.pipeline.naming.value_label`); over-long names
    are cut and made unique with a hash of the overrides.
    """
    if not overrides:
        return "base"
    return naming.compact_name([naming.override_label(o) for o in overrides], overrides)


@dataclasses.dataclass(frozen=True)
class GridPoint:
    """One point of a sweep.

    Attributes:
        name: File-name-safe name from its grid keys and value labels (:func:`expand_grid`).
        overrides: This point's grid and seed overrides (the fixed ones come first at run time).
        seed: The seed this point sets, or None without ``--seeds``.
    """

    name: str
    overrides: tuple[str, ...]
    seed: int | None = None


def expand_grid(
    axes: Mapping[str, Sequence[str]], seeds: Sequence[int] = (), seed_keys: Sequence[str] = ()
) -> list[GridPoint]:
    """Return the cartesian product of the axes, times the seeds (seeds vary fastest).

    Args:
        axes: Key -> values.
        seeds: Seeds; each sets every key in ``seed_keys``. Empty: no seed overrides.
        seed_keys: Keys a seed sets (e.g. ``["seed", "pose.seed"]``).

    Raises:
        RecipeError: A grid key is also a seed key, a label repeats, or two points get the
            same name.
    """
    clash = sorted(set(axes) & set(seed_keys)) if seeds else []
    if clash:
        raise RecipeError(
            f"'{clash[0]}' is both a grid axis and set by --seeds (seed keys: "
            f"{', '.join(seed_keys)}); use one of them."
        )
    keys = list(axes)
    labelled = {
        k: list(zip(axis_labels(k, axes[k]), (split_label(v)[1] for v in axes[k]), strict=True))
        for k in keys
    }
    points = []
    for combination in itertools.product(*(labelled[k] for k in keys)):
        pairs = list(zip(keys, combination, strict=True))
        grid = [f"{k}={value}" for k, (_, value) in pairs]
        shown = [f"{naming.safe(k)}={label}" for k, (label, _) in pairs]
        seed_options: list[int | None] = list(seeds) if seeds else [None]
        for seed in seed_options:
            extra = [] if seed is None else [f"{k}={seed}" for k in seed_keys]
            parts = shown if seed is None else [*shown, f"seed={seed}"]
            name = naming.compact_name(parts, [*grid, *extra]) if parts else "base"
            points.append(GridPoint(name, (*grid, *extra), seed))
    names = [p.name for p in points]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise RecipeError(
            f"grid points share the name '{duplicates[0]}' (a value is repeated, or two values "
            "differ only in characters not allowed in file names); make the values distinct."
        )
    return points


def parse_seeds(text: str | None) -> list[int]:
    """Parse ``--seeds 0,1,2`` into integers.

    Raises:
        UserError: A seed is not an integer, or one repeats.
    """
    if not text:
        return []
    try:
        seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise UserError(
            f"--seeds {text}: seeds must be integers separated by commas (e.g. --seeds 0,1,2)."
        ) from None
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {text}: a seed is repeated.")
    return seeds


# ----------------------------------------------------------------------------- launching
# the local launcher lives in gce.experiments.launch; these names are re-exported here
__all__ = ["Handle", "Launcher", "Sweep", "ThreadHandle", "launch_subprocess"]


# ----------------------------------------------------------------------------- sweep
def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def _tail(path: Path, lines: int = ERROR_TAIL_LINES) -> str:
    if not path.is_file():
        return ""
    return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])


def read_state(path: Path) -> dict[str, Any]:
    """Read and check a ``sweep.json``.

    Raises:
        UserError: The file is unreadable, truncated, or not a ``gce sweep`` state (says
            what, where, and how to rebuild it).
    """
    fix = (
        f"If it belongs to a gce sweep, delete it and rerun that `gce sweep` command: the state "
        f"is rebuilt and finished points are found in the artifact store (nothing is retrained); "
        f"otherwise move it out of {path.parent}."
    )
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise UserError(f"{path} is not a gce sweep state file (not UTF-8 text). {fix}") from None
    except json.JSONDecodeError as error:
        raise UserError(
            f"{path} is not valid JSON ({error.msg} at line {error.lineno}, column "
            f"{error.colno}; truncated?). {fix}"
        ) from None
    except OSError as error:
        raise UserError(f"{path} cannot be read ({error.strerror}). {fix}") from None
    problem = None
    if not isinstance(state, dict):
        problem = f"it holds a JSON {type(state).__name__}, not an object"
    elif not isinstance(state.get("grid"), dict):
        problem = "it has no 'grid' object"
    elif not isinstance(state.get("points"), list):
        problem = "it has no 'points' list"
    else:
        for index, point in enumerate(state["points"]):
            if not isinstance(point, dict):
                problem = f"points[{index}] is not a point record"
            elif point.get("status", "pending") not in STATUSES:
                problem = f"points[{index}] has status {point.get('status')!r}"
            elif not isinstance(point.get("artifacts", {}), dict):
                problem = f"points[{index}].artifacts is not an object"
            if problem:
                break
    if problem:
        raise UserError(f"{path} is not a gce sweep state file: {problem}. {fix}")
    return state


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` through a temporary sibling and an atomic rename."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(temporary, path)


class Sweep:
    """A validated grid over one recipe, with its state directory.

    Args:
        recipe: The recipe file.
        arguments: ``key=value`` (fixed) and ``key=a,b`` (axis) arguments.
        seeds: Seeds (each sets every key in ``seed_keys``).
        name: Sweep name (default: recipe name + a hash of the grid, so the same command
            finds the same sweep again).
        seed_keys: Keys a seed sets (default :func:`default_seed_keys`).
        log: Console printer.

    Raises:
        RecipeError: The grid is malformed, or a point's recipe does not validate (every
            failing point is listed with its overrides).
        UserError: ``sweep.json`` of that name holds a different grid.
    """

    def __init__(
        self,
        recipe: str | Path,
        arguments: Sequence[str] = (),
        seeds: Sequence[int] = (),
        name: str | None = None,
        seed_keys: Sequence[str] | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        self.recipe = Path(recipe)
        self.log = log
        self.fixed, self.axes = parse_grid(arguments)
        base = load_recipe(self.recipe, self.fixed)
        self.seeds = list(seeds)
        self.seed_keys = list(seed_keys) if seed_keys else default_seed_keys(base)
        fixed_keys = {o.partition("=")[0] for o in self.fixed}
        clash = sorted(fixed_keys & set(self.seed_keys)) if self.seeds else []
        if clash:
            raise RecipeError(
                f"'{clash[0]}' is both a fixed override and set by --seeds; drop one of them."
            )
        self.points = expand_grid(self.axes, self.seeds, self.seed_keys)
        self.final_stage = base.recipe.stages[-1]
        self.loaded = self._validate()
        self.name = name or f"{base.recipe.name}-{self._grid_digest()}"
        if _NAME_CHARS.search(self.name) or self.name.startswith("."):
            raise UserError(
                f"--name {self.name}: use letters, digits and . _ = + - only (it names a folder)."
            )
        self.directory = Path(base.recipe.paths.runs) / "sweeps" / self.name
        self._pipelines: dict[str, Any] = {}
        self.state = self._initial_state()

    def _validate(self) -> dict[str, LoadedRecipe]:
        loaded: dict[str, LoadedRecipe] = {}
        problems: dict[str, list[str]] = {}
        for point in self.points:
            try:
                loaded[point.name] = load_recipe(self.recipe, self.overrides(point))
            except UserError as error:
                problems.setdefault(str(error), []).append(" ".join(point.overrides))
        if problems:
            count = sum(len(v) for v in problems.values())
            blocks = []
            for message, where in problems.items():
                shown = "; ".join(where[:3]) + (
                    f"; ... ({len(where) - 3} more)" if len(where) > 3 else ""
                )
                blocks.append(f"grid point(s) {shown}:\n{message}")
            raise RecipeError(
                f"{count} of {len(self.points)} grid points do not validate; nothing was "
                "launched.\n" + "\n".join(blocks)
            )
        return loaded

    def _grid_digest(self) -> str:
        return hashlib.sha256(json.dumps(self._grid()).encode()).hexdigest()[:8]

    def _grid(self) -> dict[str, Any]:
        return {
            "recipe": str(self.recipe.resolve()),
            "fixed": self.fixed,
            "axes": self.axes,
            "seeds": self.seeds,
            "seed_keys": self.seed_keys,
        }

    def overrides(self, point: GridPoint) -> list[str]:
        """Return every override of a point: the fixed ones, then its grid and seed values."""
        return [*self.fixed, *point.overrides]

    # ------------------------------------------------------------------ state
    @property
    def state_path(self) -> Path:
        """``<runs>/sweeps/<name>/sweep.json``."""
        return self.directory / SWEEP_FILE

    def log_path(self, point: GridPoint) -> Path:
        """``<runs>/sweeps/<name>/logs/<point>.log``."""
        return self.directory / LOGS_DIR / f"{point.name}.log"

    def _initial_state(self) -> dict[str, Any]:
        previous: dict[str, Any] = {}
        created = _now()
        if self.state_path.is_file():
            stored = read_state(self.state_path)
            if stored.get("grid") != self._grid():
                raise UserError(
                    f"sweep '{self.name}' in {self.directory} was started with a different "
                    f"grid ({json.dumps(stored.get('grid'))}). Pick another --name, or delete "
                    "that folder to start over."
                )
            previous = {p.get("name"): p for p in stored["points"]}
            created = stored.get("created", created)
        points = []
        for point in self.points:
            entry: dict[str, Any] = {
                "name": point.name,
                "overrides": list(point.overrides),
                "seed": point.seed,
                "status": "pending",
                "returncode": None,
                "error": None,
                "log": str(self.log_path(point)),
                "started": None,
                "finished": None,
                "wall_s": None,
                "artifacts": {},
                "attempts": 0,
                "resumed": False,
                "launcher": None,
                "job_id": None,
            }
            old = previous.get(point.name, {})
            entry.update({k: old[k] for k in _CARRIED if k in old})
            points.append(entry)
        return {
            "name": self.name,
            "grid": self._grid(),
            "final_stage": self.final_stage,
            "command": self.command(),
            "created": created,
            "updated": _now(),
            "points": points,
        }

    def command(self) -> str:
        """The ``gce sweep`` command line that recreates this sweep."""
        parts = ["gce", "sweep", str(self.recipe), *self.fixed]
        parts += [f"{k}={','.join(v)}" for k, v in self.axes.items()]
        if self.seeds:
            parts += ["--seeds", ",".join(map(str, self.seeds))]
        return shlex.join([*parts, "--name", self.name])

    def entry(self, point: GridPoint) -> dict[str, Any]:
        """Return the point's mutable record in :attr:`state`."""
        return self.state["points"][self.points.index(point)]

    def save(self) -> None:
        """Write ``sweep.json`` atomically."""
        self.directory.mkdir(parents=True, exist_ok=True)
        self.state["updated"] = _now()
        write_json_atomic(self.state_path, self.state)

    # ------------------------------------------------------------------ artifacts
    def _pipeline(self, point: GridPoint) -> Any:
        """The point's :class:`~gce.pipeline.runner.Pipeline`, built once.

        Building the first one prepares the data (e.g. generates SynthCat when the recipe
        asks), so that happens once here, before any point runs, instead of racing in
        concurrent points. Hashes that failed (data missing) are recomputed on the next call.
        """
        from gce.pipeline.runner import Pipeline

        if point.name not in self._pipelines:
            log = self.log if not self._pipelines else (lambda _: None)
            self._pipelines[point.name] = Pipeline(self.loaded[point.name], log=log)
        return self._pipelines[point.name]

    def artifacts(self, point: GridPoint) -> dict[str, dict[str, str]] | None:
        """Return ``{stage: {hash, path}}`` of the point's stored artifacts, or None if unknown.

        None means the hashes cannot be computed yet (the data does not exist).
        """
        try:
            pipeline = self._pipeline(point)
            found: dict[str, dict[str, str]] = {}
            for stage in self.loaded[point.name].recipe.stages:
                try:
                    artifact = pipeline.artifact(stage)
                except DamagedArtifactError:  # the point runs and reports it with its fix
                    continue
                if artifact is not None:
                    found[stage] = {"hash": artifact.hash, "path": str(artifact.path.resolve())}
            return found
        except DataError:
            return None

    def upstream(self, point: GridPoint) -> set[tuple[str, str]] | None:
        """The (stage, hash) pairs the point needs before its last stage, or None if unknown."""
        try:
            pipeline = self._pipeline(point)
            stages = self.loaded[point.name].recipe.stages[:-1]
            return {(s, pipeline.artifact_hash(s)) for s in stages}
        except DataError:
            return None

    def is_done(self, point: GridPoint) -> bool:
        """Whether the point's last-stage artifact is in the store."""
        found = self.artifacts(point)
        return found is not None and self.final_stage in found

    def holder(self, point: GridPoint) -> tuple[str, Holder] | None:
        """A live process holding the lock of one of the point's artifacts, or None.

        Returns:
            ``(stage, holder)`` of the first locked stage whose artifact is not stored yet.
        """
        try:
            pipeline = self._pipeline(point)
            for stage in self.loaded[point.name].recipe.stages:
                digest = pipeline.artifact_hash(stage)
                if pipeline.store.has(stage, digest):
                    continue
                found = artifact_lock(pipeline.store.root, stage, digest).live_holder()
                if found is not None:
                    return stage, found
        except DataError:
            return None
        return None

    # ------------------------------------------------------------------ running
    def run(self, jobs: int = 1, launcher: Launcher | None = None, poll_s: float = 0.2) -> int:
        """Run every point that is not done, ``jobs`` at a time; return how many did not finish.

        Args:
            jobs: Points running at once.
            launcher: Starts one point (default :func:`launch_subprocess`: a ``gce fit``
                process). A launcher with a ``launch_many(requests)`` method gets the points
                that can start together in one call (a SLURM job array).
            poll_s: Seconds between checks of the running points.

        Returns:
            The number of points that failed or were interrupted (0: all done).

        Raises:
            Interrupted: SIGINT / SIGTERM arrived; the running points were stopped and are
                recorded as ``interrupted`` (rerunning resumes them).
            UserError: Another live ``gce sweep`` coordinates this sweep (its lock file
                ``.sweep.lock`` in the sweep directory is held).
        """
        if jobs < 1:
            raise UserError(f"--jobs {jobs}: run at least one point at a time (--jobs 1).")
        self.directory.mkdir(parents=True, exist_ok=True)
        lock = FileLock(self.directory / SWEEP_LOCK, f"sweep {self.name}")
        try:
            lock.acquire(wait=False, log=self.log)
        except LockHeldError:
            holder = lock.live_holder()
            who = holder.describe() if holder else "another process"
            raise UserError(
                f"sweep '{self.name}' is already being run by another gce sweep ({who}; lock "
                f"file {lock.path}); two coordinators would overwrite each other's "
                f"{SWEEP_FILE}. Wait for it to finish, or stop it (its points are recorded as "
                "interrupted and resume on the next run). If that process is gone on another "
                f"host, its lock is taken over once it is {lock.stale_after_s:.0f} s old."
            ) from None
        try:
            return self._run(jobs, launcher or launch_subprocess, poll_s)
        finally:
            lock.release()

    def _run(self, jobs: int, launcher: Launcher, poll_s: float) -> int:
        pending = []
        for point in self.points:
            entry = self.entry(point)
            if self.is_done(point):
                entry.update(status="done", artifacts=self.artifacts(point) or {})
                self.log(
                    f"[sweep] {point.name}: done, skipped ({self.final_stage} artifact exists)"
                )
                continue
            if entry["status"] == "running":  # the sweep that ran it died without a word
                entry.update(
                    status="interrupted",
                    error="the sweep that ran this point stopped before it ended",
                )
            elif entry["status"] == "done":  # its artifact was deleted since
                entry.update(status="pending")
            entry["artifacts"] = self.artifacts(point) or {}
            pending.append(point)
        self.save()
        if pending:
            self.log(
                f"[sweep] {self.name}: {len(pending)} of {len(self.points)} points to run, "
                f"{jobs} at a time; state in {self.state_path}"
            )
            self._log_upstream(pending)
        running: dict[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]] = {}
        env = {**os.environ, GROUP_ENV: self.name}
        waiting_told: set[tuple[str, str]] = set()
        try:
            with stop_on_signals():
                while pending or running:
                    for point, (handle, start, _) in list(running.items()):
                        code = handle.poll()
                        if code is not None:
                            with deferred():  # a signal waits until the state is recorded
                                del running[point]
                                self._finish(point, code, time.monotonic() - start)
                    ready = self._ready(pending, running, jobs, waiting_told)
                    if ready:
                        with deferred():  # every started point is in `running` to be stopped
                            self._launch(ready, launcher, env, running)
                    if pending or running:
                        time.sleep(poll_s)
        except BaseException as stop:  # a signal, or an error of the sweep itself
            self._stop(running, stop)
            raise
        return sum(1 for e in self.state["points"] if e["status"] in ("failed", "interrupted"))

    def _ready(
        self,
        pending: list[GridPoint],
        running: Mapping[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]],
        jobs: int,
        told: set[tuple[str, str]],
    ) -> list[GridPoint]:
        """Take from ``pending`` the points that can start now (done ones are recorded)."""
        ready: list[GridPoint] = []
        busy: set[tuple[str, str]] = set()
        for _, _, needs in running.values():
            if needs is None:  # unknown needs (data not there yet): it runs alone
                return ready
            busy |= needs
        for point in list(pending):
            if len(running) + len(ready) >= jobs:
                break
            needs = self.upstream(point)
            if needs is None:
                if not running and not ready:
                    pending.remove(point)
                    ready.append(point)
                    break
                continue
            store = self._pipeline(point).store
            if {(s, d) for s, d in needs & busy if not store.has(s, d)}:
                continue
            locked = self.holder(point)
            if locked is not None:
                stage, holder = locked
                if (point.name, holder.token) not in told:
                    told.add((point.name, holder.token))
                    self.log(
                        f"[sweep] {point.name}: not started: its {stage} artifact is being "
                        f"trained by another process ({holder.describe()}; an earlier sweep's "
                        "point, a gce fit or a job); waiting for it"
                    )
                continue
            pending.remove(point)
            if self.is_done(point):  # the process we waited for finished it
                self.entry(point).update(
                    status="done", artifacts=self.artifacts(point) or {}, error=None
                )
                self.log(f"[sweep] {point.name}: done by the process it waited for; reused")
                self.save()
                continue
            ready.append(point)
            busy |= needs
        return ready

    def fit_arguments(self, point: GridPoint) -> list[str]:
        """The ``gce fit`` arguments of a point: overrides, and ``--resume`` on a rerun.

        A point that started before and did not finish (interrupted, failed) continues from
        its last epoch-boundary checkpoint; without one, ``gce fit --resume`` starts afresh.
        """
        arguments = self.overrides(point)
        if self.entry(point)["status"] in ("interrupted", "failed"):
            arguments.append("--resume")
        return arguments

    def _launch(
        self,
        points: Sequence[GridPoint],
        launcher: Launcher,
        env: Mapping[str, str],
        running: dict[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]],
    ) -> None:
        requests = []
        for point in points:
            log_path = self.log_path(point)
            log_path.parent.mkdir(parents=True, exist_ok=True)
            point_env = {**env, RUN_NAME_ENV: point.name}
            requests.append((self.recipe, self.fit_arguments(point), log_path, point_env))
        kind = getattr(launcher, "name", "local")
        many = getattr(launcher, "launch_many", None)
        try:
            if many is not None:
                handles = list(many(requests))
                for point, handle, request in zip(points, handles, requests, strict=True):
                    self._started(point, handle, request, kind, running)
            else:
                for point, request in zip(points, requests, strict=True):
                    self._started(point, launcher(*request), request, kind, running)
        finally:
            self.save()

    def _started(
        self,
        point: GridPoint,
        handle: Handle,
        request: tuple[Path, list[str], Path, Mapping[str, str]],
        kind: str,
        running: dict[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]],
    ) -> None:
        """Record a launched point as running."""
        entry = self.entry(point)
        resumed = "--resume" in request[1]
        entry.update(
            status="running",
            started=_now(),
            finished=None,
            returncode=None,
            error=None,
            attempts=int(entry.get("attempts") or 0) + 1,
            resumed=resumed,
            launcher=kind,
            job_id=getattr(handle, "job_id", None),
        )
        running[point] = (handle, time.monotonic(), self.upstream(point))
        how = "resuming" if resumed else "running"
        job = f" (job {entry['job_id']})" if entry["job_id"] else ""
        self.log(f"[sweep] {point.name}: {how}{job}, log {request[2]}")

    def _stop(
        self,
        running: Mapping[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]],
        stop: BaseException,
    ) -> None:
        """Stop every running point and record it as interrupted."""
        if isinstance(stop, Interrupted):
            name = stop.signal_name
        elif isinstance(stop, KeyboardInterrupt):
            name = "SIGINT"
        else:
            name = f"an error of the sweep ({type(stop).__name__}: {stop})"
        if running:
            self.log(f"[sweep] {name}: stopping {len(running)} running point(s)")
        for handle, _, _ in running.values():  # signal them all first, then wait for each
            with contextlib.suppress(Exception):
                getattr(handle, "signal", lambda: None)()
        for point, (handle, start, _) in running.items():
            with contextlib.suppress(Exception):
                handle.terminate()
            self.entry(point).update(
                status="interrupted",
                finished=_now(),
                wall_s=round(time.monotonic() - start, 2),
                returncode=handle.poll(),
                error=f"interrupted by {name} (the sweep was stopped)",
            )
        self.save()

    def _log_upstream(self, pending: Sequence[GridPoint]) -> None:
        """Say how many upstream artifacts the pending points share (each is trained once)."""
        needed: dict[str, set[str]] = {}
        stored: dict[str, set[str]] = {}
        for point in pending:
            needs = self.upstream(point)
            if needs is None:
                self.log("[sweep] upstream artifacts: known once the data exists")
                return
            store = self._pipeline(point).store
            for stage, digest in needs:
                target = stored if store.has(stage, digest) else needed
                target.setdefault(stage, set()).add(digest)
        for stage in self.loaded[pending[0].name].recipe.stages[:-1]:
            train, reuse = len(needed.get(stage, ())), len(stored.get(stage, ()))
            self.log(
                f"[sweep] {stage}: {train} artifact(s) to train, {reuse} reused, "
                f"shared by {len(pending)} point(s)"
            )

    def _finish(self, point: GridPoint, code: int, seconds: float) -> None:
        entry = self.entry(point)
        found = self.artifacts(point) or {}
        done = code == 0 and self.final_stage in found
        interrupted = not done and code in INTERRUPTED_CODES
        entry.update(
            status="done" if done else "interrupted" if interrupted else "failed",
            returncode=code,
            finished=_now(),
            wall_s=round(seconds, 2),
            artifacts=found,
            error=None,
        )
        if not done:
            tail = _tail(self.log_path(point))
            if code == 0:
                tail = f"exited 0 but wrote no {self.final_stage} artifact\n{tail}"
            entry["error"] = tail
            last = tail.splitlines()[-1] if tail else ""
            what = "INTERRUPTED (rerun resumes it)" if interrupted else "FAILED"
            self.log(
                f"[sweep] {point.name}: {what} (exit {code}) after {seconds:.1f} s: {last} "
                f"(full log: {self.log_path(point)})"
            )
        else:
            self.log(f"[sweep] {point.name}: done in {seconds:.1f} s")
        self.save()
