"""Stage 1 on tiny synthetic categories: curriculum, artifact, report."""

import itertools
import json
import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from gce.errors import DataError, UserError
from gce.geometry.chamfer import chamfer_distance
from gce.ssr.stage1_artifact import load_stage1_artifact, save_stage1_artifact
from gce.ssr.stage1_report import reconstruction_report, write_report
from gce.tasks.shape_stage1 import Config, ShapeStage1Task

POINTS = 64


def _box(extents, rng):
    """Surface points of an axis-aligned box (area-weighted faces), centred."""
    ex = np.asarray(extents) / 2
    faces = [(0, ex[1] * ex[2]), (1, ex[0] * ex[2]), (2, ex[0] * ex[1])]
    weights = np.array([w for _, w in faces] * 2)
    choice = rng.choice(6, POINTS, p=weights / weights.sum())
    pts = rng.uniform(-1, 1, (POINTS, 3)) * ex
    axis = choice % 3
    pts[np.arange(POINTS), axis] = np.where(choice < 3, 1, -1) * ex[axis]
    return pts


def _ellipsoid(axes, rng):
    direction = rng.normal(size=(POINTS, 3))
    return direction / np.linalg.norm(direction, axis=1, keepdims=True) * np.asarray(axes) / 2


def _nocs(points):
    diagonal = np.linalg.norm(points.max(0) - points.min(0))
    return torch.tensor(points / diagonal, dtype=torch.float32)


class Clouds(Dataset):
    def __init__(self, clouds, categories):
        self.clouds, self.categories = clouds, categories

    def __len__(self):
        return len(self.clouds)

    def __getitem__(self, index):
        return {
            "points": self.clouds[index],
            "category": torch.tensor(self.categories[index]),
            "instance_id": torch.tensor(index),
        }


def _data():
    rng = np.random.default_rng(0)
    clouds, instances = [], []
    for j in range(6):
        clouds.append(_nocs(_box([1.0, 0.4 + 0.15 * j, 0.3 + 0.05 * j], rng)))
        instances.append((f"box-{j}", 0))
    for j in range(6):
        clouds.append(_nocs(_ellipsoid([1.0, 1.0 - 0.1 * j, 0.5], rng)))
        instances.append((f"ellipsoid-{j}", 1))
    return clouds, instances


CONFIG = Config(
    num_points=POINTS,
    num_basis=2,
    lr=0.01,
    code_lr=0.05,
    plateau_tolerance=1e-3,
    plateau_patience=3,
    phase_max_epochs=12,
    kmeans_iterations=3,
    seed=0,
)


def _trainer(epochs):
    return pl.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    clouds, instances = _data()
    # persistent workers: the prototype initialisation must not consume the first epoch
    loader = DataLoader(
        Clouds(clouds, [c for _, c in instances]),
        batch_size=12,
        shuffle=True,
        num_workers=1,
        persistent_workers=True,
    )
    task = ShapeStage1Task(CONFIG, instances, ["box", "ellipsoid"])
    _trainer(60).fit(task, loader)
    task.measure(DataLoader(Clouds(clouds, [c for _, c in instances]), batch_size=12))
    return task, clouds


def test_curriculum_reaches_every_phase_and_each_lowers_the_loss(fitted):
    task, _ = fitted
    schedule = task.schedule()
    for k, name in enumerate(("box", "ellipsoid")):
        records = schedule[name]
        assert [r["phase"] for r in records] == ["prototype", "scale", "basis_1", "basis_2"]
        assert all(r["reason"] in ("plateau", "cap") for r in records[:-1])
        ends = [r["end_loss"] for r in records]
        assert all(b < a for a, b in itertools.pairwise(ends)), (name, ends)
        # each activation itself lowers the loss: the 3 epochs after it gain more than twice
        # what the 3 epochs before it did
        losses = task.curricula[k].losses
        assert len(losses) == 60  # every epoch trained and counted
        for record in records[1:]:
            start = record["start_epoch"]
            before = losses[start - 4] - losses[start - 1]
            after = losses[start - 1] - losses[start + 2]
            assert after > 2 * max(before, 0.0), (name, record["phase"], before, after)
    assert int(task.model.active_basis.min()) == 2 and bool(task.model.scale_active.all())


