"""Grid sweeps over a recipe: one ``gce fit`` process per grid point, resumable, shared artifacts.

``gce sweep RECIPE key=a,b other=x,y --seeds 0,1`` (issue 8 §2) expands Hydra-style comma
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

Resuming: a point is done when its last stage's artifact is in the store; rerunning the same
command skips done points and retries failed ones. With ``--jobs N`` a point waits while a
running point is still training an upstream artifact it needs, so a shared artifact is never
trained twice concurrently.

State lives in ``<paths.runs>/sweeps/<name>/``: ``sweep.json`` (grid, per-point status
pending / running / done / failed, exit code, error tail, artifact hash and path per stage,
wall time; rewritten atomically after every change) and ``logs/<point>.log`` (each point's
full output).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import itertools
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from gce.config.recipe import LoadedRecipe, load_recipe
from gce.errors import DataError, RecipeError, UserError
from gce.pipeline.manifest import DamagedArtifactError

SWEEP_FILE = "sweep.json"
LOGS_DIR = "logs"
ERROR_TAIL_LINES = 30
GROUP_ENV = "GCE_WANDB_GROUP"  # read by gce.tasks.tracking
_NAME_CHARS = re.compile(r"[^A-Za-z0-9._=+-]+")
_MAX_NAME = 100
_CARRIED = ("status", "returncode", "error", "started", "finished", "wall_s", "artifacts")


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


def point_name(overrides: Sequence[str]) -> str:
    """A file-name-safe name for a grid point, from its overrides (``base`` when none).

    ``["pose.fusion=gce_key", "seed=0"]`` -> ``pose.fusion=gce_key+seed=0`` (a point's seed
    appears once as ``seed=S`` whichever keys it sets); over-long names
    are cut and made unique with a hash of the overrides.
    """
    if not overrides:
        return "base"
    name = "+".join(_NAME_CHARS.sub("_", o) for o in overrides)
    if len(name) > _MAX_NAME:
        digest = hashlib.sha256("\0".join(overrides).encode()).hexdigest()[:8]
        name = f"{name[: _MAX_NAME - 9]}-{digest}"
    return name


@dataclasses.dataclass(frozen=True)
class GridPoint:
    """One point of a sweep.

    Attributes:
        name: File-name-safe name (:func:`point_name` of ``overrides``).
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
        RecipeError: A grid key is also a seed key, or two points get the same name.
    """
    clash = sorted(set(axes) & set(seed_keys)) if seeds else []
    if clash:
        raise RecipeError(
            f"'{clash[0]}' is both a grid axis and set by --seeds (seed keys: "
            f"{', '.join(seed_keys)}); use one of them."
        )
    keys = list(axes)
    points = []
    for combination in itertools.product(*(axes[k] for k in keys)):
        grid = [f"{k}={v}" for k, v in zip(keys, combination, strict=True)]
        for seed in seeds or [None]:
            extra = [] if seed is None else [f"{k}={seed}" for k in seed_keys]
            label = grid if seed is None else [*grid, f"seed={seed}"]
            points.append(GridPoint(point_name(label), (*grid, *extra), seed))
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
class Handle(Protocol):
    """A launched grid point: ``poll()`` returns None while it runs, then its exit code."""

    def poll(self) -> int | None:
        """Return the exit code, or None while running."""

    def terminate(self) -> None:
        """Ask it to stop."""


Launcher = Callable[[Path, Sequence[str], Path, Mapping[str, str]], Handle]
"""``launch(recipe, overrides, log_path, env) -> Handle``."""


class _Process:
    """A ``gce fit`` child process writing its stdout and stderr into a log file."""

    def __init__(self, command: list[str], log_path: Path, env: Mapping[str, str]) -> None:
        self._log = log_path.open("w", encoding="utf-8")
        self._log.write(f"$ {' '.join(command)}\n")
        self._log.flush()
        self._process = subprocess.Popen(
            command, stdout=self._log, stderr=subprocess.STDOUT, env=dict(env)
        )

    def poll(self) -> int | None:
        code = self._process.poll()
        if code is not None and not self._log.closed:
            self._log.close()
        return code

    def terminate(self) -> None:
        self._process.terminate()
        try:
            self._process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._process.kill()
        self.poll()


def launch_subprocess(
    recipe: Path, overrides: Sequence[str], log_path: Path, env: Mapping[str, str]
) -> Handle:
    """Start ``python -m gce fit RECIPE overrides...`` (the default launcher)."""
    command = [sys.executable, "-m", "gce", "fit", str(recipe), *overrides]
    return _Process(command, log_path, env)


class ThreadHandle:
    """Runs ``target() -> exit code`` in a thread (an in-process launcher for tests, notebooks).

    Args:
        target: Returns the exit code; an exception counts as exit code 1.
    """

    def __init__(self, target: Callable[[], int]) -> None:
        self._code: int | None = None

        def body() -> None:
            try:
                self._code = int(target())
            except BaseException:
                self._code = 1

        self._thread = threading.Thread(target=body, daemon=True)
        self._thread.start()

    def poll(self) -> int | None:
        """Return the exit code once the thread ended."""
        return None if self._thread.is_alive() else self._code

    def terminate(self) -> None:
        """Threads cannot be stopped; wait for it."""
        self._thread.join()


# ----------------------------------------------------------------------------- sweep
def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def _tail(path: Path, lines: int = ERROR_TAIL_LINES) -> str:
    if not path.is_file():
        return ""
    return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])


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
            stored = json.loads(self.state_path.read_text(encoding="utf-8"))
            if stored.get("grid") != self._grid():
                raise UserError(
                    f"sweep '{self.name}' in {self.directory} was started with a different "
                    f"grid ({json.dumps(stored.get('grid'))}). Pick another --name, or delete "
                    "that folder to start over."
                )
            previous = {p["name"]: p for p in stored.get("points", [])}
            created = stored.get("created", created)
        points = []
        for point in self.points:
            entry = {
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
        return " ".join(parts)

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
            found = {}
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

    # ------------------------------------------------------------------ running
    def run(self, jobs: int = 1, launcher: Launcher | None = None, poll_s: float = 0.2) -> int:
        """Run every point that is not done, ``jobs`` at a time; return the number that failed.

        Args:
            jobs: Points running at once.
            launcher: Starts one point (default :func:`launch_subprocess`: a ``gce fit``
                process).
            poll_s: Seconds between checks of the running points.
        """
        if jobs < 1:
            raise UserError(f"--jobs {jobs}: run at least one point at a time (--jobs 1).")
        pending = []
        for point in self.points:
            entry = self.entry(point)
            if self.is_done(point):
                entry.update(status="done", artifacts=self.artifacts(point) or {})
                self.log(
                    f"[sweep] {point.name}: done, skipped ({self.final_stage} artifact exists)"
                )
            else:
                if entry["status"] in ("done", "running"):  # artifact deleted, or a crashed sweep
                    entry.update(status="pending", artifacts=self.artifacts(point) or {})
                pending.append(point)
        self.save()
        if pending:
            self.log(
                f"[sweep] {self.name}: {len(pending)} of {len(self.points)} points to run, "
                f"{jobs} at a time; state in {self.state_path}"
            )
            self._log_upstream(pending)
        launcher = launcher or launch_subprocess
        running: dict[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]] = {}
        env = {**os.environ, GROUP_ENV: self.name}
        try:
            while pending or running:
                for point, (handle, start, _) in list(running.items()):
                    code = handle.poll()
                    if code is not None:
                        del running[point]
                        self._finish(point, code, time.monotonic() - start)
                while pending and len(running) < jobs:
                    point = self._next(pending, running)
                    if point is None:
                        break
                    pending.remove(point)
                    running[point] = self._launch(point, launcher, env)
                if running:
                    time.sleep(poll_s)
        except KeyboardInterrupt:
            for point, (handle, _, _) in running.items():
                handle.terminate()
                self.entry(point).update(status="pending", error="interrupted")
            self.save()
            raise
        failed = [e for e in self.state["points"] if e["status"] == "failed"]
        return len(failed)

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

    def _next(
        self,
        pending: list[GridPoint],
        running: Mapping[GridPoint, tuple[Handle, float, set[tuple[str, str]] | None]],
    ) -> GridPoint | None:
        """The first pending point that does not wait on an upstream artifact being trained."""
        busy: set[tuple[str, str]] = set()
        for _, _, needs in running.values():
            if needs is None:  # unknown needs (data not there yet): it runs alone
                return None
            busy |= needs
        for point in pending:
            needs = self.upstream(point)
            if needs is None:
                if not running:
                    return point
                continue
            store = self._pipeline(point).store
            waiting = {(s, d) for s, d in needs & busy if not store.has(s, d)}
            if not waiting:
                return point
        return None

    def _launch(
        self, point: GridPoint, launcher: Launcher, env: Mapping[str, str]
    ) -> tuple[Handle, float, set[tuple[str, str]] | None]:
        log_path = self.log_path(point)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        needs = self.upstream(point)
        handle = launcher(self.recipe, self.overrides(point), log_path, env)
        self.entry(point).update(
            status="running", started=_now(), finished=None, returncode=None, error=None
        )
        self.save()
        self.log(f"[sweep] {point.name}: running, log {log_path}")
        return handle, time.monotonic(), needs

    def _finish(self, point: GridPoint, code: int, seconds: float) -> None:
        entry = self.entry(point)
        found = self.artifacts(point) or {}
        done = code == 0 and self.final_stage in found
        entry.update(
            status="done" if done else "failed",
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
            self.log(
                f"[sweep] {point.name}: FAILED (exit {code}) after {seconds:.1f} s: {last} "
                f"(full log: {self.log_path(point)})"
            )
        else:
            self.log(f"[sweep] {point.name}: done in {seconds:.1f} s")
        self.save()
