import os
import time
import warnings

import numpy as np
import pytest
import trimesh

from foamlab import hands
from foamlab.hands.builders import four_finger as four_finger_builder
from foamlab.hands import meshing
from foamlab.hands.meshing import check_surface, mesh_quality, tetrahedralize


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
    with pytest.raises(TypeError, match="must be a trimesh"):
        check_surface(42)


def test_inside_out_surface_is_fixed():
    mesh = trimesh.creation.box((0.01, 0.01, 0.01))
    mesh.invert()
    assert check_surface(mesh).volume > 0


def test_four_finger_surface_is_closed():
    s = four_finger_builder.surface()
    assert s.is_watertight and s.volume > 1e-4


def test_quality_of_a_regular_tet():
    X = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1.0]])
    q = mesh_quality(X, np.array([[0, 1, 2, 3]]))
    assert q.min_dihedral_deg == pytest.approx(70.5288, abs=1e-3)
    assert q.max_radius_edge == pytest.approx(np.sqrt(6) / 4, rel=1e-9)


def test_the_four_finger_builder_reproduces_the_shipped_hand(four_finger):
    built = four_finger_builder.build()
    assert built.tendon_names == four_finger.tendon_names
    assert built.fingertip_names == four_finger.fingertip_names
    # TetGen is deterministic for the same input and version; allow a little slack
    # so that another TetGen release still passes if it meshes almost the same
    assert abs(built.n_nodes - four_finger.n_nodes) <= 0.05 * four_finger.n_nodes
    assert built.volume == pytest.approx(four_finger.volume, rel=1e-6)
    np.testing.assert_allclose(np.sort(built.tendon_rest_lengths), np.sort(four_finger.tendon_rest_lengths),
                               rtol=0.1)
    if built.n_nodes == four_finger.n_nodes:            # the TetGen release that made it: exactly
        assert built.digest() == four_finger.digest()


# --- self-intersections, TetGen crashes, default quality, units --------------------------

