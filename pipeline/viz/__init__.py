"""Figures from a store: attention maps and mask panels."""
