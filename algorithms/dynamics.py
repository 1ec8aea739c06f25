"""Probabilistic ensemble world model (PETS/MBPO, as MOPO trains it): each member predicts the
change in observation and the reward as a diagonal Gaussian of (obs, action). MOPO, MOReL, COMBO and
Unifloral's model-based configs load the checkpoint it writes (results/dynamics/<dataset>-<time>),
and keep their model rollouts in its RolloutBuffer.
"""

import functools
import json
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import flax.linen as nn
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from flax import struct
from flax.training.train_state import TrainState

from unifloral_kit.checkpoints import FORMAT_VERSION, format_1_notice, newest_checkpoint
from unifloral_kit.checkpoints import read_header, read_payload, write_checkpoint
from unifloral_kit.data import D4RL_TO_MINARI, Transitions, load_dataset


@dataclass
class Args:
    # --- Experiment ---
    seed: int = 0  # seeds initialisation, the holdout split and minibatch order
    dataset: str = "unifloral-local/hopper/medium-v0"  # Minari id, D4RL-style name or local build
    results_dir: str = "results"  # the checkpoint goes to <results_dir>/dynamics/
    checkpoint: str | None = None  # write the checkpoint here instead
    overwrite: bool = False  # replace an existing file at --checkpoint (never done otherwise)
    # --- Model ---
    num_members: int = 7  # ensemble members, trained together
    num_elites: int = 5  # members with the lowest holdout error; the methods sample from these
    num_layers: int = 4  # hidden layers per member
    layer_size: int = 200  # hidden width
    activation: Literal["relu", "swish"] = "relu"  # relu: the released file's; swish: MBPO/MOPO's
    standardise: bool = False  # standardised inputs and targets (MBPO); False: raw units (released)
    logvar_bounds: Literal["shared", "member"] = "shared"  # one learned pair (released), or each's
    disagreement_reward: bool = True  # MOReL's disagreement with the reward column (released)
    termination: Literal["env", "released"] = "env"  # released: termination_fns.py's, by name
    transitions: Literal["episode", "released"] = "episode"  # released: D4RL's qlearning rows
    # --- Optimisation ---
    lr: float = 1e-3  # AdamW learning rate
    weight_decay: float = 2.5e-5  # AdamW weight decay
    batch_size: int = 256  # transitions per member per step
    logvar_bound_coef: float = 0.01  # penalty on sum(max_logvar - min_logvar): tight learned bounds
    holdout_ratio: float = 0.2  # transitions held out to pick the elites (and to stop early)
    num_epochs: int = 400  # epochs (an upper bound with --patience)
    patience: int = 0  # 0: all epochs, the last one's weights and elites (released); N: MBPO's
    member_order: Literal["shared", "own"] = "shared"  # one minibatch order (released), or each's
    min_improvement: float = 0.01  # relative improvement that counts (MBPO: 1%)
    holdout_units: Literal["raw", "standardised"] = "raw"  # holdout error for elites and stopping


class Member(nn.Module):
    """One member: (obs, action) -> mean and log-variance of (delta obs, reward), both in raw or
    standardised units, the log-variance softly bounded by learned limits (PETS, appendix A.1)."""

    out_dim: int
    num_layers: int
    layer_size: int
    activation: str

    @nn.compact
    def __call__(self, x):
        for _ in range(self.num_layers):
            x = nn.Dense(self.layer_size)(x)
            x = nn.swish(x) if self.activation == "swish" else nn.relu(x)
        mean, logvar = jnp.split(nn.Dense(2 * self.out_dim)(x), 2, axis=-1)
        max_logvar = self.param("max_logvar", nn.initializers.constant(0.5), (self.out_dim,))
        min_logvar = self.param("min_logvar", nn.initializers.constant(-10.0), (self.out_dim,))
        logvar = max_logvar - nn.softplus(max_logvar - logvar)
        return mean, min_logvar + nn.softplus(logvar - min_logvar)


