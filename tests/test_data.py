"""The dataset loader every method file calls (unifloral_kit.data.load_dataset)."""

import time
from types import SimpleNamespace

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.dataset.minari_dataset import parse_dataset_id

from conftest import _built
from unifloral_kit import data as kit

RECOMMENDED = [
    "hopper-medium",
    "halfcheetah-medium-expert",
    "walker2d-medium-replay",
    "pen-human",
    "pen-cloned",
    "pen-expert",
    "kitchen-mixed",
    "maze2d-large",
    "antmaze-large-diverse",
]


def test_round_trip_done_and_next_obs(pendulum_mixed):
    data, info = kit.load_dataset(pendulum_mixed)
    episodes = _built[pendulum_mixed]
    assert len(data.obs) == sum(len(e["rewards"]) for e in episodes)
    lengths = [len(e["rewards"]) for e in episodes]
    # 0 at each reset
    np.testing.assert_array_equal(data.timestep, np.concatenate([np.arange(n) for n in lengths]))
    np.testing.assert_allclose(info.episode_returns, [e["rewards"].sum() for e in episodes])
    ends = np.cumsum(lengths)
    starts = np.concatenate([[0], ends[:-1]])
    for ep, s, e in zip(episodes, starts, ends):
        np.testing.assert_allclose(data.obs[s:e], ep["observations"][:-1], rtol=1e-6)
        # next_obs across the boundary is this episode's last observation, not the next reset.
        np.testing.assert_allclose(data.next_obs[e - 1], ep["observations"][-1], rtol=1e-6)
        np.testing.assert_array_equal(data.done[s:e], ep["terminations"])
        np.testing.assert_allclose(data.reward[s:e], ep["rewards"])
    truncated = [i for i, ep in enumerate(episodes) if ep["truncations"][-1]]
    terminated = [i for i, ep in enumerate(episodes) if ep["terminations"][-1]]
    assert truncated and terminated, "fixture should hold both kinds of episode end"
    assert all(data.done[ends[i] - 1] == 0 for i in truncated)  # time limit: still bootstraps
    assert all(data.done[ends[i] - 1] == 1 for i in terminated)
    assert data.done.sum() == len(terminated)
    # Actions are rescaled from the [-3, 3] action space to [-1, 1].
    raw = np.concatenate([e["actions"] for e in episodes])[:, 0]
    np.testing.assert_allclose(data.action[:, 0], np.clip(raw / 3.0, -1, 1), rtol=1e-5, atol=1e-6)
    assert info.env_spec.id == "InvertedPendulum-v5" and info.env_spec.max_episode_steps == 200


def test_alias_table_ids_are_valid_and_cover_the_recommended_nine():
    for name, ids in kit.D4RL_TO_MINARI.items():
        for i in (ids,) if isinstance(ids, str) else ids:
            namespace, dataset, version = parse_dataset_id(i)
            assert namespace and dataset and version is not None, (name, i)
    assert set(RECOMMENDED) <= set(kit.D4RL_TO_MINARI)
    assert kit.D4RL_TO_MINARI["antmaze-large-diverse"] == "D4RL/antmaze/large-diverse-v1"
    assert kit.D4RL_TO_MINARI["halfcheetah-medium-expert"] == (
        "mujoco/halfcheetah/medium-v0",
        "mujoco/halfcheetah/expert-v0",
    )


def test_absent_official_dataset_fails_fast_and_clearly(minari_root):
    start = time.time()
    with pytest.raises(SystemExit) as e:
        kit.load_dataset("hopper-medium")
    msg = str(e.value)
    assert time.time() - start < 60
    assert "mujoco/hopper/medium-v0" in msg and "hopper-medium" in msg
    assert "cannot be downloaded" in msg or "failed" in msg
    assert (
        "Offline" in msg and "MINARI_DATASETS_PATH" in msg and "unifloral_kit.datasets.build" in msg
    )
    assert "\n" not in msg


def test_unknown_name_suggests_close_ones():
    with pytest.raises(SystemExit) as e:
        kit.load_dataset("hoper-medium")
    assert "Did you mean" in str(e.value) and "hopper-medium" in str(e.value)
    # the three closest of five close names, closest first
    suggested = str(e.value).split("Did you mean: ")[1].split("?")[0]
    assert suggested == "hopper-medium, hopper-medium-replay, hopper-medium-expert"
    with pytest.raises(SystemExit) as e:
        kit.load_dataset("qqqqqq")
    assert "Did you mean" not in str(e.value)  # no close name: no empty suggestion


def test_the_robotics_notice_is_shown_for_adroit_datasets_only(pendulum_random, capsys):
    assert "AdroitHand" in kit.ROBOTICS_NOTICE.getvalue()  # gymnasium-robotics prints one
    kit.load_dataset(pendulum_random)
    assert "AdroitHand" not in capsys.readouterr().err


