"""Unifloral (Jackson et al., 2025): one algorithm whose switches are the components of the prior
methods. The defaults are the released unified file's (ReBRAC with actor LayerNorm, observations
standardised); configs/unifloral/{bc,td3_bc,iql,rebrac,sac_n,edac}.yaml are those methods (the
same losses, gradients and parameters as their files: tests/test_unifloral.py), and td3_awr.yaml
and mobrac.yaml the paper's two new ones.
"""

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

from dynamics import RolloutBuffer, WorldModel, load_for  # the world model, beside this file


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
    lr: float = 1e-3  # Adam learning rate of the critics, the value network and the entropy coef
    actor_lr: float = 1e-3  # Adam learning rate of the actor
    lr_schedule: Literal["constant", "cosine"] = "constant"  # cosine: decays to 0 (IQL)
    batch_size: int = 1024  # transitions per update
    gamma: float = 0.99  # discount factor
    polyak_step: float = 0.005  # target network update rate (tau)
    # --- Model design (the defaults are the released unified file's) ---
    init: Literal["default", "released"] = "released"  # released: biases 0.1, uniform heads
    actor_hidden_dims: tuple[int, ...] = (256, 256, 256)  # actor layers x width
    actor_ln: bool = True  # LayerNorm after each actor hidden layer
    deterministic: bool = True  # deterministic policy (TD3); False: a Gaussian (SAC, IQL)
    deterministic_eval: bool = False  # evaluate a stochastic policy's (squashed) mean, not a sample
    tanh_mean: bool = True  # Gaussian around tanh(mu(s)) (IQL); False: tanh-squashed (SAC)
    log_std_param: bool = False  # state-independent log-std (IQL); False: a log-std head (SAC)
    log_std_min: float = -5.0  # lower clip of the log-std
    log_std_max: float = 2.0  # upper clip of the log-std
    num_critics: int = 2  # N: critics in the ensemble
    critic_hidden_dims: tuple[int, ...] = (256, 256, 256)  # critic and value layers x width
    critic_ln: bool = True  # LayerNorm after each critic (and value network) hidden layer
    # --- Actor objective: beta_q * L_q + beta_BC * L_BC - beta_H * entropy ---
    actor_q_coef: float = 1.0  # beta_q (0: no Q term)
    aggregate_q: Literal["min", "mean", "first"] = "min"  # L_q = -min_n q_n, -mean_n q_n or -q_0
    normalize_q: bool = True  # divide the actor's Q term by mean|Q| (TD3-BC's lambda)
    q_target_in_actor: bool = False  # L_q from the target critics (AWR's q: --value_critic)
    actor_bc_coef: float = 1e-3  # beta_BC; L_BC = squared error (deterministic) or -log pi(a|s)
    bc_mean_over_actions: bool = False  # mean over actions (BC, TD3-BC), not sum
    use_awr: bool = False  # weight L_BC by min(A_max, exp(eta (q(s,a) - V(s)))) (IQL; a value net)
    awr_temperature: float = 1.0  # eta
    awr_exp_adv_clip: float = 100.0  # A_max
    # --- Critic objective: sum_n (q_n(s,a) - (r + gamma (1-d) v_hat))^2 + alpha_div * diversity ---
    critic_updates_per_step: int = 2  # critic steps per batch before the actor step (TD3's delay)
    target_actor: bool = True  # a' from a Polyak-averaged target policy (TD3), not the policy
    policy_noise: float = 0.2  # std of target policy smoothing noise (0 with a sampling policy)
    noise_clip: float = 0.5  # clip of target policy smoothing noise
    critic_bc_coef: float = 0.01  # alpha_BC: ||a' - a'_data||^2 subtracted inside the value target
    diversity_coef: float = 0.0  # alpha_div: EDAC's ensemble-diversity term (0: off)
    value_target: bool = False  # v = V(s') (IQL's eq. 6); False: min_n of the target critics at a'
    value_expectile: float = 0.7  # tau: the value network regresses this expectile of min_n q_n
    value_critic: Literal["target", "online"] = "target"  # q in V's loss and AWR (online: released)
    # --- Entropy ---
    entropy_loss: bool = False  # SAC's learned entropy coefficient alpha (target entropy -|A|)
    init_entropy_coef: float = 1.0  # initial alpha
    actor_entropy_coef: float = 0.0  # beta_H: the actor loss adds beta_H * alpha * log pi(a|s)
    critic_entropy_coef: float = 0.0  # alpha_H: v_hat subtracts alpha_H * alpha * log pi(a'|s')
    # --- Dynamics model (MOPO's rollouts; MoBRAC) ---
    model_based: bool = False  # train on real + world-model transitions
    dynamics: str | None = None  # checkpoint of dynamics.py (default: the newest for the dataset)
    rollout_interval: int = 1000  # updates between model rollouts
    rollout_batch_size: int = 50_000  # rollouts started from dataset states each time
    rollout_length: int = 5  # model steps per rollout (or until a predicted terminal state)
    model_retain_epochs: int = 5  # rollout batches the model buffer keeps
    rollout_buffer: Literal["fifo", "released"] = "fifo"  # released: zeros, the newest last
    rollout_past_terminal: bool = False  # True (released): step on from terminal states, store all
    rollout_nonfinite: Literal["drop", "store"] = "drop"  # store (released): non-finite steps too
    rollout_clip: bool = True  # actions clipped to [-1, 1] (False, released: the raw sample)
    real_ratio: float = 0.05  # fraction of each batch from the dataset; the rest from the model
    penalty_coef: float = 0.5  # eta: reward penalty per unit of model uncertainty
    penalty_type: Literal["max_std", "ensemble_std"] = "max_std"  # u(s, a): largest elite std


