"""Unifloral (Jackson et al., 2025): one algorithm whose switches are the components of the prior methods.

    python algorithms/unifloral.py --dataset hopper-medium  # the defaults are ReBRAC's file
    python -m unifloral_kit.sweep configs/unifloral/td3_awr.yaml --dataset hopper-medium --runs 20

configs/unifloral/{bc,td3_bc,iql,rebrac,sac_n,edac}.yaml are those methods (their files and these switches give the same
losses, gradients and parameters: tests/test_unifloral.py); td3_awr.yaml and mobrac.yaml are the paper's two new ones.
"""

# ============================================================ shared: imports =========
import contextlib, difflib, functools, io, json, os, shutil, signal, socket, subprocess, sys, time, uuid  # noqa: E401 (one line: this block is in every file)
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Literal, NamedTuple

import flax.linen as nn
import gymnasium as gym
import jax
import jax.numpy as jnp
import minari
import numpy as np
import optax
import tyro
from flax import serialization
from flax.training.train_state import TrainState
from flax.traverse_util import flatten_dict

with contextlib.redirect_stderr(io.StringIO()) as ROBOTICS_NOTICE:  # its notice on Adroit's rewards: shown for Adroit only
    import gymnasium_robotics  # noqa: E402, F401 (registers the robotics environments)
# ============================================================ end shared: imports =====
from dynamics import WorldModel, load_world_model  # noqa: E402 (beside this file: the world model and its checkpoint)


@dataclass
class Args:
    # --- Experiment ---
    seed: int = 0  # seeds initialisation, batch sampling and evaluation (resets and action noise)
    dataset: str = "unifloral-local/hopper/medium-v0"  # Minari id or D4RL-style name; default is the embedded local stand-in
    num_updates: int = 1_000_000  # gradient updates in total (a multiple of eval_interval)
    eval_interval: int = 2500  # updates between evaluations (one compiled lax.scan each)
    eval_episodes: int = 10  # episodes per intermediate evaluation
    eval_workers: int = 20  # parallel evaluation environments
    eval_backend: Literal["auto", "sync", "async"] = "auto"  # evaluation environments here or in subprocesses (auto: async for 100+ episodes on 3+ cores)
    eval_final_episodes: int = 1000  # episodes of the final policy saved in the result record
    results_dir: str = "results"  # directory for result records (one file per run)
    group: str | None = None  # sweep group, saved in the record (the bandit compares one group's policies); also the wandb group
    checkpoint_interval_s: float = 600.0  # save the full training state at the first evaluation after this many seconds (0: each)
    resume: bool = False  # continue the newest unfinished run in results_dir with these arguments, if there is one
    resume_id: str | None = None  # continue this unfinished run (the id an interrupted run prints)
    num_policies: int = 1  # N policies in one compiled program: seed + i each, and the i-th of any comma-listed float
    normalize_obs: bool = False  # standardise observations with dataset mean and std
    # --- Logging ---
    wandb: bool = False  # log to Weights & Biases
    wandb_project: str = "unifloral"  # wandb project
    wandb_entity: str | None = None  # wandb entity (user or team)
    wandb_mode: Literal["online", "offline", "disabled"] = "online"  # offline and disabled need no network
    # --- Optimisation ---
    lr: float = 1e-3  # Adam learning rate of the critics, the value network and the entropy coefficient
    actor_lr: float = 1e-3  # Adam learning rate of the actor
    lr_schedule: Literal["constant", "cosine"] = "constant"  # cosine: every learning rate decays to 0 over training (IQL)
    batch_size: int = 1024  # transitions per update
    gamma: float = 0.99  # discount factor
    polyak_step: float = 0.005  # target network update rate (tau)
    # --- Model design (the defaults are ReBRAC's file) ---
    init: Literal["default", "released"] = "released"  # released: biases 0.1, U(+-1e-3 / 3e-3) output layers; default: flax's
    actor_hidden_dims: tuple[int, ...] = (256, 256, 256)  # actor layers x width
    actor_ln: bool = False  # LayerNorm after each actor hidden layer
    deterministic: bool = True  # deterministic policy (TD3); False: a Gaussian (SAC, IQL)
    deterministic_eval: bool = False  # evaluate a stochastic policy's mean (squashed) instead of a sample
    tanh_mean: bool = True  # Gaussian around tanh(mu(s)) (IQL); False: a tanh-squashed Gaussian (SAC)
    log_std_param: bool = False  # state-independent learned log-std (IQL); False: a state-dependent log-std head (SAC)
    log_std_min: float = -5.0  # lower clip of the log-std
    log_std_max: float = 2.0  # upper clip of the log-std
    num_critics: int = 2  # N: critics in the ensemble
    critic_hidden_dims: tuple[int, ...] = (256, 256, 256)  # critic (and value network) layers x width
    critic_ln: bool = True  # LayerNorm after each critic (and value network) hidden layer
    # --- Actor objective: beta_q * L_q + beta_BC * L_BC - beta_H * entropy ---
    actor_q_coef: float = 1.0  # beta_q (0: no Q term)
    aggregate_q: Literal["min", "mean", "first"] = "min"  # L_q = -min_n q_n, -mean_n q_n or -q_0 at the policy's action
    normalize_q: bool = True  # divide L_q by the batch mean |q| (TD3-BC's lambda)
    q_target_in_actor: bool = False  # L_q from the target critics instead of the critics (the Q term only: the AWR
    # advantage always reads the target critics; in the released file this switch picks the critics AWR reads too)
    actor_bc_coef: float = 1e-3  # beta_BC (0: no BC term); L_BC = squared error (deterministic) or -log pi(a|s)
    bc_mean_over_actions: bool = False  # the squared error averaged over action dimensions (BC, TD3-BC), not summed (ReBRAC)
    use_awr: bool = False  # weight L_BC by min(A_max, exp(eta * (q(s,a) - V(s)))) (IQL's AWR; trains a value network)
    awr_temperature: float = 1.0  # eta
    awr_exp_adv_clip: float = 100.0  # A_max
    # --- Critic objective: sum_n (q_n(s,a) - (r + gamma (1-d) v_hat))^2 + alpha_div * diversity ---
    critic_updates_per_step: int = 2  # critic steps on each update's batch before its one actor step (TD3's delay)
    target_actor: bool = True  # a' from a Polyak-averaged target policy (TD3) instead of the policy
    policy_noise: float = 0.2  # sigma: std of the noise added to a' (TD3's smoothing; 0 with a sampling policy)
    noise_clip: float = 0.5  # c: clip of that noise
    critic_bc_coef: float = 0.01  # alpha_BC: v_hat = v - alpha_BC * ||a' - a'_data||^2 (ReBRAC's critic penalty)
    diversity_coef: float = 0.0  # alpha_div: EDAC's ensemble-diversity term (0: off)
    value_target: bool = False  # v = V(s') from the value network (IQL's eq. 6); False: min_n of the target critics at a'
    value_expectile: float = 0.7  # tau: the value network regresses this expectile of min_n q_n(s, a)
    # --- Entropy ---
    entropy_loss: bool = False  # SAC's learned entropy coefficient alpha (target entropy -|A|)
    init_entropy_coef: float = 1.0  # initial alpha
    actor_entropy_coef: float = 0.0  # beta_H: the actor loss adds beta_H * alpha * log pi(a|s)
    critic_entropy_coef: float = 0.0  # alpha_H: v_hat adds alpha_H * alpha * entropy of pi(.|s') (as -log pi(a'|s'))
    # --- Dynamics model (MOPO's rollouts; MoBRAC) ---
    model_based: bool = False  # train on real + world-model transitions
    dynamics: str | None = None  # world-model checkpoint (default: the newest for this dataset in <results_dir>/dynamics/)
    rollout_interval: int = 1000  # updates between model rollouts
    rollout_batch_size: int = 50_000  # rollouts started from dataset states each time
    rollout_length: int = 5  # model steps per rollout (a rollout also ends at a predicted terminal state)
    model_retain_epochs: int = 5  # rollout batches the model buffer keeps (FIFO: the oldest batch goes first)
    real_ratio: float = 0.05  # fraction of each batch drawn from the dataset; the rest from the model buffer
    penalty_coef: float = 1.0  # eta: reward penalty per unit of model uncertainty
    penalty_type: Literal["max_std", "ensemble_std"] = "max_std"  # u(s, a): largest elite std (MOPO, released; eta's range), or the elites' spread


