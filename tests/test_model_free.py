"""IQL, ReBRAC, SAC-N, EDAC, CQL: learning on small fixtures and each method's term against hand
computations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import episode_mean_return, load_method
from helpers import FAST, assert_first_adam_steps, brute_force_diversity
from unifloral_kit.data import Transitions
from unifloral_kit.records import load_record

iql, rebrac, sac_n, edac, cql = (load_method(m) for m in ("iql", "rebrac", "sac_n", "edac", "cql"))


# Margins over the dataset's mean return (benchmarks/thresholds.py, docs/testing.md): 70% of the
# smallest gain of five seeds. Gains per seed 0-4: IQL 40, 106, 70, 77, 27; ReBRAC 106 (the
# expert's 200) every seed; SAC-N 52, 61, 48, 60, 72; EDAC 16, 23, 14, 7, 13; CQL (its penalty a
# mean over critics, the released weight per critic) 41, 39, 37, 97, 29.
MIN_GAIN = {iql: 18, rebrac: 74, sac_n: 34, edac: 3, cql: 20}


@pytest.mark.parametrize(
    "method, overrides",
    [
        (iql, {}),
        (
            rebrac,
            {"actor_bc_coef": 0.1},
        ),  # a value from ReBRAC's swept range that clones fast enough for 3000 updates
    ],
)
def test_bc_regularised_methods_beat_the_mixed_dataset(
    method, overrides, pendulum_mixed, tmp_path, learned
):
    seed, check = learned
    args = method.Args(
        seed=seed,
        dataset=pendulum_mixed,
        num_updates=3000,
        results_dir=str(tmp_path),
        **FAST,
        **overrides,
    )
    rec = load_record(method.main(args))
    check(rec.returns.mean(), episode_mean_return(pendulum_mixed), MIN_GAIN[method])


@pytest.mark.parametrize(
    "method, overrides",
    [
        (sac_n, {"num_critics": 5}),
        (edac, {"num_critics": 5}),
        # The top of CQL's swept actor_lr range; judged on the policy's mean: after 2000 updates its
        # std is still wide enough that sampled actions topple the pole (a sampled evaluation then
        # scores ~12 against the bar of ~11).
        (
            cql,
            {"num_critics": 2, "cql_num_samples": 4, "actor_lr": 3e-4, "deterministic_eval": True},
        ),
    ],
)
def test_ensemble_methods_beat_the_random_dataset(
    method, overrides, pendulum_random, tmp_path, learned
):
    """The random fixture: uniform actions topple the pole in ~6 steps (mean return ~6), so a
    value-based policy that learns to push the cart under the pole beats it in 2000 updates.
    Reaching the expert-heavy mixed fixture's mean needs far longer for these methods (no BC term),
    so that is not the bar here. EDAC does not clear it reliably in this budget: seeds have gained
    as little as 4-7 (its diversity term slows early learning on 3000 random transitions), so its
    margin is low and tests/test_terms.py's hand-written update carries the weight."""
    seed, check = learned
    args = method.Args(
        seed=seed,
        dataset=pendulum_random,
        num_updates=2000,
        results_dir=str(tmp_path),
        **FAST,
        **overrides,
    )
    rec = load_record(method.main(args))
    check(rec.returns.mean(), episode_mean_return(pendulum_random), MIN_GAIN[method])


def test_expectile_loss_matches_hand_values():
    np.testing.assert_allclose(
        iql.expectile_loss(jnp.array([-2.0, 1.0, 0.0]), 0.7), [0.3 * 4, 0.7 * 1, 0.0]
    )
    # tau 0.5: half MSE
    np.testing.assert_allclose(iql.expectile_loss(jnp.array([-2.0, 1.0]), 0.5), [2.0, 0.5])


def test_awr_weights_and_their_clip():
    np.testing.assert_allclose(
        iql.awr_weights(jnp.array([0.0, 1.0, -1.0, 10.0]), 3.0, 100.0),
        [1.0, np.exp(3.0), np.exp(-3.0), 100.0],
        rtol=1e-6,
    )


