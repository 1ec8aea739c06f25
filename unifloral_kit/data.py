"""The dataset loader every method file calls: `data, info = load_dataset(name, transitions)`.

`name` is a D4RL-style name (`hopper-medium`, `pen-human`, `antmaze-large-diverse`, ...), a Minari
id (`mujoco/hopper/medium-v0`, downloaded on first use) or a local build (`unifloral-local/...`,
made offline from saved behaviour policies). What a method sees:

    data  Transitions of float32 numpy arrays, episode after episode: obs, action (rescaled to
          [-1, 1]), reward, next_obs, done (true terminations only: a time-limit truncation
          still bootstraps), next_action, timestep. Dict observations are flattened with keys
          in sorted order at every level. transitions "released" gives D4RL's
          qlearning_dataset rows instead, as the released files train on (qlearning_transitions).
    info  DatasetInfo: the Minari id, the evaluation environment's spec, the action bounds,
          the reference scores (None: unnormalised) and every episode's return;
          `info.make_envs(n)` builds n evaluation environments that take [-1, 1] actions and
          return flat observations, and `info.score(returns)` normalises returns.

Every failure (an unknown name, no network, a broken environment, NaN in the data) is one
line naming the dataset, why, and the way on.
"""

import contextlib
import difflib
import io
import socket
import subprocess
import sys
from typing import NamedTuple

import gymnasium as gym
import jax
import minari
import numpy as np

from unifloral_kit.eval_envs import Episodes, EvalEnvs

# The evaluation's blocks of 1024 step keys rely on partitionable threefry (key i of a split into
# n keys is the same for every n > i): set where every method file imports, whatever
# JAX_THREEFRY_PARTITIONABLE says.
jax.config.update("jax_threefry_partitionable", True)

# gymnasium-robotics prints a notice about Adroit's rewards on import: shown for Adroit datasets
# only.
with contextlib.redirect_stderr(io.StringIO()) as ROBOTICS_NOTICE:
    import gymnasium_robotics  # noqa: F401 (registers the robotics environments)

LOCAL_NAMESPACE = (
    "unifloral-local"  # datasets built by unifloral_kit.datasets.build (never official ids)
)
MUJOCO = ("hopper", "halfcheetah", "walker2d")
ADROIT = ("pen", "door", "hammer", "relocate")
ANTMAZE = ("umaze", "umaze-diverse", "medium-play", "medium-diverse", "large-play", "large-diverse")
D4RL_TO_MINARI = {  # D4RL-style names -> Minari ids (docs/datasets.md)
    **{f"{e}-{lvl}": f"mujoco/{e}/{lvl}-v0" for e in MUJOCO for lvl in ("medium", "expert")},
    # D4RL's medium-expert: medium and expert concatenated
    **{f"{e}-medium-expert": (f"mujoco/{e}/medium-v0", f"mujoco/{e}/expert-v0") for e in MUJOCO},
    # no Minari release: local builds only
    **{
        f"{e}-{lvl}": f"{LOCAL_NAMESPACE}/{e}/{lvl}-v0"
        for e in MUJOCO
        for lvl in ("random", "medium-replay")
    },
    **{f"{e}-{lvl}": f"D4RL/{e}/{lvl}-v2" for e in ADROIT for lvl in ("human", "cloned", "expert")},
    **{f"kitchen-{lvl}": f"D4RL/kitchen/{lvl}-v2" for lvl in ("complete", "partial", "mixed")},
    **{f"maze2d-{lvl}": f"D4RL/pointmaze/{lvl}-v2" for lvl in ("umaze", "medium", "large")},
    **{f"antmaze-{lvl}": f"D4RL/antmaze/{lvl}-v1" for lvl in ANTMAZE},
}


class Transitions(NamedTuple):
    obs: np.ndarray
    action: np.ndarray  # rescaled to [-1, 1] from the action space's bounds
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray  # true terminations only: a time-limit truncation still bootstraps
    next_action: np.ndarray  # dataset action at next_obs (an episode's last step repeats its own)
    timestep: np.ndarray  # step index within its episode (0 at each reset)


def flatten_obs(obs) -> np.ndarray:
    """Batch of observations -> (batch, dim). Dicts: keys in sorted order at every level."""
    if isinstance(obs, dict):
        return np.concatenate([flatten_obs(obs[k]) for k in sorted(obs)], axis=-1)
    return np.asarray(obs, np.float32).reshape(len(obs), -1)


