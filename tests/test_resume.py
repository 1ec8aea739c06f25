"""Long runs survive (the runner): a killed run resumes bit-identically, SIGTERM checkpoints,
divergence is recorded, seeds repeat; and the runner with one policy writes the record the plain
file writes."""

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import REPO, load_method
from unifloral_kit import bandit
from unifloral_kit.records import iter_records, load_record
from unifloral_kit.run import Options, run
from unifloral_kit.sweep import SweepArgs, sweep

td3_bc = load_method("td3_bc")
RUN = dict(
    num_updates=1200,
    eval_interval=100,
    eval_episodes=2,
    eval_workers=2,
    eval_final_episodes=6,
    batch_size=32,
    hidden_dims=(32, 32),
)


RUNNER = [sys.executable, "-m", "unifloral_kit.run", "algorithms/td3_bc.py"]


def argv(**kw):
    out = []
    for k, v in kw.items():
        out += [f"--{k}", *map(str, v)] if isinstance(v, tuple) else [f"--{k}", str(v)]
    return out


def checkpoints(results):
    return list(Path(results).glob(".inprogress/*/checkpoint.msgpack"))


def same_params(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.slow
def test_a_killed_run_resumes_and_finishes_bit_identically(pendulum_mixed, tmp_path):
    killed = tmp_path / "killed"
    command = [
        *RUNNER,
        *argv(dataset=pendulum_mixed, results_dir=killed, checkpoint_interval_s=0, **RUN),
    ]
    proc = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 180
    while not checkpoints(killed) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert checkpoints(killed) and not list(killed.glob("*.npz")), (
        "the run should die between its checkpoints and its end"
    )
    resumed = load_record(
        run(
            td3_bc,
            td3_bc.Args(dataset=pendulum_mixed, results_dir=str(killed), **RUN),
            Options(resume=True),
        )
    )
    straight = load_record(
        td3_bc.main(
            td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path / "straight"), **RUN)
        )
    )
    assert same_params(resumed.params, straight.params)
    np.testing.assert_array_equal(resumed.returns, straight.returns)
    assert (
        resumed.meta["history"] == straight.meta["history"] and len(resumed.meta["history"]) == 12
    )
    assert not checkpoints(killed)  # a finished run deletes its in-progress checkpoint


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_names_the_resume_command(pendulum_mixed, tmp_path):
    command = [
        sys.executable,
        "-u",
        *RUNNER[1:],
        *argv(dataset=pendulum_mixed, results_dir=tmp_path, **RUN),
    ]
    proc = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    for line in proc.stdout:  # the first evaluation: training (and its signal handling) has started
        if "100/1200 updates" in line:
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0 and "checkpoint saved" in err, err
    run_id = re.search(r"--resume_id (\S+)", err).group(1)
    assert [p.parent.name for p in checkpoints(tmp_path)] == [run_id]
    rec = load_record(
        run(
            td3_bc,
            td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path), **RUN),
            Options(resume_id=run_id),
        )
    )
    assert (
        rec.meta["run_id"] == run_id
        and rec.meta["history"][-1]["updates"] == 1200
        and not checkpoints(tmp_path)
    )


@pytest.mark.slow
def test_resume_refuses_other_arguments_and_corrupt_checkpoints(pendulum_mixed, tmp_path):
    proc = subprocess.Popen(
        [
            *RUNNER,
            *argv(dataset=pendulum_mixed, results_dir=tmp_path, checkpoint_interval_s=0, **RUN),
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    while not checkpoints(tmp_path) and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run_id = checkpoints(tmp_path)[0].parent.name
    with pytest.raises(SystemExit, match=r"started with other arguments \(lr=0.0003\)") as e:
        run(
            td3_bc,
            td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path), **{**RUN, "lr": 1e-3}),
            Options(resume_id=run_id),
        )
    assert "\n" not in str(e.value)
    path = checkpoints(tmp_path)[0]
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(SystemExit, match="is missing or unreadable"):
        run(
            td3_bc,
            td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path), **RUN),
            Options(resume_id=run_id),
        )


