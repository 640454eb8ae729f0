"""A goal-conditioned Gymnasium environment over the simulator, for DDPG + HER.

An episode starts from rest (all tendons slack) and asks for a target pose: the
fingertips of random activations, solved, or a pose drawn from a pool of solved ones
(a training set). Each action changes the activations by up to ``step_size`` per
tendon; the simulator gives the new fingertips, warm-started like dataset generation
from a patchwork of the equilibria this environment has already solved
(:func:`foamlab.datasets.tendon_groups`): on random actions a step took 49 ms from
the previous pose alone and 20 ms once 2,000 equilibria were kept. Every solve is to the full
tolerance: the warm start changes the time, not the answer.
The reward is minus the mean fingertip distance in centimetres, vectorised so that
hindsight experience replay can relabel goals (``compute_reward``).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .datasets import _Reservoir, _solve_warm, tendon_groups

__all__ = ["FoamHandGoalEnv"]


class FoamHandGoalEnv(gym.Env):
    """Goal-conditioned environment: dict observation with ``observation``
    (activations and fingertips), ``achieved_goal`` and ``desired_goal`` (flattened
    fingertips, metres).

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
                 goal_pool=None, seed=None, reservoir_size=20000):
        super().__init__()
        self.sim, self.max_steps, self.step_size = simulator, int(max_steps), float(step_size)
        self.low, self.high = low, high
        n_t, n_g = simulator.hand.n_tendons, 3 * simulator.hand.n_fingers
        self.goal_pool = None if goal_pool is None else np.asarray(goal_pool, float)
        if self.goal_pool is not None and self.goal_pool.shape[1] != n_g:
            raise ValueError(f"goal_pool must be (n, {n_g}) fingertip rows")
        # activations in [0, 1] and fingertips in cm from rest; goals in metres (a hand
        # is a few cm, so +-1 m bounds every reachable pose)
        box = lambda n, r: spaces.Box(-r, r, shape=(n,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box(n_t + n_g, 100.0),
                                              "achieved_goal": box(n_g, 1.0), "desired_goal": box(n_g, 1.0)})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_t,), dtype=np.float32)
        self._rest_tips = simulator.hand.rest_fingertips().ravel()
        self.n_simulations = 0
        self._rng = np.random.default_rng(seed)
        self._reservoir_size = int(reservoir_size)
        self._reservoir = self._rest = None

    def _solve(self, a, x0=None):
        if self._reservoir is None:
            self._reservoir = _Reservoir(self._reservoir_size, *tendon_groups(self.sim))
        self.n_simulations += 1
        res, _ = _solve_warm(self.sim, np.asarray(a, float), self._reservoir, x0, np.inf)
        self._reservoir.add(res)
        return res

    def _rest_pose(self):
        if self._rest is None:
            self._rest = self._solve(np.zeros(self.sim.hand.n_tendons))
        return self._rest

    def _obs(self):
        tips = self._res.fingertips.ravel()
        rel = (tips - self._rest_tips) * 100.0            # cm from rest: well scaled
        return {"observation": np.concatenate([self._a, rel]).astype(np.float32),
                "achieved_goal": tips.astype(np.float32), "desired_goal": self._goal.astype(np.float32)}

    def set_goal(self, goal, start=None):
        """Start an episode toward a given goal (used by DDPGHER.predict)."""
        if start is None:
            self._a, self._res = np.zeros(self.sim.hand.n_tendons), self._rest_pose()
        else:
            self._a = np.asarray(start, float)
            self._res = self._solve(self._a)
        self._goal = np.asarray(goal, float).ravel()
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
        self._a = np.clip(self._a + self.step_size * action, self.low, self.high)
        res = self._solve(self._a, x0=self._res)
        if res.converged:
            self._res = res
        self._t += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        return obs, reward, False, self._t >= self.max_steps, {"converged": res.converged}

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Minus the mean fingertip distance in cm; works on batches of goals."""
        d = np.asarray(achieved_goal, float) - np.asarray(desired_goal, float)
        d = d.reshape(d.shape[:-1] + (-1, 3))
        return -100.0 * np.linalg.norm(d, axis=-1).mean(axis=-1)
