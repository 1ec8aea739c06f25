"""Decision Transformer (Chen et al., 2021): a causal transformer over (return-to-go, state,
action) tokens, trained to predict each action from the tokens before it; at evaluation it is
conditioned on a target return."""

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
    seed: int = 0  # seeds initialisation, batch sampling, dropout and evaluation resets
    dataset: str = "unifloral-local/hopper/medium-v0"  # Minari id, D4RL-style name or local build
    transitions: Literal["episode"] = "episode"  # whole episodes (DT has no released file)
    num_updates: int = 100_000  # gradient updates in total (a multiple of eval_interval)
    eval_interval: int = 2500  # updates between evaluations (one compiled lax.scan each)
    eval_episodes: int = 10  # episodes per intermediate evaluation
    eval_workers: int = 20  # parallel evaluation environments, each with its own context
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
    lr: float = 1e-4  # AdamW learning rate after the warm-up
    batch_size: int = 64  # sub-trajectories of context_len steps per update
    weight_decay: float = 1e-4  # AdamW weight decay
    warmup_updates: int = 10_000  # linear learning-rate warm-up from lr / warmup_updates
    clip_grad_norm: float = 0.25  # global gradient-norm clip
    # --- DT ---
    context_len: int = 20  # K: steps of (return-to-go, state, action) the transformer attends over
    embed_dim: int = 128  # token width
    num_layers: int = 3  # transformer blocks
    num_heads: int = 1  # attention heads per block
    dropout: float = 0.1  # dropout on embeddings, attention and MLP outputs
    max_timestep: int = 1000  # entries of the timestep embedding; later steps share the last one
    reward_scale: float = 0.001  # returns-to-go are multiplied by this (the DT paper's locomotion)
    # evaluation target (unscaled); default: the DT paper's (Hopper 3600, HalfCheetah 6000,
    # Walker2d 5000), else the dataset's best episode return
    target_return: float | None = None
    target_multiple: float | None = None  # instead: this multiple of the dataset's best return


# By exact environment name: the targets of the DT paper's D4RL table (its appendix A). The original
# code evaluates two targets per environment (Hopper 3600 and 1800, HalfCheetah 12000 and 6000,
# Walker2d 5000 and 2500; CORL the same): pass the other as --target_return.
DT_TARGET_RETURNS = {"Hopper": 3600.0, "HalfCheetah": 6000.0, "Walker2d": 5000.0}
INIT = nn.initializers.normal(0.02)  # GPT-2's (and CORL's) for every linear and embedding weight


class Block(nn.Module):
    """GPT-2 block: pre-LayerNorm masked self-attention and a GELU MLP, each added to the residual
    stream. With last_only, only the last token's output is computed (its query attends to every
    token's key and value)."""

    embed_dim: int
    num_heads: int
    dropout: float

    @nn.compact
    def __call__(self, x, mask, deterministic: bool, last_only: bool = False):
        h = nn.LayerNorm()(x)
        if last_only:
            x, mask = x[:, -1:], mask[..., -1:, :]
        attention = nn.MultiHeadDotProductAttention(  # one dropout mask per sequence, as GPT-2's
            self.num_heads, dropout_rate=self.dropout, broadcast_dropout=False, kernel_init=INIT
        )
        queries = h[:, -x.shape[1] :]  # the tokens computed
        h = attention(queries, h, mask=mask, deterministic=deterministic)
        x = x + nn.Dropout(self.dropout)(h, deterministic)
        h = nn.Dense(4 * self.embed_dim, kernel_init=INIT)(nn.LayerNorm()(x))
        h = nn.Dense(self.embed_dim, kernel_init=INIT)(nn.gelu(h))
        return x + nn.Dropout(self.dropout)(h, deterministic)


