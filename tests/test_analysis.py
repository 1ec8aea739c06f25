"""The evaluation protocol from Python: records as a DataFrame and the bandit on an array (the
released script's `load_results_dataframe` and `bootstrap_bandit_trials`, with its names, defaults
and keys)."""

import csv
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest

import unifloral_kit
from conftest import REPO, load_method
from unifloral_kit import bandit, records
from unifloral_kit.data import DatasetInfo

bc = load_method("bc")


def write(results, algorithm, returns, refs=(0.0, 100.0), **args):
    info = DatasetInfo(
        "ns/env/level-v0",
        gym.spec("InvertedPendulum-v5"),
        np.array([-3.0]),
        np.array([3.0]),
        *refs,
        np.array([10.0]),
    )
    run_args = bc.Args(results_dir=str(results), **args)
    return records.write_record(
        f"{algorithm}.py",
        run_args,
        info,
        np.asarray(returns, float),
        {"actor": {"w": np.zeros(2)}},
        [],
        None,
        1.5,
    )


def test_both_functions_are_importable_from_the_top_level_and_their_modules():
    assert unifloral_kit.bootstrap_bandit_trials is bandit.bootstrap_bandit_trials
    assert unifloral_kit.load_results_dataframe is records.load_results_dataframe
    for f in (bandit.bootstrap_bandit_trials, records.load_results_dataframe):
        assert ">>>" in f.__doc__ or "from unifloral_kit import" in f.__doc__


def test_the_commands_curve_is_the_functions_on_the_groups_score_matrix(tmp_path):
    """Two groups, ragged episode counts: each group's CSV curve equals the function's, exactly, for
    the same seed."""
    rng = np.random.default_rng(0)
    for algorithm, base in (("td3_bc", 60.0), ("bc", 40.0)):
        for k in range(5):
            write(
                tmp_path,
                algorithm,
                base + 5 * k + rng.normal(0, 10, 6 + k),
                seed=k,
                lr=1e-3 * (k + 1),
            )
    bandit.run(
        bandit.BanditArgs(
            results_dir=str(tmp_path),
            repeats=60,
            bootstrap=80,
            max_pulls=30,
            seed=3,
            policies=4,
            plots=False,
        )
    )
    with open(tmp_path / "bandit" / "tuning_curves.csv") as f:
        rows = list(csv.DictReader(f))
    for group in bandit.load_groups(tmp_path):
        out = bandit.bootstrap_bandit_trials(
            group.all_episodes,
            num_subsample=4,
            num_repeats=60,
            max_pulls=30,
            n_bootstraps=80,
            seed=3,
        )
        mine = [r for r in rows if r["algorithm"] == group.algorithm]
        assert [int(r["pulls"]) for r in mine] == list(out["pulls"])
        for key, column in (
            ("estimated_bests_mean", "mean"),
            ("estimated_bests_ci_low", "ci_low"),
            ("estimated_bests_ci_high", "ci_high"),
        ):
            np.testing.assert_array_equal([float(r[column]) for r in mine], out[key])


def test_the_released_defaults_and_keys_and_a_bandit_that_finds_the_best_arm():
    arms = np.array([[10.0] * 50, [90.0] * 50, [50.0, 52.0] * 25, [20.0] * 50])
    out = bandit.bootstrap_bandit_trials(arms, num_subsample=4, num_repeats=200)
    assert set(out) == {
        "pulls",
        "estimated_bests_mean",
        "estimated_bests_ci_low",
        "estimated_bests_ci_high",
    }
    assert len(out["pulls"]) == 200 and out["pulls"][0] == 1  # the released max_pulls
    assert out["estimated_bests_mean"][-1] == 90.0 and out["estimated_bests_mean"][0] < 90.0
    assert (out["estimated_bests_ci_low"] <= out["estimated_bests_mean"]).all()


@pytest.mark.parametrize(
    "returns, kwargs, message",
    [
        (np.zeros(5), {}, "must be 2-D"),
        (np.zeros((2, 3, 4)), {}, "must be 2-D"),
        (np.array([[1.0, np.nan]]), {}, "NaN or inf"),
        (np.ones((3, 4)), {"confidence": 1.5}, r"confidence must be in \(0, 1\)"),
    ],
)
def test_bad_input_is_one_clear_error(returns, kwargs, message):
    with pytest.raises(ValueError, match=message) as e:
        bandit.bootstrap_bandit_trials(
            returns, num_repeats=5, n_bootstraps=5, max_pulls=5, **kwargs
        )
    assert "\n" not in str(e.value)


def test_fewer_policies_than_the_subsample_says_that_all_are_used():
    """The warning names the caller's line, not the library's."""
    with pytest.warns(UserWarning, match="only 3 policies .* uses all of them") as warned:
        bandit.bootstrap_bandit_trials(np.ones((3, 4)), num_repeats=5, n_bootstraps=5, max_pulls=5)
    assert warned[0].filename == __file__


def test_the_dataframe_has_a_row_per_record_and_a_column_per_argument(tmp_path):
    write(tmp_path, "td3_bc", [50.0, 60.0], lr=1e-3, seed=1)
    write(tmp_path, "td3_bc", [70.0, 80.0, 90.0], lr=3e-4, seed=2)
    write(tmp_path, "bc", [1.0, 2.0], refs=(None, None), seed=3)
    (tmp_path / "broken.npz").write_bytes(b"not a record")
    with pytest.warns(UserWarning, match="skipping"):
        df = records.load_results_dataframe(tmp_path)
    assert len(df) == 3 and {
        "algorithm",
        "dataset",
        "group",
        "run_id",
        "lr",
        "batch_size",
        "hidden_dims",
    } <= set(df)
    row = df[df.seed == 2].iloc[0]
    assert (row.algorithm, row.lr, row.num_episodes, row.mean_return, row.mean_score) == (
        "td3_bc",
        3e-4,
        3,
        80.0,
        80.0,
    )
    assert row.dataset == "ns/env/level-v0" and not row.diverged and row.wall_time_s == 1.5
    np.testing.assert_array_equal(row.returns, [70.0, 80.0, 90.0])
    unnormalised = df[df.algorithm == "bc"].iloc[0]
    assert np.isnan(unnormalised.mean_score) and unnormalised.scores is None


def test_the_docs_example_runs_on_a_results_folder(tmp_path, monkeypatch, capsys):
    """docs/protocol.md's Python example: the DataFrame, the best learning rate, the bandit on one
    group's array."""
    text = (REPO / "docs" / "protocol.md").read_text()
    example = next(
        b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "bootstrap_bandit_trials" in b
    )
    results = tmp_path / "results" / "hopper"
    for k, lr in enumerate([1e-3, 3e-4] * 5):
        write(results, "td3_bc", [40.0 + 10 * (lr == 3e-4) + k, 45.0 + k], lr=lr, seed=k)
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        exec(compile(example, "protocol.md", "exec"), {})
    out = capsys.readouterr().out
    assert "best learning rate: 0.0003" in out and re.search(r"score at 10 pulls: \d+\.\d", out), (
        out
    )
