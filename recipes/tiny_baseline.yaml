# Tiny sizes for a run that checks the plumbing in seconds, not a result. A preset: compose it
# after a main recipe, on the command line or with extends:
#   gce fit recipes/agpose_housecat.yaml recipes/tiny_baseline.yaml data.root=...
# This file holds the keys every recipe has (fusion 'none' included); recipes/tiny.yaml adds
# the GCE fusion's widths for the GCE-Pose recipes (housecat, real275, synthcat).
# With a tiny dataset some categories may be absent from the test split: the protocol's mean
# over categories then counts an absent class as 0 (nan if it was predicted), as the NOCS
# reference evaluation does, while `gce compare` leaves a run's nan cell out of its mean over
# seeds (docs/experiments.md). A category without training instances stops `gce fit` before
# stage 1 when the prior reads the shape stages.
trainer:
  enable_progress_bar: false
  log_every_n_steps: 1
data:
  num_workers: 0
  batch_size: 4
  eval_batch_size: 8
  num_points: 128                  # observed points per object (paper: 1024)
  model_points: 64
  image_size: 56                   # crop side, 4 x 14 patches (paper: 224)
shape_stage1:
  num_points: 64                   # prototype points (paper: 1024)
  dense_points: 300
  epochs: 2
  phase_max_epochs: 1
  plateau_patience: 1
  kmeans_iterations: 1
prototypes:
  image_size: 56
  knn: 4
  visualise: false
shape_stage2:
  encoder: &tiny_pointnet           # a two-level PointNet++
    name: pointnet2_msg
    npoints: [32, 8]
    radii: [[0.05, 0.1], [0.1, 0.2]]
    nsamples: [[4, 8], [4, 8]]
    sa_mlps: [[[8, 16], [8, 16]], [[16, 16], [16, 16]]]
    fp_mlps: [[16, 16], [32]]
  head_hidden: [16]
  epochs: 1
  batch_size: 4
pose:
  point_encoder: *tiny_pointnet
  fusion:
    feature_dim: 32
  network:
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
  epochs: 1
  steps_per_epoch: 2
  checkpoint_every_n_epochs: null
