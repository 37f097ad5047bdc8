"""Closed-loop evaluation in the synthetic world (``stp3 drive``): docs/closed_loop.md.

- world_adapter.py: the only module that knows the synthetic world's internals (worlds, routes, actors, map)
- sensors.py: observations -> the network's batch through the dataset's own preprocessing
- agents.py: the network and the baselines (constant velocity, ego-status MLP, expert)
- recovery.py: the recovering expert: from any ego state back to its script's lane, never ahead of the script
- collect.py: recovery data: perturbed drives (stp3 synth --recovery) and DAgger drives (stp3 drive --collect)
  recorded and written as synthetic nuScenes scenes
- engine.py: one route: observe at 2 Hz, plan, follow, move the actors (scripted or IDM), detect events
- video.py: BEV + front camera frames and the MP4 per route
- runner.py: routes in parallel processes, resumable per-route results, results.json and the table
The scores themselves (events -> route completion, penalty, driving score) are stp3.metrics.closed_loop.
"""
