"""Command-line shells: ``gwcnn-run`` (a Hydra app over :func:`gwcnn_repro.cli.run.run`) and
``gwcnn-report`` (tables from the MLflow store).

Importing the package registers every conf group's schema (:mod:`gwcnn_repro.cli.schema`), so
any composition of ``conf/`` (the app, the tests, the resume sweeper) sees every key."""

from gwcnn_repro.cli.schema import register_schemas

register_schemas()
