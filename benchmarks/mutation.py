"""Mutation testing of the method files: how many wrong versions of each method the tests reject.

    pip install -e ".[mutation]"
    python benchmarks/mutation.py --kind catalogue                # every file's known mistakes
    python benchmarks/mutation.py --kind tool --methods td3_bc iql --workers 2
    python benchmarks/mutation.py --table_only True                    # rewrite the table from
    saved results

Two kinds of mutant, both of a method file's own code only: its lines outside the shared blocks and
outside the experiment and logging settings of its Args (the plumbing every file repeats).
- catalogue: the mistakes offline RL code has shipped with, written as edits of our own lines in
  benchmarks/mutants.yaml (file, the line's text, its mutated text, what the mistake models).
- tool: cosmic-ray's operators (why cosmic-ray: it mutates any file by path and exposes one mutant
  as a function of the source, so restricting it to a file's own lines and running each mutant
  against that file's tests is ours; mutmut 3 needs an importable package, rewrites every function
  into a trampoline and forks a process that has JAX loaded). One natural replacement per operator
  (+ -> -, * -> /, < -> >, == -> !=, -x -> +x, True <-> False, and <-> or, added
  `not`, a loop that never runs, a removed decorator), not all twelve replacements of each; a
  number becomes number + 1 (cosmic-ray's -1 as well would double the count for little).

Each mutant runs the tests that concern its file (TESTS, fastest first, stopping at the first
failure) in its own copy of the repository, `--workers` at a time. A mutant is killed when a test
fails or errors, or when the tests run past --timeout_s. Survivors are looked up in mutants.yaml's
`equivalent` list (mutants that cannot change any output, with the reason). Results go to
--out/<method>-<kind>.json; the table (docs/testing.md, between its markers) is built from all
saved results.
"""

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import tyro
import yaml

REPO = Path(__file__).resolve().parents[1]
CATALOGUE = Path(__file__).with_name("mutants.yaml")
DOCS = REPO / "docs" / "testing.md"
METHODS = ["bc", "td3_bc", "iql", "rebrac", "sac_n", "edac", "cql", "dt"]
METHODS += ["mopo", "morel", "combo", "unifloral", "dynamics"]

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

# The tests that concern each file, fastest first: pytest node ids, where a class or a parametrised
# test's bare name selects all its cases. A test file missing from the copy (the state before its
# tests were written) is left out.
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
        f"{TERMS}::TestTD3BC",
        f"{FREE}::test_defaults_follow_the_released_code",
        f"{FREE}::test_one_update_is_two_critic_steps_then_one_actor_step[td3_bc]",
        *standalone("td3_bc"),
        f"{METHODS_T}::test_td3_bc_critic_loss_falls",
        f"{METHODS_T}::test_td3_bc_beats_the_dataset",
    ],
    "iql": [
        f"{DEFAULTS}[iql]",
        f"{TERMS}::TestIQL",
        f"{FREE}::test_expectile_loss_matches_hand_values",
        f"{FREE}::test_awr_weights_and_their_clip",
        f"{FREE}::test_iql_cosine_schedule_reaches_zero_for_actor_critics_and_value",
        *standalone("iql"),
        f"{FREE}::test_bc_regularised_methods_beat_the_mixed_dataset[method_iql-overrides0]",
    ],
    "rebrac": [
        f"{DEFAULTS}[rebrac]",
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
        f"{MB}::test_crafted_checkpoints_are_refused_in_one_line_and_discovery_skips_them",
        f"{MB}::test_dynamics_beats_predicting_no_change_on_hopper",
    ],
}


@dataclass
class Options:
    kind: Literal["catalogue", "tool"] = "catalogue"  # which mutants
    methods: tuple[str, ...] = tuple(METHODS)  # method files (algorithms/<name>.py)
    workers: int = 2  # mutants tested at once, each in its own copy of the repository
    timeout_s: float = 900.0  # a mutant whose tests run longer than this counts as killed (timeout)
    learning_tests: bool = True  # False: only the tests before the first learning test of TESTS
    out: str = "results/mutation"  # one JSON file per (method, kind)
    before: str = "results/mutation-before"  # the table's column of scores before the newer tests
    table_only: bool = False  # only rebuild docs/testing.md's table from the saved results
    limit: int | None = None  # at most this many mutants per method (a quick look)
    rerun: str | None = None  # only mutants saved in this results folder whose outcome ...
    rerun_if: str = "^survived"  # ... matches this regex ("killed tests/test_terms": by that file)