@struct.dataclass
class WorldModel:
    """The elites of a trained ensemble, ready to step: a pytree (it travels inside a method's
    training state)."""

    params: dict  # member parameters stacked on a leading axis (elites only)
    in_mean: jax.Array  # input normalisation: (obs, action)
    in_std: jax.Array
    out_mean: jax.Array  # target normalisation: (delta obs, reward)
    out_std: jax.Array
    mean_disagreement: jax.Array  # MOReL: the dataset's mean of max_ij |delta_i - delta_j|
    max_disagreement: jax.Array  # and its maximum (MOReL's own code)
    cross_disagreement: jax.Array  # the released statistic: max over elites and rows (reward too)
    min_reward: jax.Array  # the dataset's smallest reward
    member: Member = struct.field(pytree_node=False)
    termination: str = struct.field(pytree_node=False)  # JSON of the rule (see termination_rule)
    disagreement_reward: bool = struct.field(pytree_node=False)

    def predict(self, obs, action):
        """Every elite's Gaussian for the same inputs, in data units: mean and std, (elites, batch,
        obs_dim + 1), the last column the reward."""
        x = (jnp.concatenate([obs, action], -1) - self.in_mean) / self.in_std
        mean, logvar = jax.vmap(self.member.apply, in_axes=(0, None))(self.params, x)
        return mean * self.out_std + self.out_mean, jnp.exp(0.5 * logvar) * self.out_std

    def terminated(self, next_obs):
        return terminated(json.loads(self.termination), next_obs)

    def statistic(self, name: str):
        """MOReL's threshold unit: the dataset's mean or maximum disagreement, or the released."""
        named = {"mean": self.mean_disagreement, "max": self.max_disagreement}
        return named.get(name, self.cross_disagreement)

    @staticmethod
    def uncertainty(mean, std, penalty_type: str):
        """MOPO's u(s, a), (elites, batch, obs_dim + 1) -> (batch,). max_std: the largest norm of an
        elite's predicted std, reward included (MOPO's paper, the released code; the configs' eta
        ranges were tuned for it). ensemble_std: the norm of the elites' std of the predicted mean
        state change (the unified paper's equation)."""
        if penalty_type == "max_std":
            return jnp.linalg.norm(std, axis=-1).max(0)
        return jnp.linalg.norm(mean[..., :-1].std(0), axis=-1)

    def disagreement(self, means):
        """MOReL's discrepancy: the largest distance between two elites' predicted state changes for
        the same input (and rewards, with disagreement_reward: the released file's), (elites, batch,
        obs_dim + 1) -> (batch,)."""
        delta = means if self.disagreement_reward else means[..., :-1]
        return jnp.linalg.norm(delta[:, None] - delta[None, :], axis=-1).max((0, 1))


