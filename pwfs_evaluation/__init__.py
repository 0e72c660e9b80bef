"""Evaluation of an exported reconstructor against the linear ones, the paper's way (pwfs_evaluation/README.md):
metrics.py (the metrics), testsets.py, models.py, clib.py (the C library), run.py, summary.py,
report.py, figures.py; `python -m pwfs_evaluation` is the command line."""
