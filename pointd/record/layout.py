"""The Foxglove layout for a configuration's names: the 3D scene, the event log, a plot of
each user's pointed target and each robot's position, and their state transitions.

`pointd layout --config FILE` writes it; config/foxglove-layout.json is the one for
config/sim.toml (tests/test_first_day.py keeps the two equal). Topics follow
pointd.record.recorder.
"""

from __future__ import annotations

from collections.abc import Sequence

_AXES = ("x", "y", "z")


def _path(value: str, label: str) -> dict:
    return {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label}


def foxglove_layout(users: Sequence[str], robots: Sequence[str]) -> dict:
    """A Foxglove layout (import it in Foxglove or Lichtblick) for these user and robot names."""
    plot = [
        _path(f"/user/{u}/ray.target[{i}]", f"{u} target {a}")
        for u in users
        for i, a in enumerate(_AXES)
    ] + [
        _path(f"/robot/{r}/state.position_h[{i}]", f"{r} {a}")
        for r in robots
        for i, a in enumerate(_AXES)
    ]
    states = []
    for u in users:
        states += [
            {"value": f"/user/{u}/ray.state", "timestampMethod": "receiveTime", "label": u},
            {
                "value": f"/user/{u}/ray.workspace",
                "timestampMethod": "receiveTime",
                "label": f"{u} workspace",
            },
        ]
    states += [
        {"value": f"/robot/{r}/state.state", "timestampMethod": "receiveTime", "label": r}
        for r in robots
    ]
    return {
        "configById": {
            "3D!pointd-scene": {
                "cameraState": {
                    "distance": 9.0,
                    "perspective": True,
                    "phi": 55.0,
                    "thetaOffset": 200.0,
                    "targetOffset": [1.5, 0.0, 0.8],
                    "target": [0, 0, 0],
                    "targetOrientation": [0, 0, 0, 1],
                    "fovy": 45,
                    "near": 0.05,
                    "far": 500,
                },
                "followMode": "follow-none",
                "followTf": "H",
                "scene": {"enableStats": False, "transforms": {"showLabel": False}},
                "transforms": {},
                "topics": {"/scene": {"visible": True}},
                "layers": {
                    "grid": {
                        "visible": True,
                        "layerId": "foxglove.Grid",
                        "frameId": "H",
                        "size": 10,
                        "divisions": 10,
                        "lineWidth": 1,
                        "color": "#248eff55",
                        "position": [0, 0, 0],
                        "rotation": [0, 0, 0],
                        "order": 1,
                    }
                },
                "publish": {"type": "point"},
                "imageMode": {},
            },
            "Log!pointd-log": {"searchTerms": [], "minLogLevel": 1, "topicToRender": "/log"},
            "Plot!pointd-target": {
                "title": "pointed targets and robots (user frame H) [m]",
                "paths": plot,
                "showLegend": True,
                "legendDisplay": "floating",
                "showPlotValuesInLegend": False,
                "isSynced": True,
                "xAxisVal": "timestamp",
                "sidebarDimension": 240,
            },
            "StateTransitions!pointd-states": {"paths": states, "isSynced": True},
            "RawMessages!pointd-state": {
                "diffEnabled": False,
                "diffMethod": "custom",
                "diffTopicPath": "",
                "showFullMessageForDiff": False,
                "topicPath": "/state",
                "fontSize": 12,
            },
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row",
            "first": "3D!pointd-scene",
            "second": {
                "direction": "column",
                "first": "Log!pointd-log",
                "second": {
                    "direction": "column",
                    "first": "Plot!pointd-target",
                    "second": {
                        "direction": "row",
                        "first": "StateTransitions!pointd-states",
                        "second": "RawMessages!pointd-state",
                        "splitPercentage": 55,
                    },
                    "splitPercentage": 50,
                },
                "splitPercentage": 30,
            },
            "splitPercentage": 60,
        },
    }
