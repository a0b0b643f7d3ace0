"""Test harness shared by the tests and the benchmarks (never imported by the installed package)."""
