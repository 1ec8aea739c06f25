"""BC and TD3-BC: learning, evaluation, result records, CLI and the shared-block contract."""

import dataclasses
import re
import subprocess
import sys
import time

import gymnasium as gym
import jax
import numpy as np
import pytest

from conftest import (
    ESTIMATOR_FLAG_LINES,
    RELEASED_DIFF,
    REPO,
    diff_size,
    episode_mean_return,
    load_method,
)
from helpers import EVAL, Clock, run_as_main
from unifloral_kit import data as kit_data
from unifloral_kit import run as runner
from unifloral_kit.records import load_record
from unifloral_kit.shared_blocks import extract_blocks, method_files

bc, td3_bc = load_method("bc"), load_method("td3_bc")
FAST = dict(**EVAL, batch_size=64)


def test_bc_reaches_90_percent_of_the_expert(pendulum_expert, tmp_path, learned):
    seed, check = learned
    args = bc.Args(
        seed=seed,
        dataset=pendulum_expert,
        num_updates=2000,
        results_dir=str(tmp_path),
        hidden_dims=(64, 64),
        **FAST,
    )
    rec = load_record(bc.main(args))
    expert = episode_mean_return(pendulum_expert)  # five seeds all reach it exactly (200)
    check(rec.returns.mean(), expert, -0.1 * expert)


def test_td3_bc_beats_the_dataset(pendulum_mixed, tmp_path, learned):
    seed, check = learned
    args = td3_bc.Args(
        seed=seed,
        dataset=pendulum_mixed,
        num_updates=3000,
        results_dir=str(tmp_path),
        hidden_dims=(64, 64),
        **FAST,
    )
    rec = load_record(td3_bc.main(args))
    # Five seeds all reach the expert's 200 (a gain of 106): the margin is 70% of that.
    check(rec.returns.mean(), episode_mean_return(pendulum_mixed), 74)


def test_td3_bc_critic_loss_falls(pendulum_mixed):
    """Per-update losses from the method's own compiled step: the first updates vs the last ones. A
    short horizon (gamma 0.5) lets the bootstrapped target settle within the budget; at 0.99 the
    values are still growing."""
    data, _ = td3_bc.load_dataset(pendulum_mixed)
    args = td3_bc.Args(hidden_dims=(64, 64), batch_size=64, gamma=0.5)
    state = td3_bc.create_state(
        args, data.obs.shape[1], data.action.shape[1], jax.random.PRNGKey(0)
    )
    step = td3_bc.make_train_step(args, jax.device_put(data))
    _, metrics = jax.jit(lambda s, k: jax.lax.scan(step, s, jax.random.split(k, 2000)))(
        state, jax.random.PRNGKey(1)
    )
    losses = np.asarray(metrics["critic_loss"])
    assert losses[-200:].mean() < 0.5 * losses[:20].mean(), (
        losses[:20].mean(),
        losses[-200:].mean(),
    )


def untrained_policy(pendulum_random):
    data, info = bc.load_dataset(pendulum_random)
    args = bc.Args(hidden_dims=(16,))
    state = bc.create_state(args, data.obs.shape[1], data.action.shape[1], jax.random.PRNGKey(3))
    policy = {
        "actor": state.actor.params,
        "obs_mean": np.zeros(4, np.float32),
        "obs_std": np.ones(4, np.float32),
    }
    return bc.make_act(args, 1), policy, info


def test_evaluation_counts_exact_episodes_and_is_seeded(pendulum_random):
    act, policy, info = untrained_policy(pendulum_random)
    params = policy["actor"]
    returns = bc.evaluate(act, policy, info, 7, 3, seed=11)
    assert len(returns) == 7
    np.testing.assert_array_equal(returns, bc.evaluate(act, policy, info, 7, 3, seed=11))
    assert not np.array_equal(returns, bc.evaluate(act, policy, info, 7, 3, seed=12))
    # Worker 0 runs episodes 0..2 (quota 3 of 7): the same as a lone env reset once with the seed.
    env = gym.make(info.env_spec)
    manual = []
    for i in range(3):
        obs, _ = env.reset(seed=11 if i == 0 else None)
        done, total = False, 0.0
        while not done:
            a = np.asarray(act(params, obs[None].astype(np.float32), None))[0] * 3.0
            obs, r, term, trunc, _ = env.step(a)
            total, done = total + r, term or trunc
        manual.append(total)
    np.testing.assert_allclose(returns[:3], manual)


