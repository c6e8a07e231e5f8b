"""A synthetic speaker for the offline recognizers: espeak-ng says a phrase into a 16 kHz mono
16-bit WAV, with lead and tail silence over a -60 dBFS noise floor (a microphone never
delivers digital silence)."""

from __future__ import annotations

import shutil
import subprocess
import wave
from pathlib import Path

import numpy as np

RATE = 16000
AVAILABLE = shutil.which("espeak-ng") is not None


def speak(
    text: str,
    path: Path,
    voice: str = "en-us",
    speed: int = 175,
    lead_s: float = 0.5,
    tail_s: float = 1.0,
    noise: float = 30.0,
) -> int:
    """Write `text` spoken by espeak-ng `voice` at `speed` words/min to `path`; returns the sample
    where the voice ends (the last 10 ms above 1 % of the peak: espeak's own trailing silence
    is not speech)."""
    from scipy.signal import resample_poly

    raw = path.with_suffix(".raw.wav")
    cmd = ["espeak-ng", "-v", voice, "-s", str(speed), "-w", str(raw), text]
    subprocess.run(cmd, check=True, capture_output=True)
    with wave.open(str(raw)) as w:
        x = np.frombuffer(w.readframes(w.getnframes()), np.int16).astype(float)
        rate = w.getframerate()
    raw.unlink()
    y = resample_poly(x, RATE, rate)
    lead, tail = int(lead_s * RATE), int(tail_s * RATE)
    frames = np.abs(y[: len(y) // 160 * 160]).reshape(-1, 160).max(axis=1)
    voice_end = lead + 160 * (int(np.nonzero(frames > 0.01 * frames.max())[0][-1]) + 1)
    y = np.concatenate([np.zeros(lead), y, np.zeros(tail)])
    y += np.random.default_rng(len(text) + speed).normal(0.0, noise, len(y))
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(RATE)
        w.writeframes(np.clip(y, -32768, 32767).astype(np.int16).tobytes())
    return voice_end
