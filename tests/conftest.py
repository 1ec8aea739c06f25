"""Tiny real Minari datasets, built with minari's own writer in a temporary Minari root.

Every fixture dataset lives under the `unifloral-test/` namespace. The InvertedPendulum
fixtures use a 200-step time limit (stored in the dataset's env spec, so evaluation uses it
too): an expert reaches return 200, a uniform-random policy about 5.
"""

import contextlib
import fcntl
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
_ROOT = tempfile.mkdtemp(prefix="unifloral-minari-")
# What one test process builds for all of a run's processes (the world-model fixture): made by the
# first process that imports this file, which starts the others (pytest-xdist), so they inherit it.
SHARED = Path(os.environ.setdefault("UNIFLORAL_TEST_SHARED", tempfile.mkdtemp(prefix="unifloral-")))
os.environ["MINARI_DATASETS_PATH"] = _ROOT  # before anything touches minari
os.environ.setdefault("WANDB_SILENT", "true")
# The tests compile the same small programs many times, here and in the method processes they start:
# a run-wide on-disk cache of compiled programs (the same executable on a hit, so the same
# numbers) saves most of that time. The first test process creates it and the processes
# pytest-xdist starts inherit it; a JAX_COMPILATION_CACHE_DIR the caller names is used instead and
# kept between runs (mutation/mutation.py: one per worker, across its mutants).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="unifloral-jax-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# test processes share a GPU where there is one
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
sys.path.insert(0, str(REPO))

import gymnasium as gym  # noqa: E402

from unifloral_kit.datasets.build import rollout_episodes, write_dataset  # noqa: E402
from unifloral_kit.methods import load_method  # noqa: E402,F401


# Two tiers. The quick one (unit, equation and docs tests) is what `python -m pytest tests` runs;
# `--slow` runs the other one (learning thresholds, end-to-end runs, sweeps, resume, packing): every
# test marked `slow`, and every test asking for `learned`. CI runs both. An explicit `-m` expression
# or a named test id (`file::test`) chooses by itself: a test one names runs whatever its tier.
QUICK_LIMIT_S = 20  # a quick test over this many seconds is reported at the end of the run


def pytest_addoption(parser):
    parser.addoption(
        "--slow",
        action="store_true",
        help="run the slow tier (learning, end-to-end, sweeps, resume, packing), not the quick",
    )
    parser.addoption(
        "--learning_seed",
        type=int,
        default=0,
        help="seed of the learning tests' runs (benchmarks/thresholds.py measures seeds 0-4)",
    )


@pytest.fixture
def learned(request, record_property):
    """(seed, check) for a learning test: check(achieved, baseline, min_gain) asserts the run's mean
    return beat `baseline` by more than `min_gain`, a margin set by measurement
    (benchmarks/thresholds.py: 70% of the smallest gain of five seeds of the correct method), and
    records the figures."""
    seed = request.config.getoption("learning_seed")

    def check(achieved, baseline, min_gain):
        for name, value in (("achieved", achieved), ("baseline", baseline), ("min_gain", min_gain)):
            record_property(name, float(value))
        assert achieved > baseline + min_gain, (
            f"mean return {achieved:.1f}, needed {baseline:.1f} + {min_gain}"
        )

    return seed, check


def chosen_tier(config) -> str | None:
    """The tier this run selects ("quick" or "slow"), or None where `-m` or a named test id
    chooses."""
    if config.getoption("markexpr") or any("::" in arg for arg in config.args):
        return None
    return "slow" if config.getoption("slow") else "quick"


def tier_of(item) -> str:
    return "slow" if item.get_closest_marker("slow") else "quick"


