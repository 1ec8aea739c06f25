"""Import a method file as a module (method files are scripts, not a package)."""

import importlib.util
import sys
from pathlib import Path

ALGORITHMS = Path(__file__).resolve().parents[1] / "algorithms"


def load_method(name_or_path):
    """`load_method("td3_bc")` or `load_method("path/to/file.py")` -> the module, with its Args,
    main, ..."""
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
