"""EDAC (An et al., 2021): SAC-N plus a term that diversifies the critics' action-gradients.

    python algorithms/edac.py --dataset hopper-medium --num_updates 3000000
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


@dataclass
class Args:
    # --- Experiment ---
    seed: int = 0  # seeds initialisation, batch sampling and evaluation (resets and action noise)
    dataset: str = "unifloral-local/hopper/medium-v0"  # Minari id or D4RL-style name; default is the embedded local stand-in
    num_updates: int = 3_000_000  # gradient updates in total (a multiple of eval_interval)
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
    lr: float = 3e-4  # Adam learning rate
    batch_size: int = 256  # transitions per update
    gamma: float = 0.99  # discount factor
    polyak_step: float = 0.005  # target network update rate (tau)
    # --- EDAC ---
    hidden_dims: tuple[int, ...] = (256, 256, 256)  # actor and critic hidden layer widths
    num_critics: int = 10  # N: critics in the ensemble
    init_entropy_coef: float = 1.0  # initial alpha (learned, target entropy -|A|)
    deterministic_eval: bool = False  # evaluate tanh(mean) instead of a policy sample (the paper evaluates a sample)
    eta: float = 1.0  # weight of the ensemble-diversity term


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def uniform(scale: float):
    """U(-scale, scale): the output-layer initialisation of the released code and CORL."""
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -scale, scale)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: returns the pre-tanh mean and log-std."""
    action_dim: int
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h, bias_init=nn.initializers.constant(0.1))(x))
        head = lambda: nn.Dense(self.action_dim, kernel_init=uniform(1e-3), bias_init=uniform(1e-3))
        log_std = jnp.clip(head()(x), LOG_STD_MIN, LOG_STD_MAX)
        return head()(x), log_std


def sample_action(apply_fn, params, obs, rng, num: int | None = None):
    """Reparameterised tanh-Gaussian sample and its log-probability (SAC, appendix C); `num` draws per state if given."""
    mean, log_std = apply_fn(params, obs)
    pre_tanh = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape if num is None else (num, *mean.shape))
    log_prob = (-0.5 * ((pre_tanh - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
    log_prob -= (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)  # tanh change of variables
    return jnp.tanh(pre_tanh), log_prob


class EntropyCoef(nn.Module):
    init_value: float

    @nn.compact
    def __call__(self):
        return jnp.exp(self.param("log_alpha", lambda _: jnp.log(jnp.asarray(self.init_value))))


class Critic(nn.Module):
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        for h in self.hidden_dims:
            x = nn.relu(nn.Dense(h, bias_init=nn.initializers.constant(0.1))(x))
        return nn.Dense(1, kernel_init=uniform(3e-3), bias_init=uniform(3e-3))(x).squeeze(-1)


class Ensemble(nn.Module):
    """`num` independent critics evaluated in one vmapped call: output (num, batch)."""
    hidden_dims: tuple[int, ...]
    num: int = 2

    @nn.compact
    def __call__(self, obs, action):
        vmapped = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=(None, 0 if action.ndim == 3 else None), out_axes=0, axis_size=self.num)
        return vmapped(self.hidden_dims)(obs, action)


class State(NamedTuple):
    actor: TrainState
    critic: TrainState
    critic_target: dict
    alpha: TrainState


def create_state(args, obs_dim: int, action_dim: int, rng) -> State:
    actor, critic = Actor(action_dim, args.hidden_dims), Ensemble(args.hidden_dims, args.num_critics)
    rng_actor, rng_critic = jax.random.split(rng)
    actor_params = actor.init(rng_actor, jnp.zeros((1, obs_dim)))
    critic_params = critic.init(rng_critic, jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim)))
    alpha = EntropyCoef(args.init_entropy_coef)
    return State(TrainState.create(apply_fn=actor.apply, params=actor_params, tx=optax.adam(args.lr, eps=1e-5)),
                 TrainState.create(apply_fn=critic.apply, params=critic_params, tx=optax.adam(args.lr, eps=1e-5)),
                 critic_params, TrainState.create(apply_fn=alpha.apply, params=alpha.init(rng), tx=optax.adam(args.lr, eps=1e-5)))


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


def make_train_step(args, data):
    target_entropy = -data.action.shape[1]

    def update_critic(state: State, batch: Transitions, rng):
        # Soft Bellman target with the minimum over the N target critics (SAC-N, eq. 3).
        next_action, next_log_prob = sample_action(state.actor.apply_fn, state.actor.params, batch.next_obs, rng)
        next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)
        next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob
        target = batch.reward + args.gamma * (1 - batch.done) * next_q

        def critic_loss(params):
            q, grads = critic_action_gradients(state.critic.apply_fn, params, batch.obs, batch.action, args.num_critics)
            return ((q - target) ** 2).mean(1).sum() + args.eta * ensemble_diversity(grads)  # Bellman error + eq. 4

        loss, grads = jax.value_and_grad(critic_loss)(state.critic.params)
        critic = state.critic.apply_gradients(grads=grads)
        return state._replace(critic=critic, critic_target=optax.incremental_update(
            critic.params, state.critic_target, args.polyak_step)), loss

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
        return state, {"critic_loss": critic_loss, "actor_loss": actor_loss, "entropy": -log_prob,
                       "alpha": state.alpha.apply_fn(state.alpha.params)}

    return train_step


def make_act(args, action_dim: int):
    """Evaluation action in [-1, 1]: a policy sample drawn with the key, or tanh(mean) with --deterministic_eval True."""
    actor = Actor(action_dim, args.hidden_dims)
    if args.deterministic_eval:
        return jax.jit(lambda params, obs, rng: jnp.tanh(actor.apply(params, obs)[0]))
    return jax.jit(lambda params, obs, rng: sample_action(actor.apply, params, obs, rng)[0])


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
