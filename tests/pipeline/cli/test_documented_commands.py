"""Every shell command in README.md and docs/*.md works (issue 25).

Commands are the lines of code blocks (fenced or indented) and the `inline` spans that start with
`soft`, `.venv/bin/soft` or `make`; a trailing `# comment` is dropped and `\\` continues a line.
An inline span naming only a command (`soft show masks`, `soft eval-seg`) is a mention, not an
example. `make TARGET VAR=...` becomes the `soft` command the Makefile's recipe runs.

Every command is checked for what costs nothing: its flags parse, its `--dataset` and `--set` resolve
(`build_config`, generator options included), and its feature-set names exist. Then each is run
as cheaply as it can be:
- `soft features`: with `--dry-run` on the tiny LeRobot fixture (stage and run `--set` items kept;
  dataset options were checked against the dataset the docs name);
- `soft params`, `soft inspect`: as written, paths on small fixtures;
- `soft info`, `soft show`, `soft export-lerobot`, `soft eval-probe`: on a copy of the tiny store
  (integration tier).
What is not run is in SKIPPED, with the reason. A command of any other kind fails
`test_every_documented_command_is_run_or_skipped`, so a new one needs a runner or a reason.
"""

from __future__ import annotations

import argparse
import re
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main, parser
from pipeline.engine.config import ALIASES, build_config
from pipeline.engine.registry import all_stages
from pipeline.eval.bc_inputs import SOURCES
from schemas.specs import FEATURE_SETS

ROOT = Path(__file__).resolve().parents[3]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_START = re.compile(r"^(?:\.venv/bin/)?(?:soft|make)(?:\s|$)")

# Not run, by kind of command (their flags, datasets and --set items are still checked).
SKIPPED = {
    # minutes of CPU: calibration rows over 320 frames, and a pipeline run on the named dataset
    "soft eval-seg": "expensive",
    # trains policies and rolls them out in MuJoCo: tens of minutes
    "soft eval-bc": "expensive",
    # renders a built-in dataset in MuJoCo (minutes); generation has its own tests (tests/pipeline/builtin)
    "soft data": "expensive",
    # drives the expert in MuJoCo on a built-in dataset; tests/pipeline/eval/test_probe_shift.py runs it
    "soft eval-probe --shift": "needs a simulator",
    # the test suite, the linters and the benchmarks themselves: run by CI, not from inside the tests
    "make test": "is the test suite",
    "make test-fast": "is the test suite",
    "make lint": "CI runs it",
    "make format": "rewrites files",
    "make bench": "benchmarks are never part of the tests",
    # the docs' examples name a user's store and an S3 bucket; tests/pipeline/store/test_versioned.py
    # runs both commands on real Icechunk stores
    "soft gc": "needs the user's Icechunk store",
    "soft import-zarr": "needs the user's store and bucket",
}
RUN_FAST = {"soft features", "soft params", "soft inspect"}
RUN_ON_STORE = {"soft info", "soft show", "soft export-lerobot", "soft eval-probe"}  # integration

# What a synopsis placeholder stands for when a command is checked / run.
DATASET_PLACEHOLDERS = {"X", "NAME", "<name>", "..."}
STORE_PLACEHOLDERS = {"S", "STORE"}
VALUE_PLACEHOLDERS = {"KEY=VALUE": "cluster.k_max=6", "N": "2", "run.retention=MODE": "run.retention=all"}


@dataclass(frozen=True)
class Documented:
    where: str  # file:line
    text: str  # as written, comment dropped, continuations joined, .venv/bin/ left off
    inline: bool

    def tokens(self) -> list[str]:
        """Words with the synopsis brackets and `...` removed."""
        words = [w.strip("[]") for w in shlex.split(self.text)]
        return [w for w in words if w and w != "..."]


# ---- collecting


def _code_lines(text: str) -> list[tuple[int, str, bool]]:
    """(line number, code, inline) for fenced and indented block lines and inline spans."""
    out: list[tuple[int, str, bool]] = []
    fence, prev_blank, in_block = None, True, False
    para: list[tuple[int, str]] = []  # prose lines: an inline span may wrap onto the next line

    def spans() -> None:
        joined = " ".join(s for _, s in para)
        out.extend((para[0][0], m.group(1).strip(), True) for m in re.finditer(r"`([^`]+)`", joined))
        para.clear()

    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if fence:
            fence = None if s.startswith(fence) else fence
            if fence:
                out.append((n, s, False))
        elif s.startswith(("```", "~~~")):
            spans()
            fence = s[:3]
        elif line.startswith("    ") and s and (prev_blank or in_block):
            in_block = True
            out.append((n, s, False))
        elif s:
            in_block = False
            para.append((n, s))
        elif para:
            spans()
        prev_blank = not s
    if para:
        spans()
    return out


