"""`arforcing play`: drive a world model in the browser next to the world's true view (docs/play.md).

- `truth`: where the true view comes from, the embedded world's simulator or a recording;
- `session.PlaySession`: the model + true-view state machine (steps, reset, re-sync, readouts), no web code;
- `planner.GoalPlanner`: one CEM decision towards a goal image, the closed-loop evaluation's setting;
- `setup.open_session`: a session from a checkpoint, a dataset and optional world metrics;
- `server`: the local HTTP app (Starlette + uvicorn, the optional extra `arforcing[play]`) and its page
  in `static/`.

Importing this package loads nothing heavy; `server` is the only module that needs the extra.
"""
