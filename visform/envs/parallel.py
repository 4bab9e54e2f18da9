"""FormationParallelEnv: the formation task as a PettingZoo ParallelEnv, one
agent per robot (``robot_<id>``), over one :class:`FormationEnv`.

Each agent's observation is a flat float64 vector, control-plane units:

    [x, y, phi, v, omega, known,          its estimated pose and rates, 1 if measured
     ex, ey, vdx, vdy,                    its slot's error xi_i - xi_d,i and the slot's velocity
     dx_j, dy_j, known_j  (j != i)]       the other robots' positions relative to it, id order

(unknown quantities are 0 with their `known` flag 0). Its action is its own
[uR, uL] (or its reference velocity, ``action="reference"``); every agent gets
the team's reward. All agents end together: terminated when the formation
has held within tolerance, truncated at the scenario's duration.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from visform.envs.formation import FormationEnv


class FormationParallelEnv(ParallelEnv):
    """Keyword arguments are :class:`FormationEnv`'s (``scenario``, ``plane``,
    ``action``, ``reward``, ``tolerance``, ``hold``, ``duration``, ...)."""

    metadata = {"render_modes": ["rgb_array"], "name": "visform_formation_v0", "render_fps": 30}

    def __init__(self, scenario="paper-sim1", **kwargs):
        self.env = env = FormationEnv(scenario, **kwargs)
        self.render_mode = env.render_mode
        self.metadata = {**self.metadata, "render_fps": env.metadata["render_fps"]}
        s = env.scenario
        self.possible_agents = [f"robot_{r.id}" for r in s.robots]
        self.agents: list[str] = []
        n = s.n
        low, high = env.action_space.low[0], env.action_space.high[0]
        self._action_spaces = {a: spaces.Box(low, high, (2,), np.float64) for a in self.possible_agents}
        size = 10 + 3 * (n - 1)
        self._observation_spaces = {a: spaces.Box(-np.inf, np.inf, (size,), np.float64)
                                    for a in self.possible_agents}
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=int).reshape(n, n - 1)

    def observation_space(self, agent: str):
        return self._observation_spaces[agent]

    def action_space(self, agent: str):
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return self._split(obs), self._infos(info)

    def step(self, actions: dict):
        n = len(self.possible_agents)
        a = np.zeros((n, 2))
        for i, agent in enumerate(self.possible_agents):
            if agent in actions:
                a[i] = actions[agent]
        obs, reward, terminated, truncated, info = self.env.step(a)
        agents = self.agents
        out = (self._split(obs), dict.fromkeys(agents, reward), dict.fromkeys(agents, terminated),
               dict.fromkeys(agents, truncated), self._infos(info))
        if terminated or truncated:
            self.agents = []
        return out

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    def _split(self, obs: dict) -> dict:
        """Each agent's vector from the whole observation, for all robots at once."""
        pose, rates, known = obs["pose"], obs["rates"], obs["known"].astype(np.float64)
        slot = np.where(known[:, None] > 0, pose[:, :2] - obs["desired"], 0.0)
        rel = pose[self._others, :2] - pose[:, None, :2]                        # (n, n-1, 2)
        both = known[self._others] * known[:, None]
        rel = np.concatenate([rel * both[..., None], known[self._others][..., None]], axis=2)
        own = np.column_stack([pose, rates, known, slot, obs["desired_velocity"]])
        flat = np.concatenate([own, rel.reshape(len(pose), -1)], axis=1)
        return {a: flat[i] for i, a in enumerate(self.possible_agents) if a in self.agents}

    def _infos(self, info: dict) -> dict:
        return {a: {"t": info["t"]} for a in self.agents}
