"""The benchmarks' own tests (a package, so its test_pages.py is not taken for the lab's)."""