# Traced, not compiled in: one program serves any of their values. A coefficient of exactly 0 removes its term.
HYPERPARAMETERS = ("gamma", "polyak_step", "actor_q_coef", "actor_bc_coef", "awr_temperature", "awr_exp_adv_clip",
                   "policy_noise", "noise_clip", "critic_bc_coef", "diversity_coef", "value_expectile",
                   "actor_entropy_coef", "critic_entropy_coef", "penalty_coef")


def uniform(scale: float):
    """U(-scale, scale): the output-layer initialisation of the released code and CORL."""
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -scale, scale)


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
    """Deterministic: the action tanh(mu(s)). Stochastic: (mean, log_std) of a Gaussian, mean = tanh(mu(s)) with tanh_mean,
    else pre-tanh. The layers are created in the order of BC's, IQL's and SAC-N's files, so the same key initialises them alike."""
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
        head = lambda: dense(self.init_scheme, self.action_dim, 1e-3)
        if self.deterministic:
            return jnp.tanh(head()(x))
        if self.log_std_param:
            log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        else:
            log_std = head()(x)
        mean = head()(x)
        return jnp.tanh(mean) if self.tanh_mean else mean, jnp.clip(log_std, *self.log_std_range)


def build_actor(args, action_dim: int) -> Actor:
    return Actor(action_dim, args.actor_hidden_dims, args.actor_ln, args.init, args.deterministic, args.tanh_mean,
                 args.log_std_param, (args.log_std_min, args.log_std_max))


def gaussian_log_prob(x, mean, log_std):
    return (-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)


def tanh_correction(pre_tanh):
    """log |d tanh(u) / du|, summed over action dimensions (SAC, appendix C)."""
    return (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)


def sample_action(args, out, rng):
    """A reparameterised action and its log-probability from the actor's output (a deterministic actor: the action, None)."""
    if args.deterministic:
        return out, None
    mean, log_std = out
    x = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
    if args.tanh_mean:
        return x, gaussian_log_prob(x, mean, log_std)
    return jnp.tanh(x), gaussian_log_prob(x, mean, log_std) - tanh_correction(x)


def bc_distance(args, out, action, data_action):
    """L_BC per transition: squared error to the dataset action (deterministic) or -log pi(data action | s)."""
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
        vmapped = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=(None, 0 if action.ndim == 3 else None), out_axes=0, axis_size=self.num)
        return vmapped(self.hidden_dims, self.ln, self.init_scheme)(obs, action)


class State(NamedTuple):  # {} marks a part the switches leave out
    actor: TrainState
    actor_target: dict  # target_actor
    critic: TrainState  # when the actor reads a critic (a Q term or AWR)
    critic_target: dict
    value: TrainState  # use_awr or value_target
    alpha: TrainState  # entropy_loss
    hyper: dict  # HYPERPARAMETERS as arrays
    model: WorldModel  # model_based
    buffer: NamedTuple  # Transitions, (model_retain_epochs, rollout_batch_size * rollout_length, ...): one slot a batch
    buffer_sizes: jax.Array  # valid transitions per slot (stored first in it)


def uses_critic(args) -> bool:
    return args.actor_q_coef != 0 or args.use_awr


def uses_value(args) -> bool:
    return uses_critic(args) and (args.use_awr or args.value_target)


def check_switches(args):
    """Contradictory switches fail before anything compiles, one line per problem."""
    bad = [m for c, m in (
        (args.deterministic and args.entropy_loss, "--entropy_loss True needs a stochastic actor (--deterministic False)"),
        (args.deterministic and not args.tanh_mean, "--deterministic True needs --tanh_mean True (its action is tanh(mu(s)))"),
        (args.use_awr and args.actor_bc_coef == 0, "--use_awr True weights the BC term: --actor_bc_coef must not be 0"),
        (not uses_critic(args) and args.actor_bc_coef == 0, "the actor loss is empty: set --actor_q_coef or --actor_bc_coef"),
        (args.num_critics < 1, "--num_critics must be at least 1"),
        (args.diversity_coef != 0 and args.num_critics < 2, "--diversity_coef needs --num_critics of at least 2"),
        (args.critic_updates_per_step < 1, "--critic_updates_per_step must be at least 1"),
        (not 0 < args.value_expectile < 1, "--value_expectile must be in (0, 1)"),
        (args.noise_clip < 0 or args.policy_noise < 0, "--policy_noise and --noise_clip must not be negative"),
        (args.model_based and args.normalize_obs, "--normalize_obs True is not supported with --model_based True "
                                                  "(the world model steps raw observations)"),
        (args.model_based and not 0 < int(args.batch_size * args.real_ratio) < args.batch_size,
         f"--real_ratio {args.real_ratio} of --batch_size {args.batch_size} must give at least 1 real and 1 model row"),
        *((args.model_based and getattr(args, k) <= 0, f"--{k} must be positive") for k in
          ("rollout_interval", "rollout_batch_size", "rollout_length", "model_retain_epochs"))) if c]
    if bad:
        raise SystemExit("\n".join("error: " + m for m in bad))


