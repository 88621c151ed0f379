"""Isotropic remeshing of the synthetic templates, run as a script in a fresh interpreter.

Usage: ``python _remesh_worker.py IN.npz OUT.npz`` (run by ``synthetic._remesh_all``).

IN holds ``n_vertices`` and, per template ``k``, ``v{k}`` (V, 3) and ``f{k}`` (F, 3); OUT holds
the remeshed ``v{k}``, ``f{k}``. It imports only numpy and pymeshlab, on purpose: in about one
pytest process in five (with other OpenMP runtimes loaded) pymeshlab returned a different mesh
for the same input, while fresh single-threaded interpreters always agreed.
"""

from __future__ import annotations

import sys

import numpy as np


def remesh(verts: np.ndarray, faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing to about ``n_vertices`` vertices."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(verts, faces))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_null_faces()
    area = ms.get_geometric_measures()["surface_area"]
    # An equilateral mesh with edge e has about 2 triangles of area sqrt(3)/4 e^2 per vertex.
    target = np.sqrt(2.0 * area / (np.sqrt(3.0) * n_vertices))
    ms.meshing_isotropic_explicit_remeshing(
        iterations=6, targetlen=pymeshlab.PureValue(target), featuredeg=180.0
    )
    m = ms.current_mesh()
    return m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)


def main(src: str, dst: str) -> None:
    with np.load(src, allow_pickle=False) as z:
        n_vertices = int(z["n_vertices"])
        keys = sorted(int(k[1:]) for k in z.files if k.startswith("v"))
        out = {}
        for k in keys:
            out[f"v{k}"], out[f"f{k}"] = remesh(z[f"v{k}"], z[f"f{k}"], n_vertices)
    np.savez(dst, **out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
