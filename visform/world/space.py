"""The pymunk arena: a top-down Space without gravity, static walls on the
arena bounds, one dynamic box body per robot driven by seed eq. (6)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pymunk
from numpy.typing import NDArray
from pymunk import batch

from visform.common.angles import wrap_angle
from visform.common.errors import InputError
from visform.common.neighbours import pairs_within
from visform.common.specs import MarkerGeometry, MotorModel, ObstacleSpec, RobotSpec
from visform.common.types import Poses, Twists, Voltages

if TYPE_CHECKING:   # the world is built from a scenario but never imports that layer
    from visform.sim.scenario import Scenario

from visform.world.motors import common_differential, lag_coefficients


ROBOT_MASS = 0.3        # kg: a small two-wheeled lab robot with its battery
WALL_RADIUS = 0.05      # m: walls are 0.1 m thick, their inner faces on the arena bounds
FRICTION = 0.5          # Coulomb coefficient, robot-robot and robot-wall contacts
COLLISION_SLOP = 2e-4   # m of overlap pymunk tolerates (its default 0.1 assumes pixels)
OVERLAP_FIX = 0.1       # fraction of overlap pushed out per physics step (pymunk's default per 1/60 s frame)
FLIGHT_STEPS = 32       # physics steps at most per free-flight check (a 30 fps frame is 16-17)
FLIGHT_MARGIN = 1e-3    # m kept clear, beyond the bounding circles and their travel, to fly freely
FLIGHT_BACKOFF = 8      # stretches at most between checks while something could touch
FLIGHT_SKIN = 0.05      # m: the neighbour list's reach beyond two bounding circles and margins

_GET = batch.BodyFields.ANGLE | batch.BodyFields.VELOCITY | batch.BodyFields.ANGULAR_VELOCITY
_SET = batch.BodyFields.VELOCITY | batch.BodyFields.ANGULAR_VELOCITY
_POSE = batch.BodyFields.POSITION | batch.BodyFields.ANGLE
_STATE = _POSE | _SET
ROBOT, WALL, OBSTACLE = 1, 2, 3   # pymunk collision types: contacts of each kind are counted


def robot_moment(geometry: MarkerGeometry, mass: float = ROBOT_MASS) -> float:
    """Moment of inertia (kg m^2) of a uniform box body_length x body_width:
    m (l^2 + w^2) / 12 (2.46e-4 kg m^2 for the default 0.3 kg, 75 x 65 mm)."""
    return pymunk.moment_for_box(mass, (geometry.body_length, geometry.body_width))


def footprint(poses: Poses, geometry: MarkerGeometry) -> NDArray[np.float64]:
    """Corners (n, 4, 2) of each robot's body box, world metres."""
    hl, hw = geometry.body_length / 2.0, geometry.body_width / 2.0
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)   # (n, 2, 2)
    return poses[:, None, :2] + local @ rot.transpose(0, 2, 1)


