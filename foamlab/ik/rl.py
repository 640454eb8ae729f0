"""A goal-conditioned Gymnasium environment over the simulator, for DDPG + HER.

An episode starts from rest (all tendons slack) and asks for a target pose: the
fingertips of random activations, solved, or a pose drawn from a pool of solved ones
(a training set). Each action changes the activations by up to ``step_size`` per
tendon; the simulator gives the new fingertips, warm-started like dataset generation
from a patchwork of the equilibria this environment has already solved
(:func:`foamlab.sim.warmstart.tendon_groups`): on random actions a step took 49 ms from
the previous pose alone and 20 ms once 2,000 equilibria were kept. Every solve is to the full
tolerance: the warm start changes the time, not the answer.
The reward is minus the mean fingertip distance in centimetres, vectorised so that
hindsight experience replay can relabel goals (``compute_reward``); each step's
``info["is_success"]`` says whether that distance is within ``success_cm``.

Importing this module registers the environment with Gymnasium as :data:`ENV_ID`, so
``gymnasium.make("foamlab/FoamHandGoal-v0", simulator=sim)`` makes one (wrapped in
Gymnasium's usual checks; ``.unwrapped`` is the :class:`FoamHandGoalEnv`).

Example
-------
>>> import gymnasium, foamlab
>>> env = gymnasium.make(ENV_ID, simulator=foamlab.Simulator(foamlab.hands.four_finger()), seed=0)
>>> obs, _ = env.reset(seed=0)
>>> _ = env.unwrapped.set_goal(env.unwrapped.sim.hand.rest_fingertips())   # the goal is the rest pose
>>> obs, reward, terminated, truncated, info = env.step(np.zeros(10))   # so staying put succeeds
>>> info["is_success"], -reward < 0.01                 # within 0.1 mm (gravity sags the rest pose)
(True, True)
"""
from __future__ import annotations

import pickle
import random
import shutil
from pathlib import Path
import json

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from foamlab.sim.warmstart import Reservoir, solve_warm, tendon_groups

__all__ = ["FoamHandGoalEnv", "save_training", "load_training", "save_policy", "read_policy", "policy_on",
           "GOAL_UNITS", "ACTIONS", "ENV_ID"]

#: the environment's Gymnasium id (registered when this module is imported)
ENV_ID = "foamlab/FoamHandGoal-v0"

#: goal coordinates: absolute metres (the paper leaves this open), or centimetres from
#: the rest pose (the observation's scaling)
GOAL_UNITS = ("m", "cm_from_rest")
#: actions: activation changes of up to step_size, or the activations themselves
ACTIONS = ("delta", "absolute")


