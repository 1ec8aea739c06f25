"""The SAC family's update order, ours against the released files', on the learning tests' budget.

    python benchmarks/update_order.py                          # SAC-N, EDAC and CQL, seeds 0-4
    python benchmarks/update_order.py --methods sac_n --seeds 0 1

Ours updates the critic, then the actor, then the temperature (with the actor step's own sample);
the released files update the temperature (with a sample of its own), then the actor, then the
critic, so the critic's target and CQL's policy samples read the just-updated actor and
temperature. This runs each method file as it is and as the same file with its three update calls
in the released order (the Polyak average stays after the critic step), same seeds, same data, on
the random InvertedPendulum fixture with test_ensemble_methods_beat_the_random_dataset's settings,
and prints each seed's final mean return in both orders.
"""

import statistics
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

import conftest  # noqa: E402  (a temporary Minari root, before minari is imported)
from unifloral_kit.methods import load_method  # noqa: E402
from unifloral_kit.records import load_record  # noqa: E402

OURS = """\
        state, critic_loss = update_critic(state, batch, rng_critic)
        state, actor_loss, log_prob = update_actor(state, batch, rng_actor)
        state = update_alpha(state, jax.lax.stop_gradient(log_prob))
"""
RELEASED = """\
        actor = state.actor
        sample = sample_action(actor.apply_fn, actor.params, batch.obs, jax.random.fold_in(rng, 1))
        state = update_alpha(state, jax.lax.stop_gradient(sample[1].mean()))
        state, actor_loss, log_prob = update_actor(state, batch, rng_actor)
        state, critic_loss = update_critic(state, batch, rng_critic)
"""
FAST = dict(eval_interval=1000, eval_episodes=3, eval_workers=5, eval_final_episodes=10)
FAST.update(batch_size=64, hidden_dims=(64, 64), num_updates=2000)
OVERRIDES = {  # test_ensemble_methods_beat_the_random_dataset's
    "sac_n": {"num_critics": 5},
    "edac": {"num_critics": 5},
    "cql": {"num_critics": 2, "cql_num_samples": 4, "actor_lr": 3e-4, "deterministic_eval": True},
}


@dataclass
class Options:
    methods: tuple[str, ...] = ("sac_n", "edac", "cql")  # SAC-family method files
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)  # one run per seed and order


def released_order(name: str, folder: Path):
    """The method file with its update calls in the released order, as a module."""
    source = (REPO / "algorithms" / f"{name}.py").read_text()
    if source.count(OURS) != 1:
        raise SystemExit(f"error: {name}.py does not have the three update calls this rewrites")
    path = folder / f"{name}.py"
    path.write_text(source.replace(OURS, RELEASED))
    return load_method(path)


def main(opts: Options) -> None:
    dataset = conftest.make_pendulum_random()
    baseline = conftest.episode_mean_return(dataset)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in opts.methods:
            modules = {"ours": load_method(name), "released": released_order(name, Path(tmp))}
            returns = {order: [] for order in modules}
            for seed in opts.seeds:
                for order, module in modules.items():  # interleaved: same seed, both orders
                    settings = {**FAST, **OVERRIDES.get(name, {})}
                    args = module.Args(seed=seed, dataset=dataset, results_dir=tmp, **settings)
                    returns[order].append(float(load_record(module.main(args)).returns.mean()))
            rows.append((name, returns))
    print(f"\nDataset mean return (the learning test's baseline): {baseline:.1f}")
    print(
        f"| method | order | final mean return, seeds {', '.join(map(str, opts.seeds))} | median |"
    )
    print("|---|---|---|---|")
    for name, returns in rows:
        for order, values in returns.items():
            cells = ", ".join(f"{v:.1f}" for v in values)
            print(f"| {name} | {order} | {cells} | {statistics.median(values):.1f} |")


if __name__ == "__main__":
    main(tyro.cli(Options))
