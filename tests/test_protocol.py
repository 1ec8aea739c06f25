"""The evaluation protocol: configs, the sweep runner, UCB tuning-budget curves and their CIs."""

import dataclasses
import inspect
import json
import re
import shutil
from pathlib import Path

import flax
import gymnasium as gym
import numpy as np
import pytest
import yaml

from conftest import REPO, load_method
from helpers import run_as_main
from unifloral_kit import bandit, records
from unifloral_kit.data import DatasetInfo
from unifloral_kit.records import iter_records
from unifloral_kit.sweep import ConfigError, SweepArgs, load_config, parse_method_args, sweep


def curves_for(arm_episodes, policies, max_pulls=50, repeats=400, seed=0):
    counts = np.array([len(e) for e in arm_episodes])
    episodes = np.zeros((len(arm_episodes), counts.max()))
    for i, e in enumerate(arm_episodes):
        episodes[i, : len(e)] = e
    means = np.array([np.mean(e) for e in arm_episodes])
    return bandit.ucb_curves(
        episodes, counts, means, policies, max_pulls, 2.0, repeats, np.random.default_rng(seed)
    )


def test_ucb_finds_the_best_deterministic_arm_once_all_are_pulled_and_stays():
    curve, _, _ = curves_for([[1.0], [2.0], [3.0], [4.0]], policies=4)
    assert (curve[:, 3:] == 4.0).all()
    assert (curve[:, 0] < 4.0).any()  # before every arm is pulled it can be worse


def test_negative_returns_never_report_an_unpulled_arm():
    arms = [[-5.0], [-3.0], [-1.0], [-8.0]]
    curve, pulled, reported = curves_for(arms, policies=4, max_pulls=10)
    for t in range(4):
        for r in range(len(curve)):
            assert reported[r, t] in pulled[r, : t + 1]
    np.testing.assert_array_equal(curve[:, 0], np.array(arms)[pulled[:, 0], 0])
    assert (
        np.diff(curve, axis=1) >= 0
    ).all()  # deterministic arms: the best pulled so far only improves


def test_the_optimistic_bonus_recovers_an_arm_whose_first_pull_was_unlucky():
    """The better arm (mean 0.7) returns 0 on its first pull in 30% of runs, below the steady
    arm's 0.5: without UCB's bonus, or with it subtracted, those runs never pull it again (60-73%
    of runs report it after 300 pulls); with it, every run does."""
    steady, better = [0.5] * 10, [1.0] * 7 + [0.0] * 3
    _, _, reported = curves_for([steady, better], policies=2, max_pulls=300, repeats=400)
    assert (reported[:, -1] == 1).mean() > 0.95


def test_a_policy_with_fewer_episodes_is_pulled_and_averaged_over_its_own():
    """Ragged returns (2 episodes beside 10): the score matrix's zero padding is never pulled and
    never enters a true mean, so once both are pulled the curve is the 2-episode policy's 10."""
    returns = bandit.episode_matrix([np.array([10.0, 10.0]), np.full(10, 8.0)])
    curves, _, _, _ = bandit.tuning_curves(
        returns,
        policies=2,
        max_pulls=20,
        alpha=2.0,
        repeats=50,
        resamples=10,
        confidence=0.95,
        seed=0,
    )
    assert (curves[:, 2:] == 10.0).all()


def test_a_distractor_is_preferred_early_then_the_curve_recovers():
    # distractor: lower mean, higher max
    best, distractor, weak = [1.0] * 10, [0.0, 1.8] * 5, [0.2] * 10
    curve, _, reported = curves_for(
        [best, distractor, weak], policies=3, max_pulls=300, repeats=600
    )
    early, late = (reported[:, 2] == 1).mean(), (reported[:, -1] == 1).mean()
    assert early > late + 0.2, (early, late)
    assert curve[:, 2].mean() < curve[:, -1].mean() and curve[:, -1].mean() > 0.97