def test_record_round_trip_reproduces_the_evaluation(pendulum_expert, tmp_path):
    args = bc.Args(
        dataset=pendulum_expert,
        num_updates=200,
        eval_interval=100,
        eval_episodes=2,
        eval_workers=4,
        eval_final_episodes=9,
        batch_size=32,
        hidden_dims=(32,),
        results_dir=str(tmp_path),
        seed=5,
    )
    t0 = time.time()
    rec = load_record(bc.main(args))
    assert 0 < rec.meta["wall_time_s"] <= time.time() - t0  # the run's own seconds
    assert rec.meta["algorithm"] == "bc" and rec.meta["dataset"] == pendulum_expert
    assert rec.meta["args"] == dataclasses.asdict(args) | {"hidden_dims": [32]}
    assert rec.meta["normalised"] and len(rec.returns) == len(rec.scores) == 9
    np.testing.assert_allclose(rec.scores, 100 * (rec.returns - 5.0) / 195.0)
    _, info = bc.load_dataset(pendulum_expert)
    p = rec.params
    again = bc.evaluate(bc.make_act(args, 1), p, info, 9, 4, bc.evaluation_seed(5))
    np.testing.assert_array_equal(again, rec.returns)
    # A second run never overwrites the first, and no temporary file is left behind.
    second = bc.main(args)
    assert len(list(tmp_path.glob("*.npz"))) == 2 and second != rec.path
    # same seed, same training and scores
    np.testing.assert_array_equal(load_record(second).returns, rec.returns)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def chunked_bc(dataset: str, results_dir, num_updates: int):
    """A tiny BC run in chunks of 100 updates, one evaluation episode each: the loops' tests."""
    return bc.Args(
        dataset=dataset,
        num_updates=num_updates,
        eval_interval=100,
        eval_episodes=1,
        eval_workers=1,
        eval_final_episodes=1,
        batch_size=8,
        hidden_dims=(8,),
        results_dir=str(results_dir),
    )


def test_the_progress_line_prints_the_training_rate_and_the_eta(
    pendulum_expert, tmp_path, monkeypatch, capsys
):
    """Each chunk reads the clock before and after its updates and once for its line: with a clock
    that advances 10 s a reading, chunk k of 10 has trained 10k s (100 updates a chunk: 10/s) at
    30k s since the start, so the ETA is 30k (1000 / 100k - 1) / 60 minutes; the record's wall time
    is the 31st reading after the start's."""
    monkeypatch.setattr(bc, "time", Clock(1000.0, 10.0))
    args = chunked_bc(pendulum_expert, tmp_path, 1000)
    rec = load_record(bc.main(args))
    lines = capsys.readouterr().out.splitlines()
    progress = [line.split(" | ")[0] for line in lines if " updates, " in line]
    assert progress == [
        f"[bc] {100 * k}/1000 updates, 10/s, ETA {30 * k * (10 / k - 1) / 60:.1f} min"
        for k in range(1, 11)
    ]
    assert rec.meta["wall_time_s"] == 310.0


def test_the_runners_progress_lines_print_each_policys_rate_and_eta(
    pendulum_expert, tmp_path, monkeypatch, capsys
):
    """The runner reads the clock at the start twice (its start, its last checkpoint), then in each
    chunk before and after the updates, once for each policy's line and once to ask whether to
    checkpoint, and once for each record's wall time: with two packed policies and a clock that
    advances 10 s a reading, chunk k trained 10k s, and policy i's line reads it 50k - 10 + 10i s
    after the start."""
    monkeypatch.setattr(runner, "time", Clock(1000.0, 10.0))
    args = chunked_bc(pendulum_expert, tmp_path, 1000)
    paths = runner.run(bc, args, runner.Options(num_policies=2, checkpoint_interval_s=1e9))
    lines = capsys.readouterr().out.splitlines()
    progress = [line.split(" | ")[0] for line in lines if " updates, " in line]
    expected = []
    for k in range(1, 11):
        for i in range(2):
            eta = (50 * k - 10 + 10 * i) / k * (10 - k) / 60
            expected.append(f"[bc] policy {i} {100 * k}/1000 updates, 10/s, ETA {eta:.1f} min")
    assert progress == expected
    assert [load_record(p).meta["wall_time_s"] for p in paths] == [520.0, 530.0]
    # the start line names the pack; each final line names its policy
    (start,) = [line for line in lines if " transitions, env " in line]
    assert start.endswith(" InvertedPendulum-v5; 2 policies in one program (seeds)")
    finals = [line for line in lines if " final: " in line]
    assert [line.split(" final: ")[0] for line in finals] == ["[bc] policy 0", "[bc] policy 1"]


