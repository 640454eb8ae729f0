"""Hand models, built procedurally: the paper's four-finger validation hand, an
anthropomorphic hand with an opposable thumb, a gripper and a three-finger hand; and
your own hand from a scanned surface (:func:`from_surface`).

:func:`four_finger` loads the shipped mesh from ``data/four_finger.json``;
:func:`foamlab.hands.builders.four_finger.build` rebuilds it from scratch (surface with
manifold3d, tets with TetGen, tendons snapped to surface nodes), which is how that file was made.
:func:`anthropomorphic` loads ``data/anthropomorphic.json``, built by
:func:`foamlab.hands.builders.anthropomorphic.build` (smooth SDF surface, TetGen, a skin routing):

    foamlab hands build --hand four_finger
    foamlab hands build --hand anthropomorphic     # also gripper, three_finger, all
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from foamlab.hands.scans import from_surface as build
from foamlab.model.hand import Hand

__all__ = ["four_finger", "anthropomorphic", "gripper", "three_finger", "from_surface", "available", "get",
           "shipped_surface", "reproducible_surface", "DATA_DIR", "BUILT_IN"]

#: the shipped hands, datasets and recorded results: the repository's ``data/`` folder, or the
#: folder ``FOAMLAB_DATA`` names (for a foamlab installed from a wheel, away from its clone)
DATA_DIR = Path(os.environ.get("FOAMLAB_DATA") or Path(__file__).resolve().parents[2] / "data")


def four_finger() -> Hand:
    """The shipped four-finger validation hand (``data/four_finger.json``).

    Example
    -------
    >>> hand = four_finger()
    >>> hand.n_tendons, hand.fingertip_names
    (10, ['finger1', 'finger2', 'finger3', 'finger4'])
    """
    return _shipped("four_finger")


def _shipped(name):
    path = DATA_DIR / f"{name}.json"
    if not DATA_DIR.is_dir():
        raise FileNotFoundError(f"the shipped hands live in foamlab's data/ folder, not found at {DATA_DIR}: "
                                f"set FOAMLAB_DATA to the data/ folder of a foamlab clone (or install "
                                f"foamlab from its clone with `pip install -e .`)")
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing; rebuild it with "
                                f"`foamlab hands build --hand {name}`")
    return Hand.load(path)


#: How far (m) a rebuilt surface's vertices may lie from a shipped surface's and still be the
#: same surface: float rounding (up to 1.2e-16 m measured between two CPUs), not geometry.
SURFACE_ROUNDING = 1e-12


def shipped_surface(name: str) -> trimesh.Trimesh | None:
    """The exact (float64) surface the shipped procedural hand ``name`` was meshed from
    (``data/NAME_surface.npz``), or None where there is none (the four-finger hand, your
    own hands). The ``.stl`` next to it is the same surface in float32, for viewers.

    Example
    -------
    >>> shipped_surface("gripper").is_watertight, shipped_surface("four_finger")
    (True, None)
    """
    path = DATA_DIR / f"{name}_surface.npz"
    if not path.exists():
        return None
    with np.load(path) as arrays:
        return trimesh.Trimesh(arrays["vertices"], arrays["faces"], process=False)


def reproducible_surface(name: str, surface: trimesh.Trimesh,
                         atol: float = SURFACE_ROUNDING) -> trimesh.Trimesh:
    """``surface``, or the shipped hand ``name``'s own surface where the two are the same
    surface to float rounding (the same triangles, every vertex within ``atol`` m).

    Why: numpy's transcendental functions and OpenBLAS's kernels round differently on
    different CPUs (with AVX-512 or without), so the last bits of a relaxed SDF surface
    depend on the machine, and TetGen turns such last-bit differences into another mesh
    (measured: the gripper's surface, within 1.6e-17 m of the shipped one, meshed into
    1,629 nodes instead of 1,620). Meshing the shipped coordinates keeps a rebuild the
    shipped mesh on any machine; a surface that really changed (another SDF or edge
    length) is returned as it is.

    Example
    -------
    >>> from foamlab.hands.builders import gripper
    >>> s = gripper.surface()
    >>> float(np.abs(reproducible_surface("gripper", s).vertices - s.vertices).max()) < 1e-12
    True
    >>> coarse = gripper.surface(0.006)
    >>> reproducible_surface("gripper", coarse) is coarse      # another surface: meshed as it is
    True
    """
    shipped = shipped_surface(name)
    if (shipped is None or shipped.vertices.shape != surface.vertices.shape
            or not np.array_equal(shipped.faces, surface.faces)
            or not np.allclose(shipped.vertices, surface.vertices, rtol=0.0, atol=atol)):
        return surface
    return shipped


def from_surface(surface, **options) -> Hand:
    """Your own hand from a scanned or CAD surface: see :func:`foamlab.hands.scans.from_surface`
    (repair, scale and orient, mesh, pin, a starting routing)."""
    return build(surface, **options)


def anthropomorphic() -> Hand:
    """The shipped anthropomorphic hand (``data/anthropomorphic.json``): five fingers
    with an opposable thumb, 17 tendons (:mod:`foamlab.hands.builders.anthropomorphic`).

    Example
    -------
    >>> hand = anthropomorphic()
    >>> hand.n_tendons, hand.fingertip_names
    (17, ['thumb', 'index', 'middle', 'ring', 'little'])
    """
    return _shipped("anthropomorphic")


def gripper() -> Hand:
    """The shipped two-finger gripper (``data/gripper.json``, :mod:`foamlab.hands.builders.gripper`).

    Example
    -------
    >>> gripper().tendon_names
    ['left_flexor', 'left_extensor', 'right_flexor', 'right_extensor']
    """
    return _shipped("gripper")


def three_finger() -> Hand:
    """The shipped three-finger hand (``data/three_finger.json``, :mod:`foamlab.hands.builders.three_finger`).

    Example
    -------
    >>> three_finger().n_tendons, three_finger().fingertip_names
    (7, ['finger1', 'finger2', 'finger3'])
    """
    return _shipped("three_finger")


#: the hands shipped with foamlab, by name (see :func:`available`)
BUILT_IN = {"four_finger": four_finger, "anthropomorphic": anthropomorphic, "gripper": gripper,
            "three_finger": three_finger}


def available() -> list[str]:
    """Names of the hands shipped with foamlab (each loads with :func:`get`).

    Example
    -------
    >>> available()
    ['four_finger', 'anthropomorphic', 'gripper', 'three_finger']
    """
    return list(BUILT_IN)


def get(spec) -> Hand:
    """A hand from a built-in name (:func:`available`), a hand file path (the ``.json``
    or ``.npz`` written by :meth:`Hand.save`) or a :class:`Hand` (returned as is).

    Every command and function of foamlab that takes a hand takes any of these.

    Example
    -------
    >>> get("four_finger").n_tendons
    10
    >>> get(DATA_DIR / "four_finger.json").n_tendons
    10
    """
    if isinstance(spec, Hand):
        return spec
    if isinstance(spec, (str, Path)):
        text = str(spec)
        if text in BUILT_IN:
            return BUILT_IN[text]()
        path = Path(text)
        if path.suffix in (".json", ".npz") or path.exists() or path.with_name(path.name + ".json").exists():
            return Hand.load(path)
        raise ValueError(f"unknown hand {text!r}: give a built-in hand ({', '.join(available())}) "
                         f"or the path of a hand file (.json, written by Hand.save)")
    raise TypeError(f"a hand is a built-in name ({', '.join(available())}), a hand file path or a "
                     f"foamlab.Hand, got {type(spec).__name__}")