def exact_released_curve(det, noisy, alpha=2.0, max_pulls=200):
    """Exact mean and std (over bandit runs) of the released protocol's curve for K=2 arms: one arm
    always returns `det`, the other returns noisy[0] or noisy[1] with probability 1/2 (its saved
    episodes). Dynamic programming over (pulls of the noisy arm, how many of them were high), with
    the released rule: both arms once in random order, then argmax of mean + sqrt(alpha * ln(t + 1)
    / n) after t pulls; report the true mean of the best empirical mean."""
    lo, hi, true_noisy = noisy[0], noisy[1], (noisy[0] + noisy[1]) / 2
    n_c, h_c = np.meshgrid(np.arange(max_pulls + 1), np.arange(max_pulls + 1), indexing="ij")
    prob = np.zeros((max_pulls + 1, max_pulls + 1))
    # first pull: the deterministic arm or the noisy one
    prob[0, 0], prob[1, 0], prob[1, 1] = 0.5, 0.25, 0.25
    mean, second = np.zeros(max_pulls), np.zeros(max_pulls)
    for t in range(1, max_pulls + 1):  # t pulls done
        n_det = t - n_c
        emp = np.where(n_c > 0, (h_c * hi + (n_c - h_c) * lo) / np.maximum(n_c, 1), -np.inf)
        reported = np.where((n_det > 0) & (emp < det), det, true_noisy)
        mean[t - 1], second[t - 1] = (prob * reported).sum(), (prob * reported**2).sum()
        if t == max_pulls:
            break
        if t == 1:  # the second pull takes the arm not yet pulled
            pull_noisy = n_c == 0
        else:

            def bonus(n):
                return np.sqrt(alpha * np.log(t + 1) / np.maximum(n, 1))

            pull_noisy = emp + bonus(n_c) > det + bonus(n_det)
        stay = np.where(pull_noisy, 0.0, prob)
        moved = np.where(pull_noisy, prob, 0.0) / 2
        prob = stay.copy()
        prob[1:, :] += moved[:-1, :]  # a low episode
        prob[1:, 1:] += moved[:-1, :-1]  # a high one
    return mean, np.sqrt(np.maximum(second - mean**2, 0))


def test_curve_matches_the_released_protocol_within_its_interval():
    """Three policies, K=2 subsampled (each pair equally likely): A always 61.3, B always 40.7, C
    20.1 or 90.2 (mean 55.15; no empirical mean of C can tie A or B within 200 pulls). The released
    script's curve, computed exactly by dynamic programming per pair, has a 95% interval of about
    +-1.96 sigma / sqrt(1000) at its 1000 repeats; our curve (20,000 repeats) must lie inside it at
    every pull count from 1 to 200. Rescaling the rewards to [0, 1] by the group's range (the
    previous protocol here) moves it outside."""
    pairs = [exact_released_curve(61.3, (20.1, 90.2)), exact_released_curve(40.7, (20.1, 90.2))]
    # A and B: exact by hand
    pairs.append((np.r_[51.0, np.full(199, 61.3)], np.r_[10.3, np.zeros(199)]))
    mean = np.mean([m for m, _ in pairs], axis=0)
    sigma = np.sqrt(np.mean([s**2 + m**2 for m, s in pairs], axis=0) - mean**2)
    curve, _, _ = curves_for(
        [[61.3, 61.3], [40.7, 40.7], [20.1, 90.2]], policies=2, max_pulls=200, repeats=20_000
    )
    gap = np.abs(curve.mean(0) - mean)
    assert (gap <= 1.96 * sigma / np.sqrt(1000) + 1e-9).all(), (
        np.flatnonzero(gap > 1.96 * sigma / np.sqrt(1000)),
        gap.max(),
    )


def test_bootstrap_ci_contains_the_mean_and_shrinks_with_repeats():
    rng = np.random.default_rng(0)
    widths = []
    for repeats in (50, 5000):
        curves = rng.normal(size=(repeats, 3))
        low, high = bandit.bootstrap_ci(curves, 0.95, 1000, rng)
        assert (low <= curves.mean(0)).all() and (curves.mean(0) <= high).all()
        widths.append((high - low).mean())
    assert widths[1] < widths[0] / 5


def write_record(bc, tmp_path, algorithm, dataset, returns, **settings):
    info = DatasetInfo(
        dataset,
        gym.spec("InvertedPendulum-v5"),
        np.array([-3.0]),
        np.array([3.0]),
        0.0,
        100.0,
        np.array([10]),
    )
    args = bc.Args(results_dir=str(tmp_path), **settings)
    return records.write_record(
        f"{algorithm}.py",
        args,
        info,
        np.asarray(returns, float),
        {"actor": {"w": np.zeros(2)}},
        [],
        None,
        1.0,
    )


def test_a_record_whose_episodes_disagree_with_its_meta_is_refused(tmp_path):
    """Scores present and meta normalised, but one episode fewer than meta says: refused."""
    path = write_record(load_method("bc"), tmp_path, "bc", "ns/env/level-v0", [1.0, 2.0])
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    arrays["meta"] = np.asarray(json.dumps({**meta, "num_episodes": 3}))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="inconsistent"):
        records.load_record(tmp_path / "bad.npz")


