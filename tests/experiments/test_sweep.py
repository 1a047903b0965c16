"""``gce sweep``: grid expansion, validation before launch, shared upstream artifacts, resume,
failure reporting, and a real two-process sweep of the tiny pose recipe."""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest

from gce.commands import compare as compare_command
from gce.commands import sweep as sweep_command
from gce.config.recipe import load_recipe
from gce.errors import RecipeError, UserError
from gce.experiments import sweep as sweep_module
from gce.experiments.sweep import (
    GROUP_ENV,
    Sweep,
    ThreadHandle,
    expand_grid,
    parse_grid,
    parse_seeds,
    point_name,
    split_label,
    split_values,
)
from gce.pipeline import runner as pipeline
from gce.pipeline.lock import artifact_lock
from helpers import fake_stages


def test_split_values_respects_brackets_quotes_and_escapes() -> None:
    assert split_values("a,b") == ["a", "b"]
    assert split_values("[0,1],[2]") == ["[0,1]", "[2]"]
    assert split_values("{a: 1, b: 2},x") == ["{a: 1, b: 2}", "x"]
    assert split_values("'x,y',z") == ["'x,y'", "z"]
    assert split_values(r"a\,b,c") == ["a,b", "c"]
    assert split_values("single") == ["single"]


def test_parse_grid_separates_fixed_overrides_from_axes() -> None:
    fixed, axes = parse_grid(
        ["pose.epochs=1", "pose.fusion=gce_key,gce_value", "trainer.devices=[0,1]", "x=1,2,3"]
    )
    assert fixed == ["pose.epochs=1", "trainer.devices=[0,1]"]
    assert axes == {"pose.fusion": ["gce_key", "gce_value"], "x": ["1", "2", "3"]}
    with pytest.raises(RecipeError, match="given twice"):
        parse_grid(["x=1", "x=2"])
    with pytest.raises(RecipeError, match="not of the form"):
        parse_grid(["--jobs"])
    with pytest.raises(RecipeError, match="empty value"):
        parse_grid(["x=1,"])


def test_parse_grid_keeps_deletions_in_order_before_the_replacement() -> None:
    fixed, axes = parse_grid(["~pose.fusion", "pose.fusion={name: none, feature_dim: 8}", "s=1,2"])
    assert fixed == ["~pose.fusion", "pose.fusion={name: none, feature_dim: 8}"]
    assert axes == {"s": ["1", "2"]}
    with pytest.raises(RecipeError, match="not of the form"):
        parse_grid(["~"])


def test_expand_grid_is_the_product_times_seeds() -> None:
    points = expand_grid(
        {"a": ["1", "2"], "b": ["x", "y"]}, seeds=[0, 1], seed_keys=["seed", "pose.seed"]
    )
    assert len(points) == 8
    assert points[0].overrides == ("a=1", "b=x", "seed=0", "pose.seed=0")
    assert points[1].overrides == ("a=1", "b=x", "seed=1", "pose.seed=1")  # seeds fastest
    assert points[-1].overrides == ("a=2", "b=y", "seed=1", "pose.seed=1")
    assert points[0].name == "a=1+b=x+seed=0" and points[0].seed == 0
    assert len({p.name for p in points}) == 8
    (only,) = expand_grid({})
    assert only.name == "base" and only.overrides == () and only.seed is None
    with pytest.raises(RecipeError, match="both a grid axis and set by --seeds"):
        expand_grid({"pose.seed": ["1", "2"]}, seeds=[0], seed_keys=["seed", "pose.seed"])


def test_point_names_are_file_safe_and_bounded() -> None:
    assert point_name(["trainer.devices=[0,1]"]) == "trainer.devices=0_1"
    long = point_name([f"k{i}=value{i}" for i in range(40)])
    assert len(long) <= 100 and long != point_name([f"k{i}=value{i}" for i in range(41)])
    assert parse_seeds("0,1,2") == [0, 1, 2] and parse_seeds(None) == []
    with pytest.raises(UserError, match="integers"):
        parse_seeds("0,a")


# ----------------------------------------------------------------------------- fake stages
@pytest.fixture
def fake_recipe(fake_stage_recipe) -> Path:
    """Two counting fake stages: shape_stage1 -> pose (the sweep's last stage)."""
    return fake_stage_recipe[0]


def stage_runs(recipe: Path) -> list[str]:
    log = recipe.parent / "runs.log"
    return log.read_text().split() if log.exists() else []


def fit_in_process(recipe: Path, overrides: Sequence[str], log_path: Path) -> int:
    with log_path.open("a") as log:
        try:
            loaded = load_recipe(recipe, [o for o in overrides if not o.startswith("--")])
            pipeline.Pipeline(loaded, log=lambda line: log.write(line + "\n")).run()
        except Exception:
            log.write(traceback.format_exc())
            return 1
    return 0


