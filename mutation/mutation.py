"""Mutation testing: how many wrong versions of each method file and package module the tests
reject.

    pip install -e ".[mutation]"
    python mutation/mutation.py --collect True      # which test runs which line (once, 40 min)
    python mutation/mutation.py --kind catalogue    # every target's known mistakes
    python mutation/mutation.py --kind tool --targets sac_n kit.bandit --workers 2
    python mutation/mutation.py --table_only True   # rewrite docs/testing.md's table

Targets: the thirteen method files (their own lines: outside the shared blocks and outside the
experiment and logging settings of their Args), the package modules (kit.data is
unifloral_kit/data.py, all its lines) and the shared blocks (shared.evaluation,
shared.training_loop: one mutant is written into every method file that holds the block, since
they must stay identical). Two kinds of mutant:
- catalogue: the mistakes offline RL code has shipped with, written as edits of our own lines in
  mutation/mutants.yaml (target, the line's text, its mutated text, what the mistake models).
- tool: cosmic-ray's operators (why cosmic-ray: it mutates any file by path and exposes one mutant
  as a function of the source, so restricting it to a target's own lines is ours; mutmut 3 needs
  an importable package, rewrites every function into a trampoline and forks a process that has
  JAX loaded). One natural replacement per operator (+ -> -, * -> /, < -> >, == -> !=, -x -> +x,
  True <-> False, and <-> or, added `not`, a loop that never runs, a removed decorator), not all
  twelve replacements of each; a number becomes number + 1. A target with more than --sample
  tool mutants is sampled (seeded, stratified by operator) and its score given with a 95%
  interval; the catalogue always runs in full.

Which tests a mutant runs (--selection): `coverage` (the default) runs the tests that execute its
line on the unmutated tree (--collect: coverage.py in every process of one run of the whole
suite, each line labelled with the test running it), the fast tier first (-m "not slow", fastest
first), then, with --learning_tests, the slow tests that execute it; each stops at the first
failure and runs at most --budget_s of the tests' measured seconds. A line no test runs is a
survivor at once ("no test runs this line"); a line only run while a module is imported (or in
an evaluation's environment server) runs the target's tests in TESTS. `curated` runs TESTS
itself. Each mutant runs in its own copy of the repository, --workers at a time; it is killed
when a test fails or errors or its tests run past twice their measured seconds plus a minute.
`given` runs --tests for every mutant. Survivors are looked up in mutants.yaml's `equivalent` list
(mutants that cannot change any output, with the reason).

Results go to --out/<target>-<kind>.jsonl (kept in the repository: the table is built from them):
a first line with the target's mutant count, then one line per mutant, appended (and synced) the
moment its outcome is decided. The same command run again skips the mutants already decided
(killed, survived or timed out; a harness error is tried again), so an interrupted run loses at
most the mutants in flight. A mutant is named by what it is, not where it sits: its target, the
qualified name of the function (or class, or module statement) holding its line, that line's
text, the occurrence of that text in the function, the operator and the mutated text; a later
line for the same mutant (a --rerun's) replaces the earlier one. Each result records a hash of
its function's source and stays current while that source is unchanged: a line moved by an edit
elsewhere keeps its result, and a run retests only the mutants that are new or whose function
changed. No command rewrites a results file with fewer decided rows than it read; `--prune True`
drops the rows of mutants the code no longer has, and prints each.
"""

import ast
import dataclasses
import functools
import gzip
import hashlib
import json
import math
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from difflib import SequenceMatcher
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import tyro
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from unifloral_kit.shared_blocks import extract_blocks  # noqa: E402

CATALOGUE = Path(__file__).with_name("mutants.yaml")
HOOKS = Path(__file__).with_name("coverage_hooks")  # sitecustomize.py and the pytest plugin
COVERAGE = REPO / "results" / "mutation-coverage"  # the --collect run's raw coverage data
# which tests run each line (kept in the repository, so anyone can re-check an excuse)
LINE_MAP = Path(__file__).with_name("line_map.json.gz")
DOCS = REPO / "docs" / "testing.md"
METHODS = ["bc", "td3_bc", "iql", "rebrac", "sac_n", "edac", "cql", "dt"]
METHODS += ["mopo", "morel", "combo", "unifloral", "dynamics"]
MODULES = ["kit.data", "kit.records", "kit.bandit", "kit.aggregate", "kit.run", "kit.eval_envs"]
SHARED = ["shared.evaluation", "shared.training_loop"]
TARGETS = METHODS + MODULES + SHARED

OPERATORS = [
    f"core/ReplaceBinaryOperator_{a}_{b}"
    for a, b in [
        ("Add", "Sub"),
        ("Sub", "Add"),
        ("Mul", "Div"),
        ("Div", "Mul"),
        ("Pow", "Mul"),
        ("FloorDiv", "Div"),
        ("Mod", "FloorDiv"),
    ]
]
OPERATORS += [
    f"core/ReplaceComparisonOperator_{a}_{b}"
    for a, b in [
        ("Lt", "Gt"),
        ("Gt", "Lt"),
        ("LtE", "GtE"),
        ("GtE", "LtE"),
        ("Eq", "NotEq"),
        ("NotEq", "Eq"),
        ("Is", "IsNot"),
        ("IsNot", "Is"),
    ]
]
OPERATORS += ["core/ReplaceUnaryOperator_USub_UAdd", "core/ReplaceUnaryOperator_Delete_Not"]
OPERATORS += ["core/NumberReplacer", "core/ReplaceTrueWithFalse", "core/ReplaceFalseWithTrue"]
OPERATORS += ["core/ReplaceAndWithOr", "core/ReplaceOrWithAnd", "core/AddNot"]
OPERATORS += ["core/ZeroIterationForLoop", "core/RemoveDecorator", "core/ReplaceBreakWithContinue"]

# A figure's looks, not what it shows: a mutant that changes only the value of one of these keyword
# arguments (a size, a font, a resolution, a margin, a legend's place, a line's or band's style) on
# a line that calls matplotlib is not a target. What a figure plots (its data, thresholds, axes'
# ranges, a legend's entries) is.
LAYOUT_KEYWORDS = {"figsize", "fontsize", "dpi", "rect", "loc", "ncol", "frameon", "alpha"}
LAYOUT_KEYWORDS |= {"capsize", "lw", "ls"}

# The tests that concern each file, fastest first: pytest node ids, where a class or a parametrised
# test's bare name selects all its cases. A test file missing from the copy (the state before its
# tests were written) is left out. --selection curated runs them; with coverage, a line only run
# while importing runs them.
FREE, MB, TERMS = "tests/test_model_free.py", "tests/test_model_based.py", "tests/test_terms.py"
METHODS_T, UNI, DT = "tests/test_methods.py", "tests/test_unifloral.py", "tests/test_dt.py"
DEFAULTS = "tests/test_defaults.py::test_every_method_setting_defaults_to_the_papers"


def standalone(m: str) -> list[str]:
    """unifloral.py's config for `m` against the file: same defaults, same numbers."""
    return [
        f"{UNI}::test_every_fixed_value_of_a_prior_config_is_the_standalone_files[{m}]",
        f"{UNI}::test_config_is_the_standalone_method[{m}]",
    ]