# Traced, not compiled in: one program serves any of their values. A coefficient of exactly 0
# removes its term.
HYPERPARAMETERS = tuple(
    "gamma polyak_step actor_q_coef actor_bc_coef awr_temperature awr_exp_adv_clip policy_noise "
    "noise_clip critic_bc_coef diversity_coef value_expectile actor_entropy_coef "
    "critic_entropy_coef penalty_coef".split()
)


def uniform(scale: float):
    """U(-scale, scale): the output-layer initialisation of the released code and CORL."""
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(
        key, shape, dtype, -scale, scale
    )


def dense(scheme: str, features: int, output_scale: float | None = None) -> nn.Dense:
    """A hidden layer (output_scale None) or an output layer, initialised as --init says."""
    if scheme == "default":
        return nn.Dense(features)
    if output_scale is None:
        return nn.Dense(features, bias_init=nn.initializers.constant(0.1))
    return nn.Dense(features, kernel_init=uniform(output_scale), bias_init=uniform(output_scale))


def mlp(x, hidden_dims, ln: bool, scheme: str):
    for h in hidden_dims:
        x = nn.relu(dense(scheme, h)(x))
        x = nn.LayerNorm()(x) if ln else x
    return x


class Actor(nn.Module):
    """Deterministic: the action tanh(mu(s)). Stochastic: (mean, log_std) of a Gaussian, mean =
    tanh(mu(s)) with tanh_mean, else pre-tanh. The layers are created in the order of BC's, IQL's
    and SAC-N's files, so the same key initialises them alike."""

    action_dim: int
    hidden_dims: tuple[int, ...]
    ln: bool
    init_scheme: str
    deterministic: bool
    tanh_mean: bool
    log_std_param: bool
    log_std_range: tuple[float, float]

    @nn.compact
    def __call__(self, obs):
        x = mlp(obs, self.hidden_dims, self.ln, self.init_scheme)
        if self.deterministic:
            return jnp.tanh(dense(self.init_scheme, self.action_dim, 1e-3)(x))
        if self.log_std_param:
            log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        else:
            log_std = dense(self.init_scheme, self.action_dim, 1e-3)(x)
        mean = dense(self.init_scheme, self.action_dim, 1e-3)(x)
        return jnp.tanh(mean) if self.tanh_mean else mean, jnp.clip(log_std, *self.log_std_range)


