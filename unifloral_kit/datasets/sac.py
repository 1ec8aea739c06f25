"""Online SAC (Haarnoja et al., 2018) in JAX: the behaviour policy behind locally built datasets.

Used only by the dataset builder; method files never import it.
"""

from functools import partial
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    action_dim: int
    hidden: int = 256

    @nn.compact
    def __call__(self, obs):
        x = nn.relu(nn.Dense(self.hidden)(obs))
        x = nn.relu(nn.Dense(self.hidden)(x))
        mean = nn.Dense(self.action_dim)(x)
        log_std = jnp.clip(nn.Dense(self.action_dim)(x), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


class TwinCritic(nn.Module):
    hidden: int = 256

    @nn.compact
    def __call__(self, obs, action):
        def q(x):
            x = nn.relu(nn.Dense(self.hidden)(x))
            x = nn.relu(nn.Dense(self.hidden)(x))
            return nn.Dense(1)(x).squeeze(-1)

        x = jnp.concatenate([obs, action], -1)
        return jnp.stack([q(x), q(x)])  # two independent heads (separate params)


def sample_action(actor_apply, params, obs, rng):
    """Tanh-squashed Gaussian sample and its log-probability (SAC appendix C)."""
    mean, log_std = actor_apply(params, obs)
    std = jnp.exp(log_std)
    pre_tanh = mean + std * jax.random.normal(rng, mean.shape)
    action = jnp.tanh(pre_tanh)
    log_prob = (-0.5 * ((pre_tanh - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
    log_prob -= (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)
    return action, log_prob


class SACState(NamedTuple):
    actor: dict
    critic: dict
    target_critic: dict
    log_alpha: jnp.ndarray
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState


class SAC:
    """Holds the static parts (networks, optimisers); the state is a pure pytree."""

    def __init__(self, obs_dim, action_dim, lr=3e-4, gamma=0.99, tau=0.005):
        self.actor, self.critic = Actor(action_dim), TwinCritic()
        self.opt = optax.adam(lr)
        self.gamma, self.tau, self.target_entropy = gamma, tau, -float(action_dim)
        self.obs_dim, self.action_dim = obs_dim, action_dim

    def init(self, rng):
        k1, k2 = jax.random.split(rng)
        obs, act = jnp.zeros((1, self.obs_dim)), jnp.zeros((1, self.action_dim))
        actor = self.actor.init(k1, obs)
        critic = self.critic.init(k2, obs, act)
        log_alpha = jnp.zeros(())
        return SACState(
            actor,
            critic,
            critic,
            log_alpha,
            self.opt.init(actor),
            self.opt.init(critic),
            self.opt.init(log_alpha),
        )

    @partial(jax.jit, static_argnums=0)
    def act(self, actor_params, obs, rng):
        return sample_action(self.actor.apply, actor_params, obs, rng)[0]

    @partial(jax.jit, static_argnums=0)
    def split_and_act(self, actor_params, obs, key):
        """(the next key, a sample with its split): collection's one dispatch a step, the keys of an
        unjitted split."""
        key, k = jax.random.split(key)
        return key, sample_action(self.actor.apply, actor_params, obs, k)[0]

    @partial(jax.jit, static_argnums=0)
    def act_deterministic(self, actor_params, obs):
        return jnp.tanh(self.actor.apply(actor_params, obs)[0])

    @partial(jax.jit, static_argnums=0)
    def update(self, state: SACState, batch, rng):
        obs, action, reward, next_obs, done = batch
        k_next, k_pi = jax.random.split(rng)
        alpha = jnp.exp(state.log_alpha)

        # Soft Bellman target with the minimum of the twin target critics.
        next_action, next_logp = sample_action(self.actor.apply, state.actor, next_obs, k_next)
        next_q = self.critic.apply(state.target_critic, next_obs, next_action).min(0)
        target = reward + self.gamma * (1.0 - done) * (next_q - alpha * next_logp)

        def critic_loss(params):
            q = self.critic.apply(params, obs, action)
            return ((q - jax.lax.stop_gradient(target)) ** 2).mean()

        c_loss, c_grad = jax.value_and_grad(critic_loss)(state.critic)
        c_upd, critic_opt = self.opt.update(c_grad, state.critic_opt)
        critic = optax.apply_updates(state.critic, c_upd)

        def actor_loss(params):
            a, logp = sample_action(self.actor.apply, params, obs, k_pi)
            q = self.critic.apply(critic, obs, a).min(0)
            return (alpha * logp - q).mean(), logp

        (a_loss, logp), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
        a_upd, actor_opt = self.opt.update(a_grad, state.actor_opt)
        actor = optax.apply_updates(state.actor, a_upd)

        # Entropy temperature: raise alpha when entropy is below target, lower it when above.
        alpha_grad = -(logp + self.target_entropy).mean()
        al_upd, alpha_opt = self.opt.update(alpha_grad, state.alpha_opt)
        log_alpha = optax.apply_updates(state.log_alpha, al_upd)

        target_critic = optax.incremental_update(critic, state.target_critic, self.tau)
        new_state = SACState(
            actor, critic, target_critic, log_alpha, actor_opt, critic_opt, alpha_opt
        )
        return new_state, {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": alpha}


class ReplayBuffer:
    """Flat numpy buffer kept in insertion order, so a prefix is the data seen up to a step."""

    def __init__(self, obs_dim, action_dim, capacity):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.truncated = np.zeros(capacity, bool)
        self.size = 0

    def add(self, obs, action, reward, next_obs, terminated, truncated):
        i = self.size
        self.obs[i], self.action[i], self.reward[i] = obs, action, reward
        self.next_obs[i], self.terminated[i], self.truncated[i] = next_obs, terminated, truncated
        self.size += 1

    def sample(self, rng: np.random.Generator, batch_size):
        idx = rng.integers(0, self.size, batch_size)
        return (
            self.obs[idx],
            self.action[idx],
            self.reward[idx],
            self.next_obs[idx],
            self.terminated[idx],
        )
