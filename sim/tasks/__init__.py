"""The four lab tasks, one per module."""
