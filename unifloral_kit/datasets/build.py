"""Build local Minari datasets for any Box-observation continuous-control gymnasium env.

D4RL's recipe (Fu et al., 2020, sec. 5): train an online SAC behaviour policy; keep a
"medium" snapshot at about one third of the expert's return and the final policy as the
expert; then write random, medium, expert, medium-replay (the replay buffer up to the
medium snapshot) and medium-expert (medium + expert) with minari's own writer, under the
namespace `unifloral-local/`, which no official Minari dataset uses.

    python -m unifloral_kit.datasets.build --env_id Hopper-v5 --total_steps 150000
    python -m unifloral_kit.datasets.build --from_weights unifloral_kit/datasets/weights/hopper-v5
    --levels medium

Scores of these datasets are normalised with their own reference returns (uniform-random
policy and our expert, 100 episodes each), so they are not comparable with D4RL's.
"""

import contextlib
import copy
import dataclasses
import fcntl
import json
import re
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import flax.serialization
import gymnasium as gym
import jax
import numpy as np
import tyro

from unifloral_kit.datasets.sac import SAC, ReplayBuffer

LOCAL_NAMESPACE = "unifloral-local"
LEVELS = ("random", "medium", "expert", "medium-replay", "medium-expert")
KNOWN_ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}


# The behaviour policies the package ships (the embedded dataset's), found from the package itself,
# so the builder finds them from any working folder.
WEIGHTS = Path(__file__).resolve().parent / "weights"


@dataclass
class Args:
    env_id: str = "Hopper-v5"  # gymnasium environment with Box observations and actions
    seed: int = 0  # seeds SAC, the environments and the collection
    total_steps: int = 150_000  # SAC environment steps (the expert is the final policy)
    learning_starts: int = 5_000  # uniform-random steps before the first SAC update
    eval_every: int = 5_000  # steps between snapshot evaluations
    eval_episodes: int = 5  # episodes per snapshot evaluation
    steps_per_dataset: int = 100_000  # transitions per level (whole episodes, so a little more)
    ref_episodes: int = 100  # episodes for ref_min_score (random) and ref_max_score (expert)
    levels: tuple[str, ...] = LEVELS  # datasets to write
    from_weights: str | None = None  # folder of saved behaviour policies: collect without training
    weights_dir: str = str(WEIGHTS)  # where behaviour policies are found and trained ones saved
    version: int = 0  # dataset version suffix (-v0)
    overwrite: bool = False  # replace existing local datasets of the same id
    dataset_id: str | None = (
        None  # build just this local id from the saved weights, offline (what method files ask for)
    )


def env_name(env_id: str) -> str:
    """'Hopper-v5' -> 'hopper' (the env part of a Minari id)."""
    return env_id.split("-v")[0].lower().replace("_", "")


def dataset_id(env_id: str, level: str, version: int = 0) -> str:
    return f"{LOCAL_NAMESPACE}/{env_name(env_id)}/{level}-v{version}"


def weights_folder(root: str, env_id: str) -> Path:
    return Path(root) / env_id.lower()


# ----------------------------------------------------------------------------- collection
def stack(items):
    """List of steps -> array, or nested dict of arrays for dict observations."""
    if isinstance(items[0], dict):
        return {k: stack([x[k] for x in items]) for k in items[0]}
    return np.asarray(items)


def rollout_episodes(env, policy, min_steps: int, seed: int, label: str | None = None):
    """Whole episodes from `policy(obs, rng) -> action` until at least `min_steps` transitions."""
    rng = np.random.default_rng(seed)
    episodes, total, first, start, shown = [], 0, True, time.time(), 0
    while total < min_steps:
        obs, _ = env.reset(seed=seed if first else None)
        obs, first = copy.deepcopy(obs), False
        ep = {
            "observations": [obs],
            "actions": [],
            "rewards": [],
            "terminations": [],
            "truncations": [],
        }
        while True:
            action = np.asarray(policy(obs, rng), dtype=env.action_space.dtype)
            obs, reward, terminated, truncated, _ = env.step(action)
            obs = copy.deepcopy(obs)  # some envs (FrankaKitchen) reuse their observation arrays
            for k, v in zip(
                ("observations", "actions", "rewards", "terminations", "truncations"),
                (obs, action, reward, terminated, truncated),
            ):
                ep[k].append(v)
            if terminated or truncated:
                break
        episodes.append({k: stack(v) for k, v in ep.items()})
        total += len(ep["rewards"])
        if label and total - shown >= 20_000 and total < min_steps:
            shown, rate = total, total / (time.time() - start)
            print(
                f"[build] {label}: {total}/{min_steps} steps, mean return "
                f"{np.mean([e['rewards'].sum() for e in episodes]):.1f}, {rate:.0f} steps/s, "
                f"ETA {(min_steps - total) / rate:.0f} s",
                flush=True,
            )
    return episodes


