"""IQL (Kostrikov et al., 2021): expectile value regression, in-sample Q-learning, an
advantage-weighted actor."""

# === shared: imports ===
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from flax.training.train_state import TrainState

from unifloral_kit.data import Transitions, load_dataset
from unifloral_kit.records import write_record
# === end shared: imports ===


@dataclass
class Args:
    # --- Experiment ---
    seed: int = 0  # seeds initialisation, batch sampling and evaluation (resets and action noise)
    dataset: str = "unifloral-local/hopper/medium-v0"  # Minari id, D4RL-style name or local build
    transitions: Literal["episode", "released"] = "episode"  # released: D4RL's qlearning rows
    num_updates: int = 1_000_000  # gradient updates in total (a multiple of eval_interval)
    eval_interval: int = 2500  # updates between evaluations (one compiled lax.scan each)
    eval_episodes: int = 10  # episodes per intermediate evaluation
    eval_workers: int = 20  # parallel evaluation environments
    eval_final_episodes: int = 1000  # episodes of the final policy saved in the result record
    on_divergence: Literal["released", "stop"] = "released"  # stop: keep the last chunk's policy
    results_dir: str = "results"  # directory for result records (one file per run)
    group: str | None = None  # sweep group in the record (the bandit compares a group); wandb's too
    normalize_obs: bool = True  # standardise observations with dataset mean and std
    # --- Logging ---
    wandb: bool = False  # log to Weights & Biases
    wandb_project: str = "unifloral"  # wandb project
    wandb_entity: str | None = None  # wandb entity (user or team)
    wandb_mode: Literal["online", "offline", "disabled"] = "online"  # offline, disabled: no network
    # --- Optimisation ---
    lr: float = 3e-4  # Adam learning rate, cosine-decayed to 0 (actor, critics and value)
    batch_size: int = 256  # transitions per update
    gamma: float = 0.99  # discount factor
    polyak_step: float = 0.005  # target network update rate (tau)
    # --- IQL ---
    hidden_dims: tuple[int, ...] = (256, 256)  # actor, critic and value hidden layer widths
    expectile: float = 0.7  # tau in eq. 5: the value's expectile of Q
    beta: float = 3.0  # AWR inverse temperature in eq. 7
    exp_adv_clip: float = 100.0  # upper clip of exp(beta * advantage)


class Actor(nn.Module):
    action_dim: int
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h)(x))
        # state-independent
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        return jnp.tanh(nn.Dense(self.action_dim)(x)), jnp.clip(log_std, -20.0, 2.0)


class Critic(nn.Module):
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(1)(x).squeeze(-1)


class Value(nn.Module):
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(1)(x).squeeze(-1)


class Ensemble(nn.Module):
    """`num` independent critics evaluated in one vmapped call: output (num, batch)."""

    hidden_dims: tuple[int, ...]
    num: int = 2

    @nn.compact
    def __call__(self, obs, action):
        vmapped = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num,
        )
        return vmapped(self.hidden_dims)(obs, action)


class State(NamedTuple):
    actor: TrainState
    critic: TrainState
    critic_target: dict
    value: TrainState


def create_state(args, obs_dim: int, action_dim: int, rng) -> State:
    actor, critic = Actor(action_dim, args.hidden_dims), Ensemble(args.hidden_dims)
    value = Value(args.hidden_dims)
    rng_actor, rng_critic, rng_value = jax.random.split(rng, 3)
    actor_params = actor.init(rng_actor, jnp.zeros((1, obs_dim)))
    critic_params = critic.init(rng_critic, jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim)))
    value_params = value.init(rng_value, jnp.zeros((1, obs_dim)))
    adam = optax.adam(optax.cosine_decay_schedule(args.lr, args.num_updates), eps=1e-5)
    return State(
        TrainState.create(apply_fn=actor.apply, params=actor_params, tx=adam),
        TrainState.create(apply_fn=critic.apply, params=critic_params, tx=adam),
        critic_params,
        TrainState.create(apply_fn=value.apply, params=value_params, tx=adam),
    )


def expectile_loss(diff, expectile):
    """Eq. 5: |tau - 1(u < 0)| u^2 with u = Q - V."""
    return jnp.abs(expectile - (diff < 0)) * diff**2


def awr_weights(advantage, beta, clip):
    """Eq. 7: exp(beta * (Q - V)), clipped above for stability."""
    return jnp.minimum(jnp.exp(beta * advantage), clip)


def sample_batch(data: Transitions, batch_size: int, rng) -> Transitions:
    idx = jax.random.randint(rng, (batch_size,), 0, data.obs.shape[0])
    return jax.tree.map(lambda x: x[idx], data)


