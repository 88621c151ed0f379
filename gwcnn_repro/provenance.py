"""Provenance of generated reports: the command, the git commit and the machine."""

from __future__ import annotations

import os
import platform
import re
import shlex
import subprocess
import sys
from pathlib import Path

#: What a generated report's numbers depend on: a report rewritten over itself (a tracked
#: file under reports/) does not make its own commit "+dirty".
CODE_PATHS = ("gwcnn_repro", "conf", "hydra_plugins", "scripts", "pyproject.toml")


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


#: The repository root (paths in reports and run tags are written relative to it).
REPO_ROOT = Path(__file__).resolve().parents[1]


def portable_path(path: str | os.PathLike, data_dir: str | os.PathLike | None = None,
                  beside: bool = True) -> str:
    """A path as another machine can read it: ``$GWCNN_DATA/...`` under the data root
    (``data_dir`` if given, then the ``GWCNN_DATA`` variable), relative to the repository inside
    it (``reports/x.md``) and, with ``beside``, in a folder beside it (``../shared/data``, for a
    command retyped from the repository root), else unchanged.

    A key that tags runs (a sweep's group, an input set's source) takes ``beside=False``: with
    the checkout in a shared folder such as ``/tmp``, every temporary folder is "beside" it, and
    ``../pytest-of-root/...`` names nothing to a reader of the store."""
    p = Path(os.path.abspath(os.fspath(path)))
    for data in (data_dir, os.environ.get("GWCNN_DATA")):
        if not data:
            continue
        d = Path(os.path.abspath(data))
        if p == d or d in p.parents:
            rel = p.relative_to(d).as_posix()
            return "$GWCNN_DATA" + ("" if rel == "." else f"/{rel}")
    return _repo_relative(p, beside) or os.fspath(path)


def _repo_relative(p: Path, beside: bool = True) -> str | None:
    """``p`` relative to the repository, if it lies in it or (with ``beside``) in a sibling of
    it."""
    if p == REPO_ROOT or REPO_ROOT in p.parents:
        return p.relative_to(REPO_ROOT).as_posix() or "."
    if beside and REPO_ROOT.parent in p.parents:  # ../shared/data beside the checkout
        return os.path.relpath(p, REPO_ROOT)
    return None


#: An absolute SQLite store URI inside a text (a Hydra override may escape its colon).
_SQLITE_ABS = re.compile(r"(sqlite\\?:///)(/[^\s`'\"]+)")


def portable_uris(text: str) -> str:
    """``text`` with every absolute SQLite URI (``sqlite:////abs/mlflow.db``) made portable:
    ``sqlite:///<portable_path>``, e.g. ``sqlite:///../runs/x/mlflow.db`` beside the checkout
    (a relative SQLite path, read from the repository root)."""
    return _SQLITE_ABS.sub(lambda m: m.group(1) + portable_path(m.group(2)), text)


def portable_arg(arg: str) -> str:
    """A command-line argument with its absolute path (``key=/abs/path`` or ``/abs/path``, or
    an absolute SQLite URI) made portable."""
    if _SQLITE_ABS.search(arg):
        return portable_uris(arg)
    key, eq, value = arg.partition("=")
    if eq and value.startswith("/"):
        return f"{key}={portable_path(value)}"
    if arg.startswith("/"):
        return portable_path(arg)
    return arg


def command_line() -> str:
    """The command that is running, as it could be retyped from the repository root (with the
    data root it read, relative to the repository)."""
    prog = sys.argv[0]
    prog = f"python {_repo_relative(Path(prog).resolve()) or prog}" if prog.endswith(".py") \
        else Path(prog).name
    data = os.environ.get("GWCNN_DATA")
    env = ""
    if data:
        env = f"GWCNN_DATA={_repo_relative(Path(os.path.abspath(data))) or data} "
    return env + " ".join([prog, *(shlex.quote(portable_arg(a)) for a in sys.argv[1:])])


def provenance_block(device: str = "cpu") -> str:
    """Markdown lines to put beside any generated figure."""
    return (
        f"- command: `{command_line()}`\n"
        f"- git commit: `{git_commit()}`\n"
        f"- machine: {machine_summary(device)}\n"
    )
