"""The world model (dynamics.py) and the model-based methods that load it: MOPO, MOReL, COMBO."""

import dataclasses
import json
import signal
import subprocess
import sys
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tyro
import yaml

import helpers
from conftest import REPO, episode_mean_return, load_method
from unifloral_kit import checkpoints
from unifloral_kit.data import Transitions
from unifloral_kit.records import iter_records, load_record
from unifloral_kit.run import Options, run
from unifloral_kit.sweep import SweepArgs, sweep

dyn, mopo, morel, combo = (load_method(m) for m in ("dynamics", "mopo", "morel", "combo"))
uni = load_method("unifloral")
SMALL_MODEL = dict(num_layers=3, layer_size=64, batch_size=64)
# MBPO's recipe (standardised units, swish, each member its own order), which early stopping and
# the tests of what a model learns use; the released recipe is the default (test_released.py).
MBPO = dict(activation="swish", standardise=True, member_order="own")
FAST = dict(
    **helpers.FAST,
    num_critics=5,
    rollout_batch_size=500,
    rollout_interval=250,
)


def elites_model(params, norm, elites):
    """The trained elites of a 2x64 linear-system ensemble as a WorldModel (no dataset statistics,
    no termination rule)."""
    elite_params = jax.tree.map(lambda p: p[elites], params)
    zeros = (jnp.zeros(()),) * 4
    norm_arrays = (jnp.asarray(norm[k]) for k in norm)
    member = dyn.Member(4, 2, 64, "swish")
    return dyn.WorldModel(elite_params, *norm_arrays, *zeros, member, "", False)


def linear_system(n=4000, seed=0):
    # one system; the seed draws its inputs
    system, rng = np.random.default_rng(0), np.random.default_rng(seed)
    A, B = 0.9 * np.linalg.qr(system.normal(size=(3, 3)))[0], system.normal(size=(3, 2))
    obs, action = rng.normal(size=(n, 3)), rng.uniform(-1, 1, (n, 2))
    next_obs = obs @ A.T + action @ B.T
    reward = obs @ np.array([1.0, -0.5, 0.2]) + action @ np.array([0.3, 0.1])
    f = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return Transitions(
        f(obs),
        f(action),
        f(reward),
        f(next_obs),
        np.zeros(n, np.float32),
        f(action),
        np.zeros(n, np.float32),
    )


@pytest.mark.slow
def test_dynamics_learns_a_linear_system():
    """s' = As + Ba, r = c.s + d.a: the holdout error (normalised units, where predicting the mean
    change scores 1.0) falls below 1%, and the elites predict the true change and reward in data
    units."""
    data = linear_system()
    args = dyn.Args(
        num_epochs=80,
        patience=80,
        holdout_units="standardised",
        **{**SMALL_MODEL, **MBPO, "num_layers": 2, "batch_size": 128},
    )
    params, norm, errors, elites, _ = dyn.train(args, data)
    assert errors[elites].max() < 0.01, errors
    model = elites_model(params, norm, elites)
    test = linear_system(500, seed=1)
    mean, std = model.predict(test.obs, test.action)
    truth = np.concatenate([test.next_obs - test.obs, test.reward[:, None]], 1)
    assert np.mean((np.asarray(mean) - truth) ** 2) < 0.01 * np.mean((truth - truth.mean(0)) ** 2)
    assert mean.shape == std.shape == (5, 500, 4) and (np.asarray(std) > 0).all()


@pytest.mark.slow
def test_dynamics_beats_predicting_no_change_on_hopper(hopper_random, tmp_path):
    path = dyn.main(
        dyn.Args(dataset=hopper_random, results_dir=str(tmp_path), num_epochs=30, **SMALL_MODEL)
    )
    model = dyn.load_world_model(str(path), str(tmp_path), hopper_random, 11, 3)
    env, rng, rows = gym.make("Hopper-v5"), np.random.default_rng(5), []
    obs, _ = env.reset(seed=123)  # fresh transitions, not the training data
    for _ in range(500):
        action = rng.uniform(-1, 1, 3)
        next_obs, reward, term, trunc, _ = env.step(action)
        rows.append((obs, action, next_obs))
        obs = env.reset()[0] if term or trunc else next_obs
    o, a, n = (np.asarray(x, np.float32) for x in zip(*rows))
    predicted = np.asarray(model.predict(o, a)[0][..., :-1]).mean(0)
    assert np.mean((predicted - (n - o)) ** 2) < 0.5 * np.mean((n - o) ** 2)


def test_checkpoint_round_trip_and_refusals(
    pendulum_model, pendulum_random, pendulum_expert, tmp_path
):
    results, path = pendulum_model
    header, _ = dyn.read_header(path)
    assert (
        header["dataset_id"] == pendulum_random
        and header["termination"]["name"] == "inverted_pendulum"
    )
    assert (
        len(header["elites"]) == 5
        and len(header["holdout_errors"]) == 7
        and header["mean_disagreement"] > 0
    )
    # format 2 says what the model learned from and the rows of MOReL's released statistic
    assert header["format"] == 2 and header["transitions"] == "episode"
    assert header["statistic_rows"] == 3000 and header["disagreement_reward"] is True
    # the default: newest for the dataset
    model = dyn.load_world_model(None, str(results), pendulum_random, 4, 1)
    assert jax.tree.leaves(model.params)[0].shape[0] == 5
    data, _ = dyn.load_dataset(pendulum_random)
    mean, _ = model.predict(data.obs[:50], data.action[:50])
    assert (
        np.abs(np.asarray(mean[..., :-1]).mean(0) - (data.next_obs[:50] - data.obs[:50])).mean()
        < 0.05
    )

    def refused(match, *args):
        with pytest.raises(SystemExit, match=match) as e:
            dyn.load_world_model(*args)
        assert "\n" not in str(e.value)

    refused(
        "trained for another dataset: dataset_id", str(path), str(results), pendulum_expert, 4, 1
    )
    refused("obs_dim 4", str(path), str(results), pendulum_random, 5, 1)
    refused(
        "no dynamics checkpoint for .* train one with: python algorithms/dynamics.py",
        None,
        str(tmp_path),
        pendulum_random,
        4,
        1,
    )
    raw = path.read_bytes()
    for name, blob in [
        ("truncated", raw[:-100]),
        ("flipped", raw[:-10] + bytes([raw[-10] ^ 1]) + raw[-9:]),
    ]:
        (tmp_path / name).write_bytes(blob)
        refused("corrupt or truncated", str(tmp_path / name), str(results), pendulum_random, 4, 1)
    (tmp_path / "other").write_bytes(b"PK\x03\x04 not a checkpoint")
    refused(
        "is not a unifloral dynamics checkpoint",
        str(tmp_path / "other"),
        str(results),
        pendulum_random,
        4,
        1,
    )
    (tmp_path / "headless").write_bytes(checkpoints.MAGIC + b'{"format": 1}\n' + b"payload")
    refused(
        "invalid header .fields missing",
        str(tmp_path / "headless"),
        str(results),
        pendulum_random,
        4,
        1,
    )
    first, rest = raw[len(checkpoints.MAGIC) :].split(b"\n", 1)
    (tmp_path / "newer").write_bytes(
        checkpoints.MAGIC + json.dumps({**json.loads(first), "format": 99}).encode() + b"\n" + rest
    )
    refused("format 99, newer", str(tmp_path / "newer"), str(results), pendulum_random, 4, 1)


