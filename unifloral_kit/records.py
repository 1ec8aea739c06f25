"""Read result records: one `.npz` per training run, written by every method file.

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

import json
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


def load_record(path) -> Record:
    """Load one record; raises ValueError for a file that is not a complete record."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            returns = f["returns"]
            scores = f["scores"] if "scores" in f.files else None
            params = unflatten({k[len("params/"):]: f[k] for k in f.files if k.startswith("params/")})
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{path} is not a readable result record ({type(e).__name__}: {e})") from None
    if meta.get("format") != RECORD_FORMAT:
        raise ValueError(f"{path}: unknown record format {meta.get('format')!r}")
    if meta["normalised"] != (scores is not None) or len(returns) != meta["num_episodes"]:
        raise ValueError(f"{path}: record is inconsistent (scores/returns do not match its meta)")
    return Record(path, meta, returns, scores, params)


def iter_records(results_dir) -> Iterator[Record]:
    """Every record under `results_dir` (recursively); unreadable files are skipped with a warning."""
    for path in sorted(Path(results_dir).rglob("*.npz")):
        try:
            yield load_record(path)
        except ValueError as e:
            warnings.warn(f"skipping {e}", stacklevel=2)
