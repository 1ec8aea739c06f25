"""Local sweep runner: sample P configurations from a method's config and train them, W at a time.

    python -m unifloral_kit.sweep configs/algorithms/td3_bc.yaml --dataset hopper-medium --runs 20
    --workers 2 python -m unifloral_kit.sweep configs/algorithms/bc.yaml --runs 4 --set
    num_updates=5000 eval_final_episodes=50

Each run gets values drawn uniformly, with replacement, from every `values` list, plus a
fresh seed (drawn without replacement from the config's seed values); the draw is
reproducible from --sweep_seed. Every record lands in --results_dir, logs in
<results_dir>/logs/, each marked with the sweep's group (--group, default the config file's
stem), which the bandit compares as one method. Records of one group share every argument but
the seed and the swept ones: a sweep whose fixed arguments differ from the group's existing
records is refused (name another --group). Rerunning the same command skips the runs whose
records already exist (a run is identified by its sampled arguments, read back from the
records' content), so an interrupted sweep loses at most the runs in flight. The same YAML
works with `wandb sweep`.
"""

import concurrent.futures as cf
import contextlib
import dataclasses
import hashlib
import importlib.util
import io
import json
import os
import queue
import shutil
import subprocess
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
import yaml

from unifloral_kit.checkpoints import newest_checkpoint
from unifloral_kit.methods import load_method
from unifloral_kit.records import iter_records
from unifloral_kit.run import OPTION_NAMES, is_learning_rate

REPO = Path(__file__).resolve().parents[1]


@dataclass
class SweepArgs:
    # wandb-format sweep YAML, e.g. configs/algorithms/td3_bc.yaml
    config: tyro.conf.Positional[str]
    dataset: str | None = None  # overrides the config's dataset
    runs: int = 8  # P: configurations to sample and train
    workers: int = 1  # W: runs in parallel
    results_dir: str = "results"  # where every run writes its record
    sweep_seed: int = 0  # seeds the sampling of configurations and run seeds
    set: tuple[str, ...] = ()  # fixed overrides KEY=VALUE for every run, e.g. num_updates=5000
    group: str | None = None  # sweep group of every record (the bandit's unit); default: stem
    executor: Literal["subprocess", "local", "slurm"] = "subprocess"  # here, or a submitit array
    slurm_partition: str | None = None  # --executor slurm: the partition to submit to
    slurm_time: int = 240  # --executor slurm/local: minutes per run before it is killed
    slurm_gpus: int = 0  # GPUs per run
    slurm_cpus: int = 4  # CPU cores per run
    slurm_mem_gb: int = 16  # memory per run
    wait: bool | None = None  # wait for submitted jobs (default: yes for local, no for slurm)
    # model-based methods: settings of the world model trained if missing
    dynamics_config: str = "configs/dynamics.yaml"
    pack: int = 1  # runs per program (runner's --num_policies): only seeds, floats differ
    devices: str | None = None  # GPUs the local executors share out, e.g. 0,2 (default: every GPU)


class ConfigError(SystemExit):
    pass


def cli_value(v) -> str:
    """How a YAML value reaches the method's tyro CLI (and how wandb passes it)."""
    return str(v) if not isinstance(v, (list, tuple)) else " ".join(map(str, v))


def method_cli(Args, assignments: dict):
    """The method's own CLI on these settings, silenced (it exits on a value it refuses)."""
    argv = [x for k, v in assignments.items() for x in (f"--{k}", *cli_value(v).split(" "))]
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        return tyro.cli(
            Args, args=argv, config=(tyro.conf.FlagConversionOff,), use_underscores=True
        )


def type_name(annotation) -> str:
    """What a setting takes, as its user reads it: "of type int", "one of 'a', 'b'"."""
    if typing.get_origin(annotation) is Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(annotation)))
    name = getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")
    return f"of type {name}"