def test_a_standalone_record_id_has_the_runners_form(tmp_path):
    """<algorithm>-<date>-<time>-<8 hex characters>, as the runner names its runs: one form for
    every record, whichever wrote it."""
    path = write_record(load_method("bc"), tmp_path, "bc", "ns/env/level-v0", [1.0, 2.0])
    run_id = records.load_record(path).meta["run_id"]
    assert re.fullmatch(r"bc-\d{8}-\d{6}-[0-9a-f]{8}", run_id), run_id
    runner = inspect.getsource(__import__("unifloral_kit.run").run.run)
    assert "uuid.uuid4().hex[:8]" in runner  # the runner's own ids: the same 8 characters


def test_a_skipped_record_is_named_at_the_line_that_reads_the_records(tmp_path):
    """iter_records' warning points at its caller's line (a generator: the loop that reads it),
    not at records.py."""
    (tmp_path / "truncated.npz").write_bytes(b"PK")
    with pytest.warns(UserWarning, match="skipping") as caught:
        line = inspect.currentframe().f_lineno + 1
        found = list(iter_records(tmp_path))
    assert found == []
    assert (caught[0].filename, caught[0].lineno) == (__file__, line)


def test_flax_frozen_parameters_flatten_like_plain_dicts():
    frozen = flax.core.FrozenDict({"actor": {"Dense_0": {"kernel": np.ones((2, 3))}}})
    flat = records.flatten(frozen)
    assert list(flat) == ["actor/Dense_0/kernel"]
    assert records.unflatten(flat)["actor"]["Dense_0"]["kernel"].shape == (2, 3)


def test_grouping_reads_content_and_skips_foreign_or_truncated_files(tmp_path, capsys):
    bc = load_method("bc")
    names = [
        ("td3_bc", "ns/my_env-x/data_set-v0"),
        ("td3-bc_v2", "ns/my_env-x/data_set-v0"),
        ("td3_bc", "D4RL/antmaze/large-diverse-v1"),
    ]
    for algo, ds in names:
        for k in range(3):
            write_record(bc, tmp_path, algo, ds, [10.0 * k, 10.0 * k + 2])
    (tmp_path / "foreign.npz").write_bytes(b"not a zip")
    good = next(tmp_path.glob("td3_bc-*.npz"))
    (tmp_path / "truncated.npz").write_bytes(good.read_bytes()[:200])
    with pytest.warns(UserWarning, match="skipping"):
        groups = bandit.load_groups(tmp_path)
    assert sorted((g.algorithm, g.dataset, len(g.counts)) for g in groups) == sorted(
        (a, d, 3) for a, d in names
    )
    csv_path = bandit.run(
        bandit.BanditArgs(results_dir=str(tmp_path), repeats=50, bootstrap=100, max_pulls=20)
    )
    out = capsys.readouterr().out
    assert "N=1" in out and "N=20" in out and "normalised score" in out
    assert len(csv_path.read_text().splitlines()) == 1 + 3 * 20
    assert (
        len(list(csv_path.parent.glob("tuning-*.png"))) == 2
        and len(list(csv_path.parent.glob("policies-*.png"))) == 3
    )


