"""Synthetic world in the nuScenes on-disk format (``stp3 synth``): a grid city, agents and an ego drive, written
as a dataroot that the official nuscenes-devkit loads unchanged, plus the world's own truth for tests.

Generate (files + truth)::

    from data_tools.synthetic import generate_world
    summary = generate_world(out_dir, version="v1.0-mini", n_scenes=4, samples_per_scene=16,
                             image_size=(400, 225), seed=0, lidar_sweeps=0, scenarios=None)

- ``version``: "v1.0-mini" (<= 10 scenes, names from mini_train / mini_val) or "v1.0-trainval" (train / val
  names); with >= 2 scenes about a fifth (at least one) are val scenes (``SceneTruth.split``).
- ``scenarios``: per-scene ego behaviour, in scene order: "straight" (constant 7 m/s, no turn, no stop),
  "left_turn" / "right_turn" (constant 4 m/s, the 90-degree turn in the middle of the scene), "random" (default:
  random route with turns, stops and speed changes), and the event scenarios (scenarios.py; >= 16 samples per
  scene), where constant velocity collides around the event and the ego reacts: "lead_brake", "ped_crossing",
  "cut_in", "intersection_yield", "intersection_left", "intersection_right". The scene table's description
  starts with machine-readable fields: "scenario=NAME; event_t=SECONDS; ..." (stp3.metrics.breakdown reads it).
- presets (presets.py, ``stp3 synth --preset``): ``preset_kwargs("benchmark")`` = 50 v1.0-trainval scenes x 40
  samples (10 val scenes, 320 planning windows), ``preset_kwargs("demo")`` = the make-demo size with event scenes
  in val.
- ``lidar_sweeps``: K intermediate LIDAR_TOP sweeps (``sweeps/LIDAR_TOP``, is_key_frame False) in each 0.5 s
  interval before a keyframe (also before the first); they belong to the following sample.
- ``lidar_azimuths`` (default 1084 columns x 32 rings), ``jpeg_quality`` (90), ``progress(done, total)``.
- Writes into ``<out_dir>.tmp-synth`` and renames at the end; raises ``stp3.errors.UserError`` on bad arguments.
``build_world(...)`` (same arguments, no files) gives the same truth without writing.

Truth (``WorldSummary``)::

    summary.dataroot, .version, .seed, .image_size, .lidar_sweeps, .seconds, .n_samples
    summary.scenes[i]            SceneTruth: .name, .token, .split, .location, .scenario, .decisions,
                                 .rig (SensorRig: cam_to_ego[name] 4x4, intrinsics[name] 3x3, lidar_to_ego 4x4),
                                 .world (world.SceneWorld: ego_pose(t) 4x4, ego_state(t), boxes(t), agents,
                                 event_time, ground (gx, gy, z0), ground_z(xy); per-step API for a closed loop:
                                 ego.path (the route), agents[k].state(t), boxes(t); scenarios.idm_step for
                                 reactive vehicles),
                                 .samples[k]
    SampleTruth                  .token, .index, .time (s from scene start), .timestamp (us),
                                 .ego_pose (4x4 rear axle -> world of the LIDAR_TOP keyframe),
                                 .camera_times / .camera_poses / .camera_tokens (per camera: own time and pose),
                                 .lidar_token, .annotations
    AnnotationTruth              .token, .instance_token, .agent_index (id in the id buffers), .category,
                                 .attributes, .translation (3,) box centre, .size (3,) = (w, l, h) of the
                                 annotated box (writer.ANNOTATION_MARGIN larger than the object), .yaw,
                                 .rotation wxyz, .velocity (2,) world m/s, .visibility 1..4, .visible_fraction,
                                 .num_lidar_pts
    summary.map_layer(name)      shapely geometries of a map layer (drivable_area, road_segment, lane,
                                 ped_crossing, walkway, road_divider, lane_divider, lane_connector, road_block,
                                 stop_line, traffic_light, parking = carpark_area), world frame
    summary.city                 world.City: the town (grid roads xs / ys, lanes and widths, closed segments,
                                 the warp that bends it into the world, buildings, town name)
    summary.render(scene, t, ego_pose, channels=CAMERAS) -> render.CameraFrame
                                 images (N, H, W, 3) uint8 RGB, depth (N, H, W) float32 camera z (0 = sky),
                                 ids (N, H, W) int32 (0 ground/sky, k agent index, < 0 building), projected
                                 (agent index -> unoccluded silhouette pixels); t and ego_pose may be one per
                                 channel (list, or dict keyed by channel name)
    summary.lidar(scene, t, ego_pose) -> points (P, 5) float32 LiDAR frame (x, y, z, intensity, ring), ids (P,)

Frames (docs/design.md): world x east, y north, z up, map origin at the canvas' south-west corner; the ground of
each location is a gentle grade (a plane, 1-3 % uphill in some direction, z = 0 at the canvas centre); ego_pose =
rear axle standing on it (z = ground height, roll / pitch from the grade, yaw = heading); objects stand 2 cm
above it (upright boxes); calibrated_sensor = sensor -> ego (cameras: z forward, x right, y down; LIDAR_TOP at 1.84 m
with yaw -90 degrees like nuScenes, x to the ego's right). Camera sample_data fire 5-45 ms around the LiDAR
keyframe (as the LiDAR sweeps past them), each with its own ego_pose. Annotations: agents within 75 m seen by
the LiDAR or a camera; visibility from the fraction of the object's silhouette visible across the six cameras.
Map expansion v1.3 (one town for the four nuScenes locations; scene k is in location k mod 4; lanes end at
the stop lines, lane connectors with arcline paths run through every intersection; the ego and the traffic drive
exactly on them) and
``maps/<token>.png`` drivable-area masks at 0.1 m; CAN bus pose (50 Hz), ms_imu and steeranglefeedback (100 Hz),
vehicle_monitor (2 Hz), route, meta.
"""

# the names below load their modules on first use, so that importing one submodule (the static town in world.py,
# say) does not import the writer and everything it needs
_EXPORTS = {
    "AnnotationTruth": "truth",
    "SampleTruth": "truth",
    "SceneTruth": "truth",
    "WorldSummary": "truth",
    "build_world": "truth",
    "generate_world": "writer",
    "scene_names": "truth",
    "visibility_level": "writer",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
