"""Sweep points as SLURM jobs through submitit (``gce sweep --launcher slurm``).

When a sweep outgrows one machine its points run on the cluster's job engine, not on a
scheduler of ours: :class:`SubmititLauncher` submits each point as a job (points that can
start together go in one call, so submitit makes them a job array whose parallelism the
preset bounds). The sweep process stays the coordinator, as with the local launcher
(:mod:`gce.experiments.sweep`): it polls the jobs, builds shared upstream artifacts before
the points that depend on them are submitted, skips finished points and resubmits a failed or
interrupted one with ``gce fit --resume``. Points coordinate through the shared filesystem
only: the artifact store and its lock files (:mod:`gce.pipeline.lock`).

A job runs ``python -m gce fit RECIPE ARGS...`` as a child (:class:`FitJob`) and appends its
output to the point's log. On preemption or time-out SLURM signals the job ahead of time;
submitit then calls :meth:`FitJob.checkpoint`, which requeues the same point with
``--resume`` (the killed ``gce fit`` keeps its epoch-boundary checkpoint).

The partition, GPUs, time and array parallelism come from a launcher preset, a YAML file
with one ``slurm:`` section (``recipes/launcher/slurm.yaml``; the fields are those of
:class:`SlurmConfig`). ``executor: local`` runs the same jobs through submitit's local
executor on this machine (how the tests exercise it, and a way to try a preset). submitit is
an optional dependency (``pip install 'gce[slurm]'``), imported only here.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from gce.errors import UserError
from gce.experiments.launch import STOP_TIMEOUT_S, Handle, ProcessHandle, fit_command

EXECUTORS = ("slurm", "local")


@dataclasses.dataclass(frozen=True)
class SlurmConfig:
    """A launcher preset: the ``slurm:`` section of ``recipes/launcher/*.yaml``.

    Attributes:
        executor: ``slurm`` (sbatch) or ``local`` (submitit's local executor, this machine).
        partition: SLURM partition (None: the cluster's default).
        account: SLURM account to charge, or None.
        qos: Quality of service, or None.
        constraint: Node feature constraint (e.g. ``a100``), or None.
        nodes: Nodes per point (more than 1 with ``extends: trainer/slurm.yaml``).
        tasks_per_node: Tasks per node; one per GPU under DDP.
        gpus_per_node: GPUs per node.
        cpus_per_task: CPU cores per task (DataLoader workers + 1).
        mem_gb: Memory per node in GB, or None for the partition's default.
        timeout_min: Wall-time limit of one job in minutes; a point that needs longer is
            requeued with ``--resume`` by :meth:`FitJob.checkpoint`.
        array_parallelism: Points running at once (the job array's ``%N``); the default of
            ``gce sweep --jobs`` under this launcher.
        setup: Shell lines run before the job (``module load cuda``, ``source venv``).
        additional: Extra ``#SBATCH`` options, name -> value.
        folder: Where submitit keeps job scripts and logs (default
            ``<sweep dir>/submitit``).
    """

    executor: str = "slurm"
    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    constraint: str | None = None
    nodes: int = 1
    tasks_per_node: int = 1
    gpus_per_node: int = 1
    cpus_per_task: int = 8
    mem_gb: float | None = None
    timeout_min: int = 240
    array_parallelism: int = 16
    setup: tuple[str, ...] = ()
    additional: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    folder: str | None = None

    def parameters(self, name: str) -> dict[str, Any]:
        """The ``AutoExecutor.update_parameters`` keyword arguments of this preset."""
        options: dict[str, Any] = {
            "name": name,
            "timeout_min": self.timeout_min,
            "nodes": self.nodes,
            "tasks_per_node": self.tasks_per_node,
            "cpus_per_task": self.cpus_per_task,
            "slurm_array_parallelism": self.array_parallelism,
        }
        if self.gpus_per_node:
            options["gpus_per_node"] = self.gpus_per_node
        if self.mem_gb is not None:
            options["mem_gb"] = self.mem_gb
        for key in ("partition", "account", "qos", "constraint"):
            if getattr(self, key) is not None:
                options[f"slurm_{key}"] = getattr(self, key)
        if self.setup:
            options["slurm_setup"] = list(self.setup)
        if self.additional:
            options["slurm_additional_parameters"] = dict(self.additional)
        return options


def load_preset(path: str | Path | None) -> SlurmConfig:
    """Read a launcher preset (None: the defaults of :class:`SlurmConfig`).

    Raises:
        UserError: The file is missing or malformed, a key is unknown or has a wrong type.
    """
    if path is None:
        return SlurmConfig()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise UserError(
            f"--launcher-config {path}: cannot read it ({error.strerror}). Pass a launcher "
            "preset such as recipes/launcher/slurm.yaml."
        ) from None
    except yaml.YAMLError as error:
        raise UserError(f"--launcher-config {path}: not valid YAML ({error}).") from None
    if not isinstance(data, dict) or not isinstance(data.get("slurm"), dict):
        raise UserError(
            f"--launcher-config {path}: expected one 'slurm:' section (see "
            "recipes/launcher/slurm.yaml)."
        )
    section = data["slurm"]
    fields = {f.name: f for f in dataclasses.fields(SlurmConfig)}
    unknown = sorted(set(section) - set(fields))
    if unknown:
        raise UserError(
            f"{path}: slurm.{unknown[0]} is not a launcher option; the options are "
            f"{', '.join(fields)}."
        )
    values: dict[str, Any] = {}
    for key, value in section.items():
        values[key] = _checked(path, key, value)
    return SlurmConfig(**values)


def _checked(path: Path, key: str, value: Any) -> Any:
    def wrong(expected: str) -> UserError:
        return UserError(f"{path}: slurm.{key} must be {expected}, got {value!r}.")

    if key == "executor":
        if value not in EXECUTORS:
            raise wrong(" or ".join(EXECUTORS))
        return value
    if key in ("partition", "account", "qos", "constraint", "folder"):
        if value is not None and not isinstance(value, str):
            raise wrong("a string")
        return value
    if key in ("nodes", "tasks_per_node", "cpus_per_task", "timeout_min", "array_parallelism"):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise wrong("a positive integer")
        return value
    if key == "gpus_per_node":
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise wrong("an integer >= 0")
        return value
    if key == "mem_gb":
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise wrong("a number of GB")
        return value
    if key == "setup":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise wrong("a list of shell lines")
        return tuple(value)
    if not isinstance(value, dict):  # additional
        raise wrong("a mapping of sbatch option -> value")
    return dict(value)


def import_submitit() -> Any:
    """Import submitit, or say how to install it.

    Raises:
        UserError: submitit is not installed.
    """
    try:
        import submitit
    except ImportError:
        raise UserError(
            "--launcher slurm needs the submitit package, which is not installed. Install "
            "it with `pip install 'gce[slurm]'` (or `pip install 'submitit>=1.5'`), or use "
            "the default --launcher local."
        ) from None
    return submitit


@dataclasses.dataclass(frozen=True)
class FitJob:
    """One sweep point as a submitit job: runs ``gce fit`` and returns its exit code.

    Attributes:
        command: ``gce fit RECIPE ARGS...`` as an argument list.
        log_path: The point's log (rank ``k`` > 0 of a multi-task job writes
            ``<point>.rank<k>.log``).
        env: Variables set on top of the job's environment (the sweep's group, run name).
    """

    command: tuple[str, ...]
    log_path: Path
    env: Mapping[str, str]

    def __call__(self) -> int:
        """Run ``gce fit``; return its exit code."""
        rank = int(os.environ.get("SLURM_PROCID", "0") or 0)
        log = self.log_path
        if rank:
            log = log.with_name(f"{log.stem}.rank{rank}{log.suffix}")
        child = ProcessHandle(list(self.command), log, {**os.environ, **self.env})
        try:
            while (code := child.poll()) is None:
                time.sleep(1.0)
        finally:
            if child.poll() is None:  # the job is being stopped: stop gce fit cleanly
                child.terminate()
        return code

    def checkpoint(self, *args: Any, **kwargs: Any) -> Any:
        """Preempted or timed out: requeue this point with ``--resume`` (submitit's hook)."""
        import submitit

        command = self.command if "--resume" in self.command else (*self.command, "--resume")
        return submitit.helpers.DelayedSubmission(dataclasses.replace(self, command=command))


class SubmititHandle:
    """A submitted point: polls its job; a job that dies without a result counts as exit 1.

    Args:
        job: The submitit job.
        log_path: The point's log (submitit's own error is appended there).
    """

    def __init__(self, job: Any, log_path: Path) -> None:
        self.job = job
        self.log_path = log_path
        self.job_id = str(job.job_id)

    def poll(self) -> int | None:
        """The job's exit code once it ended, else None."""
        if not self.job.done():
            return None
        try:
            return int(self.job.result())
        except Exception as error:  # submitit's UncompletedJobError / FailedJobError
            with self.log_path.open("a", encoding="utf-8") as log:
                log.write(f"\nsubmitit: job {self.job_id} ended without a result: {error}\n")
            return 1

    def terminate(self) -> None:
        """Cancel the job (``scancel``: ``gce fit`` gets SIGTERM and keeps its checkpoint)."""
        self.job.cancel(check=False)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while not self.job.done() and time.monotonic() < deadline:
            time.sleep(0.5)


class SubmititLauncher:
    """Submits sweep points through submitit; a :data:`~gce.experiments.launch.Launcher`.

    Args:
        config: The launcher preset.
        folder: Where submitit writes job scripts and logs (``config.folder`` wins).
        name: Job name (the sweep's name).
        command: The ``gce fit`` command prefix (default :func:`fit_command`).
    """

    name = "slurm"

    def __init__(
        self,
        config: SlurmConfig,
        folder: Path,
        name: str = "gce-sweep",
        command: Sequence[str] | None = None,
    ) -> None:
        submitit = import_submitit()
        self.config = config
        self.folder = Path(config.folder) if config.folder else folder
        self.command = tuple(command) if command is not None else tuple(fit_command())
        self.executor = submitit.AutoExecutor(folder=self.folder / "%j", cluster=config.executor)
        self.executor.update_parameters(**config.parameters(name))

    def _job(
        self, recipe: Path, arguments: Sequence[str], log_path: Path, env: Mapping[str, str]
    ) -> FitJob:
        extra = {k: v for k, v in env.items() if os.environ.get(k) != v}
        return FitJob((*self.command, str(recipe), *arguments), log_path, extra)

    def launch_many(
        self, requests: Sequence[tuple[Path, Sequence[str], Path, Mapping[str, str]]]
    ) -> list[Handle]:
        """Submit several points at once (one job array when there are more than one)."""
        jobs = [self._job(*request) for request in requests]
        if len(jobs) == 1:
            submitted = [self.executor.submit(jobs[0])]
        else:
            with self.executor.batch():
                pending = [self.executor.submit(job) for job in jobs]
            submitted = list(pending)
        handles: list[Handle] = []
        for job, fit in zip(submitted, jobs, strict=True):
            with fit.log_path.open("a", encoding="utf-8") as log:
                log.write(f"submitit: submitted as job {job.job_id} ({self.config.executor})\n")
            handles.append(SubmititHandle(job, fit.log_path))
        return handles

    def __call__(
        self, recipe: Path, arguments: Sequence[str], log_path: Path, env: Mapping[str, str]
    ) -> Handle:
        """Submit one point."""
        return self.launch_many([(recipe, arguments, log_path, env)])[0]