def test_per_category_chamfer_is_logged(fitted):
    task, _ = fitted
    logged = task.trainer.callback_metrics
    assert {"train/chamfer/box", "train/chamfer/ellipsoid", "curriculum/box"} <= set(logged)
    assert float(logged["curriculum/box"]) == 3.0


def test_artifact_round_trip_reproduces_reconstructions_and_chamfers(fitted, tmp_path):
    task, clouds = fitted
    artifact = task.to_artifact()
    save_stage1_artifact(tmp_path / "stage1", artifact)
    loaded = load_stage1_artifact(tmp_path / "stage1")
    assert loaded.category_names == ["box", "ellipsoid"]
    assert loaded.prototypes.shape == (2, POINTS, 3) and loaded.basis.shape == (2, 2, POINTS, 3)
    assert [i.model_id for i in loaded.instances] == [m for m, _ in task.instances]
    # unit-RMS gauge: every basis vector has unit RMS point norm
    rms = loaded.basis.pow(2).sum(-1).mean(-1).sqrt()
    assert torch.allclose(rms, torch.ones_like(rms), atol=1e-5)
    recon = loaded.reconstruct_instances()
    with torch.no_grad():
        live = task.reconstruct(torch.tensor([c for _, c in task.instances]), torch.arange(12))
    assert torch.allclose(recon, live, atol=1e-5)
    measured = chamfer_distance(recon, torch.stack(clouds), reduction="none")
    stored = torch.tensor([i.chamfer for i in loaded.instances], dtype=torch.float32)
    assert torch.allclose(measured, stored, rtol=1e-4, atol=1e-8)
    assert all(s > 0 for i in loaded.instances for s in i.scale)
    _, _, scales, _ = loaded.code_table()
    for k in (0, 1):  # the mean scale is folded into c and V: geometric mean 1 per category
        rows = [r for r, i in enumerate(loaded.instances) if i.category == k]
        assert torch.allclose(scales[rows].log().mean(0), torch.zeros(3), atol=1e-5)
    assert loaded.instance_index()["box-3"] == 3
    model = loaded.to_model()
    _, codes, scale, _ = loaded.code_table()
    category = torch.tensor([i.category for i in loaded.instances])
    assert torch.allclose(model(category, codes, scale), recon, atol=1e-6)


def test_reconstruction_beats_the_prototype_alone(fitted):
    task, clouds = fitted
    artifact = task.to_artifact()
    category = torch.tensor([i.category for i in artifact.instances])
    prototype_cd = chamfer_distance(
        artifact.prototypes[category], torch.stack(clouds), reduction="none"
    )
    stored = torch.tensor([i.chamfer for i in artifact.instances])
    assert stored.mean() < 0.5 * prototype_cd.mean()


def test_unknown_version_and_missing_files_are_refused(fitted, tmp_path):
    task, _ = fitted
    directory = save_stage1_artifact(tmp_path / "a", task.to_artifact())
    header = json.loads((directory / "format.json").read_text())
    header["version"] = 99
    (directory / "format.json").write_text(json.dumps(header))
    with pytest.raises(UserError, match="version 99"):
        load_stage1_artifact(directory)
    with pytest.raises(DataError, match=r"format\.json"):
        load_stage1_artifact(tmp_path / "nothing")


def test_report_in_the_paper_format(fitted, tmp_path):
    task, _ = fitted
    artifact = task.to_artifact()
    report = reconstruction_report(artifact)
    per_category = [
        1e3 * np.mean([i.chamfer for i in artifact.instances if i.category == k]) for k in (0, 1)
    ]
    assert report.chamfer["box"] == pytest.approx(per_category[0])
    assert report.average == pytest.approx(np.mean(per_category))
    paths = write_report(report, tmp_path)
    markdown = paths["markdown"].read_text()
    assert "| Category | box | ellipsoid | Average |" in markdown
    assert f"| Chamfer Distance | {per_category[0]:.2f} | {per_category[1]:.2f} |" in markdown
    assert "basis_2" in markdown
    rows = paths["csv"].read_text().splitlines()
    assert rows[0] == "category,instances,chamfer_e-3" and rows[-1].startswith("Average,12,")
    assert json.loads(paths["json"].read_text())["average"] == pytest.approx(report.average)


