"""Input errors (hostile-user testing): each case exits with code 2 and one paragraph that names
the file or key and the fix, with no traceback, and writes nothing.

The classes guarded here: files that are not what they claim (binary, UTF-16, malformed text),
values outside what the consumer accepts, output paths of the wrong kind, machines that refuse
a write, runs that cannot be resumed, and exceptions from libraries caused by the input.
docs/robustness.md ("Input errors") lists every case by id.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch
from test_bad_input import Setup, _predict, _relabel, _show, setup

from gce import cli
from gce.cli import main
from gce.errors import DataError
from gce.pipeline.runner import RUN_RECORD
from helpers import fake_stages
from helpers.cli_errors import assert_input_error
from helpers.tiny_recipes import TINY_POSE

__all__ = ["setup"]  # the module-scoped fixture of test_bad_input: a tiny model file


class Case(NamedTuple):
    argv: list[str]
    expected: list[str]  # every one must be in the message: the file or key, and the fix


def _tiny(s: Setup, tmp: Path, text: str | None = None) -> Path:
    path = tmp / "tiny.yaml"
    path.write_text(text or TINY_POSE.format(runs=tmp / "runs", root=s.root))
    return path


# ----------------------------------------------------------------------------- recipe files
def binary_recipe(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    path = tmp / "model.yaml"
    path.write_bytes(b"PK\x03\x04\x00\x00\x08\x00" + bytes(range(256)))
    return Case(["fit", str(path)], [str(path), "not a text file", "recipes/synthcat.yaml"])


def utf16_recipe(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    path = tmp / "windows.yaml"
    path.write_text(TINY_POSE.format(runs=tmp / "runs", root=s.root), encoding="utf-16")
    return Case(["fit", str(path)], [str(path), "UTF-16", "Save it as UTF-8", "iconv"])


def latin1_recipe(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    path = tmp / "latin1.yaml"
    text = TINY_POSE.format(runs=tmp / "runs", root=s.root) + "description: caf\xe9\n"
    path.write_bytes(text.encode("latin-1"))
    line = text.count("\n")
    return Case(["fit", str(path)], [f"{path}: line {line} is not UTF-8", "Save the file as UTF-8"])


def override_with_unbalanced_bracket(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    item = "pose.network.gafa_neighbours=[4,"
    expected = [f"cannot parse the override '{item}'", "Close every bracket", "quote"]
    return Case(["fit", str(_tiny(s, tmp)), item], expected)


def override_with_unbalanced_brace(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    item = "pose.fusion={name: none"
    return Case(["fit", str(_tiny(s, tmp)), item], [f"override '{item}'", "Close every bracket"])


def override_with_an_empty_key_part(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    item = "pose..epochs=3"
    return Case(["config", str(_tiny(s, tmp)), item], [f"override '{item}'", "empty part"])


def trainer_settings_lightning_refuses(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    recipe = _tiny(s, tmp)
    expected = [f"{recipe}: Lightning", "does not accept the trainer settings", "'banana'"]
    return Case(["fit", str(recipe), "trainer.accelerator=banana"], [*expected, "trainer."])


def empty_recipe_under_fit(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    path = tmp / "empty.yaml"
    path.write_text("")
    expected = [str(path), "the recipe cannot run", "no 'data:' section", "no 'pose:' section"]
    return Case(["fit", str(path)], [*expected, "recipes/synthcat.yaml"])


# ----------------------------------------------------------------------------- dataset files
def _without_model_list(s: Setup, tmp: Path) -> tuple[Path, Path]:
    """A copy of the dataset whose shown frame names its models through meta.txt only."""
    root, labels = _relabel(s, tmp, lambda d: d.pop("model_list"))
    return root, labels.parent.parent / "meta.txt"


def meta_txt_with_a_non_integer_id(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    root, meta = _without_model_list(s, tmp)
    lines = meta.read_text().splitlines()
    lines[0] = "1a " + lines[0].split(maxsplit=1)[1]
    meta.write_text("\n".join(lines) + "\n")
    expected = [f"{meta}:1", "the ids must be integers", "Fix the line", "gce data check"]
    return Case(_show(root, tmp), expected)


def meta_txt_in_latin1(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    root, meta = _without_model_list(s, tmp)
    meta.write_bytes(meta.read_bytes() + "9 1 box-caf\xe9\n".encode("latin-1"))
    return Case(_show(root, tmp), [str(meta), "not UTF-8 text", "Save meta.txt as UTF-8"])


def label_with_scalar_class_ids(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    root, path = _relabel(s, tmp, lambda d: d.update(class_ids=np.int64(3)))
    expected = [f"{path}: 'class_ids' is a single value", "one entry per object", "Fix the label"]
    return Case(_show(root, tmp), expected)


def label_with_nan_instance_ids(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    def nan_first(labels: dict) -> None:
        ids = np.asarray(labels["instance_ids"], dtype=np.float64)
        ids[0] = np.nan
        labels["instance_ids"] = ids

    root, path = _relabel(s, tmp, nan_first)
    expected = [f"{path}: 'instance_ids' of object 0 is nan, not an integer id", "gce data check"]
    return Case(_show(root, tmp), expected)


# ----------------------------------------------------------------------------- output paths
def out_names_an_existing_folder_for_a_file(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    folder = tmp / "pictures"
    folder.mkdir()
    argv = [*_show(s.root, tmp)[:-1], str(folder)]
    return Case(argv, [f"--out {folder} is a folder", "name a file"])


def out_names_an_existing_file_for_a_folder(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    path = tmp / "poses.json"
    path.write_text("{}")
    expected = [f"--out {path} is a file", "name a folder"]
    return Case(_predict(s, tmp, out=path), expected)


def out_inside_an_existing_file(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    blocker = tmp / "notes.txt"
    blocker.write_text("x")
    argv = ["export", str(s.network), "--recipe", str(s.recipe), "--out", str(blocker / "m.pt")]
    return Case(argv, [f"{blocker}: ", "given on the command line or inside one"])


# ----------------------------------------------------------------------------- gce predict
def depth_scale_zero(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    argv = [*_predict(s, tmp), "--depth-scale", "0"]
    return Case(argv, ["the depth scale must be a positive number", "1000 for millimetres"])


def depth_scale_nan(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    argv = [*_predict(s, tmp), "--depth-scale", "nan"]
    return Case(argv, ["the depth scale must be a positive number", "got nan"])


def device_cuda_on_a_cpu_build(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    mp.setattr(torch.cuda, "is_available", lambda: False)
    mp.setattr(torch.version, "cuda", None)
    argv = [*_predict(s, tmp), "--device", "cuda"]
    return Case(argv, ["--device cuda", "a CPU-only build", "sees no CUDA GPU", "--device cpu"])


def negative_seed(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    return Case([*_predict(s, tmp), "--seed", "-1"], ["--seed -1", "must be >= 0"])


def device_banana(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    argv = [*_predict(s, tmp), "--device", "banana"]
    return Case(argv, ["--device", "'banana' is not a torch device name", "cpu, cuda, cuda:1"])


# ----------------------------------------------------------------------------- runs folder
def _fake_pipeline(tmp: Path, mp: pytest.MonkeyPatch) -> Path:
    """The two fast fake stages of helpers.fake_stages over a tiny data folder."""
    from gce.pipeline import runner

    mp.setattr(
        runner,
        "STAGES",
        {"shape_stage1": "helpers.fake_stages:FakeStage1", "pose": "helpers.fake_stages:FakePose"},
    )
    data = tmp / "data"
    data.mkdir(exist_ok=True)
    (data / "a.txt").write_text("x")
    mp.setitem(fake_stages.DATA, "root", data)
    mp.setitem(fake_stages.DATA, "fail", set())
    recipe = tmp / "fake.yaml"
    recipe.write_text(
        f"stages: [shape_stage1, pose]\npaths: {{runs: {tmp / 'runs'}}}\n"
        "pose:\n  image_encoder: {name: fake_points}\n  point_encoder: {name: fake_points}\n"
        "  prior: {name: fake_prior}\n  fusion: {name: fake_fusion}\n"
        "  network: {feature_dim: 8, image_feature_dim: 4}\n"
    )
    return recipe


def _refuse_under(mp: pytest.MonkeyPatch, root: Path, method: str, code: int) -> None:
    original = getattr(Path, method)

    def refusing(self: Path, *args, **kwargs):
        if self.absolute().is_relative_to(root):
            raise OSError(code, os.strerror(code), str(self))
        return original(self, *args, **kwargs)

    mp.setattr(Path, method, refusing)


def read_only_runs_folder(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    recipe = _fake_pipeline(tmp, mp)
    _refuse_under(mp, tmp / "runs", "mkdir", errno.EROFS)
    expected = [f"in {tmp / 'runs'}", "the file system is read-only (EROFS)", "=/path/with/space"]
    return Case(["fit", str(recipe)], [*expected, "wrote no artifact"])


def full_runs_folder(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    recipe = _fake_pipeline(tmp, mp)
    _refuse_under(mp, tmp / "runs", "write_text", errno.ENOSPC)
    expected = [f"in {tmp / 'runs'}", "the disk is full (ENOSPC)", "Free space", "paths.runs="]
    return Case(["fit", str(recipe)], expected)


# ----------------------------------------------------------------------------- --resume
def _interrupted_run(tmp: Path, mp: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """A fake pose stage that failed midway: its unfinished run directory, with a checkpoint."""
    recipe = _fake_pipeline(tmp, mp)
    mp.setitem(fake_stages.DATA, "fail", {"pose"})
    assert main(["fit", str(recipe)]) == 1  # the fake stage raises RuntimeError: a "bug"
    mp.setitem(fake_stages.DATA, "fail", set())
    (run_dir,) = (tmp / "runs" / "fake" / "pose").iterdir()
    (run_dir / "checkpoints").mkdir()
    torch.save({"epoch": 0, "state_dict": {}}, run_dir / "checkpoints" / "last.ckpt")
    return recipe, run_dir


def resume_from_a_truncated_last_ckpt(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    recipe, run_dir = _interrupted_run(tmp, mp)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:300])
    expected = [f"{checkpoint}: the checkpoint to resume from is truncated or corrupt"]
    return Case(["fit", str(recipe), "--resume"], [*expected, "Delete it", "without --resume"])


def resume_with_a_malformed_run_json(s: Setup, tmp: Path, mp: pytest.MonkeyPatch) -> Case:
    recipe, run_dir = _interrupted_run(tmp, mp)
    (run_dir / RUN_RECORD).write_text('{"stage": "pose", "hash": ')
    expected = [f"{run_dir / RUN_RECORD}: cannot read the run record", "without --resume"]
    return Case(["fit", str(recipe), "--resume"], [*expected, "delete that run directory"])


CASES: dict[str, Callable[[Setup, Path, pytest.MonkeyPatch], Case]] = {
    f.__name__: f
    for f in (
        binary_recipe,
        utf16_recipe,
        latin1_recipe,
        override_with_unbalanced_bracket,
        override_with_unbalanced_brace,
        override_with_an_empty_key_part,
        empty_recipe_under_fit,
        trainer_settings_lightning_refuses,
        meta_txt_with_a_non_integer_id,
        meta_txt_in_latin1,
        label_with_scalar_class_ids,
        label_with_nan_instance_ids,
        out_names_an_existing_folder_for_a_file,
        out_names_an_existing_file_for_a_folder,
        out_inside_an_existing_file,
        depth_scale_zero,
        depth_scale_nan,
        device_cuda_on_a_cpu_build,
        device_banana,
        negative_seed,
        read_only_runs_folder,
        full_runs_folder,
        resume_from_a_truncated_last_ckpt,
        resume_with_a_malformed_run_json,
    )
}
FAKE_PLUGIN_CASES = {
    "read_only_runs_folder",
    "full_runs_folder",
    "resume_from_a_truncated_last_ckpt",
    "resume_with_a_malformed_run_json",
}


@pytest.mark.parametrize("case", list(CASES))
def test_input_error_exits_2_naming_what_where_and_how(
    case: str,
    setup: Setup,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    request: pytest.FixtureRequest,
    capsys: pytest.CaptureFixture[str],
) -> None:
    if case in FAKE_PLUGIN_CASES:
        request.getfixturevalue("fake_registry")
    argv, expected = CASES[case](setup, tmp_path, monkeypatch)
    assert_input_error(capsys, argv, expected)
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.pt").exists()
    assert not list(tmp_path.glob("runs/artifacts/pose/*"))


def test_meta_txt_with_a_utf8_bom_is_read_like_one_without(
    setup: Setup, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A UTF-8 byte-order mark (Windows editors) is unambiguous: accepted, same objects."""
    root, meta = _without_model_list(setup, tmp_path)
    assert main(_show(root, tmp_path)) == 0
    plain = capsys.readouterr().out
    meta.write_bytes(b"\xef\xbb\xbf" + meta.read_bytes())
    assert main([*_show(root, tmp_path), "--force"]) == 0
    assert capsys.readouterr().out == plain and "GT object(s) drawn" in plain