TESTS = {
    "bc": [
        f"{DEFAULTS}[bc]",
        f"{TERMS}::TestBC",
        *standalone("bc"),
        f"{METHODS_T}::test_bc_reaches_90_percent_of_the_expert",
    ],
    "td3_bc": [
        f"{DEFAULTS}[td3_bc]",
        "tests/test_model_free.py::test_the_files_without_a_critic_count_train_two_critics",
        f"{TERMS}::TestTD3BC",
        f"{FREE}::test_defaults_follow_the_released_code",
        f"{FREE}::test_one_update_is_two_critic_steps_then_one_actor_step[td3_bc]",
        *standalone("td3_bc"),
        f"{METHODS_T}::test_td3_bc_critic_loss_falls",
        f"{METHODS_T}::test_td3_bc_beats_the_dataset",
    ],
    "iql": [
        f"{DEFAULTS}[iql]",
        "tests/test_model_free.py::test_the_files_without_a_critic_count_train_two_critics",
        f"{TERMS}::TestIQL",
        f"{FREE}::test_expectile_loss_matches_hand_values",
        f"{FREE}::test_awr_weights_and_their_clip",
        f"{FREE}::test_iql_cosine_schedule_reaches_zero_for_actor_critics_and_value",
        *standalone("iql"),
        f"{FREE}::test_bc_regularised_methods_beat_the_mixed_dataset[method_iql-overrides0]",
    ],
    "rebrac": [
        f"{DEFAULTS}[rebrac]",
        "tests/test_model_free.py::test_the_files_without_a_critic_count_train_two_critics",
        f"{TERMS}::TestReBRAC",
        f"{FREE}::test_defaults_follow_the_released_code",
        f"{FREE}::test_rebrac_critic_bc_term_inside_the_target",
        f"{FREE}::test_rebrac_critic_is_dense_relu_layernorm",
        f"{FREE}::test_released_initialisation[rebrac]",
        f"{FREE}::test_one_update_is_two_critic_steps_then_one_actor_step[rebrac]",
        *standalone("rebrac"),
        f"{FREE}::test_bc_regularised_methods_beat_the_mixed_dataset[method_rebrac-overrides1]",
    ],
    "sac_n": [
        f"{DEFAULTS}[sac_n]",
        f"{TERMS}::TestSACN",
        f"{FREE}::test_defaults_follow_the_released_code",
        f"{FREE}::test_sac_entropy_coefficient_moves_toward_the_target",
        f"{FREE}::test_released_initialisation[sac_n]",
        f"{FREE}::test_sac_family_evaluates_a_sample_unless_deterministic[sac_n]",
        *standalone("sac_n"),
        f"{FREE}::test_ensemble_methods_beat_the_random_dataset[method_sac_n-overrides0]",
    ],
    "edac": [
        f"{DEFAULTS}[edac]",
        f"{TERMS}::TestEDAC",
        f"{FREE}::test_edac_diversity_equals_brute_force_pairwise_computation",
        f"{FREE}::test_defaults_follow_the_released_code",
        f"{FREE}::test_released_initialisation[edac]",
        f"{FREE}::test_sac_family_evaluates_a_sample_unless_deterministic[edac]",
        *standalone("edac"),
        f"{FREE}::test_ensemble_methods_beat_the_random_dataset[method_edac-overrides1]",
    ],
    "cql": [
        f"{DEFAULTS}[cql]",
        f"{TERMS}::TestCQL",
        f"{FREE}::test_cql_conservative_term_equals_numpy_and_passes_gradients",
        f"{FREE}::test_defaults_follow_the_released_code",
        f"{FREE}::test_released_initialisation[cql]",
        f"{FREE}::test_sac_family_evaluates_a_sample_unless_deterministic[cql]",
        f"{FREE}::test_ensemble_methods_beat_the_random_dataset[method_cql-overrides2]",
    ],
    "dt": [
        f"{DEFAULTS}[dt]",
        f"{DT}::test_the_papers_targets_and_one_announcement_per_target",
        f"{DT}::test_a_later_token_never_changes_an_earlier_prediction",
        f"{DT}::test_padding_is_never_attended_to",
        f"{DT}::test_returns_to_go_and_windows_stay_inside_their_episode",
        f"{TERMS}::TestDT",
        f"{DT}::test_the_evaluation_forward_pass_equals_the_full_context",
        f"{DT}::test_each_worker_keeps_its_own_context",
        f"{DT}::test_dt_reaches_90_percent_of_the_expert",
    ],
    "mopo": [
        f"{DEFAULTS}[mopo]",
        f"{MB}::test_the_mopo_penalty_lowers_model_rewards_by_eta_times_the_uncertainty",
        f"{MB}::test_the_batch_has_the_real_and_model_rows_real_ratio_asks_for",
        f"{MB}::test_rollout_rows_past_the_stored_count_are_zeros_and_"
        "non_finite_predictions_are_dropped",
        f"{MB}::test_no_stored_transition_follows_a_predicted_terminal",
        f"{TERMS}::TestMOPO",
        f"{MB}::test_mopo_beats_the_random_dataset",
    ],
    "morel": [
        f"{DEFAULTS}[morel]",
        f"{MB}::test_morel_disagreement_is_zero_for_identical_members_and_positive_otherwise",
        f"{MB}::test_morel_halts_exactly_the_transitions_above_its_threshold",
        f"{MB}::test_morel_halts_unknown_transitions_with_the_penalty_reward",
        f"{TERMS}::TestMOReL",
        f"{MB}::test_morel_and_combo_run_end_to_end[morel]",
    ],
    "combo": [
        f"{DEFAULTS}[combo]",
        f"{MB}::test_combo_pushes_q_down_at_model_states_relative_to_real_ones",
        f"{TERMS}::TestCOMBO",
        f"{MB}::test_morel_and_combo_run_end_to_end[combo]",
    ],
    "unifloral": [
        f"{DEFAULTS}[unifloral]",
        f"{UNI}::test_the_actor_loss_and_its_gradient_are_the_formula",
        f"{UNI}::test_stochastic_evaluation_actions_are_the_standalone_files",
        f"{UNI}::test_the_critics_cosine_schedule_spans_all_its_steps",
        f"{UNI}::test_config_is_the_standalone_method",
        f"{TERMS}::TestMOPO",
        f"{UNI}::test_td3_awr_beats_the_random_dataset",
        f"{UNI}::test_mobrac_sweeps_on_the_world_model_and_beats_the_random_dataset",
    ],
    "dynamics": [
        f"{DEFAULTS}[dynamics]",
        f"{TERMS}::TestDynamics",
        f"{MB}::test_termination_rule_agrees_with_the_environment",
        f"{MB}::test_dynamics_learns_a_linear_system",
        f"{MB}::test_dynamics_recovers_the_noise_of_a_linear_system",
        f"{MB}::test_early_stopping_keeps_each_members_best_snapshot_and_picks_elites_by_"
        "holdout_error",
        f"{MB}::test_the_mopo_penalty_lowers_model_rewards_by_eta_times_the_uncertainty",
        f"{MB}::test_morel_disagreement_is_zero_for_identical_members_and_positive_otherwise",
        f"{MB}::test_checkpoint_round_trip_and_refusals",
        f"{MB}::test_model_buffer_is_a_fifo_of_the_newest_rollout_batches",  # RolloutBuffer
        f"{MB}::test_crafted_checkpoints_are_refused_in_one_line_and_discovery_skips_them",
        f"{MB}::test_dynamics_beats_predicting_no_change_on_hopper",
    ],
}


# A package module's tests, for its lines that only run while it is imported.
TESTS |= {
    "kit.data": ["tests/test_data.py"],
    "kit.records": ["tests/test_protocol.py"],
    "kit.bandit": ["tests/test_protocol.py", "tests/test_analysis.py"],
    "kit.aggregate": ["tests/test_aggregate.py"],
    "kit.run": ["tests/test_protocol.py"],
    "kit.eval_envs": ["tests/test_eval_envs.py"],
    "shared.evaluation": TESTS["bc"] + ["tests/test_eval_envs.py"],
    "shared.training_loop": TESTS["bc"] + ["tests/test_protocol.py"],
}


