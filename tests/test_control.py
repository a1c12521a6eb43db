"""LMDrive's PID controller pipeline, checked against hand-computed values.

Model frame: x right, y backward (forward = −y). The controller flips y, so forward = +y.
Turn PID: K_P 1.25, K_I 0.75, K_D 0.3, n 40. Speed PID: K_P 5.0, K_I 0.5, K_D 1.0, n 40.
"""
import math

import numpy as np
import pytest

from vldrive.control import PID, Controller, ControllerConfig, ControlOutput


def wps(p0, p1):
    """5 waypoints in the MODEL frame whose first two are p0, p1 (the rest are ignored)."""
    rest = [(p1[0], p1[1] - k) for k in (1.0, 2.0, 3.0)]
    return np.array([p0, p1, *rest], dtype=np.float64)


STRAIGHT = wps((0.0, -1.0), (0.0, -2.0))    # flipped: (0, 1), (0, 2); desired = 2·1 = 2.0
RIGHT = wps((0.5, -0.5), (1.5, -1.5))      # flipped: (0.5, 0.5), (1.5, 1.5); aim (1, 1)
LEFT = wps((-0.5, -0.5), (-1.5, -1.5))     # flipped aim (−1, 1)


def test_pid_first_and_second_step():
    pid = PID(K_P=1.25, K_I=0.75, K_D=0.3, n=40)
    assert pid.window == [0.0] * 40
    # first step from the zero window: integral = 0.5/40, derivative = 0.5 − 0
    # 1.25·0.5 + 0.75·0.0125 + 0.3·0.5 = 0.625 + 0.009375 + 0.15 = 0.784375
    assert pid.step(0.5) == pytest.approx(0.784375, abs=1e-12)
    # second step: window holds two 0.5 → integral = 1.0/40 = 0.025, derivative 0
    # 0.625 + 0.75·0.025 = 0.64375
    assert pid.step(0.5) == pytest.approx(0.64375, abs=1e-12)
    assert len(pid.window) == 40 and pid.window[-2:] == [0.5, 0.5]
    pid.reset()
    assert pid.window == [0.0] * 40


def test_pid_window_is_bounded_and_state_roundtrip():
    pid = PID(1.0, 1.0, 0.0, n=3)
    for e in (1.0, 2.0, 3.0, 4.0):
        pid.step(e)
    assert pid.window == [2.0, 3.0, 4.0]              # oldest error dropped
    other = PID(1.0, 1.0, 0.0, n=3)
    other.load_state_dict(pid.state_dict())
    # 1·5 + 1·mean(3, 4, 5) = 5 + 4 = 9
    assert other.step(5.0) == pytest.approx(9.0) == pid.step(5.0)
    with pytest.raises(ValueError, match=r"^window: "):
        other.load_state_dict({"window": [0.0, 1.0]})


def test_straight_ahead_full_throttle_clip():
    c = Controller()
    out = c.step(STRAIGHT, 1.0)
    assert isinstance(out, ControlOutput)
    assert out.desired_speed == pytest.approx(2.0)      # 2.0 · ‖(0,1) − (0,2)‖
    assert out.aim == pytest.approx((0.0, 1.5))          # forward is +y after the flip
    assert out.angle == pytest.approx(0.0, abs=1e-12)    # degrees(π/2 − atan2(1.5, 0)) / 90
    assert out.steer == pytest.approx(0.0, abs=1e-12)
    # Δ = clip(2.0 − 1.0, 0, 0.35) = 0.35 (Δ clip)
    assert out.delta == pytest.approx(0.35)
    # speed PID: 5·0.35 + 0.5·(0.35/40) + 1.0·0.35 = 1.75 + 0.004375 + 0.35 = 2.104375 → 0.75
    assert out.throttle == pytest.approx(0.75)
    assert out.brake is False
    assert c.speed_pid.window[-1] == pytest.approx(0.35)


def test_throttle_below_clip():
    c = Controller()
    out = c.step(STRAIGHT, 1.9)
    # ratio 1.9 / 2.0 = 0.95 ≤ 1.1 → no brake; Δ = 0.1
    # 5·0.1 + 0.5·(0.1/40) + 1.0·0.1 = 0.5 + 0.00125 + 0.1 = 0.60125
    assert out.brake is False
    assert out.throttle == pytest.approx(0.60125, abs=1e-12)


