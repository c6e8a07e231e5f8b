"""A wrist camera that sees ArUco markers on robots (thesis 4.2, 5.2.1), with OpenCV.

Frames come from OpenCV's capture API (`cv2.VideoCapture`: a device number, a video file, an
image sequence such as ``frames/%03d.png``, or a stream URL); markers are found with
`cv2.aruco.ArucoDetector` and each one's pose in the camera frame is solved from its four
corners with `cv2.solvePnP` (IPPE_SQUARE, the square-marker solver) and the camera's
intrinsics. Every detection goes to `Engine.on_marker` on the event loop, where
pointd.core.markers turns it into T_hr and an instant selection. Needs the `markers` extra
(``pip install 'pointd[markers]'``, OpenCV with its aruco module).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.passive import PassiveObserver
from pointd.runtime import versions

log = logging.getLogger(__name__)

MISSING = "fiducial markers need the 'markers' extra: pip install 'pointd[markers]' (OpenCV)"


def cv2_module() -> Any:
    """OpenCV, or RuntimeError naming the extra."""
    try:
        import cv2
    except ImportError:
        raise RuntimeError(MISSING) from None
    if not hasattr(cv2, "aruco"):
        raise RuntimeError(MISSING + "; this OpenCV has no aruco module")
    # by the module's version: opencv-python, -contrib and -headless all provide cv2
    problem = versions.version_problem("opencv-python-headless", cv2.__version__, needed_by="ArUco")
    if problem:
        raise RuntimeError(problem)
    return cv2


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point (pixels), distortion coefficients."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        """The distortion vector OpenCV takes (zeros if none)."""
        return np.asarray(self.dist or (0.0,) * 5, dtype=float)


def marker_corners(size_m: float) -> np.ndarray:
    """A marker's corners in its own frame (x right, y up, z out), OpenCV's detection order."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


class Detector:
    """ArUco detection and pose of every marker in an image."""

    def __init__(self, intrinsics: Intrinsics, size_m: float, dictionary: str = "DICT_4X4_50") -> None:
        self.cv2 = cv2 = cv2_module()
        try:
            self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        except AttributeError:
            raise ValueError(f"camera.dictionary: no ArUco dictionary {dictionary!r}") from None
        params = cv2.aruco.DetectorParameters()
        # Sub-pixel corners: whole-pixel corners cost ~4 % of depth at 30 px (rendered tests)
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self.k, self.dist = intrinsics.matrix, intrinsics.distortion
        self.object = marker_corners(size_m)

    def detect(self, image: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """[(id, R_cm, t_cm)] for every marker found in `image` (BGR or grey)."""
        cv2 = self.cv2
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _rejected = self.detector.detectMarkers(grey)
        out = []
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel(), strict=True):
            pts = c.reshape(4, 2).astype(np.float64)
            # IPPE_SQUARE can return NaN for an exactly frontal square; then the iterative solver
            for flags in (cv2.SOLVEPNP_IPPE_SQUARE, cv2.SOLVEPNP_ITERATIVE):
                ok, rvec, tvec = cv2.solvePnP(self.object, pts, self.k, self.dist, flags=flags)
                if ok and np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec)):
                    rot, _ = cv2.Rodrigues(rvec)
                    out.append((int(i), rot, tvec.reshape(3)))
                    break
        return out


class ArucoCamera(PassiveObserver):
    """The daemon observer: a capture thread feeding marker detections to the engine."""

    def __init__(
        self,
        source: int | str,
        intrinsics: Intrinsics,
        size_m: float,
        *,
        user: str | None = None,
        dictionary: str = "DICT_4X4_50",
        max_fps: float = 30.0,
    ) -> None:
        self.detector = Detector(intrinsics, size_m, dictionary)
        self.source, self.user, self.max_fps = source, user, max_fps
        self.frames = 0
        self.detections = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    async def start(self, supervisor: Any) -> None:
        """Open the capture and start detecting in a thread."""
        import asyncio

        loop = asyncio.get_running_loop()
        user = self.user or supervisor.config.user_names[0]

        def deliver(found: Sequence[tuple[int, np.ndarray, np.ndarray]]) -> None:
            t = supervisor.clock()
            for mid, rot, tvec in found:
                supervisor.engine.on_marker(user, mid, rot, tvec, t)

        def run() -> None:
            cap = self.detector.cv2.VideoCapture(self.source)
            if not cap.isOpened():
                log.error("camera: cannot open %r", self.source)
                return
            try:
                while not self._stop.is_set():
                    t0 = time.monotonic()
                    ok, image = cap.read()
                    if not ok:
                        log.info("camera: %r ended", self.source)
                        return
                    self.frames += 1
                    found = self.detector.detect(image)
                    if found:
                        self.detections += len(found)
                        loop.call_soon_threadsafe(deliver, found)
                    rest = 1.0 / self.max_fps - (time.monotonic() - t0)
                    if rest > 0:
                        self._stop.wait(rest)
            finally:
                cap.release()

        self._thread = threading.Thread(target=run, name="aruco-camera", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the capture thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
