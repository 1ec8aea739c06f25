"""Training throughput of a method through its own plain loop, through the runner, and (optionally)
through another checkout's file, side by side: interleaved rounds, median of the rounds.

    python benchmarks/loop_overhead.py --method td3_bc
    python benchmarks/loop_overhead.py --method sac_n --baseline_repo /path/to/older/checkout

Each variant runs as its own process on the same dataset and settings; its figure is the
updates/s of its last training chunk, worked out from the cumulative rates it prints (so compile
time and evaluation are left out).
"""

import re
import statistics
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import tyro

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Bench:
    method: str = "td3_bc"  # file name in algorithms/ without .py
    dataset: str | None = None  # default: the method's default dataset (the embedded one)
    chunk_updates: int = 500  # updates per compiled chunk (the method's eval_interval)
    chunks: int = 3  # chunks per run; the last one is timed
    rounds: int = 3  # interleaved rounds; the figure is the median
    baseline_repo: str | None = None  # another checkout whose algorithms/<method>.py is timed too


def last_chunk_rate(output: str, chunk: int) -> float:
    """Updates/s of the last chunk, from the cumulative rates the progress lines print (this
    version prints 'N/s', earlier ones 'N updates/s')."""
    rates = [float(r) for r in re.findall(r"(\d+(?:\.\d+)?)(?:/s| updates/s)", output)]
    if len(rates) < 2:
        raise SystemExit(f"error: no progress lines to time in:\n{output[-2000:]}")
    before, last = (len(rates) - 1) * chunk / rates[-2], len(rates) * chunk / rates[-1]
    return chunk / (last - before)


def run_variant(command: list[str], cwd: Path, chunk: int) -> float:
    out = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"error: {' '.join(command)} failed:\n{out.stderr[-2000:]}")
    return last_chunk_rate(out.stdout, chunk)


def main(bench: Bench):
    flags = ["--num_updates", str(bench.chunk_updates * bench.chunks)]
    flags += ["--eval_interval", str(bench.chunk_updates), "--eval_episodes", "1"]
    flags += ["--eval_workers", "1", "--eval_final_episodes", "1"]
    flags += ["--dataset", bench.dataset] if bench.dataset else []
    file = f"algorithms/{bench.method}.py"
    variants = {
        "file": ([sys.executable, file], REPO),
        "runner": ([sys.executable, "-m", "unifloral_kit.run", file], REPO),
    }
    if bench.baseline_repo:
        variants["baseline"] = ([sys.executable, file], Path(bench.baseline_repo))
    rates: dict = {name: [] for name in variants}
    with tempfile.TemporaryDirectory() as results:
        for i in range(bench.rounds):
            for name, (command, cwd) in variants.items():
                argv = [*command, *flags, "--results_dir", results]
                rates[name].append(run_variant(argv, cwd, bench.chunk_updates))
                print(f"round {i + 1} {name}: {rates[name][-1]:.1f} updates/s", flush=True)
    print(f"\n{bench.method}, chunks of {bench.chunk_updates} updates, median of {bench.rounds}:")
    for name, values in rates.items():
        print(f"  {name:8s} {statistics.median(values):8.1f} updates/s  ({values})")
    return {name: statistics.median(values) for name, values in rates.items()}


if __name__ == "__main__":
    main(tyro.cli(Bench, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
