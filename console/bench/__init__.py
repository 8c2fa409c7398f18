"""Every benchmark and diagnostic probe; `graft bench NAME` runs them (console/commands/bench.py)."""
