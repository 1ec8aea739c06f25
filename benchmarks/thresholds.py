"""The learning tests' margins, measured: every learning test over several seeds of the correct
method.

    python benchmarks/thresholds.py                      # seeds 0-4, every learning test
    python benchmarks/thresholds.py --tests
    tests/test_model_free.py::test_ensemble_methods_beat_the_random_dataset

A learning test asserts that a run's mean return beats a baseline (the dataset's mean return, or
90% of the expert's) by more than a margin, `min_gain`. A margin is only as strong as its distance
from what a broken method reaches, so it is set from what the correct method reaches: 70% of the
smallest gain over the baseline among the seeds. This runs each learning test once per seed
(`pytest --learning_seed N`, the tests in parallel) and prints, per test, each seed's gain, the
smallest, the margin it suggests and the margin the test uses.
"""

import statistics
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import tyro

REPO = Path(__file__).resolve().parents[1]
LEARNING_TESTS = (
    "tests/test_methods.py::test_bc_reaches_90_percent_of_the_expert",
    "tests/test_methods.py::test_td3_bc_beats_the_dataset",
    "tests/test_model_free.py::test_bc_regularised_methods_beat_the_mixed_dataset",
    "tests/test_model_free.py::test_ensemble_methods_beat_the_random_dataset",
    "tests/test_dt.py::test_dt_reaches_90_percent_of_the_expert",
    "tests/test_model_based.py::test_mopo_beats_the_random_dataset",
    "tests/test_unifloral.py::test_td3_awr_beats_the_random_dataset",
    "tests/test_unifloral.py::test_mobrac_sweeps_on_the_world_model_and_beats_the_random_dataset",
)


@dataclass
class Options:
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)  # one pytest run of every test per seed
    tests: tuple[str, ...] = (
        LEARNING_TESTS  # pytest node ids of learning tests (their `learned` fixture)
    )
    share: float = 0.7  # the suggested margin: this share of the smallest gain


def run_seed(seed: int, tests: tuple[str, ...]) -> dict[str, dict]:
    """{test id: its recorded figures and outcome} of one pytest run at `seed`."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "--tb=line", f"--learning_seed={seed}"]
        subprocess.run(cmd + [f"--junitxml={report}", *tests], cwd=REPO)
        figures = {}
        for case in ET.parse(report).iter("testcase"):
            props = {p.get("name"): float(p.get("value")) for p in case.iter("property")}
            failed = case.find("failure") is not None or case.find("error") is not None
            figures[f"{case.get('classname')}::{case.get('name')}"] = {**props, "failed": failed}
        return figures


def main(opts: Options) -> None:
    per_test = defaultdict(dict)
    for seed in opts.seeds:
        for test, figures in run_seed(seed, opts.tests).items():
            per_test[test][seed] = figures
    print(
        f"\n| test | gain per seed ({', '.join(map(str, opts.seeds))}; - : no figure) | smallest | "
        f"{opts.share:.0%} of it | margin used |"
    )
    print("|---|---|---|---|---|")
    for test, seeds in sorted(per_test.items()):
        seeds = {s: f for s, f in seeds.items() if "achieved" in f}  # a run that errored has none
        gains = [f["achieved"] - f["baseline"] for f in seeds.values()]
        if not gains:
            print(f"| {test} | no figures recorded | | | |")
            continue
        used = statistics.median(f["min_gain"] for f in seeds.values())
        cells = ", ".join(
            f"{g:.1f}" + ("!" if f["failed"] else "") for g, f in zip(gains, seeds.values())
        )
        print(
            f"| {test.split('.')[-1]} | {cells} | {min(gains):.1f} | "
            f"{opts.share * min(gains):.1f} | {used:.1f} |"
        )
    print("(! marks a seed whose test failed at the margin used)")


if __name__ == "__main__":
    main(tyro.cli(Options, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
