"""The runner: production features around any method file, without a line of the file's own.

    python -m unifloral_kit.run algorithms/td3_bc.py --num_policies 8 --resume True --dataset
    hopper-medium python -m unifloral_kit.run algorithms/td3_bc.py --num_policies 3 --td3_alpha
    1.0,2.5,4.0 --seed 0,1,2

It drives the file's own functions (`Args`, `create_state`, `make_train_step`, `make_act`,
`evaluate`, `normalise`, `history_entry`, `first_nonfinite`), as `torchrun` drives a plain script,
and adds:
- `--num_policies N`: N policies in one compiled program (vmapped), policy i with seed + i (or the
  i-th of a comma-listed --seed) and the i-th value of every comma-listed float setting; each
  writes the record of its own single run;
- periodic checkpoints of the full training state and bit-identical resume (`--resume True`
  continues the newest unfinished run with the same arguments, `--resume_id` a named one);
- SIGINT / SIGTERM: checkpoint at the end of the chunk being trained, then exit;
- divergence: a policy whose losses or networks turn non-finite is recorded as diverged and trains
  on, as in the released loops (`--on_divergence stop`: it keeps its state of the previous chunk
  boundary while the others of its program train on);
- `--eval_backend`: evaluation environments in this process or in subprocesses.

With one policy the runner writes the record the file alone writes: the same parameters, bit for
bit, the same returns and history (a test keeps it so).
"""

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import sys
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import serialization

from unifloral_kit.data import load_dataset
from unifloral_kit.methods import load_method
from unifloral_kit.records import write_record


@dataclass
class Options:
    """The runner's own flags; every other flag goes to the method file's Args."""

    num_policies: int = 1  # policies in one program: seed + i, the i-th of each listed float
    resume: bool = False  # continue the newest unfinished run in results_dir with these arguments
    resume_id: str | None = None  # continue this unfinished run (the id an interrupted run prints)
    checkpoint_interval_s: float = 600.0  # checkpoint at the first evaluation this long after
    # evaluation environments here or in subprocesses (auto: async for 100+ episodes on 3+ cores)
    eval_backend: Literal["auto", "sync", "async"] = "auto"


OPTION_NAMES = {f.name for f in dataclasses.fields(Options)}  # sweep and replay read these too


def is_learning_rate(name: str) -> bool:
    """A learning rate is built into the optimiser, so it cannot differ between packed policies."""
    return "lr" in name.split("_")


CLI = dict(config=(tyro.conf.FlagConversionOff,), use_underscores=True)


def split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """(the runner's flags, the method's flags): each flag takes the values up to the next flag."""
    ours, theirs, target = [], [], None
    for token in argv:
        if token.startswith("--"):
            target = ours if token[2:].split("=")[0] in OPTION_NAMES else theirs
        (target if target is not None else theirs).append(token)
    return ours, theirs


def listed_values(Args, argv: list[str]) -> tuple[list[str], dict]:
    """Comma lists out of the method's flags (--td3_alpha 1.0,2.5,4.0: one value per packed policy;
    the first stays for the CLI). Only float settings and the seed can differ within a program."""
    types, argv, varied = {f.name: f.type for f in dataclasses.fields(Args)}, list(argv), {}
    for j, (flag, value) in enumerate(zip(argv[:-1], argv[1:])):
        name = flag[2:]
        if not flag.startswith("--") or "," not in value:
            continue
        if types.get(name) is float or name == "seed":
            varied[name] = [types[name](v) for v in value.split(",")]
            argv[j + 1] = value.split(",")[0]
        elif types.get(name) in (int, bool):
            raise SystemExit(
                f"error: --{name} cannot differ between the policies of one program (it sets array "
                f"shapes or the program's structure); run them as separate programs"
            )
    return argv, varied


def policy_args(args, num_policies: int, varied: dict) -> list:
    """Each packed policy's Args, as its own single run would have them: seed + i (or the listed
    seed) and the i-th value of every listed setting."""
    lrs = [k for k in varied if is_learning_rate(k)]
    if lrs:
        raise SystemExit(
            f"error: --{lrs[0]} cannot differ between packed policies (learning rates are built "
            "into the optimiser)"
        )
    if any(len(v) != num_policies for v in varied.values()):
        counts = ", ".join(f"--{k} has {len(v)}" for k, v in varied.items())
        raise SystemExit(
            f"error: --num_policies {num_policies}: every listed setting needs {num_policies} "
            f"values ({counts})"
        )
    runs = []
    for i in range(num_policies):
        values = {"seed": args.seed + i, **{k: v[i] for k, v in varied.items()}}
        runs.append(replace(args, **values))
    return runs


