"""Decision Transformer: the causal mask, returns-to-go and windows, per-worker contexts, learning,
conditioning."""

import types

import pytest
import jax
import jax.numpy as jnp
import numpy as np

from conftest import _built, episode_mean_return, load_method
from unifloral_kit.records import load_record

dt = load_method("dt")
SMALL = dict(context_len=8, embed_dim=32, num_layers=1, warmup_updates=100)
FAST = dict(
    eval_interval=500,
    eval_episodes=2,
    eval_workers=5,
    eval_final_episodes=10,
    batch_size=32,
    reward_scale=0.01,
)


def random_context(k, batch=3, obs_dim=4, action_dim=2, seed=0):
    r = np.random.default_rng(seed)
    return [
        jnp.asarray(r.normal(size=(batch, k)), jnp.float32),
        jnp.asarray(r.normal(size=(batch, k, obs_dim)), jnp.float32),
        jnp.asarray(r.uniform(-1, 1, (batch, k, action_dim)), jnp.float32),
        jnp.tile(jnp.arange(k), (batch, 1)),
        jnp.ones((batch, k), bool),
    ]


def test_a_later_token_never_changes_an_earlier_prediction():
    args = dt.Args(**SMALL)
    model, inputs = dt.make_model(args, 2), random_context(args.context_len)
    params = model.init(jax.random.PRNGKey(0), *inputs)
    base = np.asarray(model.apply(params, *inputs))
    for t in range(args.context_len):
        for field in range(3):  # the return-to-go, state or action of step t
            changed = list(inputs)
            changed[field] = changed[field].at[:, t].add(1.0)
            out = np.asarray(model.apply(params, *changed))
            # a_t follows s_t, so it reaches step t + 1 first
            first_seen = t if field < 2 else t + 1
            # a_t never predicts a_t
            np.testing.assert_allclose(out[:, :first_seen], base[:, :first_seen], atol=1e-6)
            if first_seen < args.context_len:
                assert not np.allclose(out[:, first_seen], base[:, first_seen]), (t, field)


def test_padding_is_never_attended_to():
    args = dt.Args(**SMALL)
    model, inputs = dt.make_model(args, 2), random_context(args.context_len)
    inputs[4] = inputs[4].at[:, :3].set(False)  # the first three steps are from before the episode
    params = model.init(jax.random.PRNGKey(0), *inputs)
    base = np.asarray(model.apply(params, *inputs))
    changed = [x.at[:, :3].add(5.0) if i < 3 else x for i, x in enumerate(inputs)]
    np.testing.assert_allclose(
        np.asarray(model.apply(params, *changed))[:, 3:], base[:, 3:], atol=1e-6
    )


def toy_episodes():
    """Two episodes, rewards [1, 2, 3] and [10, 20]; obs[:, 0] holds the episode number (1 or 2)."""
    reward = jnp.array([1.0, 2.0, 3.0, 10.0, 20.0])
    timestep = jnp.array([0.0, 1.0, 2.0, 0.0, 1.0])
    episode = jnp.array([1.0, 1.0, 1.0, 2.0, 2.0])
    obs = jnp.stack([episode, timestep], -1)
    zeros = jnp.zeros((5, 1))
    return dt.Transitions(obs, zeros, reward, obs, jnp.zeros(5), zeros, timestep)


