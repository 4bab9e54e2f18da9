"""The formation task as standard learning environments (``pip install 'visform[envs]'``):

- ``visform/Formation-v0``: :class:`FormationEnv` on the world plane (ideal
  sensing, metres; default scenario ``paper-sim1``);
- ``visform/FormationCamera-v0``: the camera in the loop (the observation
  comes from the tracker and filters, pixels; default ``paper-experiment``);
- :class:`FormationParallelEnv`: the same task as a PettingZoo ParallelEnv,
  one agent per robot.

Importing this package registers both ids with Gymnasium::

    import gymnasium as gym
    import visform.envs
    env = gym.make("visform/Formation-v0", scenario="paper-sim3")
"""

from __future__ import annotations

try:
    import gymnasium
    import pettingzoo  # noqa: F401
except ImportError as exc:   # one clear line instead of a missing-module traceback
    raise ImportError(f"visform.envs needs Gymnasium and PettingZoo ({exc.name} is missing): "
                      "pip install 'visform[envs]'") from None

from visform.envs.formation import FormationEnv, RewardSpec, SeedPolicy, record_episode
from visform.envs.parallel import FormationParallelEnv

__all__ = ["FormationEnv", "FormationParallelEnv", "RewardSpec", "SeedPolicy", "record_episode"]

for _id, _plane, _scenario in (("visform/Formation-v0", "world", "paper-sim1"),
                               ("visform/FormationCamera-v0", "image", "paper-experiment")):
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point="visform.envs.formation:FormationEnv",
                           kwargs={"scenario": _scenario, "plane": _plane})