@dataclass
class Options:
    kind: Literal["catalogue", "tool"] = "catalogue"  # which mutants
    targets: tuple[str, ...] = tuple(TARGETS)  # method files, kit.<module>s and shared.<block>s
    collect: bool = False  # record which test runs which line (the whole suite under coverage)
    collect_tests: tuple[str, ...] = ()  # with --collect: only these tests, added to the map
    selection: Literal["coverage", "curated", "given"] = "coverage"  # the tests a mutant runs
    tests: tuple[str, ...] = ()  # --selection given: the tests every mutant runs
    workers: int = 2  # mutants tested at once, each in its own copy of the repository
    budget_s: float = 120.0  # at most this many measured test seconds a mutant, per tier
    learning_tests: bool = False  # also the slow tests that run the line (after the fast ones)
    sample: int = 150  # tool mutants of a target tested at most (0: all)
    seed: int = 0  # the sample's seed
    out: str = "mutation/results"  # one JSON file per (target, kind)
    table_only: bool = False  # only rebuild docs/testing.md's table from the saved results
    table: bool = True  # rewrite docs/testing.md's table from --out's results at the end
    rerun: str | None = None  # only mutants saved in this results folder whose outcome ...
    rerun_if: str = "^survived"  # ... matches this regex ("killed tests/test_terms": by that file)
    prune: bool = False  # drop saved rows of mutants the code no longer has (each printed)
    # (a survivor mutants.yaml lists as equivalent is not rerun, unless:)
    rerun_excused: bool = False  # with --rerun: the excused too (after a new map, their tests)


@dataclass
class Mutant:
    target: str
    kind: str
    line: int  # 1-based line of the mutated text (a shared block's: in the block)
    original: str  # that line, stripped
    mutated: str  # the mutated line(s), stripped
    models: str  # what it models (catalogue) or the operator (tool)
    edits: dict = field(repr=False, default_factory=dict)  # repository path -> mutated text
    outcome: str = ""  # killed, survived, timeout (killed), error (the harness's, not a verdict)
    killed_by: str = ""  # the first failing test, or why a survivor ran none
    tests: str = ""  # tests run / tests that execute the line
    seconds: float = 0.0
    equivalent: str | None = None  # a survivor's reason from mutants.yaml
    function: str = ""  # qualified name of the def, class or module statement holding the line
    occurrence: int = 0  # how many lines of that function before this one have the same text
    source_hash: str = ""  # of that function's source: the result is current while it is equal


def target_path(target: str) -> str:
    """The file a method or module target mutates, relative to the repository."""
    if target.startswith("kit."):
        return f"unifloral_kit/{target.removeprefix('kit.')}.py"
    return f"algorithms/{target}.py"


def block_name(target: str) -> str:
    return target.removeprefix("shared.").replace("_", " ")


def block_files(target: str) -> dict[str, str]:
    """Every method file holding the shared block: path -> text."""
    files = {f"algorithms/{m}.py": (REPO / f"algorithms/{m}.py").read_text() for m in METHODS}
    return {p: t for p, t in files.items() if block_name(target) in extract_blocks(t)}


def target_text(target: str) -> str:
    """The text a target's mutants edit: a file, or a shared block as bc.py holds it."""
    if target.startswith("shared."):
        return extract_blocks((REPO / "algorithms/bc.py").read_text())[block_name(target)]
    return (REPO / target_path(target)).read_text()


def mutable_lines(target: str, text: str) -> set[int]:
    """A method file's own lines; every line of a module or a shared block."""
    if target in METHODS:
        return own_lines(text)
    return set(range(1, len(text.splitlines()) + 1))


def apply(target: str, mutated: str) -> dict[str, str]:
    """The repository's files with the mutated text written in: path -> text."""
    if not target.startswith("shared."):
        return {target_path(target): mutated}
    block = target_text(target)
    return {p: t.replace(block, mutated.rstrip("\n")) for p, t in block_files(target).items()}


def locations(target: str, line: int) -> list[tuple[str, int]]:
    """(path, line) of a mutated line in the repository's files (a shared block's: in each)."""
    if not target.startswith("shared."):
        return [(target_path(target), line)]
    block = target_text(target)
    return [(p, t[: t.index(block)].count("\n") + line) for p, t in block_files(target).items()]


def own_lines(source: str) -> set[int]:
    """Line numbers of the file's own code: outside the shared blocks and the Args plumbing."""
    own, shared, plumbing = set(), False, False
    for number, line in enumerate(source.splitlines(), 1):
        shared = shared or line.startswith("# === shared:")
        plumbing = (plumbing or "# --- Experiment ---" in line) and not re.search(
            r"# --- (Optimisation|Model) ---", line
        )
        if not (shared or plumbing):
            own.add(number)
        shared = shared and not line.startswith("# === end shared:")
    return own


def keyword_values(line: str):
    """(name, start, end) of each keyword argument's value in a line of code."""
    for match in re.finditer(r"\b(\w+)=(?!=)", line):
        depth, end = 0, match.end()
        while end < len(line) and not (depth == 0 and line[end] in ",)]}"):
            depth += (line[end] in "([{") - (line[end] in ")]}")
            end += 1
        yield match.group(1), match.end(), end


def layout_only(original: str, mutated: str) -> bool:
    """Whether a line's mutant changes nothing but one LAYOUT_KEYWORDS argument's value, on a line
    of a matplotlib call (or a line of its own holding a size, font, resolution, cap or legend
    keyword: no other call takes those)."""
    own_line = r"^\s*(figsize|fontsize|dpi|capsize|frameon|ncol)="  # a call's argument on its line
    if not re.search(rf"\b(plt|ax|axes|fig)\b[.\[]|{own_line}", original):
        return False
    start = next((i for i, (a, b) in enumerate(zip(original, mutated)) if a != b), None)
    if start is None:
        start = min(len(original), len(mutated))
    suffix = 0
    while suffix < min(len(original), len(mutated)) - start and (
        original[-1 - suffix] == mutated[-1 - suffix]
    ):
        suffix += 1
    end = len(original) - suffix
    return any(
        name in LAYOUT_KEYWORDS and lo <= start and end <= hi
        for name, lo, hi in keyword_values(original)
    )