def parse_method_args(Args, assignments: dict):
    """Parse through the method's real CLI; returns the Args instance, or raises ValueError
    naming the first setting it refuses and the type that setting takes."""
    try:
        return method_cli(Args, assignments)
    except SystemExit:
        types = {f.name: f.type for f in dataclasses.fields(Args)}
        for key, value in assignments.items():
            try:
                method_cli(Args, {key: value})
            except SystemExit:
                if key not in types:
                    raise ValueError(f"{key} is not one of {Args.__name__}'s settings") from None
                raise ValueError(f"{key}={value!r} is not {type_name(types[key])}") from None
        raise ValueError(f"the settings {sorted(assignments)} are not accepted together") from None


def load_config(path: str, dataset: str | None, overrides: tuple[str, ...]):
    """Validate everything before any run starts: program, parameter names, every value's type."""
    try:
        cfg = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"error: cannot read sweep config {path}: {e}")
    if not isinstance(cfg, dict) or "program" not in cfg:
        raise ConfigError(f"error: {path} has no 'program' (the method file to run)")
    program = (
        (REPO / cfg["program"]) if not Path(cfg["program"]).is_absolute() else Path(cfg["program"])
    )
    if not program.exists():
        raise ConfigError(f"error: {path}: program {cfg['program']} does not exist")
    if cfg.get("method", "random") != "random":
        raise ConfigError(
            f"error: {path}: method {cfg['method']!r} is not supported locally (use random)"
        )
    fixed, swept = {}, {}
    for key, spec in (cfg.get("parameters") or {}).items():
        if isinstance(spec, dict) and "value" in spec:
            fixed[key] = spec["value"]
        elif isinstance(spec, dict) and isinstance(spec.get("values"), list) and spec["values"]:
            swept[key] = spec["values"]
        else:
            raise ConfigError(
                f"error: {path}: parameter {key!r} needs 'value' or a non-empty 'values' list"
            )
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"error: --set {item!r} is not KEY=VALUE")
        key, value = item.split("=", 1)
        fixed[key] = yaml.safe_load(value)
        swept.pop(key, None)
    if dataset is not None:
        fixed["dataset"] = dataset
    Args = load_method(program).Args
    fields = {f.name for f in dataclasses.fields(Args)}
    unknown = sorted((set(fixed) | set(swept)) - fields)
    if unknown:
        raise ConfigError(
            f"error: {path}: unknown parameter(s) {unknown} for {program.name} "
            f"(its Args fields: {', '.join(sorted(fields))})"
        )
    if "seed" not in swept:
        raise ConfigError(f"error: {path}: 'seed' must be a swept value (values: [...])")
    for key, values in [(k, [v]) for k, v in fixed.items()] + list(swept.items()):
        for v in values:
            try:
                parse_method_args(Args, {key: v})
            except ValueError as e:
                raise ConfigError(f"error: {path}: {e}, so {program.name} does not accept it")
    return program, Args, fixed, swept


def sample_runs(fixed: dict, swept: dict, runs: int, sweep_seed: int) -> list[dict]:
    """Run i depends on (sweep_seed, i) only, so a larger --runs extends a sweep instead of
    redrawing it."""
    seeds = np.random.default_rng(sweep_seed).permutation(swept["seed"])
    if runs > len(seeds):
        raise ConfigError(
            f"error: {runs} runs need {runs} distinct seeds; the config lists {len(seeds)}"
        )
    out = []
    for i in range(runs):
        rng = np.random.default_rng([sweep_seed, i])
        draw = {k: v[rng.integers(len(v))] for k, v in swept.items() if k != "seed"}
        out.append({**fixed, **draw, "seed": int(seeds[i])})
    return out


def run_key(algorithm: str, parsed_args: dict, keys) -> str:
    """Identity of a run: its algorithm and the values of the sweep's parameters, as parsed by the
    method."""
    subset = {k: parsed_args[k] for k in sorted(keys)}
    return hashlib.sha1(
        json.dumps([algorithm, subset], sort_keys=True, default=list).encode()
    ).hexdigest()[:16]


def canonical(args_obj) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(args_obj), default=list))