@pytest.mark.slow
def test_sweep_runs_resumes_groups_and_survives_a_failing_run(sweep_config, tmp_path, capsys):
    """One sweep's records, read by every later step: rerun (nothing to do), another group beside
    it, the bandit over both; then a sweep where some runs fail."""
    path, cfg = sweep_config
    results = tmp_path / "results"
    first = sweep(SweepArgs(config=str(path), runs=3, workers=2, results_dir=str(results)))
    assert first["done"] == 3 and not first["failed"]
    records = list(iter_records(results))
    assert len(records) == 3 and len({r.meta["args"]["seed"] for r in records}) == 3
    assert {r.meta["args"]["normalize_obs"] for r in records} <= {True, False}
    assert {r.meta["group"] for r in records} == {"bc"}  # default group: the config file's stem
    again = sweep(SweepArgs(config=str(path), runs=3, workers=2, results_dir=str(results)))
    assert again == {"done": 0, "skipped": 3, "failed": []}
    # Runs with other fixed arguments never join a group: they need a group of their own.
    with pytest.raises(
        ConfigError, match=r"other fixed arguments \(eval_final_episodes=3 there, 4 here\).*--group"
    ):
        sweep(
            SweepArgs(
                config=str(path), runs=2, results_dir=str(results), set=("eval_final_episodes=4",)
            )
        )
    long = SweepArgs(
        config=str(path),
        runs=2,
        results_dir=str(results),
        set=("eval_final_episodes=4",),
        group="bc-long",
        workers=2,
    )
    beside = sweep(long)
    assert beside["done"] == 2 and not beside["failed"]
    assert len(list(iter_records(results))) == 5
    groups = bandit.load_groups(results)
    assert sorted((g.label, len(g.counts)) for g in groups) == [("bc", 3), ("bc [bc-long]", 2)]
    assert all("seed" in g.varying and "eval_final_episodes" not in g.varying for g in groups)
    csv_path = bandit.run(
        bandit.BanditArgs(
            results_dir=str(results), repeats=20, bootstrap=20, max_pulls=5, plots=False
        )
    )
    out = capsys.readouterr().out
    assert "2 group(s)" in out and "bc [bc-long] on" in out and "arguments that vary:" in out
    assert {line.split(",")[1] for line in csv_path.read_text().splitlines()[1:]} == {
        "bc",
        "bc-long",
    }
    # A run made to fail (num_updates not a multiple of eval_interval) does not stop the others.
    cfg["parameters"]["num_updates"] = {"values": [200, 250]}
    path.write_text(yaml.safe_dump(cfg))
    mixed = sweep(
        SweepArgs(config=str(path), runs=6, workers=2, results_dir=str(tmp_path / "mixed"))
    )
    assert mixed["failed"] and mixed["done"] + len(mixed["failed"]) == 6 and mixed["done"] > 0
    assert all("must be a multiple" in Path(log).read_text() for log in mixed["failed"])
    assert len(list(iter_records(tmp_path / "mixed"))) == mixed["done"]


@pytest.mark.slow
def test_sweep_rejects_bad_configs_before_running(sweep_config, tmp_path):
    path, cfg = sweep_config
    for change, message in [
        ({"learning_rate": {"value": 1e-3}}, "unknown parameter"),
        ({"batch_size": {"value": "big"}}, "batch_size='big' is not of type int, so"),
        ({"seed": {"value": 0}}, "'seed' must be a swept value"),
    ]:
        bad = {**cfg, "parameters": {**cfg["parameters"], **change}}
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError, match=message):
            sweep(SweepArgs(config=str(path), runs=2, results_dir=str(tmp_path / "never")))
        assert not (tmp_path / "never").exists()
    path.write_text(yaml.safe_dump({"method": "random", "parameters": {}}))
    with pytest.raises(ConfigError, match="no 'program'"):
        sweep(SweepArgs(config=str(path), runs=2, results_dir=str(tmp_path / "never")))


CONFIG_PROGRAMS = {"lb_sac": "sac_n"}  # configs of a method file named otherwise


@pytest.mark.parametrize(
    "config", sorted((REPO / "configs" / "algorithms").glob("*.yaml")), ids=lambda p: p.stem
)
def test_every_config_parses_with_its_methods_args(config):
    program, Args, fixed, swept = load_config(str(config), None, ())
    assert program.stem == CONFIG_PROGRAMS.get(config.stem, config.stem) and "seed" in swept
    raw = yaml.safe_load(config.read_text())
    assert raw["method"] == "random" and all(
        set(v) & {"value", "values"} for v in raw["parameters"].values()
    )
    for key, values in swept.items():
        for v in values:
            assert getattr(parse_method_args(Args, {**fixed, key: v}), key) == v


def test_lb_sac_is_sac_n_with_the_published_large_batch_settings():
    program, Args, fixed, swept = load_config(
        str(REPO / "configs" / "algorithms" / "lb_sac.yaml"), None, ()
    )
    args = parse_method_args(Args, fixed)
    assert program.name == "sac_n.py" and set(swept) == {"seed"}
    assert (args.batch_size, args.lr, args.num_critics, args.num_updates) == (
        10_000,
        0.0018,
        10,
        300_000,
    )
    assert args.hidden_dims == (256, 256, 256) and args.num_updates % args.eval_interval == 0


def test_booleans_reach_the_cli_as_wandb_passes_them():
    import tyro

    Args = load_method("td3_bc").Args
    for text, value in [("False", False), ("True", True)]:
        parsed = tyro.cli(
            Args,
            args=[f"--normalize_obs={text}"],
            config=(tyro.conf.FlagConversionOff,),
            use_underscores=True,
        )
        assert parsed.normalize_obs is value
    assert parse_method_args(Args, {"normalize_obs": False}).normalize_obs is False


