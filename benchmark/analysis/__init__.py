"""Investigations and measurements of the suite itself (run once, their JSON committed to results/).
The product (benchmark's commands and their machinery) never imports this package (tests/test_layout.py)."""