class RolloutBuffer(NamedTuple):
    """Model rollouts, one slot per rollout batch, each holding its stored transitions first and
    zeros after them. fifo: the oldest slot is rewritten and only stored rows are sampled.
    released: the released code's buffer, zeros at first, every write to the last slot
    (`concat(old[:-n], new[:n])`), every row sampled, the zero rows too."""

    data: Transitions  # (slots, rows, ...)
    sizes: jax.Array  # transitions per slot that sampling reads (released: every row)
    released: jax.Array  # the released buffer (a boolean)

    @classmethod
    def create(cls, args, obs_dim: int, action_dim: int):
        """--model_retain_epochs slots of --rollout_batch_size x --rollout_length rows."""
        slots, rows = args.model_retain_epochs, args.rollout_batch_size * args.rollout_length
        shapes = ((obs_dim,), (action_dim,), (), (obs_dim,), (), (action_dim,), ())  # the fields
        data = Transitions(*(jnp.zeros((slots, rows, *s)) for s in shapes))
        released = jnp.asarray(args.rollout_buffer == "released")
        return cls(data, jnp.full(slots, jnp.where(released, rows, 0), jnp.int32), released)

    def write(self, batch_index, new: Transitions, stored):
        """The `stored` rows of `new` (both (steps, batch, ...)), stored ones first, into slot
        batch_index mod slots (released: always the last slot)."""
        first = jnp.argsort(~stored.reshape(-1), stable=True)
        slots, rows_per_slot = self.data.obs.shape[:2]
        slot = jnp.where(self.released, slots - 1, batch_index % slots)

        def rows(x):
            x = jnp.where(stored.reshape(*stored.shape, *[1] * (x.ndim - 2)), x, 0)
            return x.reshape(-1, *x.shape[2:])[first]

        data = jax.tree.map(lambda b, x: b.at[slot].set(rows(x)), self.data, new)
        size = jnp.where(self.released, rows_per_slot, stored.sum())
        return RolloutBuffer(data, self.sizes.at[slot].set(size), self.released)

    def sample(self, batch_size: int, rng) -> Transitions:
        """Uniform over the stored transitions of every slot."""
        ends = jnp.cumsum(self.sizes)
        i = jax.random.randint(rng, (batch_size,), 0, ends[-1])
        slot = jnp.searchsorted(ends, i, side="right")
        return jax.tree.map(lambda x: x[slot, i - ends[slot] + self.sizes[slot]], self.data)


# The world model predicts no termination: a rollout ends where the environment's own health check
# would end it. Each rule mirrors gymnasium v5's check, with the ranges of the environment instance.
RULES = {"Hopper-v5": "hopper", "Walker2d-v5": "walker2d", "Ant-v5": "ant"}
RULES |= {"HalfCheetah-v5": "never", "InvertedPendulum-v5": "inverted_pendulum"}


# `--termination released`: the released termination_fns.py's rules, as parameters of ours (z at 0,
# the angle at 1), each chosen by the first name in its order that the dataset id contains
# ("antmaze" takes Ant's). None: a rule not kept here (Humanoid's, Maze2d's, Pen's).
INF, NEVER, CHEETAH = float("inf"), {"name": "never"}, [-100.0, 100.0]
RELEASED = {
    "halfcheetahvel": NEVER,
    "halfcheetah": dict(name="walker2d", z_range=CHEETAH, angle_range=CHEETAH, state_range=CHEETAH),
    # `abs` of a boolean: only the upper bound of next_obs[1:] is checked
    "hopper": dict(
        name="hopper", z_range=[0.7, INF], angle_range=[-0.2, 0.2], state_range=[-INF, 100]
    ),
    **dict.fromkeys(["antangle", "ant"], dict(name="ant", z_range=[0.2, 1.0])),
    "walker2d": dict(name="walker2d", z_range=[0.8, 2.0], angle_range=[-1, 1], state_range=CHEETAH),
    **dict.fromkeys(["point2denv", "point2dwallenv", "pendulum"], NEVER),
    **dict.fromkeys(["humanoid", "maze2d", "pen"], None),
    **dict.fromkeys(["door", "relocate", "kitchen"], NEVER),
}


def termination_rule(env_spec, released_for: str | None = None) -> dict:
    """The rule for this exact environment id, as JSON-able parameters; others are refused. With
    released_for (a dataset id): the released file's rule for that name."""
    if released_for is not None:
        match = next((name for name in RELEASED if name in released_for.lower()), None)
        if RELEASED.get(match) is None:
            kept = ", ".join(k for k, v in RELEASED.items() if v)
            raise SystemExit(
                f"error: --termination released has no rule for '{released_for}' "
                f"(termination_fns.py's rule for it: {match}); the rules kept: {kept}"
            )
        return {**RELEASED[match], "z_index": 0, "released": match, "env_id": env_spec.id}
    if env_spec.id not in RULES:
        raise SystemExit(
            f"error: no termination rule for environment '{env_spec.id}' (the world model does not "
            f"predict termination); supported: {', '.join(RULES)}"
        )
    env = gym.make(env_spec).unwrapped
    name, rule = RULES[env_spec.id], {"env_id": env_spec.id}
    if name in ("hopper", "walker2d", "ant") and not env._terminate_when_unhealthy:
        name = "never"
    if name in ("hopper", "walker2d", "ant"):  # observation: qpos[1:] or qpos[2:] (without x, y)
        excluded = env._exclude_current_positions_from_observation
        rule.update(z_index=(0 if excluded else 1 + (name == "ant")), z_range=env._healthy_z_range)
    if name in ("hopper", "walker2d"):  # then the torso angle; Hopper: every obs[z_index + 1:]
        rule.update(angle_range=env._healthy_angle_range)
        rule.update(state_range=getattr(env, "_healthy_state_range", None))
    env.close()
    return {"name": name, **rule}