class DatasetInfo(NamedTuple):
    dataset_id: str  # Minari id ("a+b" when several are concatenated)
    env_spec: gym.envs.registration.EnvSpec  # evaluation environment, recovered from the dataset
    action_low: np.ndarray
    action_high: np.ndarray
    ref_min_score: float | None  # None: scores are reported unnormalised
    ref_max_score: float | None
    episode_returns: np.ndarray  # one per episode; transitions are stored episode after episode
    # "sync": environments in this process; "async": one subprocess each (the runner's
    # --eval_backend)
    vector_backend: str = "sync"

    def make_envs(self, n: int) -> EvalEnvs:
        """n evaluation environments (unifloral_kit/eval_envs.py): stepped in this process, or
        spread over one subprocess per core with vector_backend "async"."""
        return EvalEnvs(self.env_spec, n, self.action_low, self.action_high, self.vector_backend)

    def episodes(self, num_episodes: int, num_workers: int, seed: int) -> Episodes:
        """The evaluation protocol's episodes on make_envs' environments: fixed per-worker
        quotas, seeded resets (unifloral_kit/eval_envs.py)."""
        return Episodes(self.make_envs, num_episodes, num_workers, seed)

    def score(self, returns) -> np.ndarray | None:
        """D4RL score: 100 * (return - ref_min) / (ref_max - ref_min); None without reference
        scores."""
        lo, hi = self.ref_min_score, self.ref_max_score
        if lo is None or hi is None:
            return None
        return 100 * (np.asarray(returns) - lo) / (hi - lo)


def dataset_error(name: str, reason: str, hint: str = "") -> SystemExit:
    known = [*D4RL_TO_MINARI, *minari.list_local_datasets()]
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    close_msg = f" Did you mean: {', '.join(close)}?" if close and name not in close else ""
    return SystemExit(f"error: dataset '{name}': {reason}.{close_msg} {hint}".strip())


def build_local(dataset_id: str, name: str) -> minari.MinariDataset:
    """Our namespace: the builder makes it offline from saved weights (once, under a file lock), or
    says why not."""
    command = [sys.executable, "-m", "unifloral_kit.datasets.build", "--dataset_id", dataset_id]
    out = subprocess.run(command, stderr=subprocess.PIPE, text=True)  # from the caller's folder
    if out.returncode:
        lines = out.stderr.strip().splitlines() or ["the local builder failed"]
        raise dataset_error(name, lines[-1].removeprefix("error: "))
    return minari.load_dataset(dataset_id)


def download(dataset_id: str, name: str) -> minari.MinariDataset:
    offline = (
        f"Offline: copy it into $MINARI_DATASETS_PATH ({minari.storage.get_dataset_path()}) or "
        "build a stand-in: python -m unifloral_kit.datasets.build --help."
    )
    try:  # fail in seconds, not after minutes of retries, when there is no network
        socket.create_connection(("huggingface.co", 443), timeout=5).close()
    except OSError as e:
        reason = f"Minari id '{dataset_id}' is not local and cannot be downloaded (no network: {e})"
        raise dataset_error(name, reason, offline)
    try:
        minari.download_dataset(dataset_id)
    except Exception as e:  # minari raises ValueError/ImportError/connection errors
        reason = f"download of Minari id '{dataset_id}' failed ({type(e).__name__}: {e})"
        raise dataset_error(name, reason, offline)
    return minari.load_dataset(dataset_id)


def open_minari(dataset_id: str, name: str) -> minari.MinariDataset:
    """Local copy, else a local build (our namespace) or a download through minari."""
    with contextlib.suppress(FileNotFoundError):
        return minari.load_dataset(dataset_id)
    if "/" not in dataset_id:  # neither an alias nor a namespaced Minari id
        reason = "unknown dataset name (not a D4RL-style alias, not a Minari id)"
        raise dataset_error(name, reason, "Names: docs/datasets.md; ids: `minari list remote`.")
    if dataset_id.startswith(LOCAL_NAMESPACE + "/"):
        return build_local(dataset_id, name)
    return download(dataset_id, name)


