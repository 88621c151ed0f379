"""A cell's trained GWCNN as one MLflow model: a pytorch-flavour LoggedModel linked to its run.

Shape legend: B batch, K channels, k grid side, M = k·k cells, C classes.

The model's input is the mapped image, not the mesh. The GW map needs the shape's (D, μ, f),
which a tensor signature cannot carry, so the pytorch flavour (and its pyfunc) maps images
(B,K,k,k) float32 to class logits (B,C) float32: ``mlflow.pyfunc.load_model(uri).predict(x)``.
The files beside the CNN hold the rest of the pipeline, and
:func:`gwcnn_repro.predict.load_model` reads them to go mesh → preprocessing → GW map at D0 →
image → CNN. The model is logged under the name ``gwcnn`` (so ``runs:/<run id>/gwcnn``; the
run's own ``model/`` folder holds the learned D0 that Figs. 7-8 read), at step = the classifier
epoch whose weights were kept:

    data/model.pth                 the CNN, pickled: ``serialization_format="pickle"``, since
                                   a pt2 export keeps only ``forward`` and Fig. 9 needs
                                   ``conv_activations``
    extra_files/D0.npy             (M,M) float32, the grid metric the CNN's images were mapped at
    extra_files/gwcnn_model.json   :class:`~gwcnn_repro.train.artifacts.ModelSpec`: classes,
                                   preprocessing, normaliser, channels, solver, grid
    input_example.json, signature  one test image; (-1,K,k,k) -> (-1,C)

About 4 MB at k = 32 (D0), 0.6 MB for the CNN; no dataset is copied. Loading it needs this
package installed (the pickle names ``gwcnn_repro.nets.GWCNNClassifier``).
"""

from __future__ import annotations

import copy
import logging
import tempfile
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: The LoggedModel's name (``runs:/<run id>/gwcnn``) and model type.
MODEL_NAME = "gwcnn"
MODEL_TYPE = "gwcnn-classifier"
D0_FILE = "D0.npy"
#: Run tags copied onto the LoggedModel (search and register by them).
MODEL_TAGS = ("cell", "tables", "seed", "profile", "config_hash", "settings_hash", "fold")


def model_signature(image_shape: tuple[int, int, int], n_classes: int):
    """Images (-1,K,k,k) float32 in, logits (-1,C) float32 out. The tensors stay unnamed: a
    named input reaches the pytorch flavour as a dict, which it refuses."""
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    f32 = np.dtype(np.float32)
    return ModelSignature(inputs=Schema([TensorSpec(f32, (-1, *image_shape))]),
                          outputs=Schema([TensorSpec(f32, (-1, n_classes))]))


def requirements() -> list[str]:
    """The model's pip requirements, given (MLflow would otherwise infer them by loading the
    model in a subprocess). This package itself comes from its repository."""
    import mlflow
    import scipy
    import torch

    return [f"torch=={torch.__version__.split('+')[0]}", f"numpy=={np.__version__}",
            f"scipy=={scipy.__version__}", f"mlflow=={mlflow.__version__}"]


def run_model(client, run_id: str, name: str = MODEL_NAME):
    """The READY LoggedModel ``name`` of a run (its newest), or None."""
    from mlflow.entities import LoggedModelStatus

    exp = client.get_run(run_id).info.experiment_id
    found = client.search_logged_models(
        [exp], filter_string=f"name = '{name}' AND source_run_id = '{run_id}'")
    ready = [m for m in found if m.status == LoggedModelStatus.READY]
    return max(ready, key=lambda m: m.creation_timestamp) if ready else None


