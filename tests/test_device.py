"""Which device a stage runs on, and that it says so (ccac.runtime)."""

from __future__ import annotations

import pytest
import torch

from ccac import runtime as device_module
from ccac.runtime import resolve_device, visible_gpu


@pytest.fixture
def no_cuda(monkeypatch):
    """This machine as a GPU node would look with a CPU build of torch installed."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.version, "cuda", None)


def test_auto_on_a_machine_without_a_gpu_says_cpu(no_cuda, monkeypatch):
    monkeypatch.setattr(device_module, "visible_gpu", lambda: None)
    chosen, line = resolve_device("auto")
    assert chosen == torch.device("cpu")
    assert line == "device: cpu (auto: no CUDA device)"


def test_auto_warns_of_a_gpu_that_a_cpu_build_of_torch_cannot_use(no_cuda, monkeypatch):
    monkeypatch.setattr(device_module, "visible_gpu", lambda: "/dev/nvidia0")
    chosen, line = resolve_device("auto")
    assert chosen == torch.device("cpu")
    assert line.startswith("warning: device: cpu, although a GPU is present (/dev/nvidia0)")
    assert f"torch {torch.__version__} is a CPU build" in line and "'On a GPU machine'" in line


def test_auto_names_a_cuda_build_that_still_cannot_see_the_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.version, "cuda", "12.8")
    monkeypatch.setattr(device_module, "visible_gpu", lambda: "nvidia-smi")
    _, line = resolve_device("auto")
    assert line.startswith("warning:") and "CUDA 12.8" in line and "CUDA_VISIBLE_DEVICES" in line


def test_cuda_asked_for_by_name_without_cuda_is_an_error(no_cuda):
    with pytest.raises(ValueError, match="'cuda' requested, but the installed torch .* CPU build"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="device 'gpu'"):
        resolve_device("gpu")


def test_an_explicit_cpu_is_taken_as_asked():
    assert resolve_device("cpu") == (torch.device("cpu"), "device: cpu (as requested)")


def test_visible_gpu_finds_a_driver_node_and_respects_cuda_visible_devices(monkeypatch):
    monkeypatch.setattr(device_module.glob, "glob",
                        lambda pattern: ["/dev/nvidia0"] if pattern.startswith("/dev/") else [])
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    assert visible_gpu() == "/dev/nvidia0"
    for hidden in ("", "-1"):
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", hidden)
        assert visible_gpu() is None
    monkeypatch.setattr(device_module.glob, "glob", lambda pattern: [])
    monkeypatch.setattr(device_module.shutil, "which", lambda name: None)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    assert visible_gpu() is None


def test_every_torch_stage_logs_its_device(tmp_path, make_dataset, no_cuda, monkeypatch):
    """train and train-generator write the line to their text logs; rollout prints it (the
    workflow keeps its output as the job's log)."""
    import subprocess
    import sys

    from ccac.data.dataset import save
    from ccac.algos.ccac.pretrain import log_paths, train_generator
    from ccac.train import train

    # Reward returns that differ, so the rollout's reward normalisation has a range.
    costs = [[1.0] * (2 * k) + [0.0] * (20 - 2 * k) for k in range(6)]
    data_file = tmp_path / "data.parquet"
    save(make_dataset(costs, rewards=[[float(k)] * 20 for k in range(6)]), data_file)
    monkeypatch.setattr(device_module, "visible_gpu", lambda: "/dev/nvidia0")
    train("bc_safe", data_file, tmp_path / "run", steps=2, seed=0,
          overrides=["batch_size=8", "hidden_dim=8"], device="auto", progress=False)
    assert "warning: device: cpu, although a GPU is present" in (tmp_path / "run" /
                                                                "train.log").read_text()
    train_generator(data_file, tmp_path / "g.pt", steps=2, seed=0, device="auto",
                    overrides=["batch_size=8"], progress=False)
    assert "warning: device: cpu" in log_paths(tmp_path / "g.pt")[1].read_text()
    rollout = subprocess.run(
        [sys.executable, "-m", "ccac", "rollout", "--policy", str(tmp_path / "run"),
         "--task", "BallRun", "--budgets", "5", "--episodes", "1", "--out",
         str(tmp_path / "r.parquet"), "--device", "cpu", "--quiet"],
        capture_output=True, text=True)
    assert rollout.returncode == 0, rollout.stderr
    assert "device: cpu (as requested)" in rollout.stderr
    # Quiet, as under the workflow, it still says how far it has got.
    assert "rollout BallRun: budget 5 done (1/1)" in rollout.stdout


def test_a_seeded_fork_restores_the_cpu_stream_and_forks_every_cuda_device(monkeypatch):
    from contextlib import contextmanager

    from ccac.runtime import forked_global_rng

    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    with forked_global_rng(seed=1):
        inside = torch.rand(3)
    assert torch.equal(torch.rand(3), expected)  # the caller's stream went on untouched
    with forked_global_rng(seed=1):
        assert torch.equal(torch.rand(3), inside)  # the same seed, the same draws
    # On a machine with two GPUs both CUDA streams are forked, not just the CPU's (whose fork
    # alone would leave every device reseeded by manual_seed).
    forked = []

    @contextmanager
    def recording_fork(devices):
        forked.append(list(devices))
        yield

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.random, "fork_rng", recording_fork)
    monkeypatch.setattr(torch, "manual_seed", lambda seed: None)
    with forked_global_rng(seed=1):
        pass
    assert forked == [[0, 1]]


@pytest.fixture
def tf32_restored():
    """torch's TF32 switches (module-level flags, not plain attributes) as they were."""
    matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul, cudnn


def test_tf32_is_off_unless_asked_and_the_device_line_says_when_it_is_on(monkeypatch,
                                                                         tf32_restored):
    from ccac import cli
    from ccac.runtime import allow_tf32

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda index=0: "a test GPU")
    assert not torch.backends.cuda.matmul.allow_tf32  # torch's default, FP32
    assert "TF32" not in resolve_device("auto")[1]
    assert cli.build_parser().parse_args(["train", "--algo", "bc_safe", "--data", "d",
                                          "--out", "o"]).tf32 is False
    allow_tf32()
    assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    assert resolve_device("auto")[1].endswith("; TF32 matmuls on (--tf32)")
    assert "TF32" not in resolve_device("cpu")[1]  # the CPU has no TF32 to speak of