def create_state(args, obs_dim: int, action_dim: int, rng) -> State:
    check_switches(args)
    rng_actor, rng_critic, rng_value = jax.random.split(rng, 3)
    schedule = lambda lr, steps: optax.cosine_decay_schedule(lr, steps) if args.lr_schedule == "cosine" else lr
    train_state = lambda net, params, lr, steps=args.num_updates: TrainState.create(
        apply_fn=net.apply, params=params, tx=optax.adam(schedule(lr, steps), eps=1e-5))
    obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
    actor = build_actor(args, action_dim)
    actor_params = actor.init(rng_actor, obs)
    state = State(train_state(actor, actor_params, args.actor_lr), actor_params if args.target_actor else {}, {}, {}, {}, {},
                  {k: jnp.asarray(getattr(args, k), jnp.float32) for k in HYPERPARAMETERS}, {}, {}, {})
    if uses_critic(args):
        critic = Ensemble(args.critic_hidden_dims, args.critic_ln, args.init, args.num_critics)
        critic_params = critic.init(rng_critic, obs, action)
        state = state._replace(critic=train_state(critic, critic_params, args.lr, args.num_updates * args.critic_updates_per_step),
                               critic_target=critic_params)
    if uses_value(args):
        value = Value(args.critic_hidden_dims, args.critic_ln, args.init)
        state = state._replace(value=train_state(value, value.init(rng_value, obs), args.lr))
    if args.entropy_loss:
        alpha = EntropyCoef(args.init_entropy_coef)
        state = state._replace(alpha=train_state(alpha, alpha.init(rng), args.lr))
    if args.model_based:
        shapes = ((obs_dim,), (action_dim,), (), (obs_dim,), (), (action_dim,), ())  # the fields of Transitions
        size = args.rollout_batch_size * args.rollout_length
        state = state._replace(model=load_world_model(args.dynamics, args.results_dir, args.dataset, obs_dim, action_dim),
                               buffer=Transitions(*(jnp.zeros((args.model_retain_epochs, size, *s)) for s in shapes)),
                               buffer_sizes=jnp.zeros(args.model_retain_epochs, jnp.int32))
    return state


def expectile_loss(diff, expectile):
    """IQL's eq. 5: |tau - 1(u < 0)| u^2 with u = Q - V."""
    return jnp.abs(expectile - (diff < 0)) * diff ** 2


def awr_weights(advantage, beta, clip):
    """IQL's eq. 7: exp(beta * (Q - V)), clipped above for stability."""
    return jnp.minimum(jnp.exp(beta * advantage), clip)


def critic_action_gradients(apply_fn, params, obs, action, num_critics):
    """Q_i(s, a), (N, batch), and dQ_i(s, a)/da, (N, batch, |A|), from one forward and one backward pass: critic i gets
    its own copy a_i of the actions, so the pullback of ones gives every critic's action-gradient at once."""
    actions = jnp.broadcast_to(action, (num_critics, *action.shape))
    q, pullback = jax.vjp(lambda a: apply_fn(params, obs, a), actions)
    return q, pullback(jnp.ones_like(q))[0]


def ensemble_diversity(grads):
    """EDAC eq. 4: sum over pairs i != j of <g_i, g_j> / (N - 1), batch mean; g unit-normalised as the authors do."""
    g = grads / (jnp.linalg.norm(grads, axis=-1, keepdims=True) + 1e-6)
    sum_all = (g.sum(0) ** 2).sum(-1)  # sum_ij <g_i, g_j> = |sum_i g_i|^2
    return ((sum_all - (g ** 2).sum((0, 2))) / (g.shape[0] - 1)).mean()


def policy_q(args, params, obs, action):
    """min_n, mean_n or q_0 at the policy's action; "first" evaluates critic 0 only (the others would be wasted work)."""
    if args.aggregate_q == "first":
        first = jax.tree.map(lambda p: p[:1], params)
        return Ensemble(args.critic_hidden_dims, args.critic_ln, args.init, 1).apply(first, obs, action)[0]
    q = Ensemble(args.critic_hidden_dims, args.critic_ln, args.init, args.num_critics).apply(params, obs, action)
    return q.min(0) if args.aggregate_q == "min" else q.mean(0)


def rollout(args, state: State, data, rng) -> State:
    """MOPO's algorithm 2: rollouts of the current policy in the world model from dataset states, each step from a
    random elite, written over the buffer's oldest slot (rows past its stored count are zeros). A rollout stores the
    step into a predicted terminal state and nothing after it; a step whose next state or reward is not finite is
    dropped and ends its rollout. Returns the state and the number of steps dropped."""
    def model_step(carry, rng):
        obs, timestep, alive = carry
        rng_action, rng_elite, rng_noise = jax.random.split(rng, 3)
        action = jnp.clip(sample_action(args, state.actor.apply_fn(state.actor.params, obs), rng_action)[0], -1, 1)
        mean, std = state.model.predict(obs, action)  # (elites, batch, obs_dim + 1): state change and reward
        elite = jax.random.randint(rng_elite, (len(obs),), 0, len(mean)), jnp.arange(len(obs))
        sample = mean[elite] + std[elite] * jax.random.normal(rng_noise, mean.shape[1:])  # noise for the chosen elite only
        next_obs, done = obs + sample[:, :-1], state.model.terminated(obs + sample[:, :-1])
        penalty = state.hyper["penalty_coef"] * state.model.uncertainty(mean, std, args.penalty_type)
        reward = sample[:, -1] - penalty  # MOPO's penalised reward r - eta * u(s, a), r the sampled elite's prediction
        kept = alive & jnp.isfinite(next_obs).all(-1) & jnp.isfinite(reward)
        new = Transitions(obs, action, reward, next_obs, done.astype(jnp.float32), action, timestep)
        next_obs = jnp.where(kept[:, None], next_obs, obs)  # an ended rollout stays where it ended: bounded inputs
        return (next_obs, timestep + 1, kept & ~done), (new, kept, alive & ~kept)

    rng_start, rng_steps = jax.random.split(rng)
    start = jax.random.randint(rng_start, (args.rollout_batch_size,), 0, len(data.obs))
    carry = data.obs[start], data.timestep[start], jnp.ones(args.rollout_batch_size, bool)
    _, (new, alive, dropped) = jax.lax.scan(model_step, carry, jax.random.split(rng_steps, args.rollout_length))
    new = new._replace(next_action=jnp.concatenate([new.action[1:], new.action[-1:]]))  # the next model step's action
    new = jax.tree.map(lambda x: jnp.where(alive.reshape(*alive.shape, *[1] * (x.ndim - 2)), x, 0), new)
    first = jnp.argsort(~alive.reshape(-1), stable=True)  # the stored transitions first
    slot = state.actor.step // args.rollout_interval % args.model_retain_epochs
    buffer = jax.tree.map(lambda b, x: b.at[slot].set(x.reshape(-1, *x.shape[2:])[first]), state.buffer, new)
    return state._replace(buffer=buffer, buffer_sizes=state.buffer_sizes.at[slot].set(alive.sum())), dropped.sum()


