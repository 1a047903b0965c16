"""A truncated or foreign ``sweep.json``: ``gce sweep`` and ``gce compare`` exit 2 with what,
where and how to fix it, never a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from gce import cli


@pytest.mark.parametrize(
    ("content", "what"),
    [
        ('{"name": "s", "grid": {"recipe": ', "is not valid JSON"),
        ('["not", "a", "sweep"]', "JSON list, not an object"),
        ('{"grid": {}, "points": [{"name": "a", "status": "exploded"}]}', "status 'exploded'"),
    ],
)
def test_bad_sweep_json_is_an_exit_2_message(
    fake_stage_recipe, content: str, what: str, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = fake_stage_recipe[0]
    directory = recipe.parent / "runs" / "sweeps" / "s"
    directory.mkdir(parents=True)
    (directory / "sweep.json").write_text(content)
    assert cli.main(["sweep", str(recipe), "pose.epochs=1,2", "--name", "s"]) == 2
    assert cli.main(["compare", str(directory)]) == 2
    err = capsys.readouterr().err
    assert err.count(what) == 2 and err.count(str(directory / "sweep.json")) >= 2
    assert "delete it and rerun that `gce sweep` command" in err and "Traceback" not in err
    assert Path(directory / "sweep.json").read_text() == content  # left as it was