def test_right_and_left_turn_first_then_second_step():
    c = Controller()
    out = c.step(RIGHT, 2.0)
    # desired = 2·‖(1, 1)‖ = 2√2; 2.0 / 2√2 ≈ 0.707 → no brake
    assert out.desired_speed == pytest.approx(2 * math.sqrt(2))
    assert out.brake is False
    # aim (1, 1): atan2(1, 1) = π/4 → degrees(π/4) / 90 = 45 / 90 = 0.5 (positive = right)
    assert out.angle == pytest.approx(0.5)
    # turn PID first step 0.784375 (see above) → clip (unchanged) → ×0.8 = 0.6275
    assert out.steer == pytest.approx(0.6275, abs=1e-12)
    out2 = c.step(RIGHT, 2.0)
    # window accumulates: integral 2·0.5/40 = 0.025, derivative 0 → 0.64375 · 0.8 = 0.515
    assert out2.steer == pytest.approx(0.515, abs=1e-12)

    left = Controller().step(LEFT, 2.0)
    # aim (−1, 1): atan2(1, −1) = 3π/4 → π/2 − 3π/4 = −π/4 → −0.5 → steer −0.6275
    assert left.angle == pytest.approx(-0.5)
    assert left.steer == pytest.approx(-0.6275, abs=1e-12)


def test_steer_clipped_then_scaled():
    c = Controller()
    # Model (0, 1), (0, 2) means *backward*; flipped (0, −1), (0, −2), aim (0, −1.5):
    # atan2(−1.5, 0) = −π/2 → degrees(π) / 90 = 2.0
    out = c.step(wps((0.0, 1.0), (0.0, 2.0)), 1.0)
    assert out.aim == pytest.approx((0.0, -1.5))
    assert out.angle == pytest.approx(2.0)
    # 1.25·2 + 0.75·(2/40) + 0.3·2 = 2.5 + 0.0375 + 0.6 = 3.1375 → clip 1 → ×0.8 = 0.8
    assert out.steer == pytest.approx(0.8)


def test_y_flip_convention_and_input_untouched():
    model_wps = wps((1.0, -1.0), (1.0, -3.0))   # ahead-right in the model frame (forward = −y)
    before = model_wps.copy()
    out = Controller().step(model_wps, 2.0)
    # flipped (1, 1), (1, 3) → aim (1, 2): forward +y, right +x → positive angle
    assert out.aim == pytest.approx((1.0, 2.0))
    # degrees(π/2 − atan2(2, 1)) / 90 = degrees(atan(1/2)) / 90 ≈ 26.565 / 90
    assert out.angle == pytest.approx(math.degrees(math.atan(0.5)) / 90)
    assert out.steer > 0
    np.testing.assert_array_equal(model_wps, before)


def test_brake_when_desired_below_threshold_forces_throttle_zero():
    c = Controller()
    # flipped (0, 0), (0, 0.04) → desired = 2·0.04 = 0.08 < 0.1 → brake
    out = c.step(wps((0.0, 0.0), (0.0, -0.04)), 0.0)
    assert out.brake is True
    assert out.desired_speed == pytest.approx(0.08)
    # the speed PID is stepped anyway: Δ = clip(0.08 − 0, 0, 0.35) = 0.08 and it would give
    # 5·0.08 + 0.5·(0.08/40) + 0.08 = 0.481, but brake forces throttle 0
    assert c.speed_pid.window[-1] == pytest.approx(0.08)
    assert out.throttle == 0.0


def test_brake_zero_desired_speed_does_not_divide():
    out = Controller().step(wps((0.0, -1.0), (0.0, -1.0)), 3.0)   # wp0 == wp1 → desired 0
    assert out.desired_speed == 0.0 and out.brake is True and out.throttle == 0.0