@dataclass
class Mutant:
    method: str
    kind: str
    line: int  # 1-based line of the original file
    original: str  # that line, stripped
    mutated: str  # the mutated line(s), stripped
    models: str  # what it models (catalogue) or the operator (tool)
    source: str = field(repr=False, default="")
    outcome: str = ""  # killed, survived, timeout
    killed_by: str = ""
    seconds: float = 0.0
    equivalent: str | None = None  # a survivor's reason from mutants.yaml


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


def catalogue_mutants(method: str) -> list[Mutant]:
    """The catalogue's entries for `method`, each located on exactly one own line of the file."""
    source = (REPO / "algorithms" / f"{method}.py").read_text()
    lines, own, mutants = source.splitlines(), own_lines(source), []
    for entry in yaml.safe_load(CATALOGUE.read_text())["catalogue"]:
        if entry["file"] != method:
            continue
        hits = [i for i, line in enumerate(lines, 1) if entry["find"] in line and i in own]
        if len(hits) != 1:
            raise SystemExit(
                f"error: {method}: {entry['find']!r} is on {len(hits)} own lines, not 1"
            )
        i = hits[0]
        new = lines[i - 1].replace(entry["find"], entry["replace"])
        mutated = "\n".join(lines[: i - 1] + new.split("\n") + lines[i:]) + "\n"
        mutants.append(
            Mutant(
                method, "catalogue", i, lines[i - 1].strip(), new.strip(), entry["models"], mutated
            )
        )
    return mutants


def tool_mutants(method: str) -> list[Mutant]:
    """cosmic-ray's mutants of OPERATORS on the file's own lines."""
    from cosmic_ray.ast import Visitor, get_ast
    from cosmic_ray.mutating import mutate_code
    from cosmic_ray.plugins import get_operator

    source = (REPO / "algorithms" / f"{method}.py").read_text()
    lines, own, mutants = source.splitlines(), own_lines(source), []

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
            mutated = mutate_code(source, operator, occurrence)
            new = mutated.splitlines()
            changed = [b for a, b in zip(lines, new) if a != b] or ["(lines removed)"]
            label = name.removeprefix("core/")
            mutants.append(
                Mutant(
                    method,
                    "tool",
                    line,
                    lines[line - 1].strip(),
                    " / ".join(c.strip() for c in changed),
                    label,
                    mutated,
                )
            )
    return mutants


def equivalent_reason(mutant: Mutant) -> str | None:
    """The reason mutants.yaml gives for a survivor that cannot change any output."""
    for entry in yaml.safe_load(CATALOGUE.read_text()).get("equivalent", []):
        if entry["file"] in (mutant.method, "*") and entry["line"] in mutant.original:
            if entry.get("operator", mutant.models) in mutant.models:
                if entry.get("mutated", mutant.mutated) in mutant.mutated:
                    return entry["reason"]
    return None


def test_selection(method: str, learning: bool, work: Path) -> list[str]:
    tests = [t for t in TESTS[method] if (work / t.split("::")[0]).exists()]
    if not learning:
        tests = [t for t in tests if not re.search(r"beats|reaches|run_end_to_end|sweeps", t)]
    return tests


def make_workdir(root: Path, index: int) -> Path:
    """A copy of the repository a mutant can be written into (tests import from the copy)."""
    work = root / f"worker{index}"
    ignore = shutil.ignore_patterns(
        ".venv", ".git", "results", "wandb", "__pycache__", "*.egg-info"
    )
    shutil.copytree(REPO, work, ignore=ignore)
    return work