def test_a_divergence_is_counted_from_the_updates_before_its_chunk(
    pendulum_expert, tmp_path, monkeypatch, capsys
):
    """The loops' arithmetic when the first non-finite loss is update 7 (0-based) of chunk 2 of
    100 updates: the run diverged at update 100 + 7 + 1 and, under --on_divergence stop, keeps
    chunk 1's policy and evaluation and trains no chunk after chunk 2. In the runner with two
    packed policies, policy 0 diverges there and policy 1 trains on."""
    real, calls = bc.first_nonfinite, []

    def seventh_of_the_second_chunk(metrics, finite):
        calls.append(real(metrics, finite))
        return 7 if len(calls) == hit else calls[-1]

    monkeypatch.setattr(bc, "first_nonfinite", seventh_of_the_second_chunk)
    ready, trained = jax.block_until_ready, []  # the loop waits on each chunk it trains
    monkeypatch.setattr(jax, "block_until_ready", lambda x: trained.append(1) or ready(x))
    args = dataclasses.replace(chunked_bc(pendulum_expert, tmp_path, 300), on_divergence="stop")
    hit = 2  # the file: one call a chunk
    rec = load_record(bc.main(args))
    assert rec.meta["diverged_at"] == 108 and len(rec.meta["history"]) == 1
    assert len(trained) == 2  # chunk 3 is not trained
    assert "[bc] update 108 diverged; --on_divergence stop" in capsys.readouterr().out
    calls.clear()
    hit = 3  # the runner: one call a chunk for each policy still training
    paths = runner.run(bc, args, runner.Options(num_policies=2))
    p0, p1 = map(load_record, paths)
    assert p0.meta["diverged_at"] == 108 and len(p0.meta["history"]) == 1
    assert p1.meta["diverged_at"] is None and len(p1.meta["history"]) == 3
    assert len(calls) == 5  # chunks 1 and 2: both policies; chunk 3: policy 1 alone
    out = capsys.readouterr().out
    assert "[bc] policy 0 (seed 0) update 108 diverged; --on_divergence stop" in out


def test_the_released_divergence_trains_on_and_acts_zero_for_non_finite_actions(
    pendulum_expert, tmp_path, capsys
):
    """--on_divergence released, the default and the released loops': no check stops the run. A
    learning rate of 1e38 makes Adam's first step put every weight near 1e38, so the second
    update's loss is not finite and the networks turn NaN; the run trains every chunk on,
    evaluates each, and its final policy is evaluated as the released evaluation does
    (`nan_to_num` of the action: 0, the middle of the action box). --on_divergence stop stops at
    the same update and keeps the policy of the previous chunk boundary (here the initial one).
    The runner writes the file's record under either."""
    released = dataclasses.replace(chunked_bc(pendulum_expert, tmp_path, 300), lr=1e38)
    assert released.on_divergence == "released"  # the default
    rec = load_record(bc.main(released))
    assert "[bc] update 2 diverged; --on_divergence released" in capsys.readouterr().out
    assert rec.meta["diverged_at"] == 2 and len(rec.meta["history"]) == 3
    assert rec.meta["args"]["on_divergence"] == "released"  # the record says which form ran
    assert all(np.isnan(x).all() for x in jax.tree.leaves(rec.params["actor"]))
    _, info = bc.load_dataset(pendulum_expert)
    zero = bc.evaluate(  # the released rule applied to this state: every action 0
        lambda params, obs, key: np.zeros((len(obs), 1)),
        rec.params,
        info,
        released.eval_final_episodes,
        released.eval_workers,
        bc.evaluation_seed(released.seed),
    )
    np.testing.assert_array_equal(rec.returns, zero)
    stopped = load_record(bc.main(dataclasses.replace(released, on_divergence="stop")))
    assert stopped.meta["diverged_at"] == 2 and not stopped.meta["history"]
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(stopped.params["actor"]))
    for form, file_record in (("released", rec), ("stop", stopped)):
        path = runner.run(bc, dataclasses.replace(released, on_divergence=form), runner.Options())
        by_runner = load_record(path)
        np.testing.assert_array_equal(by_runner.returns, file_record.returns)
        assert by_runner.meta["diverged_at"] == 2
        assert by_runner.meta["history"] == file_record.meta["history"]


