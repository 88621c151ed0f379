"""Error types. Every bad input raises a subclass of ``ValueError`` that names its source."""

from __future__ import annotations


class GWCNNError(ValueError):
    """Base class of the project's input errors."""


class MeshError(GWCNNError):
    """A mesh file (or in-memory mesh) is unreadable or invalid.

    The message always starts with the file it concerns, e.g. ``"T12.obj: face index 300 out of
    range for 251 vertices"``.
    """

    def __init__(self, source: object, problem: str):
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


class DatasetError(GWCNNError):
    """A dataset folder or label file is missing or malformed."""


class GWInputError(GWCNNError):
    """Inputs to the Gromov-Wasserstein solver or layer have wrong shapes, dtypes or values."""


class SettingError(GWCNNError):
    """A setting (a keyword argument or config value) is unknown or out of range.

    The message names the setting and its allowed values, e.g. ``"clip must be one of
    ('quantile', 'rank', 'none'), got 'bogus'"``.
    """


class ArtifactError(GWCNNError):
    """A run's file (e.g. its ``predictions.csv``) is missing or malformed."""
