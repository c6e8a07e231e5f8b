"""The command-line front ends: `pointd` (main) and `pointctl`; they parse, call and print."""