def test_checkpoint_is_never_overwritten_unless_asked(pendulum_random, tmp_path):
    target = tmp_path / "model.dynamics"
    target.write_bytes(b"precious")
    args = dyn.Args(dataset=pendulum_random, checkpoint=str(target), num_epochs=1, **SMALL_MODEL)
    with pytest.raises(SystemExit, match="exists"):
        dyn.main(args)
    assert target.read_bytes() == b"precious"
    dyn.main(dyn.Args(**{**vars(args), "overwrite": True}))
    assert dyn.read_header(target)[0]["epochs"] == 1


KEYWORDS = [
    dict(exclude_current_positions_from_observation=False),
    dict(terminate_when_unhealthy=False),
]


@pytest.mark.parametrize(
    "env_id, kwargs",
    [
        (e, {})
        for e in ("Hopper-v5", "Walker2d-v5", "Ant-v5", "HalfCheetah-v5", "InvertedPendulum-v5")
    ]
    + [(e, KEYWORDS[0]) for e in ("Hopper-v5", "Walker2d-v5", "Ant-v5")]
    + [("Hopper-v5", KEYWORDS[1])],
)
def test_termination_rule_agrees_with_the_environment(env_id, kwargs):
    """Random actions, with resets, in the real environment (defaults, and the keyword arguments
    that move z in the observation or switch termination off): the rule's verdict on each next
    observation equals the environment's own `terminated` on every transition (and the environments
    that can terminate do)."""
    env = gym.make(env_id, **kwargs)
    rule, rng = dyn.termination_rule(env.spec), np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    verdicts, truth = [], []
    for _ in range(2000):
        obs, _, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
        verdicts.append(bool(dyn.terminated(rule, obs.astype(np.float32)[None])[0]))
        truth.append(term)
        if term or trunc:
            obs, _ = env.reset()
    assert verdicts == truth
    assert any(truth) == (
        env_id != "HalfCheetah-v5" and kwargs.get("terminate_when_unhealthy", True)
    )


def test_environment_without_a_rule_is_refused():
    with pytest.raises(
        SystemExit, match="no termination rule for environment 'Pusher-v5'.*supported: Hopper-v5"
    ):
        dyn.termination_rule(gym.spec("Pusher-v5"))


def model_args(module, pendulum_model, pendulum_random, **overrides):
    """A model-based file's Args on the pendulum world model at the learning tests' budget."""
    results, path = pendulum_model
    # MOReL's 0.01 of a 64-row batch would be no real row
    real = {"real_ratio": 0.05} if module is morel else {}
    return module.Args(dataset=pendulum_random, dynamics=str(path), **{**FAST, **real, **overrides})


def model_state(module, pendulum_model, pendulum_random, **overrides):
    args = model_args(module, pendulum_model, pendulum_random, **overrides)
    data, _ = module.load_dataset(pendulum_random)
    return args, jax.device_put(data), module.create_state(args, 4, 1, jax.random.PRNGKey(0))


def stored(state, slot):
    return jax.tree.map(
        lambda x: np.asarray(x[slot, : int(state.buffer.sizes[slot])]), state.buffer.data
    )


def test_model_buffer_is_a_fifo_of_the_newest_rollout_batches(pendulum_model, pendulum_random):
    args, data, state = model_state(
        mopo,
        pendulum_model,
        pendulum_random,
        rollout_batch_size=16,
        rollout_length=3,
        model_retain_epochs=3,
    )
    rollout = jax.jit(lambda s, k: mopo.rollout(args, s, data, k)[0])
    batches = []
    for k in range(5):  # five rollout batches into three slots
        state = rollout(
            state._replace(actor=state.actor.replace(step=k * args.rollout_interval)),
            jax.random.PRNGKey(k),
        )
        batches.append(stored(state, k % 3))
    for k in (2, 3, 4):  # exactly the newest three remain, each in the slot it was written to
        np.testing.assert_array_equal(stored(state, k % 3).obs, batches[k].obs)

    def rows(t):  # a transition's identity
        return np.concatenate([t.obs, t.action, t.next_obs], 1)

    kept = np.concatenate([rows(b) for b in batches[2:]])
    # the oldest batch is gone
    assert not any((kept == row).all(1).any() for row in rows(batches[0]))
    sample = rows(jax.tree.map(np.asarray, state.buffer.sample(2000, jax.random.PRNGKey(9))))
    assert all((kept == row).all(1).any() for row in sample)  # draws only stored transitions
    # ... and every one of them
    assert len({tuple(r) for r in sample}) == len({tuple(r) for r in kept})


def test_no_stored_transition_follows_a_predicted_terminal(pendulum_model, pendulum_random):
    """An untrained policy topples the modelled pole within a few steps. Every stored transition
    must start from a non-terminal state (a step after a terminal would start from one), and some
    must end in one."""
    args, data, state = model_state(
        mopo, pendulum_model, pendulum_random, rollout_batch_size=400, rollout_length=10
    )
    state = jax.jit(lambda s, k: mopo.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(1))
    kept, rule = stored(state, 0), json.loads(state.model.termination)
    assert kept.done.sum() > 50 and len(kept.obs) < 400 * 10
    assert not np.asarray(dyn.terminated(rule, kept.obs)).any()
    np.testing.assert_array_equal(
        kept.done, np.asarray(dyn.terminated(rule, kept.next_obs), np.float32)
    )


def test_a_prediction_is_each_elites_gaussian_in_data_units_for_inputs_of_any_leading_shape(
    pendulum_model, pendulum_random
):
    """WorldModel.predict by hand: inputs standardised by the training statistics, each elite's
    network, its mean and std mapped back to the targets' units; (2, 5, dim) inputs give the same
    numbers as those ten rows in one batch. The targets' statistics are set away from the
    released model's (mean 0, std 1), as MBPO's standardised targets have them."""
    _, data, state = model_state(mopo, pendulum_model, pendulum_random)
    model = state.model.replace(
        out_mean=jnp.linspace(-1.0, 2.0, 5), out_std=jnp.linspace(0.5, 3.0, 5)
    )
    obs, action = np.asarray(data.obs[:10]), np.asarray(data.action[:10])
    mean, std = model.predict(obs, action)
    x = (np.concatenate([obs, action], 1) - model.in_mean) / model.in_std
    for e in range(len(mean)):
        elite = jax.tree.map(lambda p: p[e], model.params)
        out, logvar = model.member.apply(elite, x)
        np.testing.assert_allclose(mean[e], out * model.out_std + model.out_mean, rtol=1e-5)
        np.testing.assert_allclose(std[e], np.exp(0.5 * logvar) * model.out_std, rtol=1e-5)
    stacked = model.predict(obs.reshape(2, 5, 4), action.reshape(2, 5, 1))
    for a, b in zip(stacked, (mean, std)):
        np.testing.assert_allclose(np.asarray(a).reshape(b.shape), b, rtol=1e-6)