def check_args(args, options: Options):
    """Fail in one line, before anything compiles."""
    budgets = ("num_updates", "eval_interval", "eval_episodes", "eval_workers")
    positive = [*budgets, "eval_final_episodes", "batch_size"]
    problems = [
        f"--{k} must be positive (got {getattr(args, k)})"
        for k in positive
        if hasattr(args, k) and getattr(args, k) <= 0
    ]
    if options.num_policies <= 0:
        problems.append(f"--num_policies must be positive (got {options.num_policies})")
    if not problems and args.num_updates % args.eval_interval:
        problems.append(
            f"--num_updates ({args.num_updates}) must be a multiple of --eval_interval "
            f"({args.eval_interval})"
        )
    try:
        Path(args.results_dir).mkdir(parents=True, exist_ok=True)
        probe = Path(args.results_dir) / f".write-test-{uuid.uuid4().hex}"
        probe.touch()
        probe.unlink()
    except OSError as e:
        problems.append(f"--results_dir {args.results_dir} is not writable ({e.strerror})")
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


# --- checkpoints --------------------------------------------------------------------------------


def run_args(args, options: Options, varied: dict) -> dict:
    """What a continuation must repeat: the method's arguments, the number of policies and their
    listed values."""
    same = json.loads(json.dumps(dataclasses.asdict(args), default=list))
    same["num_policies"] = options.num_policies
    if varied:
        same["listed"] = json.loads(json.dumps(varied))
    return same


def checkpoint_path(results_dir: str, run_id: str) -> Path:
    return Path(results_dir) / ".inprogress" / run_id / "checkpoint.msgpack"


def save_checkpoint(path: Path, algorithm: str, same: dict, state, meta: dict):
    """The full training state and the run so far, atomically: temporary file, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = json.dumps({"algorithm": algorithm, "args": same, **meta})
    blob = serialization.msgpack_serialize(
        {"meta": header, "state": serialization.to_state_dict(jax.device_get(state))}
    )
    with open(path.with_suffix(".tmp"), "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(path.with_suffix(".tmp"), path)


def load_checkpoint(path: Path, run_id: str, same: dict, template):
    """(state, meta) of an unfinished run; refused in one line when corrupt or made with other
    arguments."""
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        meta = json.loads(raw["meta"])
        state = serialization.from_state_dict(template, raw["state"])
    except Exception as e:  # missing, truncated, or not a checkpoint of this method
        raise SystemExit(
            f"error: checkpoint {path} is missing or unreadable ({type(e).__name__}: "
            f"{str(e)[:120]}); start a new run without --resume_id"
        )
    theirs = meta["args"]
    diff = [
        f"{k}={theirs.get(k)!r}"
        for k in sorted(theirs.keys() | same.keys())
        if theirs.get(k) != same.get(k)
    ]
    if diff:
        raise SystemExit(
            f"error: run {run_id} was started with other arguments ({', '.join(diff[:4])}); "
            "resume it with those, or start a new run"
        )
    return jax.device_put(state), meta


def resumable_run(results_dir: str, algorithm: str, options: Options, same: dict) -> str | None:
    """--resume_id, or with --resume True the newest unfinished run of this method with the same
    arguments."""
    if options.resume_id or not options.resume:
        return options.resume_id
    paths = Path(results_dir).glob(".inprogress/*/checkpoint.msgpack")
    for path in sorted(paths, key=os.path.getmtime, reverse=True):
        with contextlib.suppress(Exception):
            meta = json.loads(serialization.msgpack_restore(path.read_bytes())["meta"])
            if meta["algorithm"] == algorithm and meta["args"] == same:
                return path.parent.name
    return None


# --- the packed program -------------------------------------------------------------------------
class Pack:
    """N policies' states stacked on a leading axis (all leaves but the step counts, which are the
    same for all, so that a lax.cond on them stays a branch under vmap)."""

    def __init__(self, states: list):
        self.n, self.treedef = len(states), jax.tree.structure(states[0])
        flat = jax.tree_util.tree_flatten_with_path(states[0])[0]
        self.batched = [str(path[-1]) != ".step" for path, _ in flat]
        self.axes = jax.tree.unflatten(self.treedef, [0 if b else None for b in self.batched])
        if self.n == 1:
            self.state = states[0]
            return
        leaves = list(zip(*map(jax.tree.leaves, states)))
        stacked = [jnp.stack(x) if b else x[0] for b, x in zip(self.batched, leaves)]
        self.state = jax.tree.unflatten(self.treedef, stacked)

    def policy(self, tree, i: int):
        """Policy i's part of the state (or of the metrics)."""
        if self.n == 1:
            return tree
        leaves = jax.tree.leaves(tree)
        is_state = jax.tree.structure(tree) == self.treedef
        mask = self.batched if is_state else [True] * len(leaves)
        picked = [x[i] if b else x for x, b in zip(leaves, mask)]
        return jax.tree.unflatten(jax.tree.structure(tree), picked)

    def keys(self, rngs):
        """The chunk's keys as its program takes them: one per policy, or policy 0's alone."""
        return rngs if self.n > 1 else rngs[0]

    def freeze(self, state, last_finite, frozen: list[int]):
        """Policies `frozen` keep their last finite state."""
        if self.n == 1:
            return last_finite
        rows = np.array(frozen)
        leaves = zip(jax.tree.leaves(state), jax.tree.leaves(last_finite), self.batched)
        kept = [x.at[rows].set(y[rows]) if b else x for x, y, b in leaves]
        return jax.tree.unflatten(self.treedef, kept)