def build_actor(args, action_dim: int) -> Actor:
    log_std_range = (args.log_std_min, args.log_std_max)
    switches = (args.init, args.deterministic, args.tanh_mean, args.log_std_param, log_std_range)
    return Actor(action_dim, args.actor_hidden_dims, args.actor_ln, *switches)


def gaussian_log_prob(x, mean, log_std):
    z = (x - mean) / jnp.exp(log_std)
    return (-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)


def tanh_correction(pre_tanh):
    """log |d tanh(u) / du|, summed over action dimensions (SAC, appendix C)."""
    return (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)


def sample_action(args, out, rng):
    """A reparameterised action and its log-probability from the actor's output (a deterministic
    actor: the action, None)."""
    if args.deterministic:
        return out, None
    mean, log_std = out
    x = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
    if args.tanh_mean:
        return x, gaussian_log_prob(x, mean, log_std)
    return jnp.tanh(x), gaussian_log_prob(x, mean, log_std) - tanh_correction(x)


def bc_distance(args, out, action, data_action):
    """L_BC per transition: squared error to the dataset action (deterministic) or
    -log pi(data action | s)."""
    if args.deterministic:
        error = (action - data_action) ** 2
        return error.mean(-1) if args.bc_mean_over_actions else error.sum(-1)
    mean, log_std = out
    if args.tanh_mean:
        return -gaussian_log_prob(data_action, mean, log_std)
    pre_tanh = jnp.arctanh(jnp.clip(data_action, -1 + 1e-6, 1 - 1e-6))
    return -(gaussian_log_prob(pre_tanh, mean, log_std) - tanh_correction(pre_tanh))


class EntropyCoef(nn.Module):
    init_value: float

    @nn.compact
    def __call__(self):
        return jnp.exp(self.param("log_alpha", lambda _: jnp.log(jnp.asarray(self.init_value))))


class Critic(nn.Module):
    hidden_dims: tuple[int, ...]
    ln: bool
    init_scheme: str

    @nn.compact
    def __call__(self, obs, action):
        x = mlp(jnp.concatenate([obs, action], -1), self.hidden_dims, self.ln, self.init_scheme)
        return dense(self.init_scheme, 1, 3e-3)(x).squeeze(-1)


class Value(nn.Module):
    hidden_dims: tuple[int, ...]
    ln: bool
    init_scheme: str

    @nn.compact
    def __call__(self, obs):
        x = mlp(obs, self.hidden_dims, self.ln, self.init_scheme)
        return dense(self.init_scheme, 1, 3e-3)(x).squeeze(-1)


class Ensemble(nn.Module):
    """`num` independent critics evaluated in one vmapped call: output (num, batch)."""

    hidden_dims: tuple[int, ...]
    ln: bool
    init_scheme: str
    num: int = 2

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
        return vmapped(self.hidden_dims, self.ln, self.init_scheme)(obs, action)


class State(NamedTuple):  # {}: a part the switches leave out
    actor: TrainState
    hyper: dict  # HYPERPARAMETERS as arrays
    actor_target: dict = {}  # target_actor
    critic: TrainState = {}  # when the actor reads a critic (a Q term or AWR)
    critic_target: dict = {}
    value: TrainState = {}  # use_awr or value_target
    alpha: TrainState = {}  # entropy_loss
    model: WorldModel = {}  # model_based
    buffer: RolloutBuffer = {}  # model_based


def uses_critic(args) -> bool:
    return args.actor_q_coef != 0 or args.use_awr


def uses_value(args) -> bool:
    return uses_critic(args) and (args.use_awr or args.value_target)


