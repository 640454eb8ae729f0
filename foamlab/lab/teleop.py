"""Teleoperation (paper Sec. IV): glove -> mapping -> servos at a fixed rate.

- :func:`teleoperate`: the loop, the virtual hand mirrored beside it (a child process
  solves, a thread draws); it measures the loop rate and our own time.
- :class:`LoopStats`: what a run measured.
- ``python -m foamlab.lab.teleop synthetic --out session.sqlite``: a SYNTHETIC glove
  session made with :func:`foamlab.lab.operator.synthetic_session`.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
import os
import multiprocessing as mp

import numpy as np

from foamlab._util import CommandParser, Pacer
from foamlab.hands import catalogue as hands
from foamlab.lab.operator import synthetic_session
from foamlab.lab.poses import PoseSet
from foamlab.lab.session import Session
from foamlab.sim.simulator import Simulator

__all__ = ["teleoperate", "LoopStats"]


@dataclass
class LoopStats:
    """What a teleoperation run measured. Times in milliseconds."""

    cycles: int = 0
    seconds: float = 0.0
    own_ms: list = field(default_factory=list)       # mapping + servo command, per cycle
    glove_ms: list = field(default_factory=list)     # waiting for the glove record
    latency_ms: list = field(default_factory=list)   # glove polled -> servo command sent
    mirror_frames: int = 0
    late_cycles: int = 0                             # cycles that ended after their tick

    @property
    def rate_hz(self) -> float:
        return self.cycles / self.seconds if self.seconds else 0.0

    def summary(self) -> dict:
        p = lambda v, q: float(np.percentile(v, q)) if v else float("nan")
        return {"cycles": self.cycles, "rate_hz": self.rate_hz,
                "own_ms_median": p(self.own_ms, 50), "own_ms_p99": p(self.own_ms, 99),
                "glove_ms_median": p(self.glove_ms, 50), "latency_ms_median": p(self.latency_ms, 50),
                "latency_ms_p99": p(self.latency_ms, 99), "mirror_frames": self.mirror_frames,
                "late_cycles": self.late_cycles}


def _mirror_worker(hand, options, conn):
    """Child process: solve the latest activations it is sent, send back positions.
    It runs at low priority: on a busy machine the control loop comes first."""
    try:
        os.nice(10)
    except (AttributeError, OSError):
        pass

    sim = Simulator(hand, **options)
    prev = sim.solve(np.zeros(hand.n_tendons))     # compiles and warms up before the loop
    conn.send("ready")
    while True:
        a = conn.recv()
        while conn.poll():                  # only the newest request matters
            a = conn.recv()
        if a is None:
            return
        res = sim.solve(a, x0=prev)
        prev = res if res.converged else None
        conn.send((res.x, res.tendon_tensions, res.converged))


class _Mirror(threading.Thread):
    """The virtual hand beside the control loop: a child process solves the latest
    commanded activations (stale ones are dropped) and this thread draws them.
    The solver runs in another process because it would otherwise hold Python's
    GIL for milliseconds at a time and slow the loop (and in-process emulators)."""

    def __init__(self, simulator, scene):
        super().__init__(daemon=True)
        self.scene, self.frames, self.error = scene, 0, None
        ctx = mp.get_context("spawn")        # no fork: the loop process has threads
        self._conn, child = ctx.Pipe()
        options = {"material": simulator.material, "tendon_stiffness": simulator.tendon_stiffness,
                   "pin_stiffness": simulator.pin_stiffness, "gravity": simulator.gravity,
                   "force_tol": simulator.force_tol}
        self._proc = ctx.Process(target=_mirror_worker, args=(simulator.hand, options, child), daemon=True)
        self._proc.start()
        # wait until the solver is up, so its start-up does not slow the loop's first cycles
        if not self._conn.poll(120.0) or self._conn.recv() != "ready":
            self._proc.terminate()
            raise RuntimeError("the virtual hand's solver process did not start")
        self._halt = threading.Event()
        self._latest = None
        self._lock = threading.Lock()

    def request(self, a):
        with self._lock:
            self._latest = np.array(a)

    def run(self):
        while not self._halt.is_set():
            with self._lock:
                a, self._latest = self._latest, None
            if a is None:
                time.sleep(0.002)
                continue
            try:
                self._conn.send(a)
                waited = 0.0
                while not self._conn.poll(0.1):
                    waited += 0.1
                    if not self._proc.is_alive() or waited > 60.0:
                        raise RuntimeError(f"the virtual hand's solver process stopped "
                                           f"(exit code {self._proc.exitcode})")
                x, tensions, _ = self._conn.recv()
                if self.scene is not None:
                    self.scene.update(x, tensions)
                self.frames += 1
            except Exception as err:              # shown after the loop, never kills it
                self.error = err
                return

    def stop(self):
        self._halt.set()
        self.join(timeout=30.0)
        try:
            self._conn.send(None)
        except Exception:
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()


def teleoperate(glove, mapping, servos=None, simulator=None, scene=None, duration=None, cycles=None,
                rate_hz=100.0, on_cycle=None, stop=None) -> LoopStats:
    """Glove -> mapping -> servos at ``rate_hz`` for ``duration`` seconds or ``cycles``
    cycles (or until ``stop()`` returns True), the virtual hand (``simulator`` and
    ``scene``) mirrored in a background thread. The tendons are released at the end,
    however it ends. A cycle that runs late is caught up (see :class:`foamlab._util.Pacer`),
    so a busy machine costs late cycles, not rate, unless it falls behind by over 5
    periods. Returns :class:`LoopStats`."""
    if duration is None and cycles is None and stop is None:
        raise ValueError("give duration, cycles or stop, or the loop would never end")
    if glove.calibration is None:
        raise ValueError("the glove is not calibrated: the mapping needs joint angles")
    pacer = Pacer(rate_hz)                         # checks rate_hz before anything starts
    stats = LoopStats()
    mirror = _Mirror(simulator, scene) if simulator is not None else None
    if mirror is not None:
        mirror.start()
    t_start = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            if (duration is not None and now - t_start >= duration) or \
                    (cycles is not None and stats.cycles >= cycles) or (stop is not None and stop()):
                break
            t0 = time.perf_counter()
            rec = glove.record()
            t1 = time.perf_counter()
            a = mapping.predict(rec.angles[None])[0]
            if servos is not None:
                a = servos.set_activations(a)
            t2 = time.perf_counter()
            if mirror is not None:
                mirror.request(a)
            stats.glove_ms.append(1e3 * (t1 - t0))
            stats.own_ms.append(1e3 * (t2 - t1))
            stats.latency_ms.append(1e3 * (t2 - t0))
            stats.cycles += 1
            if on_cycle is not None:
                on_cycle(stats, a)
            pacer.wait()
    finally:
        stats.seconds = time.monotonic() - t_start
        stats.late_cycles = pacer.late
        if servos is not None:
            servos.release()
        if mirror is not None:
            mirror.stop()
            stats.mirror_frames = mirror.frames
            if mirror.error is not None:
                raise RuntimeError(f"the virtual hand stopped: {mirror.error}") from mirror.error
    return stats


def main(argv=None):
    parser = CommandParser(prog="foamlab lab",
                           description="Lab-bench sessions (synthetic ones included).")
    sub = parser.add_subparsers(dest="command", required=True)
    syn = sub.add_parser("synthetic", help="make a SYNTHETIC glove session with the virtual operator")
    syn.add_argument("--out", required=True, help="session file to write (.sqlite)")
    syn.add_argument("--hand", default="four_finger")
    syn.add_argument("--poses", type=int, default=120)
    syn.add_argument("--repetitions", type=int, default=5)
    syn.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    out = Path(args.out)
    if out.exists():
        parser.error(f"{out} exists; choose a new file")
    try:
        names = getattr(hands, args.hand)().tendon_names
    except AttributeError:
        parser.error(f"unknown hand {args.hand!r}")
    try:
        poses = PoseSet.paper_default(names, n=args.poses, seed=args.seed)
    except ValueError as err:
        parser.error(f"--poses: {err}")
    if args.repetitions < 1:
        parser.error(f"--repetitions must be a whole number >= 1, got {args.repetitions}")
    work = out.with_name(out.stem + ".work.sqlite")
    session = synthetic_session(work, names, poses, repetitions=args.repetitions, seed=args.seed)
    session.archive(out)
    session.close()
    for suffix in ("", "-wal", "-shm"):
        Path(str(work) + suffix).unlink(missing_ok=True)
    d = Session(out, readonly=True).arrays()
    print(f"wrote {out}: {len(d['pose_id'])} SYNTHETIC recordings of {len(np.unique(d['pose_id']))} poses")


if __name__ == "__main__":
    main()
