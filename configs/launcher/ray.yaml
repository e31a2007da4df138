# Jobs as Ray tasks: on a running cluster (address=auto or host:port) or, with address null, on a
# Ray instance the command starts on this machine and stops at the end.
name: ray
address: null    # auto | host:port | null (a local instance)
num_cpus: null   # CPUs of the local instance (null: Ray's default, every CPU)
