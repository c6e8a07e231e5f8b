"""The web dashboard (`pointd dashboard`): a bus client serving a page; see server.py."""