@functools.cache
def owners(source: str) -> dict[int, tuple[str, str]]:
    """line -> (qualified name, source hash) of the innermost def or class holding it, or of the
    module statement holding it ("<module>", or the name it assigns)."""
    lines, found = source.splitlines(keepends=True), {}

    def own(node, name: str) -> None:
        start = min([node.lineno, *(d.lineno for d in getattr(node, "decorator_list", []))])
        text = "".join(lines[start - 1 : node.end_lineno])
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        for i in range(start, node.end_lineno + 1):
            found[i] = (name, digest)

    def visit(node, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                own(child, prefix + child.name)
                visit(child, f"{prefix}{child.name}.")
            else:
                if not prefix and isinstance(child, ast.stmt):
                    assigned = [n.id for n in getattr(child, "targets", []) if hasattr(n, "id")]
                    target = getattr(getattr(child, "target", None), "id", None)
                    own(child, (assigned or [target or "<module>"])[0])
                visit(child, prefix)

    visit(ast.parse(source), "")
    return found


def identify(mutant: Mutant, source: str) -> Mutant:
    """The mutant's function, the occurrence of its line's text there and the function's hash."""
    found, lines = owners(source), source.splitlines()
    mutant.function, mutant.source_hash = found.get(mutant.line, ("<module>", ""))
    mutant.occurrence = sum(
        lines[i - 1].strip() == mutant.original and found.get(i, ("",))[0] == mutant.function
        for i in range(1, mutant.line)
    )
    return mutant


def function_hashes(target: str) -> dict[str, set[str]]:
    """Each function's (or module statement's) source hashes in the target as the code stands."""
    source = target_text(target) + ("\n" if target.startswith("shared.") else "")
    hashes: dict[str, set[str]] = {}
    for name, digest in owners(source).values():
        hashes.setdefault(name, set()).add(digest)
    return hashes


def is_current(row: dict) -> bool:
    """Whether a saved result describes the code as it stands: its function's source unchanged."""
    hashes = function_hashes(row["target"]).get(row.get("function", ""), set())
    return bool(row.get("source_hash")) and row["source_hash"] in hashes


def catalogue_mutants(target: str) -> list[Mutant]:
    """The catalogue's entries for `target`, each located on exactly one mutable line."""
    text = target_text(target)
    lines, own, mutants = text.splitlines(), mutable_lines(target, text), []
    for entry in yaml.safe_load(CATALOGUE.read_text())["catalogue"]:
        if entry["file"] != target:
            continue
        hits = [i for i, line in enumerate(lines, 1) if entry["find"] in line and i in own]
        if len(hits) != 1:
            raise SystemExit(
                f"error: {target}: {entry['find']!r} is on {len(hits)} own lines, not 1"
            )
        i = hits[0]
        new = lines[i - 1].replace(entry["find"], entry["replace"])
        mutated = "\n".join(lines[: i - 1] + new.split("\n") + lines[i:]) + "\n"
        edits = apply(target, mutated)
        original, models = lines[i - 1].strip(), entry["models"]
        mutant = Mutant(target, "catalogue", i, original, new.strip(), models, edits)
        mutants.append(identify(mutant, text + ("\n" if target.startswith("shared.") else "")))
    return mutants


def tool_mutants(target: str, originals: set[str] | None = None) -> list[Mutant]:
    """cosmic-ray's mutants of OPERATORS on the target's mutable lines (only on lines whose text
    is in `originals`, where given)."""
    from cosmic_ray.ast import Visitor, get_ast
    from cosmic_ray.mutating import mutate_code
    from cosmic_ray.plugins import get_operator

    source = target_text(target)
    if target.startswith("shared."):
        source += "\n"  # the block as bc.py holds it ends without its line break
    lines, own, mutants = source.splitlines(), mutable_lines(target, source), []

    class Positions(Visitor):  # the line of each of the operator's occurrences, in walk order
        def __init__(self, operator):
            self.operator, self.lines = operator, []

        def visit(self, node):
            positions = self.operator.mutation_positions(node)
            self.lines += [(start[0], k) for k, (start, _) in enumerate(positions)]
            return node

    for name in OPERATORS:
        operator = get_operator(name)()
        positions = Positions(operator)
        positions.walk(get_ast(source))
        for occurrence, (line, k) in enumerate(positions.lines):
            if line not in own or k > 0:  # NumberReplacer's second offset (-1): its +1 suffices
                continue
            if originals is not None and lines[line - 1].strip() not in originals:
                continue
            mutated = mutate_code(source, operator, occurrence)
            new = mutated.splitlines()
            if len(new) == len(lines) and layout_only(lines[line - 1], new[line - 1]):
                continue
            changed = [b for a, b in zip(lines, new) if a != b] or ["(lines removed)"]
            label = name.removeprefix("core/")
            changed = " / ".join(c.strip() for c in changed)
            edits = apply(target, mutated)
            mutant = Mutant(target, "tool", line, lines[line - 1].strip(), changed, label, edits)
            mutants.append(identify(mutant, source))
    return mutants


def stratified_sample(mutants: list[Mutant], n: int, seed: int) -> list[Mutant]:
    """n of the mutants, each operator's share of them proportional to its share of all (largest
    remainders), drawn with `seed`; all of them when there are at most n."""
    if n <= 0 or len(mutants) <= n:
        return mutants
    groups: dict[str, list[Mutant]] = {}
    for m in mutants:
        groups.setdefault(m.models, []).append(m)
    exact = {op: n * len(g) / len(mutants) for op, g in groups.items()}
    quota = {op: math.floor(x) for op, x in exact.items()}
    for op in sorted(exact, key=lambda op: quota[op] - exact[op])[: n - sum(quota.values())]:
        quota[op] += 1
    rng, chosen = random.Random(seed), set()
    for op, group in groups.items():
        chosen |= {id(m) for m in rng.sample(group, quota[op])}
    return [m for m in mutants if id(m) in chosen]


def entry_key(entry: dict) -> tuple:
    """The one mutant a mutants.yaml entry names: target, function, original line, its occurrence
    in the function (0 where the entry gives none), operator, mutated line."""
    fields = entry["file"], entry.get("function", ""), entry["line"], entry.get("occurrence", 0)
    return *fields, entry["operator"], entry["mutated"]


def mutant_key(m: Mutant) -> tuple:
    return m.target, m.function, m.original, m.occurrence, m.models, m.mutated


def duplicate_entries(text: str, section: str) -> list[tuple]:
    """The keys that more than one of the raw entries of mutants.yaml's `section` name."""
    keys = [entry_key(e) for e in yaml.safe_load(text).get(section) or []]
    return sorted({k for k in keys if keys.count(k) > 1})


def listed(section: str) -> dict[tuple, dict]:
    """mutants.yaml's `equivalent` or `survivors` entries (as the file stands) by the mutant each
    names."""
    return parsed_entries(CATALOGUE.read_text(), section)


@functools.cache
def parsed_entries(text: str, section: str) -> dict[tuple, dict]:
    return {entry_key(e): e for e in yaml.safe_load(text).get(section) or []}


def equivalent_reason(mutant: Mutant) -> str | None:
    """The reason mutants.yaml gives for a survivor that cannot change any output: the entry that
    names this mutant exactly, once the mutant has run against every test covering its line (its
    `tests`, ran/covering; a survivor that ran fewer is rerun, not excused)."""
    ran, _, covering = (mutant.tests or "").partition("/")
    entry = listed("equivalent").get(mutant_key(mutant))
    # a line no test runs (0 covering) is a survivor, never excused
    return (
        entry["reason"]
        if entry and ran == covering and covering.isdigit() and int(covering) > 0
        else None
    )


def target_source(target: str) -> str:
    """The text a target's mutants are made from (a shared block with its last line break)."""
    return target_text(target) + ("\n" if target.startswith("shared.") else "")


def entries_without_a_line(text: str, section: str = "equivalent") -> list[dict]:
    """The entries of mutants.yaml's `section` (its text) whose function, line and occurrence are
    not in the code as it stands (no mutant is made: the quick form of unmatched_entries)."""
    missing = []
    for e in yaml.safe_load(text).get(section) or []:
        if e["file"] not in TESTS:
            missing.append(e)
            continue
        source = target_source(e["file"])
        found, lines = owners(source), source.splitlines()
        hits = [
            i
            for i, line in enumerate(lines, 1)
            if line.strip() == e["line"] and found.get(i, ("",))[0] == e.get("function", "")
        ]
        if len(hits) <= e.get("occurrence", 0):
            missing.append(e)
    return missing


def unmatched_entries(text: str, section: str = "equivalent") -> list[dict]:
    """The entries of mutants.yaml's `section` (its text) that name no mutant of the code as it
    stands."""
    entries = yaml.safe_load(text).get(section) or []
    current: set[tuple] = set()
    for target in {e["file"] for e in entries}:
        originals = {e["line"] for e in entries if e["file"] == target}
        current |= (
            {mutant_key(m) for m in tool_mutants(target, originals)} if target in TESTS else set()
        )
    return [e for e in entries if entry_key(e) not in current]


def collect(workers: int, only: tuple[str, ...] = ()) -> None:
    """Run the whole suite once under coverage (every process, each line labelled with its test)
    and write LINE_MAP: path -> line -> indices of the tests that run it (-1: only
    while a module is imported or in an environment server), with each test's seconds and tier.
    With `only`, run those tests (new ones) and add them to the existing map."""
    folder = COVERAGE / f"added-{int(time.time())}" if only else COVERAGE
    if not only:
        shutil.rmtree(COVERAGE, ignore_errors=True)
    folder.mkdir(parents=True)
    rc = folder / "rc"
    include = f"    {REPO}/algorithms/*\n    {REPO}/unifloral_kit/*"
    rc.write_text(
        f"[run]\ndata_file = {folder / '.coverage'}\ninclude =\n{include}\n"
        "concurrency = thread,multiprocessing\nparallel = True\n"
        # a process that imports none of the measured files must start as quietly as without
        "disable_warnings = no-data-collected,module-not-measured,module-not-imported\n"
    )
    env = {**os.environ, "UNIFLORAL_COVERAGE": str(rc), "PYTHONPATH": f"{HOOKS}:{REPO}"}
    for tier in ("not slow", "slow") if not only else ("",):
        t0 = time.time()
        cmd = [sys.executable, "-m", "pytest", *(only or ["tests", "-m", tier]), "-q"]
        cmd += ["-n", str(workers), "-p", "test_contexts", "-p", "no:cacheprovider", "--tb=line"]
        out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        print(out.stdout.strip().splitlines()[-1], f"({tier or 'added'}, {time.time() - t0:.0f} s)")
        if out.returncode != 0:
            raise SystemExit(f"error: the unmutated suite fails ({tier}):\n{out.stdout[-3000:]}")
    line_map(rc, merge=bool(only))


def read_line_map() -> dict:
    """The map LINE_MAP holds (tests, their seconds and tiers, and path -> line -> test
    indices), its lines moved to the files as they stand (`realigned`)."""
    if not LINE_MAP.exists():
        raise SystemExit("error: no coverage map: run `mutation/mutation.py --collect True`")
    return realigned(json.loads(gzip.decompress(LINE_MAP.read_bytes())))


def line_hashes(text: str) -> list[str]:
    """A short hash of each line of a file: what the map keeps of the files it measured."""
    return [hashlib.blake2s(line.encode(), digest_size=4).hexdigest() for line in text.splitlines()]


def file_text(path: str) -> str:
    """A repository file's text ("" for a file removed since)."""
    return (REPO / path).read_text() if (REPO / path).exists() else ""


def realigned(cover: dict, text_of=file_text) -> dict:
    """The map with each file's lines moved to where they stand now: a line the file still has,
    unchanged, keeps its tests at its new number (matched by the file's line hashes at
    collection, as a diff would); a line added or edited since is under `unknown`, run by the
    tests of the nearest measured lines before and after it, and which tests cover it is not
    known (its survivor is not excused, and never reported as run by no test)."""
    lines, unknown = {}, {path: set(at) for path, at in cover.get("unknown", {}).items()}
    for path, by_line in cover["lines"].items():
        then = cover.get("sources", {}).get(path)
        now = line_hashes(text_of(path)) if then is not None else None
        if then is None or then == now:
            lines[path] = by_line
            continue
        moved = {}
        for a, b, size in SequenceMatcher(None, then, now, autojunk=False).get_matching_blocks():
            moved.update({a + k + 1: b + k + 1 for k in range(size)})
        kept = {moved[int(at)]: ids for at, ids in by_line.items() if int(at) in moved}
        was = {moved[at] for at in unknown.get(path, ()) if at in moved}
        edited = set(range(1, len(now) + 1)) - set(moved.values()) | was
        measured = sorted(kept)
        for at in edited:  # the tests of its measured neighbours
            before = [m for m in measured if m < at][-1:]
            after = [m for m in measured if m > at][:1]
            kept[at] = sorted({i for m in before + after for i in kept[m]})
        lines[path] = {str(at): ids for at, ids in sorted(kept.items())}
        unknown[path] = edited
    out = {key: value for key, value in cover.items() if key != "unknown"} | {"lines": lines}
    unknown = {path: sorted(at) for path, at in unknown.items() if at}
    return out | ({"unknown": unknown} if unknown else {})


def write_line_map(table: dict) -> None:
    """LINE_MAP, compact: sorted keys, no spaces, gzip with no timestamp (the same map, the same
    bytes)."""
    text = json.dumps(table, sort_keys=True, separators=(",", ":"))
    LINE_MAP.write_bytes(gzip.compress(text.encode(), mtime=0))


def line_map(rc: Path, merge: bool = False) -> None:
    """LINE_MAP from the coverage run's data files and test log (added to the saved map)."""
    import coverage

    cov = coverage.Coverage(config_file=str(rc))
    if list(rc.parent.glob(".coverage.*")):  # one file per process: combined into one, once
        cov.combine()
    else:
        cov.load()
    measured = cov.get_data()
    seconds, slow = {}, {}
    for row in map(json.loads, Path(f"{rc}.tests.jsonl").read_text().splitlines()):
        seconds[(row["test"], row["when"])] = row["seconds"]
        slow[row["test"]] = row["slow"]
    tests = sorted(slow)
    index = {t: i for i, t in enumerate(tests)}
    lines = {}
    for path in measured.measured_files():
        contexts = measured.contexts_by_lineno(path)
        lines[str(Path(path).relative_to(REPO))] = {
            line: sorted({index.get(c, -1) for c in names}) for line, names in contexts.items()
        }
    durations = [sum(v for (t, _), v in seconds.items() if t == test) for test in tests]
    tiers = [slow[t] for t in tests]
    table = {"tests": tests, "seconds": durations, "slow": tiers, "lines": lines}
    if merge:
        table, gone = pruned_map(merged_map(read_line_map(), table), collected_tests())
        for test in gone:
            print(f"[mutation] dropped from the map, no longer in the suite: {test}")
    # each measured file as it was measured, so that a later edit moves the lines (`realigned`)
    table["sources"] = {path: line_hashes((REPO / path).read_text()) for path in table["lines"]}
    write_line_map(table)
    print(f"[mutation] {len(table['tests'])} tests in {LINE_MAP.relative_to(REPO)}")


def merged_map(old: dict, new: dict) -> dict:
    """`old` with `new`'s tests added (a test in both: `new`'s seconds and tier) and their lines."""
    index = {t: i for i, t in enumerate(old["tests"])}
    for i, test in enumerate(new["tests"]):
        if test not in index:
            index[test] = len(old["tests"])
            old["tests"].append(test)
            old["seconds"].append(0.0)
            old["slow"].append(False)
        old["seconds"][index[test]] = new["seconds"][i]
        old["slow"][index[test]] = new["slow"][i]  # a test may have moved between tiers
    for path, lines in new["lines"].items():
        known = old["lines"].setdefault(path, {})
        for line, ids in lines.items():  # JSON's keys are strings, a new map's are numbers
            found = {index[new["tests"][i]] if i >= 0 else -1 for i in ids}
            known[str(line)] = sorted(set(known.get(str(line), [])) | found)
    return old


def pruned_map(cover: dict, present: set[str]) -> tuple[dict, list[str]]:
    """The map without the tests renamed or removed since it was collected, the others'
    indices renumbered (the import-time marker -1 stays), and the dropped tests' ids."""
    kept = [i for i, test in enumerate(cover["tests"]) if test in present]
    renumbered = {old: new for new, old in enumerate(kept)} | {-1: -1}
    lines = {
        path: {at: [renumbered[i] for i in ids if i in renumbered] for at, ids in by_line.items()}
        for path, by_line in cover["lines"].items()
    }
    table = {key: [cover[key][i] for i in kept] for key in ("tests", "seconds", "slow")}
    gone = sorted(set(cover["tests"]) - set(table["tests"]))
    return {**cover, **table, "lines": lines}, gone


@dataclass
class Plan:
    """The tests one mutant runs: the fast tier's, then the slow tier's, each fastest first."""

    fast: list[str]
    slow: list[str]
    estimate: tuple[float, float]  # their measured seconds
    covering: int  # tests that execute the mutated line (-1: unknown, --selection given)
    note: str = ""  # why no test runs


def within_budget(tests: list[tuple[float, str]], budget_s: float) -> list[tuple[float, str]]:
    """The fastest tests whose seconds add up to at most budget_s (at least one)."""
    tests, kept, total = sorted(tests), [], 0.0
    for seconds, test in tests:
        if kept and total + seconds > budget_s:
            break
        kept.append((seconds, test))
        total += seconds
    return kept


def curated(target: str, work: Path, learning: bool) -> list[str]:
    """TESTS[target] present in the copy, without the learning tests unless asked for."""
    tests = [t for t in TESTS[target] if (work / t.split("::")[0]).exists()]
    if not learning:
        tests = [t for t in tests if not re.search(r"beats|reaches|run_end_to_end|sweeps", t)]
    return tests


@functools.cache
def import_time_lines(source: str) -> frozenset[int]:
    """Lines that run while a module is imported: its top-level statements, class bodies, and the
    decorators, signatures and defaults of its functions (not their bodies)."""
    import ast

    lines: set[int] = set()

    def visit(body):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                lines.update(range(first, node.body[0].lineno))
                if isinstance(node, ast.ClassDef):
                    visit(node.body)
            else:
                lines.update(range(node.lineno, node.end_lineno + 1))

    visit(ast.parse(source).body)
    return frozenset(lines)


def plan(mutant: Mutant, cover: dict | None, opts: Options, work: Path) -> Plan:
    if opts.selection == "given":  # --tests, as they are: the tests covering the line unknown
        return Plan([], list(opts.tests), (0.0, 0.0), -1)
    if cover is None:  # --selection curated: one run of TESTS, in its own order
        return Plan([], curated(mutant.target, work, opts.learning_tests), (0.0, 0.0), 0)
    found, edited = set(), False
    for path, line in locations(mutant.target, mutant.line):
        found |= set(cover["lines"].get(path, {}).get(str(line), []))
        edited = edited or line in cover.get("unknown", {}).get(path, ())
    if not found and not edited:
        return Plan([], [], (0.0, 0.0), 0, "no test runs this line")
    named = sorted(i for i in found if i >= 0)
    if not named or mutant.line in import_time_lines(target_text(mutant.target)):
        # run while importing: coverage names whichever test imported first, so the target's own
        # tests (TESTS) run too
        names = curated(mutant.target, work, opts.learning_tests)
        known = {t: i for i, t in enumerate(cover["tests"])}
        own = [i for i, t in enumerate(cover["tests"]) if any(t.startswith(n) for n in names)]
        named = sorted(set(named) | set(own or [known[n] for n in names if n in known]))
    tiers = {False: [], True: []}
    for i in named:
        tiers[cover["slow"][i]].append((cover["seconds"][i], cover["tests"][i]))
    fast = within_budget(tiers[False], opts.budget_s)
    slow = within_budget(tiers[True], opts.budget_s) if opts.learning_tests else []
    estimate = (sum(s for s, _ in fast), sum(s for s, _ in slow))
    note = "" if fast or slow else "only slow tests run this line (not run: --learning_tests)"
    covering = -1 if edited else len(named)  # a line edited since the map: not known
    return Plan([t for _, t in fast], [t for _, t in slow], estimate, covering, note)


def run_tests(work: Path, tests: list[str], fast: bool, timeout_s: float) -> tuple[str, str, int]:
    """(outcome, first failing test, tests pytest reported as passed) of pytest on `tests` in
    the copy `work`."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "--tb=no", "-n", "0"]
    cmd += ["-p", "no:cacheprovider"] + (["-m", "not slow"] if fast else [])
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONDONTWRITEBYTECODE": "1"}
    env["PYTHONPATH"] = str(work)  # the copy's package, not the installed one
    env["JAX_COMPILATION_CACHE_DIR"] = str(work / ".jax-cache")  # what a mutant leaves unchanged
    try:
        out = subprocess.run(
            cmd + tests, cwd=work, capture_output=True, text=True, timeout=timeout_s, env=env
        )
    except subprocess.TimeoutExpired:
        return "timeout", "", 0
    passed = re.search(
        r"(\d+) passed", out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    )
    passed = int(passed.group(1)) if passed else 0
    if out.returncode == 0:
        return "survived", "", passed
    failed = re.search(r"^(?:FAILED|ERROR) (\S+)", out.stdout, re.M)
    # 2 or 4 with an ERROR line: a test module no longer imports (a kill; 4 when a named test of
    # it can then not be found); 3: pytest's internal error, which the unmutated copy did not
    # have (a module that now parses the command line or exits while it is imported)
    if out.returncode not in (1, 2, 3) and not (out.returncode == 4 and failed):
        return "error", f"pytest exit {out.returncode}: {out.stdout.strip()[-300:]}", passed
    return "killed", failed.group(1) if failed else f"pytest exit {out.returncode}", passed


def not_compiling(edits: dict[str, str]) -> bool:
    """Whether a mutant's edited Python files fail to compile (an operator can write code Python
    refuses, such as `**mapping` turned into `*mapping` inside a dict)."""
    for path, text in edits.items():
        try:
            compile(text, path, "exec")
        except SyntaxError:
            if path.endswith(".py"):
                return True
    return False


def test_mutant(mutant: Mutant, cover: dict | None, opts: Options, work: Path) -> None:
    """Write the mutant into the copy, run its plan, restore the copy."""
    t0, p = time.time(), plan(mutant, cover, opts, work)
    # ran / covering, ran as pytest reported it ("?" under --selection given: a survivor of it is
    # not excused)
    covering = p.covering if p.covering >= 0 else "?"
    mutant.tests = f"0/{covering}"
    if p.note:
        mutant.outcome, mutant.killed_by = "survived", p.note
        return
    if not_compiling(mutant.edits):  # every test that imports it fails: killed without a run
        mutant.outcome, mutant.killed_by = "killed", "SyntaxError: the mutant does not compile"
        return
    originals = {path: (work / path).read_text() for path in mutant.edits}
    for path, text in mutant.edits.items():
        (work / path).write_text(text)
    try:
        mutant.outcome, ran = "survived", 0
        for tests, fast, estimate in (
            (p.fast, True, p.estimate[0]),
            (p.slow, False, p.estimate[1]),
        ):
            if tests and mutant.outcome == "survived":
                timeout = 2 * estimate + 60 if cover else 900
                mutant.outcome, mutant.killed_by, passed = run_tests(work, tests, fast, timeout)
                ran += passed
        mutant.tests = f"{ran}/{covering}"
    finally:
        for path, text in originals.items():
            (work / path).write_text(text)
        mutant.seconds = round(time.time() - t0, 1)


def make_workdir(root: Path, index: int) -> Path:
    """A copy of the repository a mutant can be written into (tests import from the copy)."""
    work = root / f"worker{index}"
    ignore = shutil.ignore_patterns(
        ".venv", ".git", "results", "wandb", "__pycache__", "*.egg-info"
    )
    shutil.copytree(REPO, work, ignore=ignore)
    return work


def test_mutants(mutants: list[Mutant], opts: Options, record=lambda m: None) -> None:
    """Every mutant's tests, `opts.workers` copies of the repository at a time, after each
    target's unmutated tests pass in a copy (its three fastest with coverage, all in curated);
    `record(mutant)` the moment each is decided."""
    cover = {} if opts.selection == "given" else None
    if opts.selection == "coverage":
        cover, gone = without_missing(read_line_map())
        if gone:
            named = ", ".join(gone[:3]) + (" ..." if len(gone) > 3 else "")
            print(
                f"[mutation] {len(gone)} tests of the map are no longer in the suite (renamed or "
                f"removed) and are left out; --collect_tests the new ones: {named}"
            )
    root = Path(tempfile.mkdtemp(prefix="unifloral-mutation-"))
    free = [make_workdir(root, i) for i in range(opts.workers)]
    lock, done, start = threading.Lock(), [0], time.time()
    totals = {
        t: sum(m.target == t for m in mutants) for t in dict.fromkeys(m.target for m in mutants)
    }
    finished = {t: [] for t in totals}  # per target: its decided mutants

    def one(mutant: Mutant):
        with lock:
            work = free.pop()
        try:
            test_mutant(mutant, cover, opts, work)
            mutant.equivalent = equivalent_reason(mutant) if mutant.outcome == "survived" else None
        finally:
            with lock:
                free.append(work)
                if mutant.outcome in DECIDED:
                    record(mutant)
                done[0] += 1
                print(progress(mutant, finished, totals, done[0], len(mutants), start), flush=True)

    def baseline(target: str):  # the unmutated copy must pass the tests the target's mutants run
        with lock:
            work = free.pop()
        try:
            mine = [m for m in mutants if m.target == target]
            tests = baseline_tests(target, mine, cover, work, opts.tests)
            outcome, failed, _ = run_tests(work, tests, bool(cover), 900)
        finally:
            with lock:
                free.append(work)
        if outcome != "survived":
            raise SystemExit(f"error: {target}'s tests fail without a mutant ({outcome}: {failed})")

    with ThreadPoolExecutor(opts.workers) as pool:
        list(pool.map(baseline, dict.fromkeys(m.target for m in mutants)))
        print(f"[mutation] every target passes its tests unmutated ({time.time() - start:.0f} s)")
        start = time.time()
        list(pool.map(one, mutants))
    shutil.rmtree(root, ignore_errors=True)
    for m in mutants:
        if m.outcome == "error":
            print(f"[mutation] harness error on {m.target}:{m.line} ({m.killed_by})")


def collected_tests() -> set[str]:
    """The ids of the suite's tests as it stands (pytest --collect-only)."""
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "tests",
        "--collect-only",
        "-q",
        "-m",
        "slow or not slow",  # both tiers (the default collects the quick one)
        "-p",
        "no:cacheprovider",
    ]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env)
    if out.returncode != 0:  # else every test of the map would read as removed
        raise SystemExit(f"error: the suite does not collect:\n{out.stdout[-2000:]}")
    return {line.strip() for line in out.stdout.splitlines() if "::" in line}


