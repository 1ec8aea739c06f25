"""Unifloral: under each prior method's config it is that method's file (same initial parameters, losses, gradients and
parameters after 20 updates); the paper's two new methods run end to end; contradictory switches fail in one line each."""

import dataclasses
import re

import jax
import numpy as np
import pytest
import yaml
from flax import serialization
from flax.traverse_util import flatten_dict

from conftest import REPO, episode_mean_return, load_method
from evaluation.methods import UNIFLORAL_NAMES, unifloral_args, unifloral_config_args as config_args
from evaluation.records import iter_records, load_record
from evaluation.sweep import SweepArgs, load_config, sweep

uni = load_method("unifloral")
PRIOR = ("bc", "td3_bc", "iql", "rebrac", "sac_n", "edac")
NEW = ("td3_awr", "mobrac")
SWEPT_VALUES = {"rebrac": dict(actor_bc_coef=0.1), "sac_n": dict(num_critics=3), "edac": dict(num_critics=3, eta=5.0)}
RUN = dict(eval_interval=1000, eval_episodes=3, eval_workers=5, eval_final_episodes=10, batch_size=64,
           actor_hidden_dims=(64, 64), critic_hidden_dims=(64, 64))


def config(name: str) -> dict:
    return yaml.safe_load((REPO / "configs" / "unifloral" / f"{name}.yaml").read_text())["parameters"]


def assert_same(standalone_state, unified_state, rtol):
    """Every part of the standalone state (parameters, optimiser moments, step counts) in the unified one, equal up to
    `rtol` times each array's largest magnitude (float32 rounding of reordered sums)."""
    for part in standalone_state._fields:
        theirs = flatten_dict(serialization.to_state_dict(getattr(standalone_state, part)), sep="/")
        ours = flatten_dict(serialization.to_state_dict(getattr(unified_state, part)), sep="/")
        assert theirs.keys() == ours.keys(), (part, sorted(set(theirs) ^ set(ours)))
        for key in theirs:
            x, y = np.asarray(ours[key], np.float64), np.asarray(theirs[key], np.float64)
            np.testing.assert_allclose(x, y, rtol=0, atol=rtol * np.abs(y).max() + 1e-30, err_msg=f"{part}/{key}")


@pytest.mark.parametrize("name", PRIOR)
def test_config_is_the_standalone_method(name, hopper_random):
    """Hopper (11-d observations, 3-d actions, so a mean over action dimensions differs from a sum). Both files split
    every key the same way (the batch, critic and actor keys in that order), so the equivalence is exact, not in
    distribution: the same initial parameters, the same losses, the same gradients (Adam's first moment after one update
    is 0.1 x the gradient, the second 0.001 x its square) and, after 20 updates, the same parameters and optimiser state."""
    method = load_method(name)
    depth = len(method.Args().hidden_dims)
    standalone = method.Args(batch_size=32, hidden_dims=(16,) * depth, num_updates=100, **SWEPT_VALUES.get(name, {}))
    unified = unifloral_args(name, standalone)
    data = jax.device_put(method.load_dataset(hopper_random)[0])
    key = jax.random.PRNGKey(0)
    theirs, ours = method.create_state(standalone, 11, 3, key), uni.create_state(unified, 11, 3, key)
    assert_same(theirs, ours, rtol=0)  # initialisation: bit for bit

    their_step, our_step = jax.jit(method.make_train_step(standalone, data)), jax.jit(uni.make_train_step(unified, data))
    (theirs_1, their_losses), (ours_1, our_losses) = their_step(theirs, jax.random.PRNGKey(1)), our_step(ours, jax.random.PRNGKey(1))
    assert their_losses.keys() == our_losses.keys()
    for k in their_losses:
        np.testing.assert_allclose(our_losses[k], their_losses[k], rtol=1e-5, err_msg=k)
    assert_same(theirs_1, ours_1, rtol=1e-5)

    keys = jax.random.split(jax.random.PRNGKey(2), 20)
    theirs_20 = jax.jit(lambda s: jax.lax.scan(method.make_train_step(standalone, data), s, keys)[0])(theirs)
    ours_20 = jax.jit(lambda s: jax.lax.scan(uni.make_train_step(unified, data), s, keys)[0])(ours)
    assert_same(theirs_20, ours_20, rtol=1e-4)


@pytest.mark.parametrize("name", PRIOR)
def test_config_keeps_the_standalone_methods_settings_and_ranges(name):
    theirs = yaml.safe_load((REPO / "configs" / "algorithms" / f"{name}.yaml").read_text())["parameters"]
    ours = config(name)
    for key, spec in theirs.items():
        assert ours[UNIFLORAL_NAMES.get(key, key)] == spec, key
    assert ours["actor_lr"] == theirs["lr"]


