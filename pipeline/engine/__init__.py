"""The engine: configuration, stage registry, fingerprints, the planner and the Dask runner.

`stage`, `errors`, `paths` and `fingerprints` are leaves that lower layers (stages, sources,
models, store) may import; the rest imports downward only (docs/architecture.md)."""
