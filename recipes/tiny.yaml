# Tiny sizes for the GCE-Pose recipes (a preset; see recipes/tiny_baseline.yaml):
#   gce fit recipes/synthcat.yaml recipes/tiny.yaml
#   gce fit recipes/housecat.yaml recipes/tiny.yaml data.root=/path/to/housecat6d
# The numbers of such a run check the pipeline end to end; they mean nothing about the method.
extends: tiny_baseline.yaml
pose:
  fusion:                          # the GCE fusion's own widths (fusion 'none' has none)
    geometry_dim: 16
    positional_dim: 16
    num_heads: 2
    geometry_encoder:
      name: pointnet2_msg
      npoints: [32, 8]
      radii: [[0.05, 0.1], [0.1, 0.2]]
      nsamples: [[4, 8], [4, 8]]
      sa_mlps: [[[8, 16], [8, 16]], [[16, 16], [16, 16]]]
      fp_mlps: [[16, 16], [32]]
