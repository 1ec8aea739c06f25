"""Replay a saved policy: rebuild it from a result record and re-evaluate it, optionally to an MP4.

    python -m unifloral_kit.replay results/td3_bc-20261213-101500-1a2b3c4d.npz
    python -m unifloral_kit.replay RECORD.npz --episodes 20 --seed 7 --video hopper.mp4

The policy is the record's own method file (algorithms/<algorithm>.py) given the record's
arguments: its `make_act` builds the network and its `evaluate` runs the episodes, so nothing is
reimplemented here. With the defaults (the record's final-evaluation seed and episode count) a
replay reproduces the saved returns exactly. `--video` renders the first `--video_episodes`
episodes of worker 0 offscreen (MuJoCo's EGL, else OSMesa, where there is no display) and encodes
them with imageio-ffmpeg (`pip install -e ".[video]"`).
"""

import dataclasses
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from unifloral_kit.methods import ALGORITHMS
from unifloral_kit.records import RECORD_FORMAT, load_record
from unifloral_kit.run import OPTION_NAMES


@dataclass
class ReplayArgs:
    record: tyro.conf.Positional[str]  # a result record (.npz) written by any method file
    episodes: int | None = None  # default: as many as the record's final evaluation
    seed: int | None = None  # default: the record's final-evaluation seed (reproduces its returns)
    workers: int | None = None  # parallel environments; default: the record's eval_workers
    video: str | None = None  # write the first episodes to this MP4
    video_episodes: int = 1  # episodes in the video
    video_size: tuple[int, int] = (480, 360)  # width, height of the frames
    fps: int = 30  # frames per second of the video


def pick_gl_backend() -> str:
    """MUJOCO_GL for offscreen rendering: the user's choice, a display's default, else EGL if it
    works, else OSMesa."""
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY"):
        return os.environ.get("MUJOCO_GL", "glfw")
    probe = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        if (
            subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True).returncode
            == 0
        ):
            return backend
    raise SystemExit(
        "error: no offscreen OpenGL renderer for MuJoCo (EGL and OSMesa both failed): install "
        "OSMesa "
        "(Debian/Ubuntu: apt-get install libosmesa6) or GPU EGL drivers, or set MUJOCO_GL yourself"
    )


def load_policy(path):
    """(record, method module, the run's Args, dataset info) for a record, or one line saying what
    is wrong."""
    try:
        rec = load_record(path)
    except ValueError as e:
        hint = f" (this version reads {RECORD_FORMAT})" if "unknown record format" in str(e) else ""
        raise SystemExit(f"error: {e}{hint}") from None
    program = ALGORITHMS / f"{rec.meta['algorithm']}.py"
    if not program.exists():
        raise SystemExit(
            f"error: {path} was written by {rec.meta['algorithm']}, but {program} does not exist; "
            f"check out the version of the code that trained it"
        )
    from unifloral_kit.methods import load_method
    from unifloral_kit.sweep import parse_method_args

    method = load_method(program)
    fields = {f.name for f in dataclasses.fields(method.Args)}
    # Records from before the runner carried its flags among the method's: they do not change a
    # policy.
    saved = {k: v for k, v in rec.meta["args"].items() if k not in OPTION_NAMES}
    unknown = sorted(set(saved) - fields)
    if unknown:
        raise SystemExit(
            f"error: {path} holds arguments {unknown} that {program.name} no longer has: the "
            f"record is from an older version of the method; check out that version to replay it"
        )
    try:
        args = parse_method_args(method.Args, saved)
    except ValueError as e:
        raise SystemExit(
            f"error: {path}: its arguments no longer parse with {program.name}: {e}"
        ) from None
    _, info = method.load_dataset(args.dataset)
    return rec, method, args, info


