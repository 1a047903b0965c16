import json
import subprocess
import sys

import pytest
import torch

from gce.errors import DataError, UserError
from gce.ssr.stage1_artifact import (
    InstanceCode,
    Stage1Artifact,
    load_stage1_artifact,
    save_stage1_artifact,
)


def _artifact():
    g = torch.Generator().manual_seed(0)
    return Stage1Artifact(
        category_names=["box", "mug"],
        prototypes=torch.randn(2, 8, 3, generator=g),
        basis=torch.randn(2, 2, 8, 3, generator=g),
        instances=[
            InstanceCode("box-a", 0, [0.5, -1.0], [1.0, 2.0, 0.5], 1.5e-3),
            InstanceCode("mug-a", 1, [0.0, 0.25], [0.9, 1.1, 1.0], 2.5e-3),
        ],
        schedule={"box": [{"phase": "prototype", "start_epoch": 0}]},
        config={"num_points": 8},
    )


def test_round_trip_and_reconstruction(tmp_path):
    artifact = _artifact()
    loaded = load_stage1_artifact(save_stage1_artifact(tmp_path / "s1", artifact))
    assert torch.equal(loaded.prototypes, artifact.prototypes)
    assert torch.equal(loaded.basis, artifact.basis)
    assert loaded.instances == artifact.instances
    assert loaded.schedule == artifact.schedule and loaded.config == artifact.config
    recon = loaded.reconstruct_instances()
    expected = torch.tensor([1.0, 2.0, 0.5]) * (
        artifact.prototypes[0] + 0.5 * artifact.basis[0, 0] - artifact.basis[0, 1]
    )
    assert torch.allclose(recon[0], expected, atol=1e-6)
    assert sorted(p.name for p in (tmp_path / "s1").iterdir()) == [
        "format.json",
        "instances.json",
        "schedule.json",
        "shape_models.safetensors",
    ]


def test_refuses_other_formats_versions_and_bad_shapes(tmp_path):
    directory = save_stage1_artifact(tmp_path / "s1", _artifact())
    header = json.loads((directory / "format.json").read_text())
    for change, error in [({"version": 2}, UserError), ({"format": "other"}, UserError)]:
        (directory / "format.json").write_text(json.dumps({**header, **change}))
        with pytest.raises(error):
            load_stage1_artifact(directory)
    (directory / "format.json").write_text(json.dumps({**header, "num_basis": 3}))
    with pytest.raises(DataError, match="disagree"):
        load_stage1_artifact(directory)


def test_loads_without_lightning():
    code = (
        "import sys, gce.ssr.stage1_artifact, gce.ssr.stage1_report; "
        "print('lightning' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