def test_the_released_statistic_is_the_largest_distance_between_two_elite_predictions(
    pendulum_model, pendulum_random
):
    """dataset_statistics on 700 rows in chunks of 256, by brute force: the released statistic is
    the largest distance between any elite's predicted (change, reward) for one of the 500 rows
    released_rows draws and any elite's for another; then the mean and maximum disagreement over
    every row and the smallest reward."""
    _, data, state = model_state(morel, pendulum_model, pendulum_random)
    model, part = state.model, jax.tree.map(lambda x: np.asarray(x[:700]), data)
    mean, largest, cross, min_reward = dyn.dataset_statistics(model, part, seed=3, chunk=256)
    rows = dyn.released_rows(700, 3)
    points = np.asarray(model.predict(part.obs[rows], part.action[rows])[0], np.float64)
    points = points.reshape(-1, 5)  # (elites x 500 rows, change and reward)
    squared = (points**2).sum(1)
    gram = squared[:, None] + squared[None] - 2 * points @ points.T
    assert len(rows) == 500 and cross == pytest.approx(np.sqrt(gram.max()), rel=1e-5)
    disagreement = np.asarray(model.disagreement(model.predict(part.obs, part.action)[0]))
    assert (mean, largest) == pytest.approx((disagreement.mean(), disagreement.max()), rel=1e-5)
    assert min_reward == float(part.reward.min())


def test_the_holdout_error_is_each_members_mean_squared_error_in_chunks_of_any_size():
    """make_holdout_error on 80 rows, in one chunk and in chunks of 16 and 32 (the last one padded):
    each member's mean squared error of its predicted mean, by hand, weighted by scale**2."""
    r = np.random.default_rng(4)
    x, y = (jnp.asarray(r.normal(size=(80, n)), jnp.float32) for n in (6, 5))
    member = dyn.Member(5, 2, 16, "swish")
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    params = jax.vmap(lambda k: member.init(k, x[:1]))(keys)
    scale = np.linspace(0.5, 2.0, 5)
    mean = np.asarray(jax.vmap(member.apply, in_axes=(0, None))(params, x)[0])
    by_hand = (((mean - np.asarray(y)) ** 2) * scale**2).mean((1, 2))
    for chunk in (8192, 16, 32):
        error = dyn.make_holdout_error(member, x, y, chunk=chunk, scale=scale)(params)
        np.testing.assert_allclose(np.asarray(error), by_hand, rtol=1e-5)


def test_morel_disagreement_is_zero_for_identical_members_and_positive_otherwise(
    pendulum_model, pendulum_random
):
    _, data, state = model_state(morel, pendulum_model, pendulum_random)
    assert state.model.disagreement_reward  # the world model's default: the released form
    model = state.model.replace(disagreement_reward=False)  # MOReL's paper: the state change
    obs, action = data.obs[:100], data.action[:100]
    assert (np.asarray(model.disagreement(model.predict(obs, action)[0])) > 0).all()
    clones = model.replace(
        params=jax.tree.map(lambda p: jnp.broadcast_to(p[:1], p.shape), model.params)
    )
    np.testing.assert_array_equal(
        np.asarray(clones.disagreement(clones.predict(obs, action)[0])), 0.0
    )
    by_hand = max(
        np.linalg.norm(m1 - m2)
        for m1 in np.asarray(model.predict(obs[:1], action[:1])[0][:, 0, :-1])
        for m2 in np.asarray(model.predict(obs[:1], action[:1])[0][:, 0, :-1])
    )
    np.testing.assert_allclose(
        model.disagreement(model.predict(obs[:1], action[:1])[0])[0], by_hand, rtol=1e-5
    )
    # --disagreement_reward True (the default, the released file's): the reward column counts too
    means = np.asarray(model.predict(obs[:1], action[:1])[0][:, 0])
    with_reward = max(np.linalg.norm(m1 - m2) for m1 in means for m2 in means)
    released = state.model
    got = released.disagreement(released.predict(obs[:1], action[:1])[0])[0]
    np.testing.assert_allclose(got, with_reward, rtol=1e-5)
    assert with_reward > by_hand


def test_morel_halts_unknown_transitions_with_the_penalty_reward(pendulum_model, pendulum_random):
    """Threshold 0: every transition is unknown (the elites always disagree a little): each rollout
    halts at its first step with the dataset's smallest reward plus the offset."""
    args, data, state = model_state(
        morel, pendulum_model, pendulum_random, threshold_coef=0.0, term_penalty_offset=-50.0
    )
    state = jax.jit(lambda s, k: morel.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(2))
    kept = stored(state, 0)
    assert len(kept.obs) == args.rollout_batch_size and kept.done.all()
    np.testing.assert_allclose(kept.reward, float(data.reward.min()) - 50.0)


def test_mopo_beats_the_random_dataset(pendulum_model, pendulum_random, learned):
    (results, _), (seed, check) = pendulum_model, learned
    args = mopo.Args(
        seed=seed, dataset=pendulum_random, num_updates=3000, results_dir=str(results), **FAST
    )
    rec = load_record(mopo.main(args))
    # Gains over the random dataset, seeds 0-4 (the released world model): 33, 27, 15, 29, 27;
    # the margin is 70% of 14.6.
    check(rec.returns.mean(), episode_mean_return(pendulum_random), 10)
    # the record alone (no world model) reproduces its evaluation
    _, info = mopo.load_dataset(pendulum_random)
    again = mopo.evaluate(
        mopo.make_act(args, 1),
        rec.params,
        info,
        10,
        args.eval_workers,
        mopo.evaluation_seed(args.seed),
    )
    np.testing.assert_array_equal(again, rec.returns)


@pytest.mark.slow
@pytest.mark.parametrize("module", [morel, combo], ids=["morel", "combo"])
def test_morel_and_combo_run_end_to_end(module, pendulum_model, pendulum_random):
    results, _ = pendulum_model
    extra = {"cql_num_samples": 4} if module is combo else {"real_ratio": 0.05}
    rec = load_record(
        module.main(
            module.Args(
                dataset=pendulum_random, num_updates=1000, results_dir=str(results), **FAST, **extra
            )
        )
    )
    assert (
        rec.meta["algorithm"] == module.ALGORITHM
        and len(rec.returns) == 10
        and np.isfinite(rec.returns).all()
    )


def test_missing_checkpoint_names_the_command_that_trains_one(pendulum_random, tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            str(REPO / "algorithms/mopo.py"),
            "--dataset",
            pendulum_random,
            "--results_dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    last = out.stderr.strip().splitlines()[-1]
    assert (
        out.returncode == 1
        and last.startswith("error: no dynamics checkpoint")
        and "algorithms/dynamics.py" in last
    )


@pytest.mark.slow
def test_a_model_based_run_resumes_bit_identically(pendulum_model, pendulum_random, tmp_path):
    """The world model and the rollout buffer travel in the checkpoint: a run stopped by SIGTERM
    after its first checkpoint and resumed gives the record of a run never stopped (rollouts every
    250 updates, chunks of 250)."""
    _, path = pendulum_model
    settings = dict(
        FAST,
        dataset=pendulum_random,
        dynamics=str(path),
        num_updates=750,
        eval_interval=250,
        eval_final_episodes=4,
    )
    flags = [
        x
        for k, v in settings.items()
        for x in (f"--{k}", *map(str, v if isinstance(v, tuple) else (v,)))
    ]
    stopped = tmp_path / "stopped"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "unifloral_kit.run",
            "algorithms/mopo.py",
            *flags,
            "--results_dir",
            str(stopped),
            "--checkpoint_interval_s",
            "0",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while (
        not list(stopped.glob(".inprogress/*/checkpoint.msgpack"))
        and time.time() < deadline
        and proc.poll() is None
    ):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert (
        proc.wait() == 1 and "--resume_id" in proc.stderr.read() and not list(stopped.glob("*.npz"))
    )
    resumed = load_record(
        run(mopo, mopo.Args(**settings, results_dir=str(stopped)), Options(resume=True))
    )
    straight = load_record(mopo.main(mopo.Args(**settings, results_dir=str(tmp_path / "straight"))))
    assert all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(straight.params))
    )
    np.testing.assert_array_equal(resumed.returns, straight.returns)
    assert resumed.meta["history"] == straight.meta["history"]