@pytest.mark.parametrize(
    "command, flags",
    [
        (["-m", "unifloral_kit.bandit"], ["--results_dir", "--max_pulls", "--plots {True,False}"]),
        (["-m", "unifloral_kit.sweep"], ["--results_dir", "--sweep_seed", "--group"]),
        (["benchmarks/throughput.py"], ["--chunk_updates", "--eval_workers"]),
    ],
    ids=["bandit", "sweep", "throughput"],
)
def test_scripts_take_flags_as_the_method_files_do(command, flags, monkeypatch):
    if command[0] != "-m":
        command = [str(REPO / command[0]), *command[1:]]
    code, out, err = run_as_main([*command, "--help"], monkeypatch)
    assert code == 0, err
    for flag in flags:
        assert flag in out, flag
    assert "--results-dir" not in out and "--no-plots" not in out


def test_bandit_cli_takes_boolean_values(tmp_path):
    import subprocess
    import sys

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "unifloral_kit.bandit",
            "--results_dir",
            str(tmp_path),
            "--plots",
            "False",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert out.returncode != 0 and "no result records" in out.stderr, out.stderr


def test_summary_figure_and_table_for_two_methods_on_two_datasets(tmp_path):
    bc = load_method("bc")
    for algorithm, dataset, base in [
        ("td3_bc", "ns/a-v0", 50),
        ("bc", "ns/a-v0", 30),
        ("td3_bc", "ns/b-v0", 10),
        ("bc", "ns/b-v0", 20),
    ]:
        for k in range(3):
            write_record(bc, tmp_path, algorithm, dataset, [base + k, base + k + 1.0])
    bandit.run(
        bandit.BanditArgs(results_dir=str(tmp_path), repeats=50, bootstrap=50, max_pulls=100)
    )
    out = tmp_path / "bandit"
    assert (out / "summary.png").stat().st_size > 10_000
    lines = (out / "summary.md").read_text().splitlines()
    header = [
        c.strip() for c in next(ln for ln in lines if ln.startswith("| method")).split("|")[2:-1]
    ]
    assert header == [f"ns/{d}-v0 @ {p}" for d in "ab" for p in (1, 10, 100)] + [
        f"IQM @ {p}" for p in (1, 10, 100)
    ]
    rows = {
        ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]]
        for ln in lines
        if ln.startswith("| ") and not ln.startswith("| method")
    }
    assert set(rows) == {"bc", "td3_bc"} and all(
        len(r) == 9 and all("[" in c for c in r) for r in rows.values()
    )
    # the better method, bold
    assert all(c.startswith("**") for c in rows["td3_bc"][:3] + rows["bc"][3:6])
    assert not any(c.startswith("**") for c in rows["bc"][:3] + rows["td3_bc"][3:6])


@pytest.mark.slow
def test_sweep_through_submitits_local_executor_and_rerun_submits_nothing(sweep_config, tmp_path):
    path, _ = sweep_config
    results = tmp_path / "cluster"
    first = sweep(SweepArgs(config=str(path), runs=2, results_dir=str(results), executor="local"))
    assert first["done"] == 2 and not first["failed"] and len(first["jobs"]) == 2
    assert len(list(iter_records(results))) == 2
    again = sweep(SweepArgs(config=str(path), runs=2, results_dir=str(results), executor="local"))
    assert again == {"done": 0, "skipped": 2, "failed": [], "jobs": []}


def test_slurm_needs_a_partition(sweep_config, tmp_path):
    path, _ = sweep_config
    with pytest.raises(ConfigError, match="--slurm_partition"):
        sweep(
            SweepArgs(config=str(path), runs=1, results_dir=str(tmp_path / "r"), executor="slurm")
        )


def test_slurm_off_a_cluster_says_what_to_use_instead(sweep_config, tmp_path):
    if shutil.which("srun"):
        pytest.skip("this machine has SLURM")
    path, _ = sweep_config
    with pytest.raises(
        ConfigError, match="srun and sbatch.*--executor subprocess.*--executor local"
    ) as e:
        sweep(
            SweepArgs(
                config=str(path),
                runs=1,
                results_dir=str(tmp_path / "r"),
                executor="slurm",
                slurm_partition="gpu",
            )
        )
    assert "\n" not in str(e.value) and not (tmp_path / "r" / "submitit").exists()