def sample_model_batch(state: State, batch_size: int, rng):
    """Uniform over the stored transitions of every slot."""
    ends = jnp.cumsum(state.buffer_sizes)
    i = jax.random.randint(rng, (batch_size,), 0, ends[-1])
    slot = jnp.searchsorted(ends, i, side="right")
    return jax.tree.map(lambda x: x[slot, i - ends[slot] + state.buffer_sizes[slot]], state.buffer)


def make_train_step(args, data):
    target_entropy = -data.action.shape[1]

    def entropy_coef(state: State):
        return state.alpha.apply_fn(state.alpha.params) if args.entropy_loss else 0.0

    def update_critic(state: State, batch: Transitions, rng):
        h = state.hyper
        if not args.value_target or args.critic_bc_coef != 0 or (args.entropy_loss and args.critic_entropy_coef != 0):
            # a' = clip(pi(s') + clip(noise, -c, c), -1, 1), pi the target policy or the policy (TD3, eqs. 14-15; SAC).
            out = state.actor.apply_fn(state.actor_target if args.target_actor else state.actor.params, batch.next_obs)
            next_action, next_log_prob = sample_action(args, out, rng)
            rng_noise = rng if args.deterministic else jax.random.fold_in(rng, 1)  # a sampling policy used rng for a'
            noise = jnp.clip(h["policy_noise"] * jax.random.normal(rng_noise, batch.action.shape), -h["noise_clip"], h["noise_clip"])
            next_action = jnp.clip(next_action + noise, -1, 1)
        if args.value_target:
            next_v = state.value.apply_fn(state.value.params, batch.next_obs)
        else:
            next_v = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)
        if args.entropy_loss and args.critic_entropy_coef != 0:
            next_v -= h["critic_entropy_coef"] * entropy_coef(state) * next_log_prob
        if args.critic_bc_coef != 0:
            next_v -= h["critic_bc_coef"] * ((next_action - batch.next_action) ** 2).sum(-1)
        target = batch.reward + h["gamma"] * (1 - batch.done) * next_v

        def critic_loss(params):
            if args.diversity_coef == 0:
                return ((state.critic.apply_fn(params, batch.obs, batch.action) - target) ** 2).mean(1).sum()
            q, grads = critic_action_gradients(state.critic.apply_fn, params, batch.obs, batch.action, args.num_critics)
            return ((q - target) ** 2).mean(1).sum() + h["diversity_coef"] * ensemble_diversity(grads)  # Bellman + EDAC eq. 4

        loss, grads = jax.value_and_grad(critic_loss)(state.critic.params)
        return state._replace(critic=state.critic.apply_gradients(grads=grads)), loss

    def update_value(state: State, batch: Transitions):
        # IQL's eq. 5 on the target critics; the advantage q - V(s) is the one AWR weights with (eq. 7).
        q = state.critic.apply_fn(state.critic_target, batch.obs, batch.action).min(0)

        def value_loss(params):
            advantage = q - state.value.apply_fn(params, batch.obs)
            return expectile_loss(advantage, state.hyper["value_expectile"]).mean(), advantage

        (loss, advantage), grads = jax.value_and_grad(value_loss, has_aux=True)(state.value.params)
        return state._replace(value=state.value.apply_gradients(grads=grads)), loss, advantage

    def update_actor(state: State, batch: Transitions, rng, advantage):
        h, alpha = state.hyper, entropy_coef(state)
        sample = args.actor_q_coef != 0 or args.entropy_loss or (args.deterministic and args.actor_bc_coef != 0)

        def actor_loss(params):
            out = state.actor.apply_fn(params, batch.obs)
            action, log_prob = sample_action(args, out, rng) if sample else (None, None)
            loss = jnp.zeros(len(batch.obs))
            if args.actor_bc_coef != 0:
                weight = awr_weights(advantage, h["awr_temperature"], h["awr_exp_adv_clip"]) if args.use_awr else 1.0
                loss += h["actor_bc_coef"] * weight * bc_distance(args, out, action, batch.action)
            if args.actor_q_coef != 0:
                q = policy_q(args, state.critic_target if args.q_target_in_actor else state.critic.params, batch.obs, action)
                scale = jax.lax.stop_gradient(1 / (jnp.abs(q).mean() + 1e-7)) if args.normalize_q else 1.0
                loss -= h["actor_q_coef"] * scale * q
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
        # One update: the critic steps, the value step, one actor step, alpha, then the targets. Each step reads the
        # networks as the previous one left them; the value and the AWR weights read the target critics.
        rng_batch, rng_critic, rng_actor, rng_rollout, rng_model = jax.random.split(rng, 5)
        metrics, advantage = {}, None
        if args.model_based:
            state, metrics["rollout_nonfinite"] = jax.lax.cond(state.actor.step % args.rollout_interval == 0,
                                                               lambda s: rollout(args, s, data, rng_rollout), lambda s: (s, jnp.int32(0)), state)
            num_real = int(args.batch_size * args.real_ratio)
            batch = jax.tree.map(lambda *x: jnp.concatenate(x), sample_batch(data, num_real, rng_batch),
                                 sample_model_batch(state, args.batch_size - num_real, rng_model))
        else:
            batch = sample_batch(data, args.batch_size, rng_batch)
        if uses_critic(args):
            keys = rng_critic[None] if args.critic_updates_per_step == 1 else jax.random.split(rng_critic, args.critic_updates_per_step)
            state, critic_loss = jax.lax.scan(lambda s, k: update_critic(s, batch, k), state, keys)
            metrics["critic_loss"] = critic_loss.mean()
        if uses_value(args):
            state, metrics["value_loss"], advantage = update_value(state, batch)
        state, metrics["actor_loss"], log_prob = update_actor(state, batch, rng_actor, advantage)
        if args.entropy_loss:
            state = update_alpha(state, jax.lax.stop_gradient(log_prob))
            metrics.update(entropy=-log_prob, alpha=state.alpha.apply_fn(state.alpha.params))
        polyak = lambda online, target: optax.incremental_update(online, target, state.hyper["polyak_step"])
        if args.target_actor:
            state = state._replace(actor_target=polyak(state.actor.params, state.actor_target))
        if uses_critic(args):
            state = state._replace(critic_target=polyak(state.critic.params, state.critic_target))
        return state, metrics

    return train_step


def make_act(args, action_dim: int):
    """Evaluation action in [-1, 1]: the deterministic actor's, a stochastic one's (squashed) mean with
    --deterministic_eval True, else a policy sample drawn with the key."""
    actor = build_actor(args, action_dim)
    if args.deterministic:
        return jax.jit(lambda params, obs, rng: actor.apply(params, obs))
    if args.deterministic_eval:
        squash = (lambda m: m) if args.tanh_mean else jnp.tanh
        return jax.jit(lambda params, obs, rng: squash(actor.apply(params, obs)[0]))
    return jax.jit(lambda params, obs, rng: sample_action(args, actor.apply(params, obs), rng)[0])


