"""Updates/s of unifloral.py under each prior method's config against that method's own file, in one
run.

    python benchmarks/unifloral.py                       # every prior method at its paper settings,
    embedded dataset python benchmarks/unifloral.py --methods td3_bc iql --chunk_updates 500

Each method's standalone Args are its defaults; the unified run is configs/unifloral/<method>.yaml
carrying the same settings (the pair the equivalence tests compare). The two compiled programs run
interleaved, and the median of `--repeats` timed chunks is reported, so the machine's drift hits
both alike.
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import unifloral_args, unifloral_config_args  # noqa: E402

from unifloral_kit.methods import load_method  # noqa: E402


@dataclass
class Bench:
    methods: tuple[str, ...] = ("bc", "td3_bc", "iql", "rebrac", "sac_n", "edac")
    new_methods: tuple[str, ...] = ("td3_awr", "mobrac")  # configs with no standalone file
    dataset: str | None = None  # default: the methods' default (the embedded dataset)
    chunk_updates: int = 200  # updates per compiled lax.scan call
    repeats: int = 3  # timed calls per program, interleaved


def compiled_chunk(module, args, data, obs_dim, action_dim, n):
    state = module.create_state(args, obs_dim, action_dim, jax.random.PRNGKey(0))
    chunk = jax.jit(
        lambda s, k: jax.lax.scan(module.make_train_step(args, data), s, jax.random.split(k, n))
    )
    state, _ = jax.block_until_ready(chunk(state, jax.random.PRNGKey(1)))  # compile and warm up
    return chunk, state


def main(bench: Bench):
    rows = []
    for name in bench.methods:
        method, uni = load_method(name), load_method("unifloral")
        standalone = method.Args(**({"dataset": bench.dataset} if bench.dataset else {}))
        unified = unifloral_args(name, standalone)
        data, _ = method.load_dataset(standalone.dataset)
        obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
        data = jax.device_put(data)
        programs = [
            compiled_chunk(m, a, data, obs_dim, action_dim, bench.chunk_updates)
            for m, a in ((method, standalone), (uni, unified))
        ]
        times = [[], []]
        for r in range(bench.repeats):
            for i, (chunk, state) in enumerate(programs):
                t0 = time.time()
                jax.block_until_ready(chunk(state, jax.random.PRNGKey(2 + r)))
                times[i].append(time.time() - t0)
        rates = [bench.chunk_updates / np.median(t) for t in times]
        rows.append((name, *rates))
        print(
            f"{name:8s} standalone {rates[0]:8.1f} updates/s | unifloral {rates[1]:8.1f} "
            "updates/s | "
            f"ratio {rates[1] / rates[0]:.2f}",
            flush=True,
        )
    for name in bench.new_methods:  # the config's fixed settings, the Args' defaults elsewhere
        uni = load_method("unifloral")
        args = unifloral_config_args(name, **({"dataset": bench.dataset} if bench.dataset else {}))
        data, _ = uni.load_dataset(args.dataset)
        obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
        chunk, state = compiled_chunk(
            uni, args, jax.device_put(data), obs_dim, action_dim, bench.chunk_updates
        )
        times = []
        for r in range(bench.repeats):
            t0 = time.time()
            jax.block_until_ready(chunk(state, jax.random.PRNGKey(2 + r)))
            times.append(time.time() - t0)
        rows.append((name, float("nan"), bench.chunk_updates / np.median(times)))
        print(f"{name:8s} unifloral {rows[-1][2]:8.1f} updates/s (no standalone file)", flush=True)
    print("\n| method | standalone, updates/s | unifloral, updates/s | ratio |\n|---|---|---|---|")
    for name, a, b in rows:
        print(f"| {name} | {a:.1f} | {b:.1f} | {b / a:.2f} |")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Bench, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
