# Trainer preset: multi-node DDP under SLURM. Submit with an sbatch script that runs
#   srun gce fit recipes/housecat.yaml ...
# with --ntasks-per-node equal to the GPUs per node; Lightning detects the SLURM environment
# (SLURMEnvironment) and wires ranks and the master address itself.
trainer:
  accelerator: gpu                                     # CUDA devices
  devices: ${oc.decode:${oc.env:SLURM_NTASKS_PER_NODE,1}}  # GPUs (= tasks) per node
  num_nodes: ${oc.decode:${oc.env:SLURM_NNODES,1}}     # nodes of the allocation
  strategy: ddp                                        # one process per task, started by srun
  sync_batchnorm: true                                 # BatchNorm over the global batch
  precision: 32-true                                   # full float32
  threads: 0                                           # torch's default threads (one per core)
