# The plug-in example (examples/my_learner.py): python -m benchmark.train algo=my_cem
name: my_cem
module: examples.my_learner   # imported by benchmark.train before the registry lookup
elite_fraction: 0.2
smoothing: 0.5
