"""The built-in simulator: scenes, contact, F/T sensor, robot, ultrasound."""
