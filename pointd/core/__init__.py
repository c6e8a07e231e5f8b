"""The pure core: types, geometry, pointing, surfaces, gestures, safety, feedback, actions,
localization, interaction and the Engine facade. Synchronous and deterministic: every function
takes timestamps as arguments; nothing here does I/O (tests/test_layers.py checks it)."""
