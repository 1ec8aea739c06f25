"""Many policies in one compiled program (the runner's --num_policies, the sweep's --pack): each
writes its single run's record."""

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from conftest import REPO, load_method
from unifloral_kit.records import iter_records, load_record
from unifloral_kit.run import Options, listed_values, policy_args, run
from unifloral_kit.sweep import SweepArgs, sweep

td3_bc = load_method("td3_bc")
TINY = dict(
    num_updates=400,
    eval_interval=200,
    eval_episodes=2,
    eval_workers=2,
    eval_final_episodes=4,
    batch_size=32,
    hidden_dims=(16,),
)


def test_two_policies_in_one_program_are_two_separate_runs(pendulum_mixed, tmp_path):
    """Seeds 5 and 6 (seed + i) and TD3-BC's alpha listed per policy. Each record has the arguments,
    history layout, evaluation returns and parameters (float tolerance: the vmapped program may
    round sums differently) of the run started alone with that seed and value."""
    args = td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path / "packed"), seed=5, **TINY)
    packed = run(td3_bc, args, Options(num_policies=2), {"td3_alpha": [1.0, 4.0]})
    alone = [
        td3_bc.main(
            td3_bc.Args(
                dataset=pendulum_mixed,
                results_dir=str(tmp_path / "alone"),
                seed=5 + i,
                td3_alpha=a,
                **TINY,
            )
        )
        for i, a in enumerate((1.0, 4.0))
    ]
    assert len(packed) == 2 and len({p.name for p in packed}) == 2
    for p, q in zip(packed, alone):
        ours, theirs = load_record(p), load_record(q)
        assert {**ours.meta["args"], "results_dir": None} == {
            **theirs.meta["args"],
            "results_dir": None,
        }
        assert ours.meta.keys() == theirs.meta.keys()
        assert [h.keys() for h in ours.meta["history"]] == [
            h.keys() for h in theirs.meta["history"]
        ]
        np.testing.assert_array_equal(ours.returns, theirs.returns)
        a, b = flatten_dict(ours.params["actor"]), flatten_dict(theirs.params["actor"])
        for k in b:
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-5 * np.abs(b[k]).max())


def test_listed_settings_are_floats_or_the_seed_and_one_value_per_policy():
    argv, varied = listed_values(
        td3_bc.Args, ["--td3_alpha", "1.0,2.5", "--seed", "3,9", "--batch_size", "64"]
    )
    assert argv == ["--td3_alpha", "1.0", "--seed", "3", "--batch_size", "64"] and varied == {
        "td3_alpha": [1.0, 2.5],
        "seed": [3, 9],
    }
    runs = policy_args(td3_bc.Args(), 2, varied)
    assert [(r.seed, r.td3_alpha) for r in runs] == [(3, 1.0), (9, 2.5)]
    with pytest.raises(
        SystemExit, match="--batch_size cannot differ between the policies of one program"
    ):
        listed_values(td3_bc.Args, ["--batch_size", "64,128"])
    with pytest.raises(SystemExit, match="--lr cannot differ between packed policies"):
        policy_args(td3_bc.Args(), 2, {"lr": [1e-3, 3e-4]})
    with pytest.raises(SystemExit, match="--num_policies 3: every listed setting needs 3 values"):
        policy_args(td3_bc.Args(), 3, {"td3_alpha": [1.0, 2.5]})


@pytest.mark.slow
def test_a_packed_sweep_writes_the_records_an_unpacked_one_would(sweep_config, tmp_path):
    """The fixture's BC sweep swept lr and normalize_obs, neither packable: runs share a program
    only with their equals. Rerun unpacked, the same sweep finds every run's record and skips it."""
    path, _ = sweep_config
    results = tmp_path / "results"
    packed = sweep(SweepArgs(config=str(path), runs=6, results_dir=str(results), pack=4))
    assert packed["done"] == 6 and not packed["failed"]
    assert any(p.name.startswith("bc-pack-") for p in (results / "logs").iterdir())
    again = sweep(
        dataclasses.replace(SweepArgs(config=str(path), runs=6, results_dir=str(results)), pack=1)
    )
    assert again == {"done": 0, "skipped": 6, "failed": []}
    assert len(list(iter_records(results))) == 6


