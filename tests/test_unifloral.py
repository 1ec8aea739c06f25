"""Unifloral: under each prior method's config it is that method's file (same initial parameters,
losses, gradients and parameters after 20 updates); the paper's two new methods run end to end;
contradictory switches fail in one line each."""

import dataclasses
import re
import shutil

import jax
import numpy as np
import pytest
import yaml
from flax import serialization
from flax.traverse_util import flatten_dict

from conftest import REPO, episode_mean_return, load_method
from helpers import EVAL, STANDALONE, UNIFLORAL_NAMES, unifloral_args
from helpers import unifloral_config_args as config_args
from unifloral_kit.records import iter_records, load_record
from unifloral_kit.sweep import SweepArgs, load_config, sweep

uni = load_method("unifloral")
PRIOR = ("bc", "td3_bc", "iql", "rebrac", "sac_n", "edac")
NEW = ("td3_awr", "mobrac")
SWEPT_VALUES = {
    "rebrac": dict(actor_bc_coef=0.1),
    "sac_n": dict(num_critics=3),
    "edac": dict(num_critics=3, eta=5.0),
}
RUN = dict(**EVAL, batch_size=64, actor_hidden_dims=(64, 64), critic_hidden_dims=(64, 64))


def config(name: str) -> dict:
    return yaml.safe_load((REPO / "configs" / "unifloral" / f"{name}.yaml").read_text())[
        "parameters"
    ]


def assert_same(standalone_state, unified_state, rtol):
    """Every part of the standalone state (parameters, optimiser moments, step counts) in the
    unified one, equal up to `rtol` times each array's largest magnitude (float32 rounding of
    reordered sums)."""
    for part in standalone_state._fields:
        theirs = flatten_dict(serialization.to_state_dict(getattr(standalone_state, part)), sep="/")
        ours = flatten_dict(serialization.to_state_dict(getattr(unified_state, part)), sep="/")
        assert theirs.keys() == ours.keys(), (part, sorted(set(theirs) ^ set(ours)))
        for key in theirs:
            x, y = np.asarray(ours[key], np.float64), np.asarray(theirs[key], np.float64)
            np.testing.assert_allclose(
                x, y, rtol=0, atol=rtol * np.abs(y).max() + 1e-30, err_msg=f"{part}/{key}"
            )


@pytest.mark.parametrize("name", PRIOR)
def test_config_is_the_standalone_method(name, hopper_random):
    """Hopper (11-d observations, 3-d actions, so a mean over action dimensions differs from a sum).
    Both files split every key the same way (the batch, critic and actor keys in that order), so the
    equivalence is exact, not in distribution: the same initial parameters, the same losses, the
    same gradients (Adam's first moment after one update is 0.1 x the gradient, the second 0.001 x
    its square) and, after 20 updates, the same parameters and optimiser state."""
    method = load_method(name)
    depth = len(method.Args().hidden_dims)
    standalone = method.Args(
        batch_size=32, hidden_dims=(16,) * depth, num_updates=100, **SWEPT_VALUES.get(name, {})
    )
    unified = unifloral_args(name, standalone)
    data = jax.device_put(method.load_dataset(hopper_random)[0])
    key = jax.random.PRNGKey(0)
    theirs, ours = (
        method.create_state(standalone, 11, 3, key),
        uni.create_state(unified, 11, 3, key),
    )
    assert_same(theirs, ours, rtol=0)  # initialisation: bit for bit

    their_step, our_step = (
        jax.jit(method.make_train_step(standalone, data)),
        jax.jit(uni.make_train_step(unified, data)),
    )
    (theirs_1, their_losses), (ours_1, our_losses) = (
        their_step(theirs, jax.random.PRNGKey(1)),
        our_step(ours, jax.random.PRNGKey(1)),
    )
    assert their_losses.keys() == our_losses.keys()
    for k in their_losses:
        np.testing.assert_allclose(our_losses[k], their_losses[k], rtol=1e-5, err_msg=k)
    assert_same(theirs_1, ours_1, rtol=1e-5)

    keys = jax.random.split(jax.random.PRNGKey(2), 20)
    theirs_20 = jax.jit(
        lambda s: jax.lax.scan(method.make_train_step(standalone, data), s, keys)[0]
    )(theirs)
    ours_20 = jax.jit(lambda s: jax.lax.scan(uni.make_train_step(unified, data), s, keys)[0])(ours)
    assert_same(theirs_20, ours_20, rtol=1e-4)


