"""What every training stage needs around its update: the device, seeding, the log, and a loop
that checkpoints and resumes.

* ``resolve_device("auto")`` takes the first CUDA device when torch can use one, else the CPU,
  and returns a one-line reason with it, which every torch stage (train, train-generator,
  rollout, diagnose) writes to its log. A GPU that torch cannot use is the silent failure this
  guards against: a job holding a GPU node with a CPU build of torch installed would otherwise
  train on the CPU without a word, so that case is a warning naming the cause.
* ``seed_everything`` seeds torch, numpy and ``random``; ``flush_denormals`` keeps tiny
  gradients from slowing CPU matmuls.
* :class:`TrainingLoop` runs ``steps`` updates with a progress bar, averages their metrics over
  each log interval into a CSV and a text log, and with ``checkpoint_every`` saves and restores
  everything the loop owns (step, elapsed time, the log so far, the global random generators)
  beside what the stage adds (weights, optimisers, samplers). ``ccac train`` and
  ``ccac train-generator`` are this loop around different updates.
"""

from __future__ import annotations

import glob
import json
import os
import random
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ccac.config import check_positive
from ccac.io import load_checkpoint, save_torch, write_csv, write_text

# ---------------------------------------------------------------------------------------------
# The device

INSTALL_HINT = ("install a CUDA build of torch into the project's environment "
                "(docs/reference/running.md, 'On a GPU machine')")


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


def allow_tf32() -> None:
    """TF32 for CUDA matrix products and convolutions, for the rest of the process (the CLI's
    ``--tf32``). Off unless asked: torch's default FP32 matmuls are what the reference code
    computes with; the device line says when it is on."""
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True


def resolve_device(device: str) -> tuple[torch.device, str]:
    """The torch device for ``device`` (``auto``, ``cpu``, ``cuda`` or ``cuda:N``) and a line
    saying which was chosen and why (and, on CUDA, whether TF32 is on); a GPU torch cannot use
    makes that line a warning. A CUDA device asked for by name that torch cannot use is an
    error."""
    chosen, line = _resolve_device(device)
    if chosen.type == "cuda" and torch.backends.cuda.matmul.allow_tf32:
        line += "; TF32 matmuls on (--tf32)"
    return chosen, line


def _resolve_device(device: str) -> tuple[torch.device, str]:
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


# ---------------------------------------------------------------------------------------------
# Seeds and numerics


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)  # also seeds every CUDA device


@contextmanager
def forked_global_rng(seed: int | None = None):
    """Inside: torch's global generators, the CPU's and every CUDA device's, seeded with
    ``seed`` (None: as they were); on exit each is back where it was. ``fork_rng(devices=[])``
    forks the CPU's alone, so a ``manual_seed`` inside it (which seeds every device) would
    leave each CUDA stream reset."""
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        if seed is not None:
            torch.manual_seed(seed)
        yield


def flush_denormals() -> None:
    """Treat denormal floats as zero on the CPU. A multiplier at its lower clamp backpropagates
    gradients around 1e-39, and matmuls over denormals run about 100x slower."""
    torch.set_flush_denormal(True)


