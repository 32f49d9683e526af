"""Benchmarks (not tests): each writes JSON under bench/results/."""
