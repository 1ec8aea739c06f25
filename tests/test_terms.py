"""Each method's first update against the paper's equations, written out by hand on a fixed batch.

One update from a state whose target networks differ from the online ones (so a target that reads
the wrong network shows), on transitions with `done` set in some rows (so a dropped done mask
shows). The method's losses must equal the hand-written ones, and its gradients too: after Adam's
first step the first moment is exactly 0.1 x the gradient, so the gradient each network was
trained with is read back from its optimiser state. The target networks must be the Polyak average
of the old targets and the new online networks. These are the tests that reject the mistakes in
mutation/mutants.yaml (docs/testing.md).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_method
from unifloral_kit.data import Transitions
from test_unifloral import assert_same
from helpers import assert_first_adam_steps, brute_force_diversity, compiled, unifloral_args

OBS, ACT = 3, 2
GAMMA, TAU = 0.9, 0.25  # far from the defaults, so a swapped constant shows


def transitions(n=48, seed=0) -> Transitions:
    """Random transitions, a third of them terminal."""
    r = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(r.normal(size=shape), jnp.float32)  # noqa: E731
    action = jnp.asarray(r.uniform(-0.9, 0.9, (n, ACT)), jnp.float32)
    done = jnp.asarray(np.arange(n) % 3 == 0, jnp.float32)
    return Transitions(f(n, OBS), action, f(n), f(n, OBS), done, jnp.flip(action, 0), jnp.zeros(n))


def gradient(train_state):
    """The gradient of a TrainState's only Adam step: the first moment is 0.1 x the gradient."""
    return jax.tree.map(lambda m: m / 0.1, train_state.opt_state[0].mu)


def assert_tree_close(x, y, rtol=2e-4):
    for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        np.testing.assert_allclose(a, b, rtol=0, atol=rtol * np.abs(b).max() + 1e-8)


def polyak(online, target):
    return jax.tree.map(lambda o, t: TAU * o + (1 - TAU) * t, online, target)


def first_update(method, args, data, distinct=("critic_target",)):
    """(state before, state after, metrics, key) of one jitted update; the fields in
    `distinct` start from other initial parameters than their online networks."""
    state = compiled(method.create_state, args, OBS, ACT, jax.random.PRNGKey(0))
    other = compiled(method.create_state, args, OBS, ACT, jax.random.PRNGKey(1))
    state = state._replace(**{name: getattr(other, name) for name in distinct})
    rng = jax.random.PRNGKey(2)
    after, metrics = jax.jit(method.make_train_step(args, data))(state, rng)
    return state, after, metrics, rng


def soft_target(state, batch, key, min_q=True):
    """SAC-N's eq. 3: r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(s')."""
    mean, log_std = state.actor.apply_fn(state.actor.params, batch.next_obs)
    action, log_prob = tanh_gaussian(mean, log_std, jax.random.normal(key, mean.shape))
    q = state.critic.apply_fn(state.critic_target, batch.next_obs, action)
    alpha = state.alpha.apply_fn(state.alpha.params)
    return batch.reward + GAMMA * (1 - batch.done) * (q.min(0) - alpha * log_prob)