@pytest.mark.slow
def test_a_killed_pack_resumes_to_the_records_of_an_uninterrupted_one(pendulum_mixed, tmp_path):
    """The pack is killed after its first checkpoint; continued with the same arguments and listed
    values (the CLI's comma lists), both policies' records equal those of a pack never stopped."""
    run_args = dict(TINY, num_updates=1200, eval_interval=100)
    flags = [
        x
        for k, v in run_args.items()
        for x in (f"--{k}", *map(str, v if isinstance(v, tuple) else (v,)))
    ]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "unifloral_kit.run",
            "algorithms/td3_bc.py",
            "--dataset",
            pendulum_mixed,
            *flags,
            "--num_policies",
            "2",
            "--td3_alpha",
            "1.0,4.0",
            "--results_dir",
            str(killed),
            "--checkpoint_interval_s",
            "0",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 180
    while (
        not list(killed.glob(".inprogress/*/checkpoint.msgpack"))
        and proc.poll() is None
        and time.time() < deadline
    ):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(killed.glob(".inprogress/*/checkpoint.msgpack")) and not list(killed.glob("*.npz"))
    listed = {"td3_alpha": [1.0, 4.0]}
    resumed = run(
        td3_bc,
        td3_bc.Args(dataset=pendulum_mixed, results_dir=str(killed), **run_args),
        Options(num_policies=2, resume=True),
        listed,
    )
    straight = run(
        td3_bc,
        td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path / "straight"), **run_args),
        Options(num_policies=2),
        listed,
    )
    for p, q in zip(resumed, straight):
        ours, theirs = load_record(p), load_record(q)
        np.testing.assert_array_equal(ours.returns, theirs.returns)
        assert ours.meta["history"] == theirs.meta["history"] and len(ours.meta["history"]) == 12
        a, b = flatten_dict(ours.params["actor"]), flatten_dict(theirs.params["actor"])
        assert all(np.array_equal(a[k], b[k]) for k in b)


def test_a_listed_float_the_program_branches_on_is_refused_before_training(
    pendulum_mixed, tmp_path
):
    """unifloral.py compiles a term out when its coefficient is exactly 0, so diversity_coef 0,5
    cannot share a program."""
    uni = load_method("unifloral")
    args = uni.Args(
        dataset=pendulum_mixed,
        results_dir=str(tmp_path),
        batch_size=32,
        actor_hidden_dims=(16,),
        critic_hidden_dims=(16,),
    )
    with pytest.raises(
        SystemExit, match="--diversity_coef: one of these decides the program's structure"
    ):
        run(uni, args, Options(num_policies=2), {"diversity_coef": [0.0, 5.0]})


def test_the_runner_splits_its_flags_from_the_methods_and_refuses_unknown_ones(capsys):
    from unifloral_kit.run import parse

    module, args, options, varied = parse(
        [
            "algorithms/td3_bc.py",
            "--num_policies",
            "2",
            "--td3_alpha",
            "1.0,3.0",
            "--resume",
            "True",
            "--batch_size",
            "64",
        ]
    )
    assert (options.num_policies, options.resume, args.batch_size, args.td3_alpha) == (
        2,
        True,
        64,
        1.0,
    )
    assert varied == {"td3_alpha": [1.0, 3.0]} and module.ALGORITHM == "td3_bc"
    for bad in (
        ["algorithms/td3_bc.py", "--no_such_flag", "1"],
        ["algorithms/no_such_method.py"],
        [],
    ):
        with pytest.raises(SystemExit) as e:
            parse(bad)
        assert e.value.code not in (0, None)
    assert "no_such_flag" in capsys.readouterr().err


