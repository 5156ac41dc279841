"""Simulation: robosuite (and LIBERO) scenes, scripted experts, a LeRobot recorder and replay.

Task names are shared by every command and parsed in one place (`gaze_train.sim.tasks`): `lift`,
`stack`, `pick`, `pickplace` (robosuite 1.4, Panda, OSC_POSE delta control) and `<libero suite>:<id>`.
Scenes are built through `gaze_train.sim.scenes.make_env`; every scene picks `MUJOCO_GL` (unless set)
when it is built, never on import. `meta/sim.json` is read and written by `gaze_train.sim.meta`;
`gaze_train.sim.libero_setup` readies hf-libero (`make install` runs it).
"""
