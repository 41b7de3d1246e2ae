"""Capture: the hemispherical trajectory, blur rejection and the nerfstudio dataset writer.

Shared by the real robot's capture loop and the simulated capture.
"""
