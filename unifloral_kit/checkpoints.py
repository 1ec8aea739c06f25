"""The world-model checkpoint's file format, which algorithms/dynamics.py writes and reads: MAGIC,
one JSON header line, then the msgpack payload (the members' parameters and the normalisation
arrays); written atomically, checksummed, and every refusal one line.

Format 2 records what format 1 left unsaid: the transitions the model learned from
(`transitions`: "episode", each step's own next observation, or "released", D4RL's
qlearning_dataset), the rows MOReL's released statistic was taken over (`statistic_rows`), and
whether its disagreement counts the reward column (`disagreement_reward`, which the first files
of format 1 lack). A format-1 file still loads, with one notice naming these.
"""

import hashlib
import json
import os
import uuid
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from unifloral_kit.data import TRANSITIONS

FORMAT_VERSION = 2  # of the checkpoint file; a reader refuses newer ones and reads format 1
MAGIC = b"unifloral-dynamics\n"  # the first line of every checkpoint
NORM = ("in_mean", "in_std", "out_mean", "out_std")  # the payload's normalisation arrays


def write_checkpoint(path: Path, header: dict, payload: dict, overwrite: bool):
    """MAGIC, one JSON header line, then the msgpack payload; written to a temporary file first, and
    never over an existing file unless overwrite."""
    blob = serialization.msgpack_serialize(payload)
    digest = hashlib.sha256(blob).hexdigest()
    header = {**header, "payload_bytes": len(blob), "payload_sha256": digest}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + json.dumps(header).encode() + b"\n" + blob)
        f.flush()
        os.fsync(f.fileno())
    try:
        os.replace(tmp, path) if overwrite else os.link(tmp, path)
    except FileExistsError:
        raise SystemExit(
            f"error: {path} exists; choose another --checkpoint or pass --overwrite True"
        ) from None
    finally:
        tmp.unlink(missing_ok=True)


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def is_range(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(map(is_num, v))


HEADER_TYPES = {  # every field a reader relies on, and its check
    **dict.fromkeys(("format", "obs_dim", "action_dim", "num_members", "payload_bytes"), is_int),
    **dict.fromkeys(("dataset_id", "payload_sha256"), lambda v: isinstance(v, str)),
    **dict.fromkeys(("mean_disagreement", "min_reward"), is_num),
    "termination": lambda v: isinstance(v, dict),
    "elites": lambda v: isinstance(v, list) and all(map(is_int, v)),
    "member": lambda v: isinstance(v, list),
}
FORMAT_2_TYPES = {  # and the fields format 2 adds to them
    **dict.fromkeys(("max_disagreement", "cross_disagreement"), is_num),
    "transitions": lambda v: v in TRANSITIONS,
    "statistic_rows": lambda v: is_int(v) and v >= 0,
    "disagreement_reward": lambda v: isinstance(v, bool),
}
# The termination rules a header may name, and the parameters each holds (dynamics.terminated)
BODY = ("z_index", "z_range", "angle_range", "state_range")
RULE_FIELDS = {"never": (), "inverted_pendulum": (), "ant": BODY[:2]}
RULE_FIELDS |= {"hopper": BODY, "walker2d": BODY}


def rule_problem(rule: dict) -> bool:
    """True when a termination rule is not one this code knows, with its ranges."""
    fields = RULE_FIELDS.get(rule.get("name"))
    if fields is None or not set(fields) <= set(rule):
        return True
    ranges = [
        rule[k] for k in fields if k != "z_index" and not (k == "state_range" and rule[k] is None)
    ]
    return bool(fields) and not (is_int(rule["z_index"]) and all(map(is_range, ranges)))


def header_problem(header) -> str | None:
    """What makes a parsed header unusable (wrong types, out-of-range or repeated elites, an unknown
    activation or termination rule), or None."""
    if not isinstance(header, dict):
        return "fields missing: all"
    types = HEADER_TYPES | (FORMAT_2_TYPES if header.get("format") != 1 else {})
    missing = sorted(set(types) - set(header))
    if missing:
        return f"fields missing: {', '.join(missing)}"
    wrong = [f"{k}={header[k]!r}" for k, ok in types.items() if not ok(header[k])]
    if wrong:
        return f"fields of the wrong type: {', '.join(wrong)}"
    elites, n, member = header["elites"], header["num_members"], header["member"]
    if len(elites) < 2 or len(set(elites)) != len(elites) or not all(0 <= e < n for e in elites):
        return f"elites {elites} must be at least 2 distinct members in [0, {n})"
    layers_ok = len(member) == 3 and all(is_int(v) and v > 0 for v in member[:2])
    if not layers_ok or member[2] not in ("swish", "relu"):
        return f"member {member!r} must be [layers, width, 'swish' or 'relu']"
    dims_ok = header["obs_dim"] > 0 and header["action_dim"] > 0
    optional = [header.get(k, 0.0) for k in ("max_disagreement", "cross_disagreement")]
    if not dims_ok or not all(map(is_num, optional)):
        return "obs_dim and action_dim must be positive and the disagreements numbers"
    if rule_problem(header["termination"]):
        rule = header["termination"]
        return (
            f"termination rule {rule!r} is not one this code knows "
            f"({', '.join(RULE_FIELDS)}, with their ranges)"
        )
    return None


def read_header(path: Path, check_payload: bool = True) -> tuple[dict, bytes]:
    """(header, payload bytes), or one line saying why the file is not a readable checkpoint;
    without check_payload only the header is read."""
    try:
        with open(path, "rb") as f:
            magic, first = f.read(len(MAGIC)), f.readline(1 << 20)
            rest = f.read() if check_payload else b""
    except OSError as e:
        raise SystemExit(
            f"error: dynamics checkpoint {path} cannot be read ({e.strerror})"
        ) from None
    try:
        header = json.loads(first) if magic == MAGIC else None
    except ValueError:
        header = None
    if header is None:
        raise SystemExit(
            f"error: {path} is not a unifloral dynamics checkpoint (train one with python "
            "algorithms/dynamics.py)"
        ) from None
    version = header.get("format") if isinstance(header, dict) else None
    if is_int(version) and version > FORMAT_VERSION:
        raise SystemExit(
            f"error: {path} has checkpoint format {header['format']}, newer than this code's "
            f"{FORMAT_VERSION}; update unifloral or retrain it"
        )
    problem = header_problem(header)
    if problem:
        raise SystemExit(
            f"error: dynamics checkpoint {path} has an invalid header ({problem}); retrain it"
        )
    intact = (
        len(rest) == header["payload_bytes"]
        and hashlib.sha256(rest).hexdigest() == header["payload_sha256"]
    )
    if check_payload and not intact:
        raise SystemExit(
            f"error: dynamics checkpoint {path} is corrupt or truncated ({len(rest)} of "
            f"{header['payload_bytes']} payload bytes, checksum mismatch); retrain it"
        )
    return header, rest


def rebuild_command(header: dict) -> str:
    """The command that writes a current checkpoint with a format-1 file's own recorded settings."""
    args = {k: v for k, v in header.get("args", {}).items() if v is not None}
    args = {"dataset": header["dataset_id"], **args}
    flags = " ".join(f"--{k} {v}" for k, v in args.items() if k not in ("checkpoint", "overwrite"))
    return f"python algorithms/dynamics.py {flags}"


REWARD_COLUMN = {
    True: "counts the reward column",
    False: "leaves out the reward column",
    None: "does not say whether it counts the reward column (read: it does not)",
}


def format_1_notice(path: Path, header: dict, released_statistic: bool) -> str:
    """The one line a format-1 file loads with, naming what it does not record; where MOReL's
    released statistic is asked for it is refused instead, with the command that rebuilds it."""
    if released_statistic:
        raise SystemExit(
            f"error: dynamics checkpoint {path} is format 1, which does not record the rows of its "
            "released statistic (--threshold_stat released needs format 2); rebuild it with: "
            f"{rebuild_command(header)}"
        )
    return (
        f"[dynamics] {path} is checkpoint format 1: it does not record the rows of its released "
        f"statistic, and its disagreement {REWARD_COLUMN[header.get('disagreement_reward')]}; "
        f"rebuild it with: {rebuild_command(header)}"
    )


def newest_checkpoint(results_dir: str, dataset_id: str) -> Path:
    """The newest checkpoint for the dataset, from the headers alone; a file that cannot be read is
    named and skipped."""
    found = []
    for path in Path(results_dir, "dynamics").glob("*.dynamics"):
        try:
            if read_header(path, check_payload=False)[0]["dataset_id"] == dataset_id:
                found.append(path)
        except SystemExit as e:
            print(f"[dynamics] skipping {path}: {str(e).removeprefix('error: ')}")
    if not found:
        raise SystemExit(
            f"error: no dynamics checkpoint for '{dataset_id}' in "
            f"{Path(results_dir, 'dynamics')}; train "
            f"one with: python algorithms/dynamics.py --dataset {dataset_id} --results_dir "
            f"{results_dir}"
        )
    return max(found, key=os.path.getmtime)


def read_payload(path: Path, blob: bytes, template, shapes: list):
    """(member parameters, normalisation arrays), or one line when they do not match the header."""
    try:
        payload = serialization.msgpack_restore(blob)
        params = serialization.from_state_dict(template, payload["params"])
        norm = [np.asarray(payload[k], np.float32) for k in NORM]
        same = jax.tree.map(np.shape, params) == jax.tree.map(np.shape, template)
        if not same or [x.shape for x in norm] != shapes:
            raise ValueError("arrays of other shapes than the header's")
    except Exception as e:  # msgpack garbage, missing arrays, or arrays of other shapes
        raise SystemExit(
            f"error: dynamics checkpoint {path} has a payload that does not match its header "
            f"({type(e).__name__}: {str(e)[:100]}); retrain it"
        ) from None
    return params, norm