def episode_returns(env, policy, num_episodes: int, seed: int) -> np.ndarray:
    """Undiscounted returns of `num_episodes` episodes with seeded resets."""
    rng, out = np.random.default_rng(seed), []
    for i in range(num_episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(np.asarray(policy(obs, rng), env.action_space.dtype))
            ret, done = ret + float(r), term or trunc
        out.append(ret)
    return np.asarray(out)


def buffer_episodes(buffer, end: int):
    """Split the first `end` replay-buffer transitions into episodes (the last one is cut:
    truncated)."""
    stops = np.flatnonzero(buffer.terminated[:end].astype(bool) | buffer.truncated[:end])
    bounds = list(stops + 1) + ([end] if not len(stops) or stops[-1] + 1 != end else [])
    episodes, start = [], 0
    for stop in bounds:
        sl = slice(start, stop)
        trunc = buffer.truncated[sl].copy()
        trunc[-1] |= not buffer.terminated[stop - 1]
        episodes.append(
            {
                "observations": np.concatenate([buffer.obs[sl], buffer.next_obs[stop - 1 : stop]]),
                "actions": buffer.action[sl],
                "rewards": buffer.reward[sl],
                "terminations": buffer.terminated[sl].astype(bool),
                "truncations": trunc,
            }
        )
        start = stop
    return episodes


def write_dataset(
    dataset_id_: str,
    episodes,
    env_id: str,
    ref_min: float | None,
    ref_max: float | None,
    description: str,
    overwrite: bool = False,
    env_kwargs: dict | None = None,
):
    """Write episodes with minari's own writer (create_dataset_from_buffers)."""
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    if dataset_id_ in minari.list_local_datasets():
        if not overwrite:
            raise SystemExit(
                f"{dataset_id_} already exists locally; pass --overwrite to replace it."
            )
        minari.delete_dataset(dataset_id_)
    env = gym.make(env_id, **(env_kwargs or {}))
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=ep["observations"],
            actions=ep["actions"],
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
            infos={},
        )
        for i, ep in enumerate(episodes)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari warns about optional metadata (emails, permalinks)
        return minari.create_dataset_from_buffers(
            dataset_id=dataset_id_,
            buffer=buffers,
            env=env,
            eval_env=env.spec,
            algorithm_name="unifloral dataset_builder (SAC behaviour policy)",
            author="unifloral",
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            num_episodes_average_score=100,
            description=description,
        )


# ----------------------------------------------------------------------------- SAC training
def train_behaviour_policy(args: Args):
    env = gym.make(args.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    sac = SAC(obs_dim, act_dim)
    key = jax.random.PRNGKey(args.seed)
    key, k_init = jax.random.split(key)
    state = sac.init(k_init)
    buffer = ReplayBuffer(obs_dim, act_dim, args.total_steps)
    np_rng = np.random.default_rng(args.seed)
    env.action_space.seed(args.seed)
    eval_env = gym.make(args.env_id)
    obs, _ = env.reset(seed=args.seed)
    snapshots, start, ep_ret, last_eval = [], time.time(), 0.0, float("nan")
    for step in range(1, args.total_steps + 1):
        if step <= args.learning_starts:
            action = env.action_space.sample()
        else:
            key, k = jax.random.split(key)
            action = np.asarray(sac.act(state.actor, obs[None].astype(np.float32), k))[0]
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated, truncated)
        obs, ep_ret = next_obs, ep_ret + reward
        if terminated or truncated:
            obs, _, ep_ret = *env.reset(), 0.0
        if step > args.learning_starts:
            key, k = jax.random.split(key)
            state, _ = sac.update(state, buffer.sample(np_rng, 256), k)
        if step % args.eval_every == 0:
            actor = jax.device_get(state.actor)

            def policy(o, _rng, p=actor):
                return np.asarray(sac.act_deterministic(p, o[None].astype(np.float32)))[0]

            last_eval = float(
                episode_returns(eval_env, policy, args.eval_episodes, 10_000 + step).mean()
            )
            snapshots.append({"step": step, "return": last_eval, "params": actor})
            rate = step / (time.time() - start)
            print(
                f"[sac {args.env_id}] step {step}/{args.total_steps}  eval return "
                f"{last_eval:8.1f}  "
                f"{rate:6.0f} steps/s  ETA {(args.total_steps - step) / rate / 60:5.1f} min",
                flush=True,
            )
    return sac, snapshots, buffer, (args.total_steps / (time.time() - start))