def one_transition(obs_dim=3, action_dim=2, seed=0):
    """A dataset of one transition: every sampled batch is that row repeated, so losses are
    exact."""
    r = np.random.default_rng(seed)

    def f(*shape):
        return jnp.asarray(r.uniform(-1, 1, shape), jnp.float32)

    return rebrac.Transitions(
        f(1, obs_dim),
        f(1, action_dim),
        jnp.array([0.7]),
        f(1, obs_dim),
        jnp.array([0.0]),
        f(1, action_dim),
        jnp.array([0.0]),
    )


@pytest.mark.parametrize("critic_bc_coef", [0.0, 0.5])
def test_rebrac_critic_bc_term_inside_the_target(critic_bc_coef):
    data = one_transition()
    args = rebrac.Args(
        hidden_dims=(16, 16),
        batch_size=4,
        policy_noise=0.0,
        critic_bc_coef=critic_bc_coef,
        critic_updates_per_step=1,
    )
    state = rebrac.create_state(args, 3, 2, jax.random.PRNGKey(0))
    _, metrics = jax.jit(rebrac.make_train_step(args, data))(state, jax.random.PRNGKey(1))
    # By hand: y = r + gamma * (min_i Q'_i(s', pi'(s')) - beta_2 * ||pi'(s') - a'||^2).
    next_action = np.clip(state.actor.apply_fn(state.actor_target, data.next_obs), -1, 1)
    next_q = np.min(state.critic.apply_fn(state.critic_target, data.next_obs, next_action), axis=0)
    target = 0.7 + 0.99 * (
        next_q - critic_bc_coef * ((next_action - data.next_action) ** 2).sum(-1)
    )
    q = state.critic.apply_fn(state.critic.params, data.obs, data.action)
    np.testing.assert_allclose(metrics["critic_loss"], ((q - target) ** 2).sum(), rtol=1e-5)