def test_returns_to_go_and_windows_stay_inside_their_episode():
    """Windows run from a uniformly drawn step to at most K steps on, cut at the episode's end: with
    K = 2 each step of the 3-step episode is in windows drawn from it and from the step before, so
    the later steps weigh as much as the first ones do in the DT code's sampling (only an episode's
    first step is in fewer windows)."""
    data = toy_episodes()
    rtg = dt.returns_to_go(data.reward, data.timestep)
    np.testing.assert_allclose(rtg, [6.0, 5.0, 3.0, 30.0, 20.0])  # by hand, per episode
    ends = dt.episode_ends(data.timestep)
    np.testing.assert_array_equal(ends, [2, 2, 2, 4, 4])
    for k in (2, 4):
        w_rtg, obs, _, timestep, valid = dt.sample_windows(
            data, rtg, ends, 400, k, jax.random.PRNGKey(0)
        )
        w_rtg, obs, timestep, valid = map(np.asarray, (w_rtg, obs, timestep, valid))
        first = np.argmax(valid, axis=1)
        start_t = timestep[np.arange(len(obs)), first]
        assert valid[:, -1].all() and set(start_t) == {0, 1, 2}  # every start step was drawn
        for b in range(len(obs)):
            episode = obs[b, -1, 0]
            length = 3 if episode == 1 else 2
            # from the start step on, cut at the episode's end
            assert valid[b].sum() == min(k, length - start_t[b])
            assert (obs[b, valid[b], 0] == episode).all()  # never a step of another episode
            np.testing.assert_array_equal(
                timestep[b, valid[b]], np.arange(start_t[b], start_t[b] + valid[b].sum())
            )
            assert (obs[b, ~valid[b]] == 0).all() and (w_rtg[b, ~valid[b]] == 0).all()
            np.testing.assert_allclose(
                w_rtg[b, valid[b]],
                np.asarray(rtg)[np.asarray(data.obs[:, 0]) == episode][timestep[b, valid[b]]],
            )
    # Each step's share of the loss (its count over windows, K = 2): equal for all but an episode's
    # first step.
    counts = np.zeros(5)
    w_rtg, obs, _, timestep, valid = dt.sample_windows(
        data, rtg, ends, 20_000, 2, jax.random.PRNGKey(1)
    )
    for e, t, v in zip(
        np.asarray(obs)[..., 0].ravel(), np.asarray(timestep).ravel(), np.asarray(valid).ravel()
    ):
        counts[int(t) + (0 if e == 1 else 3)] += v
    np.testing.assert_allclose(counts[[1, 2, 4]] / counts[[1, 2, 4]].mean(), 1, atol=0.05)
    np.testing.assert_allclose(counts[[0, 3]] / counts[[1, 2, 4]].mean(), 0.5, atol=0.05)


def untrained(params):
    return {"actor": params, "obs_mean": np.zeros(4, np.float32), "obs_std": np.ones(4, np.float32)}


def test_each_worker_keeps_its_own_context(pendulum_random):
    """Two workers, episodes of different lengths: each context counts its own steps and restarts
    with its own episode."""
    _, info = dt.load_dataset(pendulum_random)
    seen, taken, rng = [], [], np.random.default_rng(0)

    def predict(params, rtg, obs, action, timestep, valid):
        seen.append((np.array(rtg), np.array(timestep), np.array(valid), np.array(action)))
        taken.append(rng.uniform(-1, 1, (len(rtg), 1)).astype(np.float32))
        return taken[-1]

    policy = dt.ContextPolicy(
        predict, context_len=4, reward_scale=0.01, target_return=50.0, target_multiple=None
    )
    returns = dt.evaluate(policy, untrained(None), info, 6, 2, seed=3)
    assert len(returns) == 6
    # Reward 1 a step, 0 on the step that topples the pole: a worker is stepped for its three
    # episodes' lengths, returns + 1 (the evaluation takes no step after a worker's quota).
    stepped = [int((returns[3 * i : 3 * i + 3] + 1).sum()) for i in range(2)]
    last_t = np.array([t[:, -1] for _, t, _, _ in seen])  # (calls, workers)
    starts = [np.flatnonzero(last_t[:, i] == 0) for i in range(2)]
    # separate episode clocks
    assert all(len(s) >= 3 for s in starts) and not np.array_equal(starts[0], starts[1])
    for c, (rtg, timestep, valid, action) in enumerate(seen):
        for i in [i for i in range(2) if c <= stepped[i]]:  # the calls that acted for worker i
            t = timestep[i, -1]
            if c > 0:
                assert t == (0 if c in starts[i] else last_t[c - 1, i] + 1)
            assert valid[i].sum() == min(t + 1, 4)
            np.testing.assert_array_equal(timestep[i, valid[i]], np.arange(t + 1)[-4:])
            # reward 1 a step, scaled by 0.01
            np.testing.assert_allclose(rtg[i, -1], 0.5 - 0.01 * t, atol=1e-6)
            assert (action[i, -1] == 0).all()  # the newest step's action is not taken yet
            if c > 0 and c not in starts[i]:  # the step before holds the action taken there
                np.testing.assert_array_equal(action[i, -2], taken[c - 1][i])
    # Reward 1 a step, 0 on the step that topples the pole: each worker's first return is its first
    # episode's length - 1.
    assert (returns[0], returns[3]) == (starts[0][1] - 1, starts[1][1] - 1)