# ============================================================ shared: data ============
LOCAL_NAMESPACE = "unifloral-local"  # datasets built by unifloral_kit.datasets.build (never official ids)
MUJOCO, ADROIT = ("hopper", "halfcheetah", "walker2d"), ("pen", "door", "hammer", "relocate")
D4RL_TO_MINARI = {  # D4RL-style names -> Minari ids (docs/datasets.md)
    **{f"{e}-{lvl}": f"mujoco/{e}/{lvl}-v0" for e in MUJOCO for lvl in ("medium", "expert")},
    **{f"{e}-medium-expert": (f"mujoco/{e}/medium-v0", f"mujoco/{e}/expert-v0") for e in MUJOCO},  # D4RL's: concatenated
    **{f"{e}-{lvl}": f"{LOCAL_NAMESPACE}/{e}/{lvl}-v0" for e in MUJOCO for lvl in ("random", "medium-replay")},  # local only
    **{f"{e}-{lvl}": f"D4RL/{e}/{lvl}-v2" for e in ADROIT for lvl in ("human", "cloned", "expert")},
    **{f"kitchen-{lvl}": f"D4RL/kitchen/{lvl}-v2" for lvl in ("complete", "partial", "mixed")},
    **{f"maze2d-{lvl}": f"D4RL/pointmaze/{lvl}-v2" for lvl in ("umaze", "medium", "large")},
    **{f"antmaze-{lvl}": f"D4RL/antmaze/{lvl}-v1"
       for lvl in ("umaze", "umaze-diverse", "medium-play", "medium-diverse", "large-play", "large-diverse")},
}


class Transitions(NamedTuple):
    obs: np.ndarray
    action: np.ndarray  # rescaled to [-1, 1] from the action space's bounds
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray  # true terminations only: a time-limit truncation still bootstraps
    next_action: np.ndarray  # dataset action at next_obs (an episode's last step repeats its own)
    timestep: np.ndarray  # step index within its episode (0 at each reset)


class DatasetInfo(NamedTuple):
    dataset_id: str  # Minari id ("a+b" when several are concatenated)
    env_spec: gym.envs.registration.EnvSpec  # evaluation environment, recovered from the dataset
    action_low: np.ndarray
    action_high: np.ndarray
    ref_min_score: float | None  # None: scores are reported unnormalised
    ref_max_score: float | None
    episode_returns: np.ndarray  # one per episode; transitions are stored episode after episode


def flatten_obs(obs) -> np.ndarray:
    """Batch of observations -> (batch, dim). Dicts: keys in sorted order at every level."""
    if isinstance(obs, dict):
        return np.concatenate([flatten_obs(obs[k]) for k in sorted(obs)], axis=-1)
    return np.asarray(obs, np.float32).reshape(len(obs), -1)


def dataset_error(name: str, reason: str, hint: str = "") -> SystemExit:
    close = difflib.get_close_matches(name, [*D4RL_TO_MINARI, *minari.list_local_datasets()], n=3, cutoff=0.6)
    close_msg = f" Did you mean: {', '.join(close)}?" if close and name not in close else ""
    return SystemExit(f"error: dataset '{name}': {reason}.{close_msg} {hint}".strip())


def open_minari(dataset_id: str, name: str) -> minari.MinariDataset:
    """Local copy, else a local build (our namespace) or a download through minari."""
    with contextlib.suppress(FileNotFoundError):
        return minari.load_dataset(dataset_id)
    if "/" not in dataset_id:  # neither an alias nor a namespaced Minari id
        raise dataset_error(name, "unknown dataset name (not a D4RL-style alias, not a Minari id)",
                            "Names: docs/datasets.md; ids: `minari list remote`.")
    if dataset_id.startswith(LOCAL_NAMESPACE + "/"):  # the builder makes it offline from saved weights, or says why not
        out = subprocess.run([sys.executable, "-m", "unifloral_kit.datasets.build", "--dataset_id", dataset_id],
                             cwd=Path(__file__).resolve().parents[1], stderr=subprocess.PIPE, text=True)
        if out.returncode:
            raise dataset_error(name, (out.stderr.strip().splitlines() or ["the local builder failed"])[-1].removeprefix("error: "))
        return minari.load_dataset(dataset_id)
    offline = f"Offline: copy it into $MINARI_DATASETS_PATH ({minari.storage.get_dataset_path()}) or build a stand-in: python -m unifloral_kit.datasets.build --help."
    try:  # fail in seconds, not after minutes of retries, when there is no network
        socket.create_connection(("huggingface.co", 443), timeout=5).close()
    except OSError as e:
        raise dataset_error(name, f"Minari id '{dataset_id}' is not local and cannot be downloaded (no network: {e})", offline)
    try:
        minari.download_dataset(dataset_id)
    except Exception as e:  # minari raises ValueError/ImportError/connection errors
        raise dataset_error(name, f"download of Minari id '{dataset_id}' failed ({type(e).__name__}: {e})", offline)
    return minari.load_dataset(dataset_id)


def episodes_to_transitions(ds: minari.MinariDataset, low, high) -> Transitions:
    parts = []
    for ep in ds.iterate_episodes():
        obs, n = flatten_obs(ep.observations), len(ep.rewards)
        action = np.clip(2 * (np.asarray(ep.actions, np.float32).reshape(n, -1) - low) / (high - low) - 1, -1, 1)
        if len(obs) != n + 1 or len(action) != n or len(ep.terminations) != n:
            raise SystemExit(f"error: dataset '{ds.id}' episode {ep.id}: mismatched lengths (obs {len(obs)}, "
                             f"actions {len(action)}, rewards {n}, terminations {len(ep.terminations)})")
        parts.append((obs[:-1], action, ep.rewards, obs[1:], ep.terminations, np.concatenate([action[1:], action[-1:]]), np.arange(n)))
    data = Transitions(*(np.concatenate(x).astype(np.float32) for x in zip(*parts)))
    if bad := [f"{field} has {(~np.isfinite(x)).sum()} NaN/inf values" for field, x in zip(data._fields, data) if not np.isfinite(x).all()]:
        raise SystemExit(f"error: dataset '{ds.id}': " + "; ".join(bad))
    return data, np.array([np.sum(p[2], dtype=np.float64) for p in parts])


