"""mutation/mutation.py's own arithmetic: the sample, its interval, shared-block mutants and which
tests a mutant runs."""

import json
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
    line run at import (here an import) also runs the target's own tests (TESTS); a line edited
    since the map was collected has its covering tests unknown, and runs TESTS where no measured
    neighbour gives it tests."""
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
    cover["unknown"] = {"algorithms/bc.py": [body, body + 1000]}  # edited since the map
    assert plan(body).covering == -1 and plan(body).fast == ["tests/test_a.py::fast"]
    assert plan(body + 1000).note == "" and plan(body + 1000).fast == [defaults]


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
    """A renamed test is dropped from the lines it ran and named; the import-time marker (-1)
    and the tests still present stay."""
    cover = {"tests": ["t::a", "t::old"], "seconds": [1.0, 2.0], "slow": [False, False]}
    cover["lines"] = {"f.py": {"3": [-1, 0, 1], "4": [1]}}
    kept, gone = mutation.without_missing(cover, {"t::a", "t::new"})
    assert gone == ["t::old"] and kept["lines"] == {"f.py": {"3": [-1, 0], "4": []}}
    assert kept["tests"] == cover["tests"]  # indices stay valid


def test_an_edit_moves_the_maps_lines_and_leaves_the_edited_ones_unknown():
    """The map keeps a hash of every line it measured: after a line is inserted above, the lines
    below keep their tests at their new numbers; the inserted line and an edited one run their
    measured neighbours' tests, with the tests covering them unknown (never excused, never "no
    test runs this line"), and stay unknown when the map is written and read again."""
    then = ["a = 1", "b = 2", "if b:", "    c = 3"]
    now = ["a = 1", "x = 9", "b = 2", "if b:", "    c = 4"]
    cover = {"tests": ["t::a", "t::b", "t::c"], "seconds": [1.0, 2.0, 3.0]}
    cover |= {"slow": [False] * 3, "lines": {"f.py": {"1": [0], "2": [1], "3": [1], "4": [2]}}}
    cover["sources"] = {"f.py": mutation.line_hashes("\n".join(then))}
    moved = mutation.realigned(cover, lambda path: "\n".join(now))
    assert moved["lines"]["f.py"] == {"1": [0], "2": [0, 1], "3": [1], "4": [1], "5": [1]}
    assert moved["unknown"] == {"f.py": [2, 5]}
    assert mutation.realigned(cover, lambda path: "\n".join(then))["lines"] == cover["lines"]
    again = mutation.realigned(
        {**moved, "sources": {"f.py": mutation.line_hashes("\n".join(now))}},
        lambda path: "\n".join(now),
    )
    assert again["unknown"] == {"f.py": [2, 5]}


def test_collecting_new_tests_drops_the_renamed_ones_from_the_map():
    """After --collect_tests the map holds only tests the suite has: a renamed test's index
    leaves every line, the later tests' indices shift down with their seconds and tiers, and the
    import-time marker stays."""
    cover = {"tests": ["t::a", "t::old", "t::c"], "seconds": [1.0, 2.0, 3.0]}
    cover |= {"slow": [False, True, True], "lines": {"f.py": {"3": [-1, 0, 1, 2], "4": [1]}}}
    table, gone = mutation.pruned_map(cover, {"t::a", "t::c", "t::new"})
    assert gone == ["t::old"] and table["tests"] == ["t::a", "t::c"]
    assert table["seconds"] == [1.0, 3.0] and table["slow"] == [False, True]
    assert table["lines"] == {"f.py": {"3": [-1, 0, 1], "4": []}}


def test_results_are_read_last_line_wins_and_a_cut_last_line_is_dropped(tmp_path):
    """A results file: the count first, then a line per decided mutant; a --rerun's later line
    replaces the earlier one; a last line cut short by an interrupted write is dropped; a new run
    keeps every decided row (a harness error is tried again) and skips the current ones."""
    path = tmp_path / "kit.records-tool.jsonl"
    a, b, c = (mutation.Mutant("kit.records", "tool", i, "x", f"y{i}", "op") for i in (1, 2, 3))
    for m in (a, b, c):
        m.function, m.source_hash = "f", "h"
    a.outcome, b.outcome, c.outcome = "survived", "killed", "error"
    current = {mutation.mutant_key(m): "h" for m in (a, b, c)}
    assert mutation.start_results(path, current) == set()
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
    still = {**current, mutation.mutant_key(b): "changed"}  # b's function has since changed
    decided = mutation.start_results(path, still)
    assert decided == {mutation.mutant_key(a)}  # b is retested, the error tried again
    assert [r["line"] for r in mutation.read_results(path)["rows"]] == [1, 2]  # b kept


