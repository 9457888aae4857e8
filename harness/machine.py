"""What a run's numbers depend on besides its settings and its seed: the versions, the CPU and
its kernels, and the portable kernels that give the same run on any x86-64 CPU
(docs/reproducibility.md).

Imports nothing of the harness; of the project, man.
"""

from __future__ import annotations

import json
import os
import platform
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import man


def versions() -> dict:
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gym.__version__, "man": man.__version__}


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine(device: str) -> dict:
    """What a run's numbers depend on besides its settings, its seed and ``versions()``: the CPU,
    the vector kernels torch picks on it, the BLAS, the variables that change either, and the
    device (docs/reproducibility.md). A seed repeats a run bit for bit where all of it is the same."""
    config = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=(\w+)", config)
    mkl = re.search(r"Math Kernel Library Version ([\w.]+)", config)
    return {"cpu": cpu_name(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "blas": (blas.group(1) if blas else "?")
            + (f" {mkl.group(1)}" if mkl and blas and blas.group(1) == "mkl" else ""),
            **{name: os.environ[name] for name in KERNEL_VARIABLES if name in os.environ}, "device": device}

# the variables that choose torch's vector kernels and MKL's code path (docs/reproducibility.md)
KERNEL_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR")


def other_machine(record: dict, device: str) -> str | None:
    """How the machine that trained the run of ``record`` differs from this one, or None: the
    same weights can then give other results in the last digits."""
    here = {**versions(), **machine(device)}
    there = {**record.get("versions", {}), **record.get("machine", {})}
    if "machine" not in record:
        return None  # a run from before man recorded it
    changed = [f"{name} {there.get(name, 'unset')}, here {here.get(name, 'unset')}"
               for name in sorted(set(here) | set(there))
               if name not in ("python", "man", "device") and here.get(name) != there.get(name)]
    return "; ".join(changed) or None

# the CPU kernels that every x86-64 CPU has: torch without its vector kernels, and MKL's path of
# conditional numerical reproducibility that takes the same instructions on every CPU
PORTABLE_KERNELS = {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"}


def on_portable_kernels() -> bool:
    """Whether this process started with PORTABLE_KERNELS: torch and MKL read them once, at their start."""
    return all(os.environ.get(name) == value for name, value in PORTABLE_KERNELS.items())


def asks_for_portable_kernels(argv: list[str]) -> bool:
    """Whether the command ``argv`` is a 'man train' that runs on PORTABLE_KERNELS: given
    --portable-kernels, or resuming a run that had them (its config.json says so)."""
    if not argv or argv[0] != "train":
        return False
    if "--portable-kernels" in argv:
        return True
    resume = next((argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg == "--resume"), None)
    resume = resume or next((arg.split("=", 1)[1] for arg in argv if arg.startswith("--resume=")), None)
    try:
        return bool(resume) and json.loads((Path(resume) / "config.json").read_text()).get("portable_kernels", False)
    except (OSError, ValueError, AttributeError):
        return False  # 'man train --resume' says what is wrong with the folder