@pytest.mark.slow
def test_the_runner_writes_mopos_record_as_the_file_does_and_packs_two_policies(
    pendulum_model, pendulum_random, tmp_path
):
    """The world model and the rollout buffer are in MOPO's state: through the runner, one policy
    writes the file's record bit for bit; packed, each policy rolls out in its own buffer, and
    policy 0 is the run started alone (float tolerance: the vmapped program may round sums
    differently)."""
    _, path = pendulum_model
    settings = dict(
        FAST,
        dataset=pendulum_random,
        dynamics=str(path),
        num_updates=250,
        eval_interval=250,
        eval_final_episodes=4,
    )
    alone = load_record(mopo.main(mopo.Args(**settings, results_dir=str(tmp_path / "file"))))
    ran = load_record(run(mopo, mopo.Args(**settings, results_dir=str(tmp_path / "runner"))))
    assert all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(alone.params), jax.tree.leaves(ran.params))
    )
    np.testing.assert_array_equal(alone.returns, ran.returns)
    assert alone.meta["history"] == ran.meta["history"]
    default = mopo.Args().penalty_coef
    packed = run(
        mopo,
        mopo.Args(**settings, results_dir=str(tmp_path / "packed")),
        Options(num_policies=2),
        {"penalty_coef": [default, 5.0]},
    )
    ours = [load_record(p) for p in packed]
    assert [r.meta["args"]["penalty_coef"] for r in ours] == [default, 5.0]
    assert ours[1].meta["args"]["seed"] == 1
    for a, b in zip(jax.tree.leaves(ours[0].params), jax.tree.leaves(alone.params)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * max(np.abs(b).max(), 1e-6))


def test_dynamics_config_parses_with_its_args():
    cfg = yaml.safe_load((REPO / "configs/dynamics.yaml").read_text())
    assert cfg["program"] == "algorithms/dynamics.py"
    args = dyn.Args(**{k: v["value"] for k, v in cfg["parameters"].items()})
    assert (
        args.num_members,
        args.num_elites,
        args.num_layers,
        args.layer_size,
        args.holdout_ratio,
    ) == (7, 5, 4, 200, 0.2)


@pytest.mark.slow
def test_a_model_based_sweep_trains_one_world_model_first_and_shares_it(
    pendulum_random, tmp_path, capsys
):
    tiny_model = {
        "program": "algorithms/dynamics.py",
        "method": "grid",
        "parameters": {
            k: {"value": v} for k, v in {**SMALL_MODEL, "num_epochs": 5, "layer_size": 16}.items()
        },
    }
    (tmp_path / "dynamics.yaml").write_text(yaml.safe_dump(tiny_model))
    run = {
        "dataset": pendulum_random,
        "num_updates": 200,
        "eval_interval": 100,
        "eval_episodes": 1,
        "eval_workers": 2,
        "eval_final_episodes": 2,
        "batch_size": 16,
        "hidden_dims": [16],
        "num_critics": 2,
        "rollout_interval": 100,
        "rollout_batch_size": 50,
        "real_ratio": 0.25,
    }
    cfg = {
        "program": "algorithms/mopo.py",
        "method": "random",
        "parameters": {
            **{k: {"value": v} for k, v in run.items()},
            "penalty_coef": {"values": [0.5, 1.0]},
            "seed": {"values": [0, 1, 2]},
        },
    }
    (tmp_path / "mopo.yaml").write_text(yaml.safe_dump(cfg))
    results = tmp_path / "results"
    sweep_args = SweepArgs(
        config=str(tmp_path / "mopo.yaml"),
        runs=1,
        results_dir=str(results),
        dynamics_config=str(tmp_path / "dynamics.yaml"),
    )
    assert sweep(sweep_args)["done"] == 1
    assert "no world model for" in capsys.readouterr().out
    # the second run: the same model, no retraining
    assert sweep(dataclasses.replace(sweep_args, runs=2))["done"] == 1
    out = capsys.readouterr().out
    assert "world model for" in out and "training one first" not in out
    models = list((results / "dynamics").glob("*.dynamics"))
    assert len(models) == 1 and {r.meta["args"]["dynamics"] for r in iter_records(results)} == {
        str(models[0])
    }


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(rollout_length=0), "--rollout_length must be positive"),
        (
            dict(real_ratio=1.0),
            "--real_ratio 1.0 of --batch_size 64 must give at least 1 real and 1 model row",
        ),
        (dict(real_ratio=0.01), "--real_ratio 0.01 of --batch_size 64 must give at least 1 real"),
        (dict(normalize_obs=True), "--normalize_obs True is not supported"),
    ],
)
def test_bad_model_based_settings_fail_in_one_line(
    overrides, message, pendulum_model, pendulum_random
):
    with pytest.raises(SystemExit, match=message) as e:
        model_state(mopo, pendulum_model, pendulum_random, **overrides)
    assert "\n" not in str(e.value)


NOISE = np.array([0.1, 0.2, 0.4, 0.1])  # per output: the three state changes and the reward


@pytest.mark.slow
def test_dynamics_recovers_the_noise_of_a_linear_system():
    """Gaussian noise of known std on each predicted dimension: the elites' predicted std, averaged
    over fresh inputs, is within 10% of it per dimension (an NLL with the wrong sign, or without its
    variance term, cannot learn it)."""
    clean, rng = linear_system(20_000), np.random.default_rng(3)
    noise = rng.normal(size=(len(clean.obs), 4)) * NOISE
    data = clean._replace(
        next_obs=clean.next_obs + noise[:, :3].astype(np.float32),
        reward=clean.reward + noise[:, 3].astype(np.float32),
    )
    args = dyn.Args(
        num_epochs=60, patience=60, **{**SMALL_MODEL, **MBPO, "num_layers": 2, "batch_size": 256}
    )
    params, norm, _, elites, _ = dyn.train(args, data)
    model = elites_model(params, norm, elites)
    test = linear_system(2000, seed=1)
    std = np.asarray(model.predict(test.obs, test.action)[1]).mean((0, 1))
    np.testing.assert_allclose(std, NOISE, rtol=0.1)