@pytest.mark.parametrize("method", [f.stem for f in method_files()])
def test_the_divergence_check_reads_every_network_target_and_optimiser_and_no_constant(method):
    """The fields train_chunk checks (every field but the unified file's traced hyperparameters,
    a world model and a rollout buffer) are exactly the state's TrainStates and target networks."""
    module = load_method(method)
    fields = module.State.__annotations__
    checked = {k for k in fields if k not in ("hyper", "model", "buffer")}
    trained = {k for k, v in fields.items() if v is module.TrainState or k.endswith("_target")}
    assert checked == trained and {"hyper", "model", "buffer"} >= set(fields) - trained


def test_an_infinite_setting_is_no_divergence(pendulum_expert, tmp_path, capsys):
    """Unifloral's traced hyperparameters travel in the training state: with "no clip" as A_max
    and as TD3's noise clip, a healthy run trains to its end with no divergence recorded, in the
    file and in the runner."""
    uni = load_method("unifloral")
    small = dict(actor_hidden_dims=(8,), critic_hidden_dims=(8,), batch_size=8)
    loop = chunked_bc(pendulum_expert, tmp_path, 200)  # the loops' tests' run, as unifloral's
    shared = ("dataset", "num_updates", "eval_interval", "eval_episodes", "eval_workers")
    run = {k: getattr(loop, k) for k in (*shared, "eval_final_episodes", "results_dir")}
    args = uni.Args(
        **run,
        awr_exp_adv_clip=float("inf"),
        noise_clip=float("inf"),
        **small,
    )
    for rec in (load_record(uni.main(args)), load_record(runner.run(uni, args, runner.Options()))):
        assert rec.meta["diverged_at"] is None and len(rec.meta["history"]) == 2
    assert "diverged" not in capsys.readouterr().out


def test_dataset_without_ref_scores_gives_an_unnormalised_record(pendulum_unnormalised, tmp_path):
    args = bc.Args(
        dataset=pendulum_unnormalised,
        num_updates=100,
        eval_interval=100,
        eval_episodes=1,
        eval_workers=2,
        eval_final_episodes=2,
        batch_size=16,
        hidden_dims=(8,),
        results_dir=str(tmp_path),
    )
    rec = load_record(bc.main(args))
    assert rec.meta["normalised"] is False and rec.scores is None and rec.meta["mean_score"] is None
    # through the runner too: the same record, its final line without a score
    ran = load_record(runner.run(bc, dataclasses.replace(args, results_dir=str(tmp_path / "r"))))
    np.testing.assert_array_equal(ran.returns, rec.returns)
    assert ran.meta["normalised"] is False and ran.meta["mean_score"] is None


@pytest.mark.parametrize("method", ["bc", "td3_bc", "dt", "dynamics", "mopo", "unifloral"])
def test_help_lists_every_field_and_bad_flags_fail(method, monkeypatch):
    module = load_method(method)
    script = str(REPO / "algorithms" / f"{method}.py")
    code, out, err = run_as_main([script, "--help"], monkeypatch)
    assert code == 0, err
    for field in dataclasses.fields(module.Args):
        assert f"--{field.name}" in out, field.name
    code, _, err = run_as_main([script, "--no_such_flag", "1"], monkeypatch)
    assert code != 0 and "no_such_flag" in err