@pytest.mark.parametrize("name", PRIOR)
def test_config_keeps_the_standalone_methods_settings_and_ranges(name):
    theirs = yaml.safe_load((REPO / "configs" / "algorithms" / f"{name}.yaml").read_text())[
        "parameters"
    ]
    ours = config(name)
    for key, spec in theirs.items():
        assert ours[UNIFLORAL_NAMES.get(key, key)] == spec, key
    assert ours["actor_lr"] == theirs["lr"]


MODEL_SETTINGS = {
    "dynamics",
    "rollout_interval",
    "rollout_batch_size",
    "rollout_length",
    "model_retain_epochs",
    "rollout_buffer",
    "rollout_past_terminal",
    "rollout_nonfinite",
    "rollout_clip",
    "real_ratio",
    "penalty_coef",
    "penalty_type",
}


@pytest.mark.slow
@pytest.mark.parametrize("name", PRIOR + NEW)
def test_every_config_sets_every_switch_and_passes_the_sweep_runners_checks(name):
    program, Args, fixed, swept = load_config(
        str(REPO / "configs" / "unifloral" / f"{name}.yaml"), None, ()
    )
    fields = [f.name for f in dataclasses.fields(Args)]
    switches = set(fields[fields.index("lr") :]) - (
        {"dynamics"} if fixed["model_based"] else MODEL_SETTINGS
    )
    assert (
        program.stem == "unifloral" and "seed" in swept and switches <= set(fixed) | set(swept)
    ), switches - set(fixed) - set(swept)


def test_one_compiled_program_serves_every_value_of_a_traced_switch(pendulum_random):
    args = config_args(
        "td3_bc", actor_q_coef=2.5, batch_size=16, actor_hidden_dims=(8,), critic_hidden_dims=(8,)
    )
    data = jax.device_put(uni.load_dataset(pendulum_random)[0])
    state = uni.create_state(args, 4, 1, jax.random.PRNGKey(0))
    step = jax.jit(uni.make_train_step(args, data))
    results = [
        step(
            state._replace(hyper={**state.hyper, "actor_q_coef": np.float32(a)}),
            jax.random.PRNGKey(1),
        )[1]["actor_loss"]
        for a in (1.0, 2.5, 4.0)
    ]
    assert step._cache_size() == 1 and len(set(map(float, results))) == 3


@pytest.mark.parametrize(
    "overrides, messages",
    [
        (
            dict(deterministic=True, entropy_loss=True),
            ["--entropy_loss True needs a stochastic actor"],
        ),
        (
            dict(deterministic=True, tanh_mean=False),
            ["--deterministic True needs --tanh_mean True"],
        ),
        (dict(use_awr=True, actor_bc_coef=0.0), ["--use_awr True weights the BC term"]),
        (dict(actor_q_coef=0.0, actor_bc_coef=0.0), ["the actor loss is empty"]),
        (
            dict(diversity_coef=1.0, num_critics=1, value_expectile=1.0),
            [
                "--diversity_coef needs --num_critics of at least 2",
                r"--value_expectile must be in \(0, 1\)",
            ],
        ),
        (
            dict(
                model_based=True, normalize_obs=True, rollout_length=0
            ),  # the world model's settings: one line
            ["--rollout_length must be positive.*--normalize_obs True is not supported"],
        ),
    ],
)
def test_contradictory_switches_fail_before_compiling_one_line_each(overrides, messages):
    with pytest.raises(SystemExit) as e:
        uni.create_state(uni.Args(**overrides), 4, 1, jax.random.PRNGKey(0))
    lines = str(e.value).splitlines()
    assert len(lines) == len(messages) and all(line.startswith("error: ") for line in lines)
    for line, message in zip(lines, messages):
        assert re.search(message, line), (line, message)


