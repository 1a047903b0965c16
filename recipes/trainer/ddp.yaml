# Trainer preset: every GPU of this machine with DDP and synchronised BatchNorm.
# The batch size in the recipe is per process: the global batch is batch_size x GPUs.
trainer:
  accelerator: gpu      # CUDA devices
  devices: auto         # all visible GPUs (restrict with CUDA_VISIBLE_DEVICES)
  strategy: ddp         # Lightning's DistributedDataParallel (launches one process per GPU)
  sync_batchnorm: true  # PointNet++'s BatchNorm statistics over the global batch
  precision: 32-true    # full float32
  threads: 0            # torch's default threads (one per core)
