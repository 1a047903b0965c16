"""``gce bench`` end to end at a tiny recipe, the attention-aware FLOP counter, the reference
AG-Pose projection the FLOP comparison uses (equal outputs)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from gce.bench.flops import count_flops
from gce.bench.reformulations import agpose_point_features, projection_flops
from gce.bench.runner import MEASURES
from gce.models.attention import MultiheadAttention
from gce.models.image_features import PointImageFeatures
from helpers.tiny_recipes import TINY_NETWORK

POINTS = """    name: pointnet2_msg
    npoints: [32, 8]
    radii: [[0.05, 0.1], [0.1, 0.2]]
    nsamples: [[4, 8], [4, 8]]
    sa_mlps: [[[8, 16], [8, 16]], [[16, 16], [16, 16]]]
    fp_mlps: [[16, 16], [32]]
"""

TINY_BENCH = (
    """
stages: [pose]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false}}
evaluation: {{protocol: housecat6d, iou: legacy}}
data: {{name: synthcat, root: {root}, batch_size: 4, eval_batch_size: 8, num_workers: 0,
        num_points: 128, model_points: 64, image_size: 56}}
shape_stage1: {{num_points: 64, num_basis: 3}}
shape_stage2:
  shared_encoder: false
  encoder:
"""
    + POINTS.replace("    ", "      ", 1).replace("\n    ", "\n      ")
    + """pose:
  image_encoder: {{name: vit_demo, embed_dim: 24, depth: 1, num_heads: 2, image_size: 56}}
  point_encoder:
"""
    + POINTS
    + """  prior: {{name: instance_semantic, semantic_dim: 24}}  # the vit_demo width
  fusion:
    name: gce_key
    feature_dim: 32
    geometry_dim: 16
    positional_dim: 8
    geometry_encoder:
"""
    + POINTS.replace("    ", "      ", 1).replace("\n    ", "\n      ")
    + TINY_NETWORK
)


def test_bench_runs_end_to_end_and_writes_the_documented_json(
    tmp_path: Path, synthcat_root: Path
) -> None:
    from gce.cli import main

    recipe = tmp_path / "tiny_bench.yaml"
    recipe.write_text(TINY_BENCH.format(runs=tmp_path / "runs", root=synthcat_root))
    out = tmp_path / "bench.json"
    args = ["bench", "--config", str(recipe), "--quick", "--in-process", "--threads", "1"]
    # every measure but compile, whose inductor build takes minutes (test_compile_measure below)
    args += ["--measures", ",".join(m for m in MEASURES if m != "compile")]
    code = main([*args, "--data-root", str(synthcat_root), "--out", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    machine = report["machine"]
    for key in ("cpu", "logical_cpus", "torch", "date", "load_average_at_start"):
        assert machine[key] not in (None, "")
    assert "load_average_at_end" in machine and report["matmul"]["practical_gflops"] > 0
    model = report["model"]
    assert model["trainable_parameters"] > 0
    assert 0 < model["gflop_per_object_without_image_encoder"] < model["gflop_per_object"]
    assert model["gflop_by_module"]["prior"] > 0  # the stage-2 reconstruction is counted
    runs = {(r["batch"], r["with_image_encoder"]) for r in report["inference"]}
    assert runs == {(1, True), (8, True), (1, False), (8, False)}
    for r in report["inference"]:
        assert r["median_s"] > 0 and r["ratio_to_limit"] > 0 and r["peak_rss_mb"] > 0
    assert [r["batch"] for r in report["train_step"]] == [8, 36]
    assert all(r["step_s"] > 0 and r["gflop_per_object"] > 0 for r in report["train_step"])
    assert [r["batch"] for r in report["stage2"]] == [1, 8]
    assert all(r["gflop_per_object"] > 0 for r in report["stage2"])
    assert [r["workers"] for r in report["datamodule"]] == [0, 2]
    assert all(r["samples_per_s"] > 0 for r in report["datamodule"])
    assert report["evaluate"]["images"] == 100 and report["evaluate"]["seconds"] > 0
    assert report["memory_summary"]["runs"] == 1 == len(report["memory"])  # quick: one run
    assert report["memory"][0]["batch"] == 36
    context = {r["with_image_encoder"]: r for r in report["context"]}
    assert set(context) == {True, False}
    for row in context.values():
        assert row["ratio"] == pytest.approx(
            row["full_ms_per_object"] / row["without_context_ms_per_object"]
        )
        assert row["baseline"]["overrides"][1] == "pose.prior={name: none}"
    (bf16,) = report["bf16"]
    assert bf16["bf16_ms_per_object"] > 0 and bf16["needs_gpu_to_mean_anything"]
    assert 0 < bf16["deviation"]["translation_m_max"] < 0.5  # lower precision, same network
    targets = {t["target"]: t for t in report["targets"]}
    assert len(targets) == 6
    assert targets["gce evaluate, 2,750 images (s)"]["met"] is None  # 100 images: not judged
    rss = targets["batch-36 training step peak RSS (MB)"]
    assert rss["met"] is (rss["measured"] < 8000)
    assert rss["measured"] == report["memory_summary"]["median_peak_rss_mb"]


def test_compile_measure_reports_compilation_apart(tmp_path: Path, synthcat_root: Path) -> None:
    from gce.bench.model import build_bench_model
    from gce.bench.variants import measure_compile

    recipe = tmp_path / "tiny_bench.yaml"
    recipe.write_text(TINY_BENCH.format(runs=tmp_path / "runs", root=synthcat_root))
    model = build_bench_model(str(recipe))
    # the eager backend traces with dynamo but builds no kernels: the suite stays fast
    result = measure_compile(model, 2, 1, "cpu", backend="eager")
    assert result["compile_wall_s"] > 0 and result["compiled_ms_per_object"] > 0
    # the same function: equal up to float rounding (a random network's rotation comes from an
    # ill-conditioned SVD, so its angle moves more than the tensors it is made from)
    assert result["deviation"]["keypoint_nocs_max"] < 1e-4
    assert result["deviation"]["translation_m_max"] < 1e-4
    assert result["deviation"]["rotation_deg_max"] < 1.0


def test_bench_rejects_an_unknown_measure(capsys: pytest.CaptureFixture[str]) -> None:
    from gce.cli import main

    assert main(["bench", "--measures", "inference,speed"]) == 2
    assert "unknown speed" in capsys.readouterr().err


def test_flop_counter_counts_attention_as_hand_computed() -> None:
    torch.manual_seed(0)
    batch, length, source, width = 2, 5, 7, 8
    attention = MultiheadAttention(width, num_heads=2)
    query, features = torch.randn(batch, length, width), torch.randn(batch, source, width)
    flops = count_flops(lambda: attention(query, features, features), attention)
    projections = 2 * batch * width * width * (length + 2 * source + length)  # q, k, v, out
    scores_and_mix = 2 * 2 * batch * length * source * width  # QK^T and AV over all heads
    assert flops["total"] == projections + scores_and_mix
    backward = count_flops(
        lambda: attention(query, features, features).sum().backward(), attention, inference=False
    )
    assert backward["total"] > 2 * flops["total"]
    assert any("attention" in op and "backward" in op for op in backward["by_op"])


def test_agpose_reference_projection_equals_the_default_and_costs_more() -> None:
    torch.manual_seed(0)
    module = PointImageFeatures(24, 16)
    tokens = torch.randn(2, 24, 4, 4)
    choose = torch.randint(0, 56 * 56, (2, 100))
    weight, bias = module.proj.weight, module.proj.bias
    reference = agpose_point_features(tokens, choose, (56, 56), weight, bias)
    torch.testing.assert_close(module(tokens, choose, (56, 56)), reference, atol=1e-5, rtol=1e-5)

    class Network(torch.nn.Module):  # what projection_flops reads of a GCEPoseNet
        def __init__(self) -> None:
            super().__init__()
            self.feature_mlp = module
            self.image_encoder = type("Encoder", (), {"input_key": "rgb"})()

        def image_tokens(self, image: torch.Tensor) -> torch.Tensor:
            return tokens

    batch = {"rgb": torch.zeros(2, 3, 56, 56), "choose": choose}
    counts = projection_flops(Network(), batch)
    assert counts["agpose_full_resolution"] == pytest.approx(2 * 56 * 56 * 24 * 16 / 1e9)
    assert counts["project_first"] == pytest.approx(2 * 16 * 24 * 16 / 1e9)
    assert counts["max_abs_difference"] < 1e-5