@pytest.mark.slow
def test_a_method_file_answers_help_in_a_process_of_its_own():
    """A real `python algorithms/mopo.py --help`: the file finds dynamics.py beside it."""
    script = str(REPO / "algorithms" / "mopo.py")
    out = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--rollout_buffer" in out.stdout, out.stderr


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(num_updates=0), "--num_updates must be positive"),
        (dict(num_updates=1000, eval_interval=300), "must be a multiple of --eval_interval"),
        (dict(eval_final_episodes=-1), "--eval_final_episodes must be positive"),
    ],
)
def test_bad_budgets_fail_in_one_line_before_loading(overrides, message, tmp_path):
    with pytest.raises(SystemExit) as e:
        runner.run(
            td3_bc, td3_bc.Args(dataset="never-loaded", results_dir=str(tmp_path), **overrides)
        )
    assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "budget",
    [dict(num_updates=1000, eval_interval=300), dict(num_updates=0), dict(eval_interval=0)],
)
def test_the_plain_file_refuses_a_budget_it_would_cut_short(budget):
    with pytest.raises(SystemExit, match="must be a positive multiple of --eval_interval"):
        td3_bc.main(td3_bc.Args(dataset="never-loaded", **budget))


def test_a_record_that_cannot_reach_results_dir_is_kept_and_named(tmp_path):
    """The run is over when the record is written: an unwritable --results_dir must not lose it."""
    from unifloral_kit import records
    from unifloral_kit.data import DatasetInfo

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    info = DatasetInfo(
        "ns/env/level-v0",
        gym.spec("InvertedPendulum-v5"),
        np.array([-3.0]),
        np.array([3.0]),
        0.0,
        100.0,
        np.array([10.0]),
    )
    args = bc.Args(results_dir=str(blocker / "sub"))
    with pytest.raises(SystemExit, match="cannot write the record") as e:
        records.write_record(
            "bc.py", args, info, np.array([1.0, 2.0]), {"actor": {"w": np.zeros(2)}}, [], None, 1.0
        )
    saved = re.search(r"saved as (\S+\.npz)", str(e.value)).group(1)
    np.testing.assert_array_equal(load_record(saved).returns, [1.0, 2.0])