@pytest.mark.slow
def test_a_diverging_run_stops_and_records_its_last_finite_policy(pendulum_mixed, tmp_path, capsys):
    args = td3_bc.Args(
        dataset=pendulum_mixed, results_dir=str(tmp_path), lr=1e4, on_divergence="stop", **RUN
    )
    rec = load_record(td3_bc.main(args))
    out = capsys.readouterr().out
    assert (
        rec.meta["diverged"]
        and 1 <= rec.meta["diverged_at"] <= 1200
        and "diverged; --on_divergence stop" in out
    )
    assert np.isfinite(rec.returns).all() and len(rec.returns) == 6
    # the chunks before the diverging one each left an evaluation: the update is in the next chunk
    assert (rec.meta["diverged_at"] - 1) // args.eval_interval == len(rec.meta["history"])
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(rec.params))
    groups = bandit.load_groups(tmp_path)
    assert groups[0].diverged == 1
    bandit.run(
        bandit.BanditArgs(
            results_dir=str(tmp_path), repeats=10, bootstrap=10, max_pulls=5, plots=False
        )
    )
    assert "1 diverged" in capsys.readouterr().out


@pytest.mark.slow
def test_a_diverging_packed_policy_is_frozen_while_the_other_trains_on(pendulum_mixed, tmp_path):
    """An infinite td3_alpha makes policy 1's actor loss infinite and its Adam moments NaN at the
    first update; under --on_divergence stop it is frozen, while policy 0 (alpha 2.5) trains on and
    is the run started alone."""
    packed_dir = str(tmp_path / "packed")
    args = td3_bc.Args(dataset=pendulum_mixed, results_dir=packed_dir, on_divergence="stop", **RUN)
    packed = [
        load_record(p)
        for p in run(td3_bc, args, Options(num_policies=2), {"td3_alpha": [2.5, float("inf")]})
    ]
    assert not packed[0].meta["diverged"] and packed[1].meta["diverged"]
    assert len(packed[0].meta["history"]) == 12 and packed[1].meta["diverged_at"] == 1
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(packed[1].params))
    alone = load_record(
        td3_bc.main(td3_bc.Args(dataset=pendulum_mixed, results_dir=str(tmp_path / "alone"), **RUN))
    )
    np.testing.assert_array_equal(packed[0].returns, alone.returns)


SAME = dict(
    num_updates=100,
    eval_interval=50,
    eval_episodes=2,
    eval_workers=2,
    eval_final_episodes=3,
    batch_size=16,
)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bc", "td3_bc", "iql", "sac_n", "dt", "unifloral"])
def test_the_runner_with_one_policy_writes_the_record_the_file_writes(
    method, pendulum_mixed, tmp_path
):
    """Parameters bit for bit, the same returns and history (mopo's: tests/test_model_based.py)."""
    module = load_method(method)
    size = {"unifloral": dict(actor_hidden_dims=(16,), critic_hidden_dims=(16,))}.get(
        method, {"hidden_dims": (16,)}
    )
    size = SIZES.get(method, {}) if method == "dt" else {**size, **SIZES.get(method, {})}

    def make(where):
        return module.Args(
            dataset=pendulum_mixed, results_dir=str(tmp_path / where), seed=3, **SAME, **size
        )

    alone, ran = load_record(module.main(make("file"))), load_record(run(module, make("runner")))
    assert same_params(alone.params, ran.params) and np.array_equal(alone.returns, ran.returns)
    assert alone.meta["history"] == ran.meta["history"] and alone.meta["args"] == ran.meta[
        "args"
    ] | {"results_dir": alone.meta["args"]["results_dir"]}


TINY = dict(
    num_updates=100,
    eval_interval=50,
    eval_episodes=2,
    eval_workers=2,
    eval_final_episodes=3,
    batch_size=16,
)
SIZES = {
    "dt": dict(context_len=4, embed_dim=16, num_layers=1, warmup_updates=10),
    "sac_n": dict(num_critics=2),
    "edac": dict(num_critics=2),
    "cql": dict(num_critics=2, cql_num_samples=2),
}


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bc", "td3_bc", "rebrac", "iql", "sac_n", "edac", "cql", "dt"])
def test_the_same_seed_gives_the_same_numbers(method, pendulum_mixed, tmp_path):
    module = load_method(method)
    size = (
        SIZES.get(method, {})
        if method == "dt"
        else {"hidden_dims": (16, 16), **SIZES.get(method, {})}
    )

    def run(seed, where):
        return load_record(
            module.main(
                module.Args(
                    dataset=pendulum_mixed,
                    seed=seed,
                    results_dir=str(tmp_path / where),
                    **TINY,
                    **size,
                )
            )
        )

    a, b, c = run(0, "a"), run(0, "b"), run(1, "c")
    assert same_params(a.params, b.params) and np.array_equal(a.returns, b.returns)
    assert a.meta["history"] == b.meta["history"]
    assert not same_params(a.params, c.params)