def terminated(rule: dict, next_obs):
    """Boolean per row of next_obs (jnp or np), as the environment's `terminated` after reaching
    it."""
    name = rule["name"]
    if name == "never":
        return jnp.zeros(next_obs.shape[:-1], bool)
    if name == "inverted_pendulum":  # InvertedPendulum-v5: not finite, or the pole beyond 0.2 rad
        return ~jnp.isfinite(next_obs).all(-1) | (jnp.abs(next_obs[..., 1]) > 0.2)
    z, (z_lo, z_hi) = next_obs[..., rule["z_index"]], rule["z_range"]
    if name == "ant":  # Ant-v5: the state is finite and z within the closed range
        return ~(jnp.isfinite(next_obs).all(-1) & (z_lo <= z) & (z <= z_hi))
    angle, (a_lo, a_hi) = next_obs[..., rule["z_index"] + 1], rule["angle_range"]
    healthy = (z_lo < z) & (z < z_hi) & (a_lo < angle) & (angle < a_hi)
    if rule["state_range"] is not None:  # Hopper-v5: every element after z inside the open range
        s_lo, s_hi = rule["state_range"]
        state = next_obs[..., rule["z_index"] + 1 :]
        healthy &= ((s_lo < state) & (state < s_hi)).all(-1)
    return ~healthy


# ---------------------------------------------------------------- training
def tie_bounds(params):
    """Every member reads the members' mean log-variance bounds: one shared pair (the copies start
    equal and get equal gradients, so they stay equal)."""
    p = dict(params["params"])
    for name in ("max_logvar", "min_logvar"):
        p[name] = jnp.broadcast_to(p[name].mean(0), p[name].shape)
    return {**params, "params": p}


def gaussian_nll(params, member: Member, x, y, bound_coef: float, shared: bool = False):
    """Per-member Gaussian negative log-likelihood on normalised targets (mean over batch and
    dimensions), plus the log-variance bound penalty; x, y: (members, batch, dim). Returns the
    summed loss and the per-member terms. Shared bounds: each copy's gradient is 1 / members of the
    released file's gradient for its one pair (the summed likelihoods' plus the penalty's)."""
    params = tie_bounds(params) if shared else params
    mean, logvar = jax.vmap(member.apply)(params, x)
    nll = (((mean - y) ** 2) * jnp.exp(-logvar) + logvar).mean((1, 2))
    bounds = (params["params"]["max_logvar"] - params["params"]["min_logvar"]).sum(-1)
    penalty = bound_coef * (bounds.mean() if shared else bounds.sum())
    return nll.sum() + penalty, nll


