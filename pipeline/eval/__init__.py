"""Evaluations: segmentation against ground truth, offline probes and behaviour cloning."""