@pytest.mark.slow
def test_early_stopping_keeps_each_members_best_snapshot_and_picks_elites_by_holdout_error():
    data, args = (
        linear_system(3000),
        dyn.Args(
            num_epochs=300,
            patience=3,
            min_improvement=0.05,
            num_members=4,
            num_elites=2,
            **{**SMALL_MODEL, **MBPO, "num_layers": 2},
        ),
    )
    params, norm, best, elites, epochs = dyn.train(args, data)
    assert epochs < args.num_epochs  # it stopped
    # the lowest holdout errors
    np.testing.assert_array_equal(elites, np.sort(np.argsort(best)[:2]))
    # The returned parameters are each member's best snapshot: their holdout error is the best one
    # recorded.
    x = np.concatenate([data.obs, data.action], 1)
    y = np.concatenate([data.next_obs - data.obs, data.reward[:, None]], 1)
    hold = np.random.default_rng(args.seed).permutation(len(x))[: int(args.holdout_ratio * len(x))]
    member = dyn.Member(4, 2, 64, "swish")
    error = dyn.make_holdout_error(
        member,
        jnp.asarray((x[hold] - norm["in_mean"]) / norm["in_std"]),
        jnp.asarray((y[hold] - norm["out_mean"]) / norm["out_std"]),
        scale=norm["out_std"],  # the default units: the targets' own
    )
    np.testing.assert_allclose(np.asarray(error(params)), best, rtol=1e-4)
    # in the targets' units: the standardised error weighted by each target's variance
    standardised = dyn.make_holdout_error(
        member,
        jnp.asarray((x[hold] - norm["in_mean"]) / norm["in_std"]),
        jnp.asarray((y[hold] - norm["out_mean"]) / norm["out_std"]),
    )
    assert not np.allclose(np.asarray(standardised(params)), best, rtol=1e-2)


