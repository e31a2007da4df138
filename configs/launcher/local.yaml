# Jobs as parallel processes on this machine.
name: local
workers: null    # jobs at a time (null: the CPUs this process may use // the study's threads)
