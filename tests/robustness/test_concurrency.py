"""Concurrent runs of one artifact: the second waits for the first and reuses its artifact,
``--no-wait`` fails with the holder named, a dead holder's lock is taken over."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from gce import cli
from gce.config.recipe import load_recipe
from gce.pipeline import runner as pipeline
from gce.pipeline.lock import artifact_lock


def wait_until(condition, seconds: float = 30.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def stage_runs(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


def test_second_fit_waits_for_the_holder_and_reuses_its_artifact(fake_stage_recipe) -> None:
    recipe, _, runs_log = fake_stage_recipe
    first = pipeline.Pipeline(load_recipe(recipe), log=lambda _: None)
    digest = first.artifact_hash("shape_stage1")
    holder = artifact_lock(first.store.root, "shape_stage1", digest, poll_s=0.01)
    holder.acquire()  # "another gce fit" is training shape_stage1

    lines: list[str] = []
    second = pipeline.Pipeline(load_recipe(recipe), log=lines.append)
    results: list = []
    thread = threading.Thread(target=lambda: results.extend(second.run()))
    thread.start()
    wait_until(lambda: any("waiting for artifact shape_stage1/" in line for line in lines))
    assert f"pid {os.getpid()}" in next(line for line in lines if "waiting for" in line)
    # the holder finishes its artifact, then releases the lock
    with first.store.write("shape_stage1", digest, {"by": "holder"}) as tmp:
        (tmp / "out.json").write_text("{}")
    holder.release()
    thread.join(60)
    stage1, pose = results
    assert stage1.skipped and stage1.artifact.record()["by"] == "holder"
    assert not pose.skipped
    assert stage_runs(runs_log) == ["pose"]  # shape_stage1 was not trained a second time
    assert any("reused: artifact" in line and "waited for" in line for line in lines)


def test_fit_no_wait_exits_2_naming_the_holder(
    fake_stage_recipe, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe, _, runs_log = fake_stage_recipe
    loaded = load_recipe(recipe)
    probe = pipeline.Pipeline(loaded, log=lambda _: None)
    digest = probe.artifact_hash("shape_stage1")
    with artifact_lock(probe.store.root, "shape_stage1", digest):
        assert cli.main(["fit", str(recipe), "--no-wait"]) == 2
    err = capsys.readouterr().err
    assert f"artifact shape_stage1/{digest} is being trained by another process" in err
    assert f"pid {os.getpid()}" in err and "Traceback" not in err
    assert stage_runs(runs_log) == []
    assert cli.main(["fit", str(recipe), "--no-wait"]) == 0  # released: it trains
    assert stage_runs(runs_log) == ["shape_stage1", "pose"]


def _gone(pid: int) -> bool:
    """The process no longer runs (a zombie waiting for a reaper counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1].startswith(("Z", "X"))
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux /proc and prctl")
def test_sweep_child_dies_when_the_sweep_is_killed(tmp_path: Path) -> None:
    """SIGKILL of the sweep process: its gce fit child gets SIGTERM (PR_SET_PDEATHSIG)."""
    import signal
    import subprocess
    import sys

    script = (
        "import os, sys, time\n"
        "from pathlib import Path\n"
        "from gce.experiments.launch import ProcessHandle\n"
        "child = ProcessHandle([sys.executable, '-c', 'import time; time.sleep(120)'],"
        f" Path({str(tmp_path / 'p.log')!r}), os.environ)\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    sweep = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(sweep.stdout.readline())
    assert not _gone(child)
    sweep.send_signal(signal.SIGKILL)
    sweep.wait()
    wait_until(lambda: _gone(child))


def test_sigterm_stops_the_sweep_its_children_and_records_them(
    fake_stage_recipe, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    import signal
    import sys

    from gce.experiments import sweep as sweep_module
    from gce.experiments.launch import ProcessHandle

    recipe = fake_stage_recipe[0]
    children: list[ProcessHandle] = []

    def launch(recipe, arguments, log_path, env):
        command = [sys.executable, "-c", "import time; time.sleep(120)"]
        children.append(ProcessHandle(command, log_path, env))
        threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGTERM)).start()
        return children[-1]

    monkeypatch.setattr(sweep_module, "launch_subprocess", launch)
    argv = ["sweep", str(recipe), "pose.epochs=1,2", "--name", "stopped", "--jobs", "2"]
    assert cli.main(argv) == 143
    assert "interrupted by SIGTERM" in capsys.readouterr().err
    # the second point waits for the shared shape_stage1 the first one is training
    assert len(children) == 1 and children[0].poll() is not None
    state_path = recipe.parent / "runs" / "sweeps" / "stopped" / "sweep.json"
    state = json.loads(state_path.read_text())
    assert [p["status"] for p in state["points"]] == ["interrupted", "pending"]
    assert "interrupted by SIGTERM" in state["points"][0]["error"]


def test_a_second_sweep_of_the_same_name_is_refused_while_the_first_runs(
    fake_stage_recipe, capsys: pytest.CaptureFixture[str]
) -> None:
    from gce.experiments.sweep import SWEEP_LOCK
    from gce.pipeline.lock import FileLock

    recipe, _, runs_log = fake_stage_recipe
    directory = recipe.parent / "runs" / "sweeps" / "twice"
    directory.mkdir(parents=True)
    with FileLock(directory / SWEEP_LOCK):  # "the first gce sweep" coordinates it
        assert cli.main(["sweep", str(recipe), "pose.epochs=1,2", "--name", "twice"]) == 2
    err = capsys.readouterr().err
    assert "already being run by another gce sweep" in err and f"pid {os.getpid()}" in err
    assert not runs_log.exists()