def check_group(results_dir: Path, algorithm: str, group: str, planned: dict, swept: set):
    """One group, one method: its records share every argument except the seed and the swept
    ones."""
    ignore = {"seed", "results_dir", *OPTION_NAMES, *swept}
    mine = {k: v for k, v in planned.items() if k not in ignore}
    for rec in iter_records(results_dir) if results_dir.exists() else ():
        theirs = {k: v for k, v in rec.meta["args"].items() if k not in ignore}
        if (rec.meta["algorithm"], rec.meta.get("group"), theirs.get("dataset")) == (
            algorithm,
            group,
            mine["dataset"],
        ) and theirs != mine:
            diff = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
            shown = ", ".join(
                f"{k}={theirs.get(k)!r} there, {mine.get(k)!r} here" for k in diff[:3]
            )
            raise ConfigError(
                f"error: {results_dir} already holds {algorithm} records of group '{group}' on "
                f"{mine['dataset']} with other fixed arguments ({shown}); pass --group NAME for "
                "a new group"
            )


# Started in place of the run's process: it asks the kernel for SIGTERM when the sweep runner dies
# (kill -9 included; Linux's PR_SET_PDEATHSIG, kept across exec), then becomes `python -m
# unifloral_kit.run <method file> ...`. A run answers SIGTERM with a checkpoint and exits, so a
# rerun of the sweep resumes it instead of racing an orphan that would write a second record.
WITH_PARENT = (
    "import ctypes, os, signal, sys; getattr(ctypes.CDLL(None), 'prctl', lambda *a: 0)(1, "
    "signal.SIGTERM); os.getppid() == int(sys.argv[1]) or sys.exit('the sweep runner is gone'); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])"
)


# The GPU memory-fraction variables JAX reads (the second: the older name; both set: an error).
MEM_FRACTION = ("XLA_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_MEM_FRACTION")
MEMORY_VARIABLES = (*MEM_FRACTION, "XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_ALLOCATOR")


def gpu_ids() -> list[str]:
    """The GPUs this machine's processes may use: CUDA_VISIBLE_DEVICES's entries where it is set,
    else every GPU nvidia-smi lists; none without it. Read without importing JAX, which would take
    GPU memory in the sweep's own process."""
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        return [d.strip() for d in visible.split(",") if d.strip() not in ("", "-1")]
    if not shutil.which("nvidia-smi"):
        return []
    query = ["nvidia-smi", "--query-gpu=index", "--format=csv,noheader"]
    out = subprocess.run(query, capture_output=True, text=True)
    return out.stdout.split() if out.returncode == 0 else []


def mem_fraction_variable() -> str:
    """The memory-fraction variable the installed jaxlib reads (the newer name if it knows it)."""
    spec = importlib.util.find_spec("jaxlib")
    source = Path(spec.origin).with_name("xla_client.py") if spec and spec.origin else None
    knows_new = source is not None and source.exists() and MEM_FRACTION[0] in source.read_text()
    return MEM_FRACTION[0] if knows_new else MEM_FRACTION[1]


def worker_environments(workers: int, gpus: list[str], env: dict) -> tuple[list[dict], str]:
    """What each of `workers` processes adds to its environment, and the line saying it: worker i
    sees GPU i mod G alone (CUDA_VISIBLE_DEVICES); where k > 1 workers share a GPU, each
    preallocates floor(90 / k)% of its memory, unless `env` already sets JAX's memory variables.
    No GPU: nothing is added and nothing said."""
    if not gpus or workers == 0:  # no GPU, or nothing to run: nothing to say
        return [{} for _ in range(workers)], ""
    on = [gpus[i % len(gpus)] for i in range(workers)]
    sharing = {g: on.count(g) for g in gpus}
    user_set = [v for v in MEMORY_VARIABLES if v in env]
    fraction = mem_fraction_variable()
    envs = [{"CUDA_VISIBLE_DEVICES": g} for g in on]
    for e in envs:
        k = sharing[e["CUDA_VISIBLE_DEVICES"]]
        if k > 1 and not user_set:
            e[fraction] = f"{(90 // k) / 100:.2f}"
    most, idle = max(sharing.values()), [g for g in gpus if not sharing[g]]
    line = (
        f"[sweep] {plural(workers, 'worker')} on {plural(len(gpus), 'GPU')} ({', '.join(gpus)}): "
    )
    if most == 1:
        unused = f", {plural(len(idle), 'GPU')[2:]} {', '.join(idle)} idle" if idle else ""
        return envs, f"{line}1 per GPU{unused}"
    per = f"{most} per GPU" if min(sharing.values()) == most else f"up to {most} per GPU"
    memory = f"memory as {user_set[0]} sets it" if user_set else f"{90 // most}% of memory each"
    return envs, f"{line}{per}, {memory}"


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'s' * (n != 1)}"