def _strip_comment(code: str) -> str:
    return shlex.join(shlex.split(code, comments=True))


def documented_commands() -> list[Documented]:
    found = []
    for doc in DOCS:
        pending = ""
        for n, code, inline in _code_lines(doc.read_text()):
            code = f"{pending} {code}".strip() if pending else code
            if code.endswith("\\") and not inline:
                pending = code[:-1].strip()
                continue
            pending = ""
            if _START.match(code):
                text = _strip_comment(code.removeprefix(".venv/bin/"))
                found.append(Documented(f"{doc.relative_to(ROOT)}:{n}", text, inline))
    return [c for c in found if not _is_mention(c)]


def _command_names(p: argparse.ArgumentParser) -> set[str]:
    names: set[str] = set()
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                names |= {name} | _command_names(sub)
    return names


def _is_mention(c: Documented) -> bool:
    """`soft`, `make`, or an inline `soft show masks`: the name of a command, not an example of one."""
    words = c.text.split()
    if len(words) == 1:
        return True
    return c.inline and words[0] == "soft" and set(words[1:]) <= _command_names(parser())


# ---- from a documented command to the `soft` argv it means


def _makefile_recipe(target: str) -> str | None:
    """The recipe of `target` when it is one `soft` command, else None."""
    lines = (ROOT / "Makefile").read_text().splitlines()
    for i, line in enumerate(lines):
        if re.match(rf"^{re.escape(target)}\s*:", line):
            body = []
            for rec in lines[i + 1 :]:
                if not rec.startswith("\t"):
                    break
                body.append(rec.strip())
            soft = [b for b in body if "/bin/soft " in b]
            return soft[0].split("/bin/", 1)[1] if len(body) == 1 and soft else None
    raise AssertionError(f"the docs name make target {target!r}, which the Makefile lacks")


def _make_defaults() -> dict[str, str]:
    text = (ROOT / "Makefile").read_text()
    return {m.group(1): m.group(2).strip() for m in re.finditer(r"^(\w+) \?= ?(.*)$", text, re.M)}


def soft_argv(c: Documented) -> list[str] | None:
    """The argv (after `soft`) a command runs; None for a make target that runs no soft command."""
    words = c.tokens()
    if words[0] == "soft":
        return words[1:]
    target, assigns = words[1], dict(w.split("=", 1) for w in words[2:] if "=" in w)
    recipe = _makefile_recipe(target)
    if recipe is None:
        return None
    values = {**_make_defaults(), **assigns}
    if values.get("DATASET") in DATASET_PLACEHOLDERS:  # `make data DATASET=NAME`
        values["DATASET"] = "X"
    for k, v in values.items():
        recipe = recipe.replace(f"$({k})", v)
    return shlex.split(recipe)[1:]


def kind_of(c: Documented) -> str:
    """What a command is, for SKIPPED and the runners: `soft SUBCOMMAND`, or `make TARGET` for a
    target whose recipe is not one soft command."""
    argv = soft_argv(c)
    if argv is None:
        return f"make {c.tokens()[1]}"
    return "soft eval-probe --shift" if argv[0] == "eval-probe" and "--shift" in argv else f"soft {argv[0]}"


def _flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv and argv.index(name) + 1 < len(argv) else None


def _sets(argv: list[str]) -> list[str]:
    return [VALUE_PLACEHOLDERS.get(argv[i + 1], argv[i + 1]) for i, w in enumerate(argv[:-1]) if w == "--set"]


def _substitute(argv: list[str], values: dict[str, str]) -> list[str]:
    """Placeholders of a synopsis replaced (X, S, N, KEY=VALUE, ...)."""
    out = []
    for i, w in enumerate(argv):
        prev = argv[i - 1] if i else ""
        if prev == "--dataset" and w in DATASET_PLACEHOLDERS:
            w = values["dataset"]
        elif w in STORE_PLACEHOLDERS:
            w = values["store"]
        else:
            w = VALUE_PLACEHOLDERS.get(w, w)
        out.append(w)
    return out


