"""Throughput of a method file: compile time, steady-state updates/s and gradient steps/s, FLOP/s against this machine's
measured f32 matmul peak, evaluation env-steps/s, peak memory.

    python benchmarks/throughput.py --method td3_bc
    python benchmarks/throughput.py --method bc --dataset hopper-medium --chunks 5 --chunk_updates 1000

Any method file plugs in: it only needs the shared blocks plus create_state / make_train_step /
make_act, which every method file defines. Flags after `--` go to the method's own Args,
e.g. `-- --batch_size 1024`.
"""

import resource
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import tyro

from evaluation.methods import load_method

@dataclass
class Bench:
    method: str = "td3_bc"  # file name in algorithms/ without .py
    dataset: str | None = None  # default: the method's default dataset (the embedded one)
    chunk_updates: int = 2500  # updates per compiled lax.scan call (the method's eval_interval)
    chunks: int = 4  # timed calls after the compiling one
    eval_episodes: int = 20  # episodes for the env-steps/s figure
    eval_workers: int = 20  # parallel evaluation environments


def run(bench: Bench, method_argv: list[str]):
    m = load_method(bench.method)
    args = tyro.cli(m.Args, args=method_argv, config=(tyro.conf.FlagConversionOff,), use_underscores=True)
    args.dataset = bench.dataset or args.dataset
    data, info = m.load_dataset(args.dataset)
    obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
    state = m.create_state(args, obs_dim, action_dim, jax.random.PRNGKey(0))
    data = jax.device_put(data)

    @jax.jit
    def train_chunk(state, data, rng):
        return jax.lax.scan(m.make_train_step(args, data), state, jax.random.split(rng, bench.chunk_updates))

    t0 = time.time()
    compiled = train_chunk.lower(state, data, jax.random.PRNGKey(1)).compile()
    compile_time = time.time() - t0
    state, _ = jax.block_until_ready(compiled(state, data, jax.random.PRNGKey(1)))  # warm-up
    times = []
    for i in range(bench.chunks):
        t0 = time.time()
        state, _ = jax.block_until_ready(compiled(state, data, jax.random.PRNGKey(2 + i)))
        times.append(time.time() - t0)
    steady = bench.chunk_updates / np.median(times)
    flops = update_flops(m, args, state, data)
    peak = matmul_peak_flops()
    critic_steps = getattr(args, "critic_updates_per_step", 1) if getattr(state, "critic", {}) else 0

    steps = 0
    original_step = gym.vector.SyncVectorEnv.step

    def counting_step(self, actions):
        nonlocal steps
        steps += self.num_envs
        return original_step(self, actions)

    gym.vector.SyncVectorEnv.step = counting_step
    act = m.make_act(args, action_dim)
    params = state.actor.params
    zeros, ones = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
    m.evaluate(act, params, zeros, ones, info, 2, 2, 0)  # compile the policy
    steps, t0 = 0, time.time()
    m.evaluate(act, params, zeros, ones, info, bench.eval_episodes, bench.eval_workers, 0)
    env_rate = steps / (time.time() - t0)
    gym.vector.SyncVectorEnv.step = original_step

    peak_host = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB on Linux
    device = jax.devices()[0]
    stats = device.memory_stats() or {}
    peak_device = stats.get("peak_bytes_in_use")
    print(f"method {bench.method} | dataset {info.dataset_id} ({len(data.obs)} transitions) | device {device.platform}")
    print(f"  batch {args.batch_size} | compile {compile_time:.1f} s | steady {steady:,.0f} updates/s "
          f"({1e3 / steady:.2f} ms/update; {1e6 / steady / 60:.1f} min per 1M updates)")
    print(f"  gradient steps/s: critic {critic_steps * steady:,.1f}, actor {steady:,.1f} "
          f"({critic_steps} critic and 1 actor step per update)")
    if flops:
        print(f"  {flops / 1e6:,.2f} MFLOP per update (XLA cost analysis) -> {flops * steady / 1e9:,.2f} GFLOP/s, "
              f"{flops * steady / peak:.0%} of this machine's f32 matmul peak ({peak / 1e9:,.1f} GFLOP/s, measured now)")
    print(f"  evaluation {env_rate:,.0f} env-steps/s ({bench.eval_workers} workers)")
    print(f"  peak memory: host {peak_host:,.0f} MiB" + (f", device {peak_device / 2**20:,.0f} MiB" if peak_device else ""))
    return {"compile_s": compile_time, "updates_per_s": steady, "env_steps_per_s": env_rate, "peak_host_mib": peak_host,
            "critic_steps_per_s": critic_steps * steady, "actor_steps_per_s": steady, "flops_per_update": flops,
            "matmul_peak_flops": peak}


def update_flops(m, args, state, data) -> float | None:
    """FLOPs of one compiled update, from XLA's cost analysis of a single train step (a loop body is counted once, so
    the chunk's scan is not used; a model-based update's rollout branch is counted as the compiler reports it)."""
    rng = jax.random.PRNGKey(0)
    analysis = jax.jit(m.make_train_step(args, data)).lower(state, rng).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, (list, tuple)) else analysis
    return float(analysis["flops"]) if analysis and analysis.get("flops", 0) > 0 else None


def matmul_peak_flops(n: int = 2048, repeats: int = 5) -> float:
    """The best of `repeats` timed n x n f32 matmuls on the default device: what this machine reaches at best."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    matmul = jax.jit(lambda x: x @ x)
    jax.block_until_ready(matmul(a))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.time()
        jax.block_until_ready(matmul(a))
        best = min(best, time.time() - t0)
    return 2 * n ** 3 / best


if __name__ == "__main__":
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    run(tyro.cli(Bench, args=argv[:split], config=(tyro.conf.FlagConversionOff,), use_underscores=True), argv[split + 1:])