class FoamHandGoalEnv(gym.Env):
    """Goal-conditioned environment: dict observation with ``observation``
    (activations and fingertips), ``achieved_goal`` and ``desired_goal`` (flattened
    fingertips: absolute, in metres with ``goal_units="m"``; in centimetres from the
    rest pose with ``goal_units="cm_from_rest"``, scaled like the observation).
    :meth:`set_goal` and ``goal_pool`` take fingertips in metres either way.

    ``action="delta"`` (default): each action changes the activations by up to
    ``step_size`` per tendon; ``action="absolute"``: an action in [-1, 1] is mapped
    onto [low, high] and sets the activations outright.

    ``success_cm``: a step whose mean fingertip distance from the goal is within this
    many centimetres reports ``info["is_success"] = True`` (Gymnasium's and
    stable-baselines3's convention; the episode goes on to ``max_steps`` either way).

    ``n_simulations`` counts the samples that put reinforcement learning on the same
    axis as the supervised learners: every simulator solve, and every goal drawn from
    ``goal_pool`` (each is a pose somebody solved). The rest pose every episode starts
    from is solved once and counted once.

    Example
    -------
    >>> import foamlab, numpy as np
    >>> env = FoamHandGoalEnv(foamlab.Simulator(foamlab.hands.four_finger()), seed=0)
    >>> obs, _ = env.reset()
    >>> obs, reward, _, _, _ = env.step(np.full(10, 0.5))
    >>> env.n_simulations, reward < 0
    (3, True)
    """

    metadata = {"render_modes": []}

    def __init__(self, simulator, max_steps=5, step_size=0.25, low=0.0, high=1.0,
                 goal_pool=None, seed=None, reservoir_size=20000, goal_units="m", action="delta",
                 success_cm=0.5):
        super().__init__()
        if isinstance(success_cm, bool) or not isinstance(success_cm, (int, float, np.integer, np.floating)):
            raise TypeError(f"success_cm must be a number of centimetres, got {type(success_cm).__name__}")
        if not (np.isfinite(success_cm) and success_cm >= 0):
            raise ValueError(f"success_cm must be a distance in cm >= 0, got {success_cm!r}")
        self.success_cm = float(success_cm)
        self.sim, self.max_steps, self.step_size = simulator, int(max_steps), float(step_size)
        self.low, self.high = low, high
        if goal_units not in GOAL_UNITS:
            raise ValueError(f"goal_units must be one of {', '.join(GOAL_UNITS)}, got {goal_units!r}")
        if action not in ACTIONS:
            raise ValueError(f"action must be one of {', '.join(ACTIONS)}, got {action!r}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps!r}")
        self.goal_units, self.action = goal_units, action
        n_t, n_g = simulator.hand.n_tendons, 3 * simulator.hand.n_fingers
        self.goal_pool = None if goal_pool is None else np.asarray(goal_pool, float)
        if self.goal_pool is not None and self.goal_pool.shape[1] != n_g:
            raise ValueError(f"goal_pool must be (n, {n_g}) fingertip rows")
        # activations in [0, 1] and fingertips in cm from rest; goals in metres (a hand
        # is a few cm, so +-1 m bounds every reachable pose)
        box = lambda n, r: spaces.Box(-r, r, shape=(n,), dtype=np.float32)
        g = 1.0 if goal_units == "m" else 100.0
        self.observation_space = spaces.Dict({"observation": box(n_t + n_g, 100.0),
                                              "achieved_goal": box(n_g, g), "desired_goal": box(n_g, g)})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_t,), dtype=np.float32)
        self._rest_tips = simulator.hand.rest_fingertips().ravel()
        self.n_simulations = 0
        self._rng = np.random.default_rng(seed)
        self._reservoir_size = int(reservoir_size)
        self._reservoir = self._rest = None

    def _new_reservoir(self):
        return Reservoir(self._reservoir_size, *tendon_groups(self.sim))

    def _solve(self, a, x0=None):
        if self._reservoir is None:
            self._reservoir = self._new_reservoir()
        self.n_simulations += 1
        res, _ = solve_warm(self.sim, np.asarray(a, float), self._reservoir, x0, np.inf)
        self._reservoir.add(res)
        return res

    def _rest_pose(self):
        if self._rest is None:
            self._rest = self._solve(np.zeros(self.sim.hand.n_tendons))
        return self._rest

    def _goal_of(self, tips):
        """Fingertips (m) in this environment's goal units."""
        tips = np.asarray(tips, float)
        return tips if self.goal_units == "m" else (tips - self._rest_tips) * 100.0

    def _obs(self):
        tips = self._res.fingertips.ravel()
        rel = (tips - self._rest_tips) * 100.0            # cm from rest: well scaled
        return {"observation": np.concatenate([self._a, rel]).astype(np.float32),
                "achieved_goal": self._goal_of(tips).astype(np.float32),
                "desired_goal": self._goal.astype(np.float32)}

    def set_goal(self, goal, start=None):
        """Start an episode toward a given goal (used by DDPGHER.predict)."""
        if start is None:
            self._a, self._res = np.zeros(self.sim.hand.n_tendons), self._rest_pose()
        else:
            self._a = np.asarray(start, float)
            self._res = self._solve(self._a)
        self._goal = self._goal_of(np.asarray(goal, float).ravel())
        self._t = 0
        return self._obs()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            # a seeded reset starts afresh: no kept equilibria, rest solved again, so the
            # same seed and actions give bit-identical steps (gymnasium's check)
            self._rng = np.random.default_rng(seed)
            self._reservoir = self._rest = None
        n_t = self.sim.hand.n_tendons
        if self.goal_pool is not None:
            goal = self.goal_pool[self._rng.integers(len(self.goal_pool))]
            self.n_simulations += 1
        else:
            goal = self._solve(self._rng.uniform(self.low, self.high, n_t)).fingertips.ravel()
        return self.set_goal(goal), {}

    def step(self, action):
        action = np.clip(np.asarray(action, float), -1.0, 1.0)
        if self.action == "delta":
            self._a = np.clip(self._a + self.step_size * action, self.low, self.high)
        else:
            self._a = self.low + 0.5 * (action + 1.0) * (self.high - self.low)
        res = self._solve(self._a, x0=self._res)
        if res.converged:
            self._res = res
        self._t += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        info = {"converged": res.converged, "is_success": bool(-reward <= self.success_cm)}
        return obs, reward, False, self._t >= self.max_steps, info

    def get_state(self) -> dict:
        """Everything a continued run needs from this environment: its random state,
        the kept equilibria, the episode so far and the simulation count (picklable).
        With :meth:`set_state` on a new environment (and ``Simulator.forget`` on the
        old one's simulator) both go on bit for bit alike.

        Example
        -------
        >>> import foamlab, numpy as np
        >>> sim = foamlab.Simulator(foamlab.hands.four_finger())
        >>> env = FoamHandGoalEnv(sim, seed=0)
        >>> _ = env.reset()
        >>> twin = FoamHandGoalEnv(sim.copy())
        >>> twin.set_state(env.get_state())
        >>> sim.forget()
        >>> a, b = env.step(np.full(10, 0.5)), twin.step(np.full(10, 0.5))
        >>> bool(np.array_equal(a[0]["achieved_goal"], b[0]["achieved_goal"]))
        True
        """
        r = self._reservoir
        kept = None if r is None else {"count": r.count, "next": r._next,
                                       "keys": r.keys[:r.count].copy(), "X": r.X[:r.count].copy()}
        episode = {k: getattr(self, k, None) for k in ("_a", "_res", "_goal", "_t")}
        return {"rng": self._rng.bit_generator.state, "n_simulations": self.n_simulations,
                "reservoir": kept, "rest": self._rest, "episode": episode}

    def set_state(self, state: dict):
        """Continue from :meth:`get_state` of an environment on the same hand (this
        environment's simulator forgets its solver state)."""
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = state["rng"]
        self.n_simulations, self._rest = state["n_simulations"], state["rest"]
        self._reservoir = None
        kept = state["reservoir"]
        if kept is not None:
            self._reservoir = r = self._new_reservoir()
            if kept["X"].shape[1:] != r.X.shape[1:] or len(kept["X"]) > r.size:
                raise ValueError(f"the saved environment state is of another hand or reservoir size "
                                 f"({kept['X'].shape[1]} nodes, {len(kept['X'])} kept; this environment: "
                                 f"{r.X.shape[1]} nodes, up to {r.size})")
            r.keys[:kept["count"]], r.X[:kept["count"]] = kept["keys"], kept["X"]
            r.count, r._next = kept["count"], kept["next"]
        for k, v in state["episode"].items():
            setattr(self, k, v)
        self.sim.forget()               # tendon_groups solved on it

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Minus the mean fingertip distance in cm; works on batches of goals."""
        d = np.asarray(achieved_goal, float) - np.asarray(desired_goal, float)
        d = d.reshape(d.shape[:-1] + (-1, 3))
        to_cm = 100.0 if self.goal_units == "m" else 1.0
        return -to_cm * np.linalg.norm(d, axis=-1).mean(axis=-1)


if ENV_ID not in gym.registry:           # once, however often the module is reloaded
    gym.register(id=ENV_ID, entry_point=FoamHandGoalEnv)


# ------------------------------------------------------------ resumable training
TRAINING_FORMAT = "foamlab-ddpg-her-training"
_MONITOR_STATE = ("rewards", "needs_reset", "episode_returns", "episode_lengths", "episode_times",
                  "total_steps")


def _saved_steps(folder):
    folder = Path(folder)
    found = [(int(p.name[5:]), p) for p in folder.glob("step-*") if p.name[5:].isdigit()] \
        if folder.is_dir() else []
    return sorted(found)


def _buffer_state(buf):
    """The filled part of a (HER) replay buffer: every array indexed by buffer slot,
    cut to the slots in use, plus the write position (a full pickle would write all
    ``buffer_size`` slots, a million by default)."""
    n = buf.buffer_size if buf.full else buf.pos
    out = {"pos": buf.pos, "full": buf.full}
    for name, value in vars(buf).items():
        if isinstance(value, np.ndarray) and value.ndim and len(value) == buf.buffer_size:
            out[name] = value[:n].copy()
        elif isinstance(value, dict) and value and all(
                isinstance(v, np.ndarray) and v.ndim and len(v) == buf.buffer_size for v in value.values()):
            out[name] = {k: v[:n].copy() for k, v in value.items()}
        elif name == "_current_ep_start":
            out[name] = np.array(value)
    return out


def _restore_buffer(buf, state):
    for name, value in state.items():
        held = getattr(buf, name, None)
        if isinstance(value, dict):
            for k, v in value.items():
                held[k][:len(v)] = v
        elif name != "_current_ep_start" and isinstance(held, np.ndarray) and held.ndim \
                and len(held) == buf.buffer_size:
            held[:len(value)] = value
        else:
            setattr(buf, name, value)


def _monitor(model):
    from stable_baselines3.common.monitor import Monitor

    env = model.get_env().envs[0]
    return env if isinstance(env, Monitor) else None


def save_training(model, env, folder, steps, key):
    """Save a DDPG + HER run after ``steps`` environment steps so that
    :func:`load_training` can continue it bit for bit: the model (policy, target
    networks, optimisers, counters, last observation), the filled part of the replay
    buffer, the environment's state (:meth:`FoamHandGoalEnv.get_state`) and every
    random generator the run draws from. ``key`` (any picklable value, e.g. the
    run's parameters) must match at loading. The folder keeps one state per run:
    older ones are removed once the new one is complete, so an interruption while
    saving leaves the previous state intact. On the four-finger hand a state takes
    ~300 MB, most of it the environment's kept equilibria.

    Example
    -------
    See :class:`foamlab.ik.learners.DDPGHER` (``save_dir``), which calls this at each
    checkpoint.
    """
    import torch

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    partial = folder / f".step-{steps:09d}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    model.save(partial / "model.zip")
    monitor = _monitor(model)
    rngs = {"numpy": np.random.get_state(), "python": random.getstate(), "torch": torch.get_rng_state(),
            "action_space": model.action_space.np_random.bit_generator.state}
    if torch.cuda.is_available():
        rngs["cuda"] = torch.cuda.get_rng_state_all()
    state = {"format": TRAINING_FORMAT, "version": 1, "steps": int(steps), "key": key,
             "env": env.get_state(), "buffer": _buffer_state(model.replay_buffer), "random": rngs,
             "monitor": None if monitor is None else {k: getattr(monitor, k) for k in _MONITOR_STATE}}
    with open(partial / "state.pkl", "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
    final = folder / f"step-{steps:09d}"
    shutil.rmtree(final, ignore_errors=True)
    partial.rename(final)
    for old_steps, old in _saved_steps(folder):
        if old_steps < steps:               # a later one stays: it may be of use to a rerun
            shutil.rmtree(old)
    return final


def load_training(folder, env, key, max_steps):
    """Continue a run saved by :func:`save_training`: returns ``(model, steps)`` for the
    latest state in ``folder`` saved at or before ``max_steps``, on ``env`` (a new
    :class:`FoamHandGoalEnv` on the same hand), or None if there is none. Raises
    ValueError if the folder holds a run of another ``key``."""
    import torch
    from stable_baselines3 import DDPG

    found = [(s, p) for s, p in _saved_steps(folder) if (p / "state.pkl").exists()]
    for steps, path in reversed(found):
        with open(path / "state.pkl", "rb") as f:
            state = pickle.load(f)
        if state.get("format") != TRAINING_FORMAT:
            raise ValueError(f"{path} is not a saved DDPG + HER run")
        if state["key"] != key:
            raise ValueError(f"{folder} holds the training state of another run (other parameters, "
                             f"hand or goals): give another save folder, or delete it to train afresh")
        if steps > max_steps:
            continue
        model = DDPG.load(path / "model.zip", env=env, force_reset=False)
        _restore_buffer(model.replay_buffer, state["buffer"])
        venv = model.get_env()
        if hasattr(venv, "_reset_seeds"):
            venv._reset_seeds()             # load seeded the next reset; the saved run had used its seed
        monitor = _monitor(model)
        if monitor is not None and state["monitor"] is not None:
            for k, v in state["monitor"].items():
                setattr(monitor, k, v)
        env.set_state(state["env"])
        rngs = state["random"]
        np.random.set_state(rngs["numpy"])
        random.setstate(rngs["python"])
        torch.set_rng_state(rngs["torch"])
        model.action_space.np_random.bit_generator.state = rngs["action_space"]
        if "cuda" in rngs and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rngs["cuda"])
        return model, steps
    return None


# ------------------------------------------------------------ trained policies
POLICY_FORMAT = "foamlab-ddpg-her-policy"


def save_policy(actor, path, header):
    """Save a trained DDPG actor (the network ``predict`` acts with: a few hundred
    kB, where a training state takes ~300 MB) and ``header`` (a JSON-able dict: what
    it was trained with) to an ``.npz`` file, written whole or not at all.

    Example
    -------
    See :meth:`foamlab.ik.learners.DDPGHER.save_policy`, which calls this.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"actor/{k}": v.detach().cpu().numpy() for k, v in actor.state_dict().items()}
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as f:
        np.savez_compressed(f, header=np.array(json.dumps({"format": POLICY_FORMAT, "version": 1, **header})),
                            **arrays)
    partial.replace(path)
    return path