def without_missing(cover: dict, present: set[str] | None = None) -> tuple[dict, list[str]]:
    """The map without the tests renamed or removed since it was collected (pytest would not find
    them: a harness error instead of a verdict), and their ids."""
    present = collected_tests() if present is None else present
    gone = {i for i, test in enumerate(cover["tests"]) if test not in present}
    lines = {
        path: {at: [i for i in tests if i not in gone] for at, tests in by_line.items()}
        for path, by_line in cover["lines"].items()
    }
    return {**cover, "lines": lines}, sorted(cover["tests"][i] for i in gone)


def progress(mutant: Mutant, finished: dict, totals: dict, done: int, total: int, start: float):
    """One line per decided mutant: its outcome; its target's mutants done / total and kills so
    far; every target's mean seconds a mutant and the run's ETA."""
    finished[mutant.target].append(mutant)
    mine = finished[mutant.target]
    kills = sum(m.outcome in ("killed", "timeout") for m in mine)
    mean = (time.time() - start) / done
    eta = (total - done) * mean / 60
    return (
        f"[mutation] {mutant.target}:{mutant.line} {mutant.models} {mutant.outcome} "
        f"{mutant.killed_by} [{mutant.tests}] ({mutant.seconds:.0f} s) | {mutant.target} "
        f"{len(mine)}/{totals[mutant.target]}, {kills} killed | all {done}/{total}, "
        f"{mean:.0f} s a mutant, ETA {eta:.0f} min"
    )