def pick_medium(snapshots, expert_return: float):
    """Snapshot whose return is closest to one third of the expert's (D4RL's 'medium')."""
    return min(snapshots[:-1] or snapshots, key=lambda s: abs(s["return"] - expert_return / 3))


def save_weights(folder: Path, meta: dict, medium_params, expert_params):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "medium.msgpack").write_bytes(flax.serialization.to_bytes(medium_params))
    (folder / "expert.msgpack").write_bytes(flax.serialization.to_bytes(expert_params))
    (folder / "meta.json").write_text(json.dumps(meta, indent=1))


def load_weights(folder: Path):
    try:
        meta = json.loads((folder / "meta.json").read_text())
        sac = SAC(meta["obs_dim"], meta["action_dim"])
        template = sac.init(jax.random.PRNGKey(0)).actor
        params = {
            lvl: flax.serialization.from_bytes(template, (folder / f"{lvl}.msgpack").read_bytes())
            for lvl in ("medium", "expert")
        }
        shapes = jax.tree.map(np.shape, params["expert"]) == jax.tree.map(np.shape, template)
    except Exception as e:  # missing file, bad JSON, truncated msgpack, wrong tree
        raise SystemExit(
            f"error: behaviour-policy weights in {folder} are unreadable or do not match its "
            f"meta.json ({type(e).__name__}: {e}); rebuild them without --from_weights"
        )
    if not shapes:
        raise SystemExit(
            f"error: behaviour-policy weights in {folder} do not match the obs/action sizes in "
            "its meta.json"
        )
    return sac, meta, params


# ----------------------------------------------------------------------------- main
def from_dataset_id(args: Args) -> Args:
    """`unifloral-local/<env>/<level>-v<N>` -> the offline rebuild from the weights shipped for
    <env>, or a one-line reason."""
    match = re.fullmatch(rf"{LOCAL_NAMESPACE}/(\w+)/([\w-]+)-v(\d+)", args.dataset_id)
    if not match:
        raise SystemExit(
            f"error: '{args.dataset_id}' is not of the form "
            f"{LOCAL_NAMESPACE}/<env>/<level>-v<version>"
        )
    env, level, version = match.groups()
    weights = sorted(Path(args.weights_dir).glob(f"{env}-v*"))
    env_id = (
        json.loads((weights[-1] / "meta.json").read_text())["env_id"]
        if weights
        else KNOWN_ENV_IDS.get(env, "<env id>")
    )
    if not weights or level == "medium-replay":
        raise SystemExit(
            f"error: '{args.dataset_id}' is not in the local Minari root and no saved behaviour "
            "policy can "
            "make it; build it offline with: python -m unifloral_kit.datasets.build --env_id "
            f"{env_id} --levels {level}"
        )
    print(f"[build] {args.dataset_id} from {weights[-1]} (offline, no training)", flush=True)
    return dataclasses.replace(
        args, env_id=env_id, levels=(level,), version=int(version), from_weights=str(weights[-1])
    )