@pytest.mark.parametrize("penalty_type", ["max_std", "ensemble_std"])
def test_the_mopo_penalty_lowers_model_rewards_by_eta_times_the_uncertainty(
    penalty_type, pendulum_model, pendulum_random
):
    """Rollouts with the same key at eta = 2.5 and eta = 0 store the same transitions; the rewards
    differ by exactly eta x u(s, a), u by hand from the elites' predictions for the stored (s, a).
    At eta = 0 they are the prediction: COMBO's unpenalised rollout with the same actor and key
    stores the same rewards."""
    kept = {}
    for eta in (0.0, 2.5):
        args, data, state = model_state(
            mopo,
            pendulum_model,
            pendulum_random,
            rollout_batch_size=300,
            rollout_length=3,
            penalty_coef=eta,
            penalty_type=penalty_type,
        )
        kept[eta] = stored(
            jax.jit(lambda s, k: mopo.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(4)), 0
        )
    # the same states to float rounding (two programs, which the quick tier's flags round apart)
    np.testing.assert_allclose(kept[0.0].next_obs, kept[2.5].next_obs, rtol=1e-6, atol=1e-7)
    mean, std = (np.asarray(x) for x in state.model.predict(kept[0.0].obs, kept[0.0].action))
    u = (
        np.linalg.norm(std, axis=-1).max(0)
        if penalty_type == "max_std"
        else np.linalg.norm(mean[..., :-1].std(0), axis=-1)
    )
    assert u.min() > 0
    np.testing.assert_allclose(kept[0.0].reward - kept[2.5].reward, 2.5 * u, rtol=1e-4, atol=1e-6)
    args, data, state = model_state(
        combo, pendulum_model, pendulum_random, rollout_batch_size=300, rollout_length=3
    )
    unpenalised = stored(
        jax.jit(lambda s, k: combo.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(4)), 0
    )
    np.testing.assert_allclose(unpenalised.reward, kept[0.0].reward, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("stat, coef", [("mean", 1.0), ("max", 0.3)])
def test_morel_halts_exactly_the_transitions_above_its_threshold(
    stat, coef, pendulum_model, pendulum_random
):
    args, data, state = model_state(
        morel,
        pendulum_model,
        pendulum_random,
        rollout_batch_size=300,
        rollout_length=1,
        threshold_coef=coef,
        threshold_stat=stat,
        term_penalty_offset=-50.0,
    )
    kept = stored(
        jax.jit(lambda s, k: morel.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(5)), 0
    )
    threshold = coef * float(
        state.model.mean_disagreement if stat == "mean" else state.model.max_disagreement
    )
    disagreement = np.asarray(
        state.model.disagreement(state.model.predict(kept.obs, kept.action)[0])
    )
    # leave out float ties at the threshold
    clear = np.abs(disagreement - threshold) > 1e-4 * threshold
    unknown = disagreement > threshold
    assert 0 < unknown[clear].sum() < clear.sum(), (threshold, disagreement)
    halted = kept.reward == np.float32(float(data.reward.min()) - 50.0)
    np.testing.assert_array_equal(halted[clear], unknown[clear])
    assert kept.done[unknown].all()


@pytest.mark.parametrize("module", [mopo, morel, combo], ids=["mopo", "morel", "combo"])
def test_rollout_rows_past_the_stored_count_are_zeros_and_non_finite_predictions_are_dropped(
    module, pendulum_model, pendulum_random
):
    """Long rollouts of an untrained policy end early: the rows after each slot's stored count are
    zeros (not 1e5s from stepping on past a terminal). A model whose predictions are not finite
    stores nothing and counts every drop."""
    args, data, state = model_state(
        module, pendulum_model, pendulum_random, rollout_batch_size=200, rollout_length=50
    )
    after, dropped = jax.jit(lambda s, k: module.rollout(args, s, data, k))(
        state, jax.random.PRNGKey(6)
    )
    count = int(after.buffer.sizes[0])
    assert 0 < count < 200 * 50 and int(dropped) == 0
    assert all((np.asarray(x[0, count:]) == 0).all() for x in jax.tree.leaves(after.buffer.data))
    assert np.abs(np.asarray(after.buffer.data.next_obs[0, :count])).max() < 100
    # every predicted change and reward infinite (or NaN where the network's output is 0)
    broken = state._replace(model=state.model.replace(out_std=state.model.out_std * np.inf))
    after, dropped = jax.jit(lambda s, k: module.rollout(args, s, data, k))(
        broken, jax.random.PRNGKey(6)
    )
    assert int(after.buffer.sizes[0]) == 0 and int(dropped) == 200


@pytest.mark.slow
@pytest.mark.parametrize(
    "module", [mopo, morel, combo, uni], ids=["mopo", "morel", "combo", "unifloral"]
)
def test_an_update_without_a_rollout_counts_no_dropped_model_step(
    module, pendulum_model, pendulum_random
):
    """A train step's rollout_nonfinite metric, on a model whose every prediction is infinite: the
    whole rollout batch on an update that rolls out (every second actor step) and 0 on the rest."""
    args, data, state = rollout_state(
        module,
        pendulum_model,
        pendulum_random,
        rollout_batch_size=32,
        rollout_length=2,
        rollout_interval=2,
    )
    state = state._replace(model=state.model.replace(out_std=state.model.out_std * np.inf))
    train_step = jax.jit(module.make_train_step(args, data))
    counts, expected = [], []
    for k in range(4):
        expected.append(32 if int(state.actor.step) % 2 == 0 else 0)
        state, metrics = train_step(state, jax.random.PRNGKey(k))
        counts.append(int(metrics["rollout_nonfinite"]))
    assert counts == expected and 0 in counts and 32 in counts, counts


def test_the_batch_has_the_real_and_model_rows_real_ratio_asks_for(
    pendulum_model, pendulum_random, monkeypatch
):
    # one class: the three files import it from dynamics.py
    sizes, model = {}, mopo.RolloutBuffer.sample
    for module, ratio in ((mopo, 0.25), (combo, 0.5), (morel, 0.1)):
        args, data, state = model_state(module, pendulum_model, pendulum_random, real_ratio=ratio)
        real = module.sample_batch
        monkeypatch.setattr(
            module,
            "sample_batch",
            lambda d, n, k, f=real: sizes.setdefault(module.ALGORITHM, []).append(n) or f(d, n, k),
        )
        monkeypatch.setattr(
            module.RolloutBuffer,
            "sample",
            lambda b, n, k, f=model: sizes[module.ALGORITHM].append(n) or f(b, n, k),
        )
        jax.eval_shape(module.make_train_step(args, data), state, jax.random.PRNGKey(0))
        assert sizes[module.ALGORITHM] == [int(64 * ratio), 64 - int(64 * ratio)], (
            module.ALGORITHM,
            sizes,
        )


def test_crafted_checkpoints_are_refused_in_one_line_and_discovery_skips_them(
    pendulum_model, pendulum_random, tmp_path, capsys
):
    """Consistent-looking files with one thing wrong: each refused in one line naming it, and a
    results directory holding them still finds its good checkpoint (naming the files it skipped)."""
    results, path = pendulum_model
    raw = path.read_bytes()
    first, payload = raw[len(checkpoints.MAGIC) :].split(b"\n", 1)
    header = json.loads(first)
    (tmp_path / "dynamics").mkdir()
    good = tmp_path / "dynamics" / "good.dynamics"
    good.write_bytes(raw)

    def crafted(name, payload=payload, **changes):
        blob = payload
        h = {
            **header,
            **changes,
            "payload_bytes": len(blob),
            "payload_sha256": __import__("hashlib").sha256(blob).hexdigest(),
        }
        out = tmp_path / "dynamics" / f"{name}.dynamics"
        out.write_bytes(checkpoints.MAGIC + json.dumps(h).encode() + b"\n" + blob)
        return out

    from flax import serialization

    cases = {
        "format-string": (dict(format="1"), "wrong type: format='1'"),
        "format-null": (dict(format=None), "wrong type: format=None"),
        "elite-out-of-range": (dict(elites=[0, 9]), r"elites \[0, 9\] must be"),
        "elite-repeated": (dict(elites=[1, 1, 2]), r"elites \[1, 1, 2\] must be"),
        "one-elite": (dict(elites=[0]), r"elites \[0\] must be at least 2"),
        "bad-rule": (dict(termination={"name": "hopper"}), "termination rule"),
        "bad-range": (
            dict(termination={"name": "ant", "z_index": 0, "z_range": "0.2-1.0"}),
            "termination rule",
        ),
        "unknown-transitions": (dict(transitions="d4rl"), "wrong type: transitions='d4rl'"),
        "negative-rows": (dict(statistic_rows=-1), "wrong type: statistic_rows=-1"),
        "reward-column-text": (dict(disagreement_reward="yes"), "disagreement_reward='yes'"),
        "bad-width": (dict(member=[3, -64, "swish"]), "member"),
        "bad-activation": (dict(member=[3, 64, "tanh"]), "member"),
        "wrong-shapes": (
            dict(
                obs_dim=4,
                payload=serialization.msgpack_serialize({"params": {}, "in_mean": np.zeros(3)}),
            ),
            "payload that does not match",
        ),
        "garbage": (dict(payload=b"\xc1\xc1 not msgpack"), "payload that does not match"),
    }
    for name, (changes, message) in cases.items():
        file = crafted(name, **{"payload": changes.pop("payload", payload), **changes})
        with pytest.raises(SystemExit, match=message) as e:
            dyn.load_world_model(str(file), str(tmp_path), pendulum_random, 4, 1)
        assert "\n" not in str(e.value) and str(e.value).startswith("error: "), name
    import os

    # the bad headers newer than the good file, the bad payloads older (discovery reads headers,
    # not payloads)
    for file in (tmp_path / "dynamics").glob("*.dynamics"):
        older = file == good or file.stem in ("wrong-shapes", "garbage")
        os.utime(file, (1e9, 1e9) if file == good else (5e8, 5e8) if older else (2e9, 2e9))
    capsys.readouterr()
    model = dyn.load_world_model(None, str(tmp_path), pendulum_random, 4, 1)
    out = capsys.readouterr().out
    assert f"loaded {good}" in out and "skipping" in out and "format-string" in out
    assert jax.tree.leaves(model.params)[0].shape[0] == len(header["elites"])


@pytest.mark.slow
def test_combo_pushes_q_down_at_model_states_relative_to_real_ones(pendulum_model, pendulum_random):
    """300 updates from the same state and keys with and without the conservative term: with it, Q
    at the model buffer's (s, a) falls relative to Q at the dataset's (s, a) (COMBO eq. 2; a sign
    flip raises it instead)."""
    gaps = {}
    for weight in (0.0, 10.0):
        args, data, state = model_state(
            combo,
            pendulum_model,
            pendulum_random,
            cql_min_q_weight=weight,
            cql_num_samples=4,
            lr=1e-3,
            rollout_batch_size=200,
            rollout_interval=100,
        )
        step = jax.jit(
            lambda s, k: jax.lax.scan(
                combo.make_train_step(args, data), s, jax.random.split(k, 300)
            )[0]
        )
        state = step(state, jax.random.PRNGKey(7))
        real = jax.tree.map(lambda x: x[:500], data)
        model = state.buffer.sample(500, jax.random.PRNGKey(8))

        def q(b):
            return float(state.critic.apply_fn(state.critic.params, b.obs, b.action).mean())

        gaps[weight] = q(real) - q(model)
    # the released world model (the default): 0.16 without the term, 0.24 with it
    assert gaps[10.0] > gaps[0.0] + 0.05, gaps


@pytest.mark.parametrize(
    "module", [mopo, morel, combo, uni], ids=["mopo", "morel", "combo", "unifloral"]
)
def test_a_model_step_is_the_elites_mean_plus_its_std_times_a_normal_draw(
    module, pendulum_model, pendulum_random
):
    """With every member a copy of one, each stored row's state change standardised by that
    member's predicted mean and std is a standard normal draw (mean 0, std 1 over 8,000 values)."""
    args, data, state = rollout_state(
        module, pendulum_model, pendulum_random, rollout_batch_size=2000, rollout_length=1
    )
    one = jax.tree.map(lambda p: jnp.broadcast_to(p[:1], p.shape), state.model.params)
    state = state._replace(model=state.model.replace(params=one))
    rows = stored(
        jax.jit(lambda s, k: module.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(7)), 0
    )
    mean, std = (np.asarray(x[0, :, :-1]) for x in state.model.predict(rows.obs, rows.action))
    z = (rows.next_obs - rows.obs - mean) / std
    assert z.size == 2000 * 4 and abs(z.mean()) < 0.05 and abs(z.std() - 1) < 0.05, z.std()


def rollout_state(module, pendulum_model, pendulum_random, **overrides):
    """model_state's (args, data, state), unifloral.py's under MoBRAC's config."""
    if module is not uni:
        return model_state(module, pendulum_model, pendulum_random, **overrides)
    widths = dict(actor_hidden_dims=(64, 64), critic_hidden_dims=(64, 64))
    run = dict(**helpers.EVAL, **widths, batch_size=64, **overrides)
    args = helpers.unifloral_config_args(
        "mobrac", dataset=pendulum_random, dynamics=str(pendulum_model[1]), **run
    )
    data, _ = uni.load_dataset(pendulum_random)
    return args, jax.device_put(data), uni.create_state(args, 4, 1, jax.random.PRNGKey(0))


# MOPO's penalty by the elites' disagreement (the std vanishes here), MOReL never halting
PENALTY = dict(penalty_coef=2.5, penalty_type="ensemble_std")
STEP_SETTINGS = {mopo: PENALTY, morel: dict(threshold_coef=1e6), combo: {}, uni: PENALTY}


@pytest.mark.parametrize("module", list(STEP_SETTINGS), ids=["mopo", "morel", "combo", "unifloral"])
def test_a_model_steps_change_and_reward_are_one_elites_and_every_elite_is_drawn(
    module, pendulum_model, pendulum_random
):
    """With every elite's log-variance bounded at -40 a step is its elite's mean: each stored row's
    state change is one elite's predicted change, its reward that elite's reward column (MOPO's
    and unifloral's minus 2.5 x the std of the elites' predicted changes, its norm; no halt), and
    each of the elites steps some of the rows."""
    args, data, state = rollout_state(
        module,
        pendulum_model,
        pendulum_random,
        rollout_batch_size=400,
        rollout_length=1,
        **STEP_SETTINGS[module],
    )
    bounds = {"max_logvar": -40.0, "min_logvar": -40.0}
    params = {**state.model.params["params"]}
    params.update({k: jnp.full_like(params[k], v) for k, v in bounds.items()})
    state = state._replace(model=state.model.replace(params={"params": params}))
    rows = stored(
        jax.jit(lambda s, k: module.rollout(args, s, data, k)[0])(state, jax.random.PRNGKey(8)), 0
    )
    mean = np.asarray(state.model.predict(rows.obs, rows.action)[0])  # (elites, rows, 4 + 1)
    distance = np.abs(mean[..., :-1] - (rows.next_obs - rows.obs)).max(-1)
    elite = distance.argmin(0)
    assert len(rows.obs) == 400 and distance.min(0).max() < 1e-5
    penalty = 2.5 * np.linalg.norm(mean[..., :-1].std(0), axis=-1) if module in (mopo, uni) else 0
    assert np.all(penalty > 0) or module in (morel, combo)
    reward = mean[elite, np.arange(400), -1] - penalty
    np.testing.assert_allclose(rows.reward, reward, rtol=1e-5, atol=1e-5)
    assert set(elite) == set(range(len(mean)))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(num_layers=0), "--num_layers must be positive (got 0)"),
        (dict(num_elites=8, num_members=7), "--num_elites (8) cannot exceed --num_members (7)"),
        (dict(num_elites=1), "--num_elites must be at least 2 (got 1)"),
        (dict(patience=-1), "--patience must be 0 or positive (got -1)"),
        (dict(holdout_ratio=0.0), "--holdout_ratio must be in (0, 1) (got 0.0)"),
        (dict(holdout_ratio=1.0), "--holdout_ratio must be in (0, 1) (got 1.0)"),
        (dict(holdout_ratio=1.5), "--holdout_ratio must be in (0, 1) (got 1.5)"),
    ],
)
def test_bad_dynamics_settings_fail_in_one_line(overrides, message):
    with pytest.raises(SystemExit) as e:
        dyn.check_args(dyn.Args(**overrides))
    assert str(e.value) == f"error: {message}"