def test_the_bandits_defaults_are_the_protocols():
    """K = 8 policies, B = 1,000 repeats of 200 pulls, UCB's alpha 2, a 95% interval from 1,000
    bootstrap resamples, seed 0; the table's budgets 1, 5, 10, 20, 50 and 100 pulls; the Python
    API the same."""
    args = bandit.BanditArgs()
    assert (args.policies, args.repeats, args.max_pulls, args.ucb_alpha) == (8, 1000, 200, 2.0)
    assert (args.confidence, args.bootstrap, args.seed) == (0.95, 1000, 0)
    assert bandit.TABLE_PULLS == (1, 5, 10, 20, 50, 100)
    api = inspect.signature(bandit.bootstrap_bandit_trials).parameters
    defaults = {k: p.default for k, p in api.items() if p.default is not inspect.Parameter.empty}
    assert defaults == dict(
        num_subsample=8,
        num_repeats=1000,
        max_pulls=200,
        ucb_alpha=2.0,
        n_bootstraps=1000,
        confidence=0.95,
        seed=0,
    )


def test_ucb_pulls_the_arm_of_the_largest_mean_plus_sqrt_alpha_ln_t_plus_1_over_n():
    """Deterministic rewards, every arm once in a random order, then each pull by hand: after t
    pulls the arm maximising mean + sqrt(2 ln(t + 1) / n) (no ties with these rewards)."""
    values = np.array([0.0, 0.9, 1.3])
    _, pulled, _ = curves_for([[v] for v in values], policies=3, max_pulls=40, repeats=5)
    for row in pulled:
        pulls, sums = np.zeros(3), np.zeros(3)
        for t, arm in enumerate(row):
            if t >= 3:
                ucb = sums / pulls + np.sqrt(2.0 * np.log(t + 1) / pulls)
                assert arm == np.argmax(ucb), (t, row)
            pulls[arm] += 1
            sums[arm] += values[arm]
        assert pulls.min() >= 1


def test_a_tie_goes_to_the_tied_arm_with_the_largest_of_that_pulls_uniform_draws():
    """Two arms of one deterministic reward tie whenever their pull counts are equal: the bandit
    then pulls the arm whose uniform draw for that pull is the larger, so a seed gives the same
    pulls. The generator is replayed in the bandit's order: the K policies, the first round's
    order, then each pull's tie-break draws (after the first round) and its episode draw."""
    repeats, k, max_pulls, seed = 50, 2, 12, 3
    _, pulled, _ = curves_for([[1.0], [1.0]], k, max_pulls, repeats, seed)
    rng = np.random.default_rng(seed)
    arms = np.argsort(rng.random((repeats, 2)), axis=1)[:, :k]
    rng.random((repeats, k))
    pulls, ties = np.zeros((repeats, k)), 0
    for t in range(max_pulls):
        draws = rng.random((repeats, k)) if t >= k else None
        for r in range(repeats):
            if draws is not None and pulls[r, 0] == pulls[r, 1]:
                ties += 1
                assert pulled[r, t] == arms[r, np.argmax(draws[r])], (r, t)
            pulls[r, list(arms[r]).index(pulled[r, t])] += 1
        rng.random(repeats)
    assert ties >= repeats  # every repeat ties after the first round


def test_the_interval_is_the_percentile_bootstrap_of_the_mean_at_the_asked_level():
    """The (1 - c) / 2 and (1 + c) / 2 percentiles of the means of repeats resampled with
    replacement, for every pull count; the level must be in (0, 1)."""
    curves = np.random.default_rng(3).normal(size=(50, 4))
    for confidence in (0.5, 0.9):
        low, high = bandit.bootstrap_ci(curves, confidence, 2000, np.random.default_rng(7))
        rng = np.random.default_rng(7)
        weights = rng.multinomial(50, np.full(50, 1 / 50), size=2000)
        means = weights @ curves / 50
        tail = (1 - confidence) / 2
        np.testing.assert_allclose(low, np.quantile(means, tail, axis=0))
        np.testing.assert_allclose(high, np.quantile(means, 1 - tail, axis=0))
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(SystemExit, match="0 < --confidence < 1"):
            bandit.run(bandit.BanditArgs(confidence=bad))