@contextlib.contextmanager
def exclusive(dataset_id_: str):
    """Held while one process builds a dataset id: a second process asking for it (two sweep workers
    on first use) waits here instead of building it again or failing on the first one's copy."""
    import minari

    root = Path(minari.storage.get_dataset_path())
    root.mkdir(parents=True, exist_ok=True)
    with open(root / f".{dataset_id_.replace('/', '__')}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def build(args: Args):
    if args.dataset_id:  # what a method file asks for: build it unless another process just has
        import minari

        with exclusive(args.dataset_id):
            if not args.overwrite and args.dataset_id in minari.list_local_datasets():
                print(
                    f"[build] {args.dataset_id} was built by another process meanwhile; using it",
                    flush=True,
                )
                return
            return build_levels(from_dataset_id(args))
    return build_levels(args)


def build_levels(args: Args):
    unknown = set(args.levels) - set(LEVELS)
    if unknown:
        raise SystemExit(f"unknown level(s) {sorted(unknown)}; choose from {LEVELS}")
    buffer = None
    if args.from_weights:
        folder = Path(args.from_weights)
        if not (folder / "meta.json").exists():
            raise SystemExit(
                f"no behaviour-policy weights at {folder} (expected meta.json, "
                "medium/expert.msgpack)"
            )
        sac, meta, params = load_weights(folder)
        if "medium-replay" in args.levels:
            raise SystemExit(
                "medium-replay needs SAC's replay buffer, which saved weights do not hold; "
                "drop it from --levels or train without --from_weights"
            )
        print(f"[build] behaviour policies from {folder} (no training)")
    else:
        sac, snapshots, buffer, sac_rate = train_behaviour_policy(args)
        expert = snapshots[-1]
        medium = pick_medium(snapshots, expert["return"])
        params = {"medium": medium["params"], "expert": expert["params"]}
        env = gym.make(args.env_id)
        t0 = time.time()

        def expert_policy(o, _rng):
            return np.asarray(sac.act_deterministic(params["expert"], o[None].astype(np.float32)))[
                0
            ]

        ref_max = float(episode_returns(env, expert_policy, args.ref_episodes, 20_000).mean())
        ref_min = float(
            episode_returns(
                env,
                lambda o, r: r.uniform(env.action_space.low, env.action_space.high),
                args.ref_episodes,
                30_000,
            ).mean()
        )
        meta = {
            "env_id": args.env_id,
            "seed": args.seed,
            "total_steps": args.total_steps,
            "obs_dim": sac.obs_dim,
            "action_dim": sac.action_dim,
            "medium_step": medium["step"],
            "medium_eval_return": medium["return"],
            "expert_eval_return": expert["return"],
            "ref_min_score": ref_min,
            "ref_max_score": ref_max,
            "ref_episodes": args.ref_episodes,
            "sac_steps_per_s": sac_rate,
            "curve": [(s["step"], s["return"]) for s in snapshots],
        }
        folder = weights_folder(args.weights_dir, args.env_id)
        save_weights(folder, meta, params["medium"], params["expert"])
        print(
            f"[build] saved behaviour policies to {folder}; ref scores ({ref_min:.1f}, "
            f"{ref_max:.1f}) in {time.time() - t0:.0f}s"
        )

    env_id = meta["env_id"]
    env = gym.make(env_id)

    def random_policy(o, r):
        return r.uniform(env.action_space.low, env.action_space.high)

    ref = (meta["ref_min_score"], meta["ref_max_score"])
    collected = {}

    def stochastic(level, seed):
        key = jax.random.PRNGKey(seed)

        def policy(o, _rng):
            nonlocal key
            key, action = sac.split_and_act(params[level], o[None].astype(np.float32), key)
            return np.asarray(action)[0]  # indexed on the host: a JAX index is a dispatch

        return policy

    def collect(level):
        """Seeds depend on the level only, so medium-expert is exactly medium + expert."""
        if level not in collected:
            seed = args.seed + 100 + LEVELS.index(level)
            if level == "random":
                collected[level] = rollout_episodes(
                    env, random_policy, args.steps_per_dataset, seed, level
                )
            elif level in ("medium", "expert"):
                collected[level] = rollout_episodes(
                    env, stochastic(level, seed), args.steps_per_dataset, seed, level
                )
            elif level == "medium-expert":
                collected[level] = collect("medium") + collect("expert")
            else:  # medium-replay: everything SAC saw up to the medium snapshot
                collected[level] = buffer_episodes(buffer, meta["medium_step"])
        return collected[level]

    for level in args.levels:
        t0 = time.time()
        eps = collect(level)
        steps = sum(len(e["rewards"]) for e in eps)
        did = dataset_id(env_id, level, args.version)
        write_dataset(
            did,
            eps,
            env_id,
            *ref,
            overwrite=args.overwrite,
            description=f"Local stand-in built by unifloral's dataset_builder ({level}, SAC seed "
            f"{meta['seed']}); NOT the official Minari/D4RL dataset, scores not comparable.",
        )
        ep_ret = np.mean([e["rewards"].sum() for e in eps])
        print(
            f"[build] wrote {did}: {len(eps)} episodes, {steps} steps, mean return {ep_ret:.1f}, "
            f"{steps / (time.time() - t0):.0f} steps/s",
            flush=True,
        )


if __name__ == "__main__":
    build(tyro.cli(Args))
