"""Capture, planning and execution: a real UR5 through ur_rtde and a simulated one."""