def baseline_tests(
    target: str, mutants: list[Mutant], cover: dict | None, work: Path, opts_tests=()
) -> list:
    """The three fastest fast-tier tests that run any of the mutated lines (curated: TESTS)."""
    if cover is None:
        return curated(target, work, learning=False)
    if not cover:  # --selection given
        return list(opts_tests)
    found = {
        i
        for m in mutants
        for path, at in locations(target, m.line)
        for i in cover["lines"].get(path, {}).get(str(at), [])
        if i >= 0 and not cover["slow"][i]
    }
    return [cover["tests"][i] for i in sorted(found, key=lambda i: cover["seconds"][i])[:3]]


DECIDED = ("killed", "survived", "timeout")  # outcomes a rerun of the command keeps


def row_key(row: dict) -> tuple:
    """A mutant's identity in the results: target, function, line text, its occurrence in the
    function, operator and mutated text (a row saved before these were recorded: "" and 0)."""
    fields = row["target"], row.get("function", ""), row["original"], row.get("occurrence", 0)
    return *fields, row["models"], row["mutated"]


def results_path(out: Path, target: str, kind: str) -> Path:
    return out / f"{target}-{kind}.jsonl"


def read_results(path: Path) -> dict | None:
    """{"population": n, "rows": [...]} of a results file, a later line for the same mutant
    replacing an earlier one; a last line cut short by an interrupted write is dropped."""
    if not path.exists():
        return None
    lines, rows, population = path.read_text().splitlines(), {}, 0
    for i, line in enumerate(lines):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise SystemExit(f"error: {path}:{i + 1} is not a JSON line") from None
        if "population" in entry:
            population = entry["population"]
        else:
            rows[row_key(entry)] = entry
    return {"population": population, "rows": list(rows.values())}


