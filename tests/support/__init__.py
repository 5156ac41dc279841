"""Builders and helpers the tests share: datasets, CLI runners, tiny policies, a real Slurm cluster."""
