"""Servo and pulley sizing from the simulator, and the tendon force limit that results.

Each tendon is wound on a pulley of radius r on a servo's horn. From the simulator, per
tendon (:func:`tendon_demands`):

- **travel**: the servo must wind in, at full activation at equilibrium, the path's
  shortening ``l_0 - l`` plus the tendon's stretch ``T / k_t`` under that tension (the
  model's ``k_t`` is the tendon's compliance; together they are ``l_0 - l_c``, the
  contraction the activation asks for), plus a slack take-up (the tendon is tied with
  some slack that the servo reels in first);
- **peak tension**: the largest tension over a sampled workspace (each tendon alone at
  full activation, all at full, random activations in [0, 1]).

Then (:func:`size_servo`) the pulley radius fits the travel into the servo's usable angle,
``r = travel / (usable x angular range)`` (at least ``min_radius``), the torque is
``T_peak r`` against the stall torque with a safety factor, and the most the tendon can
pull before the servo stalls is ``stall torque / r``: the ``max_tension`` that
:func:`limited_simulator` gives the simulator (``Simulator(..., max_tension=...)``).

The servo table (:data:`SERVOS`) holds datasheet figures, each with its source.

Example
-------
>>> servo = SERVOS["XM430-W350"]
>>> round(servo.stall_torque, 2), round(math.degrees(servo.angular_range))
(4.1, 360)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
import time

import numpy as np

from foamlab.sim.simulator import Simulator

__all__ = ["Servo", "SERVOS", "TendonDemands", "ServoSizing", "tendon_demands", "size_servo",
           "sizing_table", "limited_simulator", "force_limit_effect", "KGF_CM"]

#: 1 kgf cm in N m (hobby-servo datasheets give torque in kg cm)
KGF_CM = 0.0980665


@dataclass(frozen=True)
class Servo:
    """A servo's datasheet figures. ``stall_torque`` in N m at ``voltage`` V;
    ``angular_range`` in rad: the horn's travel as foamlab's driver commands it."""

    name: str
    controller: str
    stall_torque: float
    voltage: float
    angular_range: float
    source: str
    note: str = ""


SERVOS = {
    "HS-311": Servo(
        name="Hitec HS-311 (hobby servo)", controller="Pololu Maestro (foamlab.lab.hardware.MaestroServos)",
        stall_torque=3.5 * KGF_CM, voltage=6.0,
        # 40 degrees per 400 us from neutral; the Maestro's default range 992..2000 us
        # (foamlab's MAESTRO_LIMITS) is +-504 us around 1496 us: about 100 degrees
        angular_range=math.radians(40.0 / 400.0 * (2000 - 992)),
        source="Hitec RCD, HS-311 announced specification sheet: stall torque 3.0 kg cm at 4.8 V, "
               "3.5 kg cm at 6.0 V; operating travel 40 deg per 400 us; Pololu Maestro Servo Controller "
               "User's Guide (pololu.com/docs/0J40): default pulse range 992-2000 us",
        note="the travel is what the Maestro's default pulse range gives; a wider range (set in the Maestro "
             "Control Center, up to the servo's end stops) allows a smaller pulley"),
    "XL430-W250": Servo(
        name="ROBOTIS Dynamixel XL430-W250-T", controller="U2D2 / Protocol 2.0 (foamlab.lab.hardware.DynamixelServos)",
        stall_torque=1.4, voltage=11.1, angular_range=2 * math.pi,
        source="ROBOTIS e-Manual, XL430-W250 specifications (emanual.robotis.com/docs/en/dxl/x/xl430-w250/): "
               "stall torque 1.0 N m at 9.0 V, 1.4 N m at 11.1 V, 1.5 N m at 12.0 V; position control "
               "mode 0-360 deg (4096 pulses a turn)",
        note="extended position control mode (multi-turn) allows a smaller pulley; foamlab's driver uses "
             "position control mode (one turn)"),
    "XM430-W350": Servo(
        name="ROBOTIS Dynamixel XM430-W350-T/R", controller="U2D2 / Protocol 2.0 (foamlab.lab.hardware.DynamixelServos)",
        stall_torque=4.1, voltage=12.0, angular_range=2 * math.pi,
        source="ROBOTIS e-Manual, XM430-W350 specifications (emanual.robotis.com/docs/en/dxl/x/xm430-w350/): "
               "stall torque 3.8 N m at 11.1 V, 4.1 N m at 12.0 V, 4.8 N m at 14.8 V; position control "
               "mode 0-360 deg (4096 pulses a turn)",
        note="extended position control mode (multi-turn) allows a smaller pulley; foamlab's driver uses "
             "position control mode (one turn)"),
}


@dataclass
class TendonDemands:
    """What each tendon asks of its servo, from the simulator (SI). Arrays are in
    tendon order."""

    names: list
    rest_lengths: np.ndarray       # l_0, m
    shortening: np.ndarray         # l_0 - l at the tendon's full activation, at equilibrium, m
    stretch: np.ndarray            # T / k_t there, m
    slack: float                   # take-up added to the travel, m
    travel: np.ndarray             # shortening + stretch + slack (the largest over the poses), m
    peak_tension: np.ndarray       # largest tension over the sampled poses, N
    peak_pose: np.ndarray          # (n_tendons, n_tendons): the activations of each peak
    n_poses: int
    n_converged: int
    max_tension: np.ndarray        # the simulator's limit (inf: none), N
    seconds: float = 0.0

    def rows(self) -> list:
        """One dict per tendon (mm and N)."""
        return [{"tendon": n, "rest_length_mm": round(l0 * 1e3, 2), "shortening_mm": round(s * 1e3, 2),
                 "stretch_mm": round(e * 1e3, 2), "travel_mm": round(t * 1e3, 2), "peak_tension_N": round(T, 2)}
                for n, l0, s, e, t, T in zip(self.names, self.rest_lengths, self.shortening, self.stretch,
                                             self.travel, self.peak_tension)]


def _poses(n, samples, seed):
    rng = np.random.default_rng(seed)
    singles = np.eye(n)
    return np.vstack([singles, np.ones((1, n)), rng.uniform(0.0, 1.0, (int(samples), n))]), n


def tendon_demands(sim: Simulator, *, samples: int = 32, seed: int = 0, slack: float = 0.005,
                   progress=None) -> TendonDemands:
    """Travel and peak tension of every tendon, from equilibria of ``sim``.

    Poses: each tendon alone at activation 1 (its full activation: the shortening and
    stretch come from these), all at 1, and ``samples`` uniform random activation vectors
    in [0, 1] (seeded), solved one after another with warm starts. The peak tension is
    over all of them.

    Parameters
    ----------
    sim : the simulator (its hand, material, k_t and any ``max_tension``).
    samples, seed : random poses of the workspace and their seed.
    slack : slack take-up added to the travel, m.
    progress : optional callable wrapping the pose iterator (e.g. ``tqdm.tqdm``).

    Example
    -------
    >>> import foamlab
    >>> from foamlab.hands.meshing import box_mesh
    >>> nodes, tets = box_mesh((0.016, 0.016, 0.08), (2, 2, 8))           # one foam finger
    >>> side = np.nonzero(np.isclose(nodes[:, 0], 0) & np.isclose(nodes[:, 1], 0.008))[0]
    >>> finger = foamlab.Hand.from_arrays(nodes, tets, pins=np.nonzero(nodes[:, 2] < 1e-9)[0],
    ...                                   tendons={"flexor": side[np.argsort(-nodes[side, 2])]})
    >>> d = tendon_demands(foamlab.Simulator(finger), samples=2)
    >>> d.n_poses, d.n_converged, bool(np.all(d.travel > d.shortening))
    (4, 4, True)
    """
    if not isinstance(sim, Simulator):
        raise TypeError(f"sim must be a foamlab.Simulator, got {type(sim).__name__}")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 0:
        raise ValueError(f"samples must be a whole number of random poses (0 or more), got {samples!r}")
    if not (isinstance(slack, (int, float)) and math.isfinite(slack) and 0 <= slack < 1):
        raise ValueError(f"slack must be a length in m, >= 0 (e.g. 0.005 for 5 mm), got {slack!r}")
    t0 = time.perf_counter()
    n = sim.hand.n_tendons
    poses, n_single = _poses(n, samples, seed)
    l0 = sim.rest_lengths
    shortening, stretch = np.zeros(n), np.zeros(n)
    winding = np.zeros(n)
    peak, peak_pose = np.zeros(n), np.zeros((n, n))
    converged = 0
    previous = None
    rows = range(len(poses)) if progress is None else progress(range(len(poses)))
    for k in rows:
        a = poses[k]
        start = previous if k > n_single else None          # single tendons from rest
        res = sim.solve(a, x0=start)
        converged += bool(res.converged)
        T = res.tendon_tensions
        short = l0 - res.tendon_lengths
        wind = short + T / sim.tendon_stiffness
        winding = np.maximum(winding, wind)
        if k < n_single:
            shortening[k], stretch[k] = short[k], T[k] / sim.tendon_stiffness
        higher = T > peak
        peak[higher] = T[higher]
        peak_pose[higher] = a
        previous = res if res.converged else None
    return TendonDemands(names=sim.hand.tendon_names, rest_lengths=l0.copy(), shortening=shortening,
                         stretch=stretch, slack=float(slack), travel=winding + slack, peak_tension=peak,
                         peak_pose=peak_pose, n_poses=len(poses), n_converged=converged,
                         max_tension=np.asarray(sim.max_tension, float).copy(),
                         seconds=time.perf_counter() - t0)


@dataclass
class ServoSizing:
    """A servo and a pulley per tendon (SI)."""

    servo: Servo
    names: list
    radius: np.ndarray          # pulley radius, m
    torque: np.ndarray          # T_peak r, N m
    margin: np.ndarray          # stall torque / torque
    safety: float
    max_tension: np.ndarray     # stall torque / r: the most the tendon can pull, N
    usable: float
    notes: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Every tendon's torque margin reaches the safety factor."""
        return bool(np.all(self.margin >= self.safety))

    def rows(self) -> list:
        return [{"tendon": n, "pulley_radius_mm": round(r * 1e3, 1), "torque_Nm": round(t, 3),
                 "margin": round(m, 2), "ok": bool(m >= self.safety), "max_tension_N": round(T, 1)}
                for n, r, t, m, T in zip(self.names, self.radius, self.torque, self.margin, self.max_tension)]

    def summary(self) -> dict:
        return {"servo": self.servo.name, "controller": self.servo.controller,
                "stall_torque_Nm": self.servo.stall_torque, "at_V": self.servo.voltage,
                "angular_range_deg": round(math.degrees(self.servo.angular_range), 1),
                "usable": self.usable,
                "pulley_radius_mm": [round(float(self.radius.min()) * 1e3, 1),
                                     round(float(self.radius.max()) * 1e3, 1)],
                "torque_Nm_max": round(float(self.torque.max()), 3),
                "margin_min": round(float(self.margin.min()), 2), "safety": self.safety, "ok": self.ok,
                "max_tension_N": [round(float(self.max_tension.min()), 1), round(float(self.max_tension.max()), 1)],
                "source": self.servo.source}


