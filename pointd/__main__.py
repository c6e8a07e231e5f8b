"""`python -m pointd` is the `pointd` command."""

from pointd.cli import main

if __name__ == "__main__":
    main()
