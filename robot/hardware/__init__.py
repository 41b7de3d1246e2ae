"""The robot's hardware description, shared by the grasping stage and the robot (pure numpy).

``grasping/`` may import this package (and only this one of ``robot``): the gripper's shape
(:mod:`robot.hardware.gripper`), where the arm stands (:mod:`robot.hardware.mount`) and the camera model
(:mod:`robot.hardware.camera`: intrinsics, pixel rays, projection). Drivers and the
simulator build on it; nothing here talks to hardware.
"""
