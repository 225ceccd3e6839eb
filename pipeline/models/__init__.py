"""Backbones, their weights and attention hooks: what the attend and background stages run."""
