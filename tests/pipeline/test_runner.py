"""The stage pipeline and artifact store: reuse, invalidation, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gce.config.recipe import load_recipe
from gce.errors import UserError
from gce.pipeline import runner as pipeline


@pytest.fixture
def setup(fake_stage_recipe):
    return fake_stage_recipe


def fit(recipe: Path, *overrides: str, only=(), force=False):
    lines: list[str] = []
    results = pipeline.Pipeline(load_recipe(recipe, list(overrides)), lines.append).run(only, force)
    return results, lines


def runs(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


def test_second_fit_skips_and_force_reruns(setup) -> None:
    recipe, _, log = setup
    results, _ = fit(recipe)
    assert [r.skipped for r in results] == [False, False]
    assert runs(log) == ["shape_stage1", "pose"]
    stage1, pose = results
    out = json.loads((pose.artifact.path / "out.json").read_text())
    assert out == {"seed": 5, "inputs": {"shape_stage1": stage1.artifact.hash}}
    record = stage1.artifact.record()
    assert record["metric"] == 1.5 and record["config"]["seed"] == 11
    assert (stage1.run_dir / "recipe.yaml").is_file()

    results, lines = fit(recipe)
    assert [r.skipped for r in results] == [True, True]
    assert "skipped" in lines[0] and runs(log) == ["shape_stage1", "pose"]

    results, _ = fit(recipe, only=["pose"], force=True)
    assert [r.stage for r in results] == ["pose"] and not results[0].skipped
    assert runs(log)[-1] == "pose" and len(runs(log)) == 3


def test_downstream_change_keeps_upstream(setup) -> None:
    recipe, _, _ = setup
    first, _ = fit(recipe)
    second, _ = fit(recipe, "pose.seed=6")
    assert [r.skipped for r in second] == [True, False]
    assert second[1].artifact.hash != first[1].artifact.hash


def test_upstream_change_invalidates_downstream(setup) -> None:
    recipe, _, _ = setup
    first, _ = fit(recipe)
    second, _ = fit(recipe, "shape_stage1.seed=12")
    assert [r.skipped for r in second] == [False, False]
    assert all(a.artifact.hash != b.artifact.hash for a, b in zip(first, second, strict=True))


def test_data_change_invalidates(setup) -> None:
    recipe, data, _ = setup
    fit(recipe)
    (data / "b.txt").write_text("new file")
    results, _ = fit(recipe)
    assert [r.skipped for r in results] == [False, False]


def test_failed_stage_leaves_no_artifact(setup) -> None:
    recipe, _, _ = setup
    from helpers import fake_stages

    fake_stages.DATA["fail"].add("pose")
    with pytest.raises(RuntimeError, match="midway"):
        fit(recipe)
    fake_stages.DATA["fail"].clear()
    store = recipe.parent / "runs" / "artifacts" / "pose"
    assert list(store.iterdir()) == []  # neither a final nor a temporary directory
    results, _ = fit(recipe)
    assert [r.skipped for r in results] == [True, False]


def test_stage_alone_needs_its_inputs(setup) -> None:
    recipe, _, _ = setup
    with pytest.raises(UserError, match="needs the 'shape_stage1' artifact"):
        fit(recipe, only=["pose"])


def test_unknown_stage_name_in_only(setup) -> None:
    recipe, _, _ = setup
    with pytest.raises(UserError, match="--stage prototypes"):
        fit(recipe, only=["prototypes"])


def test_recipe_thread_count_applies_to_every_trained_stage(
    setup, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``trainer.threads`` fixes torch's intra-op threads while a stage runs; 0 leaves them.

    Each artifact records the count it was trained with (not hashed, but it changes floats).
    """
    import torch

    from helpers import fake_stages

    seen: list[int] = []
    original = fake_stages._Counting.run

    def run(self, context):
        seen.append(torch.get_num_threads())
        return original(self, context)

    monkeypatch.setattr(fake_stages._Counting, "run", run)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        first, _ = fit(setup[0], "trainer.threads=1")
        assert seen == [1, 1]
        assert [r.artifact.record()["torch_threads"] for r in first] == [1, 1]
        torch.set_num_threads(2)
        again, _ = fit(setup[0], "trainer.threads=0", "pose.seed=6")  # pose reruns, threads kept
        assert seen[2:] == [2]
        assert again[-1].artifact.record()["torch_threads"] == 2
    finally:
        torch.set_num_threads(before)
