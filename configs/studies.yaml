# The study command: python -m benchmark.study study=<name> [seeds=0-4] [learners=a,b] [out=DIR] [dry_run=true] [reuse=false]
#   [launcher=local|slurm|ray] [launcher.<field>=...]
# A study (configs/study/<name>.yaml, or <dir>/study/<name>.yaml on hydra.searchpath) is learners x
# seeds x overrides of benchmark.train; its results go to out (default results/studies/<name>):
# <out>/<learner>/seed<N>.json per job and <out>/study.json over them.
defaults:
  - study: ???
  - launcher: local
  - _self_

seeds: null      # run only these of the study's seeds, e.g. 0-4 or 0,3 (null: all of them)
learners: null   # run only these of the study's learners, e.g. ereps,cmaes (null: all of them)
out: null        # the study's folder (null: results/studies/<study name>)
runs: null       # the jobs' run directories and logs (null: outputs/studies/<study name>)
dry_run: false   # list every job and whether it is done, reusable, resumable, to copy or to run; run nothing
reuse: true      # copy a job another study beside out has run (its per-run file has the job's definition)