def episode_transitions(ds_id: str, ep, low, high) -> Transitions:
    obs, n = flatten_obs(ep.observations), len(ep.rewards)
    action = np.asarray(ep.actions, np.float32).reshape(n, -1)
    action = np.clip(2 * (action - low) / (high - low) - 1, -1, 1)
    if len(obs) != n + 1 or len(action) != n or len(ep.terminations) != n:
        raise SystemExit(
            f"error: dataset '{ds_id}' episode {ep.id}: mismatched lengths (obs {len(obs)}, "
            f"actions {len(action)}, rewards {n}, terminations {len(ep.terminations)})"
        )
    next_action = np.concatenate([action[1:], action[-1:]])
    return Transitions(
        obs[:-1], action, ep.rewards, obs[1:], ep.terminations, next_action, np.arange(n)
    )


def episodes_to_transitions(ds: minari.MinariDataset, low, high) -> tuple[Transitions, np.ndarray]:
    parts = [episode_transitions(ds.id, ep, low, high) for ep in ds.iterate_episodes()]
    data = Transitions(*(np.concatenate(x).astype(np.float32) for x in zip(*parts)))
    bad = [
        f"{field} has {(~np.isfinite(x)).sum()} NaN/inf values"
        for field, x in zip(data._fields, data)
        if not np.isfinite(x).all()
    ]
    if bad:
        raise SystemExit(f"error: dataset '{ds.id}': " + "; ".join(bad))
    return data, np.array([np.sum(p.reward, dtype=np.float64) for p in parts])


def evaluation_env(ds: minari.MinariDataset) -> gym.Env:
    try:
        return ds.recover_environment(eval_env=True)
    except Exception as e:
        spec = ds.spec.env_spec
        entry = str(spec.entry_point) if spec else "?"
        package = entry.split(".")[0].split(":")[0].replace("_", "-")
        raise SystemExit(
            f"error: dataset '{ds.id}': evaluation environment '{spec.id if spec else 'unknown'}' "
            f"cannot be built ({type(e).__name__}: {e}); it needs the package '{package}' "
            f"(pip install {package})."
        )


TRANSITIONS = ("episode", "released")  # the forms load_dataset gives (every file's --transitions)


def qlearning_transitions(data: Transitions) -> Transitions:
    """D4RL's qlearning_dataset of the same steps, the released files' data: the next observation
    is the next row's, so a terminal step's is the next episode's first state; every time-limit
    step (an episode's last that did not terminate) and the last step are dropped; and the next
    action is the next kept row's (the released files' `roll(actions, -1)`)."""
    ends_an_episode = data.timestep[1:] == 0  # the next row starts one
    keep = np.append(~(ends_an_episode & (data.done[:-1] == 0)), False)  # the last: no next row
    data = data._replace(next_obs=np.roll(data.obs, -1, axis=0))
    kept = Transitions(*(x[keep] for x in data))
    return kept._replace(next_action=np.roll(kept.action, -1, axis=0))


def load_dataset(name: str, transitions: str = "episode") -> tuple[Transitions, DatasetInfo]:
    """The dataset `name` as transitions, and what evaluating on it needs (see the module's
    docstring). transitions "released": D4RL's qlearning_dataset rows (qlearning_transitions)."""
    if transitions not in TRANSITIONS:
        raise SystemExit(f"error: transitions '{transitions}' is not one of {TRANSITIONS}")
    ids = D4RL_TO_MINARI.get(name, name)
    ids = (ids,) if isinstance(ids, str) else ids
    datasets = [open_minari(i, name) for i in ids]
    env = evaluation_env(datasets[0])
    if env.spec.id.startswith("AdroitHand") and ROBOTICS_NOTICE.getvalue():
        print(ROBOTICS_NOTICE.getvalue().strip(), file=sys.stderr)
    space, obs_dim = datasets[0].action_space, gym.spaces.flatdim(env.observation_space)
    env.close()
    parts = [episodes_to_transitions(ds, space.low, space.high) for ds in datasets]
    data = Transitions(*(np.concatenate(x) for x in zip(*[p[0] for p in parts])))
    if obs_dim != data.obs.shape[1]:
        raise SystemExit(
            f"error: dataset '{name}': observations have {data.obs.shape[1]} dims, "
            f"env {env.spec.id} has {obs_dim}"
        )
    refs = [datasets[0].storage.metadata.get(f"ref_{k}_score") for k in ("min", "max")]
    returns = np.concatenate([p[1] for p in parts])
    data = qlearning_transitions(data) if transitions == "released" else data
    return data, DatasetInfo("+".join(ids), env.spec, space.low, space.high, *refs, returns)
