"""The data fingerprint hashes content: not the data's location, not its file times.

And the artifact hash of a config: options added later leave earlier hashes unchanged.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import pytest

from gce.config.network import NetworkConfig
from gce.config.schema import added_option
from gce.errors import DataError
from gce.pipeline.store import (
    FINGERPRINT_CACHE,
    artifact_hash,
    canonical_json,
    fingerprint_data,
)


def _data(root: Path) -> Path:
    (root / "scene01" / "rgb").mkdir(parents=True)
    (root / "scene01" / "rgb" / "000000.png").write_bytes(b"\x89PNG pixels")
    (root / "scene01" / "meta.txt").write_text("1 box\n")
    return root


def test_a_copy_elsewhere_and_a_touch_keep_the_fingerprint(tmp_path: Path) -> None:
    data = _data(tmp_path / "clone_a" / "data")
    first = fingerprint_data([data])
    copy = tmp_path / "clone_b" / "data"
    shutil.copytree(data, copy)
    os.utime(copy / "scene01" / "meta.txt", (1, 1))
    assert fingerprint_data([copy]) == first
    (copy / "scene01" / "meta.txt").write_text("1 cup\n")  # same size, new content
    assert fingerprint_data([copy]) != first
    (copy / "scene01" / "meta.txt").rename(copy / "scene01" / "meta2.txt")
    assert fingerprint_data([copy]) != fingerprint_data([data])


def test_a_manifest_stands_for_its_folder(tmp_path: Path) -> None:
    a, b = _data(tmp_path / "a"), _data(tmp_path / "b")
    for root in (a, b):
        (root / "synthcat.json").write_text('{"format": "synthcat", "config": {"seed": 0}}')
    (b / "scene01" / "extra.txt").write_text("ignored: the manifest says what is there")
    assert fingerprint_data([a]) == fingerprint_data([b])
    (b / "synthcat.json").write_text('{"format": "synthcat", "config": {"seed": 1}}')
    assert fingerprint_data([a]) != fingerprint_data([b])


def test_a_single_file_is_its_content(tmp_path: Path) -> None:
    (tmp_path / "weights.pth").write_bytes(b"weights")
    (tmp_path / "renamed.pth").write_bytes(b"weights")
    assert fingerprint_data([tmp_path / "weights.pth"]) == fingerprint_data(
        [tmp_path / "renamed.pth"]
    )


def test_hashes_are_cached_by_size_and_mtime(tmp_path: Path) -> None:
    data, cache = _data(tmp_path / "data"), tmp_path / "store" / FINGERPRINT_CACHE
    first = fingerprint_data([data], cache=cache)
    assert len(list(cache.glob("*.json"))) == 1
    meta = data / "scene01" / "meta.txt"
    stat = meta.stat()
    meta.write_text("1 cup\n")  # same size; the mtime is put back: the cache answers
    os.utime(meta, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert fingerprint_data([data], cache=cache) == first
    assert fingerprint_data([data]) != first  # without the cache, the content is read
    os.utime(meta, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    assert fingerprint_data([data], cache=cache) == fingerprint_data([data])


def test_the_runs_folder_inside_the_data_root_is_skipped(tmp_path: Path) -> None:
    data = _data(tmp_path / "data")
    before = fingerprint_data([data])
    runs = data / "runs"
    (runs / "artifacts" / "pose").mkdir(parents=True)
    (runs / "artifacts" / "pose" / "network.pt").write_bytes(b"trained")
    cache = runs / "artifacts" / FINGERPRINT_CACHE
    assert fingerprint_data([data], cache=cache, exclude=[runs]) == before
    assert fingerprint_data([data], cache=cache, exclude=[runs]) == before  # cache written inside
    assert fingerprint_data([data]) != before


def test_a_missing_path_names_it(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        fingerprint_data([tmp_path / "nowhere"])


def test_a_recipe_on_a_copy_of_its_data_resolves_to_the_same_artifacts(
    tmp_path: Path, synthcat_root: Path
) -> None:
    """Every stage of synthcat.yaml: the data root's location enters no hash, its content does."""
    from gce.config.recipe import load_recipe
    from gce.pipeline.runner import Pipeline

    recipes = Path(__file__).parents[2] / "recipes"

    def hashes(root: Path, runs: Path) -> dict[str, str]:
        overrides = [str(recipes / "tiny.yaml"), f"data.root={root}", f"paths.runs={runs}"]
        loaded = load_recipe(recipes / "synthcat.yaml", [*overrides, "data.generate=null"])
        pipeline = Pipeline(loaded, log=lambda line: None)
        return {stage: pipeline.artifact_hash(stage) for stage in loaded.recipe.stages}

    first = hashes(synthcat_root, tmp_path / "runs_a")
    copy = tmp_path / "elsewhere" / "synthcat"
    shutil.copytree(synthcat_root, copy)
    assert hashes(copy, tmp_path / "runs_b") == first
    (copy / "synthcat.json").unlink()  # no manifest: every file's content is hashed
    without = hashes(copy, tmp_path / "runs_b")
    second = tmp_path / "again"
    shutil.copytree(copy, second)
    assert hashes(second, tmp_path / "runs_c") == without != first


def test_an_added_option_at_its_default_keeps_earlier_hashes() -> None:
    @dataclasses.dataclass
    class Before:
        width: int = 8

    @dataclasses.dataclass
    class After:
        width: int = 8
        head: str = added_option("old")

    def pose_hash(config: object) -> str:
        return artifact_hash("pose", config, {}, "data")

    assert pose_hash(After()) == pose_hash(Before())
    assert pose_hash(After(head="new")) != pose_hash(Before())
    assert pose_hash(After(width=9)) != pose_hash(Before())
    # The pose network's new head options are such options: the paper's network hashes as before.
    assert "pose_rotation" not in canonical_json(NetworkConfig())
    assert "pose_rotation" in canonical_json(NetworkConfig(pose_rotation="procrustes_residual"))