SOURCE = """def first(x):
    y = x + 1
    return y


class Second:
    def method(self, x):
        y = x + 1
        y = x + 1
        return y * y
"""


def test_a_mutant_is_named_by_its_function_and_its_result_survives_an_edit_elsewhere():
    """A mutant's identity is its function, its line's text and that text's occurrence in the
    function, not its line number; its function's source hash changes only when that function
    does. A line added to `first` moves `Second.method`'s lines but keeps their names and hashes;
    an edit inside `Second.method` changes its hash, so its results are retested."""

    def named(source, line):
        m = mutation.Mutant("bc", "tool", line, source.splitlines()[line - 1].strip(), "", "op")
        m = mutation.identify(m, source)
        return m.function, m.occurrence, m.source_hash

    second = named(SOURCE, 9)
    assert second[:2] == ("Second.method", 1) and named(SOURCE, 8)[:2] == ("Second.method", 0)
    assert named(SOURCE, 2)[:2] == ("first", 0) and named(SOURCE, 2)[2] != second[2]
    moved = SOURCE.replace("    y = x + 1\n    return y", "    y = x + 1\n    y = y\n    return y")
    assert named(moved, 10) == second  # the same mutant, its result still current
    edited = SOURCE.replace("return y * y", "return y + y")
    assert named(edited, 9)[:2] == second[:2] and named(edited, 9)[2] != second[2]


def test_a_rerun_on_a_moved_line_loses_nothing_and_only_pruning_drops_rows(tmp_path, capsys):
    """bc's catalogue results saved with their lines one further down (as before an edit above
    them) and a row of the old form (no function): the plain run skips the moved rows (they are
    current) and keeps the old one; a --rerun of the survivors selects them by name and writes no
    fewer rows; only --prune drops the old row, naming it."""
    mutants = mutation.catalogue_mutants("bc")
    path = mutation.results_path(tmp_path, "bc", "catalogue")
    rows = []
    for m in mutants:
        row = {**mutation.asdict(m), "line": m.line + 1, "outcome": "survived", "tests": "1/1"}
        rows.append({k: v for k, v in row.items() if k != "edits"})
    old = {**rows[0], "function": "", "occurrence": 0, "source_hash": "", "mutated": "old"}
    path.write_text("\n".join(map(json.dumps, [{"population": len(rows)}, *rows, old])) + "\n")
    current = {mutation.mutant_key(m): m.source_hash for m in mutants}
    assert mutation.start_results(path, current) == set(current)  # every moved row is current
    assert len(mutation.read_results(path)["rows"]) == len(rows) + 1  # the old one kept
    opts = mutation.Options(targets=("bc",), rerun=str(tmp_path))
    rerun = mutation.chosen_mutants(opts)["bc"][0]
    assert {mutation.mutant_key(m) for m in rerun} == set(current)
    mutation.start_results(path, current)
    assert len(mutation.read_results(path)["rows"]) == len(rows) + 1
    loaded = mutation.load(tmp_path)["bc-catalogue"]
    assert len(loaded["rows"]) == len(rows) and loaded["stale"] == 1  # the table counts current
    mutation.start_results(path, current, prune=True)
    assert len(mutation.read_results(path)["rows"]) == len(rows)
    pruned = [line for line in capsys.readouterr().out.splitlines() if "pruned" in line]
    assert len(pruned) == 1 and pruned[0].endswith("-> 'old'")  # the one row pruned, named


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


BAD = """equivalent:
  - {file: "bc", function: "create_state", line: "params = actor.init(rng_actor, jnp.zeros((1, obs_dim)))", operator: "NumberReplacer", mutated: "x", reason: "r"}
  - {file: "bc", function: "create_state", line: "params = actor.init(rng_actor, jnp.zeros((1, obs_dim)))", operator: "NumberReplacer", mutated: "x", reason: "again"}
  - {file: "bc", function: "make_act", line: "params = actor.init(rng_actor, jnp.zeros((1, obs_dim)))", operator: "NumberReplacer", mutated: "x", reason: "r"}
"""  # noqa: E501