def test_dict_observations_flatten_in_the_same_order_as_the_live_env(dict_obs_dataset):
    dataset_id, env_id, kwargs, episodes = dict_obs_dataset
    data, info = kit.load_dataset(dataset_id)
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=7)  # the fixture's first episode was reset with seed 7
    flat = kit.flatten_obs(
        {
            k: np.asarray(v)[None]
            if not isinstance(v, dict)
            else {kk: np.asarray(vv)[None] for kk, vv in v.items()}
            for k, v in obs.items()
        }
    )
    np.testing.assert_allclose(data.obs[0], flat[0], rtol=1e-6)
    # Sorted key order: achieved_goal, desired_goal, observation.
    first = episodes[0]["observations"]
    manual = np.concatenate([kit.flatten_obs(first[k])[0] for k in sorted(first)])
    np.testing.assert_allclose(data.obs[0], manual, rtol=1e-6)
    # The vectorised evaluation env produces the same flat layout.
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(info.env_spec)])
    vec_obs, _ = envs.reset(seed=[7])
    np.testing.assert_allclose(kit.flatten_obs(vec_obs)[0], data.obs[0], rtol=1e-6)


def test_normalised_score_matches_hand_computation(pendulum_expert, pendulum_unnormalised):
    _, info = kit.load_dataset(pendulum_expert)
    assert (info.ref_min_score, info.ref_max_score) == (5.0, 200.0)
    np.testing.assert_allclose(
        info.score(np.array([5.0, 200.0, 102.5, 0.0])),
        [0.0, 100.0, 50.0, -100 * 5 / 195],
    )
    _, info = kit.load_dataset(pendulum_unnormalised)
    assert info.ref_min_score is None and info.score(np.array([1.0])) is None


def three_step_episode(rewards) -> dict:
    """An InvertedPendulum episode of three steps (zero states and actions) ending in a terminal."""
    return {
        "observations": np.zeros((4, 4)),
        "actions": np.zeros((3, 1)),
        "rewards": rewards,
        "terminations": np.array([False, False, True]),
        "truncations": np.zeros(3, bool),
    }


def test_nan_in_dataset_fails_loudly(minari_root):
    from unifloral_kit.datasets.build import write_dataset

    ep = three_step_episode(rewards=np.array([1.0, np.nan, 1.0]))
    write_dataset(
        "unifloral-test/invertedpendulum/nan-v0", [ep], "InvertedPendulum-v5", None, None, "bad"
    )
    with pytest.raises(SystemExit, match="reward has 1 NaN/inf"):
        kit.load_dataset("unifloral-test/invertedpendulum/nan-v0")


def tiny_dataset_with_specs(minari_root, dataset_id, **spec):
    """A three-step InvertedPendulum dataset written by minari, then its environment specs (the
    collection's and the evaluation's) edited in its metadata as `spec` says (key "eval_" +
    name: the evaluation spec's only)."""
    import json
    from pathlib import Path

    from unifloral_kit.datasets.build import write_dataset

    ep = three_step_episode(rewards=np.ones(3))
    write_dataset(dataset_id, [ep], "InvertedPendulum-v5", None, None, "specs edited")
    meta_path = Path(minari_root) / dataset_id / "data" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    for key in ("env_spec", "eval_env_spec"):
        edited = json.loads(meta[key])
        for name, value in spec.items():
            if key == "eval_env_spec" or not name.startswith("eval_"):
                edited[name.removeprefix("eval_")] = value
        meta[key] = json.dumps(edited)
    meta_path.write_text(json.dumps(meta))
    return dataset_id


def test_unrecoverable_env_names_env_and_package(minari_root):
    robot = dict(id="SomeRobot-v9", entry_point="some_robot_pkg.envs:SomeRobotEnv")
    name = tiny_dataset_with_specs(
        minari_root, "unifloral-test/invertedpendulum/brokenenv-v0", **robot
    )
    with pytest.raises(SystemExit) as e:
        kit.load_dataset(name)
    assert "'SomeRobot-v9' cannot be built" in str(e.value)
    assert "it needs the package 'some-robot-pkg' (pip install some-robot-pkg)" in str(e.value)


def test_the_evaluation_environment_is_the_datasets_evaluation_spec(minari_root):
    """minari's eval_env_spec, not the collection's env_spec, is what the policy is scored on."""
    name = tiny_dataset_with_specs(
        minari_root, "unifloral-test/invertedpendulum/evalspec-v0", eval_max_episode_steps=77
    )
    assert kit.load_dataset(name)[1].env_spec.max_episode_steps == 77


def test_observations_narrower_than_the_environments_are_refused(minari_root):
    """A dataset whose observation width is not its environment's fails in one line naming
    both."""
    double = dict(
        id="InvertedDoublePendulum-v5",
        entry_point=gym.spec("InvertedDoublePendulum-v5").entry_point,
    )
    name = tiny_dataset_with_specs(
        minari_root, "unifloral-test/invertedpendulum/width-v0", **double
    )
    with pytest.raises(
        SystemExit, match="observations have 4 dims, env InvertedDoublePendulum-v5 has 9"
    ):
        kit.load_dataset(name)