def run_tests(work: Path, tests: list[str], timeout_s: float) -> tuple[str, str]:
    """(outcome, first failing test) of pytest on `tests` in the copy `work`."""
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-x",
        "-q",
        "--tb=no",
        "-n",
        "0",
        "-p",
        "no:cacheprovider",
    ]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONDONTWRITEBYTECODE": "1"}
    env["JAX_COMPILATION_CACHE_DIR"] = str(work / ".jax-cache")  # what a mutant leaves unchanged
    try:
        out = subprocess.run(
            cmd + tests, cwd=work, capture_output=True, text=True, timeout=timeout_s, env=env
        )
    except subprocess.TimeoutExpired:
        return "timeout", ""
    if out.returncode == 0:
        return "survived", ""
    failed = re.search(r"^(?:FAILED|ERROR) (\S+)", out.stdout, re.M)
    return "killed", failed.group(1) if failed else f"pytest exit {out.returncode}"


def test_mutants(mutants: list[Mutant], opts: Options) -> None:
    """Run every mutant's tests, `opts.workers` copies of the repository at a time."""
    root = Path(tempfile.mkdtemp(prefix="unifloral-mutation-"))
    free = [make_workdir(root, i) for i in range(opts.workers)]
    lock, done, start = threading.Lock(), [0], time.time()
    files = {m.method: (REPO / "algorithms" / f"{m.method}.py").read_text() for m in mutants}
    baselines = [
        Mutant(method, "none", 0, "", "", "unmutated", source) for method, source in files.items()
    ]

    def one(mutant: Mutant):
        with lock:
            work = free.pop()
        target = work / "algorithms" / f"{mutant.method}.py"
        original, t0 = target.read_text(), time.time()
        target.write_text(mutant.source)
        try:
            tests = test_selection(mutant.method, opts.learning_tests, work)
            mutant.outcome, mutant.killed_by = run_tests(work, tests, opts.timeout_s)
        finally:
            target.write_text(original)
            mutant.seconds = round(time.time() - t0, 1)
            with lock:
                free.append(work)
                if mutant.kind != "none":
                    done[0] += 1
                    rate = done[0] / (time.time() - start)
                    eta = (len(mutants) - done[0]) / rate / 60
                    print(
                        f"[mutation] {done[0]}/{len(mutants)} {mutant.method}:{mutant.line} "
                        f"{mutant.outcome} {mutant.killed_by} ({mutant.seconds:.0f} s) | ETA "
                        f"{eta:.0f} min",
                        flush=True,
                    )

    with ThreadPoolExecutor(opts.workers) as pool:
        list(pool.map(one, baselines))  # an unmutated file must pass its tests
        for b in baselines:
            if b.outcome != "survived":
                raise SystemExit(
                    f"error: {b.method}'s tests fail without a mutant ({b.outcome}: {b.killed_by})"
                )
        print(f"[mutation] every file passes its tests unmutated ({time.time() - start:.0f} s)")
        start = time.time()
        list(pool.map(one, mutants))
    shutil.rmtree(root, ignore_errors=True)


def save(mutants: list[Mutant], path: Path, merge: bool) -> list[dict]:
    """Write the mutants' results; with `merge` (a rerun), they replace the same mutants' rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [{k: v for k, v in asdict(m).items() if k != "source"} for m in mutants]
    key = lambda r: (r["line"], r["mutated"])  # noqa: E731
    new = {key(r): r for r in rows}
    old = json.loads(path.read_text()) if merge and path.exists() else []
    merged = [new.pop(key(r), r) for r in old] + list(new.values())
    path.write_text(json.dumps(merged, indent=1))
    return merged


def score_line(rows: list[dict]) -> str:
    killed = sum(r["outcome"] in ("killed", "timeout") for r in rows)
    equivalent = sum(r["outcome"] == "survived" and bool(r.get("equivalent")) for r in rows)
    share = 100 * (killed + equivalent) / max(len(rows), 1)
    return f"{killed}/{len(rows)} killed, {equivalent} equivalent ({share:.0f}%)"


def reasons(rows: list[dict]) -> list[dict]:
    """Each survivor's reason from mutants.yaml as it stands (a reason added after a run counts)."""
    fields = {f.name for f in dataclasses.fields(Mutant)}
    for r in rows:
        survivor = Mutant(**{k: v for k, v in r.items() if k in fields})
        r["equivalent"] = equivalent_reason(survivor) if r["outcome"] == "survived" else None
    return rows


