"""The paper's evaluation on simulated scenes: suites, the random scene generator, judging on the meshes, the
failure funnel, the runner (``lerftogo-bench``), reports, figures and the main job ``lerftogo-demo``.

It may import every other package of the project (it drives capture, training, grasping and the simulated
robot); nothing imports it.
"""