def tanh_gaussian(mean, log_std, noise):
    """a = tanh(u), u = mean + std * noise, and log pi(a) = log N(u) - sum log(1 - tanh(u)^2)."""
    u = mean + jnp.exp(log_std) * noise
    log_normal = (-0.5 * noise**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
    return jnp.tanh(u), log_normal - jnp.log(1 - jnp.tanh(u) ** 2).sum(-1)


def squared_error(state, params, batch, target):
    q = state.critic.apply_fn(params, batch.obs, batch.action)
    return ((q - target[None]) ** 2).mean(1).sum()


def check_squared_error_critic(state, after, metrics, batch, target):
    """The critic loss sum_i mean (Q_i(s, a) - target)^2, its gradient, and the Polyak targets."""
    loss, grads = compiled(
        jax.value_and_grad(squared_error, 1), state, state.critic.params, batch, target
    )
    np.testing.assert_allclose(metrics["critic_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.critic), grads)
    assert_tree_close(after.critic_target, polyak(after.critic.params, state.critic_target))


def check_sac_actor_and_alpha(state, after, metrics, batch, key, action_dim=None):
    """SAC's actor loss E[alpha log pi(a|s) - min_i Q_i(s, a)] with the updated critics, and the
    temperature loss -log(alpha) (log pi + target entropy), target entropy -|A|."""
    action_dim = action_dim or ACT
    alpha = state.alpha.apply_fn(state.alpha.params)

    def actor_loss(params):
        mean, log_std = state.actor.apply_fn(params, batch.obs)
        noise = jax.random.normal(key, mean.shape)
        action, log_prob = tanh_gaussian(mean, log_std, noise)
        q = after.critic.apply_fn(after.critic.params, batch.obs, action).min(0)
        return (alpha * log_prob - q).mean(), log_prob.mean()

    value_and_grad = jax.value_and_grad(actor_loss, has_aux=True)
    (loss, log_prob), grads = compiled(value_and_grad, state.actor.params)
    np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.actor), grads)
    # d/d(log alpha) of -log(alpha) (log_prob - |A|) is -(log_prob - |A|)
    np.testing.assert_allclose(
        gradient(after.alpha)["params"]["log_alpha"], -(log_prob - action_dim), rtol=1e-4
    )


# The model-based first updates' small settings: 8 real and 24 model rows a batch.
MODEL_BASED = dict(hidden_dims=(16, 16), num_critics=3, batch_size=32, rollout_batch_size=40)
MODEL_BASED.update(rollout_length=3, real_ratio=0.25, gamma=GAMMA)
SAC_ARGS = dict(hidden_dims=(16, 16), num_critics=3, batch_size=16, gamma=GAMMA, polyak_step=TAU)
SAC_ARGS.update(init_entropy_coef=0.5)


def the_file_or_its_config(name, unified, **values):
    """(module, Args): the file `name` with `values`, or unifloral.py's config `name` carrying the
    same settings (the unified run that reproduces the file's, tests/helpers.py)."""
    method = load_method(name)
    args = method.Args(**values)
    return (load_method("unifloral"), unifloral_args(name, args)) if unified else (method, args)


def check_sac_n(method, args):
    data = transitions()
    state, after, metrics, rng = first_update(method, args, data)
    k_batch, k_critic, k_actor = jax.random.split(rng, 3)  # unifloral's first three of five
    batch = method.sample_batch(data, 16, k_batch)
    target = compiled(soft_target, state, batch, k_critic)
    check_squared_error_critic(state, after, metrics, batch, target)
    check_sac_actor_and_alpha(state, after, metrics, batch, k_actor)


def check_edac(method, args):
    data = transitions()
    state, after, metrics, rng = first_update(method, args, data)
    k_batch, k_critic, k_actor = jax.random.split(rng, 3)
    batch = method.sample_batch(data, 16, k_batch)
    target = compiled(soft_target, state, batch, k_critic)

    def loss(params):
        diversity, _ = brute_force_diversity(state.critic.apply_fn, params, batch.obs, batch.action)
        return squared_error(state, params, batch, target) + 0.7 * diversity

    value, grads = compiled(jax.value_and_grad(loss), state.critic.params)
    np.testing.assert_allclose(metrics["critic_loss"], value, rtol=1e-4)
    assert_tree_close(gradient(after.critic), grads)
    assert_tree_close(after.critic_target, polyak(after.critic.params, state.critic_target))
    check_sac_actor_and_alpha(state, after, metrics, batch, k_actor)


class TestSACN:
    def test_critic_actor_alpha_and_targets_are_the_equations(self):
        check_sac_n(*the_file_or_its_config("sac_n", False, **SAC_ARGS))


class TestEDAC:
    def test_critic_loss_is_the_soft_target_plus_the_diversity_term(self):
        check_edac(*the_file_or_its_config("edac", False, **SAC_ARGS, eta=0.7))


class TestCQL:
    def test_critic_loss_is_the_soft_target_plus_cql_h(self):
        """CQL(H) (eq. 4, appendix F): alpha' / N (T logsumexp over the importance samples of
        (Q(s, a_k) - log density(a_k)) / T - Q(s, a)) for each of the N critics, a_k uniform
        (density 0.5^|A|) or from pi at s and at s' (density pi), beside the TD error summed over
        critics: the released file's mean over critics, so the table's alpha' = 10 with N = 10 is a
        weight of 1 per critic. The actor at its own learning rate."""
        cql, data = load_method("cql"), transitions()
        args = cql.Args(**SAC_ARGS, cql_num_samples=4, cql_min_q_weight=3.0, cql_temperature=2.0)
        args = dataclasses.replace(args, actor_lr=1e-3)
        state, after, metrics, rng = first_update(cql, args, data)
        k_batch, k_critic, k_actor = jax.random.split(rng, 3)
        k_next, k_cql = jax.random.split(k_critic)
        batch = cql.sample_batch(data, 16, k_batch)
        target = compiled(soft_target, state, batch, k_next)
        k_uniform, k_pi = jax.random.split(k_cql)
        uniform = jax.random.uniform(k_uniform, (4, 16, ACT), minval=-1, maxval=1)
        mean, log_std = state.actor.apply_fn(
            state.actor.params, jnp.concatenate([batch.obs, batch.next_obs])
        )
        noise = jax.random.normal(k_pi, (4, *mean.shape))
        pi_action, pi_logp = tanh_gaussian(mean, log_std, noise)
        samples = jnp.concatenate([uniform, pi_action[:, :16], pi_action[:, 16:]])
        density = jnp.concatenate(
            [jnp.full((4, 16), ACT * np.log(0.5)), pi_logp[:, :16], pi_logp[:, 16:]]
        )

        def loss(params):
            q_samples = state.critic.apply_fn(params, batch.obs, samples)  # (N, 12, batch)
            lse = 2.0 * jax.nn.logsumexp((q_samples - density) / 2.0, axis=1)
            q = state.critic.apply_fn(params, batch.obs, batch.action)
            per_critic = 3.0 / args.num_critics  # alpha' / N
            return (
                squared_error(state, params, batch, target) + per_critic * (lse - q).mean(1).sum()
            )

        value, grads = compiled(jax.value_and_grad(loss), state.critic.params)
        np.testing.assert_allclose(metrics["critic_loss"], value, rtol=1e-4)
        assert_tree_close(gradient(after.critic), grads)
        check_sac_actor_and_alpha(state, after, metrics, batch, k_actor)
        lr = jax.tree.leaves(
            jax.tree.map(lambda p, q: p - q, after.actor.params, state.actor.params)
        )
        assert max(float(jnp.abs(x).max()) for x in lr) == pytest.approx(1e-3, rel=1e-2)

    def test_released_estimator_is_one_logsumexp_over_every_critic_and_sample(self):
        """--cql_estimator released (the released cql.py): one uniform, one pi(s) and one pi(s')
        action per state, pi(s') scored at Q(s', .), the data action inside, one logsumexp over
        every critic's values together (critics mixed), no density correction; alpha' x the mean
        over critics and batch of (logsumexp - Q(s, a))."""
        cql, data = load_method("cql"), transitions()
        args = cql.Args(
            **SAC_ARGS, cql_estimator="released", cql_min_q_weight=3.0, cql_temperature=2.0
        )
        state, after, metrics, rng = first_update(cql, args, data)
        k_batch, k_critic, _ = jax.random.split(rng, 3)
        k_next, k_cql = jax.random.split(k_critic)
        batch = cql.sample_batch(data, 16, k_batch)
        target = compiled(soft_target, state, batch, k_next)
        samples, _ = cql_samples(state, batch, k_cql, 1)  # uniform, pi(s), pi(s')

        def loss(params):
            q, lse = released_logsumexp(state, params, batch, samples, 2.0)
            return squared_error(state, params, batch, target) + 3.0 * (lse - q).mean()

        value, grads = compiled(jax.value_and_grad(loss), state.critic.params)
        np.testing.assert_allclose(metrics["critic_loss"], value, rtol=1e-4)
        assert_tree_close(gradient(after.critic), grads)


TD3_ARGS = dict(hidden_dims=(16, 16), batch_size=16, gamma=GAMMA, polyak_step=TAU)
TD3_ARGS.update(critic_updates_per_step=1, policy_noise=0.4, noise_clip=0.3)
REBRAC_ARGS = dict(**TD3_ARGS, actor_bc_coef=0.3, critic_bc_coef=0.6)


def td3_target(state, batch, key, critic_bc=0.0, noise=(0.4, 0.3)):
    """TD3's eqs. 14-15: r + gamma (1 - d) min_i Q'_i(s', a'), a' = clip(pi'(s') + clip(eps, -c, c),
    -1, 1), eps ~ N(0, sigma^2), (sigma, c) = noise (ReBRAC: minus beta_2 ||a' - a'_data||^2
    inside)."""
    sigma, c = noise
    noise = jnp.clip(sigma * jax.random.normal(key, batch.action.shape), -c, c)
    action = jnp.clip(state.actor.apply_fn(state.actor_target, batch.next_obs) + noise, -1, 1)
    q = state.critic.apply_fn(state.critic_target, batch.next_obs, action).min(0)
    q -= critic_bc * ((action - batch.next_action) ** 2).sum(-1)
    return batch.reward + GAMMA * (1 - batch.done) * q


def check_td3_critic(method, args, data, critic_bc=0.0):
    state, after, metrics, rng = first_update(method, args, data, ("actor_target", "critic_target"))
    k_batch, k_noise = jax.random.split(rng)
    batch = method.sample_batch(data, 16, k_batch)
    noise = (args.policy_noise, args.noise_clip)
    # the critic step's key: the files split the second key per critic step; unifloral.py, at one
    # critic step, uses that key itself (as SAC-N's single critic key)
    k_critic = k_noise if method.ALGORITHM == "unifloral" else jax.random.split(k_noise, 1)[0]
    target = td3_target(state, batch, k_critic, critic_bc, noise)
    loss, grads = compiled(
        jax.value_and_grad(squared_error, 1), state, state.critic.params, batch, target
    )
    np.testing.assert_allclose(metrics["critic_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.critic), grads)
    assert_tree_close(after.critic_target, polyak(after.critic.params, state.critic_target))
    assert_tree_close(after.actor_target, polyak(after.actor.params, state.actor_target))
    return state, after, metrics, batch


class TestTD3BC:
    def test_critic_actor_and_targets_are_the_equations(self):
        """TD3+BC's eq. 3: -lambda Q_1(s, pi(s)) + (pi(s) - a)^2, lambda = alpha / mean|Q_1| held
        constant, both terms means over the batch (and the BC term over action dimensions)."""
        td3_bc, data = load_method("td3_bc"), transitions()
        args = td3_bc.Args(**TD3_ARGS, td3_alpha=1.7)
        state, after, metrics, batch = check_td3_critic(td3_bc, args, data)

        def actor_loss(params):
            action = state.actor.apply_fn(params, batch.obs)
            q = after.critic.apply_fn(after.critic.params, batch.obs, action)[0]
            lmbda = jax.lax.stop_gradient(1.7 / jnp.abs(q).mean())
            return -lmbda * q.mean() + ((action - batch.action) ** 2).mean()

        loss, grads = compiled(jax.value_and_grad(actor_loss), state.actor.params)
        np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-4)
        assert_tree_close(gradient(after.actor), grads)

    @pytest.mark.parametrize("q_value", [1e-7, 2e-8])
    def test_lambda_is_guarded_where_mean_q_is_at_or_below_1e_7(self, q_value):
        """lambda = alpha / (mean|Q_1| + 1e-7): finite at mean|Q| = 1e-7 and positive below it (a
        guard of the wrong sign divides by zero there, and turns lambda negative below)."""
        td3_bc = load_method("td3_bc")
        args = td3_bc.Args(**TD3_ARGS, td3_alpha=1.7)
        loss, batch, action = actor_loss_at_a_tiny_q(td3_bc, args, q_value)
        lmbda = 1.7 / (np.float32(q_value) + np.float32(1e-7))
        bc = ((action - batch.action) ** 2).mean()
        np.testing.assert_allclose(loss, -lmbda * np.float32(q_value) + bc, rtol=1e-5)


def actor_loss_at_a_tiny_q(method, args, q_value):
    """(the file's actor loss, the batch, the actor's actions before its step) of one update with
    a critic that is q_value everywhere (every weight 0, the output bias q_value) on data whose
    every row is terminal with reward q_value: the critic's step leaves it as it is, so the actor's
    lambda reads mean|Q| = q_value, where the 1e-7 of lambda's denominator guards the division."""
    data = transitions()._replace(reward=jnp.full(48, q_value), done=jnp.ones(48))
    state = compiled(method.create_state, args, OBS, ACT, jax.random.PRNGKey(0))
    out = f"Dense_{len(args.hidden_dims)}"

    def constant(path, p):
        named = "/".join(str(getattr(k, "key", k)) for k in path)
        return jnp.full_like(p, q_value) if out in named and "bias" in named else p * 0

    critic = jax.tree_util.tree_map_with_path(constant, state.critic.params)
    state = state._replace(critic=state.critic.replace(params=critic), critic_target=critic)
    rng = jax.random.PRNGKey(2)
    after, metrics = compiled(method.make_train_step(args, data), state, rng)
    assert_tree_close(after.critic.params, critic, rtol=0)  # the critic's step changed nothing
    batch = method.sample_batch(data, 16, jax.random.split(rng)[0])
    action = state.actor.apply_fn(state.actor.params, batch.obs)
    return metrics["actor_loss"], batch, action


def check_rebrac(method, args):
    """ReBRAC: the critic's target subtracts beta_2 ||a' - a'_data||^2; the actor minimises
    beta_1 ||pi(s) - a||^2 - min_i Q_i(s, pi(s)) / mean|min_i Q_i| (held constant)."""
    state, after, metrics, batch = check_td3_critic(method, args, transitions(), critic_bc=0.6)

    def actor_loss(params):
        action = state.actor.apply_fn(params, batch.obs)
        q = after.critic.apply_fn(after.critic.params, batch.obs, action).min(0)
        lmbda = jax.lax.stop_gradient(1 / jnp.abs(q).mean())
        return (0.3 * ((action - batch.action) ** 2).sum(-1) - lmbda * q).mean()

    loss, grads = compiled(jax.value_and_grad(actor_loss), state.actor.params)
    np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.actor), grads)


