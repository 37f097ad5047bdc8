"""Named world sizes for `stp3 synth --preset` (and `stp3 demo`): generate_world keyword arguments.

- ``benchmark``: 50 v1.0-trainval scenes x 40 keyframes (20 s, like nuScenes) at 400x225: 10 val scenes with
  32 planning windows each (R = 3 past+present, 6 future) = 320 val windows; the scenes cycle through the six
  event scenarios and two random drives, so that each appears in train and val (scene_names spreads the val
  scenes over the world).
- ``demo``: 24 v1.0-trainval scenes x 16 keyframes (8 s, the least the event scenarios need) at 400x225, the
  world `make demo` trains on in about ten minutes: more scenes of fewer keyframes than a 20 s drive, since
  successive keyframes of one scene teach little new; its five val scenes are event scenes (intersection_yield
  twice, lead_brake, intersection_left, cut_in; 40 planning windows), so constant velocity collides there.
- ``recovery`` (``stp3 synth`` only, RECOVERY_PRESETS): the ``benchmark`` world with half of its train scenes
  perturbed and recovered by the expert (``--recovery perturb --recovery-fraction 0.5``,
  data_tools.closed_loop.collect); its val scenes are the benchmark's own, byte for byte.
"""

from __future__ import annotations

from stp3.errors import UserError

from .scenarios import EVENT_SCENARIOS

BENCHMARK_CYCLE = EVENT_SCENARIOS + ("random", "random")
DEMO_MIX = (
    "lead_brake",
    "cut_in",
    "intersection_yield",
    "ped_crossing",
    "intersection_right",
    "random",
    "intersection_left",
    "lead_brake",
    "random",
    "cut_in",
)

PRESETS = {
    "benchmark": {
        "version": "v1.0-trainval",
        "n_scenes": 50,
        "samples_per_scene": 40,
        "image_size": (400, 225),
        "lidar_sweeps": 0,
        "cycle": BENCHMARK_CYCLE,
    },
    "demo": {
        "version": "v1.0-trainval",
        "n_scenes": 24,
        "samples_per_scene": 16,
        "image_size": (400, 225),
        "lidar_sweeps": 0,
        "cycle": DEMO_MIX,
    },
}


# presets that are another preset's world plus recovery data: (base preset, recovery kind, share of train scenes)
RECOVERY_PRESETS = {"recovery": ("benchmark", "perturb", 0.5)}


def preset_kwargs(name: str, **overrides) -> dict:
    """generate_world keyword arguments of preset ``name``; ``overrides`` (e.g. n_scenes=20) replace its values,
    and the scenario list follows the preset's cycle for however many scenes there are."""
    if name not in PRESETS:
        raise UserError(f"unknown synth preset {name!r}: use one of {', '.join(PRESETS)}")
    p = {k: v for k, v in PRESETS[name].items() if k != "cycle"}
    p.update({k: v for k, v in overrides.items() if v is not None})
    cycle = PRESETS[name]["cycle"]
    p.setdefault("scenarios", [cycle[k % len(cycle)] for k in range(p["n_scenes"])])
    return p
