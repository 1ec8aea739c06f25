"""Aggregates across datasets at each tuning budget (rliable): IQM, optimality gap, profiles,
probability of improvement, and which datasets enter them."""

import pytest
import csv

import gymnasium as gym
import numpy as np
from rliable import library as rly
from rliable import metrics

from conftest import load_method
from unifloral_kit import aggregate, bandit, records
from unifloral_kit.data import DatasetInfo
from test_protocol import band_bounds, curves_for


def test_iqm_and_optimality_gap_equal_hand_computed_values_and_intervals_are_rliables():
    # 4 repeats x 2 datasets: the middle half of the 8 scores is 30, 40, 50, 60.
    matrix = np.array([[10.0, 50.0], [20.0, 60.0], [30.0, 70.0], [40.0, 80.0]])
    first = aggregate.interval_estimates({"m": matrix}, reps=300, confidence=0.95, seed=3)["m"]
    assert first["IQM"][0] == 45.0 and first["mean"][0] == 45.0 and first["median"][0] == 45.0
    # every score is below the expert's 100
    assert first["optimality gap"][0] == np.mean(100 - matrix)
    assert (
        first == aggregate.interval_estimates({"m": matrix}, reps=300, confidence=0.95, seed=3)["m"]
    )
    np.random.seed(3)  # rliable resamples with NumPy's global generator
    _, theirs = rly.get_interval_estimates(
        {"m": matrix}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=300
    )
    # rliable's stratified bootstrap, same seed: same interval
    assert first["IQM"][1:] == tuple(theirs["m"][:, 0])
    assert first["IQM"][1] < 45.0 < first["IQM"][2]


def synthetic_curves(offsets: dict, datasets=("a", "b", "c"), repeats=200, max_pulls=100, seed=0):
    """(method, dataset) -> (repeats, max_pulls) curve of scores around 50 + offset, noisy across
    repeats."""
    rng = np.random.default_rng(seed)
    return {
        (m, d): 50 + off + rng.normal(0, 5, (repeats, max_pulls))
        for m, off in offsets.items()
        for d in datasets
    }


@pytest.mark.slow
def test_a_method_better_everywhere_beats_the_other_with_probability_near_one_at_every_budget(
    tmp_path,
):
    curves = synthetic_curves({"good": 30.0, "bad": 0.0})
    result = aggregate.aggregate(
        curves, {k: True for k in curves}, [1, 10, 100], tmp_path, reps=200, plots=False
    )
    for p in (1, 10, 100):
        assert result["improvement"][p]["good", "bad"][0] > 0.99
        assert result["improvement"][p]["bad", "good"][0] < 0.01


def test_identical_methods_improve_on_each_other_with_probability_one_half(tmp_path):
    curves = synthetic_curves({"x": 0.0})
    curves |= {("y", d): c.copy() for (_, d), c in curves.items()}
    result = aggregate.aggregate(
        curves, {k: True for k in curves}, [1, 100], tmp_path, reps=200, plots=False
    )
    for p in (1, 100):
        estimate, low, high = result["improvement"][p]["x", "y"]
        assert estimate == 0.5 and low < 0.5 < high


def test_the_budget_axis_means_what_it_says(tmp_path):
    """A distractor (mean 90, best single episode 180) beats the best policy (100 every episode)
    early; only many pulls tell them apart, so the IQM over three datasets is higher after 100 pulls
    than after 1."""
    curves = {}
    for i, d in enumerate("abc"):
        arms = [[100.0] * 10, [0.0, 180.0] * 5, [20.0 + i] * 10, [10.0] * 10]
        curves["ucb", d], _, _ = curves_for(arms, policies=4, max_pulls=100, repeats=300, seed=i)
    result = aggregate.aggregate(
        curves, {k: True for k in curves}, [1, 100], tmp_path, reps=200, plots=False
    )
    at_1, at_100 = result["estimates"][1]["ucb"]["IQM"], result["estimates"][100]["ucb"]["IQM"]
    assert at_100[0] > at_1[0] + 10 and at_100[1] > at_1[2], (at_1, at_100)


def write_record(bc, results, algorithm, dataset, returns, refs):
    info = DatasetInfo(
        dataset,
        gym.spec("InvertedPendulum-v5"),
        np.array([-3.0]),
        np.array([3.0]),
        *refs,
        np.array([10.0]),
    )
    records.write_record(
        f"{algorithm}.py",
        bc.Args(results_dir=str(results)),
        info,
        np.asarray(returns, float),
        {"actor": {"w": np.zeros(2)}},
        [],
        None,
        1.0,
    )


def test_records_of_two_methods_on_three_datasets_one_unnormalised(tmp_path, capsys):
    bc = load_method("bc")
    for algorithm, base in [("td3_bc", 60.0), ("bc", 40.0)]:
        for dataset, refs in [
            ("ns/a-v0", (0.0, 100.0)),
            ("ns/b-v0", (0.0, 100.0)),
            ("ns/raw-v0", (None, None)),
        ]:
            for k in range(4):
                write_record(
                    bc, tmp_path, algorithm, dataset, [base + k, base + 2 * k, base - k], refs
                )
    bandit.run(bandit.BanditArgs(results_dir=str(tmp_path), repeats=40, bootstrap=50, max_pulls=20))
    out_dir, printed = tmp_path / "bandit", capsys.readouterr().out
    assert "ns/raw-v0: left out of the aggregate (no reference scores" in printed
    for name in (
        "aggregate.csv",
        "aggregate.png",
        "improvement.csv",
        "improvement.png",
        "profiles-1.png",
        "profiles-10.png",
    ):
        assert (out_dir / name).stat().st_size > 0, name
    assert not (out_dir / "profiles-100.png").exists()  # beyond --max_pulls
    rows = list(csv.DictReader(open(out_dir / "aggregate.csv")))
    assert {r["datasets"] for r in rows} == {"ns/a-v0;ns/b-v0"}
    assert {(r["method"], r["pulls"]) for r in rows} == {
        (m, p) for m in ("bc", "td3_bc") for p in ("1", "10")
    }
    assert {r["metric"] for r in rows} == {"IQM", "median", "mean", "optimality gap"}
    better = [
        r for r in csv.DictReader(open(out_dir / "improvement.csv")) if r["method"] == "td3_bc"
    ]
    assert len(better) == 2 and all(float(r["probability"]) > 0.99 for r in better)
    summary = (out_dir / "summary.md").read_text()
    assert "| IQM @ 1 | IQM @ 10 |" in summary