@pytest.mark.parametrize(
    "backend, cores, episodes, expected",
    [
        ("sync", 16, 1000, "sync"),  # as asked, whatever the machine
        ("async", 1, 1, "async"),
        ("auto", 3, 100, "async"),  # subprocesses pay back: 100+ episodes on more than 2 cores
        ("auto", 2, 1000, "sync"),
        ("auto", 3, 99, "sync"),
        ("auto", None, 1000, "sync"),  # an unknown core count counts as one
    ],
)
def test_eval_backend_runs_the_environments_where_asked(
    backend, cores, episodes, expected, monkeypatch
):
    from unifloral_kit import run
    from unifloral_kit.data import DatasetInfo

    monkeypatch.setattr(run.os, "cpu_count", lambda: cores)
    info = DatasetInfo(*[None] * 7, vector_backend="neither")
    chosen = run.backend_info(info, run.Options(eval_backend=backend), episodes)
    assert chosen.vector_backend == expected


def runner_lines_until(args, marker, timeout_s):
    """(whether a line holding `marker` arrived within timeout_s, the lines read) of
    `python -m unifloral_kit.run algorithms/bc.py <args>` read through a pipe, which is then
    killed (SIGKILL). Python buffers the pipe whatever the caller's environment sets:
    PYTHONUNBUFFERED=1 would hide a missing flush."""
    cmd = [sys.executable, "-m", "unifloral_kit.run", "algorithms/bc.py", *args]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True, env=env)
    lines, seen = [], threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if marker in line:
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    arrived = seen.wait(timeout=timeout_s)
    proc.kill()
    proc.wait()
    reader.join(timeout=10)
    return arrived, lines


def test_the_runners_lines_reach_a_pipe_as_printed_and_survive_a_kill(pendulum_expert, tmp_path):
    """Under a pipe (a SLURM log, `tee`) stdout is block-buffered: the runner flushes its start
    line and each progress line, so they arrive while it runs and are kept after a SIGKILL."""
    args = ["--dataset", pendulum_expert, "--results_dir", str(tmp_path)]
    args += ["--num_updates", "1000000", "--eval_interval", "100", "--eval_episodes", "1"]
    args += ["--eval_workers", "1", "--batch_size", "16", "--hidden_dims", "8"]
    # a buffered line would arrive only after 4 KB of others
    arrived, lines = runner_lines_until(args, " updates, ", 120)
    assert arrived, "".join(lines)
    assert any(" transitions, env InvertedPendulum-v5" in line for line in lines)
    assert any(line.startswith("[bc] 100/1000000 updates, ") for line in lines)


@pytest.mark.slow
def test_the_start_line_reaches_a_pipe_before_the_first_chunk_ends(pendulum_expert, tmp_path):
    """The runner flushes its start line: with one chunk of a million updates of batch 4096
    (hours here), the line is in the pipe while the chunk compiles and trains, before any
    progress line, and is kept after a SIGKILL."""
    args = ["--dataset", pendulum_expert, "--results_dir", str(tmp_path)]
    args += ["--num_updates", "1000000", "--eval_interval", "1000000", "--batch_size", "4096"]
    arrived, lines = runner_lines_until(args, " transitions, env InvertedPendulum-v5", 60)
    assert arrived, "".join(lines)  # about 5 s here
    assert not any(" updates, " in line for line in lines)


@pytest.mark.slow
def test_a_divergence_line_reaches_a_pipe_before_the_final_evaluation_ends(
    pendulum_expert, tmp_path
):
    """The runner flushes the line that says a policy diverged: a run whose only policy diverges
    under --on_divergence stop goes straight on to its final evaluation (here a million episodes
    on one worker, longer than the test waits), and the line is in the pipe while that runs,
    not only when the process exits."""
    args = ["--dataset", pendulum_expert, "--results_dir", str(tmp_path), "--lr", "1e38"]
    args += ["--on_divergence", "stop", "--num_updates", "1000000", "--eval_interval", "100"]
    args += ["--eval_final_episodes", "1000000", "--eval_workers", "1", "--batch_size", "16"]
    marker = "[bc] update 2 diverged; --on_divergence stop"
    arrived, lines = runner_lines_until(args, marker, 60)
    assert arrived, "".join(lines)  # about 10 s here
    assert not list(tmp_path.rglob("*.npz"))  # still evaluating: no record yet
