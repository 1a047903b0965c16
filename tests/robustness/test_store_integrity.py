"""Store integrity: an artifact is reused only when it matches the manifest written with it.

Each stored artifact carries ``manifest.sha256.json`` (path, size and sha256 of every file).
Sizes are checked on every reuse, contents on the first reuse and with ``gce fit --verify``;
a damaged artifact (or one an older gce wrote without a manifest) is refused with the
``--stage S --force`` that rebuilds it, and never reused.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gce.cli import main
from gce.pipeline import manifest
from gce.pipeline.store import VERIFIED


@pytest.fixture
def fitted(fake_stage_recipe, capsys: pytest.CaptureFixture[str]):
    """The two fake stages fitted once: ``(recipe, run log, {stage: artifact dir})``."""
    recipe, _, log = fake_stage_recipe
    assert main(["fit", str(recipe)]) == 0
    capsys.readouterr()
    store = recipe.parent / "runs" / "artifacts"
    dirs = {
        stage: next(p for p in (store / stage).iterdir() if not p.name.startswith("."))
        for stage in ("shape_stage1", "pose")
    }
    return recipe, log, dirs


def runs(log: Path) -> list[str]:
    return log.read_text().split()


def refused(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run ``gce`` expecting exit code 2; return its one-paragraph message."""
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "Traceback" not in err
    return err


def test_every_artifact_has_a_manifest_of_all_its_files(fitted) -> None:
    _, _, dirs = fitted
    for directory in dirs.values():
        files = json.loads((directory / manifest.MANIFEST).read_text())["files"]
        written = {p.name for p in directory.iterdir() if p.name != manifest.MANIFEST}
        assert {"artifact.json", "out.json"} <= set(files) == written - {VERIFIED}
        assert files["out.json"]["size"] == (directory / "out.json").stat().st_size
        assert files["out.json"]["sha256"] == manifest.sha256_file(directory / "out.json")


def test_truncated_record_is_refused_with_the_force_fix_and_force_rebuilds(
    fitted, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe, log, dirs = fitted
    record = dirs["shape_stage1"] / "artifact.json"
    record.write_bytes(record.read_bytes()[:20])
    err = refused(capsys, ["fit", str(recipe)])
    assert f"{dirs['shape_stage1']}: damaged artifact, not reused" in err
    assert "artifact.json has 20 bytes" in err
    assert f"`gce fit {recipe} --stage shape_stage1 --force` rebuilds it" in err
    assert runs(log) == ["shape_stage1", "pose"]  # nothing ran on the damaged artifact

    assert main(["fit", str(recipe), "--stage", "shape_stage1", "--force"]) == 0
    assert main(["fit", str(recipe)]) == 0  # the rebuilt one (same hash) is reused
    assert runs(log) == ["shape_stage1", "pose", "shape_stage1"]
    assert json.loads(record.read_text())["stage"] == "shape_stage1"


def test_deleted_file_is_refused_also_when_it_is_only_an_input(
    fitted, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--stage pose`` reads the stage-1 artifact as an input: it is checked the same way."""
    recipe, log, dirs = fitted
    (dirs["shape_stage1"] / "out.json").unlink()
    err = refused(capsys, ["fit", str(recipe), "--stage", "pose", "--force"])
    assert "out.json is missing" in err and "--stage shape_stage1 --force" in err
    assert runs(log) == ["shape_stage1", "pose"]


def test_changed_content_is_caught_on_first_reuse_and_with_verify(
    fitted, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe, _, dirs = fitted
    out = dirs["pose"] / "out.json"
    original = out.read_bytes()
    out.write_bytes(original.replace(b"5", b"6"))  # same size, other numbers
    err = refused(capsys, ["fit", str(recipe)])
    assert "the content of out.json differs from its manifest" in err

    out.write_bytes(original)
    assert main(["fit", str(recipe)]) == 0  # first reuse: hashed once, remembered
    out.write_bytes(original.replace(b"5", b"6"))
    err = refused(capsys, ["fit", str(recipe), "--verify"])
    assert "the content of out.json differs from its manifest" in err


@pytest.mark.parametrize(
    "damage",
    [
        pytest.param(lambda d: (d / manifest.MANIFEST).unlink(), id="no manifest (older gce)"),
        pytest.param(
            lambda d: (d / manifest.MANIFEST).write_text('{"files": {"out'), id="truncated"
        ),
    ],
)
def test_artifact_without_a_readable_manifest_is_refused(
    fitted, capsys: pytest.CaptureFixture[str], damage
) -> None:
    recipe, log, dirs = fitted
    damage(dirs["pose"])
    err = refused(capsys, ["fit", str(recipe)])
    assert f"{dirs['pose']}: damaged artifact, not reused" in err
    assert manifest.MANIFEST in err and "--stage pose --force` rebuilds it" in err
    assert runs(log) == ["shape_stage1", "pose"]


def test_export_refuses_a_pose_artifact_with_a_truncated_network(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``gce export ART`` checks the artifact against its manifest before reading anything."""
    artifact = tmp_path / "artifacts" / "pose" / "0123456789abcdef"
    artifact.mkdir(parents=True)
    (artifact / "artifact.json").write_text(json.dumps({"stage": "pose"}))
    (artifact / "network.pt").write_bytes(b"\0" * 64)
    manifest.write(artifact)
    (artifact / "network.pt").write_bytes(b"\0" * 10)
    err = refused(capsys, ["export", str(artifact), "--out", str(tmp_path / "model.pt")])
    assert "network.pt has 10 bytes, its manifest says 64" in err
    assert not (tmp_path / "model.pt").exists()


def test_runs_folder_inside_the_data_root_does_not_retrain(
    fake_stage_recipe, capsys: pytest.CaptureFixture[str]
) -> None:
    """``paths.runs`` under ``data.root``: what gce writes never changes the data fingerprint."""
    recipe, data, log = fake_stage_recipe
    runs_inside = f"paths.runs={data / 'runs'}"
    assert main(["fit", str(recipe), runs_inside]) == 0
    assert main(["fit", str(recipe), runs_inside]) == 0
    assert runs(log) == ["shape_stage1", "pose"]  # the second fit reused both
    (data / "b.txt").write_text("new data")  # a real change still retrains
    assert main(["fit", str(recipe), runs_inside]) == 0
    assert runs(log) == ["shape_stage1", "pose"] * 2


def test_runs_folder_equal_to_the_data_root_is_refused(
    fake_stage_recipe, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe, data, log = fake_stage_recipe
    err = refused(capsys, ["fit", str(recipe), f"paths.runs={data}"])
    assert f"data path {data} is also where gce writes its runs" in err
    assert not log.exists()
