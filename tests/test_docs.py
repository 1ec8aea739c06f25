"""Docs that cannot rot: every shell command in README.md and docs/ is checked.

- Every `python` command is parsed by its own program: the file or module runs as `__main__` until
  its command line is parsed (tyro, with the program's own argument handling), so an unknown flag or
  a value of the wrong type fails. Files the command names in the repository must exist; `pip
  install` extras must be in pyproject.toml.
- Commands in a block fenced as ```bash tested run, with a tiny budget appended (the last value of a
  flag wins), on small real Minari datasets stored under the ids the commands name, in a Minari root
  of their own. Their start-up must print no third-party warning, and the Adroit reward notice only
  for an Adroit dataset.
- Every `diff` runs, and a number in its comment must be its count of changed lines; the README's
  method table and shared-block count are checked against the files and the released counts the diff
  test holds.
"""

import contextlib
import importlib
import importlib.metadata
import importlib.util
import io
import os
import re
import runpy
import shlex
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import pytest
import tyro

from conftest import RELEASED_DIFF, REPO, diff_size, load_method, make_fixture, random_policy
from unifloral_kit.shared_blocks import extract_blocks

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w+)([^\n]*)\n(.*?)^```", re.S | re.M)
SOURCE_DIRS = (
    "algorithms/",
    "configs/",
    "benchmarks/",
    "mutation/",
    "unifloral_kit/",
    "docs/",
    "tests/",
)
TINY = [
    "--num_updates",
    "4",
    "--eval_interval",
    "2",
    "--eval_episodes",
    "2",
    "--eval_final_episodes",
    "2",
    "--eval_workers",
    "2",
    "--batch_size",
    "16",
]  # appended to a tested method command: seconds, not hours
ROBOTICS_NOTICE = (
    "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1 environment's "
    "reward"
)


class Command(NamedTuple):
    doc: Path
    line: int
    argv: list[str]
    comment: str  # the text after " # " on its line
    tested: bool  # in a ```bash tested block
    nth: int = 1  # its occurrence among the doc's commands of the same text

    def __str__(self):
        return f"{self.doc.relative_to(REPO)}:{self.line}: {shlex.join(self.argv)}"

    def test_id(self) -> str:
        """The doc and the command, without its line: an edit elsewhere in the doc keeps the id
        (the mutation harness's coverage map names tests by id); a repeat adds its occurrence."""
        name = f"{self.doc.relative_to(REPO)}: {shlex.join(self.argv)}"
        return name if self.nth == 1 else f"{name} ({self.nth})"


def blocks(language: str):
    """(doc, first line, body, info) of every fenced block in that language."""
    for doc in DOCS:
        text = doc.read_text()
        for m in FENCE.finditer(text):
            if m.group(1) == language:
                yield doc, text[: m.start()].count("\n") + 2, m.group(3), m.group(2).split()


def commands() -> list[Command]:
    out, seen = [], {}
    for doc, first, body, info in blocks("bash"):
        joined, start = "", first
        for i, raw in enumerate(body.splitlines()):
            start = first + i if not joined else start
            joined += raw.rstrip().removesuffix("\\") + " "
            if raw.rstrip().endswith("\\"):
                continue
            text, comment = (re.split(r"(?:^|\s+)#\s", joined.strip(), maxsplit=1) + [""])[:2]
            joined = ""
            for part in filter(None, (p.strip() for p in text.split("&&"))):
                argv = shlex.split(part)
                key = doc, shlex.join(argv)  # what its test id names
                nth = seen[key] = seen.get(key, 0) + 1
                out.append(Command(doc, start, argv, comment.strip(), "tested" in info, nth))
    return out


COMMANDS = commands()


# ----------------------------------------------------------------------------- static checks
class Parsed(Exception):
    """Raised in place of running a program once its command line has been parsed."""


def parse_only(real_cli):
    def cli(f, *a, **kw):
        raise Parsed(real_cli(f, *a, **kw))

    return cli