# The quick tier compiles many small programs and runs few steps of each; most of its time is XLA
# compiling them, many one operation each (flax's init and the tests' own arrays run eagerly). Its
# CPU backend at -O0 compiles them in about half the time, and its older elemental emitters
# (instead of the fusion emitters) take a third less again: 37 -> 24 ms an eager operation, DT's
# loss test 18 -> 12 s. Their numbers differ from a default build's in the last bits; every check
# of that tier compares two runs under the same flags (method processes inherit them) or a formula
# with a tolerance. The learning tests' margins were measured with the default build, so the slow
# tier keeps it, and so does a run of named tests or the benchmarks that import this file. An
# XLA_FLAGS that sets a flag itself wins.
QUICK_XLA_FLAGS = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": "false"}


def pytest_configure(config):
    flags = os.environ.get("XLA_FLAGS", "")
    quick = chosen_tier(config) == "quick" or "not slow" in (config.getoption("markexpr") or "")
    for flag, value in QUICK_XLA_FLAGS.items():
        if quick and flag not in flags:
            flags = f"{flags} --{flag}={value}".strip()
    os.environ["XLA_FLAGS"] = flags
    from jax._src import xla_bridge

    assert not xla_bridge._backends, "a JAX backend started before the tests' XLA flags were set"
    config.addinivalue_line(
        "markers",
        "slow: the slow tier (`--slow`): trains past a tiny budget (every learning test, "
        "model-based training, sweeps, resume, packing, end-to-end runs)",
    )


COLLECTED = pytest.StashKey[dict]()  # every collected test id -> its tier, before any selection
SECONDS: dict = {}  # test id -> seconds of its setup, call and teardown, as reported


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Every learning test (one that asks for `learned`) is slow; the run keeps its chosen tier."""
    for item in items:
        if "learned" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
    config.stash[COLLECTED] = {item.nodeid: tier_of(item) for item in items}
    tier = chosen_tier(config)
    if tier is None:
        return
    kept = selected(config.stash[COLLECTED], tier)
    config.hook.pytest_deselected(items=[item for item in items if item.nodeid not in kept])
    items[:] = [item for item in items if item.nodeid in kept]


def selected(tiers: dict, tier: str) -> set:
    """The ids a run of `tier` keeps, from {test id: its tier}."""
    return {test for test, its in tiers.items() if its == tier}


def pytest_runtest_logreport(report):
    SECONDS[report.nodeid] = SECONDS.get(report.nodeid, 0.0) + report.duration


def over_limit(seconds: dict, limit_s: float) -> list[tuple[str, float]]:
    """(test id, seconds) of the tests over limit_s, slowest first."""
    return sorted(((t, s) for t, s in seconds.items() if s > limit_s), key=lambda x: -x[1])


def pytest_terminal_summary(terminalreporter, config):
    """The quick tier's guard: every quick test over QUICK_LIMIT_S, by name."""
    if chosen_tier(config) != "quick":
        return
    slow = over_limit(SECONDS, QUICK_LIMIT_S)
    if slow:
        terminalreporter.write_sep("=", f"quick tests over {QUICK_LIMIT_S} s", yellow=True)
        for test, seconds in slow:
            terminalreporter.write_line(f"{seconds:6.1f} s  {test}")


def pytest_xdist_auto_num_workers(config):
    """`-n auto` (pyproject.toml): one test process more than cores, since tests wait on the
    processes they start and on environment steps; at most 4 (each holds JAX and its fixture
    datasets). on 2 cores 3 processes finish sooner than 2."""
    return min(4, (os.cpu_count() or 1) + 1)


# Changed lines of `diff parent child` in the paper's released code: no child of ours may add more
# (README's table).
RELEASED_DIFF = {
    ("bc", "td3_bc"): 142,
    ("td3_bc", "rebrac"): 84,
    ("td3_bc", "iql"): 196,
    ("sac_n", "edac"): 27,
    ("sac_n", "cql"): 44,
    ("sac_n", "mopo"): 84,
    ("mopo", "morel"): 15,
    ("mopo", "combo"): 54,
    ("rebrac", "unifloral"): 562,
}
# The released CQL estimator's flag (--cql_estimator released: an Args line, a function and its
# call) comes on top of the released pair's count in these children.
ESTIMATOR_FLAG_LINES = {("sac_n", "cql"): 16, ("mopo", "combo"): 16}


