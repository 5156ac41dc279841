"""`gaze-prep collect`: a local page that records where people point while an episode's video plays.

Cursor tracking on a playing video is the cheap, established proxy for human attention (SALICON collected
its saliency maps that way). The page shows each chosen episode's task instruction, then plays the episode
from the dataset's own video file at its fps and keeps, for every frame the browser actually presents,
where the pointer (mouse, pen or touch) was over the picture. The samples go into the project's fixation
table (`episode_index, frame_index, camera, x, y`, plus `participant`), which `gaze-prep annotate
--source fixations` reads.

- `plan.py`: which episode / camera items the page offers, from the dataset's metadata (never from the
  browser), and the checks that the browser can play their videos.
- `store.py`: what the page sends, validated and bounded; one file per participant, episode and camera,
  written atomically, and the merged table rebuilt from those files (so a killed server loses nothing
  that was acknowledged, and a participant resumes at the first item not yet recorded).
- `server.py`: the Starlette app on uvicorn, bound to 127.0.0.1 by default. It serves the page's own
  assets and, per item, the one video file the metadata names; nothing else.
- `page/`: the page (plain HTML, CSS and JavaScript; nothing fetched from elsewhere).
"""
