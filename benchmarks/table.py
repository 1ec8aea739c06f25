"""One table: every method at its paper settings, 1 and N policies in one compiled program, on this
machine.

    python benchmarks/table.py                            # CPU: N = 1, 4, 8
    python benchmarks/table.py --policies 1 8 20 --scale 10   # a GPU (benchmarks/gpu.sh): longer
    chunks

Each row is benchmarks/throughput.py for one (method, N): steady updates/s of each policy and in
all, the 1M-update time, matmul FLOP/s against the machine's f32 matmul peak (measured in the same
call), and evaluation env-steps/s with synchronous and subprocess workers. The model-based methods
need a world model for the dataset; one is trained first (5 epochs) if there is none.
"""

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import throughput  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CHUNK = {
    "bc": 2000,
    "td3_bc": 400,
    "iql": 500,
    "rebrac": 40,
    "sac_n": 60,
    "edac": 40,
    "cql": 4,
    "dt": 10,
    "mopo": 60,
    "morel": 60,
    "combo": 8,
}  # updates per timed call at N = 1 on a 2-core CPU (about 2 s)


@dataclass
class Table:
    methods: tuple[str, ...] = tuple(CHUNK)
    policies: tuple[int, ...] = (1, 4, 8)  # N policies in one program
    scale: float = 1.0  # multiplies every chunk (a GPU runs far more updates per second)
    eval_episodes: int = 4  # episodes for the env-steps/s figure
    budget_s: float = 1e9  # skip the remaining rows once this much time has passed


def main(t: Table):
    start, rows = time.time(), []
    for method in t.methods:
        if method in ("mopo", "morel", "combo") and not list(
            (REPO / "results" / "dynamics").glob("*.dynamics")
        ):
            subprocess.run(
                [sys.executable, str(REPO / "algorithms/dynamics.py"), "--num_epochs", "5"],
                cwd=REPO,
                check=True,
                stdout=subprocess.DEVNULL,
            )
        for n in t.policies:
            if time.time() - start > t.budget_s:
                print(f"skipped {method} N={n}: the time budget is spent", flush=True)
                continue
            bench = throughput.Bench(
                method=method,
                chunk_updates=max(1, int(CHUNK.get(method, 100) * t.scale)),
                chunks=2,
                eval_episodes=t.eval_episodes,
                num_policies=n,
            )
            rows.append((method, n, throughput.run(bench, [])))
    print(
        "\n| method | N | updates/s, each policy | policy-updates/s | vs N=1 | 1M updates, min "
        "| matmul GFLOP/s | of peak | env-steps/s sync / async |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    single = {m: f["policy_updates_per_s"] for m, n, f in rows if n == 1}
    for method, n, f in rows:
        gflops = f["flops_per_update"] * f["policy_updates_per_s"] / 1e9
        print(
            f"| {method} | {n} | {f['updates_per_s']:,.1f} | {f['policy_updates_per_s']:,.1f} | "
            f"{f['policy_updates_per_s'] / single.get(method, f['policy_updates_per_s']):.2f}x "
            f"| {1e6 / f['updates_per_s'] / 60:,.1f} | "
            f"{gflops:,.1f} | {gflops * 1e9 / f['matmul_peak_flops']:.0%} | "
            f"{f.get('env_steps_per_s_sync', f['env_steps_per_s']):,.0f} / "
            f"{f.get('env_steps_per_s_async', float('nan')):,.0f} |"
        )
    print(f"\ntotal {time.time() - start:.0f} s")


if __name__ == "__main__":
    main(tyro.cli(Table, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
