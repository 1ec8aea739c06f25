"""mutation/mutation.py's own arithmetic: the sample, its interval, shared-block mutants and which
tests a mutant runs."""

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "mutation"))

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
    lines, not a second entry for the line; a test collected again takes its new seconds and
    tier."""
    old = {"tests": ["t::a"], "seconds": [1.0], "slow": [False], "lines": {"f.py": {"3": [0]}}}
    new = {"tests": ["t::b"], "seconds": [2.0], "slow": [True], "lines": {"f.py": {3: [0, -1]}}}
    merged = mutation.merged_map(old, new)
    assert merged["tests"] == ["t::a", "t::b"] and merged["slow"] == [False, True]
    assert merged["lines"] == {"f.py": {"3": [-1, 0, 1]}}
    moved = {"tests": ["t::b"], "seconds": [0.5], "slow": [False], "lines": {}}  # now fast
    merged = mutation.merged_map(merged, moved)
    assert merged["slow"] == [False, False] and merged["seconds"] == [1.0, 0.5]


def test_a_test_no_longer_in_the_suite_leaves_every_line_of_the_map():
    """A renamed test (a docs command's id carries its line number) is dropped from the lines it
    ran and named; the import-time marker (-1) and the tests still present stay."""
    cover = {"tests": ["t::a", "t::old"], "seconds": [1.0, 2.0], "slow": [False, False]}
    cover["lines"] = {"f.py": {"3": [-1, 0, 1], "4": [1]}}
    kept, gone = mutation.without_missing(cover, {"t::a", "t::new"})
    assert gone == ["t::old"] and kept["lines"] == {"f.py": {"3": [-1, 0], "4": []}}
    assert kept["tests"] == cover["tests"]  # indices stay valid


def test_results_are_read_last_line_wins_and_a_cut_last_line_is_dropped(tmp_path):
    """A results file: the count first, then a line per decided mutant; a --rerun's later line
    replaces the earlier one; a last line cut short by an interrupted write is dropped; a new run
    keeps only the decided rows of mutants the target still has."""
    path = tmp_path / "kit.records-tool.jsonl"
    a, b, c = (mutation.Mutant("kit.records", "tool", i, "x", f"y{i}", "op") for i in (1, 2, 3))
    a.outcome, b.outcome, c.outcome = "survived", "killed", "error"
    keys = {mutation.row_key(mutation.asdict(m)) for m in (a, b, c)}
    assert mutation.start_results(path, keys) == set()
    for m in (a, b, c):
        mutation.append_result(path, m)
    a.outcome = "killed"  # its rerun
    mutation.append_result(path, a)
    path.write_text(path.read_text() + '{"target": "kit.rec')  # cut short
    saved = mutation.read_results(path)
    assert saved["population"] == 3
    assert {(r["line"], r["outcome"]) for r in saved["rows"]} == {
        (1, "killed"),
        (2, "killed"),
        (3, "error"),
    }
    still = keys - {mutation.row_key(mutation.asdict(b))}  # b's line has since changed
    decided = mutation.start_results(path, still)
    assert decided == {mutation.row_key(mutation.asdict(a))}  # the error is tried again
    assert [r["line"] for r in mutation.read_results(path)["rows"]] == [1]
    assert mutation.read_results(path)["population"] == 2


@pytest.mark.slow
def test_a_run_killed_midway_resumes_and_loses_only_the_mutants_in_flight(tmp_path):
    """The harness killed (SIGKILL, its pytest too) once a mutant is decided: the same command
    again skips every mutant already decided and tests the rest, so each mutant is decided
    exactly once and the first run's results are kept as they were (kit.records' catalogue, one
    given test)."""
    import json
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "results"
    test = "tests/test_protocol.py::test_a_record_whose_episodes_disagree_with_its_meta_is_refused"
    cmd = [sys.executable, "mutation/mutation.py", "--kind", "catalogue"]
    cmd += ["--targets", "kit.records", "--selection", "given", "--tests", test]
    cmd += ["--workers", "1", "--out", str(out), "--table", "False"]
    paths = [out / "kit.records-catalogue.jsonl"]
    total = len(mutation.catalogue_mutants("kit.records"))
    first = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stdout=subprocess.DEVNULL)
    deadline = time.time() + 600

    def decided():
        return [r for p in paths if p.exists() for r in mutation.read_results(p)["rows"]]

    while not decided():
        assert first.poll() is None and time.time() < deadline, "no mutant decided"
        time.sleep(0.5)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    before = decided()
    assert 1 <= len(before) < total
    second = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert f"{total - len(before)} catalogue mutants to test" in second.stdout
    lines = [json.loads(line) for p in paths for line in p.read_text().splitlines()[1:]]
    assert len(lines) == len({mutation.row_key(r) for r in lines}) == total  # each tested once
    assert all(r["outcome"] in mutation.DECIDED for r in lines)
    assert all(r in lines for r in before)  # the first run's results, as they were


SUBPLOTS = "fig, ax = plt.subplots(2, n, figsize=(4.2 * n, 3.4), squeeze=False)"
SIZE_LINE = "    figsize=(3.6 * len(names), 0.6 + 0.55 * len(methods)),"
LEGEND = 'fig.legend(h, labels, loc="lower center", ncol=min(len(labels), 6))'
BAND = "ax.fill_between(x, mean - std, mean + std, alpha=0.3)"


@pytest.mark.parametrize(
    "original, mutated, layout",
    [
        (SUBPLOTS, SUBPLOTS.replace("4.2 * n", "4.2 / n"), True),
        (SUBPLOTS, SUBPLOTS.replace("False", "True"), False),  # the axes' shape: what code reads
        (SIZE_LINE, SIZE_LINE.replace("0.55 *", "0.55 /"), True),
        ("            capsize=3,", "            capsize= 4,", True),
        ("            alpha=0.5,", "            alpha= 1.5,", False),  # alpha: also a method's
        ("ax.set_title(name, fontsize=9)", "ax.set_title(name, fontsize= 10)", True),
        (LEGEND, LEGEND.replace("6", "7"), True),
        (BAND, BAND.replace("mean + std", "mean - std"), False),  # what the band shows
        ('ax.axvline(0.5, color="grey", lw=0.8)', 'ax.axvline(1.5, color="grey", lw=0.8)', False),
        (
            "curve = ucb_curves(episodes, alpha=2.0)",
            "curve = ucb_curves(episodes, alpha=3.0)",
            False,
        ),
    ],
)
def test_a_mutant_that_only_changes_a_figures_looks_is_no_target(original, mutated, layout):
    """The stated rule (LAYOUT_KEYWORDS): only a layout keyword's value on a matplotlib line; the
    same keyword in a call that draws nothing is a number like any other."""
    assert mutation.layout_only(original, mutated) is layout


def test_a_mutant_that_does_not_compile_is_killed_without_running_tests(tmp_path):
    """`**mapping` turned into `*mapping` inside a dict literal is a SyntaxError: any test importing
    it fails, so it is a kill, decided without a pytest run (an unrunnable run was a harness
    error tried again on every rerun)."""
    assert mutation.not_compiling({"a.py": "x = {*({}), 'k': 1}\n"})
    assert not mutation.not_compiling({"notes.md": "{*", "a.py": "x = {**({}), 'k': 1}\n"})


def test_every_equivalence_entry_names_one_saved_survivor_and_every_catalogue_entry_a_line():
    """mutants.yaml's `equivalent` entries each name a survivor in mutation/results exactly (none
    matches no mutant), and each catalogue entry finds its text on exactly one line of its
    target as the code stands."""
    results = mutation.load(REPO / "mutation" / "results")
    assert mutation.unmatched_entries(results) == []
    keys = list(mutation.listed("equivalent"))
    assert keys and len(keys) == len(set(keys)) and all("*" not in k[0] for k in keys)
    for target in mutation.TARGETS:
        mutation.catalogue_mutants(target)  # raises if an entry's text is not on exactly one line


def test_a_survivor_is_excused_only_after_every_test_covering_its_line():
    """ran/covering whole; under --selection given the covering tests are unknown ("?"): not
    excused, however many given tests it survived."""
    (key, entry), *_ = mutation.listed("equivalent").items()
    target, original, models, mutated = key
    survivor = mutation.Mutant(target, "tool", 1, original, mutated, models)
    for tests, excused in (("3/3", True), ("2/3", False), ("0/1", False), ("2/?", False)):
        survivor.tests = tests
        assert (mutation.equivalent_reason(survivor) == entry["reason"]) == excused, tests
    survivor.mutated += " "  # another mutant of the same line: not this entry's
    assert mutation.equivalent_reason(survivor) is None
