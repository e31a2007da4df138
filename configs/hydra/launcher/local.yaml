# Local parallel sweeps through joblib (the default launcher of benchmark.train -m).
# Each job's env uses env.num_threads C threads (null: all CPUs); on this 2-core machine 2 jobs.
defaults:
  - joblib

n_jobs: 2