def check_switches(args):
    """Contradictory switches fail before anything compiles, one line per problem."""
    checks = [
        (
            args.deterministic and args.entropy_loss,
            "--entropy_loss True needs a stochastic actor (--deterministic False)",
        ),
        (
            args.deterministic and not args.tanh_mean,
            "--deterministic True needs --tanh_mean True (its action is tanh(mu(s)))",
        ),
        (
            args.use_awr and args.actor_bc_coef == 0,
            "--use_awr True weights the BC term: --actor_bc_coef must not be 0",
        ),
        (
            not uses_critic(args) and args.actor_bc_coef == 0,
            "the actor loss is empty: set --actor_q_coef or --actor_bc_coef",
        ),
        (args.num_critics < 1, "--num_critics must be at least 1"),
        (
            args.diversity_coef != 0 and args.num_critics < 2,
            "--diversity_coef needs --num_critics of at least 2",
        ),
        (args.critic_updates_per_step < 1, "--critic_updates_per_step must be at least 1"),
        (not 0 < args.value_expectile < 1, "--value_expectile must be in (0, 1)"),
        (
            min(args.noise_clip, args.policy_noise) < 0,
            "--policy_noise and --noise_clip must be >= 0",
        ),
    ]
    bad = [message for failed, message in checks if failed]
    if bad:
        raise SystemExit("\n".join("error: " + m for m in bad))


def create_state(args, obs_dim: int, action_dim: int, rng) -> State:
    check_switches(args)
    rng_actor, rng_critic, rng_value = jax.random.split(rng, 3)

    def train_state(net, params, lr, steps=args.num_updates):
        schedule = optax.cosine_decay_schedule(lr, steps) if args.lr_schedule == "cosine" else lr
        return TrainState.create(
            apply_fn=net.apply, params=params, tx=optax.adam(schedule, eps=1e-5)
        )

    obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
    actor = build_actor(args, action_dim)
    actor_params = actor.init(rng_actor, obs)
    hyper = {k: jnp.asarray(getattr(args, k), jnp.float32) for k in HYPERPARAMETERS}
    target = actor_params if args.target_actor else {}
    state = State(train_state(actor, actor_params, args.actor_lr), hyper, actor_target=target)
    if uses_critic(args):
        critic = Ensemble(args.critic_hidden_dims, args.critic_ln, args.init, args.num_critics)
        critic_params = critic.init(rng_critic, obs, action)
        steps = args.num_updates * args.critic_updates_per_step
        critic_state = train_state(critic, critic_params, args.lr, steps)
        state = state._replace(critic=critic_state, critic_target=critic_params)
    if uses_value(args):
        value = Value(args.critic_hidden_dims, args.critic_ln, args.init)
        state = state._replace(value=train_state(value, value.init(rng_value, obs), args.lr))
    if args.entropy_loss:
        alpha = EntropyCoef(args.init_entropy_coef)
        state = state._replace(alpha=train_state(alpha, alpha.init(rng), args.lr))
    if args.model_based:
        buffer = RolloutBuffer.create(args, obs_dim, action_dim)  # a slot per rollout batch
        state = state._replace(model=load_for(args, obs_dim, action_dim), buffer=buffer)
    return state


def expectile_loss(diff, expectile):
    """IQL's eq. 5: |tau - 1(u < 0)| u^2 with u = Q - V."""
    return jnp.abs(expectile - (diff < 0)) * diff**2


def awr_weights(advantage, beta, clip):
    """IQL's eq. 7: exp(beta * (Q - V)), clipped above for stability."""
    return jnp.minimum(jnp.exp(beta * advantage), clip)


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