def frame_recorder(path: str, episodes: int, fps: int):
    """A gymnasium wrapper class that encodes the frames of its first `episodes` episodes to
    `path`."""
    import gymnasium as gym
    import imageio.v2 as imageio

    class FrameRecorder(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.writer, self.done_episodes, self.lengths = (
                imageio.get_writer(path, fps=fps, macro_block_size=1),
                0,
                [],
            )

        def record(self):
            if self.done_episodes < episodes:
                self.writer.append_data(self.env.render())

        def reset(self, **kwargs):
            out = self.env.reset(**kwargs)
            self.record()
            self.lengths.append(0)
            return out

        def step(self, action):
            out = self.env.step(action)
            self.record()
            self.lengths[-1] += 1
            self.done_episodes += bool(out[2] or out[3])
            return out

        def close(self):
            self.writer.close()
            FrameRecorder.lengths = self.lengths[:episodes]
            super().close()

    return FrameRecorder


def record_video(
    method, act, rec, info, path: str, episodes: int, seed: int, size, fps: int
) -> list[int]:
    """Worker 0's first `episodes` episodes (same resets as in the evaluation) through the method's
    own evaluate."""
    import warnings

    import gymnasium as gym

    # imageio starts ffmpeg; JAX only warns
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    try:
        recorder = frame_recorder(path, episodes, fps)
    except ImportError:
        raise SystemExit(
            'error: --video needs imageio and imageio-ffmpeg: pip install -e ".[video]"'
        ) from None
    spec = info.env_spec

    def make(**kwargs):
        return recorder(gym.make(spec, render_mode="rgb_array", width=size[0], height=size[1]))

    gym.register(
        id="UnifloralReplay-v0", entry_point=make, max_episode_steps=None, disable_env_checker=True
    )
    try:
        replay_info = info._replace(env_spec=gym.spec("UnifloralReplay-v0"))
        method.evaluate(act, rec.params, replay_info, episodes, 1, seed)
    finally:
        gym.registry.pop("UnifloralReplay-v0", None)
    return recorder.lengths


def replay(args: ReplayArgs) -> dict:
    if args.video:
        # before MuJoCo is imported
        os.environ["MUJOCO_GL"] = os.environ["PYOPENGL_PLATFORM"] = pick_gl_backend()
    rec, method, run_args, info = load_policy(args.record)
    episodes = rec.meta["num_episodes"] if args.episodes is None else args.episodes
    if (
        episodes <= 0
        or args.video_episodes <= 0
        or (args.workers is not None and args.workers <= 0)
    ):
        raise SystemExit("error: --episodes, --video_episodes and --workers must be positive")
    seed = method.evaluation_seed(run_args.seed) if args.seed is None else args.seed
    act = method.make_act(run_args, len(info.action_low))
    returns = method.evaluate(
        act, rec.params, info, episodes, args.workers or run_args.eval_workers, seed
    )
    scores = info.score(returns)
    print(
        f"[replay] {rec.meta['algorithm']} on {info.dataset_id} ({Path(args.record).name}), "
        f"seed {seed}: {len(returns)} episodes, return {returns.mean():.1f} +- {returns.std():.1f}"
        + (
            f", score {scores.mean():.1f} +- {scores.std():.1f}"
            if scores is not None
            else " (unnormalised)"
        )
    )
    same_run = episodes == rec.meta["num_episodes"] and seed == method.evaluation_seed(
        run_args.seed
    )
    if same_run and (args.workers or run_args.eval_workers) == run_args.eval_workers:
        match = np.array_equal(returns, rec.returns)
        print(f"[replay] saved returns reproduced exactly: {match}")
    lengths = None
    if args.video:
        lengths = record_video(
            method, act, rec, info, args.video, args.video_episodes, seed, args.video_size, args.fps
        )
        print(
            f"[replay] video: {args.video} ({len(lengths)} episodes, "
            f"{sum(n + 1 for n in lengths)} frames at {args.fps} fps)"
        )
    return {"returns": returns, "scores": scores, "video_episode_lengths": lengths}


if __name__ == "__main__":
    replay(tyro.cli(ReplayArgs, config=(tyro.conf.FlagConversionOff,), use_underscores=True))
