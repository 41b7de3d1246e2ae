"""The simulated robot: procedural tabletop scenes rendered on the CPU, grasps executed in MuJoCo."""
