"""FeatureNormalizer: train-split statistics, constant channels, save/restore, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gwcnn_repro.geometry import FeatureNormalizer

# Mean and std of standardised float64 data are exact up to rounding.
STAT_ATOL = 1e-12


@pytest.fixture
def train():
    rng = np.random.default_rng(0)
    return [
        rng.normal(loc=[5.0, -3.0, 0.0], scale=[2.0, 0.1, 7.0], size=(n, 3)) for n in (50, 80, 20)
    ]


def test_fit_pools_all_training_points(train):
    norm = FeatureNormalizer().fit(train)
    z = np.concatenate([norm.transform(f) for f in train])
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=STAT_ATOL)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=STAT_ATOL)


def test_test_split_uses_training_statistics(train):
    norm = FeatureNormalizer().fit(train)
    shifted = train[0] + 10.0
    np.testing.assert_allclose(
        norm.transform(shifted), norm.transform(train[0]) + 10.0 / norm.scale
    )
    np.testing.assert_allclose(norm.inverse_transform(norm.transform(shifted)), shifted)


def test_constant_channel_is_centred_not_divided_by_zero():
    f = np.column_stack([np.arange(10.0), np.full(10, 4.2)])
    norm = FeatureNormalizer().fit([f])
    assert norm.scale[1] == 1.0
    z = norm.transform(f)
    assert np.isfinite(z).all()
    np.testing.assert_allclose(z[:, 1], 0.0, atol=STAT_ATOL)


def test_to_dict_from_dict_round_trip(train):
    norm = FeatureNormalizer(feature_names=("gc", "cf", "wks")).fit(train)
    state = json.loads(json.dumps(norm.to_dict()))
    back = FeatureNormalizer.from_dict(state)
    assert back.feature_names == ("gc", "cf", "wks")
    np.testing.assert_array_equal(back.transform(train[1]), norm.transform(train[1]))


def test_errors(train):
    with pytest.raises(ValueError, match="before fit"):
        FeatureNormalizer().transform(train[0])
    with pytest.raises(ValueError, match="before fit"):
        FeatureNormalizer().to_dict()
    with pytest.raises(ValueError, match="at least one"):
        FeatureNormalizer().fit([])
    with pytest.raises(ValueError, match="one K"):
        FeatureNormalizer().fit([train[0], train[1][:, :2]])
    with pytest.raises(ValueError, match="NaN"):
        FeatureNormalizer().fit([np.array([[1.0, np.nan]])])
    with pytest.raises(ValueError, match="feature names"):
        FeatureNormalizer(feature_names=("a",)).fit(train)
    norm = FeatureNormalizer().fit(train)
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        norm.transform(train[0][:, :2])
    with pytest.raises(ValueError, match="bad FeatureNormalizer state"):
        FeatureNormalizer.from_dict({"mean": [0.0], "scale": [0.0]})
    with pytest.raises(ValueError, match="bad FeatureNormalizer state"):
        FeatureNormalizer.from_dict({"mean": [0.0]})
