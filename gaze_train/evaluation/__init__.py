"""`gaze-train eval`: closed-loop rollouts in robosuite and LIBERO scenes, success per task.

Episodes are (task, seed) jobs. `--workers K` runs them in K spawned processes, each with its own
renderer, the policy loaded once, and a scene per task built on first use; a worker is handed the next
episode of the task it already has built, and moves to another task only when its own has none left.
LIBERO seeds are the benchmark's init states (seed k -> init state k % 50, so seeds 0..49 are LIBERO's
own evaluation episodes); robosuite seeds start at 100000 unless given, so they never coincide with
recorded demonstrations (whose seeds start at 0). Scenes that a training episode started from
(`gaze_train.evaluation.splits`) are refused unless `allow_overlap`; the result then says so.

Finished episodes are appended to a journal next to the result file (`eval-KEY.partial.jsonl`), so a
killed evaluation continues with `resume` and writes the same result file as an uninterrupted run.

Policies: a trained checkpoint; `scripted` (the experts of `gaze_train.sim.experts`) and `replay` (a
recorded dataset's actions from its seeds) check the harness itself: they must reach their known success.

One module per job, read in this order:
- `settings`: `EvalSettings` (what `--suite`, `--policy`... said) and the scene settings a policy's
  dataset was recorded with;
- `episodes`: the (task, seed) jobs, and the check that they are not training scenes;
- `protocols`: the robustness protocols (the paper's appendix D), applied at inference only;
- `rollout`: one process's worker, which runs an episode (and writes its video);
- `journal`: the resume journal;
- `run`: `evaluate`, the whole evaluation;
- `results`: the typed jobs, episodes and results, and their JSON;
- `stats` and `markdown`: Wilson intervals, per-task summaries, the result files and their tables.
"""