def test_early_stopping_ends_a_run_without_improvement_and_prints_its_rate_and_eta(
    monkeypatch, capsys
):
    """No member improves by 1,000% an epoch, so at patience 2 training stops after two epochs and
    keeps the initial weights, whose holdout error is returned: the mean squared error of the
    predicted mean in the targets' own units. The normalisation (MBPO's standardised units) is
    the training split's mean and std (+1e-6); at 600 s an epoch the ETA of the 5-epoch bound is
    40 then 30 minutes."""
    monkeypatch.setattr(dyn, "time", helpers.Clock(0.0, 600.0))
    data = linear_system(400)
    args = dyn.Args(num_epochs=5, patience=2, min_improvement=10.0, num_members=3, num_elites=2)
    args = dataclasses.replace(args, num_layers=2, layer_size=16, batch_size=64, **MBPO)
    params, norm, best, elites, epochs = dyn.train(args, data)
    out = capsys.readouterr().out
    assert epochs == 2 and "stopping: no member improved by 1000% in 2 epochs" in out
    assert "0.00 epochs/s | ETA  40.0 min" in out and "0.00 epochs/s | ETA  30.0 min" in out
    x = np.concatenate([data.obs, data.action], 1)
    y = np.concatenate([data.next_obs - data.obs, data.reward[:, None]], 1)
    perm = np.random.default_rng(args.seed).permutation(len(x))
    hold, tr = perm[:80], perm[80:]
    np.testing.assert_allclose(norm["in_std"], x[tr].std(0) + 1e-6, rtol=1e-6)
    np.testing.assert_allclose(norm["out_std"], y[tr].std(0) + 1e-6, rtol=1e-6)
    np.testing.assert_allclose(norm["out_mean"], y[tr].mean(0), rtol=1e-6, atol=1e-7)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    member = dyn.Member(4, 2, 16, args.activation)
    initial = jax.vmap(member.init, in_axes=(0, None))(keys, jnp.zeros((1, 5)))
    nx = (x[hold] - norm["in_mean"]) / norm["in_std"]
    mean = np.asarray(jax.vmap(member.apply, in_axes=(0, None))(initial, nx)[0])
    error = (((mean * norm["out_std"] + norm["out_mean"]) - y[hold]) ** 2).mean((1, 2))
    np.testing.assert_allclose(best, error, rtol=1e-4)
    # each member's initial weights (the shared log-variance bounds are always the last epoch's)
    bounds = ("max_logvar", "min_logvar")
    assert_trees_equal(
        *({k: v for k, v in p["params"].items() if k not in bounds} for p in (params, initial))
    )
    np.testing.assert_array_equal(elites, np.sort(np.argsort(error)[:2]))


def assert_trees_equal(x, y):
    for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_checkpoint_without_the_statistics_measures_them_and_one_with_them_does_not(
    pendulum_model, pendulum_random, tmp_path, capsys
):
    """A checkpoint written before the disagreement statistics were recorded: loading it measures
    them on its dataset, to the values recorded in a current checkpoint; a current one is read as
    it is."""
    _, path = pendulum_model
    current = dyn.load_world_model(str(path), "", pendulum_random, 4, 1)
    assert "predates" not in capsys.readouterr().out
    header, blob = dyn.read_header(path)
    names = ("mean_disagreement", "max_disagreement", "cross_disagreement", "min_reward")
    later = ("max_disagreement", "cross_disagreement", "payload_bytes", "payload_sha256")
    later += ("transitions", "statistic_rows")  # the fields format 2 added
    old = {k: v for k, v in header.items() if k not in later}  # as the first format wrote it
    old["format"] = 1
    dyn.write_checkpoint(
        tmp_path / "old.dynamics", old, checkpoints.serialization.msgpack_restore(blob), False
    )
    measured = dyn.load_world_model(str(tmp_path / "old.dynamics"), "", pendulum_random, 4, 1)
    assert "predates the recorded disagreement statistics; measuring" in capsys.readouterr().out
    for name in names:
        np.testing.assert_allclose(getattr(measured, name), getattr(current, name), rtol=1e-5)


FORMAT_1 = REPO / "tests" / "fixtures" / "pendulum-random-format1.dynamics"  # 3 members of 1x8


