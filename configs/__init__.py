"""The Hydra configs of the benchmark commands, shipped with the package (Hydra: pkg://configs)."""
