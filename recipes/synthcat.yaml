# The embedded default: the whole GCE-Pose pipeline on SynthCat, sized for a 2-core CPU.
#   gce fit recipes/synthcat.yaml        # generates SynthCat into data/synthcat if absent
# SynthCat is SYNTHETIC (procedural meshes, ray-cast RGB-D in the HouseCat6D layout) and the
# image encoder is NOT PRETRAINED (the SynthCat part oracle stands in for DINOv2's part
# semantics): the numbers check the pipeline end to end, they are not comparable with the
# paper's. Same stages and losses as recipes/housecat.yaml, at demo sizes, except three marked
# DEMO OPTION below (the pose head's rotation, the NOCS loss weight, the learning-rate schedule).
extends: [housecat.yaml, trainer/cpu.yaml]   # paper recipe, CPU trainer preset (later wins)
description: GCE-Pose on SynthCat (synthetic data, non-pretrained encoder), CPU demo
stages: [shape_stage1, prototypes, shape_stage2, pose]

data:
  name: synthcat                   # HouseCat6D layout + part maps, read by the HouseCat6D reader
  root: ${oc.env:GCE_SYNTHCAT,data/synthcat}
  generate:                        # generated before the stages when absent (deterministic)
    scenes: 16                     # training scenes (training instances only)
    frames_per_scene: 8            # views per scene
    instances_per_category: 4      # training instances per category
    heldout_per_category: 1        # held-out instances, test scenes only
    val_scenes: 3                  # validation scenes (never test instances)
    val_heldout_per_category: 1    # instances seen only in val scenes: stage 2 and pose are
                                   # validated on unseen instances without touching test_scene*
    test_scenes: 4                 # held-out instances; 4 scenes of >= 4 objects hold every
                                   # category's held-out instance (an absent class scores 0
                                   # in the protocol's mean; gce compare skips nan cells)
    width: 320                     # frame size (HouseCat6D: 1096 x 852)
    height: 240
    difficulty:                    # partial observation (docs/synthcat.md): occluders,
      preset: moderate             # truncation, glass without depth, 1.5x sensor noise;
                                   # labels record each instance's visible fraction
  batch_size: 16                   # paper: 36
  eval_batch_size: 32
  num_workers: 0                   # 2 cores: loading in the training process is fastest
  frame_cache: 256                 # decoded frames kept in memory: the whole demo set fits
  num_points: 256                  # paper: 1024
  model_points: 256                # model points per sample for the object-aware losses
  image_size: 112                  # crop side (8 x 14 patches; paper: 224)

shape_stage1:
  num_points: 256                  # I prototype points (paper: 1024)
  dense_points: 3000               # surface samples the training clouds come from
  batch_size: 64                   # clouds per batch
  epochs: 150                      # paper: 1000
  phase_max_epochs: 20             # per-phase epoch cap of the curriculum
  plateau_patience: 5              # epochs without improvement that end a phase

prototypes:
  image_size: 112                  # render size of the 8 cube-corner views (paper: 224)
  knn: 50                          # nearest lifted features per point (paper: 200)

shape_stage2:
  shared_encoder: true             # one encoder for all categories (paper: one per category)
  encoder:
    name: pointnet2_msg            # demo-sized PointNet++ on the observed partial cloud
    npoints: [128, 64, 32, 16]
    radii: [[0.02, 0.04], [0.04, 0.08], [0.08, 0.16], [0.16, 0.32]]
    nsamples: [[16, 32], [16, 32], [16, 32], [16, 32]]
    sa_mlps: [[[16, 16, 32], [16, 16, 32]], [[32, 32, 64], [32, 32, 64]],
              [[64, 64, 128], [64, 64, 128]], [[64, 64, 128], [64, 64, 128]]]
    fp_mlps: [[64, 64], [128, 128], [128, 128], [256, 256]]
  epochs: 20                       # paper: 30. Validation chamfer 2.81e-3 after 20 epochs, 2.79e-3
                                   # after 60 (docs/ablation.md#a-schedule-that-fits-15-minutes)
  batch_size: 16

pose:
  image_encoder: {name: synthcat_parts, num_parts: 33}   # NOT PRETRAINED: SynthCat part-id oracle (32 parts + background)
  observation_tokens: value        # appendix: value tokens for the observation
  point_encoder:
    name: pointnet2_msg            # demo-sized PointNet++ (64-d per point)
    npoints: [128, 64, 32, 16]
    radii: [[0.02, 0.04], [0.04, 0.08], [0.08, 0.16], [0.16, 0.32]]
    nsamples: [[16, 32], [16, 32], [16, 32], [16, 32]]
    sa_mlps: [[[16, 16, 32], [16, 16, 32]], [[32, 32, 64], [32, 32, 64]],
              [[64, 64, 128], [64, 64, 128]], [[64, 64, 128], [64, 64, 128]]]
    fp_mlps: [[64, 64], [128, 128], [128, 128], [256, 256]]
  prior: {name: instance_semantic, semantic_dim: 64}   # Table 2 row 4 (oracle width 64)
  fusion:
    name: gce_key
    feature_dim: 128
    geometry_dim: 64
    geometry_encoder:              # PointNet++ on the reconstruction (canonical frame)
      name: pointnet2_msg
      npoints: [128, 64, 32, 16]
      radii: [[0.05, 0.1], [0.1, 0.2], [0.2, 0.4], [0.4, 0.8]]
      nsamples: [[16, 32], [16, 32], [16, 32], [16, 32]]
      sa_mlps: [[[16, 16, 32], [16, 16, 32]], [[32, 32, 64], [32, 32, 64]],
                [[64, 64, 128], [64, 64, 128]], [[64, 64, 128], [64, 64, 128]]]
      fp_mlps: [[64, 64], [128, 128], [128, 128], [256, 256]]
  network:
    feature_dim: 128               # C (paper: 256)
    image_feature_dim: 64          # C2 (paper: 128)
    num_keypoints: 32              # M (paper: 96)
    attention_ffn: 128
    detector_blocks: 2             # paper: 4
    gafa_neighbours: [8, 16]       # paper: 16, 32
    nocs_hidden: 256
    nocs_blocks: 1
    nocs_bins: 32
    reconstructor_hidden: 256
    pose_hidden: 256
    pose_bottleneck: 128
    activation_checkpointing: false # the demo fits in memory: keep the faster step
    pose_rotation: procrustes_residual  # DEMO OPTION (paper/AG-Pose: regress): the head corrects
                                   # the Kabsch rotation of the keypoint NOCS; without it the head
                                   # collapses to one rotation per category at this budget
                                   # (docs/ablation.md#two-head-options-against-the-collapse)
  loss:
    weights: {nocs: 2.0}           # paper: 0.3 (chosen on validation with the option above)
  optimizer:
    max_lr: 1.0e-3                 # DEMO OPTION (paper/AG-Pose: 5e-4, 3 cycles): one triangle,
    cycles: 1                      # peak at step 320; learns the yaw in 640 steps, where the
                                   # paper's schedule needs ~1,600 (chosen on validation,
                                   # docs/ablation.md#a-schedule-that-fits-15-minutes)
  epochs: 80                       # paper: 150. 640 steps at batch 16
  val_every_n_epochs: 20           # validation is a quarter of an epoch's cost here
  checkpoint_every_n_epochs: null  # last.ckpt only
