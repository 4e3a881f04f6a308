"""The control loop: the four-gain PID, the fixed-rate control task and windowing."""