def test_dt_reaches_90_percent_of_the_expert(pendulum_expert, tmp_path, learned):
    seed, check = learned
    args = dt.Args(
        seed=seed,
        dataset=pendulum_expert,
        num_updates=1500,
        results_dir=str(tmp_path),
        **SMALL,
        **FAST,
    )
    rec = load_record(dt.main(args))
    expert = episode_mean_return(pendulum_expert)  # five seeds all reach it exactly (200)
    check(rec.returns.mean(), expert, -0.1 * expert)
    # Like any method's record, it replays through the method file to the same returns.
    from unifloral_kit.replay import ReplayArgs, replay

    np.testing.assert_array_equal(replay(ReplayArgs(record=str(rec.path)))["returns"], rec.returns)


@pytest.mark.slow
def test_a_higher_target_return_gives_a_higher_return(pendulum_expert_and_weak, tmp_path):
    """Conditioned on the expert's return it balances; on the weak controller's, it imitates the
    weak controller."""
    args = dt.Args(
        dataset=pendulum_expert_and_weak,
        num_updates=2000,
        results_dir=str(tmp_path),
        **SMALL,
        **FAST,
    )
    rec = load_record(dt.main(args))
    _, info = dt.load_dataset(pendulum_expert_and_weak)
    weak = float(
        np.mean(
            [
                ep["rewards"].sum()
                for ep in _built[pendulum_expert_and_weak]
                if ep["rewards"].sum() < 150
            ]
        )
    )
    mean_return = {}
    for target in (weak, 200.0):
        policy = dt.make_act(dt.Args(**SMALL, **FAST, target_return=target), 1)
        mean_return[target] = dt.evaluate(policy, rec.params, info, 20, 10, seed=1).mean()
    assert mean_return[200.0] > mean_return[weak] + 30, mean_return


def test_the_evaluation_forward_pass_equals_the_full_context(pendulum_expert):
    """The evaluation's forward pass (the newest step's action only) gives the full-context model's
    action for the newest step, on every context an evaluation meets: padded ones at an episode's
    start and full windows later."""
    args = dt.Args(**{**SMALL, "num_layers": 2, "context_len": 4}, dropout=0.0)
    _, info = dt.load_dataset(pendulum_expert)
    model, inputs = (
        dt.make_model(args, 1),
        random_context(args.context_len, obs_dim=4, action_dim=1),
    )
    params = model.init(jax.random.PRNGKey(0), *inputs)
    # larger weights than at initialisation: differences would show
    params = jax.tree.map(lambda x: x * 5, params)
    full = jax.jit(lambda p, *c: model.apply(p, *c)[:, -1])
    fast, seen = dt.make_act(args, 1), []

    def predict(p, *context):
        seen.append([np.array(c) for c in context])
        return fast.predict(p, *context)

    dt.evaluate(fast._replace(predict=predict), untrained(params), info, 10, 2, seed=0)
    assert (
        len(seen) > 3 * args.context_len
        and any(c[4].all() for c in seen)
        and any(not c[4].all() for c in seen)
    )
    for context in seen:
        np.testing.assert_allclose(
            fast.predict(params, *context), full(params, *context), atol=1e-5
        )


def test_the_evaluation_standardises_every_observation_as_the_training_data(pendulum_random):
    """The context's states are (obs - mean) / std of the policy's statistics, at the reset and at
    every later step (zero actions: the same episodes with any statistics)."""
    _, info = dt.load_dataset(pendulum_random)
    mean, std = np.array([0.5, -1.0, 2.0, 0.1], np.float32), np.array([2, 0.5, 4, 1], np.float32)

    def states(statistics):
        seen = []

        def predict(params, rtg, obs, action, timestep, valid):
            seen.append(np.array(obs[:, -1]))
            return np.zeros((len(rtg), 1), np.float32)

        policy = dt.ContextPolicy(predict, 4, 0.01, target_return=50.0, target_multiple=None)
        dt.evaluate(policy, {"actor": None, **statistics}, info, 4, 2, seed=5)
        return np.array(seen)

    raw = states(untrained(None))
    standardised = states({"actor": None, "obs_mean": mean, "obs_std": std})
    assert len(raw) > 2 and np.abs(raw).max() > 0
    np.testing.assert_allclose(standardised, (raw - mean) / std, rtol=1e-5, atol=1e-6)