def diff_size(parent: str, child: str) -> int:
    """Changed lines of `diff algorithms/<parent>.py algorithms/<child>.py`."""
    out = subprocess.run(
        ["diff", REPO / f"algorithms/{parent}.py", REPO / f"algorithms/{child}.py"],
        capture_output=True,
        text=True,
    )
    return sum(line[:1] in "<>" for line in out.stdout.splitlines())


PENDULUM = dict(env_id="InvertedPendulum-v5", env_kwargs={"max_episode_steps": 200})
PENDULUM_GAINS = np.array([1.0, 20.0, 2.0, 2.0])  # linear state feedback: balances from any reset


def pendulum_controller(noise: float, gain: float = 1.0):
    """Policy factory (env -> policy(obs, rng)) for the linear controller (gains scaled by `gain`)
    plus Gaussian noise."""
    return lambda env: (
        lambda obs, rng: np.clip([gain * PENDULUM_GAINS @ obs + noise * rng.normal()], -3.0, 3.0)
    )


def random_policy(env):
    """Policy factory: uniform over the action space."""
    return lambda obs, rng: rng.uniform(env.action_space.low, env.action_space.high)


def make_fixture(dataset_id, env_id, policies, steps, seed=0, env_kwargs=None, refs=(None, None)):
    """Concatenate whole episodes of each (policy factory, steps) pair and write them with
    minari."""
    if dataset_id in _built:
        return dataset_id
    env = gym.make(env_id, **(env_kwargs or {}))
    episodes = []
    for i, (policy, n) in enumerate(zip(policies, steps)):
        episodes += rollout_episodes(env, policy(env), n, seed + 1000 * i)
    write_dataset(
        dataset_id,
        episodes,
        env_id,
        *refs,
        description="unifloral test fixture",
        env_kwargs=env_kwargs,
    )
    _built[dataset_id] = episodes
    return dataset_id


_built: dict = {}


def episode_mean_return(dataset_id):
    return float(np.mean([ep["rewards"].sum() for ep in _built[dataset_id]]))