class TestReBRAC:
    def test_critic_actor_and_targets_are_the_equations(self):
        check_rebrac(*the_file_or_its_config("rebrac", False, **REBRAC_ARGS))

    @pytest.mark.parametrize("q_value", [1e-7, 2e-8])
    def test_lambda_is_guarded_where_mean_q_is_at_or_below_1e_7(self, q_value):
        """lambda = 1 / (mean|Q| + 1e-7): finite at mean|Q| = 1e-7 and positive below it (a
        guard of the wrong sign divides by zero there, and turns lambda negative below)."""
        rebrac = load_method("rebrac")
        args = rebrac.Args(**REBRAC_ARGS)
        loss, batch, action = actor_loss_at_a_tiny_q(rebrac, args, q_value)
        lmbda = 1 / (np.float32(q_value) + np.float32(1e-7))
        bc = 0.3 * ((action - batch.action) ** 2).sum(-1)
        np.testing.assert_allclose(loss, (bc - lmbda * np.float32(q_value)).mean(), rtol=1e-5)

    def test_noisy_target_actions_are_clipped_and_q_can_stay_unnormalised(self):
        """Noise large enough that pi'(s') + eps leaves [-1, 1] on both sides (the target's clip
        at -1 and at 1 both bind), and --normalize_q False: the actor's Q term has weight 1."""
        rebrac, data = load_method("rebrac"), transitions()
        noisy = {**TD3_ARGS, "policy_noise": 3.0, "noise_clip": 2.0}
        args = rebrac.Args(**noisy, actor_bc_coef=0.3, critic_bc_coef=0.6, normalize_q=False)
        state, after, metrics, batch = check_td3_critic(rebrac, args, data, critic_bc=0.6)

        def actor_loss(params):
            action = state.actor.apply_fn(params, batch.obs)
            q = after.critic.apply_fn(after.critic.params, batch.obs, action).min(0)
            return (0.3 * ((action - batch.action) ** 2).sum(-1) - q).mean()

        loss, grads = compiled(jax.value_and_grad(actor_loss), state.actor.params)
        np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-4)
        assert_tree_close(gradient(after.actor), grads)


