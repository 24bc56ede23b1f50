"""Benchmarks of spacejax (python -m benchmarks.run) and independent NumPy/SciPy baselines."""
