"""DT's evaluation speed, side by side: the full-context forward pass (every token of every worker's
window, the action read at the newest state token) against the evaluation's forward pass
(`newest_only`: the newest action token left out, the last block computing the newest state token
alone). Rounds interleave the two; medians are printed.

    python benchmarks/dt_eval.py                          # initialised parameters on the embedded
    Hopper dataset python benchmarks/dt_eval.py --record results/dt-....msgpack --episodes 40
"""

import time
from dataclasses import dataclass

import gymnasium as gym
import jax
import numpy as np
import tyro

from unifloral_kit.methods import load_method
from unifloral_kit.records import load_record


@dataclass
class Bench:
    record: str | None = None  # a DT record whose policy to run (default: initialised parameters)
    episodes: int = 100  # episodes per timed evaluation
    workers: int = 20  # evaluation environments
    rounds: int = 3  # timed evaluations of each path, interleaved


def main(bench: Bench):
    dt = load_method("dt")
    try:
        rec = load_record(bench.record) if bench.record else None
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if rec and rec.meta["algorithm"] != "dt":
        raise SystemExit(
            f"error: {bench.record} is a {rec.meta['algorithm']} record; this benchmark runs DT "
            "records"
        )
    args = (
        dt.Args(**{k: v for k, v in rec.meta["args"].items() if k in dt.Args.__dataclass_fields__})
        if rec
        else dt.Args()
    )
    data, info = dt.load_dataset(args.dataset)
    obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
    if rec:
        params, obs_mean, obs_std = (
            rec.params["actor"],
            rec.params["obs_mean"],
            rec.params["obs_std"],
        )
    else:
        params = dt.create_state(args, obs_dim, action_dim, jax.random.PRNGKey(0)).actor.params
        obs_mean, obs_std = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
    saved = {"actor": params, "obs_mean": obs_mean, "obs_std": obs_std}
    model, fast = dt.make_model(args, action_dim), dt.make_act(args, action_dim)
    paths = {
        "full context": fast._replace(predict=jax.jit(lambda p, *c: model.apply(p, *c)[:, -1])),
        "newest only": fast,
    }
    steps, original = [0], gym.vector.SyncVectorEnv.step

    def counting(self, actions):
        steps[0] += self.num_envs
        return original(self, actions)

    gym.vector.SyncVectorEnv.step = counting
    rates, returns = {name: [] for name in paths}, {}
    for name, policy in paths.items():  # compile for this worker count, untimed
        dt.evaluate(policy, saved, info, bench.workers, bench.workers, 0)
    for _ in range(bench.rounds):
        for name, policy in paths.items():
            steps[0], t0 = 0, time.time()
            returns[name] = dt.evaluate(policy, saved, info, bench.episodes, bench.workers, 1)
            rates[name].append(steps[0] / (time.time() - t0))
    gym.vector.SyncVectorEnv.step = original
    print(
        f"DT evaluation, {info.env_spec.id}, {bench.workers} workers, {bench.episodes} episodes "
        f"({'record ' + bench.record if rec else 'initialised parameters'}; mean return "
        + ", ".join(f"{name} {r.mean():.1f}" for name, r in returns.items())
        + ")"
    )
    for name, r in rates.items():
        print(
            f"  {name:13s} median {np.median(r):7,.0f} env-steps/s  (rounds: "
            f"{', '.join(f'{x:,.0f}' for x in r)})"
        )
    return {name: float(np.median(r)) for name, r in rates.items()}


if __name__ == "__main__":
    main(tyro.cli(Bench, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