def test_td3_awr_beats_the_random_dataset(pendulum_random, tmp_path, learned):
    """The config's fixed settings, values from its swept ranges, small networks and batches: 2000
    updates."""
    seed, check = learned
    args = config_args(
        "td3_awr",
        seed=seed,
        dataset=pendulum_random,
        num_updates=2000,
        results_dir=str(tmp_path),
        **RUN,
        actor_bc_coef=0.1,
        critic_bc_coef=0.01,
        awr_temperature=3.0,
        value_expectile=0.7,
    )
    rec = load_record(uni.main(args))
    # Gains over the random dataset, seeds 0-4: 44, 53, 108, 24, 41; the margin is 70% of 24.
    check(rec.returns.mean(), episode_mean_return(pendulum_random), 17)


def test_mobrac_sweeps_on_the_world_model_and_beats_the_random_dataset(
    pendulum_model, pendulum_random, tmp_path, learned
):
    """The mobrac config through the sweep runner: it finds the world model already in the results
    directory (the run's small one, copied there), passes it to the run, and the policy beats the
    random dataset."""
    results = tmp_path / "results"
    (results / "dynamics").mkdir(parents=True)
    model = results / "dynamics" / pendulum_model[1].name
    shutil.copy2(pendulum_model[1], model)
    small = {
        **RUN,
        "num_updates": 2000,
        "rollout_batch_size": 500,
        "rollout_interval": 250,
        "rollout_length": 5,
        "actor_bc_coef": 0.1,
        "critic_bc_coef": 0.01,
        "penalty_coef": 1.0,
    }
    out = sweep(
        SweepArgs(
            config=str(REPO / "configs/unifloral/mobrac.yaml"),
            dataset=pendulum_random,
            runs=1,
            workers=1,
            sweep_seed=learned[0],  # draws the run's seed
            results_dir=str(results),
            set=tuple(f"{k}={list(v) if isinstance(v, tuple) else v}" for k, v in small.items()),
        )
    )
    assert out["done"] == 1
    (rec,) = list(iter_records(results))
    assert rec.meta["args"]["dynamics"] == str(model) and rec.meta["args"]["model_based"] is True
    # Gains over the random dataset, seeds 0-4 (the released world model): 43, 27, 37, 34, 30;
    # the margin is 70% of 27.0.
    learned[1](rec.returns.mean(), episode_mean_return(pendulum_random), 18)


IMPLIED = {
    "iql": {"deterministic_eval": True}
}  # what a file does without a setting for it: IQL evaluates the mean


def standalone_values(name: str) -> dict:
    """What a standalone run of `name` uses, in unifloral's names: its Args defaults, overridden by
    the fixed values of configs/algorithms/<name>.yaml (its swept settings left out: their ranges
    are compared above)."""
    method = load_method(name)
    spec = yaml.safe_load((REPO / "configs" / "algorithms" / f"{name}.yaml").read_text())[
        "parameters"
    ]
    values = dict(IMPLIED.get(name, {}))
    for field in dataclasses.fields(method.Args):
        if "values" in spec.get(field.name, {}):
            continue
        v = spec[field.name]["value"] if field.name in spec else getattr(method.Args(), field.name)
        v = tuple(v) if isinstance(v, list) else v
        if field.name == "hidden_dims":
            values.update(actor_hidden_dims=v, critic_hidden_dims=v)
        elif field.name == "lr":
            values.update(lr=v, actor_lr=v)
        else:
            values[UNIFLORAL_NAMES.get(field.name, field.name)] = v
    return values


@pytest.mark.parametrize("name", PRIOR)
def test_every_fixed_value_of_a_prior_config_is_the_standalone_files(name):
    """Network sizes, deterministic evaluation, learning rates, batch: every setting the standalone
    file and the unified config share has the same value in both (the equivalence test above sets
    the sizes itself, so it cannot)."""
    theirs = standalone_values(name)
    ours = {**config(name), **{k: {"value": v} for k, v in STANDALONE.get(name, {}).items()}}
    shared = [k for k in theirs if k in ours and "value" in ours[k]]
    assert {
        "actor_hidden_dims",
        "critic_hidden_dims",
        "batch_size",
        "actor_lr",
        "num_updates",
    } <= set(shared), shared
    for key in shared:
        value = ours[key]["value"]
        assert (tuple(value) if isinstance(value, list) else value) == theirs[key], (
            key,
            value,
            theirs[key],
        )