def device_plan(args, workers: int) -> list[dict]:
    """Each worker's environment additions, from --devices or the machine's GPUs (said once)."""
    gpus = [d.strip() for d in args.devices.split(",")] if args.devices else gpu_ids()
    if args.devices and not all(gpus):
        raise ConfigError(f"error: --devices {args.devices!r} must be GPU ids, e.g. 0,2")
    envs, line = worker_environments(workers, gpus, os.environ)
    if line:
        print(line, flush=True)
    return envs


def execute(
    program: Path, assignments: dict, results_dir: Path, log: Path, env: dict | None = None
) -> int:
    """One run through the runner, its output to `log`, `env` added to its environment."""
    argv = [x for k, v in assignments.items() for x in (f"--{k}", *cli_value(v).split(" "))]
    with open(log, "w") as f:
        return subprocess.run(
            [
                sys.executable,
                "-c",
                WITH_PARENT,
                str(os.getpid()),
                "-m",
                "unifloral_kit.run",
                str(program),
                *argv,
                "--results_dir",
                str(results_dir),
                "--resume",
                "True",
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            env={**os.environ, **(env or {})},
        ).returncode


def pack_runs(todo: list, pack: int, Args) -> list:
    """Jobs of up to `pack` runs: (log key, the job's assignments, its runs). Runs share a job when
    every setting but the seed and the swept floats (learning rates aside: they are built into the
    optimiser) is the same; those become comma lists, one value per policy (the runner's
    --num_policies)."""
    if pack <= 1:
        return [(key, a, [(key, a)]) for key, a in todo]
    types = {f.name: f.type for f in dataclasses.fields(Args)}

    def listed(k):  # one value per policy: the seed and the floats but the learning rates
        return k == "seed" or (types.get(k) is float and not is_learning_rate(k))

    groups: dict = {}
    for key, a in todo:
        groups.setdefault(
            json.dumps({k: v for k, v in a.items() if not listed(k)}, sort_keys=True, default=list),
            [],
        ).append((key, a))
    jobs = []
    for members in groups.values():
        for i in range(0, len(members), pack):
            part = members[i : i + pack]
            first = part[0][1]
            merged = {
                k: (",".join(str(m[1][k]) for m in part) if listed(k) and len(part) > 1 else v)
                for k, v in first.items()
            }
            jobs.append(
                (
                    part[0][0] if len(part) == 1 else f"pack-{part[0][0]}",
                    {**merged, **({"num_policies": len(part)} if len(part) > 1 else {})},
                    part,
                )
            )
    return jobs


def submit(
    args: SweepArgs, program: Path, algorithm: str, todo: list, results_dir: Path, skipped: int
) -> dict:
    """The runs as one submitit job array (SLURM, or local processes); each task runs one method
    file into the shared results directory, which is safe: records are written atomically under
    unique names."""
    import submitit

    if args.executor == "slurm" and not args.slurm_partition:
        raise ConfigError("error: --executor slurm needs --slurm_partition")
    if args.executor == "slurm" and not (shutil.which("srun") and shutil.which("sbatch")):
        raise ConfigError(
            "error: --executor slurm needs SLURM's srun and sbatch, which this machine does not "
            "have; off a "
            "cluster use --executor subprocess (W runs at a time here) or --executor local "
            "(submitit's local executor)"
        )
    results_dir = results_dir.resolve()
    logs = [results_dir / "logs" / f"{algorithm}-{key}.log" for key, _ in todo]
    if not todo:
        print("[sweep] nothing to submit")
        return {"done": 0, "skipped": skipped, "failed": [], "jobs": []}
    executor = submitit.AutoExecutor(folder=results_dir / "submitit" / "%j", cluster=args.executor)
    executor.update_parameters(
        timeout_min=args.slurm_time,
        name=f"{algorithm}-sweep",
        cpus_per_task=args.slurm_cpus,
        gpus_per_node=args.slurm_gpus,
        mem_gb=args.slurm_mem_gb,
    )
    if args.executor == "slurm":
        executor.update_parameters(
            slurm_partition=args.slurm_partition, slurm_array_parallelism=args.workers
        )
    n = len(todo)  # submitit's local executor starts every job at once; SLURM places its own
    envs = device_plan(args, n) if args.executor == "local" else [None] * n
    jobs = executor.map_array(
        execute, [program] * n, [a for _, a in todo], [results_dir] * n, logs, envs
    )
    print(
        f"[sweep] submitted {len(jobs)} runs to {args.executor}: job ids "
        f"{', '.join(j.job_id for j in jobs)}; "
        f"logs in {results_dir / 'logs'}; rerun this command to skip the finished ones",
        flush=True,
    )
    if not (args.wait if args.wait is not None else args.executor == "local"):
        return {"done": 0, "skipped": skipped, "failed": [], "jobs": [j.job_id for j in jobs]}
    done, failed = 0, []
    for job, log in zip(jobs, logs):
        try:
            ok = job.result() == 0
        except Exception as e:  # the job itself died (time limit, node failure, ...)
            ok = False
            print(
                f"[sweep] job {job.job_id} failed: {type(e).__name__}: "
                f"{str(e).splitlines()[0] if str(e) else ''}"
            )
        done += ok
        if not ok:
            failed.append(log)
    print(
        f"[sweep] summary: {done} done, {skipped} skipped, {len(failed)} failed"
        + "".join(f"\n  failed: {p}" for p in failed)
    )
    return {
        "done": done,
        "skipped": skipped,
        "failed": [str(p) for p in failed],
        "jobs": [j.job_id for j in jobs],
    }


def ensure_dynamics(args: SweepArgs, dataset: str, results_dir: Path) -> str:
    """A model-based sweep uses one world model per dataset: the newest checkpoint for it under
    <results_dir>/dynamics/, trained first (here, before any run starts; settings from
    --dynamics_config) when there is none."""
    dyn = load_method("dynamics")
    with contextlib.suppress(SystemExit):
        path = newest_checkpoint(str(results_dir), dyn.resolve_dataset_id(dataset))
        print(f"[sweep] world model for {dataset}: {path}", flush=True)
        return str(path)
    try:
        cfg = yaml.safe_load(Path(args.dynamics_config).read_text()) or {}
        settings = {
            k: v["value"]
            for k, v in (cfg.get("parameters") or {}).items()
            if k not in ("dataset", "results_dir", "checkpoint", "overwrite")
        }  # where it goes is the sweep's
    except (OSError, yaml.YAMLError, TypeError, KeyError) as e:
        raise ConfigError(
            f"error: cannot read --dynamics_config {args.dynamics_config} ({type(e).__name__}: "
            f"{e}); its parameters need a 'value' each"
        )
    log = (
        results_dir / "logs" / f"dynamics-{dyn.resolve_dataset_id(dataset).replace('/', '__')}.log"
    )
    argv = [
        x
        for k, v in {"dataset": dataset, **settings, "results_dir": str(results_dir)}.items()
        for x in (f"--{k}", *cli_value(v).split(" "))
    ]
    print(
        f"[sweep] no world model for {dataset} in {results_dir / 'dynamics'}: training one first "
        f"(python algorithms/dynamics.py {' '.join(argv)}); log: {log}",
        flush=True,
    )
    with open(log, "w") as f:
        if subprocess.run(
            [sys.executable, str(REPO / "algorithms/dynamics.py"), *argv],
            stdout=f,
            stderr=subprocess.STDOUT,
            cwd=REPO,
        ).returncode:
            raise ConfigError(f"error: training the world model for {dataset} failed; see {log}")
    return str(newest_checkpoint(str(results_dir), dyn.resolve_dataset_id(dataset)))


def sweep(args: SweepArgs) -> dict:
    if args.runs <= 0 or args.workers <= 0:
        raise ConfigError("error: --runs and --workers must be positive")
    program, Args, fixed, swept = load_config(args.config, args.dataset, args.set)
    if "results_dir" in fixed:
        raise ConfigError(
            "error: set the results directory with the runner's --results_dir, not in the config"
        )
    fixed["group"] = args.group or fixed.get("group") or Path(args.config).stem
    keys = set(fixed) | set(swept)
    results_dir = Path(args.results_dir)
    algorithm = program.stem
    names = {f.name for f in dataclasses.fields(Args)}
    # unifloral.py: only with --model_based True
    model_based = fixed.get("model_based", "model_based" not in names) is True
    if (
        "dynamics" in names
        and model_based
        and "dynamics" not in swept
        and fixed.get("dynamics") is None
    ):
        if "dataset" not in fixed:
            raise ConfigError(
                f"error: {args.config}: a model-based sweep needs one fixed dataset (its world "
                "model's)"
            )
        (results_dir / "logs").mkdir(parents=True, exist_ok=True)
        fixed["dynamics"] = ensure_dynamics(args, fixed["dataset"], results_dir)
        keys.add("dynamics")
    runs = sample_runs(fixed, swept, args.runs, args.sweep_seed)
    check_group(
        results_dir,
        algorithm,
        fixed["group"],
        canonical(parse_method_args(Args, runs[0])),
        set(swept),
    )
    (results_dir / "logs").mkdir(parents=True, exist_ok=True)
    existing = {
        run_key(algorithm, r.meta["args"], keys)
        for r in iter_records(results_dir)
        if r.meta["algorithm"] == algorithm and keys <= set(r.meta["args"])
    }
    todo, skipped = [], 0
    for assignments in runs:
        key = run_key(algorithm, canonical(parse_method_args(Args, assignments)), keys)
        if key in existing:
            skipped += 1
        else:
            todo.append((key, assignments))
    jobs = pack_runs(todo, args.pack, Args)
    print(
        f"[sweep] {algorithm}: {args.runs} runs sampled, {skipped} already have records, "
        f"{len(todo)} to run "
        f"({len(jobs)} programs, {args.workers} at a time) -> {results_dir}",
        flush=True,
    )
    if args.executor != "subprocess":
        return submit(args, program, algorithm, [(k, a) for k, a, _ in jobs], results_dir, skipped)
    done, failed, start = 0, [], time.time()
    slots = queue.Queue()  # a worker's environment (its GPU), held while it trains a run
    for env in device_plan(args, min(args.workers, len(jobs)) if jobs else 0):
        slots.put(env)

    def run_on_a_slot(k, a):
        env = slots.get()
        try:
            return execute(
                program, a, results_dir, results_dir / "logs" / f"{algorithm}-{k}.log", env
            )
        finally:
            slots.put(env)

    with cf.ThreadPoolExecutor(args.workers) as pool:
        futures = {pool.submit(run_on_a_slot, k, a): (k, runs) for k, a, runs in jobs}
        for fut in cf.as_completed(futures):
            job, runs = futures[fut]
            log = results_dir / "logs" / f"{algorithm}-{job}.log"
            if fut.result() == 0:
                done += len(runs)
            else:
                failed += [log] * len(runs)
                for (
                    key,
                    assignments,
                ) in runs:  # a packed program's failure is every one of its runs'
                    print(
                        f"[sweep] FAILED run {key} (seed {assignments['seed']}): see {log}",
                        flush=True,
                    )
            finished = done + len(failed)
            rate = (time.time() - start) / finished
            print(
                f"[sweep] {finished}/{len(todo)} finished ({len(failed)} failed), "
                f"ETA {rate * (len(todo) - finished) / 60:.1f} min",
                flush=True,
            )
    print(
        f"[sweep] summary: {done} done, {skipped} skipped, {len(failed)} failed"
        + "".join(f"\n  failed: {p}" for p in failed)
    )
    return {"done": done, "skipped": skipped, "failed": [str(p) for p in failed]}


if __name__ == "__main__":
    summary = sweep(
        tyro.cli(SweepArgs, config=(tyro.conf.FlagConversionOff,), use_underscores=True)
    )
    sys.exit(1 if summary["failed"] else 0)
