"""Mesh loading: formats, quirks, repairs with warnings, one test per failure mode, real data."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
import trimesh

from gwcnn_repro.errors import MeshError
from gwcnn_repro.geometry import Mesh, clean_mesh, load_mesh

# Parsing ASCII floats round-trips exactly for the short decimals written here.
COORD_ATOL = 1e-12
# A header claiming 10^12 vertices must be refused without reading or allocating: well under 1 s.
FAST_FAIL_SECONDS = 1.0

TRI_OFF = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
TRI_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
)
# A unit cube with quad faces and ModelNet's glued header ("OFF8 6 0").
CUBE_OFF_QUIRK = (
    "OFF8 6 0\n"
    "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n1 0 1\n1 1 1\n0 1 1\n"
    "4 0 3 2 1\n4 4 5 6 7\n4 0 1 5 4\n4 1 2 6 5\n4 2 3 7 6\n4 3 0 4 7\n"
)


def _write(tmp_path, name: str, content: str | bytes):
    path = tmp_path / name
    if isinstance(content, str):
        path.write_text(content)
    else:
        path.write_bytes(content)
    return path


def _expect_mesh_error(path, match: str | None = None) -> MeshError:
    with pytest.raises(MeshError, match=match) as info:
        load_mesh(path)
    assert str(path) in str(info.value), "the message must name the file"
    assert isinstance(info.value, ValueError)
    return info.value


def _total_area(mesh: Mesh) -> float:
    return float(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).area)


# ----------------------------------------------------------------------------- good files


@pytest.mark.parametrize(
    ("name", "text"), [("t.off", TRI_OFF), ("t.obj", TRI_OBJ), ("t.ply", TRI_PLY)]
)
def test_single_triangle_each_format(tmp_path, name, text):
    mesh = load_mesh(_write(tmp_path, name, text))
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape == (3, 3)
    assert mesh.faces.dtype == np.int64 and mesh.faces.tolist() == [[0, 1, 2]]
    assert mesh.source.endswith(name)


def test_extension_is_case_insensitive(tmp_path):
    assert load_mesh(_write(tmp_path, "T.OFF", TRI_OFF)).faces.shape == (1, 3)


def test_off_header_quirk_and_quads_triangulated(tmp_path):
    mesh = load_mesh(_write(tmp_path, "cube.off", CUBE_OFF_QUIRK))
    assert mesh.vertices.shape == (8, 3)
    assert mesh.faces.shape == (12, 3)  # 6 quads -> 2 triangles each
    assert _total_area(mesh) == pytest.approx(6.0, abs=COORD_ATOL)


def test_off_counts_on_their_own_line_comments_and_crlf(tmp_path):
    text = "OFF\r\n# a comment\r\n3 1 0\r\n0 0 0\r\n1 0 0  # trailing\r\n0 1 0\r\n3 0 1 2\r\n"
    assert load_mesh(_write(tmp_path, "crlf.off", text)).faces.shape == (1, 3)


def test_off_pentagon_is_fan_triangulated(tmp_path):
    ang = np.linspace(0, 2 * np.pi, 5, endpoint=False)
    verts = "\n".join(f"{np.cos(a):.6f} {np.sin(a):.6f} 0" for a in ang)
    mesh = load_mesh(_write(tmp_path, "penta.off", f"OFF\n5 1 0\n{verts}\n5 0 1 2 3 4\n"))
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4]]


def test_obj_quads_slashes_and_negative_indices(tmp_path):
    text = (
        "# square\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n"
        "f 1/1/1 2/1/1 3/1/1 4/1/1\nf -4 -2 -1\n"
    )
    mesh = load_mesh(_write(tmp_path, "sq.obj", text))
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply_round_trip(tmp_path, encoding):
    tm = trimesh.creation.icosphere(subdivisions=2)
    path = _write(
        tmp_path, f"sphere_{encoding}.ply", trimesh.exchange.ply.export_ply(tm, encoding=encoding)
    )
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.vertices, tm.vertices, atol=1e-6)  # PLY floats may be float32
    np.testing.assert_array_equal(mesh.faces, tm.faces)


def test_ply_point_cloud_needs_opt_in(tmp_path):
    text = (
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    path = _write(tmp_path, "cloud.ply", text)
    _expect_mesh_error(path, "no faces")
    cloud = load_mesh(path, allow_point_cloud=True)
    assert cloud.is_point_cloud and cloud.vertices.shape == (3, 3)


def test_degenerate_face_dropped_and_duplicates_merged_with_warnings(tmp_path, caplog):
    # Vertex 3 duplicates vertex 0; face 2 has zero area (collinear); face 3 repeats an index.
    text = (
        "OFF\n6 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 0\n2 0 0\n1 1 1\n3 0 1 2\n3 3 2 5\n3 0 1 4\n3 1 1 2\n"
    )
    with caplog.at_level(logging.WARNING, logger="gwcnn_repro.geometry"):
        mesh = load_mesh(_write(tmp_path, "dirty.off", text))
    messages = " | ".join(r.getMessage() for r in caplog.records)
    assert "merged 1 duplicate vertices" in messages
    assert "dropped 2 degenerate faces" in messages
    assert "dropped 1 vertices used by no face" in messages  # vertex 4 was only in the sliver
    assert all("dirty.off" in r.getMessage() for r in caplog.records)
    assert mesh.faces.shape == (2, 3)
    assert mesh.vertices.shape == (4, 3)
    # The merged duplicate: both faces now share the vertex at the origin.
    origin = int(np.flatnonzero((mesh.vertices == 0).all(axis=1))[0])
    assert all(origin in f for f in mesh.faces.tolist())


def test_off_face_with_two_corners_dropped_with_warning(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="gwcnn_repro.geometry"):
        text = "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n2 0 1\n"
        mesh = load_mesh(_write(tmp_path, "edge.off", text))
    assert mesh.faces.shape == (1, 3)
    assert "dropped 1 faces with fewer than 3 corners" in caplog.text


def test_clean_input_logs_nothing(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="gwcnn_repro.geometry"):
        load_mesh(_write(tmp_path, "t.off", CUBE_OFF_QUIRK))
    assert caplog.records == []


def test_non_manifold_and_multi_component_are_valid(tmp_path):
    # Three triangles on one edge (non-manifold) plus a separate triangle.
    text = (
        "OFF\n8 4 0\n0 0 0\n1 0 0\n0 1 0\n0 -1 0\n0 0 1\n5 5 5\n6 5 5\n5 6 5\n"
        "3 0 1 2\n3 0 1 3\n3 0 1 4\n3 5 6 7\n"
    )
    mesh = load_mesh(_write(tmp_path, "nm.off", text))
    assert mesh.faces.shape == (4, 3)


# ----------------------------------------------------------------------------- failure modes


def test_unknown_extension(tmp_path):
    _expect_mesh_error(_write(tmp_path, "mesh.stl", TRI_OFF), "unknown mesh extension")


@pytest.mark.parametrize("name", ["e.off", "e.obj", "e.ply"])
def test_empty_file(tmp_path, name):
    _expect_mesh_error(_write(tmp_path, name, ""), "empty file")


def test_whitespace_only_file(tmp_path):
    _expect_mesh_error(_write(tmp_path, "blank.off", "  \n\n\t\n"), "empty file")


def test_missing_file(tmp_path):
    _expect_mesh_error(tmp_path / "nope.obj", "cannot read")


def test_unreadable_directory(tmp_path):
    path = tmp_path / "folder.off"
    path.mkdir()
    _expect_mesh_error(path, "cannot read")


@pytest.mark.parametrize("name", ["g.off", "g.obj", "g.ply"])
def test_binary_garbage(tmp_path, name):
    garbage = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    _expect_mesh_error(_write(tmp_path, name, garbage))


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("g.off", "hello world\n1 2 3\n", "not an OFF file"),
        ("g.obj", "hello world\nthis is not a mesh\n", "no vertices"),
        ("g.ply", "plywood\nnot a header\n", "end_header"),
    ],
)
def test_text_garbage(tmp_path, name, text, match):
    _expect_mesh_error(_write(tmp_path, name, text), match)


def test_truncated_off(tmp_path):
    _expect_mesh_error(_write(tmp_path, "t.off", TRI_OFF.rsplit("\n", 3)[0]), "truncated")


def test_truncated_off_vertex_line(tmp_path):
    _expect_mesh_error(
        _write(tmp_path, "t.off", "OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n"), "truncated"
    )


def test_truncated_off_face_line(tmp_path):
    _expect_mesh_error(
        _write(tmp_path, "t.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1\n"), "truncated"
    )


def test_truncated_obj_vertex(tmp_path):
    _expect_mesh_error(_write(tmp_path, "t.obj", "v 0 0 0\nv 1 0 0\nv 0 1\n"), "truncated")


def test_truncated_binary_ply(tmp_path):
    data = trimesh.exchange.ply.export_ply(trimesh.creation.icosphere(2), encoding="binary")
    _expect_mesh_error(_write(tmp_path, "t.ply", data[: len(data) - 500]), "truncated")


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("n.off", "OFF\n3 1 0\n0 0 0\n1 abc 0\n0 1 0\n3 0 1 2\n"),
        ("n.obj", "v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n"),
        ("n.ply", TRI_PLY.replace("1 0 0\n", "1 zz 0\n")),
    ],
)
def test_non_numeric_coordinate(tmp_path, name, text):
    _expect_mesh_error(_write(tmp_path, name, text))


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("n.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 one 2\n"),
        ("n.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2.5 3\n"),
        ("n.off", "OFF\nthree 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
    ],
)
def test_non_numeric_index_or_count(tmp_path, name, text):
    _expect_mesh_error(_write(tmp_path, name, text), "non-integer")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_coordinate(tmp_path, bad):
    _expect_mesh_error(
        _write(tmp_path, "nf.off", TRI_OFF.replace("1 0 0", f"1 {bad} 0")), "non-finite"
    )
    _expect_mesh_error(
        _write(tmp_path, "nf.obj", TRI_OBJ.replace("v 1 0 0", f"v 1 0 {bad}")), "non-finite"
    )


@pytest.mark.parametrize(
    ("name", "text", "index"),
    [
        ("r.off", TRI_OFF.replace("3 0 1 2", "3 0 1 3"), "3"),
        ("r.off", TRI_OFF.replace("3 0 1 2", "3 0 -1 2"), "-1"),
        ("r.obj", TRI_OBJ.replace("f 1 2 3", "f 1 2 9"), "8"),
        ("r.ply", TRI_PLY.replace("3 0 1 2", "3 0 1 7"), "7"),
    ],
)
def test_face_index_out_of_range(tmp_path, name, text, index):
    _expect_mesh_error(_write(tmp_path, name, text), f"face index {index} out of range")


def test_obj_face_index_zero(tmp_path):
    _expect_mesh_error(_write(tmp_path, "z.obj", TRI_OBJ.replace("f 1 2 3", "f 0 1 2")), "index 0")


@pytest.mark.parametrize(
    ("name", "text"),
    [("nf.off", "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n"), ("nf.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")],
)
def test_no_faces(tmp_path, name, text):
    _expect_mesh_error(_write(tmp_path, name, text), "no faces")


def test_no_vertices(tmp_path):
    _expect_mesh_error(_write(tmp_path, "nv.off", "OFF\n0 0 0\n"), "no vertices")


def test_zero_total_area(tmp_path):
    text = "OFF\n4 2 0\n0 0 0\n1 1 1\n2 2 2\n3 3 3\n3 0 1 2\n3 1 2 3\n"  # collinear corners
    _expect_mesh_error(_write(tmp_path, "flat.off", text), "zero total area")


def test_off_header_claims_more_than_file_holds_fails_fast(tmp_path):
    path = _write(tmp_path, "huge.off", "OFF\n1000000000000 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    start = time.perf_counter()
    _expect_mesh_error(path, "header claims 1000000000000 vertices")
    assert time.perf_counter() - start < FAST_FAIL_SECONDS


def test_off_quirk_header_claims_more_than_file_holds(tmp_path):
    _expect_mesh_error(_write(tmp_path, "huge.off", "OFF99999999 5 0\n0 0 0\n"), "truncated")


def test_ply_header_claims_more_than_file_holds_fails_fast(tmp_path):
    text = TRI_PLY.replace("element vertex 3", "element vertex 1000000000000")
    path = _write(tmp_path, "huge.ply", text)
    start = time.perf_counter()
    _expect_mesh_error(path, "header claims")
    assert time.perf_counter() - start < FAST_FAIL_SECONDS
    binary = trimesh.exchange.ply.export_ply(trimesh.creation.box(), encoding="binary")
    binary = binary.replace(b"element vertex 8", b"element vertex 1000000000000")
    _expect_mesh_error(_write(tmp_path, "huge_bin.ply", binary), "header claims")


def test_clean_mesh_rejects_bad_arrays():
    with pytest.raises(MeshError, match="arr: vertices must have shape"):
        clean_mesh(np.zeros((3, 2)), np.zeros((0, 3), dtype=int), "arr")
    with pytest.raises(MeshError, match="arr: non-integer face index"):
        clean_mesh(np.eye(3), np.array([[0, 1, 1.5]]), "arr")


# ----------------------------------------------------------------------------- real data


def test_all_shrec_meshes_load(shrec_dir, caplog):
    paths = sorted(shrec_dir.glob("*/*/*.obj"))
    assert len(paths) == 600
    with caplog.at_level(logging.WARNING, logger="gwcnn_repro.geometry"):
        sizes = [load_mesh(p).faces.shape[0] for p in paths]
    assert set(sizes) == {500}  # docs/facts.md#data: 500 triangles, watertight, nothing to repair
    assert caplog.records == []


def test_all_modelnet_samples_load(modelnet_dir):
    paths = sorted(modelnet_dir.rglob("*.off"))
    assert len(paths) == 12
    for path in paths:
        mesh = load_mesh(path)
        assert mesh.faces.shape[0] > 0 and np.isfinite(mesh.vertices).all()
        assert _total_area(mesh) > 0