def test_a_recipe_with_a_utf8_bom_validates(
    setup: Setup, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _tiny(setup, tmp_path)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert main(["config", str(path)]) == 0
    assert "stages:\n- pose" in capsys.readouterr().out


# ----------------------------------------------------------------------------- the safety net
def _raising(monkeypatch: pytest.MonkeyPatch, error: BaseException) -> None:
    def run(args) -> int:
        raise error

    monkeypatch.setattr("gce.commands.config.run", run)


def test_an_oserror_on_a_path_of_the_command_line_is_an_input_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = tmp_path / "r.yaml"
    _raising(monkeypatch, PermissionError(errno.EACCES, "Permission denied", str(recipe)))
    assert main(["config", str(recipe)]) == 2
    err = capsys.readouterr().err
    assert f"{recipe}: Permission denied" in err and "--debug" in err and "Traceback" not in err


def test_a_user_error_a_library_re_raised_is_reported_as_the_user_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        raise DataError("frames/0001.png: cannot read the image. Re-generate it.")
    except DataError as cause:
        wrapped = RuntimeError("Lightning: an exception occurred in the training loop")
        wrapped.__cause__ = cause
    _raising(monkeypatch, wrapped)
    assert main(["config", "r.yaml"]) == 2
    err = capsys.readouterr().err
    assert "error: frames/0001.png: cannot read the image. Re-generate it." in err


def test_a_dataloader_worker_traceback_is_cut_from_a_user_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (
        "Caught DataError in DataLoader worker process 0.\nOriginal Traceback (most recent call "
        'last):\n  File "x.py", line 1, in f\ngce.errors.DataError: scene01/rgb/0.png: cannot '
        "read the image."
    )
    _raising(monkeypatch, DataError(text))
    assert main(["config", "r.yaml"]) == 2
    err = capsys.readouterr().err
    assert err == "error: scene01/rgb/0.png: cannot read the image.\n"


def test_a_full_disk_anywhere_is_not_called_a_bug(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _raising(monkeypatch, OSError(errno.ENOSPC, "No space left on device", "/scratch/x.ckpt"))
    assert main(["config", "r.yaml"]) == 2
    err = capsys.readouterr().err
    assert "No space left on device writing /scratch/x.ckpt" in err and "Free space" in err


def test_out_of_memory_names_the_keys_to_lower(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _raising(monkeypatch, torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate"))
    assert main(["config", "r.yaml"]) == 2
    assert "data.batch_size" in capsys.readouterr().err


@pytest.mark.parametrize(
    "error",
    [
        ValueError("shapes (3,4) and (5,) not aligned"),
        FileNotFoundError(errno.ENOENT, "No such file or directory", "/usr/lib/gce/table.json"),
        KeyError("points"),
    ],
    ids=["numpy-like", "oserror-elsewhere", "keyerror"],
)
def test_genuine_internal_errors_still_say_so(
    error: Exception, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _raising(monkeypatch, error)
    assert main(["config", "r.yaml"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error" in err and "--debug" in err


def test_the_debug_flag_shows_the_traceback_of_a_classified_input_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = tmp_path / "r.yaml"
    _raising(monkeypatch, PermissionError(errno.EACCES, "Permission denied", str(recipe)))
    assert main(["--debug", "config", str(recipe)]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_a_closed_stdout_pipe_exits_quietly(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _raising(monkeypatch, BrokenPipeError(errno.EPIPE, "Broken pipe"))
    monkeypatch.setattr(cli.sys, "stdout", cli.sys.stdout)  # restored after the test
    assert main(["config", "r.yaml"]) == 141
    assert capsys.readouterr().err == ""