def test_edac_diversity_equals_brute_force_pairwise_computation():
    num, r = 4, np.random.default_rng(0)
    obs, action = (
        jnp.asarray(r.normal(size=(5, 3)), jnp.float32),
        jnp.asarray(r.uniform(-1, 1, (5, 2)), jnp.float32),
    )
    ensemble = edac.Ensemble((16, 16), num)
    params = ensemble.init(jax.random.PRNGKey(0), obs, action)
    q, grads = edac.action_gradients(ensemble.apply, params, obs, action)
    expected, expected_grads = brute_force_diversity(ensemble.apply, params, obs, action)
    # the Bellman forward comes with them
    np.testing.assert_allclose(q, ensemble.apply(params, obs, action), rtol=1e-6)
    np.testing.assert_allclose(grads, expected_grads, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(edac.ensemble_diversity(grads), expected, rtol=1e-4)


@pytest.mark.parametrize("name", ["edac", "unifloral"])
def test_edac_diversity_averages_over_every_leading_batch_axis(name):
    """grads (N, 2, 5, |A|) give the diversity of the same ten rows as one (N, 10, |A|) batch."""
    grads = jnp.asarray(np.random.default_rng(1).normal(size=(4, 2, 5, 3)), jnp.float32)
    diversity = load_method(name).ensemble_diversity
    flat = diversity(grads.reshape(4, 10, 3))
    np.testing.assert_allclose(diversity(grads), flat, rtol=1e-6)
    np.testing.assert_allclose(diversity(grads[:, 0]), diversity(grads[:, :1]), rtol=1e-6)


def test_cql_conservative_term_equals_numpy_and_passes_gradients():
    data = one_transition(seed=3)
    batch = jax.tree.map(lambda x: jnp.repeat(x, 3, axis=0), data)
    args = cql.Args(hidden_dims=(16, 16), num_critics=2, cql_num_samples=5, cql_temperature=0.7)
    state = cql.create_state(args, 3, 2, jax.random.PRNGKey(0))
    rng = jax.random.PRNGKey(7)
    actions, log_density = cql.cql_actions(state, batch, rng, 5)
    assert actions.shape == (15, 3, 2) and log_density.shape == (15, 3)
    # The same samples, drawn by hand with the same keys: uniform, then the policy at s and at s'
    # (one actor call).
    rng_rand, rng_pi = jax.random.split(rng)
    np.testing.assert_array_equal(
        actions[:5], jax.random.uniform(rng_rand, (5, 3, 2), minval=-1, maxval=1)
    )
    np.testing.assert_allclose(log_density[:5], 2 * np.log(0.5))
    pi, pi_lp = cql.sample_action(
        state.actor.apply_fn,
        state.actor.params,
        jnp.concatenate([batch.obs, batch.next_obs]),
        rng_pi,
        5,
    )
    np.testing.assert_allclose(actions[5:10], pi[:, :3], rtol=1e-6)
    np.testing.assert_allclose(actions[10:], pi[:, 3:], rtol=1e-6)
    np.testing.assert_allclose(log_density[10:], pi_lp[:, 3:], rtol=1e-5)
    # Every sample is scored at Q(s, .); the logsumexp done by hand in numpy.
    obs = jnp.broadcast_to(batch.obs, (15, 3, 3))
    # (N, 15, batch)
    q = np.asarray(state.critic.apply_fn(state.critic.params, obs, actions), np.float64)
    scores = q - np.asarray(log_density, np.float64)
    m = scores.max(1, keepdims=True)
    expected = 0.7 * (np.log(np.exp((scores - m) / 0.7).sum(1)) + m[:, 0] / 0.7)
    np.testing.assert_allclose(
        cql.conservative_penalty(jnp.asarray(q, jnp.float32), log_density, 0.7), expected, rtol=1e-5
    )

    # Gradients reach the critic through the logsumexp (a stop_gradient there would zero them).
    def penalty(p):
        return cql.conservative_penalty(
            state.critic.apply_fn(p, obs, actions), log_density, 0.7
        ).sum()

    assert (
        sum(
            float(jnp.abs(g).sum()) for g in jax.tree.leaves(jax.grad(penalty)(state.critic.params))
        )
        > 0
    )


@pytest.mark.parametrize("log_std_bias, direction", [(0.0, -1), (-5.0, +1)])
def test_sac_entropy_coefficient_moves_toward_the_target(log_std_bias, direction):
    """std 1 (entropy above -|A|): alpha falls. std e^-5 (entropy below): alpha rises."""
    data = one_transition()
    args = sac_n.Args(hidden_dims=(16, 16), num_critics=3, batch_size=8)
    state = sac_n.create_state(args, 3, 2, jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: x, state.actor.params)
    # the log-std head comes first after the trunk
    head = params["params"][f"Dense_{len(args.hidden_dims)}"]
    head["kernel"], head["bias"] = (
        jnp.zeros_like(head["kernel"]),
        jnp.full_like(head["bias"], log_std_bias),
    )
    state = state._replace(actor=state.actor.replace(params=params))
    _, metrics = jax.jit(sac_n.make_train_step(args, data))(state, jax.random.PRNGKey(1))
    assert np.sign(float(metrics["alpha"]) - args.init_entropy_coef) == direction
    assert (float(metrics["entropy"]) > -2) == (direction < 0)


td3_bc = load_method("td3_bc")


@pytest.mark.parametrize("method", [td3_bc, rebrac], ids=["td3_bc", "rebrac"])
def test_one_update_is_two_critic_steps_then_one_actor_step(method):
    """The paper's count: after N updates the critic optimiser has stepped 2N times and the actor's
    N times."""
    data = one_transition()
    args = method.Args(hidden_dims=(16, 16), batch_size=4)
    state = method.create_state(args, 3, 2, jax.random.PRNGKey(0))
    step = method.make_train_step(args, data)
    state, metrics = jax.jit(lambda s, k: jax.lax.scan(step, s, jax.random.split(k, 7)))(
        state, jax.random.PRNGKey(1)
    )
    assert int(state.critic.step) == 2 * 7 and int(state.actor.step) == 7
    assert np.isfinite(metrics["actor_loss"]).all()  # an actor step in every update, none skipped


@pytest.mark.parametrize(
    "method", [rebrac, sac_n, edac, cql], ids=["rebrac", "sac_n", "edac", "cql"]
)
def test_released_initialisation(method):
    """Hidden-layer biases 0.1; output layers uniform in +-3e-3 (critics) and +-1e-3 (actors)."""
    args = method.Args(num_critics=3) if hasattr(method.Args, "num_critics") else method.Args()
    state = method.create_state(args, 5, 2, jax.random.PRNGKey(0))
    for params, bound, outputs in [
        (state.actor.params, 1e-3, 1 if method is rebrac else 2),
        (state.critic.params, 3e-3, 1),
    ]:
        dense = {
            k: v
            for k, v in jax.tree_util.tree_leaves_with_path(params)
            if "Dense" in jax.tree_util.keystr(k)
        }
        layers = sorted(
            {jax.tree_util.keystr(k).split("'Dense_")[1].split("'")[0] for k in dense}, key=int
        )
        hidden, heads = layers[:-outputs], layers[-outputs:]
        for k, v in dense.items():
            name = jax.tree_util.keystr(k).split("'Dense_")[1].split("'")[0]
            if name in hidden and "bias" in jax.tree_util.keystr(k):
                np.testing.assert_array_equal(v, np.float32(0.1))
            if name in heads:
                assert np.abs(v).max() <= bound and np.abs(v).max() > bound / 10, (
                    jax.tree_util.keystr(k),
                    np.abs(v).max(),
                )


def test_rebrac_critic_is_dense_relu_layernorm():
    args = rebrac.Args(hidden_dims=(32, 32))
    critic = rebrac.Critic(args.hidden_dims)
    r = np.random.default_rng(0)
    obs, action = (
        jnp.asarray(r.normal(size=(6, 5)), jnp.float32),
        jnp.asarray(r.uniform(-1, 1, (6, 2)), jnp.float32),
    )
    params = critic.init(jax.random.PRNGKey(0), obs, action)
    _, inter = critic.apply(params, obs, action, capture_intermediates=True)
    pre = np.asarray(inter["intermediates"]["Dense_0"]["__call__"][0], np.float64)
    post = np.asarray(inter["intermediates"]["LayerNorm_0"]["__call__"][0], np.float64)
    relu = np.maximum(pre, 0)  # LayerNorm of the ReLU's output (not ReLU of the LayerNorm's output)
    expected = (relu - relu.mean(-1, keepdims=True)) / np.sqrt(relu.var(-1, keepdims=True) + 1e-6)
    np.testing.assert_allclose(post, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["sac_n", "edac", "cql", "mopo", "morel", "combo"])
def test_sac_family_evaluates_a_sample_unless_deterministic(name):
    method = load_method(name)
    args = method.Args(hidden_dims=(16,), num_critics=2)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(4, 3)), jnp.float32)
    actor = method.Actor(2, args.hidden_dims)
    params = actor.init(jax.random.PRNGKey(0), obs)
    params = jax.tree.map(lambda p: p * 100, params)  # a spread and a mean far from 0
    act = method.make_act(args, 2)
    a, b = act(params, obs, jax.random.PRNGKey(1)), act(params, obs, jax.random.PRNGKey(2))
    assert not np.allclose(a, b) and np.abs(a).max() <= 1
    # the key decides
    np.testing.assert_array_equal(a, act(params, obs, jax.random.PRNGKey(1)))
    mean_act = method.make_act(
        method.Args(hidden_dims=(16,), num_critics=2, deterministic_eval=True), 2
    )
    mean = jnp.tanh(actor.apply(params, obs)[0])  # the mean head's, squashed
    assert not np.allclose(mean, jnp.tanh(actor.apply(params, obs)[1]))
    np.testing.assert_allclose(mean_act(params, obs, jax.random.PRNGKey(1)), mean, rtol=1e-6)
    np.testing.assert_allclose(mean_act(params, obs, jax.random.PRNGKey(2)), mean, rtol=1e-6)