def read_policy(path):
    """``(header, actor_weights)`` of a file written by :func:`save_policy`; a file
    that is not one is refused with the reason."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no DDPG + HER policy file at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            weights = {k[len("actor/"):]: torch.from_numpy(z[k]) for k in z.files if k.startswith("actor/")}
    except (KeyError, ValueError, OSError) as err:
        raise ValueError(f"{path} is not a DDPG + HER policy file ({err})") from None
    if header.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a DDPG + HER policy file (format {header.get('format')!r})")
    return header, weights


def layer_sizes(net_arch):
    """``net_arch`` as plain ints (JSON-able, what stable-baselines3 takes); None stays
    None (stable-baselines3's default layers).

    Example
    -------
    >>> import numpy as np
    >>> layer_sizes(np.array([64, 64])), layer_sizes(None)
    ([64, 64], None)
    """
    return None if net_arch is None else [int(n) for n in net_arch]


def policy_on(env, weights, net_arch=None):
    """stable-baselines3's DDPG policy for ``env`` with the actor ``weights`` of
    :func:`read_policy` (the critics stay untrained: acting needs only the actor)."""
    from stable_baselines3.td3.policies import MultiInputPolicy

    policy = MultiInputPolicy(env.observation_space, env.action_space, lambda _: 0.0,
                              net_arch=layer_sizes(net_arch), n_critics=1)
    try:
        policy.actor.load_state_dict(weights)
    except RuntimeError as err:
        raise ValueError(f"the policy's actor does not fit this hand's environment: {err}") from None
    policy.set_training_mode(False)
    return policy
