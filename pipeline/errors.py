"""Errors that are the user's input, printed as one clear line rather than a traceback."""

from pipeline.config import ConfigError
from pipeline.lock import LockError
from pipeline.sources.base import SourceError
from pipeline.tasks import StageError
from schemas import SchemaError

USER_ERRORS = (ConfigError, LockError, SourceError, StageError, SchemaError)