def parse_python(argv: list[str], monkeypatch) -> object:
    """Run `python ARGV` in this process up to its tyro parse; returns what the parse gave
    (SystemExit: a bad flag)."""
    if argv[0] == "-m":
        target, args, run = (
            argv[1],
            argv[2:],
            lambda: runpy.run_module(argv[1], run_name="__main__", alter_sys=True),
        )
    else:
        target, args, run = (
            argv[0],
            argv[1:],
            lambda: runpy.run_path(str(REPO / argv[0]), run_name="__main__"),
        )
    # benchmarks: the flags after -- go to the method
    split = args.index("--") if "--" in args else len(args)
    monkeypatch.setattr(tyro, "cli", parse_only(tyro.cli))
    monkeypatch.setattr(sys, "argv", [target, *args[:split]])
    if argv[0] != "-m":  # as python does for a script: its folder first on the path
        monkeypatch.setattr(sys, "path", [str((REPO / target).parent), *sys.path])
    stderr = io.StringIO()
    with (
        contextlib.redirect_stderr(stderr),
        contextlib.redirect_stdout(io.StringIO()),
        warnings.catch_warnings(),
    ):
        # runpy: the module is already imported by the tests
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            run()
        except Parsed as p:
            parsed = p.args[0]
        except SystemExit as e:
            raise AssertionError(
                f"the command line does not parse: {stderr.getvalue().strip()[-2000:]}"
            ) from e
        else:
            raise AssertionError("the program finished without parsing a command line through tyro")
    if split < len(args):
        monkeypatch.undo()
        method = load_method(parsed.method)
        tyro.cli(
            method.Args,
            args=args[split + 1 :],
            config=(tyro.conf.FlagConversionOff,),
            use_underscores=True,
        )
    return parsed


def parse_runner(args: list[str]):
    """The runner splits its own flags from the method file's and parses both (--help exits
    cleanly)."""
    from unifloral_kit import run

    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        try:
            run.parse(args)
        except SystemExit as e:
            ok = e.code in (0, None) and "--help" in args
            assert ok, f"the command line does not parse: {stderr.getvalue().strip()[-2000:]}"


def check_paths(argv: list[str]):
    for token in argv:
        if token.startswith(SOURCE_DIRS) and "<" not in token:
            assert (REPO / token).exists(), f"{token} does not exist"


PYTEST_SHORT = {"-m": "markexpr", "-n": "numprocesses", "-k": "keyword"}  # each takes a value


def pytest_paths(args: list[str], config) -> list[str]:
    """A pytest command line's paths, after checking that each option is one this run's pytest
    knows (its own, a plugin's or tests/conftest.py's: getoption refuses any other)."""
    paths, value = [], False
    for arg in args:
        if value:
            value = False
        elif arg in PYTEST_SHORT:
            config.getoption(PYTEST_SHORT[arg])
            value = True
        elif arg.startswith("--"):
            config.getoption(arg[2:].split("=")[0].replace("-", "_"))
        else:
            paths.append(arg)
    return paths


STATIC = [c for c in COMMANDS if c.argv[0] in ("python", "pip", "bash", "wandb")]


@pytest.mark.parametrize("command", STATIC, ids=Command.test_id)
def test_every_command_of_the_docs_names_real_programs_flags_and_files(
    command, monkeypatch, request
):
    argv = command.argv
    check_paths(argv)
    if argv[0] == "python":
        if argv[1:3] == ["-m", "unifloral_kit.run"]:
            parse_runner(argv[3:])
            return
        if argv[1] == "-m" and (
            argv[2] == "unifloral_kit.shared_blocks" or not argv[2].startswith("unifloral_kit")
        ):
            # pytest, or the copy tool (no options; running it would rewrite the method files): the
            # module exists
            args = argv[3:]
            if argv[2] == "pytest":  # its options, this suite's among them, and their values
                args = pytest_paths(args, request.config)
            assert importlib.util.find_spec(argv[2]) and all((REPO / a).exists() for a in args)
            return
        parse_python(argv[1:], monkeypatch)
    elif argv[0] == "pip":
        assert argv[1:3] == ["install", "-e"], command
        extras = re.fullmatch(r"\.(?:\[(\w+)\])?", argv[3]).group(1)
        optional = importlib.metadata.metadata("unifloral").get_all("Provides-Extra")
        assert extras is None or extras in optional, f"no extra '{extras}' in pyproject.toml"
    elif argv[0] == "bash":
        assert subprocess.run(["bash", "-n", REPO / argv[1]]).returncode == 0
    else:
        assert argv[1] in ("sweep", "agent") and shutil.which(
            "wandb", path=str(Path(sys.executable).parent)
        )