def test_iql_cosine_schedule_reaches_zero_for_actor_critics_and_value():
    """lr decays to 0 at num_updates for every network: a further update changes none of them."""
    data = one_transition()
    args = iql.Args(hidden_dims=(16, 16), batch_size=4, num_updates=6)
    state = iql.create_state(args, 3, 2, jax.random.PRNGKey(0))
    step = jax.jit(iql.make_train_step(args, data))
    for k in range(6):
        before = state
        state, _ = step(state, jax.random.PRNGKey(k))
        for name in ("actor", "critic", "value"):  # every network still learns before the end
            assert not all(
                np.array_equal(x, y)
                for x, y in zip(
                    jax.tree.leaves(getattr(before, name).params),
                    jax.tree.leaves(getattr(state, name).params),
                )
            ), (k, name)
    after, _ = step(state, jax.random.PRNGKey(9))
    for name in ("actor", "critic", "value"):
        for x, y in zip(
            jax.tree.leaves(getattr(state, name).params),
            jax.tree.leaves(getattr(after, name).params),
        ):
            np.testing.assert_array_equal(x, y)


def test_defaults_follow_the_released_code():
    assert (td3_bc.Args().critic_updates_per_step, rebrac.Args().critic_updates_per_step) == (2, 2)
    assert (rebrac.Args().critic_bc_coef, rebrac.Args().actor_bc_coef) == (0.01, 1e-3)
    assert cql.Args().actor_lr == 3e-5 and cql.Args().num_updates == 1_000_000
    assert sac_n.Args().num_updates == edac.Args().num_updates == 3_000_000
    assert not any(m.Args().deterministic_eval for m in (sac_n, edac, cql))


