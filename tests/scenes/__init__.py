"""Scene builders shared by the tests (each a small synthetic scene and what it writes)."""
