"""An encoder-less stepper joint: quantised steps, backlash as a play operator, lost steps.

The motor turns by whole microsteps. Between motor and joint sits the gearbox
play: the joint follows the motor only once the motor has taken up the play
(a play, or backlash, operator). A move faster than the pull-out speed loses a
random share of its steps; a load above the holding torque makes the rotor slip
by a pole pair (4 full steps) at a time. Nothing of this is reported: the
firmware keeps counting the steps it sent.
"""

from __future__ import annotations

import numpy as np

from drivers.rigs import JointSpec


def play(output: float, motor: float, width: float) -> float:
    """One update of the play operator: where the joint sits after the motor moved.

    Parameters
    ----------
    output : float
        Joint position before (rad or m).
    motor : float
        Motor position, referred to the joint side (rad or m).
    width : float
        Total play (rad or m); the joint lags the motor by at most ``width / 2``.
    """
    half = width / 2.0
    return min(max(output, motor - half), motor + half)


def trapezoid(fraction: float, ramp: float = 0.2) -> float:
    """Share of a move done at time ``fraction`` of its duration, with speed ramps.

    Acceleration and deceleration take ``ramp`` of the time each, as a stepper
    controller's acceleration planner would; the peak speed is ``1 / (1 - ramp)``
    times the mean.
    """
    f = min(max(fraction, 0.0), 1.0)
    if ramp == 0:
        return f
    peak = 1.0 / (1.0 - ramp)
    if f < ramp:
        return 0.5 * peak * f * f / ramp
    if f > 1.0 - ramp:
        return 1.0 - 0.5 * peak * (1.0 - f) ** 2 / ramp
    return peak * (f - ramp / 2)


class Stepper:
    """The motor and gearbox of one joint.

    Parameters
    ----------
    spec : JointSpec
    position : float
        True joint position at power-up (rad or m).
    backlash : bool
        Whether the play of ``spec.backlash`` is there.
    lost_steps : bool
        Whether too-fast moves and overloads lose steps.
    rng : numpy.random.Generator
        Draws the initial play state and lost steps.
    """

    def __init__(self, spec: JointSpec, position: float, *, backlash: bool, lost_steps: bool,
                 rng: np.random.Generator):
        self.spec = spec
        self.width = spec.backlash if backlash else 0.0
        self.lost_steps_enabled = lost_steps
        self.rng = rng
        # Which side of the play the gears rest on at power-up is unknown.
        self.motor = position + rng.uniform(-0.5, 0.5) * self.width
        self.output = position
        self.steps_sent = 0          # what firmware counted
        self.steps_lost = 0          # signed: steps the motor did not turn by
        self._from = self._to = self.motor

    def begin_move(self, steps: int, duration_s: float) -> int:
        """Start a move of ``steps`` microsteps over ``duration_s``; returns the steps lost.

        A share of the steps is lost when the speed exceeds the pull-out speed:
        0 at the limit, growing to 90% at twice it and beyond.
        """
        self.steps_sent += steps
        lost = 0
        if steps and self.lost_steps_enabled and duration_s > 0:
            speed = abs(steps) * self.spec.step / duration_s
            excess = speed / self.spec.max_speed - 1.0
            if excess > 0:
                lost = int(self.rng.binomial(abs(steps), min(0.9, excess)))
        turned = steps - int(np.sign(steps)) * lost
        self.steps_lost += steps - turned
        self._from, self._to = self.motor, self.motor + turned * self.spec.step
        return steps - turned

    def advance(self, fraction: float) -> float:
        """Motor at ``fraction`` (0-1) of the current move; returns the joint target (rad or m)."""
        self.motor = self._from + (self._to - self._from) * min(max(fraction, 0.0), 1.0)
        self.output = play(self.output, self.motor, self.width)
        return self.output

    def slip(self, joint_position: float) -> bool:
        """Let the rotor slip a pole pair back toward the load when it has fallen behind.

        Called when the joint's actuator is saturated (the load exceeds the holding
        torque); a lag over 2 full steps makes the rotor jump 4 full steps.
        """
        if not self.lost_steps_enabled:
            return False
        lag = self.output - joint_position
        if abs(lag) <= 2 * self.spec.full_step:
            return False
        jump = 4 * self.spec.full_step * np.sign(lag)
        self.motor -= jump
        self._from -= jump
        self._to -= jump
        self.output = play(self.output, self.motor, self.width)
        self.steps_lost += int(round(jump / self.spec.step))
        return True