def table(out: Path, before: Path) -> str:
    """Per method: catalogue and tool scores; then every catalogue entry and every survivor."""
    results = {p.stem: reasons(json.loads(p.read_text())) for p in sorted(out.glob("*.json"))}
    earlier = {p.stem: reasons(json.loads(p.read_text())) for p in sorted(before.glob("*.json"))}
    lines = [
        "| file | catalogue, before | catalogue | tool |",
        "|---|---|---|---|",
    ]
    for method in METHODS:
        cells = [
            score_line(r[f"{method}-{k}"]) if f"{method}-{k}" in r else "not run"
            for r, k in ((earlier, "catalogue"), (results, "catalogue"), (results, "tool"))
        ]
        lines.append(f"| {method} | {' | '.join(cells)} |")
    lines += ["", "Catalogue (each mutant and the test that kills it):", ""]
    lines += ["| file:line | mutated line | models | killed by |", "|---|---|---|---|"]
    for method in METHODS:
        for r in results.get(f"{method}-catalogue", []):
            verdict = r["killed_by"] or r["outcome"]
            if r["outcome"] == "survived":
                verdict = (
                    f"equivalent: {r['equivalent']}" if r.get("equivalent") else "**survived**"
                )
            mutated = r["mutated"].replace("|", "\\|")
            lines.append(f"| {method}:{r['line']} | `{mutated}` | {r['models']} | {verdict} |")
    survivors = [
        (method, r)
        for method in METHODS
        for r in results.get(f"{method}-tool", [])
        if r["outcome"] == "survived"
    ]
    lines += [
        "",
        "Tool survivors (each with the reason it cannot change an output, or unexplained):",
        "",
    ]
    lines += ["| file:line | operator | mutated line | reason |", "|---|---|---|---|"]
    for method, r in survivors:
        mutated = r["mutated"].replace("|", "\\|")
        reason = r.get("equivalent") or "**unexplained**"
        lines.append(f"| {method}:{r['line']} | {r['models']} | `{mutated}` | {reason} |")
    return "\n".join(lines)


def write_table(out: Path, before: Path) -> None:
    """Replace the table between docs/testing.md's markers with the saved results' table."""
    begin, end = "<!-- mutation table: begin -->", "<!-- mutation table: end -->"
    text = DOCS.read_text()
    head, rest = text.split(begin)
    DOCS.write_text(f"{head}{begin}\n{table(out, before)}\n{end}{rest.split(end)[1]}")


def main(opts: Options) -> None:
    out = REPO / opts.out
    if not opts.table_only:
        for method in opts.methods:
            if method not in TESTS:
                raise SystemExit(f"error: unknown method {method!r}; one of {', '.join(METHODS)}")
        make = catalogue_mutants if opts.kind == "catalogue" else tool_mutants
        mutants = [m for method in opts.methods for m in make(method)[: opts.limit]]
        if opts.rerun:  # e.g. the learning tests on what the fast tests left
            rows = [
                r
                for p in (REPO / opts.rerun).glob(f"*-{opts.kind}.json")
                for r in json.loads(p.read_text())
            ]
            keep = {
                (r["method"], r["line"], r["mutated"])
                for r in rows
                if re.search(opts.rerun_if, f"{r['outcome']} {r['killed_by']}")
            }
            mutants = [m for m in mutants if (m.method, m.line, m.mutated) in keep]
        print(f"[mutation] {len(mutants)} {opts.kind} mutants of {', '.join(opts.methods)}")
        test_mutants(mutants, opts)
        for m in mutants:
            m.equivalent = equivalent_reason(m) if m.outcome == "survived" else None
        for method in opts.methods:
            path = out / f"{method}-{opts.kind}.json"
            rows = save([m for m in mutants if m.method == method], path, merge=bool(opts.rerun))
            print(f"[mutation] {method} {opts.kind}: {score_line(rows)}")
    write_table(out, REPO / opts.before)
    print(f"[mutation] table written to {DOCS.relative_to(REPO)}")


if __name__ == "__main__":
    main(tyro.cli(Options, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