MODEL_FREE = ["bc", "td3_bc", "iql", "rebrac", "sac_n", "edac", "cql", "unifloral"]
ENSEMBLES = ["td3_bc", "iql", "rebrac", "sac_n", "edac", "cql", "mopo", "morel", "combo"]


def small_args(method, **values):
    """The method's defaults with small networks (unifloral: both of its widths)."""
    fields = {f.name for f in dataclasses.fields(method.Args)}
    small = dict(hidden_dims=(8,), actor_hidden_dims=(8,), critic_hidden_dims=(8,), batch_size=4)
    return method.Args(**{k: v for k, v in {**small, **values}.items() if k in fields})


@pytest.mark.parametrize("name", [*MODEL_FREE, "mopo", "morel", "combo"])
def test_a_batch_draws_every_transition_alike(name):
    """sample_batch draws each of N rows with probability 1/N (N not the observation width)."""
    method, n = load_method(name), 5
    rows = jnp.arange(n, dtype=jnp.float32)
    obs, action = jnp.broadcast_to(rows[:, None], (n, 3)), jnp.broadcast_to(rows[:, None], (n, 2))
    data = Transitions(obs, action, rows, obs, rows, action, rows)
    batch = jax.jit(method.sample_batch, static_argnums=1)(data, 5000, jax.random.PRNGKey(0))
    counts = np.bincount(np.asarray(batch.reward, int), minlength=n)
    np.testing.assert_allclose(counts / 5000, 1 / n, atol=0.03)
    np.testing.assert_array_equal(batch.obs[:, 0], batch.reward)  # one row's fields together


@pytest.mark.parametrize("name", [*ENSEMBLES, "unifloral"])
def test_each_critic_of_the_ensemble_is_its_own_slice_and_starts_apart(name):
    """The ensemble's parameters lead with the critic axis, critic i's output is the network of
    slice i, and the critics start from different initial parameters."""
    method = load_method(name)
    extra = dict(ln=True, init_scheme="released") if name == "unifloral" else {}
    ensemble = method.Ensemble(hidden_dims=(8,), num=3, **extra)
    obs, action = jnp.ones((4, 3)), jnp.full((4, 2), 0.5)
    params = ensemble.init(jax.random.PRNGKey(0), obs, action)
    assert all(leaf.shape[0] == 3 for leaf in jax.tree.leaves(params))
    q = ensemble.apply(params, obs, action)
    for i in range(3):
        alone = method.Ensemble(hidden_dims=(8,), num=1, **extra)
        one = jax.tree.map(lambda p: p[i : i + 1], params)
        np.testing.assert_allclose(alone.apply(one, obs, action)[0], q[i], rtol=1e-6)
    kernels = [k for k in jax.tree.leaves(params) if k.ndim == 3]
    assert all(not np.allclose(k[0], k[1]) and not np.allclose(k[1], k[2]) for k in kernels)


@pytest.mark.parametrize("name", ["rebrac", "sac_n", "edac", "cql", "mopo", "morel", "combo"])
def test_released_output_layers_are_uniform_on_both_sides_of_zero(name):
    """uniform(scale): U(-scale, scale), its draws spread over both halves of the interval."""
    draws = np.asarray(load_method(name).uniform(3e-3)(jax.random.PRNGKey(0), (2000,)))
    assert draws.min() >= -3e-3 and draws.max() <= 3e-3
    assert (draws < -2e-3).mean() > 0.1 and (draws > 2e-3).mean() > 0.1
    np.testing.assert_allclose(draws.mean(), 0, atol=2e-4)


