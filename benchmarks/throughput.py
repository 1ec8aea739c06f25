"""Throughput of a method file: compile time, steady-state updates/s and gradient steps/s, matmul
FLOP/s against this machine's measured f32 matmul peak, evaluation env-steps/s, peak memory.

    python benchmarks/throughput.py --method td3_bc
    python benchmarks/throughput.py --method bc --dataset hopper-medium --chunks 5 --chunk_updates
    1000

Any method file plugs in: it only needs the shared blocks plus create_state / make_train_step /
make_act, which every method file defines; N policies are packed into one program as the runner
packs them (`--num_policies`). Flags after `--` go to the method's own Args, e.g.
`-- --batch_size 1024`.
"""

import dataclasses
import resource
import sys
import time
from dataclasses import dataclass

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
import tyro

from unifloral_kit import eval_envs
from unifloral_kit import run as runner
from unifloral_kit.methods import load_method


@dataclass
class Bench:
    method: str = "td3_bc"  # file name in algorithms/ without .py
    dataset: str | None = None  # default: the method's default dataset (the embedded one)
    chunk_updates: int = 2500  # updates per compiled lax.scan call (the method's eval_interval)
    chunks: int = 4  # timed calls after the compiling one
    eval_episodes: int = 20  # episodes for the env-steps/s figure
    eval_workers: int = 20  # parallel evaluation environments
    # evaluation backends to time (the first gives env_steps_per_s)
    eval_backends: tuple[str, ...] = ("sync", "async")
    num_policies: int = 1  # N policies in one program (vmapped), as the runner packs them


def run(bench: Bench, method_argv: list[str]):
    m = load_method(bench.method)
    args = tyro.cli(
        m.Args, args=method_argv, config=(tyro.conf.FlagConversionOff,), use_underscores=True
    )
    args.dataset = bench.dataset or args.dataset
    data, info = m.load_dataset(args.dataset)
    obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
    n = bench.num_policies
    runs = runner.policy_args(args, n, {})
    pack = runner.Pack(
        [m.create_state(a, obs_dim, action_dim, jax.random.PRNGKey(a.seed)) for a in runs]
    )
    state, data = pack.state, jax.device_put(data)
    chunk_args = dataclasses.replace(args, eval_interval=bench.chunk_updates)
    train_chunk = runner.make_train_chunk(m, chunk_args, pack, {})

    def keys(i):
        return pack.keys(jax.random.split(jax.random.PRNGKey(i), n))

    t0 = time.time()
    compiled = train_chunk.lower(state, data, keys(1), {}).compile()
    compile_time = time.time() - t0
    state, *_ = jax.block_until_ready(compiled(state, data, keys(1), {}))  # warm-up
    times = []
    for i in range(bench.chunks):
        t0 = time.time()
        state, *_ = jax.block_until_ready(compiled(state, data, keys(2 + i), {}))
        times.append(time.time() - t0)
    steady = bench.chunk_updates / np.median(times)
    flops = update_flops(m, args, pack.policy(state, 0), data)
    params = pack.policy(state, 0).actor.params
    peak = matmul_peak_flops()
    critic_steps = (
        getattr(args, "critic_updates_per_step", 1) if getattr(state, "critic", {}) else 0
    )

    act = m.make_act(args, action_dim)
    policy = {
        "actor": params,
        "obs_mean": np.zeros(obs_dim, np.float32),
        "obs_std": np.ones(obs_dim, np.float32),
    }
    # compile for this worker count
    m.evaluate(act, policy, info, bench.eval_workers, bench.eval_workers, 0)
    # the steps each evaluation's environments took, read when they are closed
    env_rates, taken, close = {}, [], eval_envs.EvalEnvs.close

    def counting_close(self):
        taken.append(self.steps)
        close(self)

    eval_envs.EvalEnvs.close = counting_close
    # the same seeded episodes on each backend (subprocess start-up included)
    for backend in bench.eval_backends:
        taken.clear()
        t0 = time.time()
        backend_info = info._replace(vector_backend=backend)
        m.evaluate(act, policy, backend_info, bench.eval_episodes, bench.eval_workers, 0)
        env_rates[backend] = sum(taken) / (time.time() - t0)
    eval_envs.EvalEnvs.close = close
    env_rate = env_rates[bench.eval_backends[0]]

    peak_host = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB on Linux
    device = jax.devices()[0]
    stats = device.memory_stats() or {}
    peak_device = stats.get("peak_bytes_in_use")
    print(
        f"method {bench.method} | dataset {info.dataset_id} ({len(data.obs)} transitions) | "
        f"device {device.platform}"
    )
    print(
        f"  batch {args.batch_size} | compile {compile_time:.1f} s | steady {steady:,.0f} "
        f"updates/s ({1e3 / steady:.2f} ms/update; {1e6 / steady / 60:.1f} min per 1M updates)"
        + (
            f" for each of {n} policies in one program: {n * steady:,.1f} policy-updates/s in all"
            if n > 1
            else ""
        )
    )
    print(
        f"  gradient steps/s: critic {critic_steps * steady:,.1f}, actor {steady:,.1f} "
        f"({critic_steps} critic and 1 actor step per update)"
    )
    if flops:
        print(
            f"  {flops / 1e6:,.2f} matmul MFLOP per update (counted from the jaxpr) -> "
            f"{n * flops * steady / 1e9:,.2f} GFLOP/s, "
            f"{n * flops * steady / peak:.0%} of this machine's f32 matmul peak ({peak / 1e9:,.1f} "
            "GFLOP/s, measured now)"
        )
    print(
        f"  evaluation ({bench.eval_workers} workers): "
        + ", ".join(f"{b} {r:,.0f} env-steps/s" for b, r in env_rates.items())
    )
    print(
        f"  peak memory: host {peak_host:,.0f} MiB"
        + (f", device {peak_device / 2**20:,.0f} MiB" if peak_device else "")
    )
    return {
        "compile_s": compile_time,
        "updates_per_s": steady,
        "env_steps_per_s": env_rate,
        "peak_host_mib": peak_host,
        "critic_steps_per_s": critic_steps * steady,
        "actor_steps_per_s": steady,
        "flops_per_update": flops,
        "num_policies": n,
        "policy_updates_per_s": n * steady,
        **{f"env_steps_per_s_{b}": r for b, r in env_rates.items()},
        "matmul_peak_flops": peak,
    }