def policy_q(args, params, obs, action):
    """min_n, mean_n or q_0 at the policy's action; "first" evaluates critic 0 only (the others
    would be wasted work)."""
    if args.aggregate_q == "first":
        first = jax.tree.map(lambda p: p[:1], params)
        return Ensemble(args.critic_hidden_dims, args.critic_ln, args.init, 1).apply(
            first, obs, action
        )[0]
    critic = Ensemble(args.critic_hidden_dims, args.critic_ln, args.init, args.num_critics)
    q = critic.apply(params, obs, action)
    return q.min(0) if args.aggregate_q == "min" else q.mean(0)


def rollout(args, state: State, data, rng) -> tuple[State, jax.Array]:
    """MOPO's algorithm 2: rollouts of the policy in the world model from dataset states, each step
    from a random elite, written over the buffer's oldest slot (released: its last). A rollout
    stores the step into a predicted terminal state and nothing after (--rollout_past_terminal
    True, released: it steps on and stores every step); a step whose next state or reward is not
    finite is dropped and ends its rollout (--rollout_nonfinite store, released: it is stored).
    Returns the state and the count of non-finite steps."""

    def policy_action(obs, rng):
        action = sample_action(args, state.actor.apply_fn(state.actor.params, obs), rng)[0]
        return jnp.clip(action, -1, 1) if args.rollout_clip else action

    def model_step(carry, rng):
        obs, timestep, alive = carry
        rng_action, rng_elite, rng_noise = jax.random.split(rng, 3)
        action = policy_action(obs, rng_action)
        mean, std = state.model.predict(obs, action)  # (elites, batch, obs_dim + 1): change, reward
        elite = jax.random.randint(rng_elite, (len(obs),), 0, len(mean)), jnp.arange(len(obs))
        sample = mean[elite] + std[elite] * jax.random.normal(rng_noise, mean.shape[1:])
        next_obs = obs + sample[:, :-1]
        done = state.model.terminated(next_obs)
        uncertainty = state.model.uncertainty(mean, std, args.penalty_type)
        reward = sample[:, -1] - state.hyper["penalty_coef"] * uncertainty  # MOPO's r - eta * u
        finite = jnp.isfinite(next_obs).all(-1) & jnp.isfinite(reward)
        kept = alive & (finite | (args.rollout_nonfinite == "store"))
        new = Transitions(obs, action, reward, next_obs, done.astype(jnp.float32), action, timestep)
        next_obs = jnp.where(kept[:, None], next_obs, obs)  # an ended rollout stays where it ended
        on = kept & (~done | args.rollout_past_terminal)
        return (next_obs, timestep + 1, on), (new, kept, alive & ~finite)

    rng_start, rng_steps, rng_last = jax.random.split(rng, 3)
    start = jax.random.randint(rng_start, (args.rollout_batch_size,), 0, len(data.obs))
    carry = data.obs[start], data.timestep[start], jnp.ones(args.rollout_batch_size, bool)
    steps = jax.random.split(rng_steps, args.rollout_length)
    (last_obs, _, _), (new, stored, dropped) = jax.lax.scan(model_step, carry, steps)
    # a' of a stored step is the policy's action at its next_obs (the critic's BC term reads it):
    # the next step's action, and for the last step one more policy call.
    last_action = policy_action(last_obs, rng_last)
    new = new._replace(next_action=jnp.concatenate([new.action[1:], last_action[None]]))
    buffer = state.buffer.write(state.actor.step // args.rollout_interval, new, stored)
    return state._replace(buffer=buffer), dropped.sum()


def sample_batch(data: Transitions, batch_size: int, rng) -> Transitions:
    idx = jax.random.randint(rng, (batch_size,), 0, data.obs.shape[0])
    return jax.tree.map(lambda x: x[idx], data)


def make_train_step(args, data):
    target_entropy = -data.action.shape[1]

    def entropy_coef(state: State):
        return state.alpha.apply_fn(state.alpha.params) if args.entropy_loss else 0.0

    def update_critic(state: State, batch: Transitions, rng):
        h = state.hyper
        critic_entropy = args.entropy_loss and args.critic_entropy_coef != 0
        if not args.value_target or args.critic_bc_coef != 0 or critic_entropy:
            # a' = clip(pi(s') + clip(noise, -c, c), -1, 1), pi the target policy or the policy
            # (TD3, eqs. 14-15; SAC).
            actor_params = state.actor_target if args.target_actor else state.actor.params
            out = state.actor.apply_fn(actor_params, batch.next_obs)
            next_action, next_log_prob = sample_action(args, out, rng)
            rng_noise = rng if args.deterministic else jax.random.fold_in(rng, 1)  # rng drew a'
            noise = h["policy_noise"] * jax.random.normal(rng_noise, batch.action.shape)
            noise = jnp.clip(noise, -h["noise_clip"], h["noise_clip"])
            next_action = jnp.clip(next_action + noise, -1, 1)
        if args.value_target:
            next_v = state.value.apply_fn(state.value.params, batch.next_obs)
        else:
            next_v = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)
        if critic_entropy:
            next_v -= h["critic_entropy_coef"] * entropy_coef(state) * next_log_prob
        if args.critic_bc_coef != 0:
            next_v -= h["critic_bc_coef"] * ((next_action - batch.next_action) ** 2).sum(-1)
        target = batch.reward + h["gamma"] * (1 - batch.done) * next_v

        def critic_loss(params):
            if args.diversity_coef == 0:
                q = state.critic.apply_fn(params, batch.obs, batch.action)
                return ((q - target) ** 2).mean(1).sum()
            q, grads = action_gradients(state.critic.apply_fn, params, batch.obs, batch.action)
            diversity = h["diversity_coef"] * ensemble_diversity(grads)
            return ((q - target) ** 2).mean(1).sum() + diversity

        loss, grads = jax.value_and_grad(critic_loss)(state.critic.params)
        return state._replace(critic=state.critic.apply_gradients(grads=grads)), loss

    def update_value(state: State, batch: Transitions, q_awr=None):
        # IQL's eq. 5 on the target critics (or the online ones, as the released unified file);
        # AWR weights with the advantage q - V(s) (eq. 7), V before this step (q_awr: its q).
        critic = state.critic_target if args.value_critic == "target" else state.critic.params
        q = state.critic.apply_fn(critic, batch.obs, batch.action).min(0)

        def value_loss(params):
            v = state.value.apply_fn(params, batch.obs)
            return expectile_loss(q - v, state.hyper["value_expectile"]).mean(), v

        (loss, v), grads = jax.value_and_grad(value_loss, has_aux=True)(state.value.params)
        advantage = (q if q_awr is None else q_awr) - v
        return state._replace(value=state.value.apply_gradients(grads=grads)), loss, advantage

    def update_actor(state: State, batch: Transitions, rng, advantage):
        h, alpha = state.hyper, entropy_coef(state)
        deterministic_bc = args.deterministic and args.actor_bc_coef != 0
        sample = args.actor_q_coef != 0 or args.entropy_loss or deterministic_bc

        def actor_loss(params):
            out = state.actor.apply_fn(params, batch.obs)
            action, log_prob = sample_action(args, out, rng) if sample else (None, None)
            loss = jnp.zeros(len(batch.obs))
            if args.actor_bc_coef != 0:
                weight = 1.0
                if args.use_awr:
                    weight = awr_weights(advantage, h["awr_temperature"], h["awr_exp_adv_clip"])
                loss += h["actor_bc_coef"] * weight * bc_distance(args, out, action, batch.action)
            if args.actor_q_coef != 0:
                critic = state.critic_target if args.q_target_in_actor else state.critic.params
                q = policy_q(args, critic, batch.obs, action)
                lmbda = 1.0
                if args.normalize_q:  # TD3-BC's lambda, without alpha: beta_q scales the term
                    lmbda = jax.lax.stop_gradient(1 / (jnp.abs(q).mean() + 1e-7))
                loss -= h["actor_q_coef"] * lmbda * q
            if args.entropy_loss:
                loss += h["actor_entropy_coef"] * alpha * log_prob
            return loss.mean(), (log_prob.mean() if args.entropy_loss else 0.0)

        (loss, log_prob), grads = jax.value_and_grad(actor_loss, has_aux=True)(state.actor.params)
        return state._replace(actor=state.actor.apply_gradients(grads=grads)), loss, log_prob

    def update_alpha(state: State, log_prob):
        # Raise alpha when the entropy (-log_prob) is below target, lower it when above.
        def alpha_loss(params):
            return -jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)

        grads = jax.grad(alpha_loss)(state.alpha.params)
        return state._replace(alpha=state.alpha.apply_gradients(grads=grads))

    def train_step(state: State, rng):
        # One update: the critic steps, the value step, one actor step, alpha, then the targets.
        # Each step reads the networks as the previous one left them; the value and the AWR
        # weights read the target critics (online: as the released file, AWR's before their steps).
        rng_batch, rng_critic, rng_actor, rng_rollout, rng_model = jax.random.split(rng, 5)
        metrics, advantage, q_awr = {}, None, None
        if args.model_based:
            state, metrics["rollout_nonfinite"] = jax.lax.cond(
                state.actor.step % args.rollout_interval == 0,
                lambda s: rollout(args, s, data, rng_rollout),
                lambda s: (s, jnp.int32(0)),
                state,
            )
            num_real = int(args.batch_size * args.real_ratio)
            real = sample_batch(data, num_real, rng_batch)
            model = state.buffer.sample(args.batch_size - num_real, rng_model)
            batch = jax.tree.map(lambda *x: jnp.concatenate(x), real, model)
        else:
            batch = sample_batch(data, args.batch_size, rng_batch)
        if args.use_awr and args.value_critic == "online":  # the released order: the advantage
            # reads the critics before their steps (the targets with --q_target_in_actor)
            awr_critic = state.critic_target if args.q_target_in_actor else state.critic.params
            q_awr = state.critic.apply_fn(awr_critic, batch.obs, batch.action).min(0)
        if uses_critic(args):
            keys = jax.random.split(rng_critic, args.critic_updates_per_step)
            keys = rng_critic[None] if args.critic_updates_per_step == 1 else keys
            state, critic_loss = jax.lax.scan(lambda s, k: update_critic(s, batch, k), state, keys)
            metrics["critic_loss"] = critic_loss.mean()
        if uses_value(args):
            state, metrics["value_loss"], advantage = update_value(state, batch, q_awr)
        state, metrics["actor_loss"], log_prob = update_actor(state, batch, rng_actor, advantage)
        if args.entropy_loss:
            state = update_alpha(state, jax.lax.stop_gradient(log_prob))
            metrics.update(entropy=-log_prob, alpha=state.alpha.apply_fn(state.alpha.params))
        step = state.hyper["polyak_step"]
        if args.target_actor:
            actor_target = optax.incremental_update(state.actor.params, state.actor_target, step)
            state = state._replace(actor_target=actor_target)
        if uses_critic(args):
            critic_target = optax.incremental_update(state.critic.params, state.critic_target, step)
            state = state._replace(critic_target=critic_target)
        return state, metrics

    return train_step


def make_act(args, action_dim: int):
    """Evaluation action in [-1, 1]: the deterministic actor's, a stochastic one's (squashed) mean
    with --deterministic_eval True, else a policy sample drawn with the key."""
    actor = build_actor(args, action_dim)
    if args.deterministic:
        return jax.jit(lambda params, obs, rng: actor.apply(params, obs))
    if args.deterministic_eval:
        squash = (lambda m: m) if args.tanh_mean else jnp.tanh
        return jax.jit(lambda params, obs, rng: squash(actor.apply(params, obs)[0]))
    return jax.jit(lambda params, obs, rng: sample_action(args, actor.apply(params, obs), rng)[0])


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