def load_dataset(name: str) -> tuple[Transitions, DatasetInfo]:
    ids = D4RL_TO_MINARI.get(name, name)
    ids = (ids,) if isinstance(ids, str) else ids
    datasets = [open_minari(i, name) for i in ids]
    try:
        env = datasets[0].recover_environment(eval_env=True)
    except Exception as e:
        spec = datasets[0].spec.env_spec
        package = str(spec.entry_point).split(".")[0].split(":")[0].replace("_", "-") if spec else "?"
        raise SystemExit(f"error: dataset '{datasets[0].id}': evaluation environment '{spec.id if spec else 'unknown'}' "
                         f"cannot be built ({type(e).__name__}: {e}); it needs the package '{package}' (pip install {package}).")
    if env.spec.id.startswith("AdroitHand") and ROBOTICS_NOTICE.getvalue():
        print(ROBOTICS_NOTICE.getvalue().strip(), file=sys.stderr)
    space, obs_dim = datasets[0].action_space, gym.spaces.flatdim(env.observation_space)
    env.close()
    parts = [episodes_to_transitions(ds, space.low, space.high) for ds in datasets]
    data = Transitions(*(np.concatenate(x) for x in zip(*[p[0] for p in parts])))
    if obs_dim != data.obs.shape[1]:
        raise SystemExit(f"error: dataset '{name}': observations have {data.obs.shape[1]} dims, env {env.spec.id} has {obs_dim}")
    refs = [datasets[0].storage.metadata.get(f"ref_{k}_score") for k in ("min", "max")]
    return data, DatasetInfo("+".join(ids), env.spec, space.low, space.high, *refs, np.concatenate([p[1] for p in parts]))


def normalised_score(returns: np.ndarray, info: DatasetInfo) -> np.ndarray | None:
    """D4RL score: 100 * (return - ref_min) / (ref_max - ref_min); None without reference scores."""
    lo, hi = info.ref_min_score, info.ref_max_score
    return None if lo is None or hi is None else 100 * (np.asarray(returns) - lo) / (hi - lo)


def sample_batch(data: Transitions, batch_size: int, rng) -> Transitions:
    idx = jax.random.randint(rng, (batch_size,), 0, data.obs.shape[0])
    return jax.tree.map(lambda x: x[idx], data)
# ============================================================ end shared: data ========