def update_flops(m, args, state, data) -> float:
    """Matmul FLOPs of one update, counted from its jaxpr: every dot_general, each scan body times
    its length, a cond at its cheaper branch, so a model-based update leaves out the rollout it runs
    once every rollout_interval updates. (XLA's cost analysis counts a loop body once: it gives
    TD3-BC's update with 1, 2 or 4 critic steps the same 498.65 MFLOP.)"""

    def count(jaxpr) -> float:
        total = 0.0
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                (contract, _), _ = eqn.params["dimension_numbers"]
                lhs = eqn.invars[0].aval.shape
                total += (
                    2 * np.prod(eqn.outvars[0].aval.shape) * np.prod([lhs[d] for d in contract])
                )
            subs = [
                v
                for v in eqn.params.values()
                if isinstance(v, (jex.core.Jaxpr, jex.core.ClosedJaxpr))
            ]
            branches = [count(b.jaxpr) for b in eqn.params.get("branches", ())]
            total += min(branches, default=0.0) + sum(
                count(getattr(j, "jaxpr", j)) for j in subs
            ) * eqn.params.get("length", 1)
        return total

    return count(jax.make_jaxpr(m.make_train_step(args, data))(state, jax.random.PRNGKey(0)).jaxpr)


def matmul_peak_flops(n: int = 2048, repeats: int = 5) -> float:
    """The best of `repeats` timed n x n f32 matmuls on the default device: what this machine
    reaches at best."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    matmul = jax.jit(lambda x: x @ x)
    jax.block_until_ready(matmul(a))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.time()
        jax.block_until_ready(matmul(a))
        best = min(best, time.time() - t0)
    return 2 * n**3 / best


if __name__ == "__main__":
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    run(
        tyro.cli(
            Bench, args=argv[:split], config=(tyro.conf.FlagConversionOff,), use_underscores=True
        ),
        argv[split + 1 :],
    )
