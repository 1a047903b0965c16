import json

import pytest
import torch

from gce.ssr.stage1_artifact import InstanceCode, Stage1Artifact
from gce.ssr.stage1_report import reconstruction_report, write_report


def _artifact():
    instances = [
        InstanceCode("box-a", 0, [0.0], [1.0, 1.0, 1.0], 1e-3),
        InstanceCode("box-b", 0, [0.0], [1.0, 1.0, 1.0], 3e-3),
        InstanceCode("can-a", 2, [0.0], [1.0, 1.0, 1.0], 6e-3),
    ]
    return Stage1Artifact(
        category_names=["box", "bottle", "can"],
        prototypes=torch.zeros(3, 4, 3),
        basis=torch.zeros(3, 1, 4, 3),
        instances=instances,
        schedule={
            "box": [
                {
                    "phase": "prototype",
                    "start_epoch": 0,
                    "end_epoch": 9,
                    "reason": "cap",
                    "end_loss": 0.004,
                }
            ]
        },
    )


def test_category_mean_then_mean_over_categories_e3(tmp_path):
    report = reconstruction_report(_artifact())
    assert report.categories == ["box", "can"]  # bottle has no training instance
    assert report.chamfer == pytest.approx({"box": 2.0, "can": 6.0})
    assert report.average == pytest.approx(4.0)  # not the instance-weighted 3.33
    paths = write_report(report, tmp_path)
    markdown = paths["markdown"].read_text()
    assert "| Category | box | can | Average |" in markdown
    assert "| Chamfer Distance | 2.00 | 6.00 | 4.00 |" in markdown
    assert "| box | prototype | 0-9 | cap | 4.000 |" in markdown
    assert paths["csv"].read_text().splitlines() == [
        "category,instances,chamfer_e-3",
        "box,2,2.000000",
        "can,1,6.000000",
        "Average,3,4.000000",
    ]
    assert json.loads(paths["json"].read_text())["chamfer"]["can"] == pytest.approx(6.0)