IQL_ARGS = dict(hidden_dims=(16, 16), batch_size=16, gamma=GAMMA, polyak_step=TAU, num_updates=10)
IQL_ARGS.update(expectile=0.8, beta=2.0, exp_adv_clip=1.5)


def check_iql(method, args):
    """IQL's eqs. 5-7: V regresses the tau-expectile of min_i Q'_i(s, a); Q regresses
    r + gamma (1 - d) V(s'); the actor maximises min(exp(beta (Q'(s, a) - V(s))), clip) log
    pi(a|s)."""
    data = transitions()
    state, after, metrics, rng = first_update(method, args, data)
    batch = method.sample_batch(data, 16, jax.random.split(rng)[0])
    q_target = state.critic.apply_fn(state.critic_target, batch.obs, batch.action).min(0)

    def value_loss(params):
        u = q_target - state.value.apply_fn(params, batch.obs)
        return (jnp.where(u < 0, 0.2, 0.8) * u**2).mean()

    loss, grads = compiled(jax.value_and_grad(value_loss), state.value.params)
    np.testing.assert_allclose(metrics["value_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.value), grads)
    v_next = state.value.apply_fn(state.value.params, batch.next_obs)
    target = batch.reward + GAMMA * (1 - batch.done) * v_next
    loss, grads = compiled(
        jax.value_and_grad(squared_error, 1), state, state.critic.params, batch, target
    )
    np.testing.assert_allclose(metrics["critic_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.critic), grads)
    weights = jnp.minimum(
        jnp.exp(2.0 * (q_target - state.value.apply_fn(state.value.params, batch.obs))), 1.5
    )

    def actor_loss(params):
        mean, log_std = state.actor.apply_fn(params, batch.obs)
        std = jnp.exp(log_std)
        log_prob = (
            -((batch.action - mean) ** 2) / (2 * std**2) - jnp.log(std * np.sqrt(2 * np.pi))
        ).sum(-1)
        return -(weights * log_prob).mean()

    loss, grads = compiled(jax.value_and_grad(actor_loss), state.actor.params)
    np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-4)
    assert_tree_close(gradient(after.actor), grads)
    assert_tree_close(after.critic_target, polyak(after.critic.params, state.critic_target))


class TestIQL:
    def test_value_critic_actor_and_targets_are_the_equations(self):
        check_iql(*the_file_or_its_config("iql", False, **IQL_ARGS))

    def test_the_log_std_is_clipped_to_the_released_range(self):
        iql = load_method("iql")
        args = iql.Args(hidden_dims=(8,))
        params = iql.create_state(args, OBS, ACT, jax.random.PRNGKey(0)).actor.params
        params["params"]["log_std"] = jnp.array([-30.0, 5.0])
        _, log_std = iql.Actor(ACT, (8,)).apply(params, jnp.zeros((1, OBS)))
        np.testing.assert_array_equal(log_std, [-20.0, 2.0])


class TestUnifloral:
    """unifloral.py under the prior methods' configs against the equations their files are tested
    on, and a switch set no config uses: a sampling actor's Q term and -log pi(a|s) without SAC's
    entropy."""

    @pytest.mark.parametrize(
        "name, check, values",
        [
            ("sac_n", check_sac_n, SAC_ARGS),
            ("edac", check_edac, {**SAC_ARGS, "eta": 0.7}),
            ("rebrac", check_rebrac, REBRAC_ARGS),
            ("iql", check_iql, IQL_ARGS),
        ],
        ids=["sac_n", "edac", "rebrac", "iql"],
    )
    def test_the_configs_first_update_is_the_equations(self, name, check, values):
        check(*the_file_or_its_config(name, True, **values))

    def test_a_tanh_gaussian_actor_without_entropy_samples_for_q_and_scores_the_data_action(self):
        """-min_i Q_i(s, tanh(u)), u ~ N(mu, sigma) by the actor's key, plus beta_BC times
        -log pi(a|s) of the dataset action: log N(atanh a) - sum log(1 - a^2)."""
        uni, data = load_method("unifloral"), transitions()
        _, args = the_file_or_its_config("sac_n", True, **SAC_ARGS)
        args = dataclasses.replace(args, entropy_loss=False, actor_entropy_coef=0.0)
        args = dataclasses.replace(args, critic_entropy_coef=0.0, actor_bc_coef=0.5)
        state, after, metrics, rng = first_update(uni, args, data)
        k_batch, _, k_actor = jax.random.split(rng, 3)
        batch = uni.sample_batch(data, 16, k_batch)

        def actor_loss(params):
            mean, log_std = state.actor.apply_fn(params, batch.obs)
            action, _ = tanh_gaussian(mean, log_std, jax.random.normal(k_actor, mean.shape))
            q = after.critic.apply_fn(after.critic.params, batch.obs, action).min(0)
            u = jnp.arctanh(batch.action)
            z = (u - mean) / jnp.exp(log_std)
            log_normal = (-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
            log_prob = log_normal - jnp.log(1 - batch.action**2).sum(-1)
            return (-q - 0.5 * log_prob).mean()

        loss, grads = compiled(jax.value_and_grad(actor_loss), state.actor.params)
        np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-4)
        assert_tree_close(gradient(after.actor), grads)


class TestBC:
    def test_bc_loss_is_the_mean_squared_error_of_the_tanh_actor(self):
        bc, data = load_method("bc"), transitions()
        args = bc.Args(hidden_dims=(16, 16), batch_size=16)
        state, after, metrics, rng = first_update(bc, args, data, ())
        batch = bc.sample_batch(data, 16, jax.random.split(rng)[0])

        def loss(params):
            return ((state.actor.apply_fn(params, batch.obs) - batch.action) ** 2).mean()

        value, grads = compiled(jax.value_and_grad(loss), state.actor.params)
        np.testing.assert_allclose(metrics["actor_loss"], value, rtol=1e-4)
        assert_tree_close(gradient(after.actor), grads)
        far = state.actor.apply_fn(state.actor.params, 1e4 * jnp.ones((4, OBS)))
        assert np.all(np.abs(far) <= 1)  # tanh-squashed into the action range


class TestMOPO:
    def test_mopo_is_unifloral_sac_n_on_the_world_models_rollouts(
        self, pendulum_model, pendulum_random
    ):
        """Two implementations of the same equations: MOPO's file and unifloral.py's SAC-N config
        with model_based on (the same world model, rollouts, penalty and batch). Every part of the
        state agrees after the first update (a rollout) and after 30 more (a second rollout at
        25)."""
        mopo, uni = load_method("mopo"), load_method("unifloral")
        _, path = pendulum_model
        args = mopo.Args(
            dataset=pendulum_random,
            dynamics=str(path),
            **MODEL_BASED,
            rollout_interval=25,
            model_retain_epochs=2,
            penalty_coef=0.7,
            num_updates=100,
        )
        unified = unifloral_args("sac_n", args)
        unified = dataclasses.replace(unified, model_based=True, dataset=pendulum_random)
        data = jax.device_put(mopo.load_dataset(pendulum_random)[0])
        theirs = mopo.create_state(args, 4, 1, jax.random.PRNGKey(0))
        ours = uni.create_state(unified, 4, 1, jax.random.PRNGKey(0))
        keys = jax.random.split(jax.random.PRNGKey(3), 31)
        for method, a in ((mopo, args), (uni, unified)):
            step = method.make_train_step(a, data)
            state = theirs if method is mopo else ours
            state = jax.jit(lambda s: jax.lax.scan(step, s, keys)[0])(state)
            theirs, ours = (state, ours) if method is mopo else (theirs, state)

        # The model rows' next actions: unifloral stores the policy's at next_obs (its critic BC
        # term reads them), MOPO the row's own (SAC-N's critic never reads them).
        def without_next_action(state):
            data = state.buffer.data._replace(next_action=jnp.zeros(()))
            return state._replace(model={}, buffer=state.buffer._replace(data=data))

        assert_same(without_next_action(theirs), without_next_action(ours), rtol=1e-4)


def cql_samples(state, batch, key, n, action_dim=None):
    """CQL(H)'s importance samples by hand: n uniform actions (log density |A| log 0.5), then n
    from pi at s and n at s' (log density log pi); (3n, batch, |A|) and (3n, batch)."""
    size, act = len(batch.obs), action_dim or ACT
    k_uniform, k_pi = jax.random.split(key)
    uniform = jax.random.uniform(k_uniform, (n, size, act), minval=-1, maxval=1)
    both = jnp.concatenate([batch.obs, batch.next_obs])
    mean, log_std = state.actor.apply_fn(state.actor.params, both)
    action, log_prob = tanh_gaussian(mean, log_std, jax.random.normal(k_pi, (n, *mean.shape)))
    samples = jnp.concatenate([uniform, action[:, :size], action[:, size:]])
    uniform_density = jnp.full((n, size), act * np.log(0.5))
    return samples, jnp.concatenate([uniform_density, log_prob[:, :size], log_prob[:, size:]])


def released_logsumexp(state, params, batch, samples, temperature):
    """(Q(s, a), the released files' logsumexp) by hand: every critic's Q for the data action, the
    uniform and pi(s) samples at s and the pi(s') sample at s', in one logsumexp, (N, batch) and
    (batch,)."""
    size = len(batch.obs)
    q = state.critic.apply_fn(params, batch.obs, batch.action)
    at_s = state.critic.apply_fn(params, batch.obs, samples[:2]).reshape(-1, size)
    at_next = state.critic.apply_fn(params, batch.next_obs, samples[2])
    every = jnp.concatenate([q, at_s, at_next]) / temperature  # (4N, batch): critics mixed
    return q, temperature * jax.nn.logsumexp(every, axis=0)


def model_based_state(method, pendulum_model, pendulum_random, **overrides):
    """(args, initial state, data) of a model-based method on InvertedPendulum with the fixture's
    world model: the state first_update starts from, for the tests that need no update."""
    _, path = pendulum_model
    args = method.Args(
        dataset=pendulum_random,
        dynamics=str(path),
        **MODEL_BASED,
        polyak_step=TAU,
        init_entropy_coef=0.5,
        **overrides,
    )
    data = jax.device_put(method.load_dataset(pendulum_random)[0])
    return args, compiled(method.create_state, args, 4, 1, jax.random.PRNGKey(0)), data


def model_based_first_update(method, pendulum_model, pendulum_random, **overrides):
    """As first_update, on InvertedPendulum with the fixture's world model; also the batch the
    update read: [real; model] rows, the model rows sampled after the first rollout."""
    global OBS, ACT
    args, _, data = model_based_state(method, pendulum_model, pendulum_random, **overrides)
    OBS, ACT = 4, 1
    try:
        state, after, metrics, rng = first_update(method, args, data)
    finally:
        OBS, ACT = 3, 2
    k_batch, k_critic, k_actor, k_rollout, k_model = jax.random.split(rng, 5)

    def batch_read(state, data):  # the first update's [real; model] rows
        rolled, _ = method.rollout(args, state, data, k_rollout)
        real = method.sample_batch(data, 8, k_batch)
        return jax.tree.map(lambda *x: jnp.concatenate(x), real, rolled.buffer.sample(24, k_model))

    batch = compiled(batch_read, state, data)
    return args, state, after, metrics, batch, (k_critic, k_actor)


class TestMOReL:
    def test_critic_is_sac_n_on_the_pessimistic_mdps_rollouts(
        self, pendulum_model, pendulum_random
    ):
        morel = load_method("morel")
        _, state, after, metrics, batch, (k_critic, k_actor) = model_based_first_update(
            morel, pendulum_model, pendulum_random, threshold_coef=0.5
        )
        assert batch.done[8:].any()  # some model rows halted: the done mask is exercised
        target = compiled(soft_target, state, batch, k_critic)
        check_squared_error_critic(state, after, metrics, batch, target)
        check_sac_actor_and_alpha(state, after, metrics, batch, k_actor, action_dim=1)  # SAC-N's
        assert assert_first_adam_steps(state, after) == 3  # actor, critics, alpha: the released eps

    def test_disagreement_is_of_the_state_change_alone_without_the_reward_column(
        self, pendulum_model, pendulum_random
    ):
        """With the world model's --disagreement_reward False, the halting rule reads the elites'
        predicted state changes, not their rewards: rollouts whose reward column alone disagrees
        wildly are not halted. By default (the released form) the reward counts: they are."""
        morel = load_method("morel")
        args, state, data = model_based_state(morel, pendulum_model, pendulum_random)
        reward_std = state.model.out_std.at[-1].mul(1e6)
        for with_reward in (False, True):
            model = state.model.replace(disagreement_reward=with_reward)
            plain = state._replace(model=model)
            wild = state._replace(model=model.replace(out_std=reward_std))
            a, _ = morel.rollout(args, wild, data, jax.random.PRNGKey(5))
            b, _ = morel.rollout(args, plain, data, jax.random.PRNGKey(5))
            assert not b.buffer.data.done[0, : int(b.buffer.sizes[0])].all()
            same = np.array_equal(a.buffer.data.done, b.buffer.data.done)
            assert same != with_reward


class TestCOMBO:
    def test_critic_is_the_soft_target_plus_combos_conservative_term(
        self, pendulum_model, pendulum_random
    ):
        """COMBO's eq. 2: beta / N (mean over model states of T logsumexp_k (Q(s, a_k) - log
        density) / T - mean over the dataset's rows of Q(s, a)) for each of the N critics (the
        released file's mean over critics), plus SAC-N's squared error summed over critics."""
        combo = load_method("combo")
        args, state, after, metrics, batch, (k_critic, k_actor) = model_based_first_update(
            combo, pendulum_model, pendulum_random, cql_num_samples=3, cql_min_q_weight=2.0
        )
        k_next, k_cql = jax.random.split(k_critic)
        target = compiled(soft_target, state, batch, k_next)
        model = jax.tree.map(lambda x: x[8:], batch)
        samples, density = cql_samples(state, model, k_cql, 3, action_dim=1)

        def loss(params):
            lse = jax.nn.logsumexp(state.critic.apply_fn(params, model.obs, samples) - density, 1)
            q_data = state.critic.apply_fn(params, batch.obs[:8], batch.action[:8])
            penalty = 2.0 / args.num_critics * (lse.mean(1) - q_data.mean(1)).sum()
            return squared_error(state, params, batch, target) + penalty

        value, grads = compiled(jax.value_and_grad(loss), state.critic.params)
        np.testing.assert_allclose(metrics["critic_loss"], value, rtol=1e-4)
        assert_tree_close(gradient(after.critic), grads)
        check_sac_actor_and_alpha(state, after, metrics, batch, k_actor, action_dim=1)  # SAC-N's
        assert assert_first_adam_steps(state, after) == 3  # actor, critics, alpha: the released eps

    def test_released_estimator_runs_over_every_row_with_critics_mixed(
        self, pendulum_model, pendulum_random
    ):
        """--cql_estimator released (the released combo.py's estimator, here with its gradient):
        CQL's released logsumexp over every row of the [real; model] batch, beta x (its mean minus
        the mean over critics and real rows of Q(s, a))."""
        combo = load_method("combo")
        args, state, after, metrics, batch, (k_critic, _) = model_based_first_update(
            combo,
            pendulum_model,
            pendulum_random,
            cql_estimator="released",
            cql_min_q_weight=2.0,
            cql_temperature=0.5,
        )
        k_next, k_cql = jax.random.split(k_critic)
        target = compiled(soft_target, state, batch, k_next)
        samples, _ = cql_samples(state, batch, k_cql, 1, action_dim=1)

        def loss(params):
            q, lse = released_logsumexp(state, params, batch, samples, 0.5)
            penalty = 2.0 * (lse.mean() - q[:, :8].mean())
            return squared_error(state, params, batch, target) + penalty

        value, grads = compiled(jax.value_and_grad(loss), state.critic.params)
        np.testing.assert_allclose(metrics["critic_loss"], value, rtol=1e-4)
        assert_tree_close(gradient(after.critic), grads)

    def test_without_push_down_the_penalty_only_raises_q_on_real_rows(
        self, pendulum_model, pendulum_random
    ):
        """--cql_push_down False, the released file's stop-gradient on the logsumexp: the critic's
        gradient is SAC-N's squared error minus beta / N times the gradient of the dataset rows'
        mean Q, for each critic (the released file's gradient exactly)."""
        combo = load_method("combo")
        args, state, after, metrics, batch, (k_critic, _) = model_based_first_update(
            combo, pendulum_model, pendulum_random, cql_min_q_weight=2.0, cql_push_down=False
        )
        k_next, _ = jax.random.split(k_critic)
        target = compiled(soft_target, state, batch, k_next)

        def gradient_of(params):
            q_data = state.critic.apply_fn(params, batch.obs[:8], batch.action[:8])
            raise_real = -2.0 / args.num_critics * q_data.mean(1).sum()
            return squared_error(state, params, batch, target) + raise_real

        assert_tree_close(
            gradient(after.critic), compiled(jax.grad(gradient_of), state.critic.params)
        )

    def test_rollouts_are_unpenalised(self, pendulum_model, pendulum_random):
        """COMBO's model rewards are MOPO's with no penalty (eta = 0), key for key."""
        combo, mopo = load_method("combo"), load_method("mopo")
        c_args, c_state, data = model_based_state(combo, pendulum_model, pendulum_random)
        m_args, m_state, _ = model_based_state(
            mopo, pendulum_model, pendulum_random, penalty_coef=0.0
        )
        ours, _ = combo.rollout(c_args, c_state, data, jax.random.PRNGKey(5))
        theirs, _ = mopo.rollout(
            m_args, m_state._replace(actor=c_state.actor), data, jax.random.PRNGKey(5)
        )
        # to float rounding: two programs (the quick tier's XLA flags round them apart, 1e-7)
        np.testing.assert_allclose(ours.buffer.data.reward, theirs.buffer.data.reward, rtol=1e-6)


class TestDynamics:
    def test_gaussian_nll_is_the_formula(self):
        """PETS' loss per member: mean over the batch and outputs of (mu - y)^2 / var + log var,
        plus the bound penalty coef * sum(max_logvar - min_logvar)."""
        dyn = load_method("dynamics")
        member = dyn.Member(3, 2, 8, "swish")
        r = np.random.default_rng(0)
        x, y = (jnp.asarray(r.normal(size=(2, 5, d)), jnp.float32) for d in (4, 3))
        keys = jax.random.split(jax.random.PRNGKey(0), 2)
        params = jax.vmap(member.init, in_axes=(0, None))(keys, jnp.zeros((1, 4)))
        total, nll = dyn.gaussian_nll(params, member, x, y, 0.3)
        mean, logvar = jax.vmap(member.apply)(params, x)
        hand = (((mean - y) ** 2) / jnp.exp(logvar) + logvar).mean((1, 2))
        np.testing.assert_allclose(nll, hand, rtol=1e-5)
        p = params["params"]
        bounds = (p["max_logvar"] - p["min_logvar"]).sum(-1)
        np.testing.assert_allclose(total, (hand + 0.3 * bounds).sum(), rtol=1e-5)
        assert float(bounds.min()) > 0  # max above min, so a flipped bound term changes the total

    def test_shared_bounds_are_one_pair_with_the_released_gradient(self):
        """--logvar_bounds shared (the default, the released file's and PETS'): every member reads
        one (max, min) pair, and each member's copy of it is trained with 1 / members of the
        gradient of the released loss, sum over members of the likelihood terms plus coef *
        sum(max - min) of the one pair (Adam: the same step)."""
        dyn = load_method("dynamics")
        member = dyn.Member(3, 2, 8, "swish")
        r = np.random.default_rng(1)
        x, y = (jnp.asarray(r.normal(size=(2, 5, d)), jnp.float32) for d in (4, 3))
        keys = jax.random.split(jax.random.PRNGKey(0), 2)
        params = jax.vmap(member.init, in_axes=(0, None))(keys, jnp.zeros((1, 4)))
        p = params["params"]
        p["max_logvar"] = p["max_logvar"] + jnp.asarray([0.0, 0.4, -0.3])  # both copies
        grads = jax.grad(lambda q: dyn.gaussian_nll(q, member, x, y, 0.3, shared=True)[0])(params)

        def released(pair):
            high, low = (jnp.broadcast_to(b, (2, 3)) for b in pair)
            q = {"params": {**p, "max_logvar": high, "min_logvar": low}}
            mean, logvar = jax.vmap(member.apply)(q, x)
            nll = (((mean - y) ** 2) / jnp.exp(logvar) + logvar).mean((1, 2)).sum()
            return nll + 0.3 * (pair[0] - pair[1]).sum()

        want = jax.grad(released)((p["max_logvar"][0], p["min_logvar"][0]))
        for name, g in zip(("max_logvar", "min_logvar"), want):
            for copy in grads["params"][name]:
                np.testing.assert_allclose(2 * copy, g, rtol=1e-4, atol=1e-6)


class TestDT:
    def test_loss_is_the_mean_squared_error_over_valid_steps(self):
        dt = load_method("dt")
        args = dt.Args(embed_dim=16, num_layers=1, num_heads=1, context_len=4, batch_size=8)
        data = transitions(40)._replace(timestep=jnp.asarray(np.arange(40) % 7, jnp.float32))
        state = compiled(dt.create_state, args, OBS, ACT, jax.random.PRNGKey(0))
        rng = jax.random.PRNGKey(2)
        _, metrics = compiled(dt.make_train_step(args, data), state, rng)
        k_batch, k_dropout = jax.random.split(rng)

        def windows(data):
            rtg = dt.returns_to_go(data.reward, data.timestep) * args.reward_scale
            return dt.sample_windows(data, rtg, dt.episode_ends(data.timestep), 8, 4, k_batch)

        window = compiled(windows, data)
        assert not window[4].all()  # some padding: it must not count
        pred = compiled(
            lambda params, window: state.actor.apply_fn(
                params, *window, deterministic=False, rngs={"dropout": k_dropout}
            ),
            state.actor.params,
            window,
        )
        error = ((pred - window[2]) ** 2).mean(-1)
        hand = error[window[4]].mean()
        np.testing.assert_allclose(metrics["actor_loss"], hand, rtol=1e-5)

    def test_a_block_with_its_output_projections_zeroed_is_the_identity(self):
        """GPT-2's residual stream: x + attention(LN(x)), then + MLP(LN(.)); with the attention's
        output projection and the MLP's last layer zeroed, a block returns its input exactly."""
        dt = load_method("dt")
        block = dt.Block(embed_dim=16, num_heads=2, dropout=0.0)
        x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 6, 16)), jnp.float32)
        mask = jnp.tril(jnp.ones((6, 6), bool))[None, None]
        params = block.init(jax.random.PRNGKey(0), x, mask, True)
        p = jax.tree.map(lambda a: a, params)["params"]
        p["MultiHeadDotProductAttention_0"]["out"] = jax.tree.map(
            jnp.zeros_like, p["MultiHeadDotProductAttention_0"]["out"]
        )
        p["Dense_1"] = jax.tree.map(jnp.zeros_like, p["Dense_1"])
        np.testing.assert_array_equal(block.apply({"params": p}, x, mask, True), x)
        assert not np.allclose(block.apply(params, x, mask, True), x)  # not vacuous
