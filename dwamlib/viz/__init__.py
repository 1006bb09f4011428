"""Plots for the notebooks and the command line (matplotlib; imported lazily by callers)."""