def test_the_printed_table_and_summary_md_hold_the_csvs_numbers(tmp_path, capsys):
    """What the bandit prints and writes beside its CSV: each group's line (nothing varies here:
    'none'), the warning for fewer policies than K, the table at N = 1, 5 and 10, summary.md's
    cells and separator row, the IQM note and the aggregate lines: every number the CSV's at that
    N. No figure is drawn under --plots False."""
    bc = load_method("bc")
    for algorithm, base in (("td3_bc", 50), ("bc", 30)):
        for k in range(3):
            write_record(bc, tmp_path, algorithm, "ns/a-v0", [base + 7 * k, base + 7 * k + 3.0])
    args = bandit.BanditArgs(
        results_dir=str(tmp_path), repeats=30, bootstrap=30, max_pulls=10, plots=False
    )
    csv_path = bandit.run(args)
    out, err = capsys.readouterr()
    assert out.count("arguments that vary: none") == 2
    assert err.count("only 3 policies (< K=8); every bandit run uses all of them") == 2
    assert "\nAcross 1 dataset(s) (ns/a-v0); normalised score" in out
    assert "\nplot: " not in out and not list((tmp_path / "bandit").glob("*.png"))  # --plots False
    csv = {}
    for line in csv_path.read_text().splitlines()[1:]:
        algorithm, _, _, pulls, mean, low, high, _ = line.split(",")
        csv[algorithm, int(pulls)] = tuple(map(float, (mean, low, high)))
    for algorithm in ("bc", "td3_bc"):
        printed = out.split(f"\n{algorithm} on ns/a-v0 (3 policies; normalised score)\n")[1]
        values = printed.splitlines()[1]
        assert values == "  " + "  ".join(
            f"{m:7.1f} [{lo:5.1f},{hi:5.1f}]"
            for m, lo, hi in (csv[algorithm, 1], csv[algorithm, 5], csv[algorithm, 10])
        )
    summary = (tmp_path / "bandit" / "summary.md").read_text()
    assert "IQM: interquartile mean over the shared datasets" in summary.splitlines()[0]
    lines = [line for line in summary.splitlines() if line.startswith("|")]
    columns = lines[0].split("|")[2:-1]
    assert [c.strip() for c in columns][:2] == ["ns/a-v0 @ 1", "ns/a-v0 @ 10"]
    assert lines[1] == "|---" * (len(columns) + 1) + "|"
    for line in lines[2:]:
        algorithm, *cells = (c.strip().strip("*") for c in line.split("|")[1:-1])
        for cell, pulls in zip(cells, (1, 10)):
            m, lo, hi = csv[algorithm, pulls]
            assert cell == f"{m:.1f} [{lo:.1f}, {hi:.1f}]"


def test_a_group_names_the_settings_its_policies_differ_in_and_one_policy_one_pull_runs(
    tmp_path, capsys
):
    """Three policies of one group, two learning rates and one seed: the group's line names lr
    alone. The smallest settings (one policy, one pull, one repeat, one resample) are valid."""
    bc = load_method("bc")
    for k, lr in enumerate((1e-3, 3e-4, 3e-4)):
        write_record(bc, tmp_path, "bc", "ns/a-v0", [10.0 * k, 5.0], lr=lr)
    (group,) = bandit.load_groups(tmp_path)
    assert group.varying == ["lr"]
    args = dict(results_dir=str(tmp_path), plots=False)
    smallest = bandit.BanditArgs(**args, repeats=1, policies=1, max_pulls=1, bootstrap=1)
    csv_path = bandit.run(smallest)
    out = capsys.readouterr().out
    assert "arguments that vary: lr\n" in out and ", 95% bootstrap CI\n" in out
    assert [line.split(",")[3] for line in csv_path.read_text().splitlines()[1:]] == ["1"]
    bandit.run(dataclasses.replace(smallest, confidence=0.995))
    assert ", 99.5% bootstrap CI\n" in capsys.readouterr().out


def test_the_summary_figure_puts_three_panels_a_row_and_hides_the_spare_ones(
    tmp_path, drawn_figures
):
    """Four datasets: a 2 x 3 grid, the datasets in the first four panels (three in the top row),
    the last two panels blank."""
    drawn = drawn_figures
    bc = load_method("bc")
    datasets = [f"ns/{name}-v0" for name in "abcd"]
    for dataset in datasets:
        write_record(bc, tmp_path, "bc", dataset, [1.0, 2.0])
    rows = {
        g.dataset: [(g, np.arange(3.0), np.zeros(3), np.ones(3))]
        for g in bandit.load_groups(tmp_path)
    }
    bandit.plot_summary(rows, tmp_path)
    panels = drawn[-1].axes
    assert [ax.get_subplotspec().get_geometry()[:2] for ax in panels] == [(2, 3)] * 6
    assert [ax.get_title() for ax in panels[:4]] == datasets
    assert [ax.axison for ax in panels] == [True] * 4 + [False] * 2


