# GCE-Pose on HouseCat6D, the paper's configuration end to end (Li et al., CVPR 2025, §4.1 and
# appendix). Every value here is the paper's or, where the paper is silent, AG-Pose's code.
#   gce fit recipes/housecat.yaml                      # all four stages, reusing finished ones
#   gce fit recipes/housecat.yaml pose.fusion.name=gce_value   # the key-vs-value ablation
# Needs the HouseCat6D download under data/housecat6d (see docs/datasets.md) and the DINOv2
# ViT-S/14 checkpoint (set GCE_DINOV2_WEIGHTS=/path/to/dinov2_vits14_pretrain.pth).
extends: trainer/gpu.yaml          # one GPU; trainer/ddp.yaml for all GPUs of a machine
description: GCE-Pose, HouseCat6D, paper configuration
seed: 0                            # global seed (each stage also has its own)
stages: [shape_stage1, prototypes, shape_stage2, pose]

data:
  name: housecat6d                 # gce.datasets: HouseCat6D layout reader
  root: ${oc.env:GCE_HOUSECAT6D,data/housecat6d}   # dataset root (scene*/, val_scene*/, test_scene*/)
  batch_size: 36                   # paper: batch size 36
  eval_batch_size: 36              # validation / test batch size
  num_workers: 8                   # DataLoader workers
  num_points: 1024                 # N observed points per object (paper)
  image_size: 224                  # crop side fed to DINOv2 (paper)
  model_points: 1024               # complete model points per sample (object-aware losses)
  val_split: val                   # val_scene*: model selection never sees test_scene*

evaluation:
  protocol: housecat6d             # 10 classes, symmetric bottle/can/glass, GT masks
  iou: both                        # papers do not say which 3D IoU they use: report both

shape_stage1:                      # deep linear shape model (paper §3.2, appendix)
  num_points: 1024                 # I prototype points (paper)
  num_basis: 5                     # D deformation basis vectors (paper)
  basis: pointwise                 # free D x I x 3 vectors (paper appendix)
  prototype_init: kmeans++         # K-Means++ prototype initialisation (paper)
  lr: 0.001                        # Adam 1e-3 (paper)
  epochs: 1000                     # paper: 1000 epochs
  seed: 0                          # the stage's own seed

pose:                              # the GCE-Pose network (paper §3.3-3.5)
  seed: 0                          # the stage's own seed
  image_encoder: {name: dinov2_vits14}   # frozen DINOv2 ViT-S/14 at 224 (weights: GCE_DINOV2_WEIGHTS)
  observation_tokens: value        # appendix: value tokens for the partial observation
  point_encoder: {name: pointnet2_msg}   # PointNet++ MSG as AG-Pose (128-d per point)
  prior: {name: instance_semantic, semantic_dim: 384}  # Table 2 row 4: the full method
  fusion: {name: gce_key, feature_dim: 256}            # appendix: key tokens for the prototype
  network:
    feature_dim: 256               # C = C1 + C2 (paper)
    image_feature_dim: 128         # C2 (paper)
    num_keypoints: 96              # M keypoints (paper)
    activation_checkpointing: true # recompute PointNet++ / GAFA in backward: batch 36 in < 8 GB
  loss:
    variant: paper                 # eqs. 2, 3, 16, 17 with lambda = (2, 2, 15, 0.3, 0.3)
    tau1: 0.1                      # object-aware outlier threshold (NOCS units)
    tau2: 0.2                      # diversity threshold (NOCS units)
  optimizer:
    base_lr: 2.0e-5                # CyclicLR triangular2 lower bound (AG-Pose)
    max_lr: 5.0e-4                 # upper bound (AG-Pose)
    cycles: 3                      # half-cycle = total steps / 6 (AG-Pose's 14,250 at 150 epochs)
  epochs: 150                      # paper: 150 epochs, one random instance per image
  checkpoint_every_n_epochs: 10    # periodic checkpoints besides last.ckpt