def test_metric_frame_reports_nocs_chamfer():
    clouds, instances = _data()
    metric = [c * 3.0 for c in clouds[:2]]
    config = Config(num_points=POINTS, num_basis=1, seed=0)
    nocs_task = ShapeStage1Task(config, instances[:2], ["box"])
    metric_task = ShapeStage1Task(config, instances[:2], ["box"], frame="metric")
    nocs_task.initialise_prototypes(
        [
            {
                "points": torch.stack(clouds[:2]),
                "category": torch.zeros(2, dtype=torch.long),
                "instance_id": torch.arange(2),
            }
        ]
    )
    with torch.no_grad():
        metric_task.model.prototypes.copy_(nocs_task.model.prototypes * 3.0)
    batch = {"category": torch.zeros(2, dtype=torch.long), "instance_id": torch.arange(2)}
    nocs = nocs_task.measure([{**batch, "points": torch.stack(clouds[:2])}])
    scaled = metric_task.measure([{**batch, "points": torch.stack(metric)}])
    diagonal = torch.stack([(c.amax(0) - c.amin(0)).norm() for c in clouds[:2]])
    assert torch.allclose(scaled, nocs / diagonal**2, rtol=1e-4)


def test_fully_skipped_batch_is_skipped():
    _, instances = _data()
    task = ShapeStage1Task(CONFIG, instances, ["box", "ellipsoid"])
    assert task.training_step({"skipped": ["box-0: unreadable"]}, 0) is None


def test_category_without_instances_gets_no_model(tmp_path):
    clouds, instances = _data()
    config = Config(num_points=POINTS, num_basis=1, lr=0.01, phase_max_epochs=2, seed=0)
    task = ShapeStage1Task(config, instances[:6], ["box", "mug"])
    loader = DataLoader(Clouds(clouds[:6], [0] * 6), batch_size=6)
    _trainer(2).fit(task, loader)
    assert list(task.schedule()) == ["box"]
    artifact = task.to_artifact()
    assert artifact.trained_categories() == [0]
    report = reconstruction_report(artifact)
    assert report.categories == ["box"] and math.isfinite(report.average)
    with pytest.raises(DataError, match="'mug' has no stage-1 shape model"):
        artifact.check_category(1)
    with pytest.raises(DataError, match="empty training instance table"):
        ShapeStage1Task(CONFIG, [], ["box"])
    with pytest.raises(DataError, match="outside the"):
        ShapeStage1Task(CONFIG, [("a", 3)], ["box"])


@pytest.mark.filterwarnings("ignore:The dirpath has changed")
def test_checkpoint_resume_keeps_the_curriculum(tmp_path):
    clouds, instances = _data()
    config = Config(num_points=POINTS, num_basis=1, lr=0.01, plateau_patience=9, phase_max_epochs=2)
    loader = DataLoader(Clouds(clouds, [c for _, c in instances]), batch_size=12)

    def trainer(epochs, directory):
        return pl.Trainer(
            max_epochs=epochs,
            accelerator="cpu",
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            default_root_dir=tmp_path,
            callbacks=[pl.callbacks.ModelCheckpoint(dirpath=tmp_path / directory, save_last=True)],
        )

    first = ShapeStage1Task(config, instances, ["box", "ellipsoid"])
    trainer(3, "first").fit(first, loader)
    prototypes = first.model.prototypes.detach().clone()
    resumed = ShapeStage1Task(config, instances, ["box", "ellipsoid"])

    def no_reinitialisation(batches):
        raise AssertionError("a resumed run must not re-initialise its prototypes")

    resumed.initialise_prototypes = no_reinitialisation
    trainer(5, "resumed").fit(resumed, loader, ckpt_path=tmp_path / "first" / "last.ckpt")
    assert bool(resumed.initialised)
    assert len(resumed.curricula[0].losses) == 5
    assert resumed.curricula[0].losses[:3] == first.curricula[0].losses
    assert [r.phase for r in resumed.curricula[0].history] == ["prototype", "scale", "basis_1"]
    assert int(resumed.model.active_basis[0]) == 1
    assert not torch.equal(resumed.model.prototypes, prototypes)  # kept training
