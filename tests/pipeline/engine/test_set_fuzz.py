"""`--set` fuzz: every parameter `soft params` lists, given a value of the wrong type, is one line of
error naming the parameter (exit 2), never a traceback. The run goes through the CLI's own `main`.

The registry entry points at an empty folder: a value that wrongly got past the config would end in
"meta/info.json: not found" instead, which fails the check that the error names the parameter;
nothing is generated or read.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import types
import typing
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.engine.config import RunParams
from pipeline.engine.registry import all_stages

# Values of the wrong type for each kind of field (a str field takes any text but a TOML list).
WRONG = {
    int: ("abc", "1.5", "[1, 2]", "", "true"),
    float: ("abc", "[1.5]", "", "true", "1,2"),
    bool: ("maybe", "2", "[true]"),
    str: ("[1, 2]", "{a = 1}"),
    tuple: ("a,b", "[1.5]", "[1, 2", "[[1]]"),
    typing.Literal: ("bogus", "[1]", "1"),
}
NULLS = ("", "none", "null")  # what an optional field reads as None: valid there


def _hints(obj, prefix: str) -> dict[str, object]:
    """Dotted key -> annotated type of every leaf field, walked the way `soft params` walks them."""
    out: dict[str, object] = {}
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out |= _hints(value, f"{prefix}{f.name}.")
        else:
            out[f"{prefix}{f.name}"] = hints[f.name]
    return out


def _all_hints() -> dict[str, object]:
    out = _hints(RunParams(), "run.")
    for s in all_stages():
        out |= _hints(s.params(), f"{s.name}.")
    return out


def _listed_keys(capsys) -> list[str]:
    """Every parameter `soft params` prints, as section.key."""
    assert main(["params"]) == 0
    keys, section = [], None
    for line in capsys.readouterr().out.splitlines():
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
        elif line.startswith("  ") and " = " in line:
            keys.append(f"{section}.{line.split(' = ', 1)[0].strip()}")
    return keys


def _wrong_values(hint) -> list[str]:
    """Wrong-type values for `hint`; for X | None those of X that do not read as None."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        values = [v for a in args if a is not type(None) for v in _wrong_values(a)]
        return [v for v in dict.fromkeys(values) if v.strip().lower() not in NULLS]
    if origin in (tuple, list):
        return list(WRONG[tuple])
    if origin is typing.Literal:
        return list(WRONG[typing.Literal])
    return list(WRONG[hint])


def _cases() -> list[tuple[str, str]]:
    cases = [(key, v) for key, hint in _all_hints().items() for v in _wrong_values(hint)]
    cases += [(key, "x") for key in _all_hints() if key.rsplit(".", 1)[-1] == "device"]
    return cases


@pytest.fixture
def empty(tmp_path, monkeypatch) -> list[str]:
    """`soft features` arguments for a registry entry `empty`: a LeRobot root that exists (so the
    source is made, and checks its options) but holds nothing; a store that is never written."""
    reg, root = tmp_path / "registry", tmp_path / "ds"
    reg.mkdir()
    root.mkdir()
    (reg / "empty.toml").write_text(f'kind = "lerobot"\nroot = "{root}"\n')
    monkeypatch.setenv("SOFT_DATASETS", str(reg))
    return [
        "features",
        "--dataset",
        "empty",
        "--store",
        str(tmp_path / "s.zarr"),
        "--dry-run",
        "--no-progress",
    ]


def _one_line_error(capsys, argv: list[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, (argv, code, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("error: "), err
    return err


def test_every_listed_parameter_is_fuzzed(capsys):
    """The keys fuzzed are exactly the keys `soft params` lists, and each gets a wrong value."""
    listed = _listed_keys(capsys)
    assert listed and sorted(listed) == sorted(_all_hints())
    assert {key for key, _ in _cases()} == set(listed)


def test_wrong_types_are_one_line_naming_the_parameter(empty, capsys):
    failures = []
    for key, value in _cases():
        err = _one_line_error(capsys, [*empty, "--set", f"{key}={value}"])
        if key not in err:
            failures.append(f"--set {key}={value!r}: {err.strip()}")
    assert not failures, "\n".join(failures)


def test_sub_key_of_a_leaf_is_one_line(empty, capsys):
    for key in _all_hints():
        err = _one_line_error(capsys, [*empty, "--set", f"{key}.x=1"])
        assert key in err and "no sub-keys" in err, err


@pytest.mark.parametrize("value", ["abc", "0", "-2", "true", "[1.5]", "[0, 0]", "4,x", "[[1]]", "[]"])
def test_episodes_of_a_file_source_wrong_type(empty, capsys, value):
    """The dataset option `episodes` of a file source: one line naming it and what it takes."""
    err = _one_line_error(capsys, [*empty, "--set", f"episodes={value}"])
    assert "--set episodes" in err and "info.json" not in err, err


@pytest.mark.parametrize("item", ["episodes=[4, 5]", "episodes=abc", "episodes=1.5", "seed=true", "nosuch=1"])
def test_generator_options_wrong_type(registry, tmp_path, capsys, item):
    """A built-in dataset's options are checked against its generator before anything is generated."""
    registry("gen", f'kind = "builtin"\ngenerator = "mw_hammer"\nroot = "{tmp_path / "gen"}"\n')
    argv = ["features", "--dataset", "gen", "--store", str(tmp_path / "s.zarr"), "--dry-run", "--no-progress"]
    err = _one_line_error(capsys, [*argv, "--set", item])
    assert item.split("=")[0] in err, err
    assert not (tmp_path / "gen").exists()


@pytest.mark.integration  # a fresh process imports every stage: ~15 s on 2 busy cores
def test_the_installed_command_prints_one_line(empty):
    """A sample through a real process: what the user sees on stderr is one line, no traceback."""
    soft = Path(sys.executable).with_name("soft")
    proc = subprocess.run(
        [str(soft), *empty, "--set", "cluster.k_max=many", "--set", "episodes=[1.5]"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