def size_servo(demands: TendonDemands, servo, *, safety: float = 2.0, usable: float = 0.9,
               min_radius: float = 0.004, step: float = 0.0005) -> ServoSizing:
    """A pulley per tendon for ``servo`` (a :class:`Servo` or a key of :data:`SERVOS`).

    The radius fits the travel into ``usable`` of the servo's angular range (kept clear
    of its end stops), at least ``min_radius``, rounded up to ``step``; torque = peak
    tension x radius; margin = stall torque / torque, to reach ``safety`` (stall torque is
    what a servo holds briefly, not continuously); max_tension = stall torque / radius.

    Example
    -------
    >>> d = TendonDemands(["t"], np.array([0.1]), np.array([0.04]), np.array([0.01]), 0.005,
    ...                   np.array([0.055]), np.array([50.0]), np.eye(1), 1, 1, np.array([np.inf]))
    >>> s = size_servo(d, "XM430-W350")
    >>> [round(float(x), 3) for x in (s.radius[0] * 1e3, s.torque[0], s.margin[0], s.max_tension[0])]
    [10.0, 0.5, 8.2, 410.0]
    """
    if isinstance(servo, str):
        if servo not in SERVOS:
            raise ValueError(f"unknown servo {servo!r}: give one of {', '.join(SERVOS)} or a Servo(...)")
        servo = SERVOS[servo]
    if not isinstance(servo, Servo):
        raise TypeError(f"servo must be a Servo or one of {', '.join(SERVOS)}, got {type(servo).__name__}")
    for what, value in (("safety", safety), ("min_radius", min_radius), ("step", step)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{what} must be a positive number, got {value!r}")
    if not (isinstance(usable, (int, float)) and 0 < usable <= 1):
        raise ValueError(f"usable must be the share of the servo's range to use, in (0, 1], got {usable!r}")
    radius = np.maximum(demands.travel / (usable * servo.angular_range), min_radius)
    radius = np.ceil(radius / step - 1e-9) * step
    torque = demands.peak_tension * radius
    with np.errstate(divide="ignore"):
        margin = np.where(torque > 0, servo.stall_torque / np.maximum(torque, 1e-300), np.inf)
    notes = [] if not servo.note else [servo.note]
    return ServoSizing(servo, list(demands.names), radius, torque, margin, float(safety),
                       servo.stall_torque / radius, float(usable), notes)


def sizing_table(demands: TendonDemands, servos=None, **options) -> list:
    """:meth:`ServoSizing.summary` of every servo in ``servos`` (default all of
    :data:`SERVOS`), for one set of demands.

    Example
    -------
    >>> d = TendonDemands(["t"], np.array([0.1]), np.array([0.04]), np.array([0.01]), 0.005,
    ...                   np.array([0.055]), np.array([50.0]), np.eye(1), 1, 1, np.array([np.inf]))
    >>> [row["ok"] for row in sizing_table(d)]              # HS-311, XL430-W250, XM430-W350
    [False, True, True]
    """
    servos = list(SERVOS) if servos is None else list(servos)
    return [size_servo(demands, s, **options).summary() for s in servos]


def limited_simulator(sim: Simulator, max_tension) -> Simulator:
    """A simulator like ``sim`` (same hand, material and settings) whose tendons pull at
    most ``max_tension`` N: a number, one per tendon, or a :class:`ServoSizing` (its
    stall torque / pulley radius).

    Example
    -------
    >>> import foamlab
    >>> sim = limited_simulator(foamlab.Simulator(foamlab.hands.four_finger()), 20.0)
    >>> float(sim.solve(np.ones(10)).tendon_tensions.max()) <= 20.0
    True
    """
    limit = max_tension.max_tension if isinstance(max_tension, ServoSizing) else max_tension
    return Simulator(sim.hand, sim.material, tendon_stiffness=sim.tendon_stiffness,
                     pin_stiffness=sim.pin_stiffness, gravity=sim.gravity, force_tol=sim.force_tol,
                     max_iter=sim.max_iter, strict=sim.strict, linear_solver=sim.linear_solver,
                     max_tension=limit)


def force_limit_effect(sim: Simulator, limited: Simulator, tendons=None) -> list:
    """What a force limit changes, tendon by tendon at its full activation (alone):
    tension and fingertip travel (the largest fingertip displacement from rest) without
    and with the limit. ``tendons``: names to try (default all).

    Example
    -------
    >>> import foamlab
    >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
    >>> rows = force_limit_effect(sim, limited_simulator(sim, 50.0), tendons=["finger1_flexor"])
    >>> rows[0]["tension_limited_N"] <= 50.0 < rows[0]["tension_free_N"]
    True
    """
    rest = sim.hand.rest_fingertips()
    names = sim.hand.tendon_names
    unknown = [t for t in (tendons or []) if t not in names]
    if unknown:
        raise ValueError(f"no tendon {unknown[0]!r}; this hand's tendons are {', '.join(names)}")
    rows = []
    for k, name in enumerate(names):
        if tendons is not None and name not in tendons:
            continue
        a = np.zeros(sim.hand.n_tendons)
        a[k] = 1.0
        free, lim = sim.solve(a), limited.solve(a)
        move = lambda r: float(np.linalg.norm(r.fingertips - rest, axis=1).max())
        rows.append({"tendon": name, "tension_free_N": round(float(free.tendon_tensions[k]), 2),
                     "tension_limited_N": round(float(lim.tendon_tensions[k]), 2),
                     "tip_travel_free_mm": round(move(free) * 1e3, 2),
                     "tip_travel_limited_mm": round(move(lim) * 1e3, 2),
                     "converged": bool(free.converged and lim.converged)})
    return rows
