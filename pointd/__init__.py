"""pointd: command drones by pointing at where they should go.

The core (geometry, pointing model, workspace surfaces, localization, gestures,
interaction state machine, safety) is pure and synchronous; drivers and the
asyncio runtime build on it.
"""

__version__ = "0.1.0"
