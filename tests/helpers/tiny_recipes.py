"""Tiny recipe text shared by the end-to-end tests (a pose fit in ~10 s on one CPU core).

``TINY_NETWORK`` is the ``pose.network`` block (no braces, so it can sit inside a
``str.format`` template); ``TINY_POSE`` a whole pose-only recipe template with ``{runs}`` and
``{root}`` fields.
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
