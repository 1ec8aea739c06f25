"""The model-based family: the released code's forms against ours, on the learning tests' budget.

    python benchmarks/released_forms.py                       # every comparison, seeds 0-4
    python benchmarks/released_forms.py --methods mopo --seeds 0 1

Two comparisons, same seeds, same data (the random InvertedPendulum fixture, whose mean return is
the learning tests' baseline), runs interleaved:

- each method's released form, every flag of it, against ours (the defaults) for MOPO, MOReL,
  COMBO and MoBRAC: D4RL's qlearning_dataset rows for the method's real batches and the world
  model's training (`--transitions released` on both), the world model with the released
  termination rules (`python algorithms/dynamics.py --transitions released --termination
  released`), the released rollout (`--rollout_buffer released --rollout_past_terminal True
  --rollout_nonfinite store`, MoBRAC also `--rollout_clip False`),
  MOReL's released statistic (`--threshold_stat released`), COMBO's released loss
  (`--cql_estimator released --cql_push_down False`) and the released divergence
  (`--on_divergence released`, the default); both forms at the released real ratios (MOReL's
  0.01, so its batches are of 256 rows, 2 of them real); `--released buffer` runs the buffer flag
  alone on our world model;
- MOPO on our world model (the released recipe) against one trained with MBPO's recipe
  (`--activation swish --standardise True --member_order own --patience 10`, the fixture's
  settings before the released recipe became the default).

Prints each seed's gain over the dataset's mean return, and which runs diverged.
"""

import statistics
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

import conftest  # noqa: E402  (a temporary Minari root, before minari is imported)
from helpers import EVAL, FAST, unifloral_config_args  # noqa: E402
from unifloral_kit.methods import load_method  # noqa: E402
from unifloral_kit.records import load_record  # noqa: E402

MODEL = dict(num_epochs=60, num_layers=3, layer_size=64, batch_size=64)  # the fixture's
MBPO = dict(activation="swish", standardise=True, member_order="own", patience=10)
MODEL_BASED = dict(**FAST, num_critics=5, rollout_batch_size=500, rollout_interval=250)
SETTINGS = {  # the learning tests' (test_mopo_beats_..., test_mobrac_sweeps_...; MOReL and COMBO
    # at MOPO's budget, MOReL at its released real ratio in batches that hold real rows)
    "mopo": dict(**MODEL_BASED, num_updates=3000),
    "morel": dict(**{**MODEL_BASED, "batch_size": 256}, num_updates=3000, real_ratio=0.01),
    "combo": dict(**MODEL_BASED, num_updates=3000, cql_num_samples=4),
    "mobrac": dict(
        **EVAL,
        batch_size=64,
        actor_hidden_dims=(64, 64),
        critic_hidden_dims=(64, 64),
        num_updates=2000,
        rollout_batch_size=500,
        rollout_interval=250,
        rollout_length=5,
        actor_bc_coef=0.1,
        critic_bc_coef=0.01,
        penalty_coef=1.0,
    ),
}


@dataclass
class Options:
    methods: tuple[str, ...] = ("mopo", "morel", "combo", "mobrac")  # model-based methods
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)  # one run per seed and form
    world_model: bool = True  # also MOPO on the released world model against MBPO's
    # form: each method's released form, every flag (world model, rollout, statistic, loss,
    # divergence); buffer: --rollout_buffer released alone, on our world model
    released: Literal["form", "buffer"] = "form"


RELEASED_ROLLOUT = dict(rollout_past_terminal=True, rollout_nonfinite="store")
RELEASED_METHOD = {  # each method's released flags besides its rollout's
    "morel": dict(threshold_stat="released"),
    "combo": dict(cql_estimator="released", cql_push_down=False),
    "mobrac": dict(rollout_clip=False),
}
RELEASED_WORLD_MODEL = dict(transitions="released", termination="released")


def run(name: str, seed: int, dataset: str, model: Path, results: str, **flags) -> float:
    """The final policy's mean return of one run (its update of divergence printed, if any)."""
    common = dict(seed=seed, dataset=dataset, dynamics=str(model), results_dir=results)
    if name == "mobrac":
        module = load_method("unifloral")
        args = unifloral_config_args("mobrac", **SETTINGS[name], **common, **flags)
    else:
        module = load_method(name)
        args = module.Args(**SETTINGS[name], **common, **flags)
    record = load_record(module.main(args))
    if record.meta["diverged_at"] is not None:
        DIVERGED.append(f"{name} seed {seed} {flags}: diverged at {record.meta['diverged_at']}")
    return float(record.returns.mean())


DIVERGED: list[str] = []


def released_flags(name: str, released: str) -> dict:
    """What besides --rollout_buffer released gives the released form of `name`."""
    if released == "buffer":
        return {}
    flags = {**RELEASED_ROLLOUT, **RELEASED_METHOD.get(name, {}), "on_divergence": "released"}
    return {**flags, "transitions": "released"}  # the real rows: D4RL's qlearning_dataset


def table(title: str, rows: dict, baseline: float, seeds) -> None:
    print(f"\n{title} (gain over the dataset's mean return {baseline:.1f})")
    print(f"| method | form | gain, seeds {', '.join(map(str, seeds))} | median |")
    print("|---|---|---|---|")
    for (name, form), returns in rows.items():
        gains = [r - baseline for r in returns]
        cells = ", ".join(f"{g:.1f}" for g in gains)
        print(f"| {name} | {form} | {cells} | {statistics.median(gains):.1f} |")


def main(opts: Options) -> None:
    dataset = conftest.make_pendulum_random()
    baseline = conftest.episode_mean_return(dataset)
    dynamics = load_method("dynamics")
    buffers, models = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        released = dynamics.main(dynamics.Args(dataset=dataset, results_dir=tmp, **MODEL))
        # the released form's world model: qlearning_dataset's transitions, the released rules
        form = RELEASED_WORLD_MODEL if opts.released == "form" else {}
        stepped = dynamics.main(dynamics.Args(dataset=dataset, results_dir=tmp, **MODEL, **form))
        if opts.world_model:
            mbpo = dynamics.main(dynamics.Args(dataset=dataset, results_dir=tmp, **MODEL, **MBPO))
        for seed in opts.seeds:
            for name in opts.methods:
                for form in ("fifo", "released"):  # interleaved: same seed, both buffers
                    flags = released_flags(name, opts.released) if form == "released" else {}
                    model = stepped if form == "released" else released
                    ret = run(name, seed, dataset, model, tmp, rollout_buffer=form, **flags)
                    buffers.setdefault((name, form), []).append(ret)
            if opts.world_model:
                models.setdefault(("mopo", "released recipe"), []).append(
                    buffers[("mopo", "fifo")][-1]
                    if "mopo" in opts.methods
                    else run("mopo", seed, dataset, released, tmp)
                )
                models.setdefault(("mopo", "MBPO recipe"), []).append(
                    run("mopo", seed, dataset, mbpo, tmp)
                )
    table("Released forms", buffers, baseline, opts.seeds)
    if opts.world_model:
        table("World model", models, baseline, opts.seeds)
    print("\nDiverged runs:", "; ".join(DIVERGED) if DIVERGED else "none")


if __name__ == "__main__":
    main(tyro.cli(Options, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
