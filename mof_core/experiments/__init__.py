"""Experiments that reproduce the paper's claims (each runnable with python -m)."""