class World:
    """Robots on a floor. ``step`` holds voltages over whole physics steps.

    Each physics step, for all robots at once (pymunk's batch API, no per-body
    Python callback): read the heading and the body's velocity, which includes
    the last step's collision impulses and any ``push``; keep its component
    along the heading as v and drop the lateral one (the wheels do not slip
    sideways); advance v and omega exactly by one ZOH step of eq. (6); write
    them back; let pymunk integrate positions and resolve contacts.

    The forward speed is carried as a state, so that turning does not shave
    it (re-projecting the world velocity on the new heading every step would
    cost a factor cos(omega dt) per step); only the change pymunk made to the
    velocity since it was written (contacts, pushes) is projected.  In free
    motion v and omega are therefore exact at every step instant.

    Free flight: when no body can touch another, a wall or an obstacle over
    the coming stretch of at most FLIGHT_STEPS steps (see ``_may_touch``),
    pymunk is not stepped: the stretch is advanced in closed form for all
    robots and steps at once and the end state written back to the bodies.
    It computes what pymunk's steps do without contacts (the ZOH recurrence
    in closed form; positions and angles summed in the order pymunk adds
    them), equal to round-off (1e-15 relative). ``free_flight=False`` steps
    pymunk always; ``free_steps`` counts the steps flown.

    The world draws no random numbers (pymunk is deterministic for a given
    order of operations); ``seed`` is kept for the run's record."""

    def __init__(self, robots: Sequence[RobotSpec], arena: NDArray[np.float64],
                 physics_dt: float, geometry: MarkerGeometry, seed: int = 0, *,
                 where: str = "world", obstacles: Sequence[ObstacleSpec] = (), free_flight: bool = True):
        arena = np.asarray(arena, dtype=float)
        if not (len(robots) >= 1 and arena.shape == (4,) and np.all(np.isfinite(arena))
                and arena[0] < arena[1] and arena[2] < arena[3]):
            raise ValueError("World: need >= 1 robot and arena [xmin, xmax, ymin, ymax], min < max")
        if not (math.isfinite(physics_dt) and physics_dt > 0):
            raise ValueError(f"World: physics_dt must be positive, got {physics_dt!r}")
        start = np.array([r.pose for r in robots], dtype=float).reshape(-1, 3)
        _check_inside(start, [r.id for r in robots], arena, geometry, where)

        self.n = len(robots)
        self.ids = tuple(r.id for r in robots)
        self.arena = arena
        self.physics_dt = float(physics_dt)
        self.geometry = geometry
        self.seed = seed
        self.motors = [r.motor for r in robots]
        self._lags = lag_coefficients(self.motors, self.physics_dt)
        self._steps = 0

        self._space, self._bodies = space, bodies = _build_space(start, arena, geometry, self.physics_dt)
        self.obstacles = tuple(obstacles)
        space.add(*_obstacle_shapes(space.static_body, self.obstacles))
        self.contacts = {"robot_robot": 0, "robot_obstacle": 0, "robot_wall": 0}
        for kind, other in (("robot_robot", ROBOT), ("robot_obstacle", OBSTACLE), ("robot_wall", WALL)):
            space.on_collision(ROBOT, other, begin=self._count, data=kind)

        # pymunk's batch records follow its body order: dynamic bodies as added, then static.
        ids = batch.Buffer()
        batch.get_space_bodies(space, batch.BodyFields.BODY_ID, ids)
        order = list(memoryview(ids.int_buf()).cast("P"))
        if order[:self.n] != [b.id for b in bodies]:
            raise RuntimeError("pymunk batch order differs from the order robots were added")
        get_layout = batch.get_body_layout(_GET)
        set_layout = batch.get_body_layout(_SET)
        self._get_cols = [get_layout[f][0] for f in
                          (batch.BodyFields.ANGLE, batch.BodyFields.VELOCITY,
                           batch.BodyFields.ANGULAR_VELOCITY)]
        self._get_stride = get_layout.float_stride
        self._get = batch.Buffer()
        pose_layout = batch.get_body_layout(_POSE)
        self._pose_cols = (pose_layout[batch.BodyFields.ANGLE][0], pose_layout[batch.BodyFields.POSITION][0])
        self._pose_stride = pose_layout.float_stride
        self._pose_buf = batch.Buffer()
        # What we last wrote: (records, 3) velocity x, y and angular velocity, rows
        # beyond n belong to static bodies and stay zero.  Exported once to pymunk.
        self._written = np.zeros((len(order), set_layout.float_stride))
        self._set = batch.Buffer()
        self._set.set_float_buf(self._written)
        vcol, wcol = set_layout[batch.BodyFields.VELOCITY][0], set_layout[batch.BodyFields.ANGULAR_VELOCITY][0]
        self._wx = self._written[:self.n, vcol]
        self._wy = self._written[:self.n, vcol + 1]
        self._ww = self._written[:self.n, wcol]
        self._written_cols = [vcol, vcol + 1, wcol]
        self._v = np.zeros(self.n)        # forward speed state, m/s
        self._c = np.empty(self.n)        # scratch: cos, sin of heading, products
        self._s = np.empty(self.n)
        self._tmp = np.empty(self.n)
        self._poses_step = -1             # the physics step `_poses` was read at
        self._poses: Poses = np.empty((self.n, 3))

        self.free_flight = free_flight
        state_layout = batch.get_body_layout(_STATE)
        self._state_cols = tuple(state_layout[f][0] for f in
                                 (batch.BodyFields.POSITION, batch.BodyFields.ANGLE,
                                  batch.BodyFields.VELOCITY, batch.BodyFields.ANGULAR_VELOCITY))
        self._state_get = batch.Buffer()
        batch.get_space_bodies(space, _STATE, self._state_get)
        self._state = np.frombuffer(self._state_get.float_buf(), dtype=np.float64).reshape(
            len(order), state_layout.float_stride).copy()        # every record, static ones too
        self._state_set = batch.Buffer()
        self._state_set.set_float_buf(self._state)
        self._radius = math.hypot(geometry.body_length, geometry.body_width) / 2.0   # bounding circle
        hl, hw = geometry.body_length / 2.0, geometry.body_width / 2.0
        self._extents = np.array([[hl, hw], [hw, hl]])   # |cos|, |sin| @ this: a box's half-extents in x, y
        self._obstacle_circles = _bounding_circles(self.obstacles)
        self._sums: NDArray[np.float64] | None = None   # lag powers and their sums, see _lag_sums
        self.free_steps = 0               # physics steps advanced in free flight so far
        self._synced = False              # the bodies hold exactly _state's rows, as the last flight wrote them
        self._backoff = self._wait = 0    # stretches to wait before the next free-flight check
        self._listed_at: NDArray[np.float64] | None = None   # where the bodies were when ...
        self._listed = np.empty((2, 0), dtype=np.intp)       # ... these pairs were near
        # room the last full check left (see _clear): m that bodies may still move, any point of
        # them (both sides of a pair summed), and m their centres may still drift on the list
        self._slack = self._list_slack = -math.inf
        self._x0 = np.empty((2, self.n))  # scratch: v, omega at the start; b u+, b u-
        self._bu = np.empty((2, self.n))

    @classmethod
    def from_scenario(cls, s: Scenario, *, free_flight: bool = True) -> "World":
        where = Path(s.source).name if s.source else s.name
        return cls(s.robots, s.arena, s.timing.physics_dt, s.markers, s.seed, where=where,
                   obstacles=s.safety.obstacles, free_flight=free_flight)

    def _count(self, arbiter, space, kind: str) -> None:
        """pymunk's begin callback: one more pair of shapes started touching."""
        self.contacts[kind] += 1

    @property
    def time(self) -> float:
        """Seconds simulated (whole physics steps times physics_dt)."""
        return self._steps * self.physics_dt

    @property
    def poses(self) -> Poses:
        """The bodies' poses (n, 3), read-only. Positions move only when the
        world steps, so the array read after a step serves every caller until
        the next one (the camera, the log and ideal sensing read it each step)."""
        if self._poses_step != self._steps:
            self._poses = self._read_poses()
            self._poses.flags.writeable = False
            self._poses_step = self._steps
        return self._poses

    def _read_poses(self) -> Poses:
        if self._synced:                  # the bodies hold what the last flight wrote
            rec, (p, a) = self._state, self._state_cols[:2]
        else:
            buf = self._pose_buf
            buf.clear()
            batch.get_space_bodies(self._space, _POSE, buf)
            rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, self._pose_stride)
            a, p = self._pose_cols
        n = self.n
        return np.column_stack([rec[:n, p], rec[:n, p + 1], wrap_angle(rec[:n, a])])

    @property
    def velocities(self) -> Twists:
        """Forward speed and yaw rate of the bodies as they are now (after contacts)."""
        phi, vx, vy, w = self._read()
        v = self._v + (vx - self._wx) * np.cos(phi) + (vy - self._wy) * np.sin(phi)
        return np.column_stack([v, w])

    def step(self, voltages: Voltages, duration: float) -> None:
        """Hold voltages (n, 2) [uR, uL] for ``duration`` s, a whole number of physics steps."""
        steps = self._whole_steps(duration)
        self._advance(self._voltages(voltages), steps)

    def step_to(self, voltages: Voltages, t: float) -> None:
        """Hold voltages until the physics step nearest to time ``t`` (s), for control
        periods that are not whole physics steps (a 30 fps camera over 2 ms steps:
        16 or 17 steps a frame, never drifting from the frame clock)."""
        steps = round(t / self.physics_dt) - self._steps if math.isfinite(t) else -1
        if steps < 0:
            raise ValueError(f"World.step_to: t = {t!r} s is before the world's time {self.time!r} s")
        self._advance(self._voltages(voltages), steps)

    def _voltages(self, voltages: Voltages) -> Voltages:
        u = np.asarray(voltages, dtype=float)
        if u.shape != (self.n, 2) or not np.all(np.isfinite(u)):
            raise ValueError(f"World.step: voltages must be finite, shape ({self.n}, 2); got {u.shape}")
        return u

    def _advance(self, u: Voltages, steps: int) -> None:
        """``steps`` ZOH steps of eq. (6): in free flight where nothing can touch
        over a stretch of at most FLIGHT_STEPS, else with pymunk in between."""
        u_plus, u_minus = common_differential(u)
        done = 0
        while done < steps:
            k = min(steps - done, FLIGHT_STEPS)
            if not self._flew(u_plus, u_minus, k):
                self._pymunk_steps(u_plus, u_minus, k)
            done += k
        self._steps += steps

    def _flew(self, u_plus: NDArray[np.float64], u_minus: NDArray[np.float64], steps: int) -> bool:
        """Whether the stretch was flown. After a stretch where something could
        touch, wait 1, 2, 4, then 8 stretches before checking again: bodies in
        contact stay so a while, and a check that fails costs time for nothing."""
        if not self.free_flight:
            return False
        if self._wait:
            self._wait -= 1
            return False
        if self._fly(u_plus, u_minus, steps):
            self._backoff = 0
            return True
        self._backoff = self._wait = min(2 * self._backoff or 1, FLIGHT_BACKOFF)
        return False

    def _pymunk_steps(self, u_plus: NDArray[np.float64], u_minus: NDArray[np.float64], steps: int) -> None:
        """The physics loop: ``steps`` ZOH steps of eq. (6) with pymunk in between."""
        self._synced = False
        a_v, a_w = self._lags[:, 0], self._lags[:, 2]
        b_v, b_w = self._lags[:, 1] * u_plus, self._lags[:, 3] * u_minus
        v, c, s, tmp = self._v, self._c, self._s, self._tmp
        wx, wy, ww = self._wx, self._wy, self._ww
        space, dt = self._space, self.physics_dt
        for _ in range(steps):
            phi, vx, vy, w = self._read()
            np.cos(phi, out=c)
            np.sin(phi, out=s)
            # v += (body velocity - what we wrote) . heading: contacts and pushes, no lateral part
            np.subtract(vx, wx, out=tmp)
            tmp *= c
            v += tmp
            np.subtract(vy, wy, out=tmp)
            tmp *= s
            v += tmp
            v *= a_v
            v += b_v
            np.multiply(w, a_w, out=ww)
            ww += b_w
            np.multiply(v, c, out=wx)
            np.multiply(v, s, out=wy)
            batch.set_space_bodies(space, _SET, self._set)
            space.step(dt)

    def _fly(self, u_plus: NDArray[np.float64], u_minus: NDArray[np.float64], steps: int) -> bool:
        """Advance ``steps`` physics steps in closed form, all robots and steps at
        once, if no body can touch anything meanwhile; False (nothing changed) if one can.

        What pymunk's loop computes without contacts (damping 1, no forces: its
        velocity update leaves v and omega as written; its position update adds
        v dt and omega dt): step k writes v_k, omega_k, one ZOH step on from
        the last, i.e. x_k = a^(k+1) x_0 + b u (1 + a + ... + a^k), and the
        heading phi_k read before it; then p += v_k (cos, sin) phi_k dt and
        phi += omega_k dt, summed in that order."""
        n, dt = self.n, self.physics_dt
        if self._synced:                  # the bodies hold what the last flight wrote: no need to read
            rec = self._state
        else:
            buf = self._state_get
            buf.clear()
            batch.get_space_bodies(self._space, _STATE, buf)
            rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(self._state.shape)
        p, a, vel, w = self._state_cols
        phi = rec[:n, a]
        cs = np.empty((n, 2))                                     # heading cos, sin
        np.cos(phi, out=cs[:, 0])
        np.sin(phi, out=cs[:, 1])
        c, s = cs[:, 0], cs[:, 1]
        x0, bu = self._x0, self._bu
        # a push or a contact since the last write: its component along the heading, as the loop takes it
        if self._synced:
            x0[0] = self._v
        else:
            x0[0] = self._v + (rec[:n, vel] - self._wx) * c + (rec[:n, vel + 1] - self._wy) * s
        x0[1] = rec[:n, w]
        np.multiply(self._lags[:, 1], u_plus, out=bu[0])
        np.multiply(self._lags[:, 3], u_minus, out=bu[1])
        powers, sums = self._lag_sums(steps)                      # (steps, 2, n) each
        # the lags take v and omega monotonically from x0 to their last value: a bound of each step's
        bound = np.maximum(np.abs(x0), np.abs(powers[-1] * x0 + sums[-1] * bu))
        bound *= steps * dt                                       # distance, angle
        if not self._clear(bound[0], bound[1]) and self._may_touch(rec[:n, p:p + 2], cs, bound[0], bound[1]):
            return False
        x = powers * x0
        x += sums * bu
        v, omega = x[:, 0], x[:, 1]                               # (steps, n): written at step k
        heading = np.empty((steps + 1, n))                        # phi_0 .. phi_steps
        heading[0] = phi
        np.multiply(omega, dt, out=heading[1:])
        np.cumsum(heading, axis=0, out=heading)
        vxy = np.empty((steps, 2, n))
        np.cos(heading[:-1], out=vxy[:, 0])
        np.sin(heading[:-1], out=vxy[:, 1])
        vxy *= v[:, None]
        xy = np.empty((steps + 1, 2, n))
        xy[0] = rec[:n, p:p + 2].T
        np.multiply(vxy, dt, out=xy[1:])
        xy = np.add.reduce(xy, axis=0)                            # p_0 + d_0 + d_1 + ..., in that order
        state = self._state                                       # its static rows stay as read first
        state[:n, p:p + 2] = xy.T
        state[:n, a] = heading[-1]
        state[:n, vel:vel + 2] = vxy[-1].T
        state[:n, w] = omega[-1]
        self._v[:] = v[-1]
        self._written[:n, self._written_cols] = state[:n, [vel, vel + 1, w]]
        batch.set_space_bodies(self._space, _STATE, self._state_set)
        self._synced = True
        self.free_steps += steps
        return True

    def _lag_sums(self, steps: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """a^(k+1) and 1 + a + ... + a^k for k < steps, (steps, 2, n) each, of the
        speed lag [:, 0] and the yaw-rate lag [:, 1]; kept until a motor changes."""
        if self._sums is None or len(self._sums[0]) < steps:
            a = self._lags[:, [0, 2]].T                           # (2, n)
            powers = a ** np.arange(1, max(steps, FLIGHT_STEPS) + 1)[:, None, None]
            sums = np.cumsum(np.concatenate([np.ones_like(a)[None], powers[:-1]]), axis=0)
            self._sums = np.stack([powers, sums])
        return self._sums[0, :steps], self._sums[1, :steps]

    def _clear(self, travel: NDArray[np.float64], turn: NDArray[np.float64]) -> bool:
        """Whether the room the last full check left (``_may_touch``) covers this
        stretch too, all stretches since having been flown (the bodies moved no
        more than their bounds); if so, the stretch's motion is taken from it.

        That check found each gap (wall, obstacle, pair) at least its bodies'
        moves (motion bound + FLIGHT_MARGIN) plus ``_slack``. A flown stretch
        shrinks a gap by no more than its bodies' motion bounds, so the next
        stretch is clear while two of the largest motion bounds fit in the
        slack, and the neighbour list stays valid while the largest travel fits
        in its drift room. One scalar test instead of the full check."""
        if not self._synced:              # pymunk stepped or a push came: nothing is known
            return False
        moved, drift = 2.0 * float((travel + self._radius * turn).max()), float(travel.max())
        if not (moved < self._slack and drift < self._list_slack):     # (NaN: no room)
            return False
        self._slack -= moved
        self._list_slack -= drift
        return True

    def _may_touch(self, xy: NDArray[np.float64], cs: NDArray[np.float64],
                   travel: NDArray[np.float64], turn: NDArray[np.float64]) -> bool:
        """Whether any body, its centre ``xy`` (n, 2) heading (cos, sin) ``cs``
        (n, 2), moving at most ``travel`` m and turning at most ``turn`` rad,
        could come within FLIGHT_MARGIN of a wall, an obstacle or another body.
        Walls: the box's extents; obstacles: bounding circles; bodies: the pairs
        of a neighbour list, by their boxes' separation on the pair's four axes
        (a lower bound of their distance). When none can, the room left over
        is kept for ``_clear``."""
        self._slack = -math.inf
        move = travel + self._radius * turn + FLIGHT_MARGIN       # of any point of a body
        reach = np.abs(cs) @ self._extents + move[:, None]        # half-extents along x, y, and move
        low, high = xy - reach - self.arena[[0, 2]], self.arena[[1, 3]] - xy - reach
        slack = min(float(low.min()), float(high.min()))
        if slack <= 0:
            return True
        centres, radii = self._obstacle_circles
        if len(radii):
            circle = travel + (self._radius + FLIGHT_MARGIN)      # turning moves no point out of it
            clearance = np.linalg.norm(xy[:, None, :] - centres, axis=-1) - (radii + circle[:, None])
            slack = min(slack, float(clearance.min()))
            if slack <= 0:
                return True
        i, j = self._near_pairs(xy, travel)
        if len(i):
            hl, hw = self._extents[0]
            gap = box_gaps(xy[j] - xy[i], cs[i, 0], cs[i, 1], cs[j, 0], cs[j, 1], hl, hw)
            slack = min(slack, float((gap - (move[i] + move[j])).min()))
            if slack <= 0:
                return True
        self._slack = slack
        return False

    def _near_pairs(self, xy: NDArray[np.float64], travel: NDArray[np.float64]) -> NDArray[np.intp]:
        """Pairs (2, m) of bodies whose bounding circles, each grown by its
        ``travel`` and FLIGHT_MARGIN, might meet; no pair left out could. A
        neighbour list: the pairs within 2 (radius + margin) + FLIGHT_SKIN of each
        other (:func:`pairs_within`) when it was made, kept while no body has
        moved, travel included, half the skin since."""
        reach = 2.0 * (self._radius + FLIGHT_MARGIN)
        if self._listed_at is not None:
            drift = float((np.hypot(*(xy - self._listed_at).T) + travel).max())
            if drift < FLIGHT_SKIN / 2.0:
                self._list_slack = FLIGHT_SKIN / 2.0 - drift
                return self._listed
        top = float(travel.max())
        if top >= FLIGHT_SKIN / 2.0:                  # too fast for a list: the pairs for this stretch only
            self._list_slack = -math.inf
            return pairs_within(xy, reach + 2.0 * top).T
        self._listed_at = xy.copy()
        self._listed = pairs_within(xy, reach + FLIGHT_SKIN).T
        self._list_slack = FLIGHT_SKIN / 2.0 - top
        return self._listed

    def push(self, index: int, impulse: tuple[float, float]) -> None:
        """Apply an impulse (N s, world frame) at robot ``index``'s centre."""
        j = np.asarray(impulse, dtype=float)
        if j.shape != (2,) or not np.all(np.isfinite(j)):
            raise ValueError(f"World.push: impulse must be two finite numbers, got {impulse!r}")
        body = self._bodies[self._index(index)]
        self._synced = False
        body.apply_impulse_at_world_point((float(j[0]), float(j[1])), body.position)

    def set_motor(self, index: int, motor: MotorModel) -> None:
        """Replace robot ``index``'s true motor constants from now on."""
        i = self._index(index)
        self.motors[i] = motor
        self._lags[i] = lag_coefficients([motor], self.physics_dt)[0]
        self._sums = None

    def _read(self) -> tuple[NDArray[np.float64], ...]:
        """Heading, velocity x, y and angular velocity (n,) views of the bodies' state."""
        buf = self._get
        buf.clear()
        batch.get_space_bodies(self._space, _GET, buf)
        rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, self._get_stride)
        a, v, w = self._get_cols
        n = self.n
        return rec[:n, a], rec[:n, v], rec[:n, v + 1], rec[:n, w]

    def _whole_steps(self, duration: float) -> int:
        steps = round(duration / self.physics_dt) if math.isfinite(duration) else 0
        if steps < 1 or abs(steps * self.physics_dt - duration) > 1e-9 * abs(duration):
            raise ValueError(f"World.step: duration {duration!r} s is not a positive whole "
                             f"number of physics steps of {self.physics_dt!r} s")
        return steps

    def _index(self, index: int) -> int:
        if not 0 <= index < self.n:
            raise IndexError(f"World: robot index {index} out of range 0..{self.n - 1}")
        return index


