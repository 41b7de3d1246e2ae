"""The robot's hardware description, shared by the grasping stage and the robot (pure numpy).

``grasping/`` may import this package -- the gripper's shape (:mod:`robot.hardware.gripper`), where the arm
stands (:mod:`robot.hardware.mount`), the camera model (:mod:`robot.hardware.camera`: intrinsics, pixel rays,
projection), the grasp row, the grasp protocol and rigid transforms -- and, of the rest of ``robot``, only the
command-line plumbing every tool shares (:mod:`robot.files`, :mod:`robot.cli_exit`), never the drivers or the
simulator. Drivers and the simulator build on it; nothing here talks to hardware.
"""
