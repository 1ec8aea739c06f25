"""Import a method file as a module (method files are scripts, not a package)."""

import importlib.util
import sys
from pathlib import Path

ALGORITHMS = Path(__file__).resolve().parents[1] / "algorithms"


def load_method(name_or_path):
    """`load_method("td3_bc")` or `load_method("path/to/file.py")` -> the module, with its Args, main, ..."""
    path = (
        Path(name_or_path)
        if str(name_or_path).endswith(".py")
        else ALGORITHMS / f"{name_or_path}.py"
    )
    if not path.exists():
        raise SystemExit(f"error: no method file {path}")
    if (
        str(path.resolve().parent) not in sys.path
    ):  # as when run as a script: mopo.py imports dynamics.py beside it
        sys.path.insert(0, str(path.resolve().parent))
    spec = importlib.util.spec_from_file_location(f"method_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # tyro and inspect look classes up through their module
    spec.loader.exec_module(module)
    return module


CONFIGS = ALGORITHMS.parent / "configs"
UNIFLORAL_NAMES = {
    "td3_alpha": "actor_q_coef",
    "beta": "awr_temperature",
    "expectile": "value_expectile",
    "exp_adv_clip": "awr_exp_adv_clip",
    "eta": "diversity_coef",
}  # standalone name -> unifloral switch


# What turns a configs/unifloral/ config (the paper's table and the released unified file's fixed choices) into the
# standalone file of the same name (the released standalone file's defaults), where the two disagree.
STANDALONE = {
    "bc": {"init": "default", "bc_mean_over_actions": True},
    "td3_bc": {"init": "default", "bc_mean_over_actions": True},
    "iql": {"init": "default"},
    "rebrac": {"actor_ln": False},
}


def unifloral_config_args(name: str, **values):
    """unifloral.py's Args from configs/unifloral/<name>.yaml's fixed settings plus `values` (for the swept ones)."""
    import yaml

    spec = yaml.safe_load((CONFIGS / "unifloral" / f"{name}.yaml").read_text())["parameters"]
    fixed = {
        k: tuple(s["value"]) if isinstance(s["value"], list) else s["value"]
        for k, s in spec.items()
        if "value" in s
    }
    return load_method("unifloral").Args(**{**fixed, **values})


def unifloral_args(name: str, standalone):
    """The config `name` carrying a standalone run's method settings (its Args from `lr` on), in unifloral's names,
    with the STANDALONE switches: the unified run that reproduces that standalone run."""
    import dataclasses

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