def actor_objective(args, state, batch, actor_params):
    """The actor loss of a deterministic unified actor, written out: AWR weights min(A_max, exp(eta
    (min_n Q'_n(s, a)
    - V(s)))) (weight 1 without AWR) times beta_BC times the squared error to the data action, minus
      beta_q times the
    aggregated Q at the policy's action over the batch mean of its magnitude (a constant to the
    gradient)."""
    policy_action = state.actor.apply_fn(actor_params, batch.obs)
    error = (policy_action - batch.action) ** 2
    bc = error.mean(-1) if args.bc_mean_over_actions else error.sum(-1)
    weight = 1.0
    if args.use_awr:
        critic = state.critic_target if args.value_critic == "target" else state.critic.params
        q_data = state.critic.apply_fn(critic, batch.obs, batch.action).min(0)
        advantage = q_data - state.value.apply_fn(state.value.params, batch.obs)
        weight = jax.numpy.minimum(
            jax.numpy.exp(args.awr_temperature * advantage), args.awr_exp_adv_clip
        )
    q_all = state.critic.apply_fn(
        state.critic_target if args.q_target_in_actor else state.critic.params,
        batch.obs,
        policy_action,
    )
    q = {"min": q_all.min(0), "mean": q_all.mean(0), "first": q_all[0]}[args.aggregate_q]
    scale = jax.lax.stop_gradient(1 / (jax.numpy.abs(q).mean() + 1e-7))
    return (args.actor_bc_coef * weight * bc - args.actor_q_coef * scale * q).mean()


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("td3_awr", {}),
        ("td3_awr", dict(q_target_in_actor=True, aggregate_q="mean")),
        ("td3_awr", dict(value_critic="online")),  # the released unified file's advantage
        # ... read before the critic steps (they move here; the Q term, which reads them after
        # their steps, is off)
        pytest.param(
            "td3_awr",
            dict(value_critic="online", lr=1e-2, actor_q_coef=0.0),
            id="td3_awr-released-advantage-before-the-critic-steps",
        ),
        ("td3_bc", dict(actor_q_coef=2.5, q_target_in_actor=True)),
    ],
)
def test_the_actor_loss_and_its_gradient_are_the_formula(name, overrides, hopper_random):
    """One update with the critics' and value's learning rate 0, so the actor step reads the initial
    networks; the target critics are moved away from the critics, so reading one for the other
    shows. The logged actor loss is the formula's value and Adam's first moment after one step is
    0.1 x the formula's gradient."""
    args = config_args(
        name,
        **{
            **dict(lr=0.0, batch_size=32, actor_hidden_dims=(16, 16), critic_hidden_dims=(16, 16)),
            **overrides,
        },
        **(
            {}
            if name != "td3_awr"
            else dict(
                actor_bc_coef=0.1, critic_bc_coef=0.01, awr_temperature=3.0, value_expectile=0.7
            )
        ),
    )
    data = jax.device_put(uni.load_dataset(hopper_random)[0])
    state = uni.create_state(args, 11, 3, jax.random.PRNGKey(0))
    state = state._replace(
        critic_target=jax.tree.map(lambda x: 1.5 * x + 0.01, state.critic_target)
    )
    if (
        args.use_awr
    ):  # a value network far from the critics: advantages of order 1, some weights clipped
        state = state._replace(
            value=state.value.replace(params=jax.tree.map(lambda x: 30 * x, state.value.params))
        )
    rng = jax.random.PRNGKey(1)
    after, metrics = jax.jit(uni.make_train_step(args, data))(state, rng)
    # the update's batch key
    batch = uni.sample_batch(data, args.batch_size, jax.random.split(rng, 5)[0])
    loss, grads = jax.value_and_grad(lambda p: actor_objective(args, state, batch, p))(
        state.actor.params
    )
    np.testing.assert_allclose(metrics["actor_loss"], loss, rtol=1e-5)
    mu = flatten_dict(after.actor.opt_state[0].mu, sep="/")
    for key, g in flatten_dict(grads, sep="/").items():
        np.testing.assert_allclose(
            mu[key], 0.1 * g, rtol=1e-4, atol=1e-7 * np.abs(g).max(), err_msg=key
        )
    if args.use_awr:
        weights = np.asarray(
            jax.numpy.exp(
                3.0
                * (
                    state.critic.apply_fn(state.critic_target, batch.obs, batch.action).min(0)
                    - state.value.apply_fn(state.value.params, batch.obs)
                )
            )
        )
        # the weights differ between transitions, so dropping them shows
        assert weights.std() > 0.1, weights


