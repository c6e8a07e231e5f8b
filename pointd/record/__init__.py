"""Observers of a run: telemetry messages, MCAP recording and reading, replay, the Foxglove scene
and live view, and the thesis's analysis and reports of recordings."""
