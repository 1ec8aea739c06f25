"""Replaying saved policies: exact reproduction of a record's returns, videos, and clear errors."""

import json

import numpy as np
import pytest

from conftest import REPO, load_method
from unifloral_kit.records import load_record
from unifloral_kit.replay import ReplayArgs, replay

bc = load_method("bc")


@pytest.fixture(scope="module")
def bc_record(pendulum_random, tmp_path_factory):
    """A barely trained BC policy on the random fixture: short episodes, so videos stay small."""
    args = bc.Args(
        dataset=pendulum_random,
        num_updates=100,
        eval_interval=100,
        eval_episodes=2,
        eval_workers=3,
        eval_final_episodes=7,
        batch_size=32,
        hidden_dims=(16,),
        seed=4,
        results_dir=str(tmp_path_factory.mktemp("replay")),
    )
    return bc.main(args)


def test_replay_reproduces_the_saved_returns(bc_record, capsys):
    out = replay(ReplayArgs(record=str(bc_record)))
    np.testing.assert_array_equal(out["returns"], load_record(bc_record).returns)
    assert "saved returns reproduced exactly: True" in capsys.readouterr().out
    other = replay(ReplayArgs(record=str(bc_record), episodes=4, seed=99))
    assert len(other["returns"]) == 4


def test_replay_writes_a_video_with_one_frame_per_step(bc_record, tmp_path):
    import imageio.v3 as iio

    video = tmp_path / "pendulum.mp4"
    out = replay(
        ReplayArgs(
            record=str(bc_record),
            episodes=3,
            workers=1,
            video=str(video),
            video_episodes=2,
            video_size=(64, 48),
        )
    )
    lengths = out["video_episode_lengths"]
    frames = iio.imread(video)
    # a reset frame, then a step each
    assert frames.shape == (sum(n + 1 for n in lengths), 48, 64, 3) and len(lengths) == 2
    # Worker 0's episodes: InvertedPendulum pays 1 a step and 0 on the step that topples the pole.
    np.testing.assert_array_equal(out["returns"][:2], [n - 1 if n < 200 else 200 for n in lengths])
    assert frames.std() > 0  # something was drawn


def test_replay_errors_are_one_line(bc_record, tmp_path):
    with np.load(bc_record) as f:
        arrays = dict(f)
    meta = json.loads(str(arrays["meta"]))
    for change, message in [
        ({"algorithm": "no_such_method"}, "does not exist"),
        ({"format": "unifloral-record-v0"}, "unknown record format"),
        ({"args": {**meta["args"], "retired_flag": 1}}, "older version"),
    ]:
        path = tmp_path / f"{message.replace(' ', '_')}.npz"
        np.savez(path, **{**arrays, "meta": np.asarray(json.dumps({**meta, **change}))})
        with pytest.raises(SystemExit, match=message) as e:
            replay(ReplayArgs(record=str(path)))
        assert "\n" not in str(e.value)


def test_a_record_written_before_the_runner_still_loads_everywhere(
    pendulum_expert, tmp_path, capsys
):
    """tests/fixtures/legacy-td3_bc-v1.npz was written by td3_bc.py when the runner's flags
    (num_policies, resume, ...) were still in every method file: the bandit, the aggregates and
    replay read it, and replay reproduces its returns."""
    import shutil

    from unifloral_kit import bandit

    legacy = REPO / "tests" / "fixtures" / "legacy-td3_bc-v1.npz"
    rec = load_record(legacy)
    assert "num_policies" in rec.meta["args"] and rec.meta["dataset"] == pendulum_expert
    np.testing.assert_array_equal(replay(ReplayArgs(record=str(legacy)))["returns"], rec.returns)
    shutil.copy(legacy, tmp_path / legacy.name)
    groups = bandit.load_groups(tmp_path)
    assert len(groups) == 1 and groups[0].algorithm == "td3_bc"
    bandit.run(
        bandit.BanditArgs(
            results_dir=str(tmp_path), repeats=10, bootstrap=10, max_pulls=5, plots=False
        )
    )
    assert (tmp_path / "bandit" / "tuning_curves.csv").exists()