def rng_state() -> dict:
    """The global generators' states as tensors and plain values, so a checkpoint loads with
    ``weights_only=True`` (no pickled numpy objects)."""
    kind, keys, position, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)),
                       "position": int(position), "has_gauss": int(has_gauss),
                       "gauss": float(gauss)},
             "random": {"version": int(version), "internal": list(internal),
                        "gauss_next": gauss_next}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["kind"], numpy_state["keys"].numpy().astype(np.uint32),
                         numpy_state["position"], numpy_state["has_gauss"],
                         numpy_state["gauss"]))
    python_state = state["random"]
    random.setstate((python_state["version"], tuple(python_state["internal"]),
                     python_state["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def torch_stream(state: dict, device: torch.device,
                 generator: torch.Generator | None = None) -> torch.Generator:
    """A generator on ``device`` (a new one, or ``generator`` set anew) that continues the
    stream of torch draws a run would make there from torch's global generator, whose saved
    state (``rng_state()``) is ``state``."""
    generator = generator or torch.Generator(device=device)
    if device.type == "cuda":
        generator.set_state(state["cuda"][device.index or 0])
    else:
        generator.set_state(state["torch"])
    return generator


def with_torch_stream(state: dict, generator: torch.Generator, device: torch.device
                      ) -> dict:
    """``state`` (``rng_state()``) with the torch stream on ``device`` taken from
    ``generator``: the global state the run would have after the generator's draws."""
    state = dict(state)
    if device.type == "cuda":
        cuda = list(state["cuda"])
        cuda[device.index or 0] = generator.get_state()
        state["cuda"] = cuda
    else:
        state["torch"] = generator.get_state()
    return state


def plain(value):
    """``value`` with numpy scalars and str subclasses (torch's version) as plain Python
    values, which ``weights_only`` loading accepts."""
    return json.loads(json.dumps(value, default=float))


# ---------------------------------------------------------------------------------------------
# Logging


def line_logger(lines: list[str], progress: bool) -> Callable[[str], None]:
    """A ``log(message)`` that keeps every line (for the run's text log) and prints it: through
    tqdm beside a progress bar, else plainly, so a quiet run's redirected output (e.g. a
    Snakemake log) has it too."""

    def log(message: str) -> None:
        lines.append(message)
        if progress:
            tqdm.write(message)
        else:
            print(message, flush=True)

    return log


# ---------------------------------------------------------------------------------------------
# Resuming


class ResumeError(ValueError):
    pass


def check_resumable(path: Path, saved: dict, current: dict, step: int, steps: int,
                    keys=None) -> None:
    """ResumeError unless the checkpoint at ``path`` (of the run described by ``saved``, at
    ``step``) continues the run ``current`` asks for: the same ``keys`` (default: all of
    ``current``'s) and no further than ``steps``."""
    mismatched = [key for key in (current if keys is None else keys)
                  if saved.get(key) != current[key]]
    if mismatched:
        raise ResumeError(f"{path} belongs to a different run ({', '.join(mismatched)} "
                          "differ); delete it or choose another --out")
    if step > steps:
        raise ResumeError(f"{path} is at step {step}, beyond --steps {steps}")


# ---------------------------------------------------------------------------------------------
# The loop


PACE_STEPS = 20  # steps after which a run says how fast it goes, before its first log row


class TrainingLoop:
    """``steps`` calls of an update, logged and checkpointed; resumable.

    ``run`` describes the run (what config.json holds); a checkpoint resumes only a run whose
    ``resume_keys`` of it are equal (default: every key). The loop's own state is the step,
    the elapsed time, the log rows and lines so far and the metric sums of the open log
    interval, so a resumed row averages the same steps as an unbroken run's, and the global
    random generators. The stage's state (weights, optimisers, its sampler) is what
    ``stage_state()`` returns, saved under the checkpoint's ``stage`` key.

    Use: build the stage's objects (which may draw from the seeded generators), then
    ``restore()``: None on a fresh start, else the checkpointed stage state to load; then
    ``run(update, stage_state)``.
    """

    def __init__(self, *, desc: str, steps: int, log_every: int, checkpoint_every: int | None,
                 checkpoint_path: Path, csv_path: Path, text_path: Path, run: dict,
                 resume_keys=None, progress: bool = True):
        check_positive(steps=steps, log_every=log_every, checkpoint_every=checkpoint_every)
        self.desc, self.steps, self.log_every = desc, steps, log_every
        self.checkpoint_every, self.checkpoint_path = checkpoint_every, checkpoint_path
        self.csv_path, self.text_path, self.run = csv_path, text_path, run
        self.resume_keys, self.progress = resume_keys, progress
        self.start_step, self.elapsed_before = 0, 0.0
        self._started = time.perf_counter()
        self.saved_rng: dict | None = None
        self.rows: list[dict] = []
        self.lines: list[str] = []
        self.sums: dict[str, float | torch.Tensor] = {}
        self.count = 0
        self.log = line_logger(self.lines, progress)

    def restore(self, global_rng: bool = True) -> dict | None:
        """Resume from the checkpoint if there is one (checked to continue this run): the
        loop's state is restored, and the global generators unless ``global_rng`` is false
        (runs sharing a process keep theirs apart: ``saved_rng`` then holds the saved state);
        the stage's state is returned."""
        state = load_checkpoint(self.checkpoint_path) if self.checkpoint_every else None
        if state is None:
            return None
        check_resumable(self.checkpoint_path, state["run"], self.run, state["step"],
                        self.steps, self.resume_keys)
        self.start_step, self.elapsed_before = state["step"], state["elapsed_s"]
        self.rows, self.sums, self.count = state["log_rows"], state["log_sums"], state["log_count"]
        self.lines[:] = state["log_lines"]
        # The job's own log (a Snakemake log, written afresh by each attempt) starts with what
        # the attempts before it printed, so it reads as one run.
        print(f"(the {len(self.lines)} lines the run logged before its checkpoint at step "
              f"{self.start_step}:)", flush=True)
        for line in self.lines:
            print(f"  {line}", flush=True)
        self.saved_rng = state["rng"]
        if global_rng:
            set_rng_state(state["rng"])
        return state["stage"]

    @property
    def resumed(self) -> bool:
        return self.start_step > 0

    def write_text_log(self) -> None:
        write_text(self.text_path, "\n".join(self.lines) + "\n")

    def save(self, step: int, stage: dict, rng: dict | None = None) -> None:
        """The checkpoint at ``step``: the loop's state, ``rng`` (default: the global
        generators') and the stage's state. Tensors, numbers, strings and lists only, so it
        loads with weights_only=True."""
        save_torch({"run": plain(self.run), "step": step, "elapsed_s": self.elapsed(),
                    "rng": rng_state() if rng is None else rng, "log_rows": plain(self.rows),
                    "log_lines": self.lines,
                    "log_sums": {key: float(value) for key, value in self.sums.items()},
                    "log_count": self.count, "stage": stage}, self.checkpoint_path)

    def log_due(self, step: int) -> bool:
        return step % self.log_every == 0 or step == self.steps

    def checkpoint_due(self, step: int) -> bool:
        return bool(self.checkpoint_every) and (step % self.checkpoint_every == 0
                                                or step == self.steps)

    def start(self) -> None:
        """Start the clock of this process's part of the run."""
        self._started = time.perf_counter()

    def elapsed(self) -> float:
        return self.elapsed_before + time.perf_counter() - self._started

    def record(self, step: int, metrics: dict,
               log_metrics: Callable[[], dict] | None = None) -> dict | None:
        """Add one step's metrics (0-d tensors are summed on their device and read back only
        at log steps); at a log step write the row (with ``log_metrics()``'s figures) and
        return it. After the first ``PACE_STEPS`` steps this process takes, a line with the
        pace, unless a row comes first."""
        for key, value in metrics.items():
            self.sums[key] = self.sums.get(key, 0.0) + value
        self.count += 1
        if step - self.start_step == PACE_STEPS and step % self.log_every and step < self.steps:
            took = time.perf_counter() - self._started
            left = (self.steps - step) * took / PACE_STEPS
            self.log(f"step {step}/{self.steps}: the first {PACE_STEPS} steps of this process "
                     f"took {took:.1f} s; at that pace the rest takes ~{left / 60:.0f} min")
        if not self.log_due(step):
            return None
        means = {key: float(total) / self.count for key, total in self.sums.items()}
        if log_metrics is not None:
            means.update(log_metrics())
        elapsed = self.elapsed()
        self.rows.append({"step": step, "time_s": round(elapsed, 3), **means})
        self.sums, self.count = {}, 0
        self.log(f"step {step}/{self.steps}  "
                 + "  ".join(f"{k}={v:.5g}" for k, v in means.items())
                 + f"  ({elapsed:.1f} s)")
        write_csv(self.csv_path, self.rows)
        self.write_text_log()
        return means

    def finish(self) -> None:
        # A run resumed from its final checkpoint takes no step, so its rows are written here.
        if self.rows:
            write_csv(self.csv_path, self.rows)

    def run_steps(self, update: Callable[[], dict], stage_state: Callable[[], dict],
                  log_metrics: Callable[[], dict] | None = None,
                  after_step: Callable[[int], None] | None = None) -> None:
        """From the first step not yet taken to ``steps``: ``update()`` returns the step's
        metrics; ``log_metrics()`` adds evaluated figures to each log row (a held-out loss);
        ``after_step(step)`` runs after the step's logging, before its checkpoint."""
        self.start()
        bar = tqdm(total=self.steps, initial=self.start_step, disable=not self.progress,
                   desc=self.desc, dynamic_ncols=True)
        for step in range(self.start_step + 1, self.steps + 1):
            means = self.record(step, update(), log_metrics)
            bar.update(1)
            if means is not None:
                bar.set_postfix(means)
            if after_step is not None:
                after_step(step)
            if self.checkpoint_due(step):
                self.save(step, stage_state())
        bar.close()
        self.finish()


def run_together(loops: list[TrainingLoop], update: Callable[[], list[dict]], stacked,
                 stage_state: Callable[[int], dict], rng: Callable[[int], dict], *,
                 progress: bool, desc: str,
                 log_metrics: Callable[[int], dict] | None = None,
                 weights_read: Callable[[int], bool] | None = None,
                 after_step: Callable[[int], None] | None = None) -> None:
    """``TrainingLoop.run_steps`` for K runs stepped as one (``ccac.algos.stacking``), on one
    schedule: ``update()`` returns each run's metrics, which run k's loop records (adding
    ``log_metrics(k)`` at a log step); ``after_step(step)`` runs after the records, and each
    loop saves its checkpoint with ``stage_state(k)`` and run k's generators ``rng(k)``. The
    stacked weights are written back into the K agents (``stacked.unstack()``) before anything
    reads them: a log step's ``log_metrics``, a checkpoint, or a step ``weights_read(step)``
    names (the caller's evaluations)."""
    first = loops[0]
    for loop in loops:
        loop.start()
    bar = tqdm(total=first.steps, initial=first.start_step, disable=not progress, desc=desc,
               dynamic_ncols=True)
    for step in range(first.start_step + 1, first.steps + 1):
        metrics = update()
        logging = log_metrics is not None and first.log_due(step)
        checkpointing = first.checkpoint_due(step)
        if logging or checkpointing or (weights_read is not None and weights_read(step)):
            stacked.unstack()
        for k, loop in enumerate(loops):
            loop.record(step, metrics[k], (lambda k=k: log_metrics(k)) if logging else None)
        bar.update(1)
        if after_step is not None:
            after_step(step)
        if checkpointing:
            for k, loop in enumerate(loops):
                loop.save(step, stage_state(k), rng=rng(k))
    bar.close()
    stacked.unstack()
    for loop in loops:
        loop.finish()
