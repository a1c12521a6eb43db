"""LMDrive's low-level controller: 5 waypoints + speed → steer / throttle / brake.

numpy only (no torch): the server runs one :class:`Controller` per vehicle after every model
step, and the simulator can use it without torch. All mutable state (the two PID error windows)
lives here, never in an ``nn.Module``.

Coordinate convention
---------------------
The model's waypoint head predicts 5 waypoints (0.5 s apart, 2.5 s horizon) in the **model
frame**: metres, ego-centred, ``x`` to the right and ``y`` backward, i.e. driving forward means
*negative* ``y``. :meth:`Controller.step` takes waypoints in that frame and, exactly like
LMDrive, first flips ``y`` (``wp[:, 1] *= -1``) so that forward is ``+y`` (x right, y forward).
In the flipped frame a point straight ahead, ``(0, d)``, gives ``atan2(d, 0) = π/2`` and an
angle of 0; a point to the right (``x > 0``) gives a positive angle and a positive steer
(CARLA: positive steer turns right).

Pipeline (LMDrive's order, kept exactly)
----------------------------------------
1. ``wp[:, 1] *= -1``; ``desired = speed_factor · ‖wp0 − wp1‖`` (2.0 · metres per 0.5 s = m/s).
2. ``brake = desired < brake_speed or speed / desired > brake_ratio`` (the first condition is
   evaluated first, so ``desired == 0`` never divides).
3. ``aim = (wp0 + wp1) / 2``; ``angle = degrees(π/2 − atan2(aim_y, aim_x)) / 90``; if
   ``speed < zero_speed`` the angle is set to 0 *before* the turn PID, so the PID window still
   receives that 0; ``steer = clip(turn_pid.step(angle), −1, 1) · steer_scale``.
4. ``delta = clip(desired − speed, 0, clip_delta)``; the speed PID is *always* stepped (also when
   braking); ``throttle = clip(speed_pid.step(delta), 0, max_throttle)``; 0 when braking.
5. Brake becomes 0/1; a brake value below ``brake_threshold`` becomes 0, and a brake above it
   forces the throttle to 0.

Per-request atomicity: :meth:`Controller.step` validates its inputs before touching any state,
and :meth:`Controller.copy` / :meth:`Controller.state_dict` let a caller snapshot and restore
the PID windows cheaply.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

__all__ = ["PID", "ControllerConfig", "ControlOutput", "Controller"]


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"{name}: {msg}")


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


class PID:
    """PID over a zero-initialised window of the last ``n`` errors (LMDrive's PIDController).

    ``step(e)``: append ``e``; integral = mean of the window (zeros included, so the first
    step gives ``e / n``); derivative = ``window[-1] − window[-2]``;
    out = ``K_P·e + K_I·integral + K_D·derivative``.
    """

    def __init__(self, K_P: float = 1.0, K_I: float = 0.0, K_D: float = 0.0, n: int = 20):
        _check(isinstance(n, int) and not isinstance(n, bool) and n > 0, "n",
               f"must be a positive integer, got {n!r}")
        for name, value in (("K_P", K_P), ("K_I", K_I), ("K_D", K_D)):
            _check(_is_real(value) and math.isfinite(value), name,
                   f"must be a finite number, got {value!r}")
        self.K_P = float(K_P)
        self.K_I = float(K_I)
        self.K_D = float(K_D)
        self.n = n
        self._window: deque[float] = deque([0.0] * n, maxlen=n)

    def step(self, error: float) -> float:
        error = float(error)
        self._window.append(error)
        if len(self._window) >= 2:
            integral = float(np.mean(self._window))
            derivative = self._window[-1] - self._window[-2]
        else:  # n == 1: LMDrive's guard (integral and derivative are 0)
            integral = 0.0
            derivative = 0.0
        return self.K_P * error + self.K_I * integral + self.K_D * derivative

    @property
    def window(self) -> list[float]:
        """The current error window, oldest first (a copy)."""
        return list(self._window)

    def reset(self) -> None:
        self._window = deque([0.0] * self.n, maxlen=self.n)

    def state_dict(self) -> dict[str, list[float]]:
        return {"window": list(self._window)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        window = state.get("window") if isinstance(state, dict) else None
        _check(isinstance(window, (list, tuple)) and len(window) == self.n, "window",
               f"must be a list of {self.n} numbers")
        values = [float(v) for v in window]
        _check(all(math.isfinite(v) for v in values), "window", "must hold finite numbers")
        self._window = deque(values, maxlen=self.n)

    def copy(self) -> PID:
        new = PID.__new__(PID)
        new.K_P, new.K_I, new.K_D, new.n = self.K_P, self.K_I, self.K_D, self.n
        new._window = deque(self._window, maxlen=self.n)
        return new

    def __repr__(self) -> str:
        return f"PID(K_P={self.K_P}, K_I={self.K_I}, K_D={self.K_D}, n={self.n})"


@dataclass
class ControllerConfig:
    """LMDrive's controller constants (the defaults are LMDrive's exact values)."""
    turn_KP: float = 1.25
    turn_KI: float = 0.75
    turn_KD: float = 0.3
    turn_n: int = 40
    speed_KP: float = 5.0
    speed_KI: float = 0.5
    speed_KD: float = 1.0
    speed_n: int = 40
    brake_speed: float = 0.1      # desired speed below this (m/s) → brake
    brake_ratio: float = 1.1      # speed / desired above this → brake
    clip_delta: float = 0.35      # speed error fed to the speed PID is clipped to [0, clip_delta]
    max_throttle: float = 0.75
    steer_scale: float = 0.8      # applied after clipping the turn PID output to [-1, 1]
    speed_factor: float = 2.0     # desired speed = speed_factor · ‖wp0 − wp1‖ (wps 0.5 s apart)
    zero_speed: float = 0.01      # below this ego speed the steering angle is forced to 0
    brake_threshold: float = 0.05  # brake values below this become 0; above it throttle = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("turn_n", "speed_n"):
                _check(isinstance(value, int) and not isinstance(value, bool) and value > 0,
                       f.name, f"must be a positive integer, got {value!r}")
                continue
            _check(_is_real(value) and math.isfinite(value), f.name,
                   f"must be a finite number, got {value!r}")
        for name in ("turn_KP", "turn_KI", "turn_KD", "speed_KP", "speed_KI", "speed_KD",
                     "brake_speed", "zero_speed", "brake_threshold"):
            _check(getattr(self, name) >= 0, name, f"must be >= 0, got {getattr(self, name)!r}")
        for name in ("brake_ratio", "clip_delta", "max_throttle", "steer_scale", "speed_factor"):
            _check(getattr(self, name) > 0, name, f"must be > 0, got {getattr(self, name)!r}")
        _check(self.max_throttle <= 1.0, "max_throttle",
               f"must be <= 1, got {self.max_throttle!r}")
        _check(self.steer_scale <= 1.0, "steer_scale",
               f"must be <= 1, got {self.steer_scale!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ControllerConfig:
        known = {f.name for f in fields(cls)}
        for key in data:
            _check(key in known, str(key), "unknown controller config field")
        return cls(**data)


@dataclass(frozen=True)
class ControlOutput:
    """One control decision. ``steer`` ∈ [−steer_scale, steer_scale] (positive = right),
    ``throttle`` ∈ [0, max_throttle], ``brake`` is 0/1 (a bool); the rest is diagnostics."""
    steer: float
    throttle: float
    brake: bool
    desired_speed: float          # m/s
    aim: tuple[float, float]      # (x right, y forward) after the flip, metres
    angle: float                  # turn PID input (0 when speed < zero_speed)
    delta: float                  # speed PID input, clip(desired − speed, 0, clip_delta)

    def to_dict(self) -> dict[str, Any]:
        return {"steer": self.steer, "throttle": self.throttle, "brake": self.brake,
                "desired_speed": self.desired_speed, "aim": list(self.aim),
                "angle": self.angle, "delta": self.delta}


class Controller:
    """Per-vehicle controller: a turn PID and a speed PID with LMDrive's pipeline."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = config if config is not None else ControllerConfig()
        c = self.config
        self.turn_pid = PID(c.turn_KP, c.turn_KI, c.turn_KD, c.turn_n)
        self.speed_pid = PID(c.speed_KP, c.speed_KI, c.speed_KD, c.speed_n)

    @staticmethod
    def _validate(waypoints: Any, speed: Any) -> tuple[np.ndarray, float]:
        try:
            wp = np.array(waypoints, dtype=np.float64)  # a copy: the caller's array is untouched
        except (TypeError, ValueError):
            raise ValueError("waypoints: must be a numeric array of shape (N, 2)") from None
        _check(wp.ndim == 2 and wp.shape[0] >= 2 and wp.shape[1] == 2, "waypoints",
               f"must have shape (N >= 2, 2), got {tuple(wp.shape)}")
        _check(bool(np.all(np.isfinite(wp))), "waypoints", "must be finite")
        if isinstance(speed, np.ndarray) and speed.size == 1:
            speed = speed.reshape(()).item()
        _check(_is_real(speed), "speed", f"must be a number, got {type(speed).__name__}")
        speed = float(speed)
        _check(math.isfinite(speed) and speed >= 0.0, "speed",
               f"must be finite and >= 0, got {speed!r}")
        return wp, speed

    def step(self, waypoints: Any, speed: float) -> ControlOutput:
        """waypoints: (N >= 2, 2) in the model frame (forward = −y); speed: ego speed in m/s.

        Inputs are validated before any state changes (ValueError naming ``waypoints`` or
        ``speed``); only wp0 and wp1 are used, as in LMDrive.
        """
        c = self.config
        wp, speed = self._validate(waypoints, speed)
        wp[:, 1] *= -1.0                                   # model frame → forward = +y

        desired_speed = float(np.linalg.norm(wp[0] - wp[1])) * c.speed_factor
        brake = desired_speed < c.brake_speed or (speed / desired_speed) > c.brake_ratio

        aim = (wp[1] + wp[0]) / 2.0
        angle = math.degrees(math.pi / 2 - math.atan2(aim[1], aim[0])) / 90.0
        if speed < c.zero_speed:
            angle = 0.0                                    # before the PID: its window gets 0
        steer = self.turn_pid.step(angle)
        steer = float(np.clip(steer, -1.0, 1.0)) * c.steer_scale

        delta = float(np.clip(desired_speed - speed, 0.0, c.clip_delta))
        throttle = self.speed_pid.step(delta)              # stepped even when braking
        throttle = float(np.clip(throttle, 0.0, c.max_throttle))
        throttle = throttle if not brake else 0.0

        brake_value = 1.0 if brake else 0.0
        if brake_value < c.brake_threshold:
            brake_value = 0.0
        if brake_value > c.brake_threshold:
            throttle = 0.0

        return ControlOutput(steer=steer, throttle=throttle, brake=brake_value > 0.0,
                             desired_speed=desired_speed, aim=(float(aim[0]), float(aim[1])),
                             angle=float(angle), delta=delta)

    def reset(self) -> None:
        self.turn_pid.reset()
        self.speed_pid.reset()

    def copy(self) -> Controller:
        """An independent controller with the same config and PID windows (O(n) floats)."""
        new = Controller.__new__(Controller)
        new.config = self.config   # treated as immutable after construction
        new.turn_pid = self.turn_pid.copy()
        new.speed_pid = self.speed_pid.copy()
        return new

    def state_dict(self) -> dict[str, dict[str, list[float]]]:
        return {"turn": self.turn_pid.state_dict(), "speed": self.speed_pid.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check(isinstance(state, dict) and "turn" in state and "speed" in state, "state",
               "must have 'turn' and 'speed' entries")
        turn, speed = self.turn_pid.copy(), self.speed_pid.copy()
        try:
            turn.load_state_dict(state["turn"])
        except ValueError as e:
            raise ValueError(f"turn.{e}") from None
        try:
            speed.load_state_dict(state["speed"])
        except ValueError as e:
            raise ValueError(f"speed.{e}") from None
        self.turn_pid, self.speed_pid = turn, speed   # all-or-nothing
