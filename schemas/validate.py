"""Validation of a store's arrays against `schemas.specs`."""

from __future__ import annotations

from collections.abc import Mapping

from schemas.specs import SPECS


class SchemaError(ValueError):
    """A store's arrays do not match the schema."""


def validate_arrays(arrays: Mapping[str, tuple[tuple[int, ...], str]], where: str) -> None:
    """Check names, dtypes, ranks and that each dimension symbol has one size.

    `arrays` maps array name -> (shape, dtype) as found in the store at `where`.
    """
    sizes: dict[str, tuple[int, str]] = {}
    problems = []
    for name, (shape, dtype) in sorted(arrays.items()):
        s = SPECS.get(name)
        if s is None:
            continue  # fit state and extras are not frame arrays
        if str(dtype) != s.dtype and not (s.dtype == "str" and "str" in str(dtype).lower()):
            problems.append(f"{name}: dtype {dtype}, expected {s.dtype}")
        if len(shape) != len(s.dims):
            problems.append(f"{name}: shape {shape}, expected dims {s.dims}")
            continue
        for sym, n in zip(s.dims, shape, strict=True):
            if sym.isdigit():
                if int(sym) != n:
                    problems.append(f"{name}: axis {sym} has size {n}")
                continue
            if sym in sizes and sizes[sym][0] != n:
                problems.append(f"{name}: {sym}={n} but {sizes[sym][1]} has {sym}={sizes[sym][0]}")
            sizes.setdefault(sym, (n, name))
    if problems:
        raise SchemaError(f"store {where} does not match schema:\n  " + "\n  ".join(problems))