def make_train_step(args, data):
    def update_value(state: State, batch: Transitions):
        q = state.critic.apply_fn(state.critic_target, batch.obs, batch.action).min(0)

        def value_loss(params):
            advantage = q - state.value.apply_fn(params, batch.obs)
            return expectile_loss(advantage, args.expectile).mean(), advantage

        (loss, advantage), grads = jax.value_and_grad(value_loss, has_aux=True)(state.value.params)
        return state._replace(value=state.value.apply_gradients(grads=grads)), loss, advantage

    def update_critic(state: State, batch: Transitions, target):
        def critic_loss(params):
            q = state.critic.apply_fn(params, batch.obs, batch.action)
            return ((q - target) ** 2).mean(1).sum()

        loss, grads = jax.value_and_grad(critic_loss)(state.critic.params)
        return state._replace(critic=state.critic.apply_gradients(grads=grads)), loss

    def update_actor(state: State, batch: Transitions, advantage):
        weights = awr_weights(advantage, args.beta, args.exp_adv_clip)

        def actor_loss(params):
            mean, log_std = state.actor.apply_fn(params, batch.obs)
            z = (batch.action - mean) / jnp.exp(log_std)
            log_prob = (-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
            return -(weights * log_prob).mean()

        loss, grads = jax.value_and_grad(actor_loss)(state.actor.params)
        return state._replace(actor=state.actor.apply_gradients(grads=grads)), loss

    def train_step(state: State, rng):
        rng_batch, _ = jax.random.split(rng)  # every method's first key samples its batch
        batch = sample_batch(data, args.batch_size, rng_batch)
        # The value, critic and actor steps all read the networks from before this update (eq. 5's
        # Q from the target critic, eq. 6's V(s') and eq. 7's advantage); the target critic is
        # Polyak-averaged last. Eq. 6: an in-sample target through V(s'), never querying
        # out-of-distribution actions.
        next_v = state.value.apply_fn(state.value.params, batch.next_obs)
        target = batch.reward + args.gamma * (1 - batch.done) * next_v
        state, value_loss, advantage = update_value(state, batch)
        state, critic_loss = update_critic(state, batch, target)
        state, actor_loss = update_actor(state, batch, advantage)
        critic_target = optax.incremental_update(
            state.critic.params, state.critic_target, args.polyak_step
        )
        state = state._replace(critic_target=critic_target)
        return state, {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "value_loss": value_loss,
        }

    return train_step


def make_act(args, action_dim: int):
    """Evaluation action in [-1, 1]: the policy mean (deterministic, as the paper evaluates IQL;
    the key is unused)."""
    actor = Actor(action_dim, args.hidden_dims)
    return jax.jit(lambda params, obs, rng: actor.apply(params, obs)[0])


# === shared: evaluation ===
def evaluate(act, policy: dict, info, num_episodes: int, num_workers: int, seed: int):
    """Exactly `num_episodes` episodes in fixed per-worker quotas, only the workers that owe one
    stepped (info.episodes); the seed fixes the resets and act(params, obs, key)'s keys."""
    episodes = info.episodes(num_episodes, num_workers, seed)
    rng = jax.random.PRNGKey(seed)
    while not episodes.done:
        if episodes.t % 1024 == 0:  # keys for 1024 steps in one call, not one dispatch a step
            keys = np.asarray(jax.random.split(jax.random.fold_in(rng, episodes.t), 1024))
        obs = (episodes.obs - policy["obs_mean"]) / policy["obs_std"]
        # every worker's action, from the same keys whichever workers are stepped
        episodes.step(act(policy["actor"], obs, keys[episodes.t % 1024]))
    return episodes.close()


# === end shared: evaluation ===


# === shared: training loop ===
ALGORITHM = Path(__file__).stem


def normalise(data, normalize_obs: bool):
    """Observations standardised with the dataset's mean and std (or left as they are)."""
    mean = data.obs.mean(0) if normalize_obs else np.zeros(data.obs.shape[1], np.float32)
    std = data.obs.std(0) + 1e-3 if normalize_obs else np.ones(data.obs.shape[1], np.float32)
    data = data._replace(obs=(data.obs - mean) / std, next_obs=(data.next_obs - mean) / std)
    return jax.device_put(data), mean, std


def evaluation_seed(seed: int, chunk: int = 0) -> int:
    """The seed of a run's evaluation after `chunk` chunks (0: its final evaluation)."""
    return seed * 100_003 + chunk


def first_nonfinite(metrics, networks_finite) -> int | None:
    """The chunk's first update whose losses are not finite (its last if the networks are not)."""
    finite = np.all([np.isfinite(v) for k, v in metrics.items() if k.endswith("_loss")], 0)
    finite[-1] &= networks_finite  # the networks are read once, at the chunk's end
    return None if finite.all() else int(np.argmin(finite))


def history_entry(updates: int, returns, info, metrics) -> dict:
    """One evaluation in the record's history: mean return and score, the chunk's mean metrics."""
    entry = {"updates": updates, "eval/return": float(returns.mean())}
    if info.score(returns) is not None:
        entry["eval/score"] = float(info.score(returns).mean())
    return {**entry, **{k: float(np.nanmean(v)) for k, v in metrics.items()}}


def main(args):
    """Train, evaluating every eval_interval updates; write the final policy's record (returned)."""
    counts = (args.eval_interval, args.eval_episodes, args.eval_workers, args.eval_final_episodes)
    if min(args.num_updates, *counts) <= 0 or args.num_updates % args.eval_interval:
        raise SystemExit(
            "error: --num_updates must be a positive multiple of --eval_interval, and "
            "--eval_episodes, --eval_workers and --eval_final_episodes positive"
        )
    data, info = load_dataset(args.dataset, args.transitions)
    data, obs_mean, obs_std = normalise(data, args.normalize_obs)
    print(f"[{ALGORITHM}] {info.dataset_id}: {len(data.obs)} transitions, env {info.env_spec.id}")
    rng_init, rng_train = jax.random.split(jax.random.PRNGKey(args.seed))
    state = create_state(args, data.obs.shape[1], data.action.shape[1], rng_init)
    act = make_act(args, data.action.shape[1])

    @jax.jit
    def train_chunk(state, data, rng):  # eval_interval updates in one compiled scan
        rngs = jax.random.split(rng, args.eval_interval)
        state, metrics = jax.lax.scan(make_train_step(args, data), state, rngs)
        trained = [x for k, x in state._asdict().items() if k not in ("hyper", "model", "buffer")]
        finite = [jnp.isfinite(x).all() for x in jax.tree.leaves(trained)]
        return state, metrics, jnp.all(jnp.stack(finite))  # not a constant, not a rollout buffer

    if args.wandb:
        import wandb

        kwargs = dict(project=args.wandb_project, entity=args.wandb_entity, job_type=ALGORITHM)
        wandb.init(group=args.group, mode=args.wandb_mode, config=asdict(args), **kwargs)
    history, diverged, start, trained = [], None, time.time(), 0.0
    policy = {"actor": state.actor.params, "obs_mean": obs_mean, "obs_std": obs_std}
    for chunk in range(1, args.num_updates // args.eval_interval + 1):
        t0, rng = time.time(), jax.random.fold_in(rng_train, chunk)
        state, metrics, finite = jax.block_until_ready(train_chunk(state, data, rng))
        trained += time.time() - t0
        bad = first_nonfinite(metrics, finite) if diverged is None else None
        if bad is not None:  # the record says where it first broke
            diverged = (chunk - 1) * args.eval_interval + bad + 1
            print(f"[{ALGORITHM}] update {diverged} diverged; --on_divergence {args.on_divergence}")
        if diverged is not None and args.on_divergence == "stop":  # the previous chunk's policy
            break
        updates = chunk * args.eval_interval
        policy["actor"] = state.actor.params
        seed = evaluation_seed(args.seed, chunk)
        returns = evaluate(act, policy, info, args.eval_episodes, args.eval_workers, seed)
        history.append(history_entry(updates, returns, info, metrics))
        score = history[-1].get("eval/score", float("nan"))
        rate, eta = updates / trained, (time.time() - start) * (args.num_updates / updates - 1) / 60
        progress = f"{updates}/{args.num_updates} updates, {rate:.0f}/s, ETA {eta:.1f} min"
        print(f"[{ALGORITHM}] {progress} | score {score:.1f} | return {returns.mean():.1f}")
        if args.wandb:
            wandb.log(history[-1], step=updates)
    seed = evaluation_seed(args.seed)
    returns = evaluate(act, policy, info, args.eval_final_episodes, args.eval_workers, seed)
    elapsed = time.time() - start
    path = write_record(__file__, args, info, returns, policy, history, diverged, elapsed)
    score = "unnormalised" if info.score(returns) is None else f"{info.score(returns).mean():.1f}"
    print(f"[{ALGORITHM}] final: score {score}, return {returns.mean():.1f}; record: {path}")
    if args.wandb:
        wandb.finish()
    return path


if __name__ == "__main__":
    main(tyro.cli(Args, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
# === end shared: training loop ===
