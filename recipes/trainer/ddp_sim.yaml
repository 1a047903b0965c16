# Trainer preset for tests: two CPU processes with ddp_spawn (gloo), simulating multi-GPU DDP.
# ddp_spawn rather than ddp, because under pytest `ddp` re-runs the whole pytest command line
# in the second process.
trainer:
  accelerator: cpu        # gloo backend
  devices: 2              # two processes
  strategy: ddp_spawn     # spawned workers: safe in-process and under pytest
  sync_batchnorm: true    # as the ddp preset
  precision: 32-true      # full float32
  threads: 0              # torch's default threads
