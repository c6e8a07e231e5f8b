"""The daemon observers of the thesis's other ways in, built from the config: MQTT lights
for `[[things]]` (drivers.mqtt_things), laser turrets for `[[turrets]]` (drivers.laser), an offline recognizer for `[speech]`
(drivers.speech_vosk or drivers.speech_pocketsphinx), user poses over Zenoh for `[tracking]` (drivers.user_pose), a wrist
camera for `[camera]` (drivers.aruco_camera). Each optional stack is imported only when configured,
so a missing extra fails only for the section that needs it, with a message naming it."""

from __future__ import annotations

from typing import Any

from pointd.runtime.modalities_config import parse_speech, parse_tracking


def observers(config: Any) -> list[Any]:
    """Observers for the configured modalities; RuntimeError naming a missing extra."""
    out: list[Any] = []
    tracked = parse_tracking(config.raw)
    if tracked:
        from drivers.user_pose import UserPoses

        out.append(UserPoses(config.node, tracked))
    if config.engine.things:
        from drivers.mqtt_things import MqttThings

        out.append(MqttThings.from_config(config.raw))
    if config.engine.turrets:
        from drivers.laser import LaserTurrets

        out.append(LaserTurrets.from_config(config.engine.turrets, config.raw))
    if "camera" in config.raw:
        from drivers.aruco_camera import ArucoCamera, Intrinsics

        c = config.raw["camera"]
        intr = Intrinsics(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]),
                          tuple(float(v) for v in c.get("dist", ())))  # fmt: skip
        out.append(
            ArucoCamera(
                c["source"], intr, float(c.get("marker_size_m", 0.08)), user=c.get("user"),
                dictionary=str(c.get("dictionary", "DICT_4X4_50")), max_fps=float(c.get("max_fps", 30.0)),
            )
        )  # fmt: skip
    speech = parse_speech(config.raw)
    if speech is not None:
        if speech.get("recognizer", "vosk") == "pocketsphinx":
            from drivers.speech_pocketsphinx import SphinxListener as listener
        else:
            from drivers.speech_vosk import VoskListener as listener

        out.append(
            listener(
                speech.get("model"), user=speech.get("user"), device=speech.get("device"),
                samplerate=int(speech.get("samplerate", 16000)), restrict=bool(speech.get("restrict", True)),
            )
        )  # fmt: skip
    return out
