import numpy as np
import pytest
import trimesh

from foamlab import hands
from foamlab.meshing import check_surface, mesh_quality, tetrahedralize


def test_box_tetrahedralizes_with_quality():
    nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.04)), max_volume=2e-8)
    assert q.min_volume > 0
    assert q.max_radius_edge < 2.5
    vol = np.abs(np.einsum("ij,ij->i", *(lambda e: (e[:, 0], np.cross(e[:, 1], e[:, 2])))(
        nodes[tets][:, 1:] - nodes[tets][:, :1]))).sum() / 6
    assert vol == pytest.approx(0.02 * 0.02 * 0.04, rel=1e-9)


def test_stl_file_roundtrip(tmp_path):
    path = tmp_path / "blob.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.01).export(path)
    nodes, tets, q = tetrahedralize(path, max_volume=1e-7)
    assert len(nodes) > 40 and q.min_volume > 0


def test_hole_is_reported():
    mesh = trimesh.creation.box((0.01, 0.01, 0.01))
    holed = trimesh.Trimesh(mesh.vertices, mesh.faces[:-1], process=False)
    with pytest.raises(ValueError, match="not watertight"):
        tetrahedralize(holed)


def test_degenerate_triangle_is_reported():
    mesh = trimesh.creation.box((0.01, 0.01, 0.01))
    v = np.vstack([mesh.vertices, mesh.vertices[0]])
    f = np.vstack([mesh.faces, [[0, 1, len(v) - 1]]])   # a triangle with two equal corners
    with pytest.raises(ValueError, match="degenerate"):
        check_surface((v, f))


def test_nan_and_missing_inputs_are_reported(tmp_path):
    mesh = trimesh.creation.box((0.01, 0.01, 0.01))
    v = mesh.vertices.copy()
    v[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        check_surface((v, mesh.faces))
    with pytest.raises(ValueError, match="does not exist"):
        check_surface(tmp_path / "nope.stl")
    with pytest.raises(ValueError, match="must be a trimesh"):
        check_surface(42)


def test_inside_out_surface_is_fixed():
    mesh = trimesh.creation.box((0.01, 0.01, 0.01))
    mesh.invert()
    assert check_surface(mesh).volume > 0


def test_four_finger_surface_is_closed():
    s = hands.four_finger_surface()
    assert s.is_watertight and s.volume > 1e-4


def test_quality_of_a_regular_tet():
    X = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1.0]])
    q = mesh_quality(X, np.array([[0, 1, 2, 3]]))
    assert q.min_dihedral_deg == pytest.approx(70.5288, abs=1e-3)
    assert q.max_radius_edge == pytest.approx(np.sqrt(6) / 4, rel=1e-9)


def test_the_four_finger_builder_reproduces_the_shipped_hand(four_finger):
    built = hands.build_four_finger()
    assert built.tendon_names == four_finger.tendon_names
    assert built.fingertip_names == four_finger.fingertip_names
    # TetGen is deterministic for the same input and version; allow a little slack
    # so that another TetGen release still passes if it meshes almost the same
    assert abs(built.n_nodes - four_finger.n_nodes) <= 0.05 * four_finger.n_nodes
    assert built.volume == pytest.approx(four_finger.volume, rel=1e-6)
    np.testing.assert_allclose(np.sort(built.tendon_rest_lengths), np.sort(four_finger.tendon_rest_lengths),
                               rtol=0.1)