class DecisionTransformer(nn.Module):
    action_dim: int
    embed_dim: int
    num_layers: int
    num_heads: int
    dropout: float
    max_timestep: int

    @nn.compact
    def __call__(self, rtg, obs, action, timestep, valid, deterministic=True, newest_only=False):
        """(batch, K) returns-to-go, (batch, K, obs_dim) states, (batch, K, |A|) actions, (batch, K)
        timesteps and valid-step flags -> (batch, K, |A|) actions in [-1, 1], each predicted from
        its step's state token. newest_only: (batch, |A|), the last step's action only, the same
        numbers with less work: its own action token (which nothing before it attends to) is left
        out, and the last block computes the state token alone."""
        batch, k = rtg.shape
        timestep = jnp.clip(timestep, 0, self.max_timestep - 1)
        time = nn.Embed(self.max_timestep, self.embed_dim, embedding_init=INIT)(timestep)
        inputs = (rtg[..., None], obs, action)  # R, s, a
        tokens = jnp.stack([nn.Dense(self.embed_dim, kernel_init=INIT)(x) for x in inputs], axis=2)
        tokens = (tokens + time[:, :, None]).reshape(batch, 3 * k, self.embed_dim)
        n = 3 * k - 1 if newest_only else 3 * k
        x = nn.Dropout(self.dropout)(nn.LayerNorm()(tokens[:, :n]), deterministic)
        # Causal over the interleaved sequence; padding (steps before the episode began) is never
        # attended to.
        mask = (
            jnp.tril(jnp.ones((n, n), bool))[None, None]
            & jnp.repeat(valid, 3, 1)[:, None, None, :n]
        )
        for i in range(self.num_layers):
            x = Block(self.embed_dim, self.num_heads, self.dropout)(
                x, mask, deterministic, newest_only and i == self.num_layers - 1
            )
        if newest_only:
            return jnp.tanh(nn.Dense(self.action_dim, kernel_init=INIT)(nn.LayerNorm()(x[:, -1])))
        states = nn.LayerNorm()(x).reshape(batch, k, 3, self.embed_dim)[:, :, 1]
        return jnp.tanh(nn.Dense(self.action_dim, kernel_init=INIT)(states))


class State(NamedTuple):
    actor: TrainState


def make_model(args, action_dim: int) -> DecisionTransformer:
    return DecisionTransformer(
        action_dim, args.embed_dim, args.num_layers, args.num_heads, args.dropout, args.max_timestep
    )


def create_state(args, obs_dim: int, action_dim: int, rng) -> State:
    k, model = args.context_len, make_model(args, action_dim)
    context = (jnp.zeros((1, k)), jnp.zeros((1, k, obs_dim)), jnp.zeros((1, k, action_dim)))
    params = model.init(rng, *context, jnp.zeros((1, k), jnp.int32), jnp.ones((1, k), bool))

    def warmup(step):  # linear from lr / warmup_updates to lr
        return args.lr * jnp.minimum(1.0, (step + 1) / args.warmup_updates)

    adamw = optax.adamw(warmup, weight_decay=args.weight_decay)
    tx = optax.chain(optax.clip_by_global_norm(args.clip_grad_norm), adamw)
    return State(TrainState.create(apply_fn=model.apply, params=params, tx=tx))


def returns_to_go(reward, timestep):
    """sum_{i >= t} r_i within each episode (transitions are stored episode after episode; timestep
    0 starts one): a segmented cumulative sum from the end, restarting at every episode's last
    step."""
    last = jnp.append(timestep[1:] == 0, True)

    def segment_sum(a, b):
        return jnp.where(b[1], b[0], a[0] + b[0]), a[1] | b[1]

    return jax.lax.associative_scan(segment_sum, (reward[::-1], last[::-1]))[0][::-1]


def episode_ends(timestep):
    """The index of each transition's episode's last step (transitions are stored episode after
    episode)."""
    last = jnp.append(timestep[1:] == 0, True)
    return jax.lax.cummin(jnp.where(last, jnp.arange(len(timestep)), len(timestep)), reverse=True)


class Context(NamedTuple):
    """K steps per row, oldest first: a training window, or an evaluation worker's last K steps;
    `valid` is False for steps from before the row's episode."""

    rtg: np.ndarray  # (rows, K), scaled
    obs: np.ndarray  # (rows, K, obs_dim), normalised
    action: np.ndarray  # (rows, K, |A|) in [-1, 1]; in evaluation the newest is filled once taken
    timestep: np.ndarray  # (rows, K)
    valid: np.ndarray  # (rows, K)


def sample_windows(data: Transitions, rtg, ends, batch_size: int, context_len: int, rng):
    """Sub-trajectories of up to K steps from a uniformly drawn transition on, cut at its episode's
    end (the DT code's and CORL's sampling: every step of an episode but its first K-1 is in K
    windows' losses), aligned to end at the window's last position. Positions before the start are
    padding: zeroed and flagged invalid, so no context crosses an episode boundary."""
    start = jax.random.randint(rng, (batch_size,), 0, data.obs.shape[0])
    end = jnp.minimum(start + context_len - 1, ends[start])
    idx = end[:, None] + jnp.arange(1 - context_len, 1)
    valid = idx >= start[:, None]

    def take(x):
        return jnp.where(
            valid.reshape(*valid.shape, *[1] * (x.ndim - 1)), x[jnp.where(valid, idx, 0)], 0
        )

    timestep = take(data.timestep).astype(jnp.int32)
    return Context(take(rtg), take(data.obs), take(data.action), timestep, valid)