@pytest.mark.parametrize(
    "name, deterministic_eval", [("iql", True), ("iql", False), ("sac_n", True), ("sac_n", False)]
)
def test_stochastic_evaluation_actions_are_the_standalone_files(
    name, deterministic_eval, hopper_random
):
    """make_act's stochastic branches on the standalone file's parameters and keys: SAC-N's sample
    and tanh(mean) are its file's; IQL's mean is its file's, and its sample (which its file never
    draws) is Normal(tanh(mu), std)'s."""
    method = load_method(name)
    standalone = method.Args(
        hidden_dims=(16, 16),
        **({"deterministic_eval": deterministic_eval} if name == "sac_n" else {}),
    )
    unified = unifloral_args(name, standalone)
    unified = dataclasses.replace(unified, deterministic_eval=deterministic_eval)
    params = method.create_state(standalone, 11, 3, jax.random.PRNGKey(0)).actor.params
    obs, key = jax.random.normal(jax.random.PRNGKey(1), (64, 11)), jax.random.PRNGKey(2)
    ours = np.asarray(uni.make_act(unified, 3)(params, obs, key))
    if name == "iql" and not deterministic_eval:
        mean, log_std = method.Actor(3, standalone.hidden_dims).apply(params, obs)
        theirs = mean + np.exp(log_std) * jax.random.normal(key, mean.shape)
    else:
        theirs = method.make_act(standalone, 3)(params, obs, key)
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-6)
    assert deterministic_eval or not np.allclose(
        ours,
        uni.make_act(dataclasses.replace(unified, deterministic_eval=True), 3)(params, obs, key),
    )


def test_the_critics_cosine_schedule_spans_all_its_steps(pendulum_random):
    """With 2 critic steps an update, the critics' cosine schedule runs over 2 x num_updates steps:
    the last update still moves the critics (a schedule over num_updates would have reached 0
    halfway)."""
    args = config_args(
        "iql",
        awr_temperature=3.0,
        value_expectile=0.7,
        batch_size=16,
        actor_hidden_dims=(8,),
        critic_hidden_dims=(8,),
        num_updates=10,
        critic_updates_per_step=2,
        lr_schedule="cosine",
    )
    data = jax.device_put(uni.load_dataset(pendulum_random)[0])
    step = jax.jit(uni.make_train_step(args, data))
    state = uni.create_state(args, 4, 1, jax.random.PRNGKey(0))
    for i in range(args.num_updates):
        before, (state, _) = state, step(state, jax.random.PRNGKey(i))
    moved = [
        float(np.abs(a - b).max())
        for a, b in zip(jax.tree.leaves(state.critic.params), jax.tree.leaves(before.critic.params))
    ]
    assert max(moved) > 0 and int(state.critic.opt_state[0].count) == 2 * args.num_updates


def test_the_new_methods_differ_from_the_papers_rebrac_only_in_what_they_add():
    """rebrac.yaml (the paper's ReBRAC, actor LayerNorm on) is the like-for-like baseline: TD3-AWR
    adds the AWR switches, MoBRAC the world model, and nothing else differs."""
    base = config("rebrac")
    assert base["actor_ln"] == {"value": True}
    for name, added in (
        ("td3_awr", {"use_awr", "awr_temperature", "value_expectile"}),
        ("mobrac", {"model_based"} | MODEL_SETTINGS),
    ):
        other = config(name)
        assert {k for k in base.keys() | other.keys() if base.get(k) != other.get(k)} <= added, name