@pytest.mark.parametrize("name", MODEL_FREE)
def test_the_first_adam_step_is_the_released_optimisers(name):
    """Adam's first step moves each parameter by -lr g / (|g| + 1e-5) (the released eps): the
    ratio of step to g / (|g| + eps) is one learning rate for every parameter of a network."""
    method = load_method(name)
    args = small_args(method, num_critics=2)
    state = method.create_state(args, 3, 2, jax.random.PRNGKey(0))
    after, _ = jax.jit(method.make_train_step(args, one_transition()))(state, jax.random.PRNGKey(1))
    assert assert_first_adam_steps(state, after) >= 1


@pytest.mark.parametrize("name", ["td3_bc", "iql", "rebrac"])
def test_the_files_without_a_critic_count_train_two_critics(name):
    """TD3's clipped double Q (and IQL's, ReBRAC's): two critics, as the released files."""
    method = load_method(name)
    state = method.create_state(small_args(method), 3, 2, jax.random.PRNGKey(0))
    assert {leaf.shape[0] for leaf in jax.tree.leaves(state.critic.params)} == {2}
    assert {leaf.shape[0] for leaf in jax.tree.leaves(state.critic_target)} == {2}


@pytest.mark.parametrize("name", ["sac_n", "edac", "cql", "mopo", "morel", "combo"])
@pytest.mark.parametrize("num", [None, 3])
def test_a_sampled_action_and_its_log_probability_are_the_tanh_gaussians(name, num):
    """a = tanh(u), u = mean + std * noise, noise the key's normal draw, and log pi(a) =
    sum over actions of log N(u; mean, std) - log(1 - tanh(u)^2) (SAC, appendix C)."""
    r = np.random.default_rng(0)
    mean, log_std = r.normal(size=(4, 2)), r.uniform(-1, 0.5, (4, 2))
    outputs = (jnp.asarray(mean, jnp.float32), jnp.asarray(log_std, jnp.float32))
    key = jax.random.PRNGKey(3)
    action, log_prob = load_method(name).sample_action(lambda p, o: outputs, None, None, key, num)
    noise = np.asarray(jax.random.normal(key, (4, 2) if num is None else (num, 4, 2)), np.float64)
    u = mean + np.exp(log_std) * noise
    log_normal = -0.5 * noise**2 - log_std - 0.5 * np.log(2 * np.pi)
    expected = (log_normal - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    np.testing.assert_allclose(action, np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-4)


SAC_FAMILY = ["sac_n", "edac", "cql", "mopo", "morel", "combo"]


@pytest.mark.parametrize("name", SAC_FAMILY)
def test_the_log_std_is_clipped_to_the_released_range(name):
    """The actor's log-std head is clipped to [-5, 2] (the released LOG_STD_MIN, LOG_STD_MAX); the
    mean head is not clipped."""
    method, obs = load_method(name), jnp.ones((2, 3))
    actor = method.Actor(2, (8,))
    params = actor.init(jax.random.PRNGKey(0), obs)
    for bias, log_std in [(-100.0, -5.0), (100.0, 2.0)]:
        heads = {k: v for k, v in params["params"].items() if k != "Dense_0"}
        shifted = {k: {**v, "bias": jnp.full_like(v["bias"], bias)} for k, v in heads.items()}
        mean, clipped = actor.apply({"params": {**params["params"], **shifted}}, obs)
        np.testing.assert_array_equal(clipped, log_std)
        assert np.abs(mean).min() > 50


def kernel_shapes(params) -> list[tuple[int, ...]]:
    """The Dense layers' kernel shapes in the order the network applies them."""
    paths = jax.tree_util.tree_leaves_with_path(params)
    kernels = {jax.tree_util.keystr(k): v.shape for k, v in paths if "kernel" in str(k[-1])}
    return [kernels[k] for k in sorted(kernels, key=lambda k: int(k.split("Dense_")[1][0]))]


@pytest.mark.parametrize("name", [*MODEL_FREE, "mopo", "morel", "combo"])
def test_every_network_has_the_hidden_layers_its_widths_say(name):
    """Hidden layers of the widths asked for, then the heads (the action or mean, SAC's log-std,
    one output per critic)."""
    method, widths = load_method(name), dict(actor_hidden_dims=(8, 6), critic_hidden_dims=(8, 6))
    args = small_args(method, hidden_dims=(8, 6), **widths)
    actor = method.Actor(2, (8, 6)) if name != "unifloral" else method.build_actor(args, 2)
    heads = 2 if name in SAC_FAMILY else 1  # a log-std head beside the mean (IQL: a parameter)
    shapes = kernel_shapes(actor.init(jax.random.PRNGKey(0), jnp.ones((1, 3))))
    assert shapes == [(3, 8), (8, 6), *[(6, 2)] * heads], shapes
    if hasattr(method, "Ensemble"):
        extra = dict(ln=True, init_scheme="released") if name == "unifloral" else {}
        ensemble = method.Ensemble(hidden_dims=(8, 6), num=2, **extra)
        params = ensemble.init(jax.random.PRNGKey(0), jnp.ones((1, 3)), jnp.ones((1, 2)))
        assert kernel_shapes(params) == [(2, 5, 8), (2, 8, 6), (2, 6, 1)]


@pytest.mark.parametrize("name", SAC_FAMILY)
def test_the_heads_start_within_the_released_bounds(name):
    """The actor's mean and log-std heads U(+-1e-3), the critics' U(+-3e-3), hidden biases 0.1."""
    method, obs, action = load_method(name), jnp.ones((1, 3)), jnp.ones((1, 2))
    actor = method.Actor(2, (8,)).init(jax.random.PRNGKey(0), obs)["params"]
    critic = method.Ensemble((8,), 2).init(jax.random.PRNGKey(0), obs, action)["params"]
    critic = next(iter(critic.values()))  # the vmapped critic's layers
    for layers, bound in [({k: actor[k] for k in ("Dense_1", "Dense_2")}, 1e-3), (critic, 3e-3)]:
        heads = [leaf for k, v in layers.items() if k != "Dense_0" for leaf in v.values()]
        assert all(1e-4 < np.abs(h).max() <= bound for h in heads), name
    np.testing.assert_array_equal(actor["Dense_0"]["bias"], np.float32(0.1))
    np.testing.assert_array_equal(critic["Dense_0"]["bias"], np.float32(0.1))


@pytest.mark.parametrize("name", ["sac_n", "edac", "cql", "mopo", "morel", "combo"])
def test_the_critic_scores_several_actions_per_state_in_one_call(name):
    """Each file's Critic promises that leading axes of `action` are several actions for the same
    states: its Q for (K, batch, |A|) actions is K calls of one (batch, |A|) each."""
    critic = load_method(name).Critic((8,))
    r = np.random.default_rng(0)
    obs = jnp.asarray(r.normal(size=(5, 3)), jnp.float32)
    actions = jnp.asarray(r.uniform(-1, 1, (4, 5, 2)), jnp.float32)
    params = critic.init(jax.random.PRNGKey(0), obs, actions[0])
    together = jax.jit(critic.apply)(params, obs, actions)
    assert together.shape == (4, 5)
    for k in range(4):
        one = jax.jit(critic.apply)(params, obs, actions[k])
        np.testing.assert_allclose(together[k], one, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ENSEMBLES)
def test_the_critics_and_iqls_value_take_inputs_of_any_leading_shape(name):
    """Every axis a critic and IQL's value read is counted from the end (features -1, the output's
    1 squeezed at -1, the state broadcast to the action's leading shape), so (2, 5, dim) inputs
    give the (2, 5) outputs of the five-row calls stacked."""
    method = load_method(name)
    critic = method.Critic(hidden_dims=(8,))
    r = np.random.default_rng(0)
    obs, action = (jnp.asarray(r.normal(size=(2, 5, d)), jnp.float32) for d in (3, 2))
    params = critic.init(jax.random.PRNGKey(0), obs[0], action[0])
    q = critic.apply(params, obs, action)
    assert q.shape == (2, 5)
    rows = jnp.stack([critic.apply(params, obs[i], action[i]) for i in range(2)])
    np.testing.assert_allclose(q, rows, rtol=1e-5, atol=1e-6)
    if name == "iql":
        value = method.Value((8,))
        v_params = value.init(jax.random.PRNGKey(1), obs[0])
        v = value.apply(v_params, obs)
        assert v.shape == (2, 5)
        np.testing.assert_allclose(v, jnp.stack([value.apply(v_params, o) for o in obs]), atol=1e-6)
