"""Datasets, raw preparation, synthetic scenes, collate and neighbour search."""
