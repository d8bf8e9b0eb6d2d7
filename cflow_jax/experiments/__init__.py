"""Thesis-style experiment runners used by the CLI and the notebooks."""
