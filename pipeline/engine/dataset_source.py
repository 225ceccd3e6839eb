"""From a registry entry to a Source, generating a built-in dataset first when it is missing."""

from __future__ import annotations

from pathlib import Path

from pipeline.engine.config import ConfigError, DatasetEntry
from pipeline.sources import PATH_KINDS, make_source
from pipeline.sources.base import Source

PATH_KEYS = ("root", "path")
BUILTIN_KEYS = ("generator", "source")  # how to make the data, not how to read it


def resolve_path(value: str) -> Path:
    """Absolute, so a worker whose working directory is not the client's (a `dask worker` on
    another machine or folder) reads the same files; `describe` resolves it for the fingerprint."""
    return Path(value).expanduser().absolute()


def open_source(entry: DatasetEntry, on_error: str = "raise", progress: bool = True) -> Source:
    """The Source for `entry`; raises ConfigError naming what is missing before any store is touched."""
    settings = dict(entry.settings)
    for key in PATH_KEYS:
        if key in settings:
            settings[key] = str(resolve_path(settings[key]))
    if entry.kind == "builtin":
        from pipeline.builtin import ensure_generated

        ensure_generated(
            entry.settings["generator"], Path(settings["root"]), options=entry.options, progress=progress
        )
        kind = settings.get("source", "lerobot")
        settings = {k: v for k, v in settings.items() if k not in BUILTIN_KEYS}
        if kind in PATH_KINDS:
            settings.pop("root", None)  # where the generator writes; the source reads `path`
    else:
        kind = entry.kind
        where = next((settings[k] for k in PATH_KEYS if k in settings), None)
        unresolved = where is not None and "$" in where
        if where is not None and (unresolved or not Path(where).exists()):
            from pipeline.sources import missing_data_message

            raise ConfigError(missing_data_message(entry.name, entry))
    return make_source(kind, settings, on_error)
