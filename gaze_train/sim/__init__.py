"""Simulation: robosuite (and LIBERO) scenes, scripted experts, a LeRobot recorder and replay.

Task names are shared by every command: `lift`, `stack`, `pickplace` (robosuite 1.4, Panda, OSC_POSE
delta control). Import `gaze_train.sim.env` only through these modules: it sets `MUJOCO_GL` before
MuJoCo is first imported.
"""
