# Jobs as a Slurm job array through submitit; the study command waits for them and writes the
# study JSON. Set the fields your cluster needs, e.g. launcher.partition=cpu launcher.time_min=120.
name: slurm
partition: null          # slurm_partition (null: the cluster's default)
account: null            # slurm_account
time_min: 240            # wall-clock limit per job, minutes
cpus_per_task: null      # null: the study's threads
mem_gb: 4
array_parallelism: 64    # jobs of the array running at once
folder: null             # submitit's logs and pickles (null: <runs>/submitit)
cluster: null            # null: Slurm; local: submitit's LocalExecutor (this machine); debug: in-process
setup: []                # shell lines run before each job (e.g. "source ~/venv/bin/activate")
