"""World stage: the pymunk arena and differential-drive robots whose motors obey
seed eq. (6). In: left/right voltages (n, 2). Out: true poses (n, 3) in metres
and radians. The only package that imports pymunk.

``World(robots, arena, physics_dt, geometry, seed)`` (or ``World.from_scenario``)
builds a top-down Space without gravity: one dynamic box per robot
(``geometry.body_length`` x ``body_width``, mass ``ROBOT_MASS`` = 0.3 kg, moment
of a uniform box, ``robot_moment``), static walls whose inner faces lie on the
arena bounds, contacts left to pymunk.  ``step(voltages, duration)`` holds
[uR, uL] over whole physics steps; ``step_to(voltages, t)`` up to the physics
step nearest to t, for control periods such as 1/30 s.  Each physics step
advances the forward speed and yaw rate by an exact zero-order-hold step of
both lags of eq. (6) (``motors.lag_coefficients``) and drops any sideways
velocity; stretches where nothing can touch are advanced in closed form
without stepping pymunk (free flight, equal to round-off; ``free_flight=False``
turns it off).  ``poses``, ``velocities`` and ``time`` read the truth; ``push`` and
``set_motor`` inject faults.  Same inputs, same trajectory, to the bit."""

from visform.world.motors import lag_coefficients
from visform.world.space import ROBOT_MASS, World, footprint, robot_moment

__all__ = ["World", "ROBOT_MASS", "robot_moment", "footprint", "lag_coefficients"]
