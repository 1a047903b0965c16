# Launcher preset for `gce sweep --launcher slurm --launcher-config recipes/launcher/slurm.yaml`:
# every grid point becomes one SLURM job, submitted through submitit (pip install 'gce[slurm]').
# Points that can start together are submitted as one job array. Copy this file and set the
# values of your cluster; the options are those of gce.experiments.slurm.SlurmConfig.
slurm:
  executor: slurm        # slurm (sbatch), or local: submitit's local executor on this machine
  partition: null        # SLURM partition; null = the cluster's default
  account: null          # account to charge (--account), if your cluster wants one
  qos: null              # quality of service (--qos)
  constraint: null       # node features (--constraint), e.g. a100
  nodes: 1               # nodes per point; >1 together with `extends: trainer/slurm.yaml`
  tasks_per_node: 1      # tasks per node = GPUs per node under DDP (trainer/slurm.yaml)
  gpus_per_node: 1       # GPUs per node
  cpus_per_task: 8       # CPU cores per task: data.num_workers + 1
  mem_gb: null           # memory per node in GB; null = the partition's default
  timeout_min: 240       # wall time of one job; a longer point is requeued with --resume
  array_parallelism: 16  # points running at once (the array's %N); default of --jobs
  setup: []              # shell lines run first, e.g. ["module load cuda/12.1", "source .venv/bin/activate"]
  additional: {}         # other #SBATCH options, e.g. {mail-type: END}
  folder: null           # submitit's scripts and logs; null = <runs>/sweeps/<name>/submitit