def test_brake_on_speed_ratio():
    # desired 2.0; 2.3 / 2.0 = 1.15 > 1.1 → brake (Δ = clip(−0.3) = 0, throttle 0)
    out = Controller().step(STRAIGHT, 2.3)
    assert out.brake is True and out.throttle == 0.0 and out.delta == 0.0
    # 2.2 / 2.0 = 1.1 exactly, not > 1.1 → no brake (Δ = 0 → throttle 0 from the PID)
    out = Controller().step(STRAIGHT, 2.2)
    assert out.brake is False


def test_zero_speed_steering_rule():
    c = Controller()
    out = c.step(RIGHT, 0.005)        # speed < 0.01 → angle forced to 0 before the turn PID
    assert out.angle == 0.0 and out.steer == 0.0
    assert c.turn_pid.window == [0.0] * 40    # the PID did receive the 0

    c = Controller()
    c.step(RIGHT, 2.0)                          # window [..., 0.5]
    out = c.step(RIGHT, 0.005)                  # window [..., 0.5, 0]
    # 1.25·0 + 0.75·(0.5/40) + 0.3·(0 − 0.5) = 0.009375 − 0.15 = −0.140625 → ×0.8 = −0.1125
    assert c.turn_pid.window[-2:] == [0.5, 0.0]
    assert out.steer == pytest.approx(-0.1125, abs=1e-12)


def test_copy_is_independent():
    c = Controller()
    c.step(RIGHT, 2.0)
    snapshot = c.state_dict()
    d = c.copy()
    out_d = d.step(RIGHT, 2.0)
    assert c.state_dict() == snapshot           # stepping the copy left the original alone
    out_c = c.step(RIGHT, 2.0)
    assert out_c == out_d                        # same state → same output
    assert out_c.steer == pytest.approx(0.515, abs=1e-12)


def test_state_dict_restore_and_rejected_input_leaves_state():
    c = Controller()
    c.step(RIGHT, 2.0)
    snapshot = c.state_dict()
    with pytest.raises(ValueError, match=r"^waypoints: "):
        c.step(np.zeros((5, 3)), 1.0)
    with pytest.raises(ValueError, match=r"^waypoints: "):
        c.step(np.full((5, 2), np.nan), 1.0)
    with pytest.raises(ValueError, match=r"^speed: "):
        c.step(STRAIGHT, float("inf"))
    with pytest.raises(ValueError, match=r"^speed: "):
        c.step(STRAIGHT, -1.0)
    assert c.state_dict() == snapshot
    first = c.step(RIGHT, 2.0)
    c.load_state_dict(snapshot)
    assert c.step(RIGHT, 2.0) == first
    with pytest.raises(ValueError, match=r"^speed\.window: "):
        c.load_state_dict({"turn": snapshot["turn"], "speed": {"window": [1.0]}})
    c.reset()
    assert c.state_dict() == Controller().state_dict()


def test_config_defaults_are_lmdrive():
    cfg = ControllerConfig()
    assert (cfg.turn_KP, cfg.turn_KI, cfg.turn_KD, cfg.turn_n) == (1.25, 0.75, 0.3, 40)
    assert (cfg.speed_KP, cfg.speed_KI, cfg.speed_KD, cfg.speed_n) == (5.0, 0.5, 1.0, 40)
    assert (cfg.brake_speed, cfg.brake_ratio, cfg.clip_delta, cfg.max_throttle) == (
        0.1, 1.1, 0.35, 0.75)
    assert (cfg.steer_scale, cfg.speed_factor, cfg.zero_speed, cfg.brake_threshold) == (
        0.8, 2.0, 0.01, 0.05)
    assert ControllerConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("kwargs, field", [
    ({"turn_n": 0}, "turn_n"),
    ({"speed_n": 2.5}, "speed_n"),
    ({"max_throttle": 1.5}, "max_throttle"),
    ({"clip_delta": float("nan")}, "clip_delta"),
    ({"turn_KP": -1.0}, "turn_KP"),
    ({"brake_ratio": 0.0}, "brake_ratio"),
    ({"steer_scale": "0.8"}, "steer_scale"),
])
def test_config_validation_names_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"^{field}: "):
        ControllerConfig(**kwargs)


def test_config_from_dict_unknown_field():
    with pytest.raises(ValueError, match=r"^turn_kp: unknown"):
        ControllerConfig.from_dict({"turn_kp": 1.0})