def make_epoch(args, member: Member, num_train: int):
    """One pass over the training split for every member, all in one random order (released) or each
    in its own: one compiled lax.scan. The split is an argument, not a constant compiled in."""
    num_batches = max(num_train // args.batch_size, 1)
    size = min(num_batches * args.batch_size, num_train)

    @jax.jit
    def epoch(state: TrainState, train_x, train_y, rng):
        keys = jax.random.split(rng, args.num_members)
        keys = keys if args.member_order == "own" else jnp.stack([rng] * args.num_members)
        order = jax.vmap(lambda k: jax.random.permutation(k, len(train_x))[:size])(keys)
        # (batches, members, batch)
        batches = order.reshape(args.num_members, num_batches, -1).swapaxes(0, 1)

        def step(state, idx):
            shared = args.logvar_bounds == "shared"
            loss = jax.value_and_grad(gaussian_nll, has_aux=True)
            x, y = train_x[idx], train_y[idx]
            (_, nll), grads = loss(state.params, member, x, y, args.logvar_bound_coef, shared)
            return state.apply_gradients(grads=grads), nll

        state, nll = jax.lax.scan(step, state, batches)
        return state, nll.mean(0)

    return epoch


def make_holdout_error(member: Member, x, y, chunk: int = 8192, scale=None):
    """Each member's mean squared error of its predicted mean on the holdout split, in normalised
    units, or in the targets' own units with `scale` (their std: the released file's and MBPO's): a
    function of the parameters, with the split padded to whole chunks and passed to the compiled
    program as arguments."""
    weight = jnp.ones(y.shape[1]) if scale is None else jnp.asarray(scale) ** 2
    pad = -len(x) % chunk
    xs, ys = (jnp.pad(a, ((0, pad), (0, 0))).reshape(-1, chunk, a.shape[1]) for a in (x, y))
    mask = (jnp.arange(len(x) + pad) < len(x)).reshape(-1, chunk)

    @jax.jit
    def error(params, xs, ys, mask):
        def chunk_error(args):
            xc, yc, mc = args
            mean, _ = jax.vmap(member.apply, in_axes=(0, None))(params, xc)
            return ((((mean - yc) ** 2) * weight).mean(-1) * mc).sum(-1)

        return jax.lax.map(chunk_error, (xs, ys, mask)).sum(0) / mask.sum()

    return lambda params: error(params, xs, ys, mask)


def largest_distance(points, chunk: int = 256) -> float:
    """The exact largest distance between two rows of `points` (n, d). A distance to the row
    farthest from the centroid c is a lower bound L; a pair farther apart than L has both rows
    beyond L - max_r |r - c| from c, so only those rows are compared pairwise."""
    points = np.asarray(points, np.float64)
    radius = np.linalg.norm(points - points.mean(0), axis=1)
    lower = np.linalg.norm(points - points[radius.argmax()], axis=1).max()
    near_edge = points[radius >= lower - radius.max()]
    squared = (near_edge**2).sum(1)
    for i in range(0, len(near_edge), chunk):
        block = squared[i : i + chunk, None] + squared - 2 * near_edge[i : i + chunk] @ near_edge.T
        lower = max(lower, np.sqrt(max(block.max(), 0.0)))
    return float(lower)


def released_rows(num_rows: int, seed: int):
    """The rows of the released statistic: a random floor(N / 500) x 500 of them, 500,000 at most
    (the released file's batches of 500, at most 1,000), drawn with `seed`."""
    return np.random.default_rng(seed).permutation(num_rows)[: min(num_rows // 500, 1000) * 500]


def dataset_statistics(model: WorldModel, data, seed: int = 0, chunk: int = 8192):
    """MOReL's units: the mean and maximum disagreement over the dataset, the released statistic
    (the largest distance between any elite's predicted (delta obs, reward) for one row and any
    elite's for another, over released_rows; 0 with none, as the released file) and the
    dataset's smallest reward."""
    predict = jax.jit(lambda model, obs, action: model.predict(obs, action)[0])
    starts = range(0, len(data.obs), chunk)
    means = [predict(model, data.obs[i : i + chunk], data.action[i : i + chunk]) for i in starts]
    disagreement = np.concatenate([np.asarray(model.disagreement(m)) for m in means])
    rows = np.concatenate([np.asarray(m) for m in means], 1)[:, released_rows(len(data.obs), seed)]
    cross = largest_distance(rows.reshape(-1, rows.shape[-1])) if rows.size else 0.0
    return float(disagreement.mean()), float(disagreement.max()), cross, float(data.reward.min())


def keep_better(better, new, old, shared: bool):
    """Each member's parameters from `new` where it improved, else from `old`; shared log-variance
    bounds, one pair for every member, always from `new`."""
    kept = jax.tree.map(
        lambda n, o: jnp.where(better.reshape(-1, *[1] * (n.ndim - 1)), n, o), new, old
    )
    if shared:
        bounds = {k: new["params"][k] for k in ("max_logvar", "min_logvar")}
        kept = {**kept, "params": {**kept["params"], **bounds}}
    return kept


def train(args, data):
    """(all members' parameters, normalisation, holdout errors, elites, epochs run). patience 0:
    every epoch, the last epoch's weights and elites (released). Otherwise early stopping on the
    holdout error: each member keeps its best snapshot, and training stops when no member has
    improved by min_improvement for `patience` epochs (MBPO)."""
    x = np.concatenate([data.obs, data.action], 1)
    y = np.concatenate([data.next_obs - data.obs, data.reward[:, None]], 1)
    perm = np.random.default_rng(args.seed).permutation(len(x))
    num_holdout = max(int(args.holdout_ratio * len(x)), 1)
    hold = perm[:num_holdout]
    tr = perm[num_holdout:]
    norm = {"in_mean": x[tr].mean(0), "in_std": x[tr].std(0) + 1e-6}
    norm.update(out_mean=y[tr].mean(0), out_std=y[tr].std(0) + 1e-6)
    if not args.standardise:  # raw units: the log-variance bounds are in the targets' own units
        norm = {k: np.zeros_like(v) if "mean" in k else np.ones_like(v) for k, v in norm.items()}
    nx = (x - norm["in_mean"]) / norm["in_std"]
    ny = (y - norm["out_mean"]) / norm["out_std"]
    member = Member(y.shape[1], args.num_layers, args.layer_size, args.activation)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.num_members)
    params = jax.vmap(member.init, in_axes=(0, None))(keys, jnp.zeros((1, x.shape[1])))
    tx = optax.adamw(args.lr, eps=1e-5, weight_decay=args.weight_decay)
    state = TrainState.create(apply_fn=None, params=params, tx=tx)
    epoch = make_epoch(args, member, len(tr))
    train_x = jnp.asarray(nx[tr])
    train_y = jnp.asarray(ny[tr])
    scale = norm["out_std"] if args.holdout_units == "raw" else None
    holdout_error = make_holdout_error(member, nx[hold], ny[hold], scale=scale)
    best_params = params
    best = np.asarray(holdout_error(params))
    print(
        f"[dynamics] {len(tr)} training and {len(hold)} holdout transitions, {args.num_members} "
        f"members of {args.num_layers}x{args.layer_size} ({args.activation}, "
        f"{'standardised' if args.standardise else 'raw'} units); initial holdout "
        f"error {best.mean():.4f}"
    )
    keep = jax.jit(functools.partial(keep_better, shared=args.logvar_bounds == "shared"))
    start = time.time()
    since_improved = 0
    for i in range(1, args.num_epochs + 1):
        rng = jax.random.fold_in(jax.random.PRNGKey(args.seed + 1), i)
        state, nll = epoch(state, train_x, train_y, rng)
        error = np.asarray(holdout_error(state.params))
        better = ((best - error) / best > args.min_improvement) | (args.patience == 0)
        best_params = keep(better, state.params, best_params)
        best = np.where(better, error, best)
        since_improved = 0 if better.any() else since_improved + 1
        rate = i / (time.time() - start)
        elites = sorted(np.argsort(best)[: args.num_elites].tolist())
        print(
            f"[dynamics] epoch {i}/{args.num_epochs} | train nll {float(nll.mean()):8.4f} | "
            f"holdout error {error.mean():.4f} (best {best.mean():.4f}) | elites {elites} | "
            f"{rate:.2f} epochs/s | ETA {(args.num_epochs - i) / rate / 60:5.1f} min at most"
        )
        if args.patience and since_improved >= args.patience:
            print(
                f"[dynamics] stopping: no member improved by {args.min_improvement:.0%} in "
                f"{args.patience} epochs"
            )
            break
    elites = np.sort(np.argsort(best)[: args.num_elites])
    return jax.device_get(best_params), norm, best, elites, i


# ---------------------------------------------------------------- checkpoint
def resolve_dataset_id(name: str) -> str:
    """The Minari id(s) a --dataset names, as DatasetInfo.dataset_id writes them."""
    ids = D4RL_TO_MINARI.get(name, name)
    return "+".join((ids,) if isinstance(ids, str) else ids)


def load_world_model(
    path: str | None, results_dir: str, dataset: str, obs_dim: int, action_dim: int, **needs
):
    """The checkpoint at `path` (default: the newest for this dataset under
    <results_dir>/dynamics/), checked against the dataset and its dimensions; every refusal is one
    line. A format-1 file loads with one notice, and is refused with `released_statistic=True`."""
    dataset_id = resolve_dataset_id(dataset)
    path = Path(path) if path else newest_checkpoint(results_dir, dataset_id)
    header, blob = read_header(path)
    if header["format"] == 1:
        print(format_1_notice(path, header, needs.get("released_statistic", False)))
    this_run = {"dataset_id": dataset_id, "obs_dim": obs_dim, "action_dim": action_dim}
    mismatch = [
        f"{k} {header[k]!r} (this run: {v!r})" for k, v in this_run.items() if header[k] != v
    ]
    if mismatch:
        raise SystemExit(
            f"error: dynamics checkpoint {path} was trained for another dataset: "
            f"{'; '.join(mismatch)}"
        )
    member, elites = Member(obs_dim + 1, *header["member"]), np.asarray(header["elites"])
    keys = jax.random.split(jax.random.PRNGKey(0), header["num_members"])
    template = jax.vmap(member.init, in_axes=(0, None))(keys, jnp.zeros((1, obs_dim + action_dim)))
    shapes = [(obs_dim + action_dim,)] * 2 + [(obs_dim + 1,)] * 2
    params, norm = read_payload(path, blob, template, shapes)
    print(f"[dynamics] loaded {path}: elites {header['elites']} of {header['num_members']} members")
    names = ("mean_disagreement", "max_disagreement", "cross_disagreement", "min_reward")
    stats = [header.get(k, np.nan) for k in names]
    elite_params = jax.tree.map(lambda p: jnp.asarray(p[elites]), params)
    model = WorldModel(
        elite_params,
        *map(jnp.asarray, norm),
        *(jnp.asarray(x, jnp.float32) for x in stats),
        member,
        json.dumps(header["termination"]),
        bool(header.get("disagreement_reward", False)),  # absent (format 1): before the choice
    )
    if not set(names) <= set(header):  # format 1 before every statistic was recorded: measure them
        print("[dynamics] the checkpoint predates the recorded disagreement statistics; measuring")
        measured = dataset_statistics(model, load_dataset(dataset)[0])
        model = model.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in zip(names, measured)})
    return model


