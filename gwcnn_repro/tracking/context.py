"""The provenance tags of a run, as MLflow's ``start_run`` resolves them.

A new run gets MLflow's run-context tags (``mlflow.source.name``, ``mlflow.source.type``,
``mlflow.user``, ``mlflow.source.git.commit`` / ``.branch`` / ``.repoURL``): the tags of
``mlflow.tracking.context.registry.resolve_tags``, the call ``mlflow.start_run`` makes for a new
run. The claim protocol (:mod:`~gwcnn_repro.tracking.claim`) must create a child atomically under
the store lock and hand it to the process that won, so it creates the run with
``MlflowClient.create_run`` and these tags; the job then runs inside
``mlflow.start_run(run_id=...)`` (:func:`~gwcnn_repro.tracking.runs.tracked_run`), which brings
the system metrics.

Two tags are set where MLflow's defaults read the wrong thing: a Hydra joblib worker's
``sys.argv[0]`` is ``-c``, so the source is the ``gwcnn-run`` entry point, and the git tags come
from MLflow's git utilities on this package's repository rather than on ``sys.argv[0]``'s folder.
MLflow records no dirty tree; ``git_dirty=true`` says the tracked files differed from the commit.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Mapping
from pathlib import Path

from gwcnn_repro.provenance import REPO_ROOT, git_commit

#: Runs made before MLflow's tags were used carry the commit in this tag of ours.
LEGACY_COMMIT_TAG = "git_commit"
DIRTY_TAG = "git_dirty"


def source_name() -> str:
    """The entry point a run is made by: ``sys.argv[0]`` when it is a file (``gwcnn-run``,
    a script), else (a joblib worker's ``-c``) the ``gwcnn-run`` beside this Python."""
    argv0 = sys.argv[0] if sys.argv else ""
    if argv0 and Path(argv0).is_file():
        return str(Path(argv0).resolve())
    entry = Path(sys.executable).parent / "gwcnn-run"
    return str(entry) if entry.is_file() else "gwcnn-run"


@functools.cache
def _repo_tags() -> tuple[tuple[str, str], ...]:
    """The source and git tags of this process's runs, looked up once per process (a sweep's
    parents and a job's claim each make runs, under the store lock)."""
    from mlflow.utils.git_utils import get_git_branch, get_git_commit, get_git_repo_url
    from mlflow.utils.mlflow_tags import (
        MLFLOW_GIT_BRANCH,
        MLFLOW_GIT_COMMIT,
        MLFLOW_GIT_REPO_URL,
        MLFLOW_SOURCE_NAME,
    )

    own: dict[str, str] = {MLFLOW_SOURCE_NAME: source_name()}
    repo = str(REPO_ROOT)
    for key, get in ((MLFLOW_GIT_COMMIT, get_git_commit), (MLFLOW_GIT_BRANCH, get_git_branch),
                     (MLFLOW_GIT_REPO_URL, get_git_repo_url)):
        value = get(repo)
        if value:
            own[key] = value
    if git_commit(cwd=repo).endswith("+dirty"):
        own[DIRTY_TAG] = "true"
    return tuple(own.items())


def run_context_tags(tags: Mapping[str, str] | None = None) -> dict[str, str]:
    """``tags`` over MLflow's run-context tags for a new run (module doc)."""
    from mlflow.tracking.context.registry import resolve_tags

    return resolve_tags({**dict(_repo_tags()), **(tags or {})})


def run_commit(tags: Mapping[str, str]) -> str:
    """The commit a run was made at, ``+dirty`` when its tree differed: MLflow's
    ``mlflow.source.git.commit`` (older runs: our ``git_commit``), "?" when unknown."""
    from mlflow.utils.mlflow_tags import MLFLOW_GIT_COMMIT

    commit = tags.get(MLFLOW_GIT_COMMIT)
    if commit:
        return commit + ("+dirty" if tags.get(DIRTY_TAG) == "true" else "")
    return tags.get(LEGACY_COMMIT_TAG) or "?"