def log_cell_model(client, run_id: str, res, spec_path: str | Path, inputs=()):
    """Log the CNN of a finished GWCNN cell (``res``: its CellResult) with its D0 and spec as
    one MLflow model of run ``run_id`` (once: a run that has one, e.g. a resumed run's earlier
    attempt, keeps it). Returns the LoggedModel.

    The CNN goes up as a CPU copy in eval mode; D0 is ``res.classification.maps.D0``, the
    metric of the images the CNN was evaluated on (after an end-to-end fine-tuning, the new D0).
    """
    import mlflow
    from mlflow.entities import LoggedModelStatus

    from gwcnn_repro.train.artifacts import MODEL_SPEC_FILE, ModelSpec

    existing = run_model(client, run_id)
    if existing is not None:
        log.info("run %s has its model already (%s)", run_id, existing.model_id)
        return existing
    spec = ModelSpec.from_json(Path(spec_path).read_text(), str(spec_path))
    clf, maps = res.classification.result, res.classification.maps
    cnn = copy.deepcopy(clf.model).cpu().eval()
    example = maps.images[res.data.mask("test")][:1].float().numpy()  # (1,K,k,k)
    run = client.get_run(run_id)
    tags = {k: run.data.tags[k] for k in MODEL_TAGS if k in run.data.tags}
    model = client.create_logged_model(
        run.info.experiment_id, name=MODEL_NAME, source_run_id=run_id, model_type=MODEL_TYPE,
        tags={**tags, "best_epoch": str(clf.best_epoch), "grid": spec.grid},
        params={k: v[:6000] for k, v in run.data.params.items()})  # as MLflow's own default
    with tempfile.TemporaryDirectory() as tmp:
        d0 = Path(tmp) / D0_FILE
        np.save(d0, maps.D0.detach().float().cpu().numpy(), allow_pickle=False)
        named_spec = Path(tmp) / MODEL_SPEC_FILE
        named_spec.write_text(spec.to_json())
        try:
            with _tracking_uri(client.tracking_uri):
                mlflow.pytorch.log_model(
                    cnn, name=MODEL_NAME, model_id=model.model_id, run_id=run_id,
                    step=int(clf.best_epoch), serialization_format="pickle",
                    signature=model_signature(spec.image_shape, len(spec.class_names)),
                    input_example=example, extra_files=[str(d0), str(named_spec)],
                    pip_requirements=requirements(),
                    metadata={"gwcnn": {"classes": list(spec.class_names),
                                        "channels": list(spec.channel_names),
                                        "grid": spec.grid, "grid_size": spec.grid_size,
                                        "input": "images (B,K,k,k) at D0; logits out"}})
        except BaseException:
            client.finalize_logged_model(model.model_id, LoggedModelStatus.FAILED)
            raise
    _link_metrics(client, run_id, model.model_id, LINKED_METRICS, inputs)
    return client.finalize_logged_model(model.model_id, LoggedModelStatus.READY)


#: The run's headline figures (step 0) shown on the model's page too; MLflow itself links the
#: metrics at the model's step (the kept epoch's curves).
LINKED_METRICS = ("test_accuracy", "test_map", "train_accuracy", "val_accuracy")


#: The split a linked metric measures (its prefix), for the dataset it is linked with.
_METRIC_SPLIT = {"test_": "test", "train_": "train", "val_": "val"}


def _link_metrics(client, run_id: str, model_id: str, keys, inputs=()) -> None:
    """The run's values of ``keys`` again, with the model's id: the store keeps one copy in
    the run's history (same key, step, time and value) and links it to the model. A metric of
    a split is also linked with that split's dataset among ``inputs``
    (:class:`~gwcnn_repro.tracking.inputs.InputSet`: ``test_accuracy`` with the test set), so
    the model's page lists the datasets it was measured on."""
    from mlflow.entities import Metric

    from gwcnn_repro.tracking.inputs import CONTEXTS

    by_context = {s.context: s for s in inputs}
    have = client.get_run(run_id).data.metrics
    rows = []
    for k in keys:
        if k not in have:
            continue
        split = next((v for p, v in _METRIC_SPLIT.items() if k.startswith(p)), None)
        ds = by_context.get(CONTEXTS.get(split))
        rows += [Metric(m.key, m.value, m.timestamp, m.step, model_id=model_id, run_id=run_id,
                        dataset_name=ds.name if ds else None,
                        dataset_digest=ds.digest if ds else None)
                 for m in client.get_metric_history(run_id, k)]
    if rows:
        client.log_batch(run_id, metrics=rows)


def _tracking_uri(uri: str):
    """MLflow's model logging reads the global tracking URI; ours is the client's."""
    from mlflow.tracking._tracking_service.utils import _use_tracking_uri

    return _use_tracking_uri(uri)