def start_results(path: Path, current: dict, prune: bool = False) -> set:
    """The results file rewritten atomically with the target's mutant count first and every
    decided row it held (with `prune`, only those of mutants the code still has; each dropped row
    printed); returns the keys of the rows that are current (`current`: key -> source hash of the
    target's mutants), which this run skips. It never writes fewer decided rows than it read,
    unless pruning."""
    saved, population = read_results(path) or {"rows": []}, len(current)
    decided = [r for r in saved["rows"] if r["outcome"] in DECIDED]
    kept = [r for r in decided if not prune or row_key(r) in current]
    for r in decided:
        if r not in kept:
            print(
                f"[mutation] pruned {r['target']}: {r.get('function', '?')}: {r['original']!r} "
                f"{r['models']} -> {r['mutated']!r}"
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [json.dumps({"population": population}), *map(json.dumps, kept)]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(f"{line}\n" for line in lines))
    os.replace(tmp, path)
    return {row_key(r) for r in kept if current.get(row_key(r)) == r.get("source_hash")}


def append_result(path: Path, mutant: Mutant) -> None:
    """One line for a decided mutant, appended and synced to disk before the next is tested."""
    row = {k: v for k, v in asdict(mutant).items() if k != "edits"}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a proportion k / n (95% at z = 1.96)."""
    p, d = k / n, 1 + z * z / n
    centre, half = (
        (p + z * z / (2 * n)) / d,
        z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d,
    )
    return centre - half, centre + half


def counts(rows: list[dict]) -> tuple[int, int, int]:
    killed = sum(r["outcome"] in ("killed", "timeout") for r in rows)
    equivalent = sum(r["outcome"] == "survived" and bool(r.get("equivalent")) for r in rows)
    return killed, equivalent, len(rows) - killed - equivalent


def catalogue_cell(saved: dict | None) -> str:
    if saved is None or not saved["rows"]:
        return "not run" + (f" ({saved['stale']} stale)" if saved and saved.get("stale") else "")
    killed, equivalent, _ = counts(saved["rows"])
    left = saved["population"] - len(saved["rows"])  # not yet decided at this code
    return (
        f"{killed}/{len(saved['rows'])} killed"
        + f", {equivalent} equivalent" * (equivalent > 0)
        + f", {left} not yet run" * (left > 0)
    )


def tool_cells(saved: dict | None) -> list[str]:
    """tested / all, killed, equivalent, survived, the score (its 95% interval when sampled)."""
    if saved is None or not saved["rows"]:
        stale = f" ({saved['stale']} stale)" if saved and saved.get("stale") else ""
        return [f"not run{stale}"] + ["-"] * 4
    rows, population = saved["rows"], saved["population"]
    killed, equivalent, survived = counts(rows)
    share = (killed + equivalent) / max(len(rows), 1)
    score = f"{100 * share:.0f}%"
    if len(rows) < population:
        low, high = wilson(killed + equivalent, len(rows))
        score += f" ({100 * low:.0f}-{100 * high:.0f}%, sampled)"
    return [f"{len(rows)}/{population}", str(killed), str(equivalent), str(survived), score]


def killers(rows: list[dict]) -> str:
    """The test files that killed the mutants, most kills first."""
    files: dict[str, int] = {}
    for r in rows:
        if r["outcome"] == "killed" and r["killed_by"].startswith("tests/"):
            name = r["killed_by"].split("::")[0].removeprefix("tests/")
            files[name] = files.get(name, 0) + 1
    ranked = sorted(files.items(), key=lambda kv: -kv[1])
    return ", ".join(f"{name} {n}" for name, n in ranked[:3]) or "-"


def load(out: Path) -> dict:
    """target-kind -> saved results: only the rows current at the code as it stands (`rows`),
    each survivor's reason from mutants.yaml as it stands, and how many rows are stale."""
    fields = {f.name for f in dataclasses.fields(Mutant)}
    results = {}
    for p in sorted(out.glob("*.jsonl")):
        saved = read_results(p)
        rows = [r for r in saved["rows"] if r["target"] in TESTS and is_current(r)]
        for r in rows:
            survivor = Mutant(**{k: v for k, v in r.items() if k in fields})
            r["equivalent"] = equivalent_reason(survivor) if r["outcome"] == "survived" else None
        results[p.stem] = {**saved, "rows": rows, "stale": len(saved["rows"]) - len(rows)}
    return results


