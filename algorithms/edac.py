"""EDAC (An et al., 2021): SAC-N plus a term that diversifies the critics' action-gradients."""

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
    num_updates: int = 3_000_000  # gradient updates in total (a multiple of eval_interval)
    eval_interval: int = 2500  # updates between evaluations (one compiled lax.scan each)
    eval_episodes: int = 10  # episodes per intermediate evaluation
    eval_workers: int = 20  # parallel evaluation environments
    eval_final_episodes: int = 1000  # episodes of the final policy saved in the result record
    on_divergence: Literal["released", "stop"] = "released"  # stop: keep the last chunk's policy
    results_dir: str = "results"  # directory for result records (one file per run)
    group: str | None = None  # sweep group in the record (the bandit compares a group); wandb's too
    normalize_obs: bool = False  # standardise observations with dataset mean and std
    # --- Logging ---
    wandb: bool = False  # log to Weights & Biases
    wandb_project: str = "unifloral"  # wandb project
    wandb_entity: str | None = None  # wandb entity (user or team)
    wandb_mode: Literal["online", "offline", "disabled"] = "online"  # offline, disabled: no network
    # --- Optimisation ---
    lr: float = 3e-4  # Adam learning rate
    batch_size: int = 256  # transitions per update
    gamma: float = 0.99  # discount factor
    polyak_step: float = 0.005  # target network update rate (tau)
    # --- SAC-N ---
    hidden_dims: tuple[int, ...] = (256, 256, 256)  # actor and critic hidden layer widths
    num_critics: int = 10  # N: critics in the ensemble
    init_entropy_coef: float = 1.0  # initial alpha (learned, target entropy -|A|)
    deterministic_eval: bool = False  # evaluate tanh(mean), not a sample (the paper samples)
    # --- EDAC ---
    eta: float = 1.0  # weight of the ensemble-diversity term


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def uniform(scale: float):
    """U(-scale, scale): the output-layer initialisation of the released code and CORL."""
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(
        key, shape, dtype, -scale, scale
    )


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: returns the pre-tanh mean and log-std."""

    action_dim: int
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h, bias_init=nn.initializers.constant(0.1))(x))
        log_std = nn.Dense(self.action_dim, kernel_init=uniform(1e-3), bias_init=uniform(1e-3))(x)
        mean = nn.Dense(self.action_dim, kernel_init=uniform(1e-3), bias_init=uniform(1e-3))(x)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def sample_action(apply_fn, params, obs, rng, num: int | None = None):
    """Reparameterised tanh-Gaussian sample and its log-probability (SAC, appendix C); `num`
    draws per state if given."""
    mean, log_std = apply_fn(params, obs)
    noise = jax.random.normal(rng, mean.shape if num is None else (num, *mean.shape))
    pre_tanh = mean + jnp.exp(log_std) * noise
    z = (pre_tanh - mean) / jnp.exp(log_std)
    log_prob = (-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
    # tanh change of variables: log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))
    log_prob -= (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)
    return jnp.tanh(pre_tanh), log_prob


class EntropyCoef(nn.Module):
    init_value: float

    @nn.compact
    def __call__(self):
        return jnp.exp(self.param("log_alpha", lambda _: jnp.log(jnp.asarray(self.init_value))))


class Critic(nn.Module):
    """Q(s, a); several actions per state (leading axes of `action`) are scored in one call."""

    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs, action):
        obs = jnp.broadcast_to(obs, (*action.shape[:-1], obs.shape[-1]))
        x = jnp.concatenate([obs, action], -1)
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h, bias_init=nn.initializers.constant(0.1))(x))
        return nn.Dense(1, kernel_init=uniform(3e-3), bias_init=uniform(3e-3))(x).squeeze(-1)


class Ensemble(nn.Module):
    """`num` independent critics evaluated in one vmapped call: output (num, batch)."""

    hidden_dims: tuple[int, ...]
    num: int  # critics: every construction names the count

    @nn.compact
    def __call__(self, obs, action):
        vmapped = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(None, 0 if action.ndim == 3 else None),
            out_axes=0,
            axis_size=self.num,
        )
        return vmapped(self.hidden_dims)(obs, action)


class State(NamedTuple):
    actor: TrainState
    critic: TrainState
    critic_target: dict
    alpha: TrainState


def create_state(args, obs_dim: int, action_dim: int, rng) -> State:
    actor = Actor(action_dim, args.hidden_dims)
    critic = Ensemble(args.hidden_dims, args.num_critics)
    alpha = EntropyCoef(args.init_entropy_coef)
    rng_actor, rng_critic = jax.random.split(rng)
    actor_params = actor.init(rng_actor, jnp.zeros((1, obs_dim)))
    critic_params = critic.init(rng_critic, jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim)))
    adam = optax.adam(args.lr, eps=1e-5)
    return State(
        TrainState.create(apply_fn=actor.apply, params=actor_params, tx=adam),
        TrainState.create(apply_fn=critic.apply, params=critic_params, tx=adam),
        critic_params,
        TrainState.create(apply_fn=alpha.apply, params=alpha.init(rng), tx=adam),
    )


def action_gradients(apply_fn, params, obs, action):
    """Q_i(s, a), (N, batch), and dQ_i/da, (N, batch, |A|), in one forward and one backward pass
    (critic i reads its own copy a_i of the actions)."""
    actions = jnp.broadcast_to(action, (len(jax.tree.leaves(params)[0]), *action.shape))
    q, pullback = jax.vjp(lambda a: apply_fn(params, obs, a), actions)
    return q, pullback(jnp.ones_like(q))[0]


def ensemble_diversity(grads):
    """EDAC eq. 4 on grads (N, ..., |A|): sum_{i != j} <g_i, g_j> / (N - 1), g unit, batch mean."""
    g = grads / (jnp.linalg.norm(grads, axis=-1, keepdims=True) + 1e-6)
    sum_all = (g.sum(0) ** 2).sum(-1)  # sum_ij <g_i, g_j> = |sum_i g_i|^2
    return ((sum_all - (g**2).sum((0, -1))) / (g.shape[0] - 1)).mean()


def sample_batch(data: Transitions, batch_size: int, rng) -> Transitions:
    idx = jax.random.randint(rng, (batch_size,), 0, data.obs.shape[0])
    return jax.tree.map(lambda x: x[idx], data)


def make_train_step(args, data):
    target_entropy = -data.action.shape[1]

    def update_critic(state: State, batch: Transitions, rng):
        # Soft Bellman target with the minimum over the N target critics (SAC-N, eq. 3).
        actor = state.actor
        next_action, next_log_prob = sample_action(
            actor.apply_fn, actor.params, batch.next_obs, rng
        )
        next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)
        next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob
        target = batch.reward + args.gamma * (1 - batch.done) * next_q

        def critic_loss(params):
            q, grads = action_gradients(state.critic.apply_fn, params, batch.obs, batch.action)
            return ((q - target) ** 2).mean(1).sum() + args.eta * ensemble_diversity(grads)

        loss, grads = jax.value_and_grad(critic_loss)(state.critic.params)
        critic = state.critic.apply_gradients(grads=grads)
        target_params = optax.incremental_update(
            critic.params, state.critic_target, args.polyak_step
        )
        return state._replace(critic=critic, critic_target=target_params), loss

    def update_actor(state: State, batch: Transitions, rng):
        alpha = state.alpha.apply_fn(state.alpha.params)

        def actor_loss(params):
            action, log_prob = sample_action(state.actor.apply_fn, params, batch.obs, rng)
            q = state.critic.apply_fn(state.critic.params, batch.obs, action).min(0)
            return (alpha * log_prob - q).mean(), log_prob.mean()

        (loss, log_prob), grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor.params)
        return state._replace(actor=state.actor.apply_gradients(grads=grads)), loss, log_prob

    def update_alpha(state: State, log_prob):
        # Raise alpha when the entropy (-log_prob) is below target, lower it when above.
        def alpha_loss(params):
            return -jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)

        grads = jax.grad(alpha_loss)(state.alpha.params)
        return state._replace(alpha=state.alpha.apply_gradients(grads=grads))

    def train_step(state: State, rng):
        rng_batch, rng_critic, rng_actor = jax.random.split(rng, 3)
        batch = sample_batch(data, args.batch_size, rng_batch)
        state, critic_loss = update_critic(state, batch, rng_critic)
        state, actor_loss, log_prob = update_actor(state, batch, rng_actor)
        state = update_alpha(state, jax.lax.stop_gradient(log_prob))
        alpha = state.alpha.apply_fn(state.alpha.params)
        metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha": alpha}
        return state, {**metrics, "entropy": -log_prob}

    return train_step


def make_act(args, action_dim: int):
    """Evaluation action in [-1, 1]: a policy sample drawn with the key, or tanh(mean) with
    --deterministic_eval True."""
    actor = Actor(action_dim, args.hidden_dims)
    if args.deterministic_eval:
        return jax.jit(lambda params, obs, rng: jnp.tanh(actor.apply(params, obs)[0]))
    return jax.jit(lambda params, obs, rng: sample_action(actor.apply, params, obs, rng)[0])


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
