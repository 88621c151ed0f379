"""Hydra plugin package (Hydra finds plugins only under the ``hydra_plugins`` namespace)."""