def _build_space(start: Poses, arena: NDArray[np.float64], geometry: MarkerGeometry,
                 dt: float) -> tuple[pymunk.Space, list[pymunk.Body]]:
    """A Space without gravity or damping, one box body per pose, walls on the arena."""
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    space.damping = 1.0
    space.collision_slop = COLLISION_SLOP
    space.collision_bias = (1.0 - OVERLAP_FIX) ** (1.0 / dt)
    bodies = []
    moment = robot_moment(geometry)
    for pose in start:
        body = pymunk.Body(ROBOT_MASS, moment)
        body.position = (pose[0], pose[1])
        body.angle = pose[2]
        box = pymunk.Poly.create_box(body, (geometry.body_length, geometry.body_width))
        box.friction = FRICTION
        box.collision_type = ROBOT
        space.add(body, box)
        bodies.append(body)
    space.add(*_walls(space.static_body, arena))
    return space, bodies


def _walls(static: pymunk.Body, arena: NDArray[np.float64]) -> list[pymunk.Segment]:
    """Four thick segments whose inner faces lie on the arena bounds; their
    rounded ends overlap at the corners so the box is closed."""
    r = WALL_RADIUS
    x0, x1, y0, y1 = arena[0] - r, arena[1] + r, arena[2] - r, arena[3] + r
    ends = [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))]
    walls = [pymunk.Segment(static, a, b, r) for a, b in ends]
    for w in walls:
        w.friction = FRICTION
        w.collision_type = WALL
    return walls


