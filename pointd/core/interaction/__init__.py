"""Per user x robot interaction state machines (thesis 3.4, 4.4, 5, 6).

Pure and deterministic: every method takes the time as an argument and
returns its effects (device actions and events) through an `Effects`
collector; nothing here reads a clock or does I/O. The `Engine` facade in
`pointd.core.engine` owns one `Interaction` and feeds it device inputs.

Flows
-----
* Take off / start: the first button press takes off every landed robot the
  user may use; the next press starts the interaction.
* Point to engage (robot frame known, ch. 5.1): pointing at a robot and holding
  still `engage_hold_s` engages it: vibration, jump, primary workspace.
* Localization from motion (frame unknown, ch. 4.4 / 5.2): every available
  robot flies its own pattern around its current pose; the user follows one;
  the robot whose online localizer fits with the smallest residual is
  identified, gets T_hr and is engaged; the others return and hover.
* Following: the robot tracks the pointed location on the active workspace
  surface (cylinder; the trigger held = horizontal plane, refused near eye
  height), or in "ground" mode hovers over the pointed floor spot (ch. 6).
  With `clutch` it follows only while the clutch button is held.
* Landing by pointing (ch. 6.4): hold still `land_hold_s`, a countdown of
  `countdown_ticks` vibrations one second apart, movement cancels; the robot
  moves above the ground spot under the pointed location, then lands.
* Stale IMU data: the robot holds position and the user must re-engage.
Faults (see SafetyConfig)
-------------------------
* IMU: a sample older than the last one (a late burst) is dropped. One
  implying an implausibly fast rotation (a quaternion jump) is rejected as a
  glitch; if the next sample agrees with it, the orientation really changed
  (fusion reset): a fault, the robot holds as for stale data and the new
  orientation is the reference. When it comes back after a hold the user feels a
  `reconnected` buzz and the wearable's LED is sent again.
* Robot link down (driver state, or no pose for `robot_stale_timeout_s`): the
  robot is LOST, detached, and nothing is streamed to it. When it returns and
  still flies, `on_link_loss` decides (hover, land, return home, or leave it to
  its own failsafe).
* A robot that reports FLYING while the engine thinks it is landed (first
  contact after a daemon restart) is adopted in hover, never sent a takeoff.
"""

from pointd.core.interaction.machine import Interaction
from pointd.core.interaction.patterns import (
    PATTERN_RATES,
    PATTERNS,
    VERTICAL_AMPLITUDE,
    VERTICAL_RATE,
    pattern_offset,
    session_patterns,
)
from pointd.core.interaction.tracks import (
    AIRBORNE,
    SELECTABLE,
    TAKEOFF_TIMEOUT_S,
    Effects,
    Frame,
    RobotMode,
    RobotTrack,
    UserPhase,
    UserTrack,
    to_h,
    to_r,
)

__all__ = [
    "AIRBORNE",
    "PATTERNS",
    "PATTERN_RATES",
    "SELECTABLE",
    "TAKEOFF_TIMEOUT_S",
    "VERTICAL_AMPLITUDE",
    "VERTICAL_RATE",
    "Effects",
    "Frame",
    "Interaction",
    "RobotMode",
    "RobotTrack",
    "UserPhase",
    "UserTrack",
    "pattern_offset",
    "session_patterns",
    "to_h",
    "to_r",
]
