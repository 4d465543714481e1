"""Suite-wide settings: every landing machine the tests create (in flights too, and in the processes a
test starts) raises on a (state, event) pair its transition table has no row for."""

import os

os.environ["COMPANION_STRICT_TABLE"] = "1"