@pytest.mark.slow
def test_sweep_rerun_after_killing_the_runner_loses_and_duplicates_nothing(sweep_config, tmp_path):
    path, _ = sweep_config
    results = tmp_path / "r"
    runner = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "unifloral_kit.sweep",
            str(path),
            "--runs",
            "3",
            "--workers",
            "1",
            "--results_dir",
            str(results),
            "--set",
            "num_updates=3000",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 180

    def in_flight():
        return [log for log in results.glob("logs/*.log") if "100/3000 updates" in log.read_text()]

    while (len(list(results.glob("*.npz"))) < 1 or len(in_flight()) < 2) and time.time() < deadline:
        time.sleep(0.05)  # one run finished, the next one training
    # kill -9: its running method process gets SIGTERM (it dies with its parent) and stops
    runner.kill()
    runner.wait()
    time.sleep(3)
    before = {r.meta["run_id"] for r in iter_records(results)}
    # the run in flight stopped and saved its state
    assert len(before) == 1 and len(checkpoints(results)) == 1
    summary = sweep(
        SweepArgs(
            config=str(path), runs=3, workers=1, results_dir=str(results), set=("num_updates=3000",)
        )
    )
    records = list(iter_records(results))
    assert len(records) == 3 and before <= {r.meta["run_id"] for r in records}
    assert len({r.meta["args"]["seed"] for r in records}) == 3 and summary["skipped"] == len(before)


@pytest.mark.slow
def test_the_docs_toy_method_gets_the_runner_without_a_line_of_its_own(pendulum_expert, tmp_path):
    """docs/long-runs.md's toy method (its networks and losses only), plus an Args and the shared
    blocks copied from bc.py, runs as a plain file and through the runner with two packed policies
    and a resume."""
    import re

    from unifloral_kit.shared_blocks import extract_blocks

    text = (REPO / "docs" / "long-runs.md").read_text()
    toy = next(
        b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "def make_train_step" in b
    )
    assert len([line for line in toy.splitlines() if line.strip()]) <= 14
    bc_text = (REPO / "algorithms" / "bc.py").read_text()
    blocks = extract_blocks(bc_text)
    args = bc_text[bc_text.index("@dataclass") : bc_text.index("    # --- BC ---")]
    source = "\n\n".join(
        [blocks["imports"], args, toy, blocks["evaluation"], blocks["training loop"]]
    )
    path = tmp_path / "toy.py"
    path.write_text(source)
    small = [
        "--dataset",
        pendulum_expert,
        "--num_updates",
        "200",
        "--eval_interval",
        "100",
        "--eval_workers",
        "2",
    ]
    small += ["--eval_episodes", "2", "--eval_final_episodes", "3", "--batch_size", "32"]
    plain = subprocess.run(
        [sys.executable, str(path), *small, "--results_dir", str(tmp_path / "plain")],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert plain.returncode == 0 and "record:" in plain.stdout, plain.stderr[-2000:]
    packed = subprocess.run(
        [
            sys.executable,
            "-m",
            "unifloral_kit.run",
            str(path),
            "--num_policies",
            "2",
            "--resume",
            "True",
            *small,
            "--results_dir",
            str(tmp_path / "packed"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert packed.returncode == 0, packed.stderr[-2000:]
    records = [load_record(p) for p in sorted((tmp_path / "packed").glob("*.npz"))]
    assert [r.meta["algorithm"] for r in records] == ["toy", "toy"]
    assert sorted(r.meta["args"]["seed"] for r in records) == [0, 1]