MODEL_SETTINGS = {"dynamics", "rollout_interval", "rollout_batch_size", "rollout_length", "model_retain_epochs",
                  "real_ratio", "penalty_coef"}


@pytest.mark.parametrize("name", PRIOR + NEW)
def test_every_config_sets_every_switch_and_passes_the_sweep_runners_checks(name):
    program, Args, fixed, swept = load_config(str(REPO / "configs" / "unifloral" / f"{name}.yaml"), None, ())
    fields = [f.name for f in dataclasses.fields(Args)]
    switches = set(fields[fields.index("lr"):]) - ({"dynamics"} if fixed["model_based"] else MODEL_SETTINGS)
    assert program.stem == "unifloral" and "seed" in swept and switches <= set(fixed) | set(swept), switches - set(fixed) - set(swept)


def test_one_compiled_program_serves_every_value_of_a_traced_switch(pendulum_random):
    args = config_args("td3_bc", actor_q_coef=2.5, batch_size=16, actor_hidden_dims=(8,), critic_hidden_dims=(8,))
    data = jax.device_put(uni.load_dataset(pendulum_random)[0])
    state = uni.create_state(args, 4, 1, jax.random.PRNGKey(0))
    step = jax.jit(uni.make_train_step(args, data))
    results = [step(state._replace(hyper={**state.hyper, "actor_q_coef": np.float32(a)}), jax.random.PRNGKey(1))[1]["actor_loss"]
               for a in (1.0, 2.5, 4.0)]
    assert step._cache_size() == 1 and len(set(map(float, results))) == 3


@pytest.mark.parametrize("overrides, messages", [
    (dict(deterministic=True, entropy_loss=True), ["--entropy_loss True needs a stochastic actor"]),
    (dict(deterministic=True, tanh_mean=False), ["--deterministic True needs --tanh_mean True"]),
    (dict(use_awr=True, actor_bc_coef=0.0), ["--use_awr True weights the BC term"]),
    (dict(actor_q_coef=0.0, actor_bc_coef=0.0), ["the actor loss is empty"]),
    (dict(diversity_coef=1.0, num_critics=1, value_expectile=1.0),
     ["--diversity_coef needs --num_critics of at least 2", r"--value_expectile must be in \(0, 1\)"]),
    (dict(model_based=True, normalize_obs=True, rollout_length=0),
     ["--normalize_obs True is not supported", "--rollout_length must be positive"]),
])
def test_contradictory_switches_fail_before_compiling_one_line_each(overrides, messages):
    with pytest.raises(SystemExit) as e:
        uni.create_state(uni.Args(**overrides), 4, 1, jax.random.PRNGKey(0))
    lines = str(e.value).splitlines()
    assert len(lines) == len(messages) and all(line.startswith("error: ") for line in lines)
    for line, message in zip(lines, messages):
        assert re.search(message, line), (line, message)


def test_td3_awr_beats_the_random_dataset(pendulum_random, tmp_path):
    """The config's fixed settings, values from its swept ranges, small networks and batches: 2000 updates."""
    args = config_args("td3_awr", dataset=pendulum_random, num_updates=2000, results_dir=str(tmp_path), **RUN,
                       actor_bc_coef=0.1, critic_bc_coef=0.01, awr_temperature=3.0, value_expectile=0.7)
    rec = load_record(uni.main(args))
    assert rec.returns.mean() > 2 * episode_mean_return(pendulum_random), rec.returns


def test_mobrac_sweeps_on_the_world_model_and_beats_the_random_dataset(pendulum_random, tmp_path):
    """The mobrac config through the sweep runner: it finds the world model already in the results directory (a small
    one, trained here first), passes it to the run, and the policy beats the random dataset."""
    results = tmp_path / "results"
    dyn = load_method("dynamics")
    model = dyn.main(dyn.Args(dataset=pendulum_random, results_dir=str(results), num_epochs=60, patience=10,
                              num_layers=3, layer_size=64, batch_size=64))
    small = {**RUN, "num_updates": 2000, "rollout_batch_size": 500, "rollout_interval": 250, "rollout_length": 5,
             "actor_bc_coef": 0.1, "critic_bc_coef": 0.01, "penalty_coef": 1.0}
    out = sweep(SweepArgs(config=str(REPO / "configs/unifloral/mobrac.yaml"), dataset=pendulum_random, runs=1, workers=1,
                          results_dir=str(results), set=tuple(f"{k}={list(v) if isinstance(v, tuple) else v}" for k, v in small.items())))
    assert out["done"] == 1
    (rec,) = list(iter_records(results))
    assert rec.meta["args"]["dynamics"] == str(model) and rec.meta["args"]["model_based"] is True
    assert rec.returns.mean() > 2 * episode_mean_return(pendulum_random), rec.returns
