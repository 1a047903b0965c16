import argparse
import shutil

import cv2
import numpy as np

from gce.commands import data as commands


def _run(add, run, argv):
    parser = argparse.ArgumentParser()
    add(parser)
    return run(parser.parse_args(argv))


def test_check_is_clean_on_the_fixture_and_fails_on_a_broken_copy(housecat, tmp_path, capsys):
    root, _ = housecat
    assert _run(commands.add_check_arguments, commands.run_check, [str(root)]) == 0
    assert "OK" in capsys.readouterr().out
    copy = tmp_path / "hc"
    shutil.copytree(root, copy)
    for name in ("000000.png", "000001.png"):
        (copy / "test_scene1" / "instance" / name).unlink()
    assert _run(commands.add_check_arguments, commands.run_check, [str(copy)]) == 1
    out = capsys.readouterr().out
    assert "2  missing instance mask" in out and "test_scene1/instance/000000.png" in out


def test_check_nocs_format(nocs, capsys):
    root, _ = nocs
    assert (
        _run(commands.add_check_arguments, commands.run_check, [str(root), "--format", "nocs"]) == 0
    )


def test_show_draws_gt_boxes_on_the_objects(housecat, tmp_path, capsys):
    root, written = housecat
    out = tmp_path / "show.png"
    argv = [str(root), "--split", "test", "--index", "0", "--out", str(out)]
    assert _run(commands.add_show_arguments, commands.run_show, argv) == 0
    image = cv2.imread(str(out))[:, :, ::-1]
    green = (image[:, :, 1] > 150) & (image[:, :, 0] < 60) & (image[:, :, 2] < 60)
    y1, x1, y2, x2 = written["test_scene1/000000"]["bboxes"][0]
    near_box = green[max(y1 - 8, 0) : y2 + 8, max(x1 - 8, 0) : x2 + 8]
    assert near_box.sum() > 20  # box edges drawn around the first object
    assert "3 GT object(s)" in capsys.readouterr().out


def test_show_rejects_an_out_of_range_index(housecat, tmp_path):
    root, _ = housecat
    import pytest

    from gce.errors import UserError

    with pytest.raises(UserError, match="out of range"):
        _run(
            commands.add_show_arguments,
            commands.run_show,
            [str(root), "--index", "99", "--out", str(tmp_path / "x.png")],
        )


def test_stats_counts_frames_and_instances(housecat, capsys):
    root, _ = housecat
    assert _run(commands.add_stats_arguments, commands.run_stats, [str(root)]) == 0
    lines = capsys.readouterr().out.splitlines()
    train_box = next(line for line in lines if line.startswith("train") and " box " in line)
    assert train_box.split()[2:] == ["4", "4", "1"]  # frames, objects, instances
    assert any(line.startswith("test") and "bottle" in line for line in lines)
    assert np.all([len(line.split()) >= 3 for line in lines[1:]])