def _is_stage_setting(item: str, stages: set[str]) -> bool:
    head = item.split("=", 1)[0].split(".", 1)[0]
    head = ALIASES.get(head, head).split(".", 1)[0]
    return head in stages or head == "run"


# ---- the checks


COMMANDS = documented_commands()
IDS = [f"{c.where} {c.text}" for c in COMMANDS]


def test_the_collector_finds_the_documented_commands():
    texts = {c.text for c in COMMANDS}
    assert len(COMMANDS) >= 30
    assert {"make features", "soft params", "make eval-bc DATASET=mw_hammer ARGS=--quick"} <= texts
    assert "make features DATASET=mw_hammer 'ARGS=--set cluster.k_max=6'" in texts
    assert not any(c.text in ("soft", "make", "soft show masks") for c in COMMANDS)  # mentions


def test_every_documented_command_is_run_or_skipped():
    """A new kind of command in the docs needs a runner here, or a reason in SKIPPED."""
    kinds = {kind_of(c) for c in COMMANDS}
    unknown = sorted(kinds - set(SKIPPED) - RUN_FAST - RUN_ON_STORE)
    assert not unknown, f"documented commands neither run nor in SKIPPED: {unknown}"
    stale = sorted(set(SKIPPED) - kinds)
    assert not stale, f"SKIPPED names commands the docs no longer have: {stale}"


@pytest.mark.parametrize("c", COMMANDS, ids=IDS)
def test_flags_datasets_and_settings_resolve(c):
    """Cheap for every command: argparse takes it, its dataset and --set items resolve, and the
    feature sets it names exist."""
    argv = soft_argv(c)
    if argv is None:
        return
    argv = _substitute(argv, {"dataset": "mw_hammer", "store": "data/stores/mw_hammer.zarr"})
    try:
        args = parser().parse_args(argv)
    except SystemExit as e:
        pytest.fail(f"{c.where}: `{c.text}` does not parse (exit {e.code})")
    for name in ("--feature-sets", "--features"):
        sets = (_flag(argv, name) or "").split(",")
        known = set(FEATURE_SETS) | set(SOURCES)  # SOURCES: eval-bc's sets derived from a stored one
        assert set(filter(None, sets)) <= known, f"{c.where}: unknown feature set in {sets}"
    if hasattr(args, "dataset") and hasattr(args, "set"):
        build_config(args.dataset, list(all_stages()), _sets(argv))


FAST = [c for c in COMMANDS if kind_of(c) in RUN_FAST]


def _inspect_path(word: str, tmp_path: Path, request) -> str:
    """A small file or folder of the kind an `inspect` placeholder path names, written by the
    fixtures or by the built-in datasets' own format writers (three frames of 16 px)."""
    from fixtures_data import make_json_mcap, make_ros2_bag

    if word.endswith(".mcap"):
        return str(make_json_mcap(tmp_path / "rec.mcap"))
    if word.endswith(".bag"):
        from pipeline.builtin import mw_hammer_bag

        mw_hammer_bag.write_episode(tmp_path / "rec.bag", _item(), fps=10)
        return str(tmp_path / "rec.bag")
    if "bag" in word:
        return str(make_ros2_bag(tmp_path / "bag", frames=4))
    if word.endswith(".hdf5"):
        from pipeline.builtin import mw_hammer_hdf5

        mw_hammer_hdf5.write_all(tmp_path, iter([_item(), _item()]), _spec(), 6)
        return str(tmp_path / mw_hammer_hdf5.FILE)
    if word.endswith(".zarr"):
        from pipeline.builtin import mw_hammer_replay

        mw_hammer_replay.write_all(tmp_path, iter([_item(), _item()]), _spec(), 6)
        return str(tmp_path / mw_hammer_replay.STORE)
    if "lerobot" in word or word == "PATH":
        return str(request.getfixturevalue("tiny_lerobot"))
    raise AssertionError(f"no fixture for `soft inspect {word}`: add one to _inspect_path")


def _item():
    from pipeline.builtin.writer import Item

    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    vectors = rng.normal(size=(3, 4)).astype(np.float32)
    return Item(images, np.zeros((3, 16, 16), np.uint8), vectors, vectors, "task")


def _spec():
    from pipeline.builtin.writer import Spec

    names = ("a", "b", "c", "d")
    return Spec("doc", "test/doc", 10, 16, 16, names, names, {}, {})


