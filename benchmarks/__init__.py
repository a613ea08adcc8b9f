"""The benchmark scripts, each run as `python benchmarks/NAME.py`: JSON in results/, pages under docs/."""
