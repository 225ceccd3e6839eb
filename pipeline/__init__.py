"""soft-features orchestration: config, dataset registry, runner, store I/O, CLI, loader."""

__version__ = "0.1.0"