def cell(code: str, width: int = 200) -> str:
    """A line of code for a table cell: cut to `width` characters (a removed decorator's mutant
    holds its whole function), its pipes escaped, and `](` spaced so that no link checker reads a
    call like `f[0](x)` as a link."""
    code = code if len(code) <= width else code[: width - 4] + " ..."
    return code.replace("|", "\\|").replace("](", "] (")


REPORT = Path(__file__).with_name("report.md")  # the per-mutant listings the table summarises


def table(out: Path, results: dict | None = None) -> str:
    """Per target: catalogue and tool scores, counting only the results current at the code."""
    results = load(out) if results is None else results
    lines = [
        "| target | catalogue | tool: tested/all | killed | equivalent | survived | score | "
        "killed by (test file: kills) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for target in TARGETS:
        catalogue, tool = results.get(f"{target}-catalogue"), results.get(f"{target}-tool")
        rows = (catalogue or {"rows": []})["rows"] + (tool or {"rows": []})["rows"]
        cells = [catalogue_cell(catalogue), *tool_cells(tool), killers(rows)]
        lines.append(f"| {target} | {' | '.join(cells)} |")
    return "\n".join(lines)


def report(out: Path, results: dict | None = None) -> str:
    """Every current catalogue mutant and the test that kills it, and every current survivor with
    its reason (or none)."""
    results = load(out) if results is None else results
    lines = ["# Mutation results, mutant by mutant", ""]
    lines += ["Written by `python mutation/mutation.py --table_only True` (docs/testing.md).", ""]
    lines += ["Catalogue (each mutant and the test that kills it):", ""]
    lines += ["| target:line | mutated line | models | killed by |", "|---|---|---|---|"]
    for target in TARGETS:
        for r in results.get(f"{target}-catalogue", {"rows": []})["rows"]:
            verdict = r["killed_by"] or r["outcome"]
            if r["outcome"] == "survived":
                verdict = (
                    f"equivalent: {r['equivalent']}" if r.get("equivalent") else "**survived**"
                )
            mutated = cell(r["mutated"])
            lines.append(f"| {target}:{r['line']} | `{mutated}` | {r['models']} | {verdict} |")
    lines += [
        "",
        "Tool survivors (each with the reason it cannot change an output, or unexplained):",
        "",
    ]
    lines += ["| target:line | operator | mutated line | reason |", "|---|---|---|---|"]
    for target in TARGETS:
        for r in results.get(f"{target}-tool", {"rows": []})["rows"]:
            if r["outcome"] != "survived":
                continue
            mutated = cell(r["mutated"])
            note = listed("survivors").get(row_key(r))
            reason = r.get("equivalent") or (
                f"**survived**: {note['note']}"
                if note
                else f"**unexplained** {r['killed_by']} (tests run: {r['tests']})".strip()
            )
            lines.append(f"| {target}:{r['line']} | {r['models']} | `{mutated}` | {reason} |")
    return "\n".join(lines)


TABLE = "<!-- mutation table: begin -->", "<!-- mutation table: end -->"


def commit() -> str:
    """The commit the code stands at (with "+" when the work tree differs from it)."""
    git = ["git", "-C", str(REPO)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(
        [*git, "status", "--porcelain", "--", "algorithms", "unifloral_kit"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    return head.stdout.strip() + ("+" if dirty else "")


def documented_table() -> str:
    """The table docs/testing.md holds between its markers, without its commit line."""
    block = DOCS.read_text().split(TABLE[0])[1].split(TABLE[1])[0].strip("\n")
    kept = [line for line in block.splitlines() if not line.startswith("Results current")]
    return "\n".join(kept).strip("\n")


def write_table(out: Path) -> None:
    """Replace the table between docs/testing.md's markers with the saved results' table (and the
    commit they are current at), write the per-mutant listings to mutation/report.md, and name
    every equivalence entry that names no current mutant."""
    for entry in unmatched_entries(CATALOGUE.read_text()):
        print(
            f"[mutation] mutants.yaml entry names no current mutant: {entry['file']}: "
            f"{entry.get('function', '?')}: {entry['line']}"
        )
    results = load(out)
    stamp = (
        f"Results current at commit {commit()} (and at every later commit that leaves their "
        "functions' sources unchanged); mutant by mutant: "
        "[mutation/report.md](../mutation/report.md)."
    )
    head, rest = DOCS.read_text().split(TABLE[0])
    tail = rest.split(TABLE[1])[1]
    DOCS.write_text(f"{head}{TABLE[0]}\n{stamp}\n\n{table(out, results)}\n{TABLE[1]}{tail}")
    REPORT.write_text(report(out, results) + "\n")


def mutant_fields(row: dict) -> dict:
    """A saved row's Mutant fields."""
    names = {f.name for f in dataclasses.fields(Mutant)}
    return {k: v for k, v in row.items() if k in names}


def chosen_mutants(opts: Options) -> dict[str, tuple[list[Mutant], dict]]:
    """target -> (its mutants to test, the key -> source hash of all it has): the sample, or a
    rerun's."""
    make = catalogue_mutants if opts.kind == "catalogue" else tool_mutants
    chosen = {}
    for target in opts.targets:
        every = make(target)
        mutants = stratified_sample(every, opts.sample, opts.seed) if opts.kind == "tool" else every
        if opts.rerun:  # e.g. the learning tests on what the fast tests left
            saved = read_results(results_path(REPO / opts.rerun, target, opts.kind))
            keep = {
                row_key(r)
                for r in (saved or {"rows": []})["rows"]
                if re.search(opts.rerun_if, f"{r['outcome']} {r['killed_by']}")
                and not (
                    r["outcome"] == "survived"
                    and equivalent_reason(Mutant(**mutant_fields(r)))
                    and not opts.rerun_excused
                )
            }
            mutants = [m for m in every if mutant_key(m) in keep]
        chosen[target] = (mutants, {mutant_key(m): m.source_hash for m in every})
    return chosen


def main(opts: Options) -> None:
    out = REPO / opts.out
    if opts.collect:
        return collect(opts.workers + 1, opts.collect_tests)
    if not opts.table_only:
        for target in opts.targets:
            if target not in TESTS:
                raise SystemExit(f"error: unknown target {target!r}; one of {', '.join(TARGETS)}")
        chosen = chosen_mutants(opts)
        paths, todo = {}, []
        for target, (ms, current) in chosen.items():
            paths[target] = results_path(out, target, opts.kind)
            decided = start_results(paths[target], current, opts.prune)
            if opts.rerun:  # a rerun tests its mutants again; their new lines replace the old
                decided = set()
            left = [m for m in ms if mutant_key(m) not in decided]
            print(f"[mutation] {target}: {len(ms) - len(left)} of {len(ms)} already decided")
            todo += left
        print(f"[mutation] {len(todo)} {opts.kind} mutants to test of {', '.join(opts.targets)}")
        test_mutants(todo, opts, lambda m: append_result(paths[m.target], m))
        for target, (ms, _) in chosen.items():
            saved = read_results(paths[target])
            killed, equivalent, survived = counts([r for r in saved["rows"] if is_current(r)])
            mine = [m for m in todo if m.target == target]
            seconds = sum(m.seconds for m in mine) / max(len(mine), 1)
            print(
                f"[mutation] {target} {opts.kind}: {killed} killed, {equivalent} equivalent, "
                f"{survived} survived of {killed + equivalent + survived} current "
                f"({seconds:.1f} s a mutant)"
            )
    if opts.table or opts.table_only:
        write_table(out)
        print(f"[mutation] table written to {DOCS.relative_to(REPO)}")


if __name__ == "__main__":
    main(tyro.cli(Options, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
