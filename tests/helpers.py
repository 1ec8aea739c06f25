"""What several test files share: the small budgets, the unified configs' standalone runs, and a
brute-force reference for EDAC's diversity term."""

import contextlib
import dataclasses
import io
import runpy
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from unifloral_kit.methods import ALGORITHMS, load_method

# A short evaluation: 3 episodes between chunks of 1,000 updates, 10 at the end, on 5 workers.
EVAL = dict(eval_interval=1000, eval_episodes=3, eval_workers=5, eval_final_episodes=10)
# ... and small networks and batches: the learning tests' budget on the InvertedPendulum fixtures.
FAST = dict(**EVAL, batch_size=64, hidden_dims=(64, 64))

CONFIGS = ALGORITHMS.parent / "configs"
UNIFLORAL_NAMES = {
    "td3_alpha": "actor_q_coef",
    "beta": "awr_temperature",
    "expectile": "value_expectile",
    "exp_adv_clip": "awr_exp_adv_clip",
    "eta": "diversity_coef",
}  # standalone name -> unifloral switch


# What turns a configs/unifloral/ config (the paper's table and the released unified file's fixed
# choices) into the standalone file of the same name (the released standalone file's defaults),
# where the two disagree.
STANDALONE = {
    "bc": {"init": "default", "bc_mean_over_actions": True},
    "td3_bc": {"init": "default", "bc_mean_over_actions": True},
    "iql": {"init": "default"},
    "rebrac": {"actor_ln": False},
}


def unifloral_config_args(name: str, **values):
    """unifloral.py's Args from configs/unifloral/<name>.yaml's fixed settings plus `values` (for
    the swept ones)."""
    spec = yaml.safe_load((CONFIGS / "unifloral" / f"{name}.yaml").read_text())["parameters"]
    fixed = {
        k: tuple(s["value"]) if isinstance(s["value"], list) else s["value"]
        for k, s in spec.items()
        if "value" in s
    }
    return load_method("unifloral").Args(**{**fixed, **values})


def unifloral_args(name: str, standalone):
    """The config `name` carrying a standalone run's method settings (its Args from `lr` on), in
    unifloral's names, with the STANDALONE switches: the unified run that reproduces that standalone
    run."""
    fields = [f.name for f in dataclasses.fields(standalone)]
    values = {"num_updates": standalone.num_updates, **STANDALONE.get(name, {})}
    for field in fields[fields.index("lr") :]:
        v = getattr(standalone, field)
        if field == "hidden_dims":
            values.update(actor_hidden_dims=v, critic_hidden_dims=v)
        elif field == "lr":
            values.update(lr=v, actor_lr=v)
        else:
            values[UNIFLORAL_NAMES.get(field, field)] = v
    return unifloral_config_args(name, **values)


def brute_force_diversity(apply_fn, params, obs, action):
    """EDAC's eq. 4 pair by pair: sum_{i != j} cos(grad_a Q_i, grad_a Q_j) / (N - 1), batch mean;
    and the per-critic action gradients, (N, batch, |A|). Differentiable in the parameters."""
    # Q_i(s_b, a_b) reads a_b alone: grad of the sum per critic
    num = len(jax.tree.leaves(params)[0])
    grads = [jax.grad(lambda a, i=i: apply_fn(params, obs, a)[i].sum())(action) for i in range(num)]
    unit = [g / (jnp.linalg.norm(g, axis=-1, keepdims=True) + 1e-6) for g in grads]
    pairs = [(unit[i] * unit[j]).sum(-1) for i in range(num) for j in range(num) if i != j]
    return (sum(pairs) / (num - 1)).mean(), jnp.stack(grads)


def run_as_main(argv: list[str], monkeypatch) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of `python ARGV` (a script's path, or -m and a module) run in
    this process, for a command line that its tyro parse ends (--help, a bad flag): no new process
    that imports JAX again."""
    module = argv[0] == "-m"
    target, args = (argv[1], argv[2:]) if module else (argv[0], argv[1:])
    monkeypatch.setattr(sys, "argv", [target, *args])
    if not module:  # as python does for a script: its folder first on the path
        monkeypatch.setattr(sys, "path", [str(Path(target).parent), *sys.path])
    out, err = io.StringIO(), io.StringIO()
    with (
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
        warnings.catch_warnings(),
    ):
        # runpy: a module the tests imported already runs again as __main__
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            if module:
                runpy.run_module(target, run_name="__main__", alter_sys=True)
            else:
                runpy.run_path(target, run_name="__main__")
        except SystemExit as e:
            return e.code or 0, out.getvalue(), err.getvalue()
    raise AssertionError(f"{argv} finished without exiting in its command-line parse")


def assert_first_adam_steps(state, after, eps=1e-5) -> int:
    """Every network of `state` that `after` stepped once moved by Adam's first step, -lr g /
    (|g| + eps): the ratio of step to g / (|g| + eps) is one learning rate for every parameter of
    a network (g read back from the first moment, 0.1 g). Returns how many were checked."""
    checked = 0
    for field in state._fields:
        before, trained = getattr(state, field), getattr(after, field)
        if not hasattr(before, "opt_state") or int(trained.step) != 1:
            continue  # a network stepped more than once (TD3's two critic steps) or absent
        g = jax.tree.map(lambda m: m / 0.1, trained.opt_state[0].mu)
        ratios = []
        for p0, p1, gi in zip(*map(jax.tree.leaves, (before.params, trained.params, g))):
            p0, p1, gi = (np.asarray(x, np.float64) for x in (p0, p1, gi))
            p0, p1, gi = (x[np.abs(gi) > 1e-4] for x in (p0, p1, gi))  # the moved ones
            ratios.append((p0 - p1) * (np.abs(gi) + eps) / gi)
        ratios = np.concatenate(ratios)
        np.testing.assert_allclose(ratios, np.median(ratios), rtol=2e-3, err_msg=field)
        checked += 1
    return checked


class Clock:
    """A module's `time` whose clock advances `step` seconds at each reading, from `now`."""

    def __init__(self, now: float, step: float):
        self.now, self.step = now, step

    def time(self) -> float:
        self.now += self.step
        return self.now - self.step

    def __getattr__(self, name):  # the rest of the time module as it is
        return getattr(time, name)


def compiled(fn, *args):
    """fn(*args) as one compiled program. Run eagerly, every operation of a test's reference
    computation or a network's init is an XLA program of its own (tens of ms each to compile, most
    of a quick test's time); here the arrays among args' leaves are the program's arguments and
    every other leaf (settings, sizes) a constant of its trace."""
    leaves, tree = jax.tree.flatten(args)
    is_array = [isinstance(x, (jax.Array, np.ndarray)) for x in leaves]

    def program(arrays):
        given = iter(arrays)
        return fn(
            *jax.tree.unflatten(tree, [next(given) if a else x for x, a in zip(leaves, is_array)])
        )

    return jax.jit(program)([x for x, a in zip(leaves, is_array) if a])