def test_a_format_1_checkpoint_loads_with_one_notice_and_not_for_the_released_statistic(
    pendulum_random, capsys
):
    """A file format 1 wrote (a fixture, trained on the random pendulum data) loads, with one line
    naming what format 1 does not record: the rows of the released statistic, and the reward
    column (which the first format-1 files did not say either). MOReL's --threshold_stat released
    refuses it in one line with the command that rebuilds it, which dynamics.py's CLI parses into
    the file's own settings."""
    header, _ = dyn.read_header(FORMAT_1)
    assert header["format"] == 1 and "transitions" not in header and "statistic_rows" not in header
    model = dyn.load_world_model(str(FORMAT_1), "", pendulum_random, 4, 1)
    notices = [line for line in capsys.readouterr().out.splitlines() if "format 1" in line]
    assert len(notices) == 1 and "does not record the rows of its released statistic" in notices[0]
    assert "its disagreement counts the reward column" in notices[0]
    assert model.disagreement_reward and float(model.cross_disagreement) == pytest.approx(
        header["cross_disagreement"]
    )
    first = {k: v for k, v in header.items() if k != "disagreement_reward"}
    assert "(read: it does not)" in checkpoints.format_1_notice(FORMAT_1, first, False)
    for stat in ("mean", "max"):
        morel_args = model_args(morel, (None, FORMAT_1), pendulum_random, threshold_stat=stat)
        dyn.load_for(morel_args, 4, 1)
    morel_args = dataclasses.replace(morel_args, threshold_stat="released")
    with pytest.raises(
        SystemExit, match="is format 1, .* rebuild it with: python algorithms/"
    ) as e:
        dyn.load_for(morel_args, 4, 1)
    assert "\n" not in str(e.value)
    command = str(e.value).split("rebuild it with: ")[1].split()
    assert command[:2] == ["python", "algorithms/dynamics.py"]
    rebuilt = dataclasses.asdict(
        tyro.cli(dyn.Args, args=command[2:], config=(tyro.conf.FlagConversionOff,))
    )
    recorded = {**header["args"], "checkpoint": None}
    assert {k: rebuilt[k] for k in recorded} == recorded


def test_an_existing_checkpoint_is_refused_before_training(tmp_path):
    (tmp_path / "model.dynamics").write_bytes(b"")
    with pytest.raises(SystemExit, match="model.dynamics exists .pass --overwrite True"):
        dyn.check_args(dyn.Args(checkpoint=str(tmp_path / "model.dynamics")))
    dyn.check_args(dyn.Args(checkpoint=str(tmp_path / "model.dynamics"), overwrite=True))


def test_the_log_variance_is_softly_bounded_by_the_learned_limits():
    """PETS' appendix A.1: l' = max - softplus(max - l), then min + softplus(l' - min), l the
    network's raw log-variance, here far outside the limits on both sides."""
    member = dyn.Member(out_dim=3, num_layers=1, layer_size=8, activation="swish")
    x = jnp.asarray(np.random.default_rng(0).normal(size=(5, 4)) * 30, jnp.float32)
    params = member.init(jax.random.PRNGKey(0), x)
    params = jax.tree.map(lambda p: p * 20, params)  # raw log-variances far on both sides
    params["params"]["max_logvar"] = jnp.array([0.5, 1.0, 2.0])
    params["params"]["min_logvar"] = jnp.array([-10.0, -5.0, -1.0])
    (_, logvar), inter = member.apply(params, x, capture_intermediates=True)
    raw = np.asarray(inter["intermediates"]["Dense_1"]["__call__"][0][:, 3:], np.float64)
    top, bottom = np.array([0.5, 1.0, 2.0]), np.array([-10.0, -5.0, -1.0])
    upper = top - np.logaddexp(0, top - raw)
    np.testing.assert_allclose(
        logvar, bottom + np.logaddexp(0, upper - bottom), rtol=1e-5, atol=1e-5
    )
    assert (raw > top + 5).any() and (raw < bottom - 5).any()


def test_a_non_finite_constant_of_the_world_model_is_no_divergence(
    pendulum_model, pendulum_random, monkeypatch, tmp_path
):
    """The world model travels in MOPO's training state but is never trained: a statistic MOPO
    does not read set to inf (and the smallest reward, which MOReL's halts read, to NaN) leaves a
    healthy run with no divergence recorded."""
    real = mopo.load_for

    def non_finite_constants(args, obs_dim, action_dim):
        model = real(args, obs_dim, action_dim)
        return model.replace(max_disagreement=jnp.inf, min_reward=jnp.nan)

    monkeypatch.setattr(mopo, "load_for", non_finite_constants)
    small = {"eval_interval": 50, "eval_episodes": 1, "eval_workers": 1, "hidden_dims": (16, 16)}
    args = model_args(
        mopo,
        pendulum_model,
        pendulum_random,
        **small,
        num_updates=100,
        num_critics=2,
        rollout_interval=50,
        rollout_batch_size=64,
        results_dir=str(tmp_path),
    )
    rec = load_record(mopo.main(args))
    assert rec.meta["diverged_at"] is None and len(rec.meta["history"]) == 2


def test_a_stored_non_finite_row_trains_on_until_the_networks_turn_non_finite(
    pendulum_model, pendulum_random, monkeypatch
):
    """The released rollout (its buffer, past terminals, stored non-finite steps) with one NaN
    reward written into a stored row of every rollout batch: the buffer holds it from update 1 on,
    yet the run trains on, chunk after chunk, as the released loop would, until a batch samples
    the row and the networks themselves turn NaN. Only then does --on_divergence stop stop; the
    default (released) trains on through it. Which update samples the row depends on the keys
    alone (every row of the released buffer is sampled), so both runs diverge at the same
    update."""
    real = mopo.rollout

    def with_a_nan_row(args, state, data, rng):
        state, dropped = real(args, state, data, rng)
        data_ = state.buffer.data
        reward = data_.reward.at[-1, 0].set(jnp.nan)  # the slot the released buffer writes
        return state._replace(
            buffer=state.buffer._replace(data=data_._replace(reward=reward))
        ), dropped

    monkeypatch.setattr(mopo, "rollout", with_a_nan_row)
    released_rollout = dict(rollout_buffer="released", rollout_past_terminal=True)
    args = model_args(
        mopo,
        pendulum_model,
        pendulum_random,
        **{"eval_interval": 10, "eval_episodes": 1, "eval_workers": 1, "hidden_dims": (16, 16)},
        **released_rollout,
        rollout_nonfinite="store",
        num_updates=100,
        num_critics=2,
        rollout_interval=50,
        rollout_batch_size=500,
        rollout_length=5,
        real_ratio=0.5,
        results_dir=str(pendulum_model[0]),
        seed=1,  # its keys first sample the row at update 76 (seed 0's at update 2)
    )
    stopped = load_record(mopo.main(dataclasses.replace(args, on_divergence="stop")))
    released = load_record(mopo.main(dataclasses.replace(args, num_updates=80)))
    diverged = stopped.meta["diverged_at"]
    # trained on for whole chunks with the NaN row stored (a check of the buffer would have ended
    # the run at update 10), and ended where a loss first turned NaN
    assert diverged == 76
    assert released.meta["diverged_at"] == diverged
    assert len(stopped.meta["history"]) == (diverged - 1) // 10
    assert stopped.meta["history"] == released.meta["history"][: len(stopped.meta["history"])]
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(stopped.params["actor"]))
    assert len(released.meta["history"]) == 8  # every chunk trained and evaluated
