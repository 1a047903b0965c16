"""Tiny recipe text shared by the end-to-end tests (a pose fit in ~10 s on one CPU core).

``TINY_NETWORK`` is the ``pose.network`` block (no braces, so it can sit inside a
``str.format`` template); ``TINY_POSE`` a whole pose-only recipe template with ``{runs}`` and
``{root}`` fields. ``TINY`` is the one list of command-line overrides that shrinks a shipped
recipe to tiny size (the recipe smoke tests, the documented commands and the plugin guide's
training run use it), ``GCE_FUSION`` the GCE fusion's own widths and ``CPU`` pins one CPU.
"""

from __future__ import annotations

TINY_NETWORK = """  network:
    feature_dim: 32
    image_feature_dim: 16
    num_keypoints: 8
    attention_ffn: 32
    detector_blocks: 1
    gafa_neighbours: [4]
    nocs_hidden: 32
    nocs_blocks: 1
    nocs_bins: 16
    reconstructor_hidden: 32
    points_per_keypoint: 2
    pose_hidden: 32
    pose_bottleneck: 16
"""

TINY_POSE = (
    """
stages: [pose]
paths: {{runs: {runs}}}
trainer: {{accelerator: cpu, devices: 1, enable_progress_bar: false, log_every_n_steps: 1}}
evaluation: {{protocol: housecat6d, iou: legacy}}
data:
  name: synthcat
  root: {root}
  batch_size: 4
  eval_batch_size: 8
  num_workers: 0
  num_points: 128
  model_points: 128
  image_size: 56
pose:
  image_encoder: {{name: vit_demo, embed_dim: 24, depth: 1, num_heads: 2, image_size: 56}}
  observation_tokens: value
  point_encoder:
    name: pointnet2_msg
    npoints: [32, 8]
    radii: [[0.05, 0.1], [0.1, 0.2]]
    nsamples: [[4, 8], [4, 8]]
    sa_mlps: [[[8, 16], [8, 16]], [[16, 16], [16, 16]]]
    fp_mlps: [[16, 16], [32]]
  prior: {{name: none}}
  fusion: {{name: none, feature_dim: 32}}
"""
    + TINY_NETWORK
    + """  epochs: 2
  checkpoint_every_n_epochs: null
"""
)

TINY_POINTNET = (
    "{name: pointnet2_msg, npoints: [32, 8], radii: [[0.05, 0.1], [0.1, 0.2]], "
    "nsamples: [[4, 8], [4, 8]], sa_mlps: [[[8, 16], [8, 16]], [[16, 16], [16, 16]]], "
    "fp_mlps: [[16, 16], [32]]}"
)
TINY = [
    "trainer.enable_progress_bar=false",
    "trainer.log_every_n_steps=1",
    "data.num_workers=0",
    "data.batch_size=4",
    "data.eval_batch_size=8",
    "data.num_points=128",
    "data.model_points=64",
    "data.image_size=56",
    "shape_stage1.num_points=64",
    "shape_stage1.dense_points=300",
    "shape_stage1.epochs=2",
    "shape_stage1.phase_max_epochs=1",
    "shape_stage1.plateau_patience=1",
    "shape_stage1.kmeans_iterations=1",
    "prototypes.image_size=56",
    "prototypes.knn=4",
    "prototypes.visualise=false",
    f"shape_stage2.encoder={TINY_POINTNET}",
    "shape_stage2.head_hidden=[16]",
    "shape_stage2.epochs=1",
    "shape_stage2.batch_size=4",
    f"pose.point_encoder={TINY_POINTNET}",
    "pose.fusion.feature_dim=32",
    "pose.network.feature_dim=32",
    "pose.network.image_feature_dim=16",
    "pose.network.num_keypoints=8",
    "pose.network.attention_ffn=32",
    "pose.network.detector_blocks=1",
    "pose.network.gafa_neighbours=[4]",
    "pose.network.nocs_hidden=32",
    "pose.network.nocs_blocks=1",
    "pose.network.nocs_bins=16",
    "pose.network.reconstructor_hidden=32",
    "pose.network.points_per_keypoint=2",
    "pose.network.pose_hidden=32",
    "pose.network.pose_bottleneck=16",
    "pose.epochs=1",
    "pose.steps_per_epoch=2",
    "pose.checkpoint_every_n_epochs=null",
]
GCE_FUSION = [  # the GCE fusion's own widths (absent from the AG-Pose baseline's fusion)
    "pose.fusion.geometry_dim=16",
    "pose.fusion.positional_dim=16",
    "pose.fusion.num_heads=2",
    f"pose.fusion.geometry_encoder={TINY_POINTNET}",
]
CPU = ["trainer.accelerator=cpu", "trainer.devices=1", "trainer.strategy=auto"]