def load_for(args, obs_dim: int, action_dim: int) -> WorldModel:
    """A model-based method's world model (its --dynamics, or the newest for its dataset), after
    refusing in one line the rollout settings no program could run."""
    sizes = ("rollout_interval", "rollout_batch_size", "rollout_length", "model_retain_epochs")
    bad = [f"--{k} must be positive" for k in sizes if getattr(args, k) <= 0]
    if not 0 < int(args.batch_size * args.real_ratio) < args.batch_size:
        bad.append(
            f"--real_ratio {args.real_ratio} of --batch_size {args.batch_size} must give at least "
            "1 real and 1 model row"
        )
    if args.normalize_obs:
        bad.append("--normalize_obs True is not supported (the world model steps raw observations)")
    if bad:
        raise SystemExit("error: " + "; ".join(bad))
    released = getattr(args, "threshold_stat", None) == "released"  # MOReL's: the rows recorded
    paths = (args.dynamics, args.results_dir, args.dataset)
    return load_world_model(*paths, obs_dim, action_dim, released_statistic=released)


def check_args(args):
    sizes = ("num_members", "num_elites", "num_layers", "layer_size", "batch_size", "num_epochs")
    problems = [
        f"--{k} must be positive (got {getattr(args, k)})" for k in sizes if getattr(args, k) <= 0
    ]
    if args.num_elites > args.num_members:
        problems.append(
            f"--num_elites ({args.num_elites}) cannot exceed --num_members ({args.num_members})"
        )
    if args.num_elites < 2:  # one elite has no spread: MOPO's and MOReL's terms would be 0
        problems.append(f"--num_elites must be at least 2 (got {args.num_elites})")
    if args.patience < 0:  # 0: no early stopping
        problems.append(f"--patience must be 0 or positive (got {args.patience})")
    if not 0 < args.holdout_ratio < 1:
        problems.append(f"--holdout_ratio must be in (0, 1) (got {args.holdout_ratio})")
    if args.checkpoint and Path(args.checkpoint).exists() and not args.overwrite:
        problems.append(
            f"--checkpoint {args.checkpoint} exists (pass --overwrite True to replace it)"
        )
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def main(args) -> Path:
    check_args(args)
    data, info = load_dataset(args.dataset, args.transitions)
    released_for = info.dataset_id if args.termination == "released" else None
    rule = termination_rule(info.env_spec, released_for)  # refuses a dataset without one, at once
    print(
        f"[dynamics] {info.dataset_id}: {len(data.obs)} transitions ({args.transitions}), "
        f"termination {rule}"
    )
    start = time.time()
    params, norm, errors, elites, epochs = train(args, data)
    member = Member(data.obs.shape[1] + 1, args.num_layers, args.layer_size, args.activation)
    zeros = (jnp.zeros(()),) * 4  # the statistics, measured with this model next
    norm_arrays = (jnp.asarray(norm[k]) for k in norm)
    elite_params = jax.tree.map(lambda p: p[elites], params)
    model = WorldModel(elite_params, *norm_arrays, *zeros, member, "", args.disagreement_reward)
    statistics = dataset_statistics(model, data, args.seed)
    names = ("mean_disagreement", "max_disagreement", "cross_disagreement", "min_reward")
    header = {
        "format": FORMAT_VERSION,
        "dataset_id": info.dataset_id,
        "obs_dim": data.obs.shape[1],
        "action_dim": data.action.shape[1],
        "termination": rule,
        "num_members": args.num_members,
        "elites": elites.tolist(),
        "holdout_errors": errors.tolist(),
        "member": [args.num_layers, args.layer_size, args.activation],
        "disagreement_reward": args.disagreement_reward,
        "transitions": args.transitions,
        "statistic_rows": len(released_rows(len(data.obs), args.seed)),
        **dict(zip(names, statistics)),
        "epochs": epochs,
        "train_time_s": time.time() - start,
        "args": asdict(args),
    }
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"{info.dataset_id.replace('/', '__')}-{stamp}-{uuid.uuid4().hex[:6]}"
    path = Path(args.checkpoint or Path(args.results_dir, "dynamics", f"{name}.dynamics"))
    write_checkpoint(path, header, {"params": params, **norm}, args.overwrite)
    print(
        f"[dynamics] {epochs} epochs in {time.time() - start:.0f} s; elites {elites.tolist()} "
        f"(holdout error {errors[elites].mean():.4f}); mean disagreement {statistics[0]:.4f}; "
        f"checkpoint: {path}"
    )
    return path


if __name__ == "__main__":
    main(tyro.cli(Args, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
