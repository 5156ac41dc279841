"""Task and suite names, the one place they are parsed (record, replay, eval, splits and the experts).

A task is a robosuite scene (`lift`, `stack`, `pick`, `pick:<colour>`, `pickplace`,
`pickplace:<object>`) or a LIBERO task `<suite>:<index>`. A suite (`--suite`, `--task`) is a LIBERO suite
(its ten tasks), `robosuite:<task>,<task>...`, or a comma-separated list of task names. This module
imports no simulator: names are checked before any scene is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from gaze_train.errors import ConfigError, SimError


class Benchmark(StrEnum):
    robosuite = "robosuite"
    libero = "libero"


class RobosuiteTask(StrEnum):
    lift = "lift"
    stack = "stack"
    pick = "pick"  # lift the red or green cube of the Stack scene; only the instruction says which
    pickplace = "pickplace"  # one object of the PickPlace scene into its bin


class LiberoSuite(StrEnum):
    spatial = "libero_spatial"
    object = "libero_object"
    goal = "libero_goal"
    long = "libero_10"

    @property
    def max_steps(self) -> int:
        """The episode limit of lerobot's LIBERO evaluation for this suite."""
        return LIBERO_MAX_STEPS[self]


LIBERO_MAX_STEPS = {
    LiberoSuite.spatial: 280,
    LiberoSuite.object: 280,
    LiberoSuite.goal: 300,
    LiberoSuite.long: 520,
}
LIBERO_TASKS_PER_SUITE = 10
PICK_COLOURS = ("red", "green")  # robosuite Stack: cubeA is red, cubeB green
PICKPLACE_OBJECTS = ("milk", "bread", "cereal", "can")
TASK_FORMS = "lift, stack, pick, pick:<colour>, pickplace, pickplace:<object> or <libero suite>:<id>"


@dataclass(frozen=True)
class TaskName:
    """One task name, parsed. `str(name)` is the name as written (what jobs, results and meta/sim.json
    keep).

    Args:
        text: the name as written.
        libero: the LIBERO suite (None for a robosuite task).
        index: the task's index in its LIBERO suite.
        robosuite: the robosuite task (None for a LIBERO task).
        target: pick's cube colour / pickplace's object, "" when the seed chooses it.
    """

    text: str
    libero: LiberoSuite | None = None
    index: int = 0
    robosuite: RobosuiteTask | None = None
    target: str = ""

    @classmethod
    def parse(cls, text: str) -> TaskName:
        base, _, arg = text.partition(":")
        if base in LiberoSuite:
            suite = LiberoSuite(base)
            if not arg.isdigit():
                raise SimError(
                    f"unknown task {text!r}: LIBERO tasks are <suite>:<id>, suites {', '.join(LiberoSuite)}"
                )
            if int(arg) >= LIBERO_TASKS_PER_SUITE:
                raise SimError(f"{text}: {suite} has tasks 0..{LIBERO_TASKS_PER_SUITE - 1}")
            return cls(text, libero=suite, index=int(arg))
        if base not in RobosuiteTask:
            raise SimError(f"unknown task {text!r}: use {TASK_FORMS}")
        task = RobosuiteTask(base)
        choices = {RobosuiteTask.pick: PICK_COLOURS, RobosuiteTask.pickplace: PICKPLACE_OBJECTS}.get(task)
        if arg and choices is None:
            raise SimError(f"unknown task {text!r}: use {TASK_FORMS}")
        if arg and choices is not None and arg not in choices:
            kind = "cubes" if task is RobosuiteTask.pick else "objects"
            raise SimError(f"{text}: {kind} are {', '.join(choices)}")
        return cls(text, robosuite=task, target=arg)

    @property
    def benchmark(self) -> Benchmark:
        return Benchmark.robosuite if self.libero is None else Benchmark.libero

    def target_for(self, seed: int) -> str:
        """pick / pickplace: the named cube or object, else the one the seed picks (language decides)."""
        if self.target or self.robosuite not in (RobosuiteTask.pick, RobosuiteTask.pickplace):
            return self.target
        choices = PICK_COLOURS if self.robosuite is RobosuiteTask.pick else PICKPLACE_OBJECTS
        return choices[seed % len(choices)]

    def __str__(self) -> str:
        return self.text


def parse_suite(suite: str) -> list[TaskName]:
    """`libero_spatial` -> its 10 tasks; `robosuite:lift,stack` -> [lift, stack]; `a,b` -> [a, b]."""
    if suite in LiberoSuite:
        return [TaskName.parse(f"{suite}:{i}") for i in range(LIBERO_TASKS_PER_SUITE)]
    if suite.startswith(f"{Benchmark.robosuite}:"):
        names = [t.strip() for t in suite.removeprefix(f"{Benchmark.robosuite}:").split(",") if t.strip()]
        if not names:
            raise ConfigError("--suite robosuite: name the tasks, e.g. robosuite:lift,stack")
        return [TaskName.parse(t) for t in names]
    return [TaskName.parse(t.strip()) for t in suite.split(",") if t.strip()]
