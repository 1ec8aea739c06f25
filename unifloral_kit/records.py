"""Result records: one `.npz` per training run, written by `write_record` (every method file calls
it) and read by `load_record` (the bandit, aggregates and replay).

A record holds
  meta     JSON: format, algorithm, dataset (Minari id), dataset_arg, group (sweep group or None),
           run_id, args (all flags),
           env_id, normalised, ref_min_score, ref_max_score, num_episodes, mean_return,
           mean_score, wall_time_s, history (one entry per evaluation during training),
           diverged, diverged_at (the update where training became non-finite, or None)
  returns  per-episode undiscounted returns of the final policy (float64)
  scores   per-episode normalised scores, 100 * (return - ref_min) / (ref_max - ref_min);
           absent when the dataset has no reference scores (meta["normalised"] is False)
  params   the final policy's parameters ("actor": flax params, "obs_mean", "obs_std")

    from unifloral_kit.records import load_record
    rec = load_record("results/td3_bc-20261213-101500-1a2b3c4d.npz")
    rec.meta["algorithm"], rec.returns.mean(), rec.params["actor"]
"""

import dataclasses
import json
import os
import tempfile
import time
import uuid
import warnings
import zipfile
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

RECORD_FORMAT = "unifloral-record-v1"


class Record(NamedTuple):
    path: Path
    meta: dict
    returns: np.ndarray
    scores: np.ndarray | None
    params: dict


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for key, value in flat.items():
        *parents, leaf = key.split("/")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts (flax params) -> {"a/b/c": array}: the inverse of `unflatten`."""
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict) or hasattr(value, "items"):
            flat.update(flatten(value, f"{prefix}{key}/"))
        else:
            flat[f"{prefix}{key}"] = np.asarray(value)
    return flat


def load_record(path) -> Record:
    """Load one record; raises ValueError for a file that is not a complete record."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            returns = f["returns"]
            scores = f["scores"] if "scores" in f.files else None
            params = unflatten(
                {k[len("params/") :]: f[k] for k in f.files if k.startswith("params/")}
            )
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(
            f"{path} is not a readable result record ({type(e).__name__}: {e})"
        ) from None
    if meta.get("format") != RECORD_FORMAT:
        raise ValueError(f"{path}: unknown record format {meta.get('format')!r}")
    if meta["normalised"] != (scores is not None) or len(returns) != meta["num_episodes"]:
        raise ValueError(f"{path}: record is inconsistent (scores/returns do not match its meta)")
    return Record(path, meta, returns, scores, params)


def iter_records(results_dir) -> Iterator[Record]:
    """Every record under `results_dir` (recursively); unreadable files are skipped with a
    warning."""
    for path in sorted(Path(results_dir).rglob("*.npz")):
        try:
            yield load_record(path)
        except ValueError as e:
            warnings.warn(f"skipping {e}", stacklevel=2)


def write_record(
    method_file,
    args,
    info,
    returns,
    params: dict,
    history: list,
    diverged_at: int | None,
    wall_time_s: float,
    run_id: str | None = None,
) -> Path:
    """Write one run's record into `args.results_dir` and return its path: one self-describing .npz,
    written atomically (a temporary file, fsync, then a hard link that fails rather than replace
    another run's record). `method_file` names the algorithm (its stem); `args` is the method's Args
    (its results_dir, dataset and group are read); `info` the DatasetInfo of `load_dataset`;
    `params` the final policy's parameters ({"actor": ..., "obs_mean": ..., "obs_std": ...})."""
    algorithm = Path(method_file).stem
    run_id = run_id or f"{algorithm}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}"
    scores = info.score(returns)
    meta = {
        "format": RECORD_FORMAT,
        "algorithm": algorithm,
        "dataset": info.dataset_id,
        "dataset_arg": args.dataset,
        "group": args.group,
        "run_id": run_id,
        "args": dataclasses.asdict(args),
        "env_id": info.env_spec.id,
        "normalised": scores is not None,
        "ref_min_score": info.ref_min_score,
        "ref_max_score": info.ref_max_score,
        "num_episodes": len(returns),
        "mean_return": float(np.mean(returns)),
        "mean_score": None if scores is None else float(np.mean(scores)),
        "wall_time_s": wall_time_s,
        "history": history,
        "diverged": diverged_at is not None,
        "diverged_at": diverged_at,
    }
    flat = flatten(params)
    arrays = {
        "returns": np.asarray(returns),
        **({} if scores is None else {"scores": scores}),
        **{f"params/{k}": np.asarray(v) for k, v in flat.items()},
    }
    try:
        return save_atomically(Path(args.results_dir), run_id, meta, arrays)
    except OSError as e:  # the run is over: keep its record somewhere, and say where
        elsewhere = save_atomically(
            Path(tempfile.mkdtemp(prefix="unifloral-")), run_id, meta, arrays
        )
        raise SystemExit(
            f"error: cannot write the record to --results_dir {args.results_dir} ({e.strerror}); "
            f"it is saved as {elsewhere}: move it where it belongs"
        ) from None


def save_atomically(results: Path, run_id: str, meta: dict, arrays: dict) -> Path:
    """A temporary file, fsync, then a hard link that fails rather than replace another record."""
    results.mkdir(parents=True, exist_ok=True)
    tmp, final = results / f".{run_id}.tmp", results / f"{run_id}.npz"
    with open(tmp, "wb") as f:
        np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.link(tmp, final)  # fails rather than overwrite an existing record
    os.unlink(tmp)
    return final


def load_results_dataframe(results_dir):
    """Every record under `results_dir` as a pandas DataFrame, one row per record: algorithm,
    dataset, group, run_id, every argument as its own column, mean_return, mean_score (NaN where
    unnormalised), num_episodes, diverged, wall_time_s, and the per-episode `returns` and `scores`
    (None where unnormalised) as array cells. Unreadable files are skipped with a warning each.

        from unifloral_kit import load_results_dataframe
        df = load_results_dataframe("results/hopper")
        df.groupby("lr")["mean_score"].mean()
    """
    import pandas as pd

    rows = []
    for rec in iter_records(results_dir):
        meta = rec.meta
        own = {k: meta.get(k) for k in ("algorithm", "dataset", "group", "run_id")}
        settings = {k: tuple(v) if isinstance(v, list) else v for k, v in meta["args"].items()}
        mean_score = meta["mean_score"] if meta["mean_score"] is not None else float("nan")
        row = {
            # the record's own: the dataset's Minari id, where the args may hold a short name
            **own,
            **{k: v for k, v in settings.items() if k not in own},
            "mean_return": meta["mean_return"],
            "mean_score": mean_score,
            "num_episodes": meta["num_episodes"],
            "diverged": bool(meta.get("diverged")),
            "wall_time_s": meta.get("wall_time_s"),
            "returns": rec.returns,
            "scores": rec.scores,
            "path": str(rec.path),
        }
        rows.append(row)
    return pd.DataFrame(rows)
