"""Normalised tendon activations: the one rule every chapter checks them by.

An activation is a number in [0, 1] per tendon: 0 leaves the tendon at its rest length, 1
pulls it to its maximum contraction (``Hand.max_contraction``; on the robot, the servo
calibration's "full" position). The simulator, the studio's recorder, keyframe motions and
the bench's pose sets all take activations; :func:`check_activations` is the check they share,
so that a wrong vector gets the same message wherever it is given.
"""
from __future__ import annotations

import numpy as np

__all__ = ["check_activations"]


def check_activations(values, n_tendons=None, names=None, what="activations", ndim=1) -> np.ndarray:
    """``values`` as a float array, checked against the activations rule: ``n_tendons``
    finite numbers in [0, 1] (one vector for ``ndim=1``; one per row of an
    (n, n_tendons) array for ``ndim=2``, where no rows is fine).

    Parameters
    ----------
    values : the activations (anything ``numpy.asarray`` makes numbers of).
    n_tendons : how many tendons; None takes any number (the rows must still agree).
    names : the tendons' names, to say which one is wrong (default: by index).
    what : what the values are, for the message (``"keyframe activations"``, ...).
    ndim : 1 for one activation vector, 2 for a table of them.

    Raises TypeError when the values are not numbers, ValueError for a wrong count, NaN or
    infinity, or a value outside [0, 1]. Every message starts the same way, says what the
    rule is, and then what is wrong: ``activations must be 2 numbers in [0, 1], one per
    tendon (a, b); 0 leaves a tendon at its rest length, 1 pulls it to its maximum
    contraction: tendon 'b' has 1.5``.

    Example
    -------
    >>> check_activations([0.0, 0.25], 2).tolist()
    [0.0, 0.25]
    >>> check_activations([0.2, 1.5], 2, names=("flexor", "extensor"))
    Traceback (most recent call last):
    ...
    ValueError: activations must be 2 numbers in [0, 1], one per tendon (flexor, extensor); 0 leaves \
a tendon at its rest length, 1 pulls it to its maximum contraction: tendon 'extensor' has 1.5
    >>> check_activations([[0.1, 0.2], [0.3, -0.1]], 2, what="pose activations", ndim=2)
    Traceback (most recent call last):
    ...
    ValueError: pose activations must be 2 numbers in [0, 1] (per row); 0 leaves a tendon at its rest \
length, 1 pulls it to its maximum contraction: row 1, tendon 1 has -0.1
    """
    if ndim not in (1, 2):
        raise ValueError(f"ndim must be 1 (one activation vector) or 2 (one per row), got {ndim!r}")
    if names is not None:
        names = tuple(names)
        if n_tendons is None:
            n_tendons = len(names)
    if isinstance(values, (str, bytes, dict, set)):
        a = None
    else:
        try:
            a = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            a = None
    if a is not None and a.ndim == ndim and n_tendons is None:
        n_tendons = a.shape[-1]

    def rule() -> str:
        # the message's common start, made only for a message (the check runs every solve)
        count = "" if n_tendons is None else f"{n_tendons} "
        rows = " (per row)" if ndim == 2 else ""
        listed = ""
        if names:
            shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
            listed = f", one per tendon ({shown})"
        return (f"{what} must be {count}numbers in [0, 1]{rows}{listed}; 0 leaves a tendon at its rest "
                f"length, 1 pulls it to its maximum contraction")

    if a is None:
        raise TypeError(f"{rule()}: got {type(values).__name__} {values!r:.80}")
    if a.ndim != ndim or (n_tendons is not None and a.shape[-1] != n_tendons):
        got = f"{a.size} numbers" if a.ndim == 1 else f"an array of shape {a.shape}"
        raise ValueError(f"{rule()}: got {got}")
    table = a.reshape(-1, a.shape[-1]) if a.size else a.reshape(0, a.shape[-1])

    def where(r, i):
        tendon = repr(names[i]) if names else str(i)
        return f"{f'row {r}, ' if ndim == 2 else ''}tendon {tendon}"

    bad = ~np.isfinite(table)
    if bad.any():
        r, i = np.argwhere(bad)[0]
        raise ValueError(f"{rule()}: got NaN or infinity ({where(r, i)} has {table[r, i]}; "
                         f"{int(bad.sum())} such value{'s' if bad.sum() > 1 else ''} in all)")
    out = (table < 0) | (table > 1)
    if out.any():
        r, i = np.argwhere(out)[0]
        raise ValueError(f"{rule()}: {where(r, i)} has {table[r, i]:g}")
    return a