@pytest.mark.parametrize("rollout_length", [1, 3])
def test_model_rollouts_store_the_policys_action_at_the_next_state(
    rollout_length, pendulum_model, pendulum_random
):
    """MoBRAC's critic BC term reads a' of each model row: the policy's action at that row's
    next_obs (the released rollout's policy(next_obs)), never the row's own action, also at a
    rollout's last step (every row, at rollout_length 1)."""
    _, path = pendulum_model
    args = config_args(
        "mobrac",
        dataset=pendulum_random,
        dynamics=str(path),
        actor_bc_coef=0.1,
        critic_bc_coef=0.01,
        rollout_length=rollout_length,
        rollout_batch_size=64,
        penalty_coef=0.5,
        **RUN,
    )
    data = jax.device_put(uni.load_dataset(pendulum_random)[0])
    state = uni.create_state(args, 4, 1, jax.random.PRNGKey(0))
    state, _ = uni.rollout(args, state, data, jax.random.PRNGKey(1))
    size = int(state.buffer.sizes[0])
    rows = jax.tree.map(lambda x: x[0, :size], state.buffer.data)
    policy = np.clip(state.actor.apply_fn(state.actor.params, rows.next_obs), -1, 1)
    assert size > 0 and not np.allclose(rows.next_action, rows.action, atol=1e-3)
    np.testing.assert_allclose(rows.next_action, policy, rtol=1e-5, atol=1e-6)


def test_released_unified_iql_critic_target_and_value_loss(hopper_random):
    """The released unified file's IQL, one update, each loss the formula's value:
    `--value_target False` regresses the critic on r + gamma (1 - d) min_n Q'_n(s', a'), a' the
    policy's sample at s' drawn with the critic step's key (the config has no target noise), not
    on V(s'); `--value_critic online` regresses V on the online critics after their step, not on
    the target critics (moved away from them here, so reading one for the other shows)."""
    small = dict(batch_size=32, actor_hidden_dims=(16, 16), critic_hidden_dims=(16, 16))
    args = config_args("iql", value_target=False, value_critic="online", **small)
    data = jax.device_put(uni.load_dataset(hopper_random)[0])
    state = uni.create_state(args, 11, 3, jax.random.PRNGKey(0))
    state = state._replace(
        critic_target=jax.tree.map(lambda x: 1.5 * x + 0.01, state.critic_target)
    )
    rng = jax.random.PRNGKey(1)
    after, metrics = jax.jit(uni.make_train_step(args, data))(state, rng)
    rng_batch, rng_critic = jax.random.split(rng, 5)[:2]
    batch = uni.sample_batch(data, args.batch_size, rng_batch)
    mean, log_std = state.actor.apply_fn(state.actor.params, batch.next_obs)
    sample = mean + np.exp(log_std) * jax.random.normal(rng_critic, mean.shape)
    next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, np.clip(sample, -1, 1))
    target = batch.reward + args.gamma * (1 - batch.done) * next_q.min(0)
    q = state.critic.apply_fn(state.critic.params, batch.obs, batch.action)
    critic_loss = ((q - target) ** 2).mean(1).sum()
    np.testing.assert_allclose(metrics["critic_loss"], critic_loss, rtol=1e-5)
    q_online = after.critic.apply_fn(after.critic.params, batch.obs, batch.action).min(0)
    u = q_online - state.value.apply_fn(state.value.params, batch.obs)
    value_loss = (np.abs(args.value_expectile - (u < 0)) * u**2).mean()
    np.testing.assert_allclose(metrics["value_loss"], value_loss, rtol=1e-5)
    # the defaults read V(s') and the target critics: other losses on the same batch
    default = config_args("iql", **small)
    _, ours = jax.jit(uni.make_train_step(default, data))(state, rng)
    assert abs(float(ours["critic_loss"]) - float(critic_loss)) > 1e-3 * abs(float(critic_loss))
    assert abs(float(ours["value_loss"]) - float(value_loss)) > 1e-3 * abs(float(value_loss))


def test_the_gaussian_log_density_takes_actions_of_any_leading_shape():
    """log N(x; mean, std) summed over the last axis (the action's): (2, 5, |A|) inputs give the
    (2, 5) densities of the five-row calls, each the sum of the per-dimension normal log-densities
    by hand."""
    r = np.random.default_rng(0)
    x, mean, log_std = (r.normal(size=(2, 5, 3)).astype(np.float32) for _ in range(3))
    got = np.asarray(uni.gaussian_log_prob(x, mean, log_std))
    by_hand = -0.5 * ((x - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    assert got.shape == (2, 5)
    np.testing.assert_allclose(got, by_hand.sum(-1), rtol=1e-5)