def test_every_command_is_of_a_known_kind():
    known = ("python", "pip", "bash", "wandb", "diff")
    assert [str(c) for c in COMMANDS if c.argv[0] not in known] == []
    assert len(COMMANDS) > 40 and sum(c.tested for c in COMMANDS) >= 5


def test_python_snippets_import_what_exists():
    for doc, line, body, _ in blocks("python"):
        for module, names in re.findall(r"^from ([\w.]+) import (.+)$", body, re.M):
            imported = importlib.import_module(module)
            for name in (n.strip() for n in names.split(",")):
                assert hasattr(imported, name), f"{doc.name}:{line}: {module} has no {name}"


# ----------------------------------------------------------------------------- quoted numbers
DIFFS = [c for c in COMMANDS if c.argv[0] == "diff"]


@pytest.mark.parametrize("command", DIFFS, ids=Command.test_id)
def test_every_diff_count_quoted_is_the_files(command):
    parent, child = (Path(a).stem for a in command.argv[1:3])
    counts = re.findall(r"^(\d+)\b", command.comment)
    assert counts, f"{command}: say its count of changed lines in the comment"
    assert int(counts[0]) == diff_size(parent, child), command
    released = re.findall(r"released pair: (\d+)", command.comment)
    assert all(int(n) == RELEASED_DIFF[parent, child] for n in released), command


def test_the_readme_method_table_and_shared_block_count_are_the_files():
    text = (REPO / "README.md").read_text()
    rows = re.findall(
        r"^\| `algorithms/(\w+)\.py` \|[^|]*\| `(\w+)\.py` \| (\d+) \|\s*(\d*)\s*\|$", text, re.M
    )
    assert len(rows) == 11, rows
    for child, parent, size, released in rows:
        assert int(size) == diff_size(parent, child), (parent, child)
        assert (int(released) if released else None) == RELEASED_DIFF.get((parent, child)), (
            parent,
            child,
        )
    listed = re.findall(r"^\| `algorithms/(\w+)\.py`", text, re.M)
    assert sorted(listed) == sorted(p.stem for p in (REPO / "algorithms").glob("*.py"))
    shared = sum(
        b.count("\n") + 1 for b in extract_blocks((REPO / "algorithms/bc.py").read_text()).values()
    )
    assert re.search(rf"The shared blocks \({shared} lines", text), (
        f"the README must say the shared blocks are {shared} lines"
    )


def test_the_readme_is_a_front_page():
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    linked = set(re.findall(r"\]\((docs/[\w-]+\.md)\)", text))
    assert linked == {str(p.relative_to(REPO)) for p in DOCS[1:]}
    for doc in DOCS:
        for target in re.findall(r"\]\(([^)#:]+)\)", doc.read_text()):
            assert (doc.parent / target).exists(), (
                f"{doc.name} links to {target}, which does not exist"
            )