def make_train_chunk(module, args, pack: Pack, traced: dict):
    """eval_interval updates of every policy in one compiled call; listed settings are traced
    values, so one program serves every policy's."""

    def train_chunk(state, data, rng, traced):  # the file's train_chunk, op for op
        rngs = jax.random.split(rng, args.eval_interval)
        step = module.make_train_step(replace(args, **traced), data)
        state, metrics = jax.lax.scan(step, state, rngs)
        trained = [x for k, x in state._asdict().items() if k not in ("hyper", "model", "buffer")]
        finite = [jnp.isfinite(x).all() for x in jax.tree.leaves(trained)]
        return state, metrics, jnp.all(jnp.stack(finite))  # not a constant, not a rollout buffer

    if pack.n == 1:  # the file's own program, so a program compiled for it is reused
        return jax.jit(train_chunk)
    vmapped = jax.vmap(train_chunk, in_axes=(pack.axes, None, 0, 0), out_axes=(pack.axes, 0, 0))
    return jax.jit(vmapped)


def refuse_untraceable(train_chunk, state, data, rngs, traced: dict):
    """A listed setting the program branches on, or sizes arrays by, cannot be traced: say so
    before training."""
    if not traced:
        return
    try:
        train_chunk.lower(state, data, rngs, traced)
    except (
        jax.errors.ConcretizationTypeError,
        jax.errors.TracerBoolConversionError,
        jax.errors.TracerIntegerConversionError,
    ):
        flags = ", ".join(f"--{k}" for k in traced)
        raise SystemExit(
            f"error: {flags}: one of these decides the program's structure or an array's size, so "
            "it cannot differ between packed policies; run separate programs"
        ) from None


def backend_info(info, options: Options, num_episodes: int):
    """The DatasetInfo whose environments run on --eval_backend (auto: subprocesses for 100+
    episodes on more than 2 cores, where starting the workers pays back)."""
    backend = options.eval_backend
    if backend == "auto":
        many = (os.cpu_count() or 1) > 2 and num_episodes >= 100
        backend = "async" if many else "sync"
    return info._replace(vector_backend=backend)


def make_logger(algorithm: str, args):
    """(log(metrics, step), finish(summary)); both do nothing unless --wandb True."""
    if not args.wandb:
        return (lambda metrics, step: None), (lambda summary: None)
    import wandb

    config = {"algorithm": algorithm, **dataclasses.asdict(args)}
    kwargs = dict(group=args.group, mode=args.wandb_mode, config=config, reinit="create_new")
    run = wandb.init(project=args.wandb_project, entity=args.wandb_entity, **kwargs)

    def finish(summary):
        run.summary.update(summary)
        run.finish()

    return (lambda metrics, step: run.log(metrics, step=step)), finish


