"""The controller core: what every local controller sees and returns, and the registry by name.

A controller maps one :class:`ControlInput` (the paper's 124-value state, plus the raw scan for the
classical planners) to a command (v, w). It keeps no zenoh and no clock: the caller passes dt. The
waypoint follower (:mod:`follower`) wraps any controller with waypoints, safety stop and blocking
detection; the node only adapts messages to it.

    ctrl = make_controller("oddpg")                # shipped weights by default
    ctrl = make_controller("ddpg", weights="w.safetensors")
    v, w = ctrl.act(ControlInput.from_obs(obs))
    ctrl.last_source                               # "actor", "pid" or "planner": who decided it

Names: ``oddpg`` (actor + critic Q-filter + PID), ``oddpg-actor`` (the same weights, the actor alone),
``ddpg`` (the actor alone of ddpg.safetensors), ``dqn``, ``pid`` and ``dwa``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from common.observation import ObservationConfig

WEIGHTS_DIR = Path(__file__).parent / "weights"
V_LIMITS = (0.0, 0.5)    # DESIGN.md section 4 robot defaults
W_LIMITS = (-1.0, 1.0)
DT = 0.1


@dataclass(frozen=True, eq=False)
class ControlInput:
    obs: np.ndarray                        # the 124-value state (common.observation)
    target: tuple[float, float]            # the target in the vehicle frame, metres (eq. (1)-(2))
    v: float = 0.0                         # current velocities from odometry
    w: float = 0.0
    dt: float = DT
    ranges: np.ndarray | None = None       # the latest raw scan (360 beams), when the caller has it
    angle_min: float = -math.pi / 2
    angle_increment: float = math.pi / 360

    @classmethod
    def from_obs(cls, obs: np.ndarray, obs_cfg: ObservationConfig = ObservationConfig(), dt: float = DT,
                 ranges: np.ndarray | None = None, angle_min: float = -math.pi / 2,
                 angle_increment: float = math.pi / 360) -> ControlInput:
        o = np.asarray(obs, np.float32)
        s = obs_cfg.target_scale
        return cls(obs=o, target=(float(o[-2]) * s, float(o[-1]) * s), v=float(o[-4]), w=float(o[-3]),
                   dt=dt, ranges=ranges, angle_min=angle_min, angle_increment=angle_increment)

    def scan_points(self, d_max: float = 10.0) -> np.ndarray:
        """Laser hits [k, 2] in the vehicle frame (x ahead, y left); from the bins if no raw scan."""
        if self.ranges is not None:
            r = np.asarray(self.ranges, np.float64)
            ang = self.angle_min + self.angle_increment * np.arange(r.shape[0])
        else:  # the newest 40 bins of the state, each at its bin's centre angle
            n_bins = (self.obs.shape[0] - 4) // 3
            r = self.obs[-4 - n_bins:-4].astype(np.float64) * d_max
            ang = -math.pi / 2 + (np.arange(n_bins) + 0.5) * math.pi / n_bins
        ok = np.isfinite(r) & (r < d_max)
        return np.stack([r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok])], axis=1)


# who decided the command a controller just returned (``Controller.last_source``): its learned policy,
# its PID tracker, or a classical planner; results report the PID's share (DESIGN.md section 7)
SOURCES = ("actor", "pid", "planner")


class Controller(Protocol):
    name: str
    last_source: str   # one of SOURCES, for the latest act(); read after act(), changes nothing

    def reset(self) -> None: ...

    def act(self, inp: ControlInput) -> tuple[float, float]: ...


def command_source(own: tuple[float, float] | None, executed: tuple[float, float], last_source: str) -> str:
    """Who decided an executed command (a Twist ``source``): ``own`` is the controller's command before
    the waypoint follower's safety stop, braking cap, spin recovery and shield (None when the follower
    did not ask the controller); a command the follower changed is the follower's ("override"), not
    the PID's or the actor's."""
    if own is None:
        return "follower"
    if abs(executed[0] - own[0]) > 1e-9 or abs(executed[1] - own[1]) > 1e-9:
        return "override"
    return last_source


@dataclass
class CommandTally:
    """The executed commands of an episode by source, for ``pid_share`` and ``override_share``."""

    commands: int = 0
    pid: int = 0
    override: int = 0

    def add(self, source: str) -> None:
        self.commands += 1
        self.pid += source == "pid"
        self.override += source == "override"

    def share(self, n: int) -> float | None:
        return n / self.commands if self.commands else None

    @property
    def pid_share(self) -> float | None:
        return self.share(self.pid)

    @property
    def override_share(self) -> float | None:
        return self.share(self.override)


def clip_command(v: float, w: float) -> tuple[float, float]:
    # min/max rather than np.clip: the same floats (NaN stays NaN), without numpy's ~5 us per scalar call
    return float(min(max(v, V_LIMITS[0]), V_LIMITS[1])), float(min(max(w, W_LIMITS[0]), W_LIMITS[1]))


def default_weights(name: str) -> Path:
    return WEIGHTS_DIR / f"{name}.safetensors"


def _pid(weights: str | None) -> Controller:
    from services.local_controller.pid import PIDController
    return PIDController()


def _dwa(weights: str | None) -> Controller:
    from services.local_controller.dwa import DWAController
    return DWAController()


def _ddpg(weights: str | None) -> Controller:
    from services.local_controller.learned import DDPGController
    return DDPGController.from_file(weights or default_weights("ddpg"))


def _dqn(weights: str | None) -> Controller:
    from services.local_controller.learned import DQNController
    return DQNController.from_file(weights or default_weights("dqn"))


def _oddpg(weights: str | None) -> Controller:
    from services.local_controller.oddpg import ODDPGController
    return ODDPGController.from_file(weights or default_weights("oddpg"))


def _oddpg_actor(weights: str | None) -> Controller:
    # ODDPG's weights without its Q-filter and PID: what the learned part does on its own
    from services.local_controller.learned import DDPGController
    return DDPGController.from_file(weights or default_weights("oddpg"), name="oddpg-actor")


CONTROLLERS: dict[str, Callable[[str | None], Controller]] = {
    "oddpg": _oddpg, "oddpg-actor": _oddpg_actor, "ddpg": _ddpg, "pid": _pid, "dwa": _dwa, "dqn": _dqn,
}


def make_controller(name: str, weights: str | Path | None = None) -> Controller:
    """A controller by registry name; learned ones load ``weights`` (default: the shipped file).

    Raises ValueError (one line, naming the problem) for an unknown name or unusable weights.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CONTROLLERS)})")
    return CONTROLLERS[name](str(weights) if weights is not None else None)
