"""Readers of a built store: the training loader, online features, LeRobot export, store info."""