def _dry_run_on_tiny(argv: list[str], store: Path) -> list[str]:
    """`soft features` with the same flags and stage/run settings, --dry-run on the tiny fixture."""
    stages = {s.name for s in all_stages()}
    out = ["features", "--dataset", "tiny", "--store", str(store), "--dry-run", "--no-progress"]
    skip = False
    for w in argv[1:]:
        if skip:
            skip = False
        elif w in ("--dataset", "--store", "--set"):
            skip = True
        elif w not in ("--dry-run", "--no-progress"):
            out.append(w)
    return out + [w for item in _sets(argv) if _is_stage_setting(item, stages) for w in ("--set", item)]


@pytest.mark.parametrize("c", FAST, ids=[f"{c.where} {c.text}" for c in FAST])
def test_cheap_commands_run(c, registry, tmp_path, request, capsys):
    argv = _substitute(soft_argv(c), {"dataset": "tiny", "store": str(tmp_path / "s.zarr")})
    if argv[0] == "features":
        argv = _dry_run_on_tiny(argv, tmp_path / "s.zarr")
    elif argv[0] == "inspect":
        argv = ["inspect", _inspect_path(argv[1], tmp_path, request), *argv[2:]]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 0, f"{c.where}: `{c.text}` as `soft {shlex.join(argv)}`: exit {code}: {err}"
    assert not (tmp_path / "s.zarr").exists()


ON_STORE = [c for c in COMMANDS if kind_of(c) in RUN_ON_STORE]


@pytest.fixture
def full_store(registry, tiny_store, tmp_path) -> Path:
    """A copy of the tiny store that keeps every intermediate (`soft show attention` reads them)."""
    from fixtures_data import build_store

    store = tmp_path / "tiny.zarr"
    shutil.copytree(tiny_store, store)
    build_store("tiny", store, sets=("run.retention=all",))
    return store


@pytest.mark.integration
def test_store_commands_run(full_store, tmp_path, capsys):
    """info, show, export-lerobot and eval-probe as documented, on the tiny store (20 frames: frame
    numbers are taken modulo 20). One test, so the store is brought to retention=all once."""
    runs: dict[str, list[str]] = {}  # several documented commands come to the same run
    icechunk = tmp_path / "tiny.icechunk"  # for the commands that name an Icechunk store

    def icechunk_copy() -> Path:
        from pipeline.store.versioned import import_zarr

        if not icechunk.exists():
            import_zarr(full_store, str(icechunk))
        return icechunk

    for c in ON_STORE:
        argv = _substitute(soft_argv(c), {"dataset": "tiny", "store": str(full_store)})
        argv = _on_fixture(argv, full_store, tmp_path / f"out{len(runs)}", icechunk_copy)
        runs.setdefault(shlex.join(argv[:-2] if "--out" in argv[-2:] else argv), argv)
    failures = []
    for argv in runs.values():
        code = main(argv)
        err = capsys.readouterr().err
        if code != 0:
            failures.append(f"`soft {shlex.join(argv)}`: exit {code}: {err.strip()}")
    assert not failures, "\n".join(failures)
    assert not (ROOT / "data" / "stores" / "tiny.zarr").exists()


def _on_fixture(argv: list[str], store: Path, out: Path, icechunk=None) -> list[str]:
    """Point a documented store command at the fixture: its store (and the settings it was built
    with, for commands that bring it up to date), a fresh --out, frames in range. A store named
    as an Icechunk one (PATH.icechunk, s3://, gs://) becomes `icechunk()`, the fixture's copy."""
    from fixtures_data import FAST_STORE

    from pipeline.store import is_versioned

    res = []
    for i, w in enumerate(argv):
        prev = argv[i - 1] if i else ""
        if prev == "--store" or (prev != "--out" and (w.endswith(".zarr") or is_versioned(w))):
            w = str(icechunk() if icechunk is not None and is_versioned(w) else store)
        elif prev == "--out" or w == "DIR":
            w = str(out)
        elif prev == "--dataset":
            w = "tiny"
        elif prev in ("--frame", "--frames"):
            w = re.sub(r"\d+", lambda m: str(int(m.group()) % 20), w)
        res.append(w)
    if "--dataset" in res:  # it runs the pipeline first: the fixture's store and settings
        res += [] if "--store" in res else ["--store", str(store)]
        res += [w for item in (*FAST_STORE, "run.retention=all") for w in ("--set", item)]
    if "--out" not in res and argv[0] in ("show", "eval-probe"):
        res += ["--out", str(out)]
    return res
