"""Per-channel standardisation of descriptors, fitted on the training split (paper §3.2).

Shape legend: N points of one shape, K descriptor channels.

"The descriptors are normalized to have zero mean and unit variance on the training set": the
statistics pool every point of every training shape. A constant channel (std 0) is only centred:
it is divided by 1 rather than 0, so it maps to all zeros instead of NaN.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Channels whose std is below this (relative to 1 + |mean|) count as constant: rounding noise on a
# constant float64 channel is ~1e-16 relative, and real descriptors vary far more than 1e-12.
CONSTANT_STD_RTOL = 1e-12


class FeatureNormalizer:
    """Zero-mean, unit-variance transform of (N, K) descriptors, per channel.

    Usage: ``norm = FeatureNormalizer().fit(train_features)``, then ``norm.transform(f)`` for any
    shape; ``to_dict`` / ``from_dict`` save and restore it (plain JSON-able lists).

    Attributes:
        mean: (K,) channel means, or None before ``fit``.
        scale: (K,) divisors: the channel std, or 1 for constant channels.
        feature_names: optional K channel names, checked by ``from_dict`` users.
    """

    def __init__(self, feature_names: Sequence[str] | None = None):
        self.mean: np.ndarray | None = None
        self.scale: np.ndarray | None = None
        self.feature_names = tuple(feature_names) if feature_names is not None else None

    @property
    def is_fitted(self) -> bool:
        return self.mean is not None

    def fit(self, features: Sequence[np.ndarray]) -> FeatureNormalizer:
        """Fit on the training split only.

        Args:
            features: one (N_i, K) array per training shape (N_i may differ).

        Returns:
            self.

        Raises:
            ValueError: empty list, inconsistent K, or non-finite values.
        """
        if isinstance(features, np.ndarray):
            features = [features]
        arrays = [np.asarray(f, dtype=np.float64) for f in features]
        if not arrays:
            raise ValueError("FeatureNormalizer.fit needs at least one feature array")
        k = self._check_arrays(arrays)
        if self.feature_names is not None and len(self.feature_names) != k:
            raise ValueError(f"{len(self.feature_names)} feature names for {k} channels")
        x = np.concatenate(arrays, axis=0)  # (sum N_i, K)
        if x.shape[0] == 0:
            raise ValueError("FeatureNormalizer.fit got no points")
        self.mean = x.mean(axis=0)
        std = x.std(axis=0)
        constant = std <= CONSTANT_STD_RTOL * (1.0 + np.abs(self.mean))
        self.scale = np.where(constant, 1.0, std)
        return self

    def transform(self, features: np.ndarray) -> np.ndarray:
        """Standardise one shape's (N, K) descriptors; returns a new (N, K) float64 array."""
        if not self.is_fitted:
            raise ValueError("FeatureNormalizer.transform called before fit")
        f = np.asarray(features, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != self.mean.shape[0]:
            raise ValueError(f"expected (N, {self.mean.shape[0]}) features, got {f.shape}")
        return (f - self.mean) / self.scale

    def inverse_transform(self, features: np.ndarray) -> np.ndarray:
        """Undo :meth:`transform`: (N, K) -> (N, K)."""
        if not self.is_fitted:
            raise ValueError("FeatureNormalizer.inverse_transform called before fit")
        return np.asarray(features, dtype=np.float64) * self.scale + self.mean

    def to_dict(self) -> dict:
        """JSON-able state: ``{"mean": [...], "scale": [...], "feature_names": [...] | None}``."""
        if not self.is_fitted:
            raise ValueError("FeatureNormalizer.to_dict called before fit")
        return {
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "feature_names": list(self.feature_names) if self.feature_names is not None else None,
        }

    @classmethod
    def from_dict(cls, state: dict) -> FeatureNormalizer:
        """Rebuild a fitted normaliser from :meth:`to_dict` output."""
        try:
            mean = np.asarray(state["mean"], dtype=np.float64)
            scale = np.asarray(state["scale"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad FeatureNormalizer state: {exc}") from None
        if mean.ndim != 1 or mean.shape != scale.shape or not (scale > 0).all():
            raise ValueError("bad FeatureNormalizer state: mean/scale shapes or non-positive scale")
        norm = cls(state.get("feature_names"))
        norm.mean, norm.scale = mean, scale
        return norm

    @staticmethod
    def _check_arrays(arrays: list[np.ndarray]) -> int:
        ks = {a.shape[1] if a.ndim == 2 else None for a in arrays}
        if None in ks or len(ks) != 1:
            raise ValueError(
                f"feature arrays must all be (N_i, K) with one K, got "
                f"{sorted({a.shape for a in arrays})}"
            )
        for a in arrays:
            if not np.isfinite(a).all():
                raise ValueError("feature arrays contain NaN or inf")
        return ks.pop()
