"""Feedback mapping in one place: LED colours per state, haptics per event.

Thesis ch. 6.1/6.3: blue while the robot is on its own (and while it is being
localized), blinking green while the user is in control, yellow dimming while
it is about to land or be released, and a vibration for every discrete event
(engaged 200 ms, one short buzz per landing-countdown second, a long buzz when
a request is refused). Change the look of the system here and nowhere else.
"""

from __future__ import annotations

from pointd.core.types import Haptic, Led, LedMode

BLUE = (0, 0, 255)
GREEN = (0, 255, 0)
YELLOW = (255, 200, 0)
RED = (255, 0, 0)
PURPLE = (160, 0, 255)
WHITE = (255, 255, 255)
OFF_RGB = (0, 0, 0)

#: Robot LED per interaction state of the robot.
ROBOT_LEDS: dict[str, Led] = {
    "landed": Led(OFF_RGB, LedMode.OFF),
    "taking_off": Led(BLUE, LedMode.BLINK),
    "autonomous": Led(BLUE, LedMode.SOLID),
    "localizing": Led(BLUE, LedMode.PULSE),
    "selected": Led(PURPLE, LedMode.SOLID),
    "following": Led(GREEN, LedMode.BLINK),
    "paused": Led(GREEN, LedMode.SOLID),
    "countdown": Led(YELLOW, LedMode.PULSE),
    "approach": Led(YELLOW, LedMode.SOLID),
    "landing": Led(YELLOW, LedMode.BLINK),
    "hold": Led(RED, LedMode.BLINK),
    "emergency": Led(RED, LedMode.SOLID),
    "lost": Led(RED, LedMode.BLINK),
    "returning": Led(YELLOW, LedMode.SOLID),
}

#: Wearable LED per interaction phase of the user.
USER_LEDS: dict[str, Led] = {
    "idle": Led(OFF_RGB, LedMode.OFF),
    "ready": Led(BLUE, LedMode.SOLID),
    "selecting": Led(PURPLE, LedMode.PULSE),
    "localizing": Led(BLUE, LedMode.PULSE),
    "calibrating": Led(PURPLE, LedMode.BLINK),
    "following": Led(GREEN, LedMode.SOLID),
    "paused": Led(GREEN, LedMode.BLINK),
    "countdown": Led(YELLOW, LedMode.PULSE),
    "landing": Led(YELLOW, LedMode.SOLID),
}

#: Vibration per event kind; events not listed here do not vibrate.
HAPTICS: dict[str, Haptic] = {
    "engaged": Haptic(100.0, 200.0),
    "identified": Haptic(100.0, 200.0),
    "localizing": Haptic(60.0, 100.0),
    "calibrating": Haptic(60.0, 100.0),
    "body_calibrated": Haptic(100.0, 200.0),
    "refused": Haptic(100.0, 500.0),
    "landing_tick": Haptic(80.0, 120.0),
    "landing_cancelled": Haptic(50.0, 60.0),
    "landed": Haptic(100.0, 300.0),
    "released": Haptic(60.0, 150.0),
    "hold": Haptic(100.0, 400.0),
    "reconnected": Haptic(80.0, 150.0),
}


def robot_led(state: str) -> Led:
    """LED for a robot in `state` (unknown states show red blinking)."""
    return ROBOT_LEDS.get(state, Led(RED, LedMode.BLINK))


def user_led(phase: str) -> Led:
    """LED for a wearable whose user is in `phase`."""
    return USER_LEDS.get(phase, Led(OFF_RGB, LedMode.OFF))


def haptic_for(event: str) -> Haptic | None:
    """Vibration to play for `event`, or None if that event is silent."""
    return HAPTICS.get(event)