# --- the run ------------------------------------------------------------------------------------
def run(method, args, options: Options | None = None, varied: dict | None = None):
    """Train `method` (a module, a method file's path or its name) with `args` (its Args) under the
    runner's `options`; `varied` maps listed settings to one value per policy. Returns the record
    path (a list of them when several policies are packed)."""
    module = load_method(method) if isinstance(method, (str, Path)) else method
    options, varied = options or Options(), varied or {}
    algorithm = module.ALGORITHM
    check_args(args, options)
    runs = policy_args(args, options.num_policies, varied)
    data, info = load_dataset(args.dataset, args.transitions)
    data, obs_mean, obs_std = module.normalise(data, args.normalize_obs)
    obs_dim, action_dim = data.obs.shape[1], data.action.shape[1]
    listed = f"; {len(runs)} policies in one program ({varied or 'seeds'})" if len(runs) > 1 else ""
    print(
        f"[{algorithm}] {info.dataset_id}: {len(data.obs)} transitions, env {info.env_spec.id}"
        + listed,
        flush=True,
    )
    keys = [jax.random.split(jax.random.PRNGKey(a.seed)) for a in runs]
    states = [module.create_state(a, obs_dim, action_dim, k[0]) for a, k in zip(runs, keys)]
    acts = [module.make_act(a, action_dim) for a in runs]
    pack, rng_train = Pack(states), jnp.stack([k[1] for k in keys])
    state = pack.state
    traced = {k: jnp.asarray(v, jnp.float32) for k, v in varied.items() if k != "seed"}
    train_chunk = make_train_chunk(module, args, pack, traced)
    refuse_untraceable(train_chunk, state, data, pack.keys(rng_train), traced)

    same = run_args(args, options, varied)
    run_id = resumable_run(args.results_dir, algorithm, options, same)
    first, histories, elapsed = 1, [[] for _ in runs], 0.0
    diverged: list = [None] * len(runs)
    if run_id:
        path = checkpoint_path(args.results_dir, run_id)
        state, meta = load_checkpoint(path, run_id, same, state)
        first, histories, elapsed = meta["chunk"] + 1, meta["history"], meta["elapsed_s"]
        diverged = meta["diverged"]
        print(
            f"[{algorithm}] resuming run {run_id} after update {meta['chunk'] * args.eval_interval}"
        )
    run_id = run_id or f"{algorithm}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}"
    run_ids = [run_id] + [f"{run_id}-{i}" for i in range(1, len(runs))]
    ckpt = checkpoint_path(args.results_dir, run_id)
    loggers = [make_logger(algorithm, a) for a in runs]
    policies = [
        {"actor": pack.policy(state, i).actor.params, "obs_mean": obs_mean, "obs_std": obs_std}
        for i in range(len(runs))
    ]
    eval_info = backend_info(info, options, args.eval_episodes)
    start, train_time, saved = time.time(), 0.0, time.time()
    num_chunks = args.num_updates // args.eval_interval
    stop = []  # SIGINT / SIGTERM: checkpoint at the end of the chunk being trained, then exit
    handlers = {
        s: signal.signal(s, lambda sig, _: stop.append(sig))
        for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        for chunk in range(first, num_chunks + 1):
            t0, last_finite = time.time(), state
            rngs = jax.vmap(jax.random.fold_in, (0, None))(rng_train, chunk)
            chunk_keys = pack.keys(rngs)
            state, metrics, finite = jax.block_until_ready(
                train_chunk(state, data, chunk_keys, traced)
            )
            train_time += time.time() - t0
            finite = np.atleast_1d(np.asarray(finite))  # one flag per policy
            for i in [i for i, d in enumerate(diverged) if d is None]:
                bad = module.first_nonfinite(pack.policy(metrics, i), bool(finite[i]))
                if bad is not None:
                    diverged[i] = (chunk - 1) * args.eval_interval + bad + 1
                    tag = f" policy {i} (seed {runs[i].seed})" if pack.n > 1 else ""
                    print(
                        f"[{algorithm}]{tag} update {diverged[i]} diverged; --on_divergence "
                        f"{runs[i].on_divergence}",
                        flush=True,
                    )
            # --on_divergence released: a diverged policy trains on, as in the released loops; stop:
            # it keeps its state of the previous chunk boundary
            stops = [i for i, a in enumerate(runs) if a.on_divergence == "stop"]
            frozen = [i for i in stops if diverged[i] is not None]
            if frozen:
                state = pack.freeze(state, last_finite, frozen)
            if len(frozen) == len(runs):
                break
            updates = chunk * args.eval_interval
            for i in [i for i in range(len(runs)) if i not in frozen]:
                policies[i]["actor"] = pack.policy(state, i).actor.params
                seed = module.evaluation_seed(runs[i].seed, chunk)
                returns = module.evaluate(
                    acts[i], policies[i], eval_info, args.eval_episodes, args.eval_workers, seed
                )
                histories[i].append(
                    module.history_entry(updates, returns, info, pack.policy(metrics, i))
                )
                loggers[i][0](histories[i][-1], updates)
                score = histories[i][-1].get("eval/score", float("nan"))
                done = chunk - first + 1
                rate = done * args.eval_interval / train_time
                eta = (time.time() - start) / done * (num_chunks - chunk) / 60
                tag = f" policy {i}" if pack.n > 1 else ""
                progress = f"{updates}/{args.num_updates} updates, {rate:.0f}/s, ETA {eta:.1f} min"
                print(
                    f"[{algorithm}]{tag} {progress} | score {score:.1f} | return "
                    f"{returns.mean():.1f}",
                    flush=True,
                )
            if stop or time.time() - saved >= options.checkpoint_interval_s:
                meta = {
                    "chunk": chunk,
                    "history": histories,
                    "elapsed_s": elapsed + time.time() - start,
                    "diverged": diverged,
                }
                save_checkpoint(ckpt, algorithm, same, state, meta)
                saved = time.time()
            if stop:
                raise SystemExit(
                    f"[{algorithm}] interrupted after update {updates}; checkpoint saved. Continue "
                    f"with the same arguments plus --resume_id {run_id} (or --resume True)"
                )
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    paths = []
    final_info = backend_info(info, options, args.eval_final_episodes)
    for i, (a, act) in enumerate(zip(runs, acts)):
        policies[i]["actor"] = pack.policy(state, i).actor.params
        returns = module.evaluate(
            act,
            policies[i],
            final_info,
            args.eval_final_episodes,
            args.eval_workers,
            module.evaluation_seed(a.seed),
        )
        wall_time = elapsed + time.time() - start
        path = write_record(
            module.__file__,
            a,
            info,
            returns,
            policies[i],
            histories[i],
            diverged[i],
            wall_time,
            run_ids[i],
        )
        paths.append(path)
        score = info.score(returns)
        score_msg = "unnormalised" if score is None else f"{score.mean():.1f}"
        tag = f" policy {i}" if pack.n > 1 else ""
        print(
            f"[{algorithm}]{tag} final: score {score_msg}, return {returns.mean():.1f}; record: "
            f"{path}"
        )
        summary = {"final/return": float(returns.mean()), "record": str(path)}
        if score is not None:
            summary["final/score"] = float(score.mean())
        loggers[i][1](summary)
    shutil.rmtree(ckpt.parent, ignore_errors=True)  # the records are written: nothing to resume
    return paths if pack.n > 1 else paths[0]


def parse(argv: list[str]):
    """`<method file> [runner flags] [method flags]` -> (module, args, options, varied)."""
    usage = (
        "usage: python -m unifloral_kit.run algorithms/<method>.py [runner flags] [method flags]\n"
        "runner flags: " + ", ".join(f"--{n}" for n in sorted(OPTION_NAMES)) + " (--help lists "
        "them); the method's: python algorithms/<method>.py --help"
    )
    if not argv or argv[0].startswith("-"):
        if argv and argv[0] in ("-h", "--help"):
            print(usage)
            tyro.cli(Options, args=["--help"], **CLI)
        raise SystemExit(usage)
    module = load_method(argv[0])
    ours, theirs = split_argv(argv[1:])
    if "--help" in theirs or "-h" in theirs:
        print(usage)
        tyro.cli(Options, args=["--help"], **CLI)
    options = tyro.cli(Options, args=ours, **CLI)
    theirs, varied = listed_values(module.Args, theirs)
    args = tyro.cli(module.Args, args=theirs, **CLI)
    return module, args, options, varied


if __name__ == "__main__":
    module, args, options, varied = parse(sys.argv[1:])
    run(module, args, options, varied)
