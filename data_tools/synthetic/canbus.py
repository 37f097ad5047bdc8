"""The CAN bus of a synthetic scene (the devkit's ``can_bus/`` expansion) from the ego's truth: pose, IMU,
steering, vehicle monitor, route and meta messages.
"""

from __future__ import annotations

import math

import numpy as np

from stp3.geometry import matrix_to_quaternion

from .world import ground_pose

WHEELBASE = 2.588  # m, Renault Zoe
STEERING_RATIO = 15.0  # steering wheel angle / road wheel angle
CAN_MESSAGES = ("pose", "steeranglefeedback", "vehicle_monitor", "ms_imu", "meta", "route")


def can_bus_messages(sc) -> dict:
    """The CAN bus of a scene (a truth.SceneTruth) from the ego's truth: message name -> its records, written as
    ``can_bus/<scene>_<message>.json``. pose at 50 Hz, steeranglefeedback and ms_imu at 100 Hz, vehicle_monitor
    at 2 Hz, from 0.8 s before the first keyframe to 0.8 s after the last; route (points every 5 m) and meta."""
    out = {}
    sw = sc.world
    t0, t1 = float(sw.key_times[0]) - 0.8, float(sw.key_times[-1]) + 0.8

    def state(hz):
        tt = np.arange(t0, t1, 1.0 / hz)
        return tt, sw.ego_state(tt)

    tt, st = state(50)
    yaw_rate = st["speed"] * st["curvature"]
    poses = []
    for k in range(len(tt)):
        v, a, yw = float(st["speed"][k]), float(st["accel"][k]), float(st["yaw"][k])
        P = ground_pose(st["xy"][k], yw, sw.ground)
        poses.append(
            {
                "utime": sw.timestamp(tt[k]),
                "pos": [float(x) for x in P[:3, 3]],
                "orientation": matrix_to_quaternion(P[:3, :3]).tolist(),
                "vel": [v, 0.0, 0.0],
                "accel": [a, v * float(yaw_rate[k]), 9.81],
                "rotation_rate": [0.0, 0.0, float(yaw_rate[k])],
            }
        )
    out["pose"] = poses
    tt, st = state(100)
    steer = STEERING_RATIO * np.arctan(WHEELBASE * st["curvature"])  # steering wheel angle (rad), left > 0
    out["steeranglefeedback"] = [
        {"utime": sw.timestamp(tt[k]), "value": float(steer[k])} for k in range(len(tt))
    ]
    yr = st["speed"] * st["curvature"]
    out["ms_imu"] = [
        {
            "utime": sw.timestamp(tt[k]),
            "linear_accel": [float(st["accel"][k]), float(st["speed"][k] * yr[k]), 9.81],
            "q": matrix_to_quaternion(
                ground_pose(st["xy"][k], float(st["yaw"][k]), sw.ground)[:3, :3]
            ).tolist(),
            "rotation_rate": [0.0, 0.0, float(yr[k])],
        }
        for k in range(len(tt))
    ]
    tt, st = state(2)
    steer = STEERING_RATIO * np.arctan(WHEELBASE * st["curvature"])
    vm = []
    for k in range(len(tt)):
        v, a = float(st["speed"][k]), float(st["accel"][k])
        rpm = v / (2 * math.pi * 0.3) * 60  # wheel radius 0.3 m
        vm.append(
            {
                "utime": sw.timestamp(tt[k]),
                "vehicle_speed": v * 3.6,
                "steering": math.degrees(steer[k]),
                "steering_speed": 0.0,
                "yaw_rate": math.degrees(v * float(st["curvature"][k])),
                "brake": int(max(0.0, -a) * 20),
                "brake_switch": 1 + int(a < -0.3),
                "throttle": int(max(0.0, a) * 100),
                "gear_position": 7 if v > 0.05 else 0,
                "left_signal": 0,
                "right_signal": 0,
                "rear_left_rpm": rpm,
                "rear_right_rpm": rpm,
                "available_distance": 150,
                "battery_level": 80,
                "odom": 0,
                "odom_speed": v * 3.6,
                "odom_time": 0,
            }
        )
    out["vehicle_monitor"] = vm
    route_s = np.arange(0.0, sw.ego.path.length, 5.0)
    route_xy, _, _ = sw.ego.path.at(route_s)
    out["route"] = [[float(x), float(y)] for x, y in route_xy]
    out["meta"] = {"synthetic": True, "scenario": sc.scenario, "location": sc.location}
    return out
