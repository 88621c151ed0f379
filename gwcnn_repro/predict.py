"""A logged GWCNN on a new mesh: mesh → preprocessing → GW map at D0 → image → CNN → class.

Shape legend: K channels, k grid side, M = k·k cells, C classes.

    from gwcnn_repro.predict import load_model, predict_mesh
    model = load_model("runs:/<run id>/gwcnn", tracking_uri="sqlite:///mlflow.db")
    name, probabilities, image = predict_mesh(model, "T12.obj")

or ``python -m gwcnn_repro.predict --tracking-uri sqlite:///mlflow.db MODEL_URI MESH...``.

The image comes from the cell's own code, so it is the image the cell's pipeline gives that
shape: ``prepare_lazy_dataset`` with the cell's preprocessing settings (from the model's
:class:`~gwcnn_repro.train.artifacts.ModelSpec`), the training split's normaliser, the cell's
channels, then ``map_images``' cold solve at the model's D0 with the cell's solver settings
(Γ rounded to the store dtype, as the Γ cache keeps it). With ``cache_dir`` set to a cell's
``paths.cache_dir`` (e.g. ``.cache/gwcnn``), its shape and Γ caches are used, so a shape the
cell has prepared is read rather than recomputed; without it, a temporary folder.

The logged model itself (:mod:`gwcnn_repro.tracking.model`) maps images (B,K,k,k) to logits
(B,C), for ``mlflow.pyfunc`` users who bring their own images.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from gwcnn_repro.errors import MeshError, SettingError
from gwcnn_repro.nets.classifier import GWCNNClassifier
from gwcnn_repro.train.artifacts import MODEL_SPEC_FILE, ModelSpec


@dataclass(frozen=True)
class GWCNNPredictor:
    """A loaded GWCNN model.

    Attributes:
        cnn: the classifier, on the CPU, in eval mode.
        D0: (M,M) float32 the grid metric its images are mapped at.
        spec: the cell's preprocessing, normaliser, channels, solver and grid.
        uri: where it was loaded from.
    """

    cnn: GWCNNClassifier
    D0: Tensor
    spec: ModelSpec
    uri: str

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.spec.class_names

    @torch.no_grad()
    def probabilities(self, images: Tensor) -> Tensor:
        """(B,C) class probabilities (softmax of the logits) of images (B,K,k,k)."""
        if tuple(images.shape[1:]) != self.spec.image_shape:
            raise SettingError(f"images must be (B,{','.join(map(str, self.spec.image_shape))})"
                               f" for {self.uri}, got {tuple(images.shape)}")
        return torch.softmax(self.cnn(images.float()), dim=1)


class MeshPrediction(NamedTuple):
    """The class of one mesh, its probabilities (C,) by ``class_names``, its image (K,k,k)."""

    class_name: str
    probabilities: np.ndarray
    image: Tensor


def load_model(model_uri: str, tracking_uri: str | None = None) -> GWCNNPredictor:
    """Load a logged GWCNN: ``runs:/<run id>/gwcnn``, ``models:/<name>/<version>``,
    ``models:/<model id>`` or a local model folder.

    Args:
        tracking_uri: the store (default: MLflow's, e.g. ``$MLFLOW_TRACKING_URI``); the model
            registry is taken to be the same store.

    Raises:
        SettingError: the URI names no model, or a model that is not a GWCNN's.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    from gwcnn_repro.tracking.model import D0_FILE

    uri = str(model_uri)
    with tempfile.TemporaryDirectory(prefix="gwcnn-model-") as tmp, _store(tracking_uri):
        try:
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=tmp))
            cnn = mlflow.pytorch.load_model(str(local), map_location="cpu")
        except (MlflowException, OSError) as e:
            raise SettingError(f"model {uri!r}: cannot load it ({e})") from None
        extra = local / "extra_files"
        if not isinstance(cnn, GWCNNClassifier) or not (extra / MODEL_SPEC_FILE).is_file():
            raise SettingError(f"model {uri!r} is not a GWCNN model (no extra_files/"
                               f"{MODEL_SPEC_FILE} beside a GWCNNClassifier)")
        spec = ModelSpec.from_json((extra / MODEL_SPEC_FILE).read_text(), uri)
        D0 = torch.from_numpy(np.load(extra / D0_FILE, allow_pickle=False)).float()
    return GWCNNPredictor(cnn=cnn.eval(), D0=D0, spec=spec, uri=uri)