def _obstacle_shapes(static: pymunk.Body, obstacles: Sequence[ObstacleSpec]) -> list[pymunk.Shape]:
    shapes: list[pymunk.Shape] = []
    for o in obstacles:
        if o.shape == "circle":
            shape = pymunk.Circle(static, o.radius, (float(o.centre[0]), float(o.centre[1])))
        else:
            shape = pymunk.Poly(static, [tuple(map(float, c)) for c in o.corners()])
        shape.friction = FRICTION
        shape.collision_type = OBSTACLE
        shapes.append(shape)
    return shapes


def box_gaps(d: NDArray[np.float64], ci: NDArray[np.float64], si: NDArray[np.float64],
             cj: NDArray[np.float64], sj: NDArray[np.float64], hl: float, hw: float) -> NDArray[np.float64]:
    """The largest separation (m) of pairs of boxes of half-length hl and
    half-width hw along the four axes of the pair (separating axes): <= 0 when
    they overlap, else a lower bound of their distance. ``d`` (m, 2): centre j
    minus centre i; c, s: cos and sin of each box's heading."""
    cd = np.abs(ci * cj + si * sj)          # |cos|, |sin| of the angle between them
    sd = np.abs(si * cj - ci * sj)
    along = hl * cd + hw * sd               # one box's half-extent along the other's heading
    across = hl * sd + hw * cd              # ... and along its lateral axis
    dx, dy = d[:, 0], d[:, 1]
    return np.maximum(np.maximum(np.abs(dx * ci + dy * si) - hl - along, np.abs(dy * ci - dx * si) - hw - across),
                      np.maximum(np.abs(dx * cj + dy * sj) - hl - along, np.abs(dy * cj - dx * sj) - hw - across))


def _bounding_circles(obstacles: Sequence[ObstacleSpec]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres (m, 2) and radii (m,) of circles holding each obstacle (a rect's circumcircle)."""
    centres = np.array([o.centre for o in obstacles], dtype=float).reshape(-1, 2)
    radii = np.array([o.radius if o.shape == "circle" else math.hypot(*o.size) / 2.0
                      for o in obstacles], dtype=float)
    return centres, radii


def _check_inside(poses: Poses, ids: Sequence[int], arena: NDArray[np.float64],
                  geometry: MarkerGeometry, where: str) -> None:
    corners = footprint(poses, geometry)
    inside = ((corners[..., 0] > arena[0]) & (corners[..., 0] < arena[1])
              & (corners[..., 1] > arena[2]) & (corners[..., 1] < arena[3])).all(axis=1)
    if not inside.all():   # a NaN coordinate fails every comparison, so it lands here too
        i = int(np.argmin(inside))
        raise InputError(f"{where}: robots[{i}].pose: robot {ids[i]}'s body at "
                         f"{poses[i].tolist()} is not inside the arena {arena.tolist()}")
