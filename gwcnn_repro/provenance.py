"""Provenance of generated reports: the command, the git commit and the machine."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path


def git_commit(cwd: str | os.PathLike | None = None, paths: tuple[str, ...] = ()) -> str:
    """HEAD's hash, with "+dirty" when tracked files (under ``paths``, if given) differ from it;
    "unknown" outside git."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *paths],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def total_memory_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")


def machine_summary(device: str = "cpu") -> str:
    """One line: CPU model, cores, RAM, Python, torch, threads, and the GPU if used."""
    import torch

    parts = [
        f"{cpu_model()}",
        f"{os.cpu_count()} cores",
        f"{total_memory_gib():.0f} GiB RAM",
        f"Python {platform.python_version()}",
        f"torch {torch.__version__} ({torch.get_num_threads()} threads)",
    ]
    if device.startswith("cuda") and torch.cuda.is_available():
        parts.append(f"GPU {torch.cuda.get_device_name()}")
    return ", ".join(parts)


def command_line() -> str:
    """The command that is running, as it could be retyped (with the data root it read)."""
    prog = sys.argv[0]
    prog = f"python {prog}" if prog.endswith(".py") else Path(prog).name
    env = f"GWCNN_DATA={os.environ['GWCNN_DATA']} " if "GWCNN_DATA" in os.environ else ""
    return env + " ".join([prog, *map(shlex.quote, sys.argv[1:])])


def provenance_block(device: str = "cpu") -> str:
    """Markdown lines to put beside any generated figure."""
    return (
        f"- command: `{command_line()}`\n"
        f"- git commit: `{git_commit()}`\n"
        f"- machine: {machine_summary(device)}\n"
    )