def test_the_aggregate_lines_print_every_method_budget_and_pair(capsys):
    """print_aggregate: the notes, then per budget one line per method with each metric's estimate
    and interval and one line per ordered pair with P(a > b)."""
    est = {"IQM": (41.0, 30.0, 52.5), "mean": (40.0, 29.0, 51.0)}
    agg = {
        "notes": ["ns/c-v0 left out: only bc has records"],
        "datasets": ["ns/a-v0", "ns/b-v0"],
        "estimates": {1: {"bc": est, "td3_bc": est}, 10: {"bc": est}},
        "improvement": {1: {("td3_bc", "bc"): (0.625, 0.5, 0.75)}, 10: {}},
    }
    bandit.print_aggregate(agg)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "note: ns/c-v0 left out: only bc has records"
    metrics = "IQM 41.0 [30.0, 52.5]; mean 40.0 [29.0, 51.0]"
    assert lines[-4:] == [
        f"  bc @ 1 pulls: {metrics}",
        f"  td3_bc @ 1 pulls: {metrics}",
        "  P(td3_bc > bc) @ 1 pulls: 0.62 [0.50, 0.75]",
        f"  bc @ 10 pulls: {metrics}",
    ]


def band_bounds(collection, x):
    """(lowest, highest) y of a fill_between band's outline at each x."""
    xy = collection.get_paths()[0].vertices
    return (
        np.array([xy[np.isclose(xy[:, 0], v), 1].min() for v in x]),
        np.array([xy[np.isclose(xy[:, 0], v), 1].max() for v in x]),
    )


def test_the_figures_plot_each_curve_its_band_and_each_policys_spread(tmp_path, drawn_figures):
    """The summary figure: in each dataset's panel, each method's mean curve over pulls 1..N and
    its band from low to high; the ranked-policy figure: policies sorted by mean, a band of
    mean +- std, and their mean, min and max (the figures as drawn, read before they are saved)."""
    drawn = drawn_figures
    bc = load_method("bc")
    for algorithm, dataset, episodes in [
        ("bc", "ns/a-v0", [[40.0, 60.0], [10.0, 12.0], [70.0, 90.0]]),
        ("td3_bc", "ns/a-v0", [[20.0, 22.0], [30.0, 50.0], [5.0, 7.0]]),
        ("bc", "ns/b-v0", [[1.0, 3.0], [2.0, 2.0], [8.0, 9.0]]),
    ]:
        for returns in episodes:
            write_record(bc, tmp_path, algorithm, dataset, returns)
    groups = {(g.label, g.dataset): g for g in bandit.load_groups(tmp_path)}
    curves = {key: np.arange(5.0) * (i + 1) for i, key in enumerate(groups)}
    rows = {}
    for key, mean in curves.items():
        rows.setdefault(key[1], []).append((groups[key], mean, mean - 1.0, mean + 2.0))
    bandit.plot_summary(rows, tmp_path)
    panels = drawn[-1].axes
    for ax, dataset in zip(panels, sorted(rows)):
        assert ax.get_title() == dataset and len(ax.lines) == len(rows[dataset])
        for line, band, (_, mean, low, high) in zip(ax.lines, ax.collections, rows[dataset]):
            np.testing.assert_array_equal(line.get_xdata(), np.arange(1, 6))
            np.testing.assert_array_equal(line.get_ydata(), mean)
            lowest, highest = band_bounds(band, np.arange(1, 6))
            np.testing.assert_allclose(lowest, low)
            np.testing.assert_allclose(highest, high)
    group = groups["bc", "ns/a-v0"]
    bandit.plot_ranked_policies(group, tmp_path)
    (ax,) = drawn[-1].axes
    ranked = [np.asarray(e) for e in (group.all_episodes[i] for i in np.argsort(group.true_means))]
    mean, std = np.array([e.mean() for e in ranked]), np.array([e.std() for e in ranked])
    lowest, highest = band_bounds(ax.collections[0], np.arange(3))
    np.testing.assert_allclose(lowest, mean - std)
    np.testing.assert_allclose(highest, mean + std)
    mean_line, minimum, maximum = ax.lines
    np.testing.assert_allclose(mean_line.get_ydata(), mean)
    np.testing.assert_allclose(minimum.get_ydata(), [e.min() for e in ranked])
    np.testing.assert_allclose(maximum.get_ydata(), [e.max() for e in ranked])