def test_every_entry_names_one_current_line_and_no_two_entries_the_same_mutant():
    """mutants.yaml's raw entries: no two name the same mutant, and each names its function, line
    and occurrence as the code stands; each catalogue entry finds its text on exactly one line.
    Both checks fail on a catalogue holding a repeated entry and one whose function does not
    hold its line."""
    text = mutation.CATALOGUE.read_text()
    for section in ("equivalent", "survivors"):
        assert mutation.duplicate_entries(text, section) == []
        assert mutation.entries_without_a_line(text, section) == []
    assert len(mutation.duplicate_entries(BAD, "equivalent")) == 1
    assert [e["function"] for e in mutation.entries_without_a_line(BAD)] == ["make_act"]
    for target in mutation.TARGETS:
        mutation.catalogue_mutants(target)  # raises if an entry's text is not on exactly one line


@pytest.mark.slow
def test_every_equivalence_entry_names_a_mutant_of_the_code_as_it_stands():
    """Each entry is one of cosmic-ray's mutants of the current code (its mutated text too); an
    entry whose mutated text no operator gives is named."""
    pytest.importorskip("cosmic_ray")
    text = mutation.CATALOGUE.read_text()
    assert (
        mutation.unmatched_entries(text) == []
        and mutation.unmatched_entries(text, "survivors") == []
    )
    assert len(mutation.unmatched_entries(BAD)) == 3


def test_a_survivor_is_excused_only_after_every_test_covering_its_line():
    """ran/covering whole; under --selection given the covering tests are unknown ("?"): not
    excused, however many given tests it survived; a line no test runs (0/0) is never excused."""
    (key, entry), *_ = mutation.listed("equivalent").items()
    target, function, original, occurrence, models, mutated = key
    survivor = mutation.Mutant(target, "tool", 1, original, mutated, models)
    survivor.function, survivor.occurrence = function, occurrence
    for tests, excused in (
        ("3/3", True),
        ("2/3", False),
        ("0/1", False),
        ("2/?", False),
        ("0/0", False),
    ):
        survivor.tests = tests
        assert (mutation.equivalent_reason(survivor) == entry["reason"]) == excused, tests
    survivor.mutated += " "  # another mutant of the same line: not this entry's
    assert mutation.equivalent_reason(survivor) is None


def test_tests_ran_are_what_pytest_reported_not_what_was_planned():
    """A survivor's `ran` counts the tests pytest reported as passed: of a quick test and a slow
    one planned for the fast tier, pytest runs one (the slow one is deselected), so ran/covering
    would read 1/2 and the survivor would not be excused."""
    here = "tests/test_mutation_harness.py::"
    quick = here + "test_wilson_interval_of_a_proportion"
    slow = here + "test_a_run_killed_midway_resumes_and_loses_only_the_mutants_in_flight"
    assert mutation.run_tests(REPO, [quick, slow], True, 300) == ("survived", "", 1)


def test_the_line_map_is_kept_compact_and_the_same_map_gives_the_same_bytes(tmp_path, monkeypatch):
    """The map an excuse rests on is kept in the repository (mutation/line_map.json.gz, gzip with no
    timestamp, sorted keys): written twice it is the same file, and it reads back as written."""
    monkeypatch.setattr(mutation, "LINE_MAP", tmp_path / "line_map.json.gz")
    table = {"tests": ["t::a", "t::b"], "seconds": [1.0, 2.0], "slow": [False, True]}
    table["lines"] = {"algorithms/bc.py": {"12": [0, 1], "13": [-1]}}
    mutation.write_line_map(table)
    first = mutation.LINE_MAP.read_bytes()
    mutation.write_line_map(dict(reversed(table.items())))
    assert mutation.LINE_MAP.read_bytes() == first and mutation.read_line_map() == table


def test_the_documented_table_is_what_the_saved_results_give_at_the_code_as_it_stands():
    """docs/testing.md's table counts only results current at the code: rebuilt from
    mutation/results it is the same table, so a row it claims that the saved results do not give
    (a stale result counted, a result since lost) fails here; a changed cell does too."""
    out = REPO / "mutation" / "results"
    rebuilt = mutation.table(out, mutation.load(out))
    assert mutation.documented_table() == rebuilt
    assert mutation.documented_table() != rebuilt.replace("| bc |", "| bc | 5/5 killed |", 1)
