"""Experiments across runs: sweeps over recipe overrides and comparison tables."""
