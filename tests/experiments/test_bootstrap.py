"""``gce compare --ci``: the paired, scene-clustered bootstrap of a row difference."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gce import cli
from gce.errors import UserError
from gce.experiments.bootstrap import (
    bootstrap_difference,
    match_table,
    parse_metric,
    scene_clusters,
    seed_half_width,
)
from gce.metrics.evaluate import evaluate_path
from gce.metrics.results_io import EvaluationWarning, write_results
from gce.metrics.tables import write_tables

METRICS = ("IoU50", "10deg5cm")
SIZE = np.array([0.5, 0.6, 0.62])


def _rt(rotation: np.ndarray, t: np.ndarray, s: float = 0.2) -> np.ndarray:
    RT = np.eye(4)
    RT[:3, :3] = s * rotation
    RT[:3, 3] = t
    return RT


def _scenes(seed: int, scenes: int, frames: int = 6) -> list[tuple[str, dict]]:
    """GT of a test set: 3 objects of random NOCS classes per frame, with visible fractions."""
    rng = np.random.default_rng(seed)
    out = []
    for s in range(scenes):
        for f in range(frames):
            ids = rng.integers(1, 7, 3)
            rotations = Rotation.random(3, random_state=rng).as_matrix()
            ts = np.stack([[x, 0.0, 1.0] for x in (-0.6, 0.0, 0.6)])
            out.append(
                (
                    f"scene{s:02d}/{f:06d}",
                    {
                        "gt_class_ids": ids.astype(np.int32),
                        "gt_RTs": np.stack([_rt(r, t) for r, t in zip(rotations, ts, strict=True)]),
                        "gt_scales": np.tile(SIZE, (3, 1)),
                        "gt_handle_visibility": np.ones(3, dtype=np.int64),
                        "gt_visib_fract": rng.random(3),
                    },
                )
            )
    return out


def _predict(gts: list[tuple[str, dict]], seed: int, noise: float) -> list[tuple[str, dict]]:
    """Noisy copies of the GT (translation noise ``noise`` m, rotation ~6 deg x noise / 2 cm)."""
    rng = np.random.default_rng(seed)
    out = []
    for key, gt in gts:
        RTs = gt["gt_RTs"].copy()
        for k in range(len(RTs)):
            jitter = Rotation.from_rotvec(rng.normal(0, np.deg2rad(6 * noise / 0.02), 3))
            RTs[k, :3, :3] = RTs[k, :3, :3] @ jitter.as_matrix()
            RTs[k, :3, 3] += rng.normal(0, noise, 3)
        out.append(
            (
                key,
                {
                    **gt,
                    "pred_class_ids": gt["gt_class_ids"].copy(),
                    "pred_RTs": RTs,
                    "pred_scales": gt["gt_scales"].copy(),
                    "pred_scores": rng.random(len(RTs)),
                },
            )
        )
    return out


def _table(tmp_path: Path, name: str, results: list[tuple[str, dict]]):
    folder = tmp_path / name
    write_results(folder, results)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EvaluationWarning)
        return match_table(folder, "nocs", "legacy", METRICS)


def test_metric_names_parse_and_scenes_are_the_result_folders() -> None:
    assert parse_metric("IoU50") == ("iou", 0.5)
    assert parse_metric("10deg5cm") == ("pose", (10.0, 5.0))
    with pytest.raises(UserError, match="cannot bootstrap"):
        parse_metric("chamfer")
    clusters, scenes = scene_clusters(["s1/0", "s1/1", "s2/0", "loose"])
    assert clusters.tolist() == [0, 0, 1, 2] and scenes == ["s1", "s2", "loose"]


def test_the_full_data_value_is_the_protocols_table_overall_and_per_bin(tmp_path: Path) -> None:
    results = _predict(_scenes(0, 8), 1, 0.02)
    table = _table(tmp_path, "run", results)
    values = table.values(np.ones((1, len(table.images))))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EvaluationWarning)
        (protocol,) = evaluate_path(
            tmp_path / "run", "nocs", "legacy", visibility_bins=(0, 0.3, 0.6, 1)
        )
    for metric in METRICS:
        assert values[("all", metric)][0] == pytest.approx(
            protocol.metrics()[metric]["mean"], abs=1e-4
        )
        for entry in protocol.binned_metrics():
            expected = entry["metrics"][metric]["mean"]
            assert values[(entry["bin"], metric)][0] == pytest.approx(expected, abs=1e-4)


def test_a_constant_shift_gives_an_interval_at_the_shift(tmp_path: Path) -> None:
    # every scene: 10 frames of one bottle; row B misses 2 of every 10 with its lowest scores,
    # so any resample of scenes scores A = 100 and B = 80 at every metric: the shift is 20.
    gts = []
    for s in range(6):
        for f in range(10):
            gts.append(
                (
                    f"scene{s}/{f:06d}",
                    {
                        "gt_class_ids": np.array([1], dtype=np.int32),
                        "gt_RTs": _rt(np.eye(3), np.array([0.0, 0.0, 1.0]))[None],
                        "gt_scales": SIZE[None],
                        "gt_visib_fract": np.array([0.5]),
                    },
                )
            )

    def rows(miss: bool) -> list[tuple[str, dict]]:
        out = []
        for k, (key, gt) in enumerate(gts):
            RT = gt["gt_RTs"].copy()
            wrong = miss and k % 10 < 2
            if wrong:
                RT[0, :3, 3] += 5.0  # far away: a false positive, and the GT is missed
            score = 0.01 * (k % 10) + (0.0 if wrong else 0.5) + 0.001 * k
            prediction = {
                "pred_class_ids": gt["gt_class_ids"],
                "pred_RTs": RT,
                "pred_scales": gt["gt_scales"],
                "pred_scores": np.array([score]),
            }
            out.append((key, {**gt, **prediction}))
        return out

    a, b = _table(tmp_path, "a", rows(False)), _table(tmp_path, "b", rows(True))
    result = bootstrap_difference({0: a}, {0: b}, resamples=1000, seed=3)
    # the pose APs count only GT matched at IoU 0.1 (the reference's recall), so B's missed
    # GT do not lower them: the shift is 20 at IoU50 and 0 at 10deg5cm
    for metric, (value_b, shift) in {"IoU50": (80.0, 20.0), "10deg5cm": (100.0, 0.0)}.items():
        interval = result.intervals[("all", metric)]
        assert interval.a == pytest.approx(100.0) and interval.b == pytest.approx(value_b)
        assert interval.estimate == pytest.approx(shift)
        assert interval.low == pytest.approx(shift) and interval.high == pytest.approx(shift)


def test_equal_methods_give_an_interval_around_0_that_narrows_with_more_scenes(
    tmp_path: Path,
) -> None:
    widths = []
    for scenes in (8, 32):
        gts = _scenes(10 + scenes, scenes)
        a = _table(tmp_path, f"a{scenes}", _predict(gts, 100, 0.03))
        b = _table(tmp_path, f"b{scenes}", _predict(gts, 200, 0.03))
        result = bootstrap_difference({0: a}, {0: b}, resamples=1000, seed=0)
        assert result.scenes == scenes and result.resamples == 1000
        for metric in METRICS:
            interval = result.intervals[("all", metric)]
            assert interval.low < 0 < interval.high
            assert interval.low <= interval.estimate <= interval.high
        widths.append(
            np.mean(
                [
                    result.intervals[("all", m)].high - result.intervals[("all", m)].low
                    for m in METRICS
                ]
            )
        )
        assert {k[0] for k in result.intervals} == {"all", "[0, 0.3)", "[0.3, 0.6)", "[0.6, 1]"}
    assert widths[1] < 0.75 * widths[0]


def test_seeds_pair_by_value_and_the_test_sets_must_match(tmp_path: Path) -> None:
    gts = _scenes(4, 4)
    a0 = _table(tmp_path, "a0", _predict(gts, 1, 0.02))
    a1 = _table(tmp_path, "a1", _predict(gts, 2, 0.05))
    b1 = _table(tmp_path, "b1", _predict(gts, 3, 0.02))
    paired = bootstrap_difference({0: a0, 1: a1}, {1: b1, 7: a0}, resamples=50)
    assert paired.seeds == (1,)  # only seed 1 is in both rows
    assert paired.intervals[("all", "IoU50")].a == pytest.approx(
        a1.values(np.ones((1, len(a1.images))))[("all", "IoU50")][0]
    )
    with pytest.raises(UserError, match="share no seed"):
        bootstrap_difference({0: a0}, {1: b1})
    other = _table(tmp_path, "other", _predict(_scenes(5, 3), 1, 0.02))
    with pytest.raises(UserError, match="different test images"):
        bootstrap_difference({0: a0}, {0: other})


def test_results_without_visibility_bootstrap_overall_and_say_so(tmp_path: Path) -> None:
    gts = [(k, {f: v for f, v in g.items() if f != "gt_visib_fract"}) for k, g in _scenes(6, 4)]
    a = _table(tmp_path, "a", _predict(gts, 1, 0.02))
    b = _table(tmp_path, "b", _predict(gts, 2, 0.02))
    result = bootstrap_difference({0: a}, {0: b}, resamples=100)
    assert {k[0] for k in result.intervals} == {"all"}
    assert "no visibility data" in result.absent


def _artifact(store: Path, name: str, fusion: str, seed: int, results) -> Path:
    path = store / "pose" / name
    write_results(path / "results", results)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EvaluationWarning)
        (table,) = evaluate_path(path / "results", "nocs", "legacy")
    write_tables(table, path)
    record = {
        "stage": "pose",
        "hash": name,
        "recipe": "recipes/tiny.yaml",
        "overrides": [f"pose.fusion={fusion}", f"seed={seed}"],
        "config": {"seed": seed},
    }
    (path / "artifact.json").write_text(json.dumps(record))
    return path


def test_gce_compare_ci(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gts = _scenes(7, 5)
    store = tmp_path / "artifacts"
    for seed in (0, 1):
        _artifact(store, f"k{seed}", "gce_key", seed, _predict(gts, 10 + seed, 0.02))
        _artifact(store, f"v{seed}", "gce_value", seed, _predict(gts, 20 + seed, 0.04))
    out = tmp_path / "cmp"
    argv = ["compare", str(store), "--metrics", "IoU50,10deg5cm", "--ci", "--resamples", "200"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pose.fusion=gce_value − pose.fusion=gce_key" in printed
    document = json.loads((out / "compare_ci.json").read_text())
    assert document[0]["seeds"] == [0, 1] and document[0]["resamples"] == 200
    overall = [i for i in document[0]["intervals"] if i["bin"] == "all"]
    assert [i["metric"] for i in overall] == ["IoU50", "10deg5cm"]
    assert overall[1]["estimate"] < 0  # the noisier row is worse at 10deg5cm
    for interval in overall:  # training randomness beside the bootstrap: the seeds' own spread
        differences = interval["seed_differences"]
        assert len(differences) == 2
        assert np.mean(differences) == pytest.approx(interval["estimate"])
        assert interval["seed_half_width"] == pytest.approx(seed_half_width(differences))
    markdown = (out / "compare_ci.md").read_text()
    assert "| visible |" in markdown and "Seed differences (0,1), all objects: IoU50 " in markdown
    assert cli.main([*argv, "--baseline", "pose.fusion=nope"]) == 2
    for seed in (0, 1):  # an artifact without result files cannot be resampled
        for file in (store / "pose" / f"v{seed}" / "results").rglob("*.pkl"):
            file.unlink()
        (store / "pose" / f"v{seed}" / "results").rename(store / "pose" / f"v{seed}" / "gone")
    assert cli.main(argv) == 2
    assert "no results/ folder" in capsys.readouterr().err


def test_seed_half_width_is_the_paired_t_interval() -> None:
    """Three seed differences: t(2) at 97.5 % is 4.303, so ±4.303 · sd / √3."""
    differences = [-4.5, -2.9, -3.4]
    expected = 4.302653 * np.std(differences, ddof=1) / np.sqrt(3)
    assert seed_half_width(differences) == pytest.approx(expected, rel=1e-6)
    assert seed_half_width(differences) == pytest.approx(2.03, abs=0.01)
    assert seed_half_width(differences, level=0.9) < seed_half_width(differences)
    assert seed_half_width([*differences, float("nan")]) == pytest.approx(expected, rel=1e-6)
    assert np.isnan(seed_half_width([1.0])) and np.isnan(seed_half_width([]))