@contextlib.contextmanager
def exclusive(lock: Path):
    """One test process at a time inside (a lock file shared by the run's processes)."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


@pytest.fixture
def drawn_figures(monkeypatch):
    """The matplotlib figures the test saves, as drawn (each read before it is written)."""
    from matplotlib.figure import Figure

    drawn, save = [], Figure.savefig
    monkeypatch.setattr(
        Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig), save(fig, *a, **k))
    )
    return drawn


@pytest.fixture(scope="session")
def pendulum_model(pendulum_random, tmp_path_factory):
    """(results_dir, checkpoint): a small ensemble trained on the random InvertedPendulum fixture
    (seconds), once per run: the first process to ask trains it, the others wait, and each copies
    the file into a results directory of its own."""
    shared = SHARED / "pendulum-model"
    with exclusive(shared / ".lock"):
        trained = sorted((shared / "dynamics").glob("*.dynamics"))
        if not trained:
            dynamics = load_method("dynamics")
            args = dict(num_epochs=60, num_layers=3, layer_size=64, batch_size=64)
            trained = [
                dynamics.main(
                    dynamics.Args(dataset=pendulum_random, results_dir=str(shared), **args)
                )
            ]
    results = tmp_path_factory.mktemp("model-based")
    (results / "dynamics").mkdir()
    path = results / "dynamics" / trained[0].name
    shutil.copy2(trained[0], path)
    return results, path


@pytest.fixture(scope="session")
def minari_root():
    return _ROOT


@pytest.fixture(scope="session")
def pendulum_expert():
    """20 expert episodes (4000 steps), reference scores random ~5 / expert 200."""
    return make_fixture(
        "unifloral-test/invertedpendulum/expert-v0",
        PENDULUM["env_id"],
        [pendulum_controller(0.3)],
        [4000],
        env_kwargs=PENDULUM["env_kwargs"],
        refs=(5.0, 200.0),
    )


@pytest.fixture(scope="session")
def pendulum_mixed():
    """Expert episodes plus noisy-controller episodes: the dataset's mean return is far below
    200."""
    return make_fixture(
        "unifloral-test/invertedpendulum/mixed-v0",
        PENDULUM["env_id"],
        [pendulum_controller(0.3), pendulum_controller(2.0)],
        [1000, 4000],
        env_kwargs=PENDULUM["env_kwargs"],
        refs=(5.0, 200.0),
    )


@pytest.fixture(scope="session")
def pendulum_expert_and_weak():
    """Expert episodes (return 200) and a weak controller's (5% of the gains: it topples the pole
    after ~75 steps). Two behaviours a return-conditioned policy can tell apart, unlike pure action
    noise, which no deterministic policy imitates."""
    return make_fixture(
        "unifloral-test/invertedpendulum/expert-weak-v0",
        PENDULUM["env_id"],
        [pendulum_controller(0.3), pendulum_controller(0.1, gain=0.05)],
        [2000, 2000],
        env_kwargs=PENDULUM["env_kwargs"],
        refs=(5.0, 200.0),
    )


def make_pendulum_random():
    """3,000 steps of a uniform-random policy on InvertedPendulum (mean return about 5): the
    model-based and ensemble learning tests' dataset, and their benchmarks'."""
    return make_fixture(
        "unifloral-test/invertedpendulum/random-v0",
        PENDULUM["env_id"],
        [random_policy],
        [3000],
        env_kwargs=PENDULUM["env_kwargs"],
        refs=(5.0, 200.0),
    )


@pytest.fixture(scope="session")
def pendulum_random():
    return make_pendulum_random()


@pytest.fixture(scope="session")
def pendulum_unnormalised():
    """No reference scores in the metadata: results must say 'unnormalised'."""
    return make_fixture(
        "unifloral-test/invertedpendulum/noref-v0",
        PENDULUM["env_id"],
        [pendulum_controller(0.3)],
        [400],
        env_kwargs=PENDULUM["env_kwargs"],
    )


@pytest.fixture(scope="session")
def hopper_random():
    return make_fixture(
        "unifloral-test/hopper/random-v0",
        "Hopper-v5",
        [random_policy],
        [2000],
        refs=(-20.0, 3000.0),
    )


DICT_ENVS = {  # one fixture per dict-observation family, random actions, short episodes
    "pointmaze": ("PointMaze_UMaze-v3", {"max_episode_steps": 30}),
    "antmaze": ("AntMaze_UMaze-v4", {"max_episode_steps": 20}),
    "kitchen": ("FrankaKitchen-v1", {"max_episode_steps": 10}),
}


@pytest.fixture(scope="session", params=sorted(DICT_ENVS))
def dict_obs_dataset(request):
    env_id, kwargs = DICT_ENVS[request.param]
    did = make_fixture(
        f"unifloral-test/{request.param}/random-v0",
        env_id,
        [random_policy],
        [40],
        seed=7,
        env_kwargs=kwargs,
    )
    return did, env_id, kwargs, _built[did]


@pytest.fixture
def sweep_config(tmp_path, pendulum_expert):
    """A two-parameter BC sweep over the expert fixture with tiny budgets (seconds a run)."""
    cfg = {
        "program": "algorithms/bc.py",
        "method": "random",
        "parameters": {
            "dataset": {"value": pendulum_expert},
            "num_updates": {"value": 200},
            "eval_interval": {"value": 100},
            "eval_episodes": {"value": 1},
            "eval_workers": {"value": 2},
            "eval_final_episodes": {"value": 3},
            "batch_size": {"value": 16},
            "hidden_dims": {"value": [8]},
            "normalize_obs": {"values": [True, False]},
            "lr": {"values": [1e-3, 3e-4]},
            "seed": {"values": list(range(10))},
        },
    }
    path = tmp_path / "bc.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path, cfg
