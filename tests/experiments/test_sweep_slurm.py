"""``gce sweep --launcher slurm``: points as submitit jobs (submitit's local executor here, no
cluster), an interrupted point resubmitted with ``--resume``, ``gce compare`` on the result,
and the preset's errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from gce import cli
from gce.errors import UserError
from gce.experiments import slurm

FAKE_FIT = Path(__file__).resolve().parents[1] / "helpers" / "fake_fit.py"


@pytest.fixture
def preset(tmp_path: Path) -> Path:
    path = tmp_path / "local.yaml"
    path.write_text(
        "slurm:\n  executor: local\n  gpus_per_node: 0\n  cpus_per_task: 1\n"
        "  timeout_min: 10\n  array_parallelism: 2\n  partition: gpu\n"
    )
    return path


def test_two_point_sweep_through_submitit_resumes_and_compares(
    fake_stage_recipe, preset: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    recipe, data, runs_log = fake_stage_recipe
    monkeypatch.setenv("FAKE_STAGES_DATA", str(data))
    monkeypatch.setenv("FAKE_STAGES_INTERRUPT", "2")  # the epochs=2 job is "preempted" once
    monkeypatch.setattr(slurm, "fit_command", lambda: [sys.executable, str(FAKE_FIT)])
    argv = ["sweep", str(recipe), "pose.epochs=1,2", "--name", "cluster"]
    argv += ["--launcher", "slurm", "--launcher-config", str(preset)]
    assert cli.main(argv) == 1
    directory = recipe.parent / "runs" / "sweeps" / "cluster"
    state = json.loads((directory / "sweep.json").read_text())
    done, interrupted = state["points"]
    assert done["status"] == "done" and done["launcher"] == "slurm" and done["job_id"]
    assert interrupted["status"] == "interrupted" and interrupted["returncode"] == 143
    assert runs_log.read_text().split().count("shape_stage1") == 1  # built once, shared
    assert (directory / "submitit").is_dir()
    assert "submitted as job" in Path(done["log"]).read_text()

    monkeypatch.setenv("FAKE_STAGES_INTERRUPT", "")
    assert cli.main(argv) == 0
    state = json.loads((directory / "sweep.json").read_text())
    point = state["points"][1]
    assert point["status"] == "done" and point["resumed"] and point["attempts"] == 2
    assert "--resume" in Path(point["log"]).read_text()
    assert runs_log.read_text().split()[-1] == "pose-resumed"

    capsys.readouterr()
    out = recipe.parent / "table"
    assert cli.main(["compare", str(directory), "--out", str(out)]) == 0
    markdown = (out / "compare.md").read_text()
    assert "pose.epochs=1" in markdown and "pose.epochs=2" in markdown


def test_preset_errors_and_missing_submitit_are_exit_2(
    fake_stage_recipe, preset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    recipe = fake_stage_recipe[0]
    bad = tmp_path / "bad.yaml"
    bad.write_text("slurm:\n  partiton: gpu\n")
    with pytest.raises(UserError, match=r"slurm\.partiton is not a launcher option"):
        slurm.load_preset(bad)
    bad.write_text("slurm:\n  timeout_min: soon\n")
    with pytest.raises(UserError, match="timeout_min must be a positive integer"):
        slurm.load_preset(bad)
    config = slurm.load_preset(preset)
    options = config.parameters("s")
    assert options["slurm_partition"] == "gpu" and options["slurm_array_parallelism"] == 2
    assert options["timeout_min"] == 10 and "gpus_per_node" not in options

    monkeypatch.setitem(sys.modules, "submitit", None)  # as if not installed
    argv = ["sweep", str(recipe), "pose.epochs=1,2", "--launcher", "slurm"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "needs the submitit package" in err and "pip install 'gce[slurm]'" in err
    assert "Traceback" not in err


def test_preempted_job_requeues_itself_with_resume(tmp_path: Path) -> None:
    job = slurm.FitJob(("gce", "fit", "r.yaml", "x=1"), tmp_path / "p.log", {})
    again = job.checkpoint()
    assert again.function.command == ("gce", "fit", "r.yaml", "x=1", "--resume")
    assert again.function.checkpoint().function.command.count("--resume") == 1


def test_preempted_local_submitit_job_requeues_and_resumes(
    fake_stage_recipe, preset: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """submitit's preemption signal (SIGUSR2) to a running point: the job requeues itself, the
    stopped gce fit keeps its checkpoint, and the requeued job finishes it with --resume."""
    import os
    import signal
    import time

    recipe, data, runs_log = fake_stage_recipe
    monkeypatch.setenv("FAKE_STAGES_DATA", str(data))
    monkeypatch.setenv("FAKE_STAGES_BLOCK", "3")
    launcher = slurm.SubmititLauncher(
        slurm.load_preset(preset),
        recipe.parent / "submitit",
        "preempt",
        [sys.executable, str(FAKE_FIT)],
    )
    log = recipe.parent / "point.log"
    handle = launcher(recipe, ["pose.epochs=3"], log, {})
    blocked = data.parent / "blocked"
    deadline = time.monotonic() + 120
    while not blocked.exists():
        assert handle.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)
    # what SLURM does ahead of a preemption or the time limit: SIGUSR2 to the job's task (the
    # process running FitJob, parent of the gce fit it started)
    os.kill(int(blocked.read_text()), signal.SIGUSR2)
    while (code := handle.poll()) is None:
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)
    text = log.read_text()
    assert code == 0, text
    assert runs_log.read_text().split()[-1] == "pose-resumed"
    assert text.count("=== attempt started") == 2
    assert text.split("=== attempt started")[2].splitlines()[1].endswith("pose.epochs=3 --resume")
