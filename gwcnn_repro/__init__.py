"""gwcnn_repro: reproducibility harness for GWCNN (Ezuz et al., SGP 2017).

Subpackages, in pipeline order (paper Fig. 1):

- ``gwcnn_repro.geometry``: meshes -> sampled points, area measures mu, distances D, descriptors f.
- ``gwcnn_repro.data``: SHREC'11, ModelNet and synthetic datasets, and the prepared-shape cache.
- ``gwcnn_repro.gw``: the entropic Gromov-Wasserstein solver (Solomon et al. 2016, Alg. 1)
  with implicit gradients, grids and the ``MetricAlignment`` layer.
"""

__version__ = "0.1.0"