# ============================================================ shared: evaluation ======
def make_envs(info: DatasetInfo, n: int, backend: str, num_episodes: int):
    """n evaluation environments stepped together: in this process (sync), or one subprocess each (async), started from
    a fork server so that no worker inherits JAX's threads. auto: async for evaluations of 100 episodes or more on more
    than 2 cores (starting the workers costs seconds, paid back only by long evaluations)."""
    fns = [functools.partial(gym.make, info.env_spec)] * n  # picklable by reference, wherever this file was loaded from
    if backend == "async" or (backend == "auto" and (os.cpu_count() or 1) > 2 and num_episodes >= 100):
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP, context="forkserver")
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def evaluate(act, actor_params, obs_mean, obs_std, info: DatasetInfo, num_episodes: int, num_workers: int, seed: int,
             backend: str = "sync"):
    """Exactly `num_episodes` complete episodes, each worker running a fixed quota (no short-episode bias).
    The seed fixes the resets and the key stream of act(params, obs, key) (stochastic policies sample with it)."""
    n, rng = min(num_workers, num_episodes), jax.random.PRNGKey(seed)
    quota = np.full(n, num_episodes // n) + (np.arange(n) < num_episodes % n)
    envs = make_envs(info, n, backend, num_episodes)
    obs, _ = envs.reset(seed=[seed + i for i in range(n)])
    returns, running, t = [[] for _ in range(n)], np.zeros(n), 0
    while any(len(r) < q for r, q in zip(returns, quota)):
        keys = np.asarray(jax.random.split(jax.random.fold_in(rng, t), 1024)) if t % 1024 == 0 else keys  # ~0.1 ms a split
        action = np.clip(np.nan_to_num(np.asarray(act(actor_params, (flatten_obs(obs) - obs_mean) / obs_std, keys[t % 1024]))), -1, 1)
        t += 1
        obs, reward, terminated, truncated, _ = envs.step(info.action_low + (action + 1) * (info.action_high - info.action_low) / 2)
        running += reward
        for i in np.flatnonzero(terminated | truncated):
            if len(returns[i]) < quota[i]:
                returns[i].append(running[i])
            running[i] = 0.0
    envs.close()
    return np.concatenate([np.asarray(r, np.float64) for r in returns])
# ============================================================ end shared: evaluation ==


# ============================================================ shared: results =========
def check_args(args):
    """Fail in one line, before anything compiles."""
    problems = [f"--{k} must be positive (got {getattr(args, k)})" for k in
                ("num_updates", "eval_interval", "eval_episodes", "eval_workers", "eval_final_episodes", "batch_size", "num_policies")
                if getattr(args, k) <= 0]
    if not problems and args.num_updates % args.eval_interval:
        problems.append(f"--num_updates ({args.num_updates}) must be a multiple of --eval_interval ({args.eval_interval})")
    try:
        Path(args.results_dir).mkdir(parents=True, exist_ok=True)
        (probe := Path(args.results_dir) / f".write-test-{uuid.uuid4().hex}").touch()
        probe.unlink()
    except OSError as e:
        problems.append(f"--results_dir {args.results_dir} is not writable ({e.strerror})")
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def write_record(args, info: DatasetInfo, returns, params, wall_time: float, history: list, run_id: str,
                 diverged_at: int | None) -> Path:
    """One self-describing .npz per run, written atomically, never replacing another run's file."""
    scores = normalised_score(returns, info)
    meta = {"format": "unifloral-record-v1", "algorithm": ALGORITHM, "dataset": info.dataset_id,
            "dataset_arg": args.dataset, "group": args.group, "run_id": run_id, "args": asdict(args),
            "env_id": info.env_spec.id, "normalised": scores is not None, "ref_min_score": info.ref_min_score,
            "ref_max_score": info.ref_max_score, "num_episodes": len(returns), "mean_return": float(np.mean(returns)),
            "mean_score": None if scores is None else float(np.mean(scores)), "wall_time_s": wall_time,
            "history": history, "diverged": diverged_at is not None, "diverged_at": diverged_at}
    arrays = {"returns": np.asarray(returns), **({} if scores is None else {"scores": scores}),
              **{f"params/{k}": np.asarray(v) for k, v in flatten_dict(jax.device_get(params), sep="/").items()}}
    tmp, final = Path(args.results_dir) / f".{run_id}.tmp", Path(args.results_dir) / f"{run_id}.npz"
    with open(tmp, "wb") as f:
        np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.link(tmp, final)  # fails rather than overwrite an existing record
    os.unlink(tmp)
    return final


def make_logger(args):
    """(log(metrics, step), finish(summary)); both do nothing unless --wandb True."""
    if not args.wandb:
        return (lambda metrics, step: None), (lambda summary: None)
    import wandb
    run = wandb.init(project=args.wandb_project, entity=args.wandb_entity, group=args.group,
                     mode=args.wandb_mode, config={"algorithm": ALGORITHM, **asdict(args)})
    return (lambda metrics, step: run.log(metrics, step=step)), (lambda summary: (run.summary.update(summary), run.finish()))


RESUME_ARGS = ("resume", "resume_id", "checkpoint_interval_s")  # may differ between a run and its continuation


def run_args(args, varied: dict) -> dict:
    """What a continuation must repeat: the arguments (less RESUME_ARGS) and the packed policies' listed values."""
    return {**{k: v for k, v in json.loads(json.dumps(asdict(args), default=list)).items() if k not in RESUME_ARGS},
            **({"listed": json.loads(json.dumps(varied))} if varied else {})}


def checkpoint_path(args, run_id: str) -> Path:
    return Path(args.results_dir) / ".inprogress" / run_id / "checkpoint.msgpack"


def save_checkpoint(args, varied: dict, run_id: str, state, meta: dict):
    """The full training state and the run so far, atomically: temporary file, fsync, then rename over the last one."""
    path = checkpoint_path(args, run_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = serialization.msgpack_serialize({"meta": json.dumps({"algorithm": ALGORITHM, "args": run_args(args, varied), **meta}),
                                            "state": serialization.to_state_dict(jax.device_get(state))})
    with open(path.with_suffix(".tmp"), "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path.with_suffix(".tmp"), path)


def load_checkpoint(args, varied: dict, run_id: str, template):
    """(state, meta) of an unfinished run, refused in one line when corrupt or made with other arguments."""
    path = checkpoint_path(args, run_id)
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        meta, state = json.loads(raw["meta"]), serialization.from_state_dict(template, raw["state"])
    except Exception as e:  # missing, truncated, or not a checkpoint of this method
        raise SystemExit(f"error: checkpoint {path} is missing or unreadable ({type(e).__name__}: {str(e)[:120]}); "
                         f"start a new run without --resume_id")
    theirs, mine = meta["args"], run_args(args, varied)
    if diff := [f"{k}={theirs.get(k)!r}" for k in sorted(theirs.keys() | mine.keys()) if theirs.get(k) != mine.get(k)]:
        raise SystemExit(f"error: run {run_id} was started with other arguments ({', '.join(diff[:4])}); "
                         f"resume it with those, or start a new run")
    return jax.device_put(state), meta


def restore_signals(handlers: dict):
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


def resumable_run(args, varied: dict) -> str | None:
    """--resume_id, or with --resume True the newest unfinished run of this method with the same arguments."""
    if args.resume_id or not args.resume:
        return args.resume_id
    for path in sorted(Path(args.results_dir).glob(".inprogress/*/checkpoint.msgpack"), key=os.path.getmtime, reverse=True):
        with contextlib.suppress(Exception):
            meta = json.loads(serialization.msgpack_restore(path.read_bytes())["meta"])
            if meta["algorithm"] == ALGORITHM and meta["args"] == run_args(args, varied):
                return path.parent.name
    return None
# ============================================================ end shared: results =====


# ============================================================ shared: training loop ===
ALGORITHM = Path(__file__).stem


def listed_values(argv: list[str]) -> tuple[list[str], dict]:
    """Comma lists out of the command line (--td3_alpha 1.0,2.5,4.0: one value per packed policy; the first stays for
    the CLI). Only float settings and the seed can differ between the policies of one program."""
    types, argv, varied = {f.name: f.type for f in fields(Args)}, list(argv), {}
    for j, (flag, value) in enumerate(zip(argv[:-1], argv[1:])):
        name = flag[2:]
        if flag.startswith("--") and "," in value and (types.get(name) is float or name == "seed"):
            varied[name], argv[j + 1] = [types[name](v) for v in value.split(",")], value.split(",")[0]
        elif flag.startswith("--") and "," in value and types.get(name) in (int, bool):
            raise SystemExit(f"error: --{name} cannot differ between the policies of one program (it sets array shapes "
                             f"or the program's structure); run them as separate programs")
    return argv, varied


def policy_args(args, varied: dict) -> list:
    """Each packed policy's Args, as its own single run would have them: seed + i (or the listed seed) and the i-th
    value of every listed setting."""
    n, bad = args.num_policies, [k for k in varied if "lr" in k.split("_")]
    if bad or any(len(v) != n for v in varied.values()):
        raise SystemExit(f"error: --{bad[0]} cannot differ between packed policies (learning rates are built into the "
                         f"optimiser)" if bad else f"error: --num_policies {n}: every listed setting needs {n} values "
                         f"({', '.join(f'--{k} has {len(v)}' for k, v in varied.items())})")
    return [replace(args, num_policies=1, **{"seed": args.seed + i, **{k: v[i] for k, v in varied.items()}}) for i in range(n)]


def main(args, varied: dict | None = None):
    """Train, evaluate and write the record. With --num_policies N: N policies in one compiled program (vmapped), each
    writing the record of its own single run; `varied` maps settings to their N values. Returns the record path(s)."""
    check_args(args)
    runs, varied = policy_args(args, varied or {}), varied or {}
    data, info = load_dataset(args.dataset)
    obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
    obs_mean = data.obs.mean(0) if args.normalize_obs else np.zeros(obs_dim, np.float32)
    obs_std = data.obs.std(0) + 1e-3 if args.normalize_obs else np.ones(obs_dim, np.float32)
    data = jax.device_put(data._replace(obs=(data.obs - obs_mean) / obs_std, next_obs=(data.next_obs - obs_mean) / obs_std))
    print(f"[{ALGORITHM}] {info.dataset_id}: {len(data.obs)} transitions, {len(info.episode_returns)} episodes, "
          f"eval env {info.env_spec.id}, scores {'normalised' if info.ref_min_score is not None else 'UNNORMALISED (no ref scores)'}"
          + (f"; {len(runs)} policies in one program ({', '.join(f'{k} {v}' for k, v in varied.items())})" if len(runs) > 1 else ""))
    loggers, keys = [make_logger(a) for a in runs], [jax.random.split(jax.random.PRNGKey(a.seed)) for a in runs]
    states, acts = [create_state(a, obs_dim, action_dim, k[0]) for a, k in zip(runs, keys)], [make_act(a, action_dim) for a in runs]
    packed, rng_train, treedef = len(runs) > 1, jnp.stack([k[1] for k in keys]), jax.tree.structure(states[0])
    # A leading policy axis on every leaf but the step counts (the same for all, so a lax.cond on them stays a branch
    # under vmap); the static parts (optimisers, modules) are the first policy's, the same for all.
    batched = [str(path[-1]) != ".step" for path, _ in jax.tree_util.tree_flatten_with_path(states[0])[0]]
    axes, leaves = jax.tree.unflatten(treedef, [0 if b else None for b in batched]), list(zip(*map(jax.tree.leaves, states)))
    state = jax.tree.unflatten(treedef, [jnp.stack(x) if b else x[0] for b, x in zip(batched, leaves)]) if packed else states[0]

    def policy(tree, i):  # policy i's part of the state or of the metrics
        mask = batched if jax.tree.structure(tree) == treedef else [True] * len(jax.tree.leaves(tree))
        return jax.tree.unflatten(jax.tree.structure(tree), [x[i] if b else x for x, b in zip(jax.tree.leaves(tree), mask)]) if packed else tree
    traced = {k: jnp.asarray(v, jnp.float32) for k, v in varied.items() if k != "seed"}
    run_id, first, histories, elapsed, diverged = resumable_run(args, varied), 1, [[] for _ in runs], 0.0, [None] * len(runs)
    if run_id:
        state, meta = load_checkpoint(args, varied, run_id, state)
        first, histories, elapsed, diverged = meta["chunk"] + 1, meta["history"], meta["elapsed_s"], meta["diverged"]
        print(f"[{ALGORITHM}] resuming run {run_id} after update {meta['chunk'] * args.eval_interval}", flush=True)
    run_id = run_id or f"{ALGORITHM}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}"
    run_ids = [run_id] + [f"{run_id}-{i}" for i in range(1, len(runs))]

    @jax.jit
    def train_chunk(state, data, rng, traced):  # eval_interval updates in one compiled call; data is an argument, not a constant
        def train(state, rng, traced):  # listed settings are traced values: one program serves every policy's
            return jax.lax.scan(make_train_step(replace(args, **traced), data), state, jax.random.split(rng, args.eval_interval))
        return jax.vmap(train, in_axes=(axes, 0, 0), out_axes=(axes, 0))(state, rng, traced) if packed else train(state, rng[0], traced)

    try:  # a listed setting the program branches on, or sizes arrays by, cannot be traced: say so before training
        traced and train_chunk.lower(state, data, jnp.stack([k[1] for k in keys]), traced)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError):
        raise SystemExit(f"error: {', '.join(f'--{k}' for k in traced)}: one of these decides the program's structure or an "
                         f"array's size, so it cannot differ between packed policies; run separate programs") from None
    @jax.jit
    def finite_params(state):  # per policy, on the device: are the trained networks and their optimisers finite? (not a buffer or a model)
        trained = [(t.params, t.opt_state) for t in jax.tree.leaves(state, is_leaf=lambda x: isinstance(x, TrainState)) if isinstance(t, TrainState)]
        return jnp.stack([jnp.isfinite(x).reshape(len(runs) if packed else 1, -1).all(1) for x in jax.tree.leaves(trained)]).all(0)

    start, train_time, num_chunks, saved = time.time(), 0.0, args.num_updates // args.eval_interval, time.time()
    stop = []  # SIGINT / SIGTERM: checkpoint at the end of the chunk being trained, then exit
    handlers = {s: signal.signal(s, lambda sig, _: stop.append(sig)) for s in (signal.SIGINT, signal.SIGTERM)}
    for chunk in range(first, num_chunks + 1):
        t0, last_finite = time.time(), state
        state, metrics = jax.block_until_ready(train_chunk(state, data, jax.vmap(jax.random.fold_in, (0, None))(rng_train, chunk), traced))
        train_time, finite = train_time + time.time() - t0, np.asarray(finite_params(state))
        for i in [i for i, d in enumerate(diverged) if d is None]:
            m, tag = policy(metrics, i), f" policy {i} (seed {runs[i].seed})" if packed else ""
            if bad := [k for k, v in m.items() if not np.isfinite(v).all()] or ([] if finite[i] else ["a parameter or optimiser moment"]):
                nonfinite = [np.argmax(~np.isfinite(m[k])) for k in bad if k in m] or [args.eval_interval - 1]
                diverged[i] = (chunk - 1) * args.eval_interval + int(min(nonfinite)) + 1
                print(f"[{ALGORITHM}]{tag} diverged: {bad[0]} is not finite at update {diverged[i]}; evaluating the last finite "
                      f"parameters (update {(chunk - 1) * args.eval_interval})", flush=True)
        if frozen := [i for i, d in enumerate(diverged) if d is not None]:  # a diverged policy keeps its last finite state
            state = jax.tree.unflatten(treedef, [x.at[np.array(frozen)].set(y[np.array(frozen)]) if b else x for x, y, b in zip(
                jax.tree.leaves(state), jax.tree.leaves(last_finite), batched)]) if packed else last_finite
        if len(frozen) == len(runs):
            break
        for i in [i for i, d in enumerate(diverged) if d is None]:
            returns = evaluate(acts[i], policy(state, i).actor.params, obs_mean, obs_std, info, args.eval_episodes, args.eval_workers,
                               runs[i].seed * 100_003 + chunk, args.eval_backend)
            scores, done, tag = normalised_score(returns, info), chunk * args.eval_interval, f" policy {i}" if packed else ""
            score_msg = f"score {scores.mean():6.1f}" if scores is not None else "score unnormalised"
            rate = (chunk - first + 1) * args.eval_interval / train_time
            print(f"[{ALGORITHM}]{tag} {done}/{args.num_updates} updates | {score_msg} | return {returns.mean():8.1f} | {rate:7.0f} "
                  f"updates/s | ETA {(time.time() - start) / (chunk - first + 1) * (num_chunks - chunk) / 60:5.1f} min", flush=True)
            histories[i].append({"updates": done, "eval/return": float(returns.mean()),
                                 **({} if scores is None else {"eval/score": float(scores.mean())}),
                                 **{k: float(np.nanmean(v)) for k, v in policy(metrics, i).items()}})
            loggers[i][0](histories[i][-1], done)
        if stop or time.time() - saved >= args.checkpoint_interval_s:
            save_checkpoint(args, varied, run_id, state, {"chunk": chunk, "history": histories, "elapsed_s": elapsed + time.time() - start,
                                                          "diverged": diverged})
            saved = time.time()
        if stop:
            restore_signals(handlers)
            raise SystemExit(f"[{ALGORITHM}] interrupted after update {chunk * args.eval_interval}; checkpoint saved. Continue with "
                             f"the same arguments plus --resume_id {run_id} (or --resume True)")
    restore_signals(handlers)
    paths = []
    for i, run in enumerate(runs):
        params = policy(state, i).actor.params
        returns = evaluate(acts[i], params, obs_mean, obs_std, info, args.eval_final_episodes, args.eval_workers, run.seed * 100_003,
                           args.eval_backend)
        paths.append(write_record(run, info, returns, {"actor": params, "obs_mean": obs_mean, "obs_std": obs_std},
                                  elapsed + time.time() - start, histories[i], run_ids[i], diverged[i]))
        scores = normalised_score(returns, info)
        final = {"final/return": float(returns.mean()), **({} if scores is None else {"final/score": float(scores.mean())})}
        print(f"[{ALGORITHM}]{f' policy {i}' if packed else ''} final: {len(returns)} episodes, " + ", ".join(
            f"mean {k[6:]} {v:.1f}" for k, v in final.items()) + ("" if scores is not None else " (unnormalised)") + f"; record: {paths[-1]}")
        loggers[i][1]({**final, "record": str(paths[-1])})
    shutil.rmtree(checkpoint_path(args, run_id).parent, ignore_errors=True)  # the records are written: nothing to resume
    return paths if packed else paths[0]


if __name__ == "__main__":
    argv, varied = listed_values(sys.argv[1:])
    main(tyro.cli(Args, args=argv, config=(tyro.conf.FlagConversionOff,), use_underscores=True), varied)
# ============================================================ end shared: training loop
