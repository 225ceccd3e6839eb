"""The stage contract every module in `stages/` follows.

A stage is pure compute: the runner hands it numpy arrays for one chunk of
frames (and, when it has one, the state its `fit` produced) and stores what it
returns. Stages never open files, pick chunk sizes or talk to Dask; that is what
keeps each one testable on small arrays and each run incremental.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Arrays = Mapping[str, np.ndarray]
"""Arrays keyed by their store name, e.g. ``"attend/keys"``; axis 0 is frames."""


def param(default: Any, *, help: str = "", fingerprint: bool = True, file: bool = False) -> Any:
    """A parameter field with a help text.

    ``fingerprint=False`` marks settings that change how a result is computed but
    not what it is (device, batch size, threads): changing them never triggers a
    recompute. ``file=True`` marks a path whose file's content, not its name, is
    what the fingerprint holds (weights): replacing the file recomputes.
    """
    kw: dict[str, Any] = {"metadata": {"help": help, "fingerprint": fingerprint, "file": file}}
    if isinstance(default, (list, dict, set)) or dataclasses.is_dataclass(default):
        kw["default_factory"] = (
            (lambda d=default: d) if not dataclasses.is_dataclass(default) else type(default)
        )
    else:
        kw["default"] = default
    return field(**kw)


@dataclass(frozen=True)
class FitContext:
    """What `select_fit_frames` may look at: the dataset's episode table."""

    episode_index: np.ndarray  # (E,) episode ids, in store order
    episode_from: np.ndarray  # (E,) first global frame of each episode
    episode_to: np.ndarray  # (E,) one past the last global frame
    n_frames: int


@dataclass(frozen=True)
class Stage:
    """Declaration of one pipeline stage.

    name:     the stage's name, also its config section and its store group.
    params:   a frozen dataclass type; every field has a default.
    reads:    store arrays the stage needs for each chunk ("attend/keys").
    writes:   store arrays it produces; each must be declared in `schemas.specs`.
    compute:  ``compute(params, inputs, state) -> {array name: array}``; arrays
              with frames on axis 0, one row per input frame.
    version:  a manual override: bump it to recompute a stage whose code did
              not change (the code itself is fingerprinted, see `helpers`).
    helpers:  modules besides the stage's own whose code defines its result
              (``"stages.spectral"``); their syntax trees, with the stage
              module's, are its code identity (pipeline/core/fingerprints.py). A test
              checks that every project module a stage imports is declared.
    optional_reads: arrays passed when their producing stage is enabled (e.g.
              CRF masks when refinement is on), absent from `inputs` otherwise.
    optional_changes: the writes that `optional_reads` change (None: all of them). Online
              features skip a producer of an optional read when no array they need
              is among these (describe's CRF masks change only its pixel geometry).
    uses_optional: optional ``uses_optional(params) -> names``: the optional reads
              these parameters use (None: all of them). An optional read the
              parameters ignore (cluster's motion at ``motion_cut=1``) can change
              nothing, so it is not read, its stage is not upstream (a rebuild of it
              does not rebuild this one) and online features need not have it.
    optional_writes: arrays a stage may or may not produce (ground truth
              exists only for some sources).
    fit:      optional ``fit(params, inputs) -> state`` over the frames chosen
              by ``select_fit_frames(params, ctx) -> global frame indices``;
              `fit_reads` names the arrays it receives for those frames. The
              state (a dict of arrays) is saved in the store and passed to every
              `compute` call.
    enabled:  optional ``enabled(config) -> bool`` over the whole resolved
              configuration (a stage may depend on the backbone kind); a
              disabled stage is skipped and its arrays are absent.
    summary:  optional ``summary(arrays) -> str``: one line for the run summary
              after the stage ran, from its published `summary_reads` (whole
              arrays; fit state as "<stage>/fit/<key>").
    fit_per_episode: the fit state is keyed by the dataset's episodes (motion's
              still picture per episode), so a frame of an episode outside the
              fit, a rollout's, cannot be computed: online features leave the
              stage out, and refuse a store whose feature set needs it.

    `compute` and `fit` run with the BLAS and OpenMP pools of numpy, scipy and
    scikit-learn limited to one thread: Dask already runs one task per worker in
    parallel, and two contending threads made a 256x256 `eigh` ~700x slower here.
    A stage that wants more threads sets them itself (attend sets torch's).
    """

    name: str
    params: type
    reads: tuple[str, ...]
    writes: tuple[str, ...]
    compute: Callable[[Any, Arrays, Arrays], dict[str, np.ndarray]]
    version: str = "1"
    optional_reads: tuple[str, ...] = ()
    optional_writes: tuple[str, ...] = ()
    optional_changes: tuple[str, ...] | None = None
    fit: Callable[[Any, Arrays], dict[str, np.ndarray]] | None = None
    fit_reads: tuple[str, ...] = ()
    select_fit_frames: Callable[[Any, FitContext], np.ndarray] | None = None
    fit_per_episode: bool = False
    uses_optional: Callable[[Any], Collection[str]] | None = None
    enabled: Callable[[Any], bool] | None = None
    summary: Callable[[Arrays], str] | None = None
    summary_reads: tuple[str, ...] = ()
    helpers: tuple[str, ...] = ()
    doc: str = ""

    @property
    def code_modules(self) -> tuple[str, ...]:
        """The modules whose code defines this stage's result: its own, then its helpers."""
        return (self.compute.__module__, *self.helpers)

    @property
    def upstream_groups(self) -> set[str]:
        """Store groups (stage names) this stage may depend on, whatever its parameters."""
        names = self.reads + self.optional_reads + self.fit_reads
        return {n.split("/", 1)[0] for n in names}

    def optional_used(self, params: Any) -> tuple[str, ...]:
        """The optional reads `params` use (`uses_optional`), in declared order; all without the hook."""
        if self.uses_optional is None:
            return self.optional_reads
        used = set(self.uses_optional(params))
        unknown = used - set(self.optional_reads)
        if unknown:
            raise RuntimeError(
                f"stage {self.name!r}: uses_optional names {sorted(unknown)}, which are not optional_reads"
            )
        return tuple(r for r in self.optional_reads if r in used)

    def chunk_inputs(self, params: Any) -> tuple[str, ...]:
        """What `compute` may read under `params`: the reads and the optional reads they use."""
        return self.reads + self.optional_used(params)

    def fit_inputs(self, params: Any) -> tuple[str, ...]:
        """What `fit` may read under `params`: `fit_reads` less the optional reads they ignore."""
        used = self.optional_used(params)
        return tuple(r for r in self.fit_reads if r not in self.optional_reads or r in used)

    def inputs(self, params: Any) -> tuple[str, ...]:
        """Every array the stage may read under `params`, chunks and fit together (its upstream)."""
        return tuple(dict.fromkeys(self.chunk_inputs(params) + self.fit_inputs(params)))