@pytest.mark.parametrize(
    "env_id",
    [
        "Hopper-v5",
        "HalfCheetah-v5",
        "Walker2d-v5",
        "AdroitHandPen-v1",
        "FrankaKitchen-v1",
        "PointMaze_Large-v3",
        "AntMaze_Large_Diverse_GR-v4",
    ],
)
def test_every_aliased_env_family_constructs_resets_and_steps(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    for _ in range(3):
        env.step(env.action_space.sample())
    env.close()


def test_local_datasets_listed_by_minari(pendulum_expert):
    assert pendulum_expert in minari.list_local_datasets()


def test_next_action_is_the_following_dataset_action(pendulum_mixed):
    data, info = kit.load_dataset(pendulum_mixed)
    ends = np.append(np.flatnonzero(data.timestep[1:] == 0) + 1, len(data.timestep))
    inner = np.setdiff1d(np.arange(len(data.obs)), ends - 1)
    np.testing.assert_array_equal(data.next_action[inner], data.action[inner + 1])
    np.testing.assert_array_equal(data.next_action[ends - 1], data.action[ends - 1])


def test_malformed_local_id_is_a_clear_error():
    with pytest.raises(
        SystemExit, match="is not of the form unifloral-local/<env>/<level>-v<version>"
    ):
        kit.load_dataset("unifloral-local/hopper-medium-v0")


def test_a_concatenated_dataset_holds_every_part_in_order(
    pendulum_expert, pendulum_mixed, monkeypatch
):
    """D4RL's medium-expert is two Minari datasets end to end: every transition and every
    episode's return of the first, then of the second; evaluation uses the first's environment."""
    monkeypatch.setitem(kit.D4RL_TO_MINARI, "pendulum-both", (pendulum_expert, pendulum_mixed))
    both, info = kit.load_dataset("pendulum-both")
    parts = [kit.load_dataset(name) for name in (pendulum_expert, pendulum_mixed)]
    for field, x in zip(both._fields, both):
        np.testing.assert_array_equal(x, np.concatenate([getattr(p[0], field) for p in parts]))
    np.testing.assert_array_equal(
        info.episode_returns, np.concatenate([p[1].episode_returns for p in parts])
    )
    assert info.dataset_id == f"{pendulum_expert}+{pendulum_mixed}"


def test_an_episode_becomes_aligned_rescaled_transitions_by_hand():
    """One episode of 3 steps with 3-dim actions in a box [low, high] (one action outside it):
    (o_t, a_t, r_t, o_t+1, terminal_t, a_t+1 or a_t at the end, t), actions mapped to [-1, 1] by
    2 (a - low) / (high - low) - 1 and clipped; mismatched lengths are one clear error."""
    low, high = np.array([-2.0, 0.0, -1.0]), np.array([2.0, 4.0, 3.0])
    obs = np.arange(8, dtype=np.float32).reshape(4, 2)
    actions = np.array([[0.0, 1.0, 3.0], [2.0, 4.0, -1.0], [-6.0, 9.0, 1.0]], np.float32)
    ep = SimpleNamespace(
        id=0,
        observations=obs,
        actions=actions,
        rewards=np.array([1.0, 2.0, 3.0], np.float32),
        terminations=np.array([False, False, True]),
    )
    t = kit.episode_transitions("toy", ep, low, high)
    scaled = np.array([[0.0, -0.5, 1.0], [1.0, 1.0, -1.0], [-1.0, 1.0, 0.0]])
    np.testing.assert_array_equal(t.obs, obs[:3])
    np.testing.assert_array_equal(t.next_obs, obs[1:])
    np.testing.assert_allclose(t.action, scaled, atol=1e-6)
    np.testing.assert_allclose(t.next_action, scaled[[1, 2, 2]], atol=1e-6)
    np.testing.assert_array_equal(t.reward, ep.rewards)
    np.testing.assert_array_equal(t.done, ep.terminations)
    np.testing.assert_array_equal(t.timestep, [0, 1, 2])
    for broken in (dict(observations=obs[:3]), dict(terminations=ep.terminations[:2])):
        with pytest.raises(SystemExit, match="episode 0: mismatched lengths"):
            kit.episode_transitions("toy", SimpleNamespace(**{**vars(ep), **broken}), low, high)


def test_a_score_needs_both_reference_scores():
    info = kit.DatasetInfo("x", None, None, None, 5.0, None, np.zeros(1))
    assert info.score(np.array([1.0])) is None
    assert info._replace(ref_min_score=None, ref_max_score=5.0).score(np.array([1.0])) is None


def test_the_download_probe_asks_the_datasets_host_on_443_within_5_s(monkeypatch):
    """Before a download, one connection to Minari's host decides in seconds whether there is a
    network (a download without one retries for minutes): its host, port and timeout, read through
    a connection that refuses."""
    asked = []

    def refuse(address, timeout):
        asked.append((address, timeout))
        raise OSError("refused by the test")

    monkeypatch.setattr(kit.socket, "create_connection", refuse)
    with pytest.raises(SystemExit, match=r"cannot be downloaded \(no network: refused by the test"):
        kit.download("mujoco/hopper/medium-v0", "hopper-medium")
    assert asked == [(("huggingface.co", 443), 5)]