def pulled_through_sphere():
    """An icosphere with vertex 0 pulled through to the far side: still watertight,
    consistently wound, one part, positive volume; but its faces cross."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.01)
    v = s.vertices.copy()
    v[0] *= -1.5
    return v, s.faces


def spindle_torus():
    t = trimesh.creation.torus(major_radius=0.01, minor_radius=0.015)  # the tube passes the axis
    assert t.is_watertight and t.is_winding_consistent and len(t.split(only_watertight=False)) == 1
    return t


def box_pushed_through():
    """A 20 mm box whose corner (-10, -10, -10) mm is pushed out through the top face."""
    b = trimesh.creation.box((0.02, 0.02, 0.02))
    v = b.vertices.copy()
    assert np.allclose(v[0], -0.01)
    v[0] = [-0.003, -0.002, 0.015]
    return v, b.faces


@pytest.mark.parametrize("make", [pulled_through_sphere, spindle_torus, box_pushed_through])
def test_self_intersecting_surfaces_are_reported(make):
    pattern = r"surface intersects itself: \d+ pairs? of faces cross.*faces \d+ and \d+ near \(.+\) mm"
    with pytest.raises(ValueError, match=pattern):
        check_surface(make())
    with pytest.raises(ValueError, match="intersects itself"):
        tetrahedralize(make())


@pytest.mark.parametrize("surface", [
    trimesh.creation.box((0.02, 0.03, 0.04)),
    trimesh.creation.box((0.02, 0.02, 0.02)).subdivide().subdivide(),   # many coplanar faces
    trimesh.creation.icosphere(subdivisions=3, radius=0.01),
    trimesh.creation.torus(major_radius=0.03, minor_radius=0.01),
    trimesh.creation.cylinder(radius=0.01, height=0.03, sections=64),    # fans around the cap centres
    trimesh.creation.capsule(height=0.03, radius=0.01),
    trimesh.creation.annulus(r_min=0.01, r_max=0.02, height=0.01),
], ids=["box", "subdivided box", "sphere", "torus", "cylinder", "capsule", "annulus"])
def test_valid_surfaces_pass_the_intersection_check(surface):
    assert len(meshing.crossing_faces(surface.vertices, surface.faces)[0]) == 0
    assert check_surface(surface).is_watertight


@pytest.mark.parametrize("edge_length", [0.03, 0.006, 0.003])
def test_the_hand_surface_passes_the_intersection_check(edge_length):
    s = four_finger_builder.surface(edge_length)
    assert len(meshing.crossing_faces(s.vertices, s.faces)[0]) == 0


def test_the_intersection_check_is_fast():
    s = four_finger_builder.surface(0.003)
    assert len(s.faces) > 10_000
    best = np.inf
    for _ in range(3):  # best of three: the machine may be busy
        start = time.perf_counter()
        meshing.crossing_faces(s.vertices, s.faces)
        best = min(best, time.perf_counter() - start)
    assert best < 0.5


def test_tetgen_runs_in_a_child_process_that_survives_bad_input():
    v, f = pulled_through_sphere()
    # with our check bypassed, TetGen (in the child) finds the self-intersection itself
    with pytest.raises(ValueError, match="TetGen could not mesh this surface"):
        tetrahedralize((v, f), _check_crossings=False)
    # the spindle torus makes TetGen 1.6 segfault; the child dies, not this process
    with pytest.raises(ValueError, match="TetGen (crashed|could not mesh)"):
        tetrahedralize(spindle_torus(), _check_crossings=False)
    nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)))
    assert q.min_volume > 0
    assert meshing._child._proc.pid != os.getpid()


def test_a_native_crash_in_the_child_becomes_a_value_error(monkeypatch):
    # a job that aborts the child process (SIGABRT), as TetGen does on some broken input
    monkeypatch.setattr(meshing, "_run_tetgen",
                        lambda vertices, faces, options: meshing._child.call(os.abort))
    with pytest.raises(ValueError, match=r"TetGen crashed \((killed by signal SIGABRT|exit status)") as err:
        tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)))
    assert "this Python session is unaffected" in str(err.value)
    monkeypatch.undo()
    nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)))  # a fresh child
    assert q.n_tets > 0


def test_default_max_volume_gives_a_few_thousand_tets():
    nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)))
    assert 500 <= q.n_tets <= 20_000
    vol = np.abs(meshing._volumes(nodes, tets)).sum()
    assert vol == pytest.approx(0.02 ** 3, rel=1e-9)
    assert q.min_dihedral_deg >= 10.0  # the default bound


def test_min_dihedral_is_met_or_a_warning_says_so():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)), max_volume=1e-8,
                                        min_dihedral=10.0)
    said = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert q.min_dihedral_deg >= 10.0 or any("min_dihedral=10" in s for s in said)
    assert q.min_dihedral_deg >= 10.0  # and with TetGen 1.6 plus smoothing it is met
    assert q == mesh_quality(nodes, tets)


def test_min_dihedral_smoothing_keeps_the_surface():
    s = four_finger_builder.surface(0.03)
    nodes, tets, q = tetrahedralize(s, max_volume=2e-7, min_dihedral=15.0)
    assert q.min_dihedral_deg >= 15.0
    assert np.abs(meshing._volumes(nodes, tets)).sum() == pytest.approx(s.volume, rel=1e-9)
    # surface nodes moved only within flat faces: the mesh's surface has the same area
    faces = meshing.boundary_faces(tets)
    area = np.linalg.norm(np.cross(nodes[faces[:, 1]] - nodes[faces[:, 0]],
                                   nodes[faces[:, 2]] - nodes[faces[:, 0]]), axis=1).sum() / 2
    assert area == pytest.approx(s.area, rel=1e-9)


def test_an_unreachable_dihedral_bound_warns():
    with pytest.warns(UserWarning, match=r"min_dihedral=60 deg could not be met: .* reached is \d+\.\d deg"):
        nodes, tets, q = tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)), max_volume=1e-6,
                                        min_dihedral=60.0)
    assert q.min_dihedral_deg < 60.0
    with pytest.raises(ValueError, match="min_dihedral"):
        tetrahedralize(trimesh.creation.box((0.02, 0.02, 0.02)), min_dihedral=75.0)


def test_millimetre_and_too_small_surfaces_are_refused():
    mm = trimesh.creation.box((20.0, 20.0, 20.0))            # a 20 mm cube written in millimetres
    with pytest.raises(ValueError, match=r"20 m across: .*looks like millimetres; pass scale=0\.001"):
        check_surface(mm)
    with pytest.raises(ValueError, match="looks like millimetres"):
        tetrahedralize(mm)
    with pytest.raises(ValueError, match=r"0\.02 mm across: .*pass scale=1000"):
        check_surface(trimesh.creation.box((2e-5, 2e-5, 2e-5)))
    hand_mm = four_finger_builder.surface(0.03)
    hand_mm.apply_scale(1000.0)
    with pytest.raises(ValueError, match=r"m across: .*pass scale=0\.001"):
        check_surface(hand_mm)
    with pytest.raises(ValueError, match="scale must be a positive factor"):
        check_surface(mm, scale=-1.0)


def test_scale_converts_millimetres(tmp_path):
    path = tmp_path / "cube_mm.stl"
    trimesh.creation.box((20.0, 20.0, 40.0)).export(path)
    assert check_surface(path, scale=1e-3).extents == pytest.approx([0.02, 0.02, 0.04])
    nodes, tets, q = tetrahedralize(path, scale=1e-3, max_volume=2e-8)
    assert np.ptp(nodes, axis=0) == pytest.approx([0.02, 0.02, 0.04])
    assert np.abs(meshing._volumes(nodes, tets)).sum() == pytest.approx(0.02 * 0.02 * 0.04, rel=1e-9)
