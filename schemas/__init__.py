"""The feature-store layout: every array's spec, the schema version, validation."""

from schemas.specs import SCHEMA_VERSION, SPECS, ArraySpec, spec
from schemas.validate import SchemaError, validate_arrays

__all__ = ["SCHEMA_VERSION", "SPECS", "ArraySpec", "SchemaError", "spec", "validate_arrays"]
