# The plug-in example (examples/my_learner.py): python -m benchmark.train algo=my_cem
name: my_cem
module: examples.my_learner   # imported by benchmark.train before the registry lookup
# the keys below: CemConfig's fields, of their types and in their ranges (its __post_init__),
# checked by benchmark.train.learner_fields as the built-in learners' schemas are
elite_fraction: 0.2
smoothing: 0.5
