"""Which torch device a stage runs on, said out loud.

``resolve_device("auto")`` takes the first CUDA device when torch can use one, else the CPU,
and returns a one-line reason with it, which every torch stage (train, train-generator,
rollout, diagnose) writes to its log. A GPU that torch cannot use is the silent failure this
guards against: a job holding a GPU node with a CPU build of torch installed would otherwise
train on the CPU without a word, so that case is a warning naming the cause.
"""

from __future__ import annotations

import glob
import os
import shutil

import torch

INSTALL_HINT = ("install a CUDA build of torch into the project's environment (README, "
                "'On a GPU machine')")


def visible_gpu() -> str | None:
    """What shows an NVIDIA GPU to this process without asking torch (a driver's device node,
    its /proc entry, or nvidia-smi on PATH), or None. CUDA_VISIBLE_DEVICES set to nothing
    (or -1) hides every GPU, as it does from CUDA."""
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) in ("", "-1"):
        return None
    for pattern in ("/dev/nvidia[0-9]*", "/proc/driver/nvidia/gpus/*"):
        found = sorted(glob.glob(pattern))
        if found:
            return found[0]
    return shutil.which("nvidia-smi")


def resolve_device(device: str) -> tuple[torch.device, str]:
    """The torch device for ``device`` (``auto``, ``cpu``, ``cuda`` or ``cuda:N``) and a line
    saying which was chosen and why; a GPU torch cannot use makes that line a warning. A CUDA
    device asked for by name that torch cannot use is an error."""
    cuda = torch.cuda.is_available()
    if device == "auto":
        if cuda:
            return torch.device("cuda"), (f"device: cuda (auto: CUDA available, "
                                          f"{torch.cuda.get_device_name(0)})")
        gpu = visible_gpu()
        if gpu is None:
            return torch.device("cpu"), "device: cpu (auto: no CUDA device)"
        if torch.version.cuda is None:
            why = f"the installed torch {torch.__version__} is a CPU build; {INSTALL_HINT}"
        else:
            why = (f"torch {torch.__version__} (CUDA {torch.version.cuda}) cannot use it: "
                   "check the driver and CUDA_VISIBLE_DEVICES")
        return torch.device("cpu"), (f"warning: device: cpu, although a GPU is present ({gpu}): "
                                     f"{why}")
    try:
        resolved = torch.device(device)
    except RuntimeError as error:
        raise ValueError(f"device {device!r}: {error}") from None
    if resolved.type == "cuda" and not cuda:
        if torch.version.cuda is None:
            raise ValueError(f"device {device!r} requested, but the installed torch "
                             f"{torch.__version__} is a CPU build; {INSTALL_HINT}")
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return resolved, f"device: {resolved} (as requested)"
