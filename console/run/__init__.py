"""A run: built from a task, a method, a prior and demonstrations; trained, evaluated, exported."""