def predict_mesh(model: GWCNNPredictor, path: str | Path,
                 cache_dir: str | Path | None = None) -> MeshPrediction:
    """The class of one mesh (OBJ/OFF/PLY, or an ``.npy`` point cloud for a model of rigid
    features), its probabilities and its image, in one call.

    Raises:
        MeshError: a missing, unreadable or invalid file (the message starts with the path).
    """
    image = mesh_image(model, path, cache_dir)
    p = model.probabilities(image[None])[0].double().numpy()  # (C,)
    return MeshPrediction(model.class_names[int(p.argmax())], p, image)


def mesh_image(model: GWCNNPredictor, path: str | Path,
               cache_dir: str | Path | None = None) -> Tensor:
    """(K,k,k) the cold image of one shape at the model's D0, as the cell made its images."""
    from gwcnn_repro.train.mapping import map_images

    path = _checked(path)
    threads = torch.get_num_threads()  # an in-process preprocessing sets one thread
    try:
        with _cache_root(cache_dir) as root:
            ds = _prepared(model.spec, path, root)
            images, _ = map_images(ds, model.D0, model.spec.settings(),
                                   cache_dir=root / "gamma", progress=False)
    finally:
        torch.set_num_threads(threads)
    return images[0]


def _prepared(spec: ModelSpec, path: Path, root: Path):
    """One shape as the cell's stage 1 prepares it: features, normaliser, factors, channels."""
    from gwcnn_repro.data import prepare_lazy_dataset
    from gwcnn_repro.data.records import ShapeRecord
    from gwcnn_repro.geometry import FeatureNormalizer
    from gwcnn_repro.train.experiment import ChannelSubset

    rec = ShapeRecord(path=str(path), label=0, class_name="?", shape_id=path.stem, split="test")
    ds, _ = prepare_lazy_dataset(
        [rec], n_points=spec.n_points, distance=spec.distance, features=spec.features,
        seed=spec.prepare_seed, n_jobs=1, cache_dir=root / "shapes", progress=False,
        strict=True)  # raises the file's MeshError instead of skipping it
    ds = ds.with_normalizer(FeatureNormalizer.from_dict(spec.normalizer))
    settings = spec.settings()
    if settings.d_rank is not None:
        ds = ds.with_factors(settings.d_rank, settings.d_rank_tol)
    return ChannelSubset(ds, spec.channels)


def _checked(path: str | Path) -> Path:
    from gwcnn_repro.geometry.mesh_io import SHAPE_EXTENSIONS

    p = Path(path)
    if not p.is_file():
        raise MeshError(p, "no such file" if not p.exists() else "not a file")
    if p.suffix.lower() not in SHAPE_EXTENSIONS:
        raise MeshError(p, f"unknown shape extension {p.suffix!r} (expected one of "
                           f"{', '.join(SHAPE_EXTENSIONS)})")
    return p.absolute()


@contextlib.contextmanager
def _cache_root(cache_dir: str | Path | None) -> Iterator[Path]:
    if cache_dir is not None:
        yield Path(cache_dir)
        return
    with tempfile.TemporaryDirectory(prefix="gwcnn-predict-") as tmp:
        yield Path(tmp)


@contextlib.contextmanager
def _store(tracking_uri: str | None) -> Iterator[None]:
    if tracking_uri is None:
        yield
        return
    from gwcnn_repro.tracking.model import _tracking_uri

    with _tracking_uri(tracking_uri):
        yield


def main(argv: list[str] | None = None) -> int:
    """``python -m gwcnn_repro.predict [--tracking-uri URI] MODEL_URI MESH...``: one line per
    mesh: the file, the class and its probability."""
    import os

    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    p = argparse.ArgumentParser(prog="python -m gwcnn_repro.predict",
                                description=main.__doc__.split(":")[0])
    p.add_argument("--tracking-uri", default=None, help="the MLflow store (default: MLflow's)")
    p.add_argument("--cache-dir", default=None,
                   help="a cell's paths.cache_dir, to reuse its shape and Γ caches")
    p.add_argument("model_uri", help="runs:/<run id>/gwcnn, models:/<name>/<version>, ...")
    p.add_argument("meshes", nargs="+", help="OBJ/OFF/PLY files")
    args = p.parse_args(argv)
    try:
        model = load_model(args.model_uri, args.tracking_uri)
        for mesh in args.meshes:
            name, probs, _ = predict_mesh(model, mesh, args.cache_dir)
            print(f"{mesh}\t{name}\t{probs.max():.3f}")
    except (MeshError, SettingError) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
