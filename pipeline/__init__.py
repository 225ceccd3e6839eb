"""soft-features around the pure stages: engine, store, sources, models, consumers, eval, viz, CLI
(layers in docs/architecture.md)."""

__version__ = "0.1.0"