def test_the_warmup_rises_linearly_to_the_learning_rate():
    """AdamW's step size at update k is lr * min(1, (k + 1) / warmup_updates): a constant gradient
    (under the norm clip) moves every parameter by exactly that much."""
    args = dt.Args(**{**SMALL, "warmup_updates": 4}, lr=1e-3, weight_decay=0.0)
    create = jax.jit(lambda key: dt.create_state(args, 4, 2, key))  # compiled: faster than eager
    state = create(jax.random.PRNGKey(0)).actor
    grads = jax.tree.map(lambda p: jnp.full_like(p, 1e-5), state.params)
    opt_state, update = state.tx.init(state.params), jax.jit(state.tx.update)
    for k in range(7):
        updates, opt_state = update(grads, opt_state, state.params)
        step = np.concatenate([np.abs(np.asarray(u)).ravel() for u in jax.tree.leaves(updates)])
        lr = 1e-3 * min(1.0, (k + 1) / 4) * 1e-5 / (1e-5 + 1e-8)  # Adam's |g| / (|g| + eps)
        np.testing.assert_allclose(step, lr, rtol=1e-4, err_msg=f"update {k}")


def test_timesteps_past_the_embedding_share_its_last_entry():
    """Timesteps from max_timestep on are embedded as max_timestep - 1, the earlier ones each as
    their own."""
    args = dt.Args(**SMALL, max_timestep=10, dropout=0.0)
    model, inputs = dt.make_model(args, 2), random_context(args.context_len)
    params = model.init(jax.random.PRNGKey(0), *inputs)

    def actions(t):
        return np.asarray(model.apply(params, *inputs[:3], jnp.full_like(inputs[3], t), inputs[4]))

    last = actions(9)
    np.testing.assert_allclose(actions(10), last, atol=1e-6)
    np.testing.assert_allclose(actions(25), last, atol=1e-6)
    assert not np.allclose(actions(8), last, atol=1e-6)


def test_a_last_only_block_computes_the_last_token_alone():
    """With last_only, a block returns one token a sequence, (batch, 1, embed): the full block's
    last output, its query attending to every token before it."""
    block = dt.Block(embed_dim=16, num_heads=2, dropout=0.0)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 6, 16)), jnp.float32)
    mask = jnp.tril(jnp.ones((6, 6), bool))[None, None]
    params = block.init(jax.random.PRNGKey(0), x, mask, True)
    full = block.apply(params, x, mask, True)
    last = block.apply(params, x, mask, True, last_only=True)
    assert last.shape == (2, 1, 16)
    np.testing.assert_allclose(last[:, 0], full[:, -1], rtol=1e-5, atol=1e-6)


def test_attention_dropout_draws_each_sequences_own_mask():
    """Dropout on the attention weights is drawn per sequence (not one mask for the batch): two
    copies of a sequence get different attention outputs in training."""
    block = dt.Block(embed_dim=16, num_heads=2, dropout=0.5)
    x = jnp.tile(
        jnp.asarray(np.random.default_rng(0).normal(size=(1, 6, 16)), jnp.float32), (2, 1, 1)
    )
    mask = jnp.tril(jnp.ones((6, 6), bool))[None, None]
    params = block.init(jax.random.PRNGKey(0), x, mask, True)
    _, inter = block.apply(
        params, x, mask, False, rngs={"dropout": jax.random.PRNGKey(1)}, capture_intermediates=True
    )
    attended = np.asarray(inter["intermediates"]["MultiHeadDotProductAttention_0"]["__call__"][0])
    assert not np.allclose(attended[0], attended[1])


def test_the_papers_targets_and_one_announcement_per_target(capsys):
    """The DT paper's evaluation targets (its appendix A), and each target said once a process."""
    assert dt.DT_TARGET_RETURNS == {"Hopper": 3600.0, "HalfCheetah": 6000.0, "Walker2d": 5000.0}
    policy = dt.ContextPolicy(None, 4, 0.01, target_return=1234.5, target_multiple=None)
    info = types.SimpleNamespace(episode_returns=[10.0])
    assert dt.target_return(policy, info) == dt.target_return(policy, info) == 1234.5
    said = capsys.readouterr().out.splitlines()
    assert said == ["[dt] evaluation conditions on a target return of 1234.5 (--target_return)"]
