# Slurm through submitit: python -m benchmark.train -m hydra/launcher=slurm algo=ereps,cmaes seed='range(10)'
# Adjust partition/account to your cluster (e.g. hydra.launcher.partition=cpu).
defaults:
  - submitit_slurm

timeout_min: 30
cpus_per_task: 4
mem_gb: 4
nodes: 1
tasks_per_node: 1
partition: null
account: null
array_parallelism: 64
setup: null
