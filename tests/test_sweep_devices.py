"""One GPU per sweep worker: each local worker (`--executor subprocess` or `local`) sees one GPU,
round-robin over the machine's (or --devices), and workers that share a GPU preallocate a share
of its memory that fits. Without a GPU nothing changes. The device list is read by one function,
sweep.gpu_ids, which these tests set."""

import ast
import os
import shutil
from pathlib import Path

import pytest

from unifloral_kit import sweep


@pytest.mark.parametrize("num_gpus", [0, 1, 2, 4])
@pytest.mark.parametrize("workers", range(1, 9))
def test_each_worker_sees_one_gpu_round_robin_and_shares_fit(num_gpus, workers):
    gpus = [str(2 * i) for i in range(num_gpus)]  # any ids, not only 0..G-1
    envs, line = sweep.worker_environments(workers, gpus, {})
    assert len(envs) == workers
    if not gpus:
        assert envs == [{}] * workers and line == ""
        return
    on = [e["CUDA_VISIBLE_DEVICES"] for e in envs]
    assert on == [gpus[i % num_gpus] for i in range(workers)]
    counts = [on.count(g) for g in gpus]
    assert max(counts) - min(counts) <= 1  # as even as the numbers allow
    fraction = sweep.mem_fraction_variable()
    for e in envs:
        k = on.count(e["CUDA_VISIBLE_DEVICES"])
        if k == 1:  # alone on its GPU: JAX's own default
            assert set(e) == {"CUDA_VISIBLE_DEVICES"}
        else:
            assert set(e) == {"CUDA_VISIBLE_DEVICES", fraction}
            assert k * float(e[fraction]) <= 0.9 < k * (float(e[fraction]) + 0.01)
    assert line.startswith(f"[sweep] {workers} worker{'s' * (workers > 1)} on {num_gpus} GPU")
    assert f"{max(counts)} per GPU" in line
    if max(counts) > 1:
        assert f"{90 // max(counts)}% of memory each" in line


def test_the_line_says_how_the_workers_share_the_gpus():
    assert sweep.worker_environments(4, ["0", "1"], {})[1] == (
        "[sweep] 4 workers on 2 GPUs (0, 1): 2 per GPU, 45% of memory each"
    )
    assert sweep.worker_environments(2, ["0", "1", "2", "3"], {})[1] == (
        "[sweep] 2 workers on 4 GPUs (0, 1, 2, 3): 1 per GPU, GPUs 2, 3 idle"
    )
    assert "up to 2 per GPU" in sweep.worker_environments(3, ["0", "1"], {})[1]
    assert sweep.worker_environments(0, ["0", "1"], {}) == ([], "")  # a sweep with nothing to run


@pytest.mark.parametrize("variable", sweep.MEMORY_VARIABLES)
def test_memory_settings_the_user_made_are_kept(variable):
    """A user's own JAX memory variable is never overridden (both fraction names set at once is
    an error in JAX): only the device is assigned."""
    envs, line = sweep.worker_environments(4, ["0"], {variable: "0.2"})
    assert all(set(e) == {"CUDA_VISIBLE_DEVICES"} for e in envs)
    assert f"memory as {variable} sets it" in line


def test_the_memory_fraction_variable_is_the_one_the_installed_jaxlib_reads():
    import jaxlib.xla_client

    name = sweep.mem_fraction_variable()
    assert name in sweep.MEM_FRACTION
    assert name in Path(jaxlib.xla_client.__file__).read_text()


def test_the_machines_gpus_are_cuda_visible_devices_or_nvidia_smis(monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "2, 5")
    assert sweep.gpu_ids() == ["2", "5"]
    for hidden in ("", "-1"):
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", hidden)
        assert sweep.gpu_ids() == []
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    if shutil.which("nvidia-smi") is None:
        assert sweep.gpu_ids() == []


def test_devices_names_the_gpus_and_a_bad_list_is_refused(monkeypatch, capsys):
    monkeypatch.setattr(sweep, "gpu_ids", lambda: ["0", "1", "2", "3"])
    args = sweep.SweepArgs("configs/algorithms/bc.yaml", devices="0,2")
    envs = sweep.device_plan(args, 4)
    assert [e["CUDA_VISIBLE_DEVICES"] for e in envs] == ["0", "2", "0", "2"]
    assert "4 workers on 2 GPUs (0, 2)" in capsys.readouterr().out
    all_four = sweep.device_plan(sweep.SweepArgs("configs/algorithms/bc.yaml"), 4)
    assert [e["CUDA_VISIBLE_DEVICES"] for e in all_four] == ["0", "1", "2", "3"]
    with pytest.raises(SystemExit, match="--devices '0,,2' must be GPU ids"):
        sweep.device_plan(sweep.SweepArgs("configs/algorithms/bc.yaml", devices="0,,2"), 2)


def test_a_run_is_started_with_its_workers_environment(tmp_path):
    """execute() starts the runner with the worker's variables added to this process's own: a
    program that prints them at import sees its GPU and memory share."""
    program = tmp_path / "show_env.py"
    keys = ["CUDA_VISIBLE_DEVICES", "XLA_CLIENT_MEM_FRACTION", "PATH"]
    program.write_text(
        f"import os\nprint({{k: os.environ.get(k) for k in {keys!r}}})\nraise SystemExit(0)\n"
    )
    log = tmp_path / "run.log"
    env = {"CUDA_VISIBLE_DEVICES": "1", "XLA_CLIENT_MEM_FRACTION": "0.45"}
    assert sweep.execute(program, {}, tmp_path, log, env) == 0
    shown = ast.literal_eval(log.read_text().strip().splitlines()[-1])
    assert shown == {**env, "PATH": os.environ["PATH"]}