class GatedLauncher:
    """Runs a point in-process on its third poll, so several points are 'running' at once."""

    def __init__(self) -> None:
        self.launched: list[tuple[str, ...]] = []
        self.live_at_launch: list[int] = []
        self.envs: list[Mapping[str, str]] = []
        self._live: set[int] = set()

    def __call__(
        self, recipe: Path, overrides: Sequence[str], log_path: Path, env: Mapping[str, str]
    ):
        launcher = self

        class Handle:
            polls = 0

            def poll(self) -> int | None:
                self.polls += 1
                if self.polls < 3:
                    return None
                launcher._live.discard(id(self))
                return fit_in_process(recipe, overrides, log_path)

            def terminate(self) -> None:
                pass

        handle = Handle()
        self.live_at_launch.append(len(self._live))
        self._live.add(id(handle))
        self.launched.append(tuple(overrides))
        self.envs.append(env)
        return handle


def test_shared_upstream_trains_once_across_points_and_rerun_skips(fake_recipe: Path) -> None:
    lines: list[str] = []
    sweep = Sweep(fake_recipe, ["pose.epochs=1,2"], seeds=[0, 1], log=lines.append)
    assert sweep.seed_keys == ["seed", "pose.seed"]  # the last stage's seed
    launcher = GatedLauncher()
    assert sweep.run(jobs=2, launcher=launcher, poll_s=0) == 0
    # the upstream artifact is trained by the first point only; the others wait, then reuse it
    assert stage_runs(fake_recipe).count("shape_stage1") == 1
    assert stage_runs(fake_recipe).count("pose") == 4
    assert launcher.live_at_launch == [0, 0, 1, 0]  # second point waited; then 2 at a time
    assert all(env[GROUP_ENV] == sweep.name for env in launcher.envs)
    assert "[sweep] shape_stage1: 1 artifact(s) to train, 0 reused, shared by 4 point(s)" in lines

    state = json.loads(sweep.state_path.read_text())
    assert [p["status"] for p in state["points"]] == ["done"] * 4
    assert len({p["artifacts"]["shape_stage1"]["hash"] for p in state["points"]}) == 1
    assert len({p["artifacts"]["pose"]["hash"] for p in state["points"]}) == 4
    for point in state["points"]:
        out = Path(point["artifacts"]["pose"]["path"]) / "out.json"
        assert json.loads(out.read_text())["seed"] == point["seed"]  # pose.seed=S
        assert point["wall_s"] is not None and Path(point["log"]).is_file()

    again = GatedLauncher()
    rerun = Sweep(fake_recipe, ["pose.epochs=1,2"], seeds=[0, 1], log=lines.append)
    assert rerun.name == sweep.name and rerun.run(jobs=2, launcher=again, poll_s=0) == 0
    assert again.launched == [] and sum("skipped" in line for line in lines) == 4