def test_methods_are_compared_only_on_the_datasets_they_share():
    normalised = {
        ("a", "d1"): True,
        ("a", "d2"): True,
        ("b", "d1"): True,
        ("b", "d3"): True,
        ("a", "d4"): False,
        ("b", "d4"): True,
    }
    kept, notes = aggregate.shared_datasets(normalised)
    assert kept == ["d1"]
    assert notes == [
        "d2: left out of the aggregate (no records of b)",
        "d3: left out of the aggregate (no records of a)",
        "d4: left out of the aggregate (no reference scores for a: raw returns)",
    ]


def test_the_figures_show_each_estimate_its_interval_and_the_profiles_grid(tmp_path, drawn_figures):
    """aggregate.png: in each metric's panel, one marker row per budget at its offset inside each
    method's row, bars from the interval's low to high, '1 pull' / '10 pulls' in the legend, method
    names on the first panel only; profiles-<N>.png: the profiles over 81 thresholds from
    min(0, lowest score) to max(100, highest score), each band rliable's with at most 200
    bootstrap repetitions; improvement.png: the 0.5 line and [0, 1]. Budgets of 1 and 2 pulls: the
    plural starts at 2."""
    import inspect

    drawn = drawn_figures
    assert aggregate.DEFAULT_PULLS == (1, 10, 100)
    defaults = inspect.signature(aggregate.aggregate).parameters
    assert [defaults[k].default for k in ("reps", "confidence", "seed", "plots")] == [
        1000,
        0.95,
        0,
        True,
    ]
    curves = synthetic_curves({"good": 30.0, "bad": 0.0}, repeats=20, max_pulls=3)
    pulls = [1, 2]
    result = aggregate.aggregate(curves, {k: True for k in curves}, pulls, tmp_path, reps=201)
    intervals, *profiles, improvement = drawn
    methods = sorted(result["estimates"][1])
    names = list(aggregate.metric_functions())
    for ax, name in zip(intervals.axes, names):
        assert ax.get_title() == name + (" (lower is better)" if name == "optimality gap" else "")
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert labels == (methods if ax is intervals.axes[0] else [""] * len(methods))
        for j, (bars, p) in enumerate(zip(ax.containers, pulls)):
            est = np.array([result["estimates"][p][m][name] for m in methods])
            marker, _, (segments,) = bars.lines
            np.testing.assert_allclose(marker.get_xdata(), est[:, 0])
            np.testing.assert_allclose(marker.get_ydata(), np.arange(2) + (j - 0.5) * 0.4)
            ends = np.array([[a[0], b[0]] for a, b in segments.get_segments()])
            np.testing.assert_allclose(ends[:, 0], np.minimum(est[:, 1], est[:, 0]))
            np.testing.assert_allclose(ends[:, 1], np.maximum(est[:, 2], est[:, 0]))
    legend = intervals.axes[-1].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["1 pull", "2 pulls"]
    for fig, p in zip(profiles, pulls):
        (ax,) = fig.axes
        assert ax.get_title() == f"performance profiles after {p} pull{'s' * (p > 1)}"
        scores = np.concatenate([c[:, p - 1] for c in curves.values()])  # all within (0, 100)
        taus = np.linspace(min(0.0, scores.min()), max(100.0, scores.max()), 81)
        curves_drawn = [line for line in ax.lines if len(line.get_xdata()) > 2]
        assert len(curves_drawn) == 2
        for line in curves_drawn:
            np.testing.assert_allclose(line.get_xdata(), taus)
        matrices = aggregate.score_matrices(curves, result["datasets"], p)
        with aggregate.seeded_bootstrap(0):
            _, cis = rly.create_performance_profile(matrices, taus, reps=200)
        for band, method in zip(ax.collections, sorted(matrices)):
            lowest, highest = band_bounds(band, taus)
            np.testing.assert_allclose(lowest, cis[method][0], atol=1e-12)
            np.testing.assert_allclose(highest, cis[method][1], atol=1e-12)
    (ax,) = improvement.axes
    assert ax.get_xlim() == (0.0, 1.0)
    assert any(np.allclose(line.get_xdata(), 0.5) for line in ax.lines)


def test_no_shared_dataset_or_no_budget_writes_nothing_and_says_which(tmp_path):
    curves = synthetic_curves({"good": 30.0, "bad": 0.0}, repeats=4, max_pulls=3)
    every = {k: True for k in curves}
    # good's scores normalised on a only, bad's on b and c only: no dataset both have
    none_shared = {(m, d): (m == "good") == (d == "a") for m, d in curves}
    for normalised, pulls, note in [
        (every, [], "no budget within --max_pulls: no aggregate written"),
        (none_shared, [1], "no dataset is shared by every method with normalised scores"),
    ]:
        result = aggregate.aggregate(curves, normalised, pulls, tmp_path, reps=10)
        assert result["estimates"] == {} and result["paths"] == []
        assert any(n.startswith(note) for n in result["notes"]), result["notes"]
    assert list(tmp_path.iterdir()) == []
