"""Finger frames: where each finger of a hand points and which side is its palm side.

The studio's helpers need them: mirroring a tendon across a finger's mid-plane, copying
a routing from one finger to another (a rigid map between their frames, not a plain
shift: the four-finger hand's fingers face four ways), and the "straight up the palm
side / back side" presets. A hand file may carry them (``metadata["finger_frames"]``:
{finger: {"axis": [x, y, z], "palm": [x, y, z]}}, or one ``metadata["palm_normal"]`` for
every finger); otherwise they are estimated from the mesh, as documented in
:func:`finger_frames`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FingerFrame", "finger_frames", "frame_map"]


@dataclass(frozen=True)
class FingerFrame:
    """One finger's frame at rest (metres, unit vectors).

    ``tip`` the fingertip's rest position; ``axis`` from the finger's base toward its
    tip; ``palm`` perpendicular to ``axis``, toward the palm (flexor) side; ``lateral``
    = axis x palm; ``length`` the distance from the tip back to the hand's clamp (its
    pinned nodes) along the axis; ``source`` "hand file" or "estimated"."""

    name: str
    tip: np.ndarray
    axis: np.ndarray
    palm: np.ndarray
    lateral: np.ndarray
    length: float
    source: str

    @property
    def matrix(self) -> np.ndarray:
        """Columns axis, palm, lateral: finger coordinates to hand coordinates."""
        return np.column_stack([self.axis, self.palm, self.lateral])

    def mid_plane(self):
        """(point, normal) of the plane through the finger's axis and its palm
        direction: a tendon on one side of it mirrors onto the other."""
        return self.tip.copy(), self.lateral.copy()


def _unit(v, what):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n == 0:
        raise ValueError(f"{what} must be a non-zero direction (three numbers), got {v.tolist()!r}")
    return v / n


def _perpendicular(v, axis, what):
    p = np.asarray(v, float) - (np.asarray(v, float) @ axis) * axis
    if np.linalg.norm(p) < 1e-9:
        raise ValueError(f"{what} is parallel to the finger's axis: it cannot say which side is the palm")
    return p / np.linalg.norm(p)


def _finger_region(hand, tips, k):
    """Surface nodes nearer fingertip k than any other, within half the hand's size of it."""
    surface = np.unique(hand.faces)
    pts = hand.nodes[surface]
    d = np.linalg.norm(pts[:, None, :] - tips[None, :, :], axis=2)
    extent = np.ptp(hand.nodes, axis=0).max()
    return pts[(d.argmin(axis=1) == k) & (d[:, k] < 0.5 * extent)]


def _estimated_palm(hand, region, axis):
    away = hand.nodes.mean(axis=0) - region.mean(axis=0)       # toward the rest of the hand
    away -= (away @ axis) * axis
    if np.linalg.norm(away) > 0.1 * np.ptp(region, axis=0).max():
        return away / np.linalg.norm(away)
    # one finger on its own: the side its flexor runs on, else its thinnest direction
    flexors = [t for n, t in zip(hand.tendon_names, hand.tendons.values()) if "flexor" in n]
    centre_line = region.mean(axis=0)
    if flexors:
        side = hand.nodes[np.concatenate(flexors)].mean(axis=0) - centre_line
        return _perpendicular(side, axis, "the flexor")
    centred = region - region.mean(axis=0)
    _, _, vt = np.linalg.svd(centred - np.outer(centred @ axis, axis), full_matrices=False)
    return _perpendicular(vt[-1], axis, "the finger's thinnest direction")


def finger_frames(hand) -> dict:
    """{finger name: :class:`FingerFrame`} for every fingertip of ``hand``.

    From the hand file when it carries them; otherwise estimated: the axis is the
    principal direction of the surface nodes nearer this fingertip than any other
    (within half the hand's size), pointing to the tip; the palm side is the direction,
    across the axis, toward the rest of the hand (the four-finger hand's fingers curl
    inward), or for a hand with one finger the side its flexor runs on (else its
    thinnest direction). A hand whose fingers lie side by side in the palm's plane (an
    anthropomorphic hand) should carry ``metadata["palm_normal"]``.

    Example
    -------
    >>> import foamlab
    >>> frames = finger_frames(foamlab.hands.four_finger())
    >>> f1 = frames["finger1"]
    >>> np.round(f1.axis, 1).tolist(), np.round(f1.palm, 1).tolist(), round(f1.length * 1e3)
    ([0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], 100)
    """
    tips = hand.rest_fingertips()
    given = hand.metadata.get("finger_frames") or {}
    palm_normal = hand.metadata.get("palm_normal")
    clamp = hand.nodes[hand.pins].mean(axis=0) if len(hand.pins) else hand.nodes.mean(axis=0)
    frames = {}
    for k, name in enumerate(hand.fingertip_names):
        spec = given.get(name)
        if spec is not None:
            axis = _unit(spec["axis"], f"finger_frames[{name!r}]['axis']")
            palm = _perpendicular(_unit(spec["palm"], f"finger_frames[{name!r}]['palm']"), axis,
                                  f"finger_frames[{name!r}]['palm']")
            source = "hand file"
        else:
            region = _finger_region(hand, tips, k)
            if len(region) < 4:
                raise ValueError(f"cannot estimate finger {name!r}'s frame: only {len(region)} surface nodes "
                                 f"near its tip; give metadata['finger_frames'] in the hand file")
            centred = region - region.mean(axis=0)
            axis = np.linalg.svd(centred, full_matrices=False)[2][0]
            axis = axis if (tips[k] - region.mean(axis=0)) @ axis > 0 else -axis
            if palm_normal is not None:
                palm = _perpendicular(_unit(palm_normal, "metadata['palm_normal']"), axis,
                                      "metadata['palm_normal']")
                source = "hand file (palm normal) + estimated axis"
            else:
                palm = _estimated_palm(hand, region, axis)
                source = "estimated"
        lateral = np.cross(axis, palm)
        frames[name] = FingerFrame(name, tips[k].copy(), axis, palm, lateral,
                                   float(max((tips[k] - clamp) @ axis, 0.0)), source)
    return frames


def frame_map(source: FingerFrame, target: FingerFrame):
    """The rigid map (rotation R (3, 3), translation t (3,)) that carries ``source``'s
    frame onto ``target``'s: p -> R p + t (a tendon copied from one finger to another).

    Example
    -------
    >>> import foamlab
    >>> frames = finger_frames(foamlab.hands.four_finger())
    >>> R, t = frame_map(frames["finger1"], frames["finger2"])
    >>> np.allclose(R @ frames["finger1"].tip + t, frames["finger2"].tip)
    True
    """
    R = target.matrix @ source.matrix.T
    return R, target.tip - R @ source.tip