def test_unwritable_results_dir_fails_before_loading(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(SystemExit, match="is not writable"):
        runner.run(bc, bc.Args(dataset="never-loaded", results_dir=str(blocker / "sub")))


def test_shared_blocks_are_identical_in_every_method_file():
    files = method_files()
    assert {"bc.py", "td3_bc.py"} <= {f.name for f in files}
    reference = extract_blocks(files[0].read_text())
    assert set(reference) == {"imports", "evaluation", "training loop"}
    assert "dynamics.py" not in {
        f.name for f in files
    }  # it trains the world model: no policy, no shared loop
    for f in files[1:]:
        blocks = extract_blocks(f.read_text())
        # DT evaluates with a per-worker context of past steps, so only its evaluation is its own.
        expected = {"dt": set(reference) - {"evaluation"}}.get(f.stem, set(reference))
        assert set(blocks) == expected, f.name
        for name in blocks:
            assert blocks[name] == reference[name], f"shared block '{name}' differs in {f.name}"


def test_the_method_comes_first_and_the_shared_blocks_stay_short():
    """Docstring, imports, Args, the method (networks ... make_act), then the shared evaluation and
    training loop: at most 130 lines (422 when the dataset loader, the record writer and the
    runner's features were in every file)."""
    for f in method_files():
        text = f.read_text()
        order = [
            text.index(s)
            for s in (
                "# ===",
                "class Args",
                "def create_state",
                "def make_train_step",
                "def make_act",
                "# === shared: training loop",
            )
        ]
        assert order == sorted(order), f.name
        assert shared_block_lines(text) <= 130, f.name


def shared_block_lines(text: str) -> int:
    return sum(block.count("\n") + 1 for block in extract_blocks(text).values())


# Lines of the paper's released file for each method (BC's, TD3-BC's, ...): none of ours may be
# longer. DT has no released file (450 is its budget); dynamics' 739 is the released dynamics.py
# (521) and termination_fns.py (218), whose rules ours holds.
RELEASED_LINES = {
    "bc": 263,
    "td3_bc": 379,
    "iql": 371,
    "rebrac": 411,
    "sac_n": 395,
    "edac": 414,
    "cql": 427,
    "mopo": 451,
    "morel": 456,
    "combo": 481,
    "dynamics": 739,
    "dt": 450,
    "unifloral": 699,
}


@pytest.mark.parametrize("method", sorted(RELEASED_LINES))
def test_no_method_file_is_longer_than_the_released_one(method):
    lines = (REPO / "algorithms" / f"{method}.py").read_text().count("\n")
    assert lines <= RELEASED_LINES[method], (
        f"{method}.py has {lines} lines, the released file {RELEASED_LINES[method]}"
    )


@pytest.mark.slow
@pytest.mark.parametrize("method", [*(f.stem for f in method_files()), "dynamics"])
def test_every_method_file_loads_data_through_the_package_loader(method, pendulum_expert):
    module = load_method(method)
    assert module.load_dataset is kit_data.load_dataset
    data, info = module.load_dataset(pendulum_expert)
    assert data.obs.shape == (4000, 4) and info.ref_max_score == 200.0
    with pytest.raises(SystemExit, match="is not of the form"):
        module.load_dataset("unifloral-local/hopper-medium-v0")


def test_method_files_import_only_the_loader_and_the_record_writer_of_ours():
    """Third-party packages, the dataset loader (and its Transitions) and the record writer; the
    model-based files and unifloral also import the world model from dynamics.py, and dynamics.py
    the checkpoint's file format."""
    local = (
        {p.stem for p in REPO.iterdir()}
        | {p.stem for p in (REPO / "algorithms").iterdir()}
        | {"unifloral_kit", "tests"}
    )
    ours = {
        "from unifloral_kit.data import Transitions, load_dataset",
        "from unifloral_kit.records import write_record",
        "from unifloral_kit.data import D4RL_TO_MINARI, Transitions, load_dataset",
        # dynamics.py: the checkpoint's file format, as a method file writes its record
        "from unifloral_kit.checkpoints import FORMAT_VERSION, format_1_notice, newest_checkpoint",
        "from unifloral_kit.checkpoints import read_header, read_payload, write_checkpoint",
    }
    for f in [*method_files(), REPO / "algorithms" / "dynamics.py"]:
        for line in f.read_text().splitlines():
            if line.startswith(("import ", "from ")):
                top = line.split()[1].split(".")[0]
                allowed = top == "dynamics" and f.stem in ("mopo", "morel", "combo", "unifloral")
                allowed = allowed or line in ours
                assert top not in local or top in sys.stdlib_module_names or allowed, (f.name, line)


@pytest.mark.parametrize("parent, child", sorted(RELEASED_DIFF))
def test_a_child_method_adds_no_more_lines_than_in_the_released_code(parent, child):
    budget = RELEASED_DIFF[parent, child] + ESTIMATOR_FLAG_LINES.get((parent, child), 0)
    assert diff_size(parent, child) <= budget


def test_wandb_offline_logs_a_real_run_without_network(
    pendulum_unnormalised, tmp_path, monkeypatch
):
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    args = bc.Args(
        dataset=pendulum_unnormalised,
        num_updates=200,
        eval_interval=100,
        eval_episodes=1,
        eval_workers=2,
        eval_final_episodes=2,
        batch_size=16,
        hidden_dims=(8,),
        results_dir=str(tmp_path / "res"),
        wandb=True,
        wandb_mode="offline",
        wandb_project="unifloral-test",
    )
    bc.main(args)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb"))


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bc", "sac_n"])
def test_throughput_benchmark_runs_any_method_file(method, pendulum_random, capsys):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import throughput

    figures = throughput.run(
        throughput.Bench(
            method=method,
            dataset=pendulum_random,
            chunk_updates=20,
            chunks=1,
            eval_episodes=2,
            eval_workers=2,
        ),
        ["--batch_size", "16", "--hidden_dims", "8"],
    )
    assert (
        figures["updates_per_s"] > 0 and figures["env_steps_per_s"] > 0 and figures["compile_s"] > 0
    )
    assert figures["flops_per_update"] > 0 and figures["matmul_peak_flops"] > 0
    assert figures["critic_steps_per_s"] == (0 if method == "bc" else figures["updates_per_s"])
    assert "updates/s" in capsys.readouterr().out


def test_async_evaluation_gives_the_synchronous_returns(pendulum_random):
    """Subprocess workers (gymnasium's AsyncVectorEnv from a fork server) run the same seeded,
    fixed-quota episodes."""
    act, policy, info = untrained_policy(pendulum_random)
    sync = bc.evaluate(act, policy, info, 7, 3, seed=11)
    async_info = info._replace(vector_backend="async")
    np.testing.assert_array_equal(bc.evaluate(act, policy, async_info, 7, 3, seed=11), sync)


def test_the_copy_tool_spreads_one_files_shared_blocks_and_refuses_a_file_without_them(
    tmp_path, monkeypatch
):
    from unifloral_kit import shared_blocks

    for f in ("bc.py", "td3_bc.py", "dt.py"):
        (tmp_path / f).write_text((REPO / "algorithms" / f).read_text())
    edited = (
        (tmp_path / "bc.py").read_text().replace("def history_entry(", "def history_entry_edited(")
    )
    (tmp_path / "bc.py").write_text(edited)
    monkeypatch.setattr(shared_blocks, "ALGORITHMS", tmp_path)
    assert sorted(p.name for p in shared_blocks.sync_from(tmp_path / "bc.py")) == [
        "dt.py",
        "td3_bc.py",
    ]
    assert all(
        "def history_entry_edited(" in (tmp_path / f).read_text() for f in ("td3_bc.py", "dt.py")
    )
    out = subprocess.run(
        [sys.executable, "-m", "unifloral_kit.shared_blocks", "README.md"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 1 and out.stderr.startswith(
        "usage: python -m unifloral_kit.shared_blocks"
    )


def test_observation_normalisation_uses_the_datasets_statistics_for_both_observations():
    """The shared `normalise`: obs and next_obs standardised by the dataset's observation mean and
    std + 1e-3 (both, so a target's next state is in the units the networks read), or left as they
    are with statistics 0 and 1."""
    rng = np.random.default_rng(0)
    obs, next_obs = rng.normal(3, 2, (2, 50, 4)).astype(np.float32)
    zeros = np.zeros((50, 1))
    raw = kit_data.Transitions(obs, zeros, zeros[:, 0], next_obs, zeros[:, 0], zeros, np.arange(50))
    data, mean, std = td3_bc.normalise(raw, True)
    np.testing.assert_allclose(mean, obs.mean(0))
    np.testing.assert_allclose(std, obs.std(0) + 1e-3)
    np.testing.assert_allclose(data.obs, (obs - mean) / std, rtol=1e-6)
    np.testing.assert_allclose(data.next_obs, (next_obs - mean) / std, rtol=1e-6)
    data, mean, std = td3_bc.normalise(raw, False)
    assert (mean == 0).all() and (std == 1).all()
    np.testing.assert_array_equal(np.asarray(data.next_obs), next_obs)


def test_each_evaluation_of_a_run_and_of_every_seed_resets_from_its_own_seed():
    """The final evaluation (chunk 0) and the one after each chunk draw different episodes, and no
    two runs' seeds share one (for up to 100 002 chunks)."""
    seeds = [td3_bc.evaluation_seed(seed, chunk) for seed in range(5) for chunk in range(200)]
    assert len(set(seeds)) == len(seeds)


def test_the_first_non_finite_update_of_a_chunk_is_found_in_its_losses_alone():
    """The shared `first_nonfinite`: the first update whose losses (one number an update) hold a
    NaN or inf; a non-finite entropy, temperature or per-critic metric is no divergence; the
    chunk's last update when only the networks (read once, at the chunk's end) are not finite;
    None when both are finite."""
    finite = {"actor_loss": np.ones(5), "critic_loss": np.ones(5), "q": np.ones((5, 3))}
    assert td3_bc.first_nonfinite(finite, True) is None
    assert td3_bc.first_nonfinite(finite, False) == 4
    q = np.ones((5, 3))
    q[3, 1] = np.inf
    other = {**finite, "q": q, "entropy": np.full(5, -np.inf), "alpha": np.full(5, np.nan)}
    assert td3_bc.first_nonfinite(other, True) is None
    loss = np.ones(5)
    loss[[2, 4]] = np.nan
    assert td3_bc.first_nonfinite({**other, "critic_loss": loss}, True) == 2
    assert td3_bc.first_nonfinite({**other, "critic_loss": loss}, False) == 2
