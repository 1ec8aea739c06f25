"""The offline dataset builder: SAC behaviour policy -> real Minari datasets, and rebuilds from
saved weights."""

import pytest
import subprocess
import sys

import minari
import numpy as np

from conftest import REPO, load_method
from unifloral_kit.datasets.build import Args, build, dataset_id

SMALL = dict(
    env_id="Hopper-v5",
    total_steps=3000,
    learning_starts=1000,
    eval_every=1000,
    steps_per_dataset=1000,
)


def returns_of(did):
    return np.array([ep.rewards.sum() for ep in minari.load_dataset(did).iterate_episodes()])


@pytest.mark.slow
def test_builder_writes_ref_scores_and_medium_beats_random(tmp_path, capsys):
    build(
        Args(
            **SMALL,
            levels=("random", "medium", "medium-replay", "medium-expert"),
            weights_dir=str(tmp_path),
            version=9,
        )
    )
    assert "[sac Hopper-v5] step 3000/3000" in capsys.readouterr().out  # progress with rate and ETA
    meta = minari.load_dataset(dataset_id("Hopper-v5", "medium", 9)).storage.metadata
    assert (
        meta["ref_min_score"] < meta["ref_max_score"] and meta["num_episodes_average_score"] >= 100
    )
    assert (
        returns_of(dataset_id("Hopper-v5", "medium", 9)).mean()
        > returns_of(dataset_id("Hopper-v5", "random", 9)).mean()
    )
    replay = minari.load_dataset(dataset_id("Hopper-v5", "medium-replay", 9))
    saved = __import__("json").loads((tmp_path / "hopper-v5" / "meta.json").read_text())
    assert replay.total_steps == saved["medium_step"] and saved["ref_episodes"] >= 100
    both = minari.load_dataset(dataset_id("Hopper-v5", "medium-expert", 9))
    assert (
        both.total_episodes
        > minari.load_dataset(dataset_id("Hopper-v5", "medium", 9)).total_episodes
    )

    # From saved weights: no training, and the same medium data as the training run produced.
    build(
        Args(
            env_id="Hopper-v5",
            steps_per_dataset=1000,
            levels=("medium",),
            from_weights=str(tmp_path / "hopper-v5"),
            version=8,
        )
    )
    assert "[sac" not in capsys.readouterr().out
    a = minari.load_dataset(dataset_id("Hopper-v5", "medium", 9))
    b = minari.load_dataset(dataset_id("Hopper-v5", "medium", 8))
    for ea, eb in zip(a.iterate_episodes(), b.iterate_episodes()):
        np.testing.assert_array_equal(ea.observations, eb.observations)
        np.testing.assert_array_equal(ea.actions, eb.actions)
    assert b.storage.metadata["ref_max_score"] == meta["ref_max_score"]


@pytest.mark.slow
def test_embedded_default_builds_offline_and_loads():
    """The shipped Hopper-v5 behaviour policy rebuilds the default dataset with no network or
    training."""
    bc = load_method("bc")
    data, info = bc.load_dataset(bc.Args().dataset)
    assert info.dataset_id == "unifloral-local/hopper/medium-v0" and info.env_spec.id == "Hopper-v5"
    assert len(data.obs) >= 100_000 and info.ref_min_score is not None
    saved = __import__("json").loads(
        (REPO / "unifloral_kit/datasets/weights/hopper-v5/meta.json").read_text()
    )
    assert (info.ref_min_score, info.ref_max_score) == (
        saved["ref_min_score"],
        saved["ref_max_score"],
    )
    returns = returns_of(info.dataset_id)
    assert saved["ref_min_score"] < returns.mean() < saved["ref_max_score"]


@pytest.mark.slow
def test_builder_cli_rejects_unknown_levels():
    out = subprocess.run(
        [sys.executable, "-m", "unifloral_kit.datasets.build", "--levels", "mediocre"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert out.returncode != 0 and "mediocre" in out.stderr


def test_corrupt_weights_give_a_clear_error(tmp_path):
    import shutil

    folder = tmp_path / "hopper-v5"
    shutil.copytree(REPO / "unifloral_kit/datasets/weights/hopper-v5", folder)
    (folder / "expert.msgpack").write_bytes((folder / "expert.msgpack").read_bytes()[:100])
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "unifloral_kit.datasets.build",
            "--from_weights",
            str(folder),
            "--levels",
            "expert",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert (
        out.returncode != 0
        and "unreadable or do not match" in out.stderr
        and "Traceback" not in out.stderr
    )


def test_two_processes_asking_for_one_local_dataset_build_it_once(tmp_path):
    """Two sweep workers needing the same embedded dataset on first use: one builds it, the other
    waits for it and uses it (before, the second failed with "already exists locally")."""
    did = "unifloral-local/hopper/medium-v7"
    cmd = [
        sys.executable,
        "-m",
        "unifloral_kit.datasets.build",
        "--dataset_id",
        did,
        "--steps_per_dataset",
        "500",
    ]
    procs = [
        subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-500:] for o in outs]
    printed = "".join(o[0] for o in outs)
    assert (
        printed.count(f"[build] wrote {did}") == 1
        and printed.count("built by another process meanwhile") == 1
    )
    assert minari.load_dataset(did).total_steps >= 500


def test_the_builder_finds_the_shipped_policies_from_any_folder(tmp_path, monkeypatch):
    """The default weights folder is the package's own, not one relative to the working folder: a
    local id asked for from elsewhere is rebuilt from the policies the package ships."""
    from unifloral_kit.datasets.build import from_dataset_id

    monkeypatch.chdir(tmp_path)
    args = from_dataset_id(Args(dataset_id="unifloral-local/hopper/medium-v0"))
    assert args.from_weights == str(REPO / "unifloral_kit/datasets/weights/hopper-v5")
    assert (args.env_id, args.levels) == ("Hopper-v5", ("medium",))
