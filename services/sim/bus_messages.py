"""The sim's bus messages built from its objects, and the camera trigger command applied, without
Zenoh: the world's persons (WorldTruth), a captured frame (CameraFrame), a vehicle state
(VehicleState) and the bus form of the camera trigger commands.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.frames import rotmat_to_quat
from services.common.messages import CameraFrameMsg, VehicleStateMsg, WorldTruthMsg
from services.sim.sim_runtime import state_to_fields


def world_truth_msg(world, stamp: float) -> WorldTruthMsg:
    persons = world.persons
    return WorldTruthMsg(stamp=stamp, world_seed=int(world.cfg.seed),
                         person_ids=[int(p.id) for p in persons],
                         persons=[[float(p.x), float(p.y), 0.0] for p in persons],
                         poses=[str(p.pose) for p in persons])


def camera_frame_msg(frame) -> CameraFrameMsg:
    """services.shared.camera.CapturedFrame -> CameraFrameMsg (stamp = capture sim time)."""
    pose = frame.pose
    return CameraFrameMsg(stamp=frame.sim_time, frame_id=int(frame.index), jpeg=frame.jpeg,
                          width=int(pose.width_px), height=int(pose.height_px),
                          K=[float(v) for v in np.asarray(pose.k).ravel()],
                          cam_pos=[float(v) for v in pose.t_world_cam],
                          cam_q=[float(v) for v in rotmat_to_quat(pose.r_world_cam)])


def state_msg(state, stamp: float, armed: bool, landed: bool) -> VehicleStateMsg:
    return VehicleStateMsg(stamp=stamp, armed=armed, landed=landed, source="sim",
                           **state_to_fields(state))


def camera_trigger_command(trigger, params, t: float, pos_xy) -> str:
    """The bus form of the trigger commands (AutopilotCommand "camera_trigger", params
    [distance_m, interval_s]; both 0 = off), for the links that have no MAVLink autopilot.
    Returns '' or why it was refused."""
    dist = float(params[0]) if len(params) > 0 else 0.0
    interval = float(params[1]) if len(params) > 1 else 0.0
    if not (math.isfinite(dist) and math.isfinite(interval)) or dist < 0 or interval < 0:
        return f"camera_trigger needs [distance_m >= 0, interval_s >= 0], got {list(params)!r}"
    if trigger.refusal():
        return trigger.refusal()
    if dist > 0:
        trigger.set_distance(dist, pos_xy, t)
    elif interval > 0:
        trigger.set_interval(interval, t)
    else:
        trigger.off()
    return ""
