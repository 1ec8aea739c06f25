"""benchmarks/mutation.py's own arithmetic: the sample, its interval, shared-block mutants and which
tests a mutant runs."""

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import mutation  # noqa: E402


def fake_mutants(shares: dict[str, int]) -> list:
    return [
        mutation.Mutant("bc", "tool", i, "", f"{op} {i}", op)
        for op, n in shares.items()
        for i in range(n)
    ]


def test_the_sample_keeps_each_operators_share_and_its_seed():
    mutants = fake_mutants({"Add_Sub": 300, "NumberReplacer": 150, "AddNot": 50, "Eq_NotEq": 1})
    sample = mutation.stratified_sample(mutants, 150, seed=3)
    by_op = {op: sum(m.models == op for m in sample) for op in {m.models for m in mutants}}
    assert len(sample) == 150
    assert by_op == {"Add_Sub": 90, "NumberReplacer": 45, "AddNot": 15, "Eq_NotEq": 0}
    assert sample == mutation.stratified_sample(mutants, 150, seed=3)
    assert sample != mutation.stratified_sample(mutants, 150, seed=4)
    assert mutation.stratified_sample(mutants[:100], 150, seed=3) == mutants[:100]


def test_wilson_interval_of_a_proportion():
    low, high = mutation.wilson(142, 150)  # by hand: centre 0.9355, half-width 0.0372
    assert low == pytest.approx(0.8982, abs=1e-4) and high == pytest.approx(0.9727, abs=1e-4)
    low, high = mutation.wilson(150, 150)
    assert high == pytest.approx(1.0) and low == pytest.approx(0.9750, abs=1e-4)


def test_a_shared_block_mutant_is_written_into_every_file_that_holds_the_block():
    block = mutation.target_text("shared.evaluation")
    files = mutation.block_files("shared.evaluation")
    assert len(files) == 11  # every method file but dt.py and dynamics.py
    line = next(i for i, text in enumerate(block.splitlines(), 1) if "obs_std" in text)
    mutated = block.replace('policy["obs_std"]', 'policy["obs_mean"]') + "\n"
    edits = mutation.apply("shared.evaluation", mutated)
    assert sorted(edits) == sorted(files)
    for path, text in edits.items():
        assert text.count('policy["obs_mean"]') == 2 and text != files[path]
    for path, at in mutation.locations("shared.evaluation", line):
        assert files[path].splitlines()[at - 1] == block.splitlines()[line - 1]


def test_a_mutant_runs_the_tests_that_run_its_line_fastest_first_within_the_budget():
    """Fast tier first, fastest first, within --budget_s; the slow tier with --learning_tests; a
    line run at import (here an import) also runs the target's own tests (TESTS)."""
    bc_lines = (REPO / "algorithms/bc.py").read_text().splitlines()
    body = 1 + next(i for i, line in enumerate(bc_lines) if "return State(state.actor" in line)
    imported = 1 + bc_lines.index("import jax")
    defaults = mutation.TESTS["bc"][0]
    cover = {
        "tests": ["tests/test_a.py::slowest", "tests/test_a.py::fast", "tests/test_b.py::learn"],
        "seconds": [100.0, 2.0, 50.0],
        "slow": [False, False, True],
        "lines": {"algorithms/bc.py": {str(body): [0, 1, 2], str(imported): [0], "1": [-1]}},
    }
    cover["tests"].append(defaults)
    cover["seconds"].append(1.0)
    cover["slow"].append(False)
    opts = mutation.Options(budget_s=60.0)

    def plan(line):
        return mutation.plan(mutation.Mutant("bc", "tool", line, "", "", ""), cover, opts, REPO)

    first = plan(body)
    assert first.fast == ["tests/test_a.py::fast"] and first.slow == [] and first.covering == 3
    assert plan(imported).fast == [defaults]  # the import's test (100 s) is over the budget
    opts.learning_tests = True
    assert plan(body).slow == ["tests/test_b.py::learn"]
    assert plan(body + 1000).note == "no test runs this line"


def test_tests_added_to_the_map_join_the_lines_they_run():
    """A map read from JSON (string line keys) gains a new map's tests (number keys) on the same
    lines, not a second entry for the line."""
    old = {"tests": ["t::a"], "seconds": [1.0], "slow": [False], "lines": {"f.py": {"3": [0]}}}
    new = {"tests": ["t::b"], "seconds": [2.0], "slow": [True], "lines": {"f.py": {3: [0, -1]}}}
    merged = mutation.merged_map(old, new)
    assert merged["tests"] == ["t::a", "t::b"] and merged["slow"] == [False, True]
    assert merged["lines"] == {"f.py": {"3": [-1, 0, 1]}}