def make_train_step(args, data):
    rtg = returns_to_go(data.reward, data.timestep) * args.reward_scale  # once per compiled chunk
    ends = episode_ends(data.timestep)

    def train_step(state: State, rng):
        rng_batch, rng_dropout = jax.random.split(rng)
        window = sample_windows(data, rtg, ends, args.batch_size, args.context_len, rng_batch)

        def action_loss(params):  # mean squared error over the valid steps
            dropout = {"dropout": rng_dropout}
            pred = state.actor.apply_fn(params, *window, deterministic=False, rngs=dropout)
            error = ((pred - window.action) ** 2).mean(-1)
            return (error * window.valid).sum() / window.valid.sum()

        loss, grads = jax.value_and_grad(action_loss)(state.actor.params)
        return State(state.actor.apply_gradients(grads=grads)), {"actor_loss": loss}

    return train_step


class ContextPolicy(NamedTuple):
    """DT's policy for evaluation: the compiled forward pass (the current step's action) and how to
    condition it."""

    # jitted (params, rtg, obs, action, timestep, valid) -> (workers, |A|): the newest step's action
    predict: object
    context_len: int
    reward_scale: float
    target_return: float | None
    target_multiple: float | None


def make_act(args, action_dim: int) -> ContextPolicy:
    model = make_model(args, action_dim)
    predict = jax.jit(lambda params, *context: model.apply(params, *context, newest_only=True))
    targets = (args.target_return, args.target_multiple)
    return ContextPolicy(predict, args.context_len, args.reward_scale, *targets)


def push_step(ctx: Context, obs, rtg, new_episode) -> Context:
    """Shift every worker's context one step and append (rtg, obs); a worker starting a new episode
    forgets its old one."""

    def shift(x, new):
        return np.concatenate([x[:, 1:], new[:, None].astype(x.dtype)], axis=1)

    timestep = np.where(new_episode, 0, ctx.timestep[:, -1] + 1)
    return Context(
        shift(ctx.rtg, rtg),
        shift(ctx.obs, obs),
        shift(ctx.action, np.zeros_like(ctx.action[:, 0])),
        shift(ctx.timestep, timestep),
        shift(ctx.valid & ~new_episode[:, None], np.ones(len(obs), bool)),
    )


ANNOUNCED_TARGETS = set()


def target_return(policy: ContextPolicy, info) -> float:
    """The unscaled return the evaluation conditions on (said once per run)."""
    best = float(np.max(info.episode_returns))
    if policy.target_return is not None:
        target, why = policy.target_return, "--target_return"
    elif policy.target_multiple is not None:
        why = f"{policy.target_multiple} x the dataset's best episode return {best:.1f}"
        target = policy.target_multiple * best
    elif info.env_spec.name in DT_TARGET_RETURNS:
        target = DT_TARGET_RETURNS[info.env_spec.name]
        why = f"the DT paper's for {info.env_spec.name}"
    else:
        target, why = best, "the dataset's best episode return"
    if (target, why) not in ANNOUNCED_TARGETS:
        ANNOUNCED_TARGETS.add((target, why))
        print(f"[{ALGORITHM}] evaluation conditions on a target return of {target:.1f} ({why})")
    return target


def evaluate(
    act: ContextPolicy, policy: dict, info, num_episodes: int, num_workers: int, seed: int
):
    """The shared evaluation's protocol (info.episodes: exactly `num_episodes` episodes in fixed
    per-worker quotas, seeded resets, only the workers that owe one stepped), with a context per
    worker: its return-to-go starts at the target and falls by each reward received, and a worker
    whose episode ends starts a fresh context with the next one."""
    episodes = info.episodes(num_episodes, num_workers, seed)
    n, target = len(episodes.obs), target_return(act, info) * act.reward_scale
    obs_mean, obs_std = policy["obs_mean"], policy["obs_std"]
    k, action_dim = act.context_len, len(info.action_low)
    ctx = Context(
        np.zeros((n, k), np.float32),
        np.zeros((n, k, len(obs_mean)), np.float32),
        np.zeros((n, k, action_dim), np.float32),
        np.zeros((n, k), np.int32),
        np.zeros((n, k), bool),
    )
    obs = ((episodes.obs - obs_mean) / obs_std).astype(np.float32)
    ctx = push_step(ctx, obs, np.full(n, target, np.float32), np.ones(n, bool))
    while not episodes.done:
        action = np.asarray(act.predict(policy["actor"], *ctx))
        ctx.action[:, -1] = action
        obs, reward, ended = episodes.step(action)
        obs = ((obs - obs_mean) / obs_std).astype(np.float32)
        rtg = np.where(ended, target, ctx.rtg[:, -1] - reward * act.reward_scale)
        ctx = push_step(ctx, obs, rtg, ended)
    return episodes.close()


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
