"""Independent references for the tests: numpy implementations of the schemes and closed forms."""
