"""FormationEnv: one scenario's closed loop as a Gymnasium environment.

A thin wrapper over :func:`visform.sim.loop.build_parts` (with the rig
:func:`visform.session.resolve` gives) and
:class:`visform.sim.loop.ClosedLoop`: ``reset(seed=s)`` builds the parts of the
scenario with seed ``s`` (what ``visform run --seed s`` builds), ``step(a)``
is one control step of the loop with the policy's voltages in place of the
seed's controller. The world, the camera, the tracker and filters, the
scenario's faults, the voltage guard and (with reference actions) the
controller's reference filter are the loop's own objects.

Observation (a dict; control-plane units, m on the world plane, px on the image plane):

- ``pose`` (n, 3): estimated x, y, heading; ``rates`` (n, 2): speed, turn rate
  (the measurement the seed's controller uses; on the image plane from the
  tracker and filters, never from the simulator's truth);
- ``known`` (n,): 1 where the robot has been measured (else its pose, rates and
  the error entries it enters are 0);
- ``desired``, ``desired_velocity`` (n, 2): xi_d(t), xi_d'(t);
- ``error`` (2n,): the formation error y~ (seed eq. 2 order), the loop's;
- ``frame`` (H, W, 3) RGB, with ``observe_frame=True``: the camera frame the
  tracker saw (world plane: a top-down view through the scenario's camera).

Action: voltages [uR, uL] per robot in Box(-u_max, u_max, (n, 2)); with
``action="reference"``, reference velocities xi_r' (n, 2) that the seed's
robot laws (eqs. 7/9 or 18/19) track, through the controller's reference
filter (a safety filter acts on reference velocities, so it is on the path
of reference actions only; voltages pass the voltage guard alone).

Reward (:class:`RewardSpec`): ``-(error |y~| + voltage mean((u/u_max)^2) +
intervention count)`` with configurable weights, where the count is this
step's safety interventions: voltages the guard clipped or zeroed, robots it
stopped as unseen, references the reference filter changed.

Episodes terminate when the error norm has stayed below `tolerance` (default
1 % of the initial error norm) for `hold` s, and are truncated at the
scenario's duration. ``info`` holds what the seed's controller needs
(``measurement``: the fields of :class:`visform.sim.sensing.Measurement` as
arrays, ``desired``: (xi_d, xi_d'), ``t``: see :class:`SeedPolicy`), and, on the last
step, ``report``: the run's summary as ``visform run`` writes it (error norms, faults and
their recovery, guard counts; with ``log_dir`` also written to the episode's summary.json).
Every array of an observation or an info is the caller's own, fresh each step:
later steps never change it, and writing into it (or into the action passed)
never reaches the loop. With ``log_dir`` each episode writes ``visform run``'s
``log.csv`` and ``summary.json`` into ``log_dir/episode-NNNN``; without, no file
is written (the log keeps the running values and history the report reads).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ClosedEnvironmentError, ResetNeeded

from visform.camera.homography import project, project_heading
from visform.camera.render import Renderer
from visform.camera.spec import EffectsSpec
from visform.common.errors import InputError
from visform.formation.error_model import formation_error
from visform.formation.law import reference_velocity_from_error
from visform.report.overlay import draw_overlay, open_writer
from visform.sim import scenario as scenarios
from visform.sim.controller import ReferenceFilter, SeedController
from visform.session.driver import finish
from visform.session.resolver import resolve
from visform.sim.loop import ClosedLoop, Observed, build_parts, planned_steps
from visform.sim.scenario import Scenario
from visform.sim.sensing import Measurement

ACTIONS = ("voltages", "reference")


@dataclass(frozen=True)
class RewardSpec:
    """Weights of the reward's terms (each subtracted)."""

    error: float = 1.0          # per control-plane unit of the error norm |y~|
    voltage: float = 0.0        # per unit of mean((u / u_max)^2) over all motors
    intervention: float = 0.0   # per safety intervention this step


def _scenario(scenario: str | Path | Scenario, plane: str | None, duration: float | None) -> Scenario:
    s = scenario if isinstance(scenario, Scenario) else scenarios.load(str(scenario))
    if plane is not None and s.plane != plane:
        other = "visform/FormationCamera-v0" if s.plane == "image" else "visform/Formation-v0"
        raise InputError(f"{s.name}: plane is {s.plane!r}, this environment's is {plane!r} (use {other})")
    if s.step_test is not None:
        raise InputError(f"{s.name}: a step-test scenario has no formation task")
    return s.with_overrides(duration=duration)


