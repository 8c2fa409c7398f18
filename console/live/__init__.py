"""The live run behind the console: its manager, the live environment, teleoperation, the camera stream."""
