# The AG-Pose baseline on HouseCat6D (Table 2 row 0): no prior, no fusion, AG-Pose's losses,
# prenorm DINOv2 tokens. Same data, protocol and schedule as recipes/housecat.yaml.
#   gce fit recipes/agpose_housecat.yaml
extends: housecat.yaml
description: AG-Pose (DINO) baseline, HouseCat6D
stages: [pose]                     # the baseline needs no shape stages
pose:
  observation_tokens: prenorm      # AG-Pose: last block output before the final norm
  # AG-Pose's FPS picks among tied points as its CUDA kernel's reduction does (the default,
  # named here because this recipe claims AG-Pose's behaviour); the kernel's near-origin
  # exclusion stays off (a bug for centred clouds; gce import-agpose turns it on).
  point_encoder: {name: pointnet2_msg, fps_tie_rule: kernel, exclude_near_origin: false}
  prior: {name: none}              # no global context
  fusion: {name: none, feature_dim: 256}
  loss:
    variant: agpose                # two-way reconstruction chamfer, delta, linear diversity
