"""The command-line front ends: `pointd` (main) and `pointctl`; they parse, call and print.

Before either imports a dependency, every required package is checked against its floor in
pointd's requirements: a too-old one ends the command with one line that says what to run."""

from pointd.runtime.versions import problems as _version_problems

if _problems := _version_problems():
    import sys

    sys.exit("\n".join(f"pointd: {line}" for line in _problems))
