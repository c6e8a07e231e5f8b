"""`python -m pointd` is the `pointd` command."""

from pointd.cli.main import main

if __name__ == "__main__":
    main()
