"""Protocol peers for tests: emulated devices that speak each real wire protocol.

Drivers never import these; tests and benchmarks do.
"""
