"""Stored body calibrations: one JSON file per user in the state directory, used at next start.

The engine fits (pointd.core.interaction.calibrating) and emits `body_calibrated`; the
`CalibrationStore` observer writes the result to `<calibration_dir>/<user>.json`, where
`calibration_dir` (top-level config key, default "calibration") is under $STATE_DIRECTORY
(systemd's StateDirectory, /var/lib/pointd) unless absolute, else under the working directory.
`load_config` applies what is stored (`apply_stored`): the user's body, yaw origin and pitch
bias; `pointd check-config` says which users are calibrated.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

from pointd.core.calibration import BodyCalibration
from pointd.core.settings import UserSpec

log = logging.getLogger(__name__)

DEFAULT_DIR = "calibration"


def calibration_dir(configured: str = DEFAULT_DIR, env: Mapping[str, str] | None = None) -> Path:
    """The folder of stored calibrations: absolute as given, else under $STATE_DIRECTORY."""
    env = os.environ if env is None else env
    folder = Path(configured).expanduser()
    if folder.is_absolute():
        return folder
    state = env.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) / folder if state else folder


def save(folder: Path, user: str, data: Mapping) -> Path:
    """Write one user's calibration atomically (a crash never leaves half a file)."""
    BodyCalibration.from_dict(dict(data))  # refuse to store what could not be loaded
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{user}.json"
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{user}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(dict(data), fh, indent=1)
    os.replace(tmp, path)
    return path


def load(folder: Path, user: str) -> BodyCalibration | None:
    """A user's stored calibration, None if there is none; a corrupt file is logged, ignored."""
    path = folder / f"{user}.json"
    try:
        return BodyCalibration.from_dict(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("ignoring stored calibration %s: %s", path, exc)
        return None


def apply(spec: UserSpec, cal: BodyCalibration) -> UserSpec:
    """`spec` with the calibrated body (handedness kept), yaw origin and pitch bias."""
    body = replace(cal.body, handedness=spec.body.handedness)
    return replace(spec, body=body, yaw_offset=cal.yaw_offset, pitch_offset=cal.pitch_offset)


def apply_stored(users: Sequence[UserSpec], folder: Path) -> tuple[tuple[UserSpec, ...], set[str]]:
    """Users with their stored calibrations applied, and the names of those calibrated."""
    out, done = [], set()
    for spec in users:
        cal = load(folder, spec.name)
        if cal is not None and spec.model == "eye-finger":
            out.append(apply(spec, cal))
            done.add(spec.name)
        else:
            out.append(spec)
    return tuple(out), done


class CalibrationStore:
    """Observer that stores every accepted body calibration (event `body_calibrated`)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Raw inputs are not needed."""

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: Sequence) -> None:
        """Nothing per tick."""

    def on_events(self, events: Sequence) -> None:
        """Write each user's new calibration; a failure is logged, never raised."""
        for e in events:
            if getattr(e, "kind", None) != "body_calibrated":
                continue
            user, data = e.data.get("user"), e.data.get("calibration")
            try:
                path = save(self.folder, str(user), data)
                log.info("stored the body calibration of %s in %s", user, path)
            except (OSError, ValueError, TypeError) as exc:
                log.error("could not store the calibration of %s: %s", user, exc)

    def close(self) -> None:
        """Nothing to release."""