class FormationEnv(gym.Env):
    """The formation task of `scenario` (a built-in name, a TOML path or a
    :class:`~visform.sim.scenario.Scenario`); see the module's docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, scenario: str | Path | Scenario = "paper-sim1", plane: str | None = None, *,
                 action: str = "voltages", observe_frame: bool = False,
                 reward: RewardSpec | dict | None = None, tolerance: float | None = None,
                 hold: float = 1.0, duration: float | None = None, log_dir: str | Path | None = None,
                 reference_filter: ReferenceFilter | None = None, render_mode: str | None = None):
        if action not in ACTIONS:
            raise InputError(f"action: {action!r} is not one of {', '.join(ACTIONS)}")
        if render_mode not in (None, "rgb_array"):
            raise InputError(f"render_mode: {render_mode!r}: only 'rgb_array' is supported")
        if not hold >= 0 or (tolerance is not None and not tolerance >= 0):
            raise InputError("hold and tolerance must be >= 0")
        self.scenario = s = _scenario(scenario, plane, duration)
        self.action_mode, self.observe_frame, self.render_mode = action, observe_frame, render_mode
        self.reward_spec = RewardSpec(**reward) if isinstance(reward, dict) else (reward or RewardSpec())
        self.tolerance, self.hold = tolerance, hold
        self.log_dir = None if log_dir is None else Path(log_dir)
        self.reference_filter = reference_filter
        self.metadata = {**self.metadata, "render_fps": 1.0 / s.timing.control_dt}
        self.steps = planned_steps(s)
        n, u_max = s.n, s.controller.u_max
        if action == "voltages":
            self.action_space = spaces.Box(-u_max, u_max, (n, 2), np.float64)
        else:
            v = reference_speed_limit(s)
            self.action_space = spaces.Box(-v, v, (n, 2), np.float64)
        inf = np.inf
        obs = {"pose": spaces.Box(-inf, inf, (n, 3), np.float64),
               "rates": spaces.Box(-inf, inf, (n, 2), np.float64),
               "known": spaces.MultiBinary(n),
               "desired": spaces.Box(-inf, inf, (n, 2), np.float64),
               "desired_velocity": spaces.Box(-inf, inf, (n, 2), np.float64),
               "error": spaces.Box(-inf, inf, (2 * n,), np.float64)}
        if observe_frame:
            w, h = s.camera.size
            obs["frame"] = spaces.Box(0, 255, (h, w, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self._all_known = np.ones(n, np.int8)
        # this step's pose and rates, side by side in one block kept for the env: one finiteness
        # test covers both, and the observation gets a copy of each (numpy's cheapest fresh array)
        self._measured = np.empty(5 * n)
        self._pose, self._rates = self._measured[:3 * n].reshape(n, 3), self._measured[3 * n:].reshape(n, 2)
        self._speed, self._turn_rate = self._rates[:, 0], self._rates[:, 1]
        self._loop: ClosedLoop | None = None
        self._last: Observed | None = None      # the latest observation (render draws it)
        self._top_view: Renderer | None = None
        self._sensing = None
        # what the camera and the controller know, as `visform run` resolves it (the same for every seed)
        self._rig = resolve(s) if s.plane == "image" or s.calibration is not None else None
        self._closed = False
        self._episodes = 0

    # -- the episode ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode of the scenario with this seed (``visform run --seed``);
        without one, a seed drawn from the generator of the last seeded reset."""
        if self._closed:
            raise ClosedEnvironmentError("FormationEnv.reset: the environment is closed; make a new one")
        super().reset(seed=seed)
        run_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        self._end_episode()
        s = self.scenario.with_overrides(seed=run_seed)
        self._episodes += 1
        out = None      # without a log directory the log writes no file (its running values and history stay)
        if self.log_dir is not None:
            out = self.log_dir / f"episode-{self._episodes:04d}"
            out.mkdir(parents=True, exist_ok=True)
        controller = None
        if self.reference_filter is not None:
            controller = SeedController.from_scenario(s, reference_filter=self.reference_filter)
        parts = build_parts(s, self._rig, out, video=False, controller=controller,
                            log_format=None if out is None else "csv")
        if self.action_mode == "reference" and not isinstance(parts.controller, SeedController):
            raise InputError(f"{self.scenario.name}: reference actions need the seed's controller")
        self.run_scenario, self._out, self._wall0 = s, out, time.perf_counter()
        self._sensing = parts.sensing if s.plane == "image" else None   # its last frame: observed, rendered
        self._loop = ClosedLoop(s, parts)
        self._slots = self._loop.slots        # kept for render() after the episode's loop closed
        self._guard_seen = 0
        self._filtered_seen = 0
        self._last_norm = 0.0
        self._done = False
        o = self._last = self._loop.observe()
        obs, norm = self._observation(o)
        self._tol = self.tolerance if self.tolerance is not None else 0.01 * norm
        self._held_since = o.t if norm < self._tol else None
        return obs, self._info(o, norm)

    def step(self, action):
        if self._closed:
            raise ClosedEnvironmentError("FormationEnv.step: the environment is closed")
        if self._loop is None or self._done:
            raise ResetNeeded("FormationEnv.step: call reset() first (the episode has ended)")
        loop, r = self._loop, self.reward_spec
        o = loop.observe()
        a = np.array(action, np.float64)      # its own: a caller may reuse its action array
        if a.shape != self.action_space.shape:
            raise ValueError(f"FormationEnv.step: action of shape {a.shape}, expected {self.action_space.shape}")
        if self.action_mode == "reference":
            a = loop.parts.controller.track(a, o.measurement)
        rec = loop.step(a)
        guard = loop.parts.guard
        counted = guard.clipped + guard.nonfinite
        filtered = loop.parts.controller.references_changed if self.action_mode == "reference" else 0
        stale = o.measurement.stale
        interventions = counted - self._guard_seen + filtered - self._filtered_seen \
            + (int(np.count_nonzero(stale)) if stale is not None else 0)
        self._guard_seen, self._filtered_seen = counted, filtered

        nxt = self._last = loop.observe()
        obs, norm = self._observation(nxt)
        reward = -(r.error * norm + r.intervention * interventions)
        if r.voltage:
            u = rec.voltages / self.scenario.controller.u_max
            reward -= r.voltage * float(np.mean(u * u))
        if norm < self._tol:
            self._held_since = nxt.t if self._held_since is None else self._held_since
        else:
            self._held_since = None
        terminated = self._held_since is not None and nxt.t - self._held_since >= self.hold - 1e-9
        truncated = loop.k >= self.steps and not terminated
        info = self._info(nxt, norm)
        info["voltages"], info["interventions"] = rec.voltages, interventions
        if terminated or truncated:
            self._done = True
            info["report"] = self._end_episode()
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        """The camera frame (RGB) with the estimates, the desired formation and
        the time drawn over it; on the world plane a top-down view through the
        scenario's camera. None unless ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array" or self._last is None:
            return None
        return np.ascontiguousarray(self._overlay(self._last)[..., ::-1])

    def close(self) -> None:
        """End the episode and release the parts; `reset` afterwards raises."""
        if not self._closed:
            self._end_episode()
            self._closed = True

    # -- pieces ----------------------------------------------------------------------------

    def _end_episode(self) -> dict | None:
        """Close the running episode's loop (as every run ends: the parts
        closed, the summary, with `log_dir` written to summary.json); the summary."""
        loop, self._loop = self._loop, None
        if loop is None:
            return None
        return finish(self.run_scenario, loop, self._out, time.perf_counter() - self._wall0, figures=False)

    def _observation(self, o: Observed) -> tuple[dict, float]:
        """The observation and the error norm |y~| (while a robot is unknown,
        the last known norm; 0 before any). Every array is this step's own (a
        copy: what a step returned never changes afterwards, and a user's
        changes to it never reach the loop); unknown entries of pose, rates
        and error are 0, with their `known` flag 0."""
        m, b = o.measurement, self._measured
        self._pose[...] = m.pose
        self._speed[...] = m.speed
        self._turn_rate[...] = m.turn_rate
        pose, rates, error = self._pose.copy(), self._rates.copy(), o.error.copy()
        norm2 = error.dot(error)
        if math.isfinite(b.dot(b) + norm2):
            known = self._all_known.copy()
            self._last_norm = math.sqrt(norm2)
        else:
            known = np.isfinite(pose).all(axis=1).astype(np.int8)
            if math.isfinite(norm2):
                self._last_norm = math.sqrt(norm2)
            for a in (pose, rates, error):
                a[~np.isfinite(a)] = 0.0
        xi_d, xi_d_dot = o.desired
        obs = {"pose": pose, "rates": rates, "known": known, "desired": xi_d.copy(),
               "desired_velocity": xi_d_dot.copy(), "error": error}
        if self.observe_frame:
            obs["frame"] = np.ascontiguousarray(self._frame(o)[..., ::-1])
        return obs, self._last_norm

    def _info(self, o: Observed, norm: float) -> dict:
        # copies: infos are kept, compared and stored by their users, and some of the
        # measurement's arrays are the sensing's own state (filters, Jacobians)
        m = vars(o.measurement).copy()
        for k, v in m.items():
            if v is not None:
                m[k] = v.copy()
        xi_d, xi_d_dot = o.desired
        return {"t": o.t, "measurement": m, "desired": (xi_d.copy(), xi_d_dot.copy()), "error_norm": norm,
                "seed": self.run_scenario.seed}

    def _frame(self, o: Observed) -> np.ndarray:
        """BGR: the frame the tracker saw last, or the top-down view of the measured poses."""
        s = self.scenario
        if s.plane == "image":
            frame = self._sensing.frame if self._sensing is not None else None
            if frame is None:
                return np.zeros((s.camera.height_px, s.camera.width, 3), np.uint8)
            return frame
        if self._top_view is None:
            colours = [(r.front, r.back) for r in s.robots]
            self._top_view = Renderer(s.camera, s.markers, colours, EffectsSpec(), s.seed, arena=s.arena)
        return self._top_view.render(o.measurement.pose, o.t)

    def _overlay(self, o: Observed) -> np.ndarray:
        s, pose = self.scenario, o.measurement.pose
        known = np.all(np.isfinite(pose), axis=1)
        uv, heading = pose[:, :2], pose[:, 2]
        slots, slot_of = self._slots.drawn(o.t)          # each robot's slot as assigned
        if s.plane == "world":
            H = s.camera.homography()
            uv, heading = project(H, pose[:, :2]), project_heading(H, pose[:, :2], pose[:, 2])
            slots = project(H, slots)
        label = f"t = {o.t:5.2f} s   |e| = {self._last_norm:.4g} {s.units}"
        return draw_overlay(self._frame(o), [r.id for r in s.robots], known, uv, heading, slots, label,
                            slot_of=slot_of)


def reference_speed_limit(s: Scenario) -> float:
    """Bound of reference actions: the fastest robot's top speed by the
    controller's model (Kv u_max), in control-plane units (image plane: times
    the J_v prior)."""
    top = max(r.model.Kv for r in s.robots) * s.controller.u_max
    if s.plane == "image":
        if s.estimation.jv_prior is None:
            raise InputError(f"{s.name}: estimation.jv_prior is needed for reference actions")
        top *= abs(s.estimation.jv_prior)
    return float(top)


class SeedPolicy:
    """The seed's controller as a policy of a :class:`FormationEnv`: the
    formation law on ``info["measurement"]`` and ``info["desired"]``, then (for
    voltage actions) the robot laws. Call ``reset()`` at each new episode.
    Driven through the env it reproduces ``visform run`` step for step."""

    def __init__(self, env: FormationEnv):
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.reset()

    def reset(self) -> None:
        self.controller = SeedController.from_scenario(self.env.scenario)

    def __call__(self, obs: dict, info: dict) -> np.ndarray:
        m, desired = Measurement(**info["measurement"]), info["desired"]
        if self.env.action_mode == "voltages":
            return self.controller.voltages(info["t"], m, desired)
        e = formation_error(m.pose[:, :2], desired[0])
        if not np.all(np.isfinite(e)):      # as the seed's controller: wait until all are seen
            return np.zeros_like(desired[0])
        return reference_velocity_from_error(e, desired[1], self.controller.kg, self.controller.a)


def record_episode(env: FormationEnv, policy: Callable[[dict, dict], np.ndarray], path: str | Path,
                   seed: int | None = None) -> dict:
    """Run one episode of `policy` ``(obs, info) -> action`` and write the
    rendered frames (``render_mode="rgb_array"``) to the video `path` (mp4v).
    Returns the episode's return, steps, final error norm and whether it terminated."""
    if env.render_mode != "rgb_array":
        raise InputError("record_episode: the environment needs render_mode='rgb_array'")
    obs, info = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset()
    first = env.render()
    writer = open_writer(Path(path), env.metadata["render_fps"], (first.shape[1], first.shape[0]))
    total, steps, done, terminated = 0.0, 0, False, False
    try:
        writer.write(first[..., ::-1])
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs, info))
            total, steps, done = total + reward, steps + 1, terminated or truncated
            frame = env.render()
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
    finally:
        writer.release()
    return {"return": total, "steps": steps, "error_norm": info["error_norm"], "terminated": terminated}
