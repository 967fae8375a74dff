# Send a multirun to a Slurm cluster: ftadp-train -m hydra/launcher=slurm ...
defaults:
  - submitit_slurm
timeout_min: 60
cpus_per_task: 2
mem_gb: 8
gpus_per_node: 0
tasks_per_node: 1
nodes: 1
partition: null
array_parallelism: 64