# ----------------------------------------------------------------------------- commands that run
@pytest.fixture(scope="module")
def docs_root(tmp_path_factory):
    """Small real datasets under the ids the tested commands name, in a Minari root of their own."""
    import gymnasium_robotics  # noqa: F401 (registers AdroitHandPen-v1 for the fixture's writer)

    root = tmp_path_factory.mktemp("docs-minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        for dataset_id in ("unifloral-local/hopper/medium-v0", "mujoco/hopper/medium-v0"):
            make_fixture(dataset_id, "Hopper-v5", [random_policy], [300], refs=(-20.0, 3000.0))
        make_fixture(
            "D4RL/pen/human-v2", "AdroitHandPen-v1", [random_policy], [100], refs=(0.0, 3000.0)
        )
    return root


RUN = [c for c in COMMANDS if c.tested and c.argv[0] == "python"]


@pytest.mark.slow
@pytest.mark.parametrize("command", RUN, ids=Command.test_id)
def test_tested_commands_run_and_start_quietly(command, docs_root, tmp_path):
    argv = command.argv
    assert argv[1].startswith("algorithms/"), (
        f"{command}: a tested command needs a tiny budget in this test"
    )
    env = {**os.environ, "MINARI_DATASETS_PATH": str(docs_root), "WANDB_DIR": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, *argv[1:], *TINY, "--results_dir", str(tmp_path)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "record:" in out.stdout and list(tmp_path.glob("*.npz")), out.stdout
    dataset = argv[argv.index("--dataset") + 1] if "--dataset" in argv else ""
    adroit = bool(re.match(r"(D4RL/)?(pen|door|hammer|relocate)\b", dataset))
    notice = [line for line in out.stderr.splitlines() if line.startswith(ROBOTICS_NOTICE)]
    rest = [
        line
        for line in out.stderr.splitlines()
        if line.strip() and not line.startswith(ROBOTICS_NOTICE)
    ]
    assert len(notice) == adroit, out.stderr
    assert rest == [], "start-up printed to stderr:\n" + "\n".join(rest)


@pytest.mark.slow
def test_the_install_puts_one_package_of_ours_on_the_path():
    """One top-level package, named so that no method file run as a script (its folder first on the
    path) shadows it."""
    top_level = (
        importlib.metadata.distribution("unifloral").read_text("top_level.txt") or ""
    ).split()
    assert top_level == ["unifloral_kit"]
    assert not {p.stem for p in (REPO / "algorithms").glob("*.py")} & set(top_level)
    assert Path(importlib.import_module("unifloral_kit").__file__).parent == REPO / "unifloral_kit"


def test_no_tracked_file_cites_a_path_outside_the_repository():
    """A user's clone holds only the repository: configs, docs and code cite the project's own docs
    or the paper by name, never a folder beside the clone."""
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout
    outside = re.compile(r"\.\./(shared|reference)/")
    cited = [
        name
        for name in files.split()
        if (REPO / name).is_file() and outside.search((REPO / name).read_text(errors="ignore"))
    ]
    assert not cited, cited


TEST_ID = re.compile(r"`(tests/test_\w+\.py::[\w:]+)`")


def flag_cells(text: str) -> list[str]:
    """The flag column of docs/settings.md's table (its sixth cell; `\\|` is a pipe inside one)."""
    rows = [line for line in text.splitlines() if line.startswith("|") and line.endswith("|")]
    cells = [re.split(r"(?<!\\)\|", row)[1:-1] for row in rows]
    header = ("method", "---")
    return [c[5].strip() for c in cells if len(c) == 7 and not c[0].strip().startswith(header)]


def restores_cells(text: str) -> list[str]:
    """The flag cells that say their flag restores the released form."""
    return [cell for cell in flag_cells(text) if cell.startswith("restores")]


def test_every_restores_cell_names_tests_that_are_collected():
    """Each `restores:` cell of docs/settings.md names the test that holds it, and every test
    named in the flag column is one pytest collects (of either tier); a cell that names none, or a
    name that is missing, fails. The check itself fails on a cell without a test."""
    text = (REPO / "docs" / "settings.md").read_text()
    cells = restores_cells(text)
    assert len(cells) >= 15, len(cells)
    kinds = ("restores", "away", "none")
    assert [c for c in flag_cells(text) if c and not c.startswith(kinds)] == []
    assert [cell for cell in cells if not TEST_ID.search(cell)] == []
    assert restores_cells("| a | b | c | d | e | restores: `--x y` | why |") == [
        "restores: `--x y`"
    ]
    named = sorted({i for cell in flag_cells(text) for i in TEST_ID.findall(cell)})
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--collect-only",
            "-q",
            "-n",
            "0",
            "-p",
            "no:cacheprovider",
        ]
        + ["-m", "slow or not slow", *named],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    collected = [line for line in out.stdout.splitlines() if "::" in line]
    missing = [i for i in named if not any(c == i or c.startswith(i + "[") for c in collected)]
    assert out.returncode == 0 and not missing, (missing, out.stdout[-2000:], out.stderr[-2000:])