def test_failing_point_is_reported_and_the_rest_finish(
    fake_recipe: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    envs: list[Mapping[str, str]] = []

    def crash(log_path: Path) -> int:
        log_path.write_text("Traceback (most recent call last):\nRuntimeError: stage failed\n")
        return 3

    def threaded(recipe: Path, overrides: Sequence[str], log_path: Path, env: Mapping[str, str]):
        envs.append(env)
        if "pose.epochs=13" in overrides:
            return ThreadHandle(lambda: crash(log_path))
        return ThreadHandle(lambda: fit_in_process(recipe, overrides, log_path))

    monkeypatch.setattr(sweep_module, "launch_subprocess", threaded)
    parser = argparse.ArgumentParser()
    sweep_command.add_arguments(parser)
    args = [str(fake_recipe), "pose.epochs=13,1,2", "--name", "broken", "--jobs", "2"]
    assert sweep_command.run(parser.parse_args(args)) == 1
    err = capsys.readouterr().err
    assert "1 of 3 points failed" in err and "RuntimeError: stage failed" in err
    directory = fake_recipe.parent / "runs" / "sweeps" / "broken"
    state = json.loads((directory / "sweep.json").read_text())
    failed, *done = state["points"]
    assert failed["status"] == "failed" and failed["returncode"] == 3
    assert "RuntimeError: stage failed" in failed["error"]
    assert failed["log"] == str(directory / "logs" / "pose.epochs=13.log")
    assert [p["status"] for p in done] == ["done", "done"]
    assert all("pose" in p["artifacts"] for p in done)
    assert envs and all(env[GROUP_ENV] == "broken" for env in envs)


def test_typo_in_a_grid_value_fails_before_anything_launches(tmp_path: Path, fake_registry) -> None:
    recipe = tmp_path / "r.yaml"
    recipe.write_text(
        f"stages: [pose]\npaths: {{runs: {tmp_path / 'runs'}}}\npose:\n"
        "  image_encoder: {name: fake_points}\n  point_encoder: {name: fake_points}\n"
        "  prior: {name: fake_prior}\n  fusion: {name: fake_fusion}\n"
        "  network: {feature_dim: 8, image_feature_dim: 4}\n"
    )
    with pytest.raises(RecipeError) as error:
        Sweep(recipe, ["pose.fusion.name=fake_fusion,fake_fuson"], seeds=[0, 1])
    message = str(error.value)
    assert "2 of 4 grid points do not validate; nothing was launched" in message
    assert "pose.fusion.name=fake_fuson seed=0 pose.seed=0" in message
    assert "Did you mean 'fake_fusion'" in message
    assert not (tmp_path / "runs").exists()


def test_same_name_with_another_grid_is_refused(fake_recipe: Path) -> None:
    sweep = Sweep(fake_recipe, ["pose.epochs=1,2"], name="mine")
    sweep.save()
    with pytest.raises(UserError, match="different grid"):
        Sweep(fake_recipe, ["pose.epochs=1,3"], name="mine")
    with pytest.raises(RecipeError, match="both a fixed override and set by --seeds"):
        Sweep(fake_recipe, ["seed=3"], seeds=[0])


# ----------------------------------------------------------------------------- real processes
def test_real_sweep_runs_points_as_processes_resumes_and_compares(
    tmp_path: Path,
    synthcat_root: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Two `gce fit` processes: one tiny pose fit, one whose data root is missing (fails at
    run time, after validation). The rerun launches only the failed point."""
    from helpers.tiny_recipes import TINY_POSE

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(TINY_POSE.format(runs=tmp_path / "runs", root=synthcat_root))
    missing = tmp_path / "no-data"
    parser = argparse.ArgumentParser()
    sweep_command.add_arguments(parser)
    argv = [str(recipe), "pose.epochs=1", f"data.root={synthcat_root},{missing}", "--jobs", "2"]
    assert sweep_command.run(parser.parse_args([*argv, "--name", "real"])) == 1
    directory = tmp_path / "runs" / "sweeps" / "real"
    state = json.loads((directory / "sweep.json").read_text())
    good, bad = state["points"]
    assert good["status"] == "done" and good["returncode"] == 0
    assert (Path(good["artifacts"]["pose"]["path"]) / "metrics.json").is_file()
    assert bad["status"] == "failed" and bad["returncode"] == 2
    assert "does not exist" in bad["error"]
    assert "does not exist" in (directory / "logs" / f"{bad['name']}.log").read_text()

    relaunched: list[tuple[str, ...]] = []

    def record(recipe: Path, overrides: Sequence[str], log_path: Path, env: Mapping[str, str]):
        relaunched.append(tuple(overrides))
        return ThreadHandle(lambda: 2)

    monkeypatch.setattr(sweep_module, "launch_subprocess", record)
    assert sweep_command.run(parser.parse_args([*argv, "--name", "real"])) == 1
    assert relaunched == [("pose.epochs=1", f"data.root={missing}", "--resume")]

    capsys.readouterr()
    compare_parser = argparse.ArgumentParser()
    compare_command.add_arguments(compare_parser)
    out = tmp_path / "table"
    assert compare_command.run(compare_parser.parse_args([str(directory), "--out", str(out)])) == 0
    markdown = (out / "compare.md").read_text()
    assert "protocol housecat6d | IoU legacy" in markdown and "10deg5cm" in markdown
    assert "| **mean** |" in markdown


# ----------------------------------------------------------------------------- names, labels
def test_labelled_and_node_values_give_short_point_and_run_names() -> None:
    _, axes = parse_grid(["pose.fusion=key:{name: gce_key},value:{name: gce_value}"])
    assert axes == {"pose.fusion": ["key:{name: gce_key}", "value:{name: gce_value}"]}
    points = expand_grid(axes)
    assert [p.name for p in points] == ["pose.fusion=key", "pose.fusion=value"]
    assert points[0].overrides == ("pose.fusion={name: gce_key}",)  # the label is not passed
    # unlabelled whole nodes show as their component name; a hash only where two collide
    nodes = expand_grid({"pose.fusion": ["{name: gce_key}", "{name: none, feature_dim: 8}"]})
    assert nodes[0].name == "pose.fusion=gce_key"
    assert nodes[1].name.startswith("pose.fusion=none-") and len(nodes[1].name) < 30
    same = expand_grid({"data.root": ["/a/x/data", "/b/x/data"]})
    assert same[0].name != same[1].name and all(len(p.name) < 40 for p in same)
    # not labels: YAML mappings, quoted values, times
    assert split_label("{a: 1}") == (None, "{a: 1}")
    assert split_label("'a:b'") == (None, "'a:b'") and split_label("12:30") == (None, "12:30")
    with pytest.raises(RecipeError, match="label 'k' is given to two values"):
        expand_grid({"pose.fusion": ["k:{name: a}", "k:{name: b}"]})
    long_node = "{name: gce_value, " + ", ".join(f"p{i}: {i}" for i in range(200)) + "}"
    name = pipeline.run_name(load_recipe_stub("housecat", [f"pose.fusion={long_node}", "seed=1"]))
    assert name.startswith("housecat pose.fusion=gce_value-") and name.endswith("seed=1")
    assert len(name) <= 100


def load_recipe_stub(recipe_name: str, overrides: list[str]):
    class Recipe:
        name = recipe_name

    class Loaded:
        recipe = Recipe()

    Loaded.overrides = overrides
    return Loaded()


# ----------------------------------------------------------------------------- resume, locks
def test_interrupted_point_is_rerun_with_resume_and_continues(fake_recipe: Path) -> None:
    lines: list[str] = []
    sweep = Sweep(fake_recipe, ["pose.epochs=1,2"], name="resume", log=lines.append)
    fake_stages.DATA["interrupt"] = {2}  # the epochs=2 point is "preempted" once
    calls: list[tuple[str, ...]] = []

    def launch(recipe: Path, arguments: Sequence[str], log_path: Path, env: Mapping[str, str]):
        calls.append(tuple(arguments))
        return ThreadHandle(lambda: fit_cli(recipe, arguments, log_path))

    assert sweep.run(jobs=1, launcher=launch, poll_s=0) == 1
    state = json.loads(sweep.state_path.read_text())
    assert [p["status"] for p in state["points"]] == ["done", "interrupted"]
    assert state["points"][1]["returncode"] == 143 and state["points"][1]["attempts"] == 1

    calls.clear()
    again = Sweep(fake_recipe, ["pose.epochs=1,2"], name="resume", log=lines.append)
    assert again.run(jobs=1, launcher=launch, poll_s=0) == 0
    assert calls == [("pose.epochs=2", "--resume")]
    assert stage_runs(fake_recipe)[-1] == "pose-resumed"  # continued from its last.ckpt
    state = json.loads(again.state_path.read_text())
    point = state["points"][1]
    assert point["status"] == "done" and point["attempts"] == 2 and point["resumed"]
    log = Path(point["log"]).read_text()
    assert log.count("=== attempt started") == 2 and "interrupted by SIGTERM" in log


def fit_cli(recipe: Path, arguments: Sequence[str], log_path: Path) -> int:
    """``gce fit`` in-process (a thread: no signal handlers), output into the point's log."""
    import contextlib

    from gce import cli

    with log_path.open("a") as log, contextlib.redirect_stderr(log):
        log.write("=== attempt started\n")
        return cli.main(["fit", str(recipe), *arguments])


def test_point_locked_by_a_live_process_is_not_started_beside_it(fake_recipe: Path) -> None:
    lines: list[str] = []
    sweep = Sweep(fake_recipe, ["pose.epochs=1,2"], name="orphan", log=lines.append)
    first = sweep.points[0]
    pipe = sweep._pipeline(first)
    digest = pipe.artifact_hash("shape_stage1")
    orphan = artifact_lock(pipe.store.root, "shape_stage1", digest)
    orphan.acquire()  # an orphan of an earlier sweep is training the shared stage
    launched: list[tuple[str, ...]] = []

    def launch(recipe: Path, arguments: Sequence[str], log_path: Path, env: Mapping[str, str]):
        launched.append(tuple(arguments))
        return ThreadHandle(lambda: fit_in_process(recipe, arguments, log_path))

    def orphan_finishes() -> None:
        while not any("not started" in line for line in lines):
            time.sleep(0.01)
        assert launched == []  # both points wait for the orphan
        with pipe.store.write("shape_stage1", digest, {"by": "orphan"}) as tmp:
            (tmp / "out.json").write_text("{}")
        orphan.release()

    helper = threading.Thread(target=orphan_finishes)
    helper.start()
    assert sweep.run(jobs=2, launcher=launch, poll_s=0.01) == 0
    helper.join()
    waiting = [line for line in lines if "not started" in line]
    assert len(waiting) == 2 and f"pid {os.getpid()}" in waiting[0]
    assert sorted(launched) == [("pose.epochs=1",), ("pose.epochs=2",)]
    assert stage_runs(fake_recipe) == ["pose", "pose"]  # shape_stage1 came from the orphan
