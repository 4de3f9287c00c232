"""PX4 facts the gateway and the sim's endpoint share: custom-mode encoding, mode names,
setpoint type masks, the failsafe parameters and their unsafe combinations.

PX4 custom mode (HEARTBEAT.custom_mode, DO_SET_MODE param2/param3): a uint32 whose byte 2 is
the main mode and byte 3 the sub mode: custom_mode = main << 16 | sub << 24
(PX4 px4_custom_mode.h). base_mode carries MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1) and, when
armed, MAV_MODE_FLAG_SAFETY_ARMED (128): armed state is read from that flag, never inferred
from the mode (after an auto-disarm PX4 can still report OFFBOARD).
"""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

# main modes
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
# AUTO sub modes
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION = 1, 2, 3, 4
SUB_AUTO_RTL, SUB_AUTO_LAND, SUB_AUTO_PRECLAND = 5, 6, 9

MODE_NAMES: dict[tuple[int, int], str] = {
    (MAIN_MANUAL, 0): "MANUAL", (MAIN_ALTCTL, 0): "ALTCTL", (MAIN_POSCTL, 0): "POSCTL",
    (MAIN_ACRO, 0): "ACRO", (MAIN_OFFBOARD, 0): "OFFBOARD", (MAIN_STABILIZED, 0): "STABILIZED",
    (MAIN_AUTO, SUB_AUTO_READY): "READY", (MAIN_AUTO, SUB_AUTO_TAKEOFF): "TAKEOFF",
    (MAIN_AUTO, SUB_AUTO_LOITER): "HOLD", (MAIN_AUTO, SUB_AUTO_MISSION): "MISSION",
    (MAIN_AUTO, SUB_AUTO_RTL): "RTL", (MAIN_AUTO, SUB_AUTO_LAND): "LAND",
    (MAIN_AUTO, SUB_AUTO_PRECLAND): "PRECLAND",
}
MODE_BY_NAME: dict[str, tuple[int, int]] = {v: k for k, v in MODE_NAMES.items()}

BASE_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
BASE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def encode_custom_mode(main: int, sub: int = 0) -> int:
    if not (0 <= main <= 255 and 0 <= sub <= 255):
        raise ValueError(f"PX4 main/sub mode must be bytes, got {main}/{sub}")
    return (main << 16) | (sub << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(custom_mode: int) -> str:
    main, sub = decode_custom_mode(custom_mode)
    return MODE_NAMES.get((main, sub if main == MAIN_AUTO else 0), f"UNKNOWN({main}.{sub})")


def custom_mode_of(name: str) -> int:
    try:
        main, sub = MODE_BY_NAME[name.upper()]
    except KeyError:
        raise ValueError(f"unknown PX4 mode {name!r}; known: {', '.join(sorted(MODE_BY_NAME))}") from None
    return encode_custom_mode(main, sub)


# ---------------------------------------------------------------- setpoint type masks
# POSITION_TARGET_TYPEMASK bits: 1 x, 2 y, 4 z, 8 vx, 16 vy, 32 vz, 64 ax, 128 ay, 256 az,
# 512 force, 1024 yaw, 2048 yaw rate. A set bit = ignore that field.
MASK_IGNORE_POS = 0x007
MASK_IGNORE_VEL = 0x038
MASK_IGNORE_ACC = 0x1C0
MASK_FORCE = 0x200
MASK_IGNORE_YAW = 0x400
MASK_IGNORE_YAW_RATE = 0x800
TYPEMASK_POSITION = 0x0DF8           # position only (PX4-FACTS: 3576)
TYPEMASK_POS_VEL_ACC = 0x0800        # position + velocity + acceleration + yaw (2048)
TYPEMASK_VELOCITY = MASK_IGNORE_POS | MASK_IGNORE_ACC | MASK_IGNORE_YAW_RATE   # 0x0DC7
TYPEMASK_ACCELERATION = MASK_IGNORE_POS | MASK_IGNORE_VEL | MASK_IGNORE_YAW_RATE  # 0x0C3F

# SET_ATTITUDE_TARGET type_mask: 1 roll rate, 2 pitch rate, 4 yaw rate, 32 thrust body,
# 128 attitude ignored. We send attitude + thrust with the body roll/pitch rates ignored and a
# yaw-rate feed-forward.
ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE = 1, 2, 4
ATT_IGNORE_THRUST, ATT_IGNORE_ATTITUDE = 64, 128

# ---------------------------------------------------------------- parameters
PARAM_MPC_THR_HOVER = "MPC_THR_HOVER"
FAILSAFE_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RCL_EXCEPT", "NAV_DLL_ACT",
                   "GF_ACTION", "COM_LOW_BAT_ACT")
GATEWAY_PARAMS = (PARAM_MPC_THR_HOVER,) + FAILSAFE_PARAMS
RCL_EXCEPT_OFFBOARD = 4   # COM_RCL_EXCEPT bit 2 (value 4, not 2: bit 1 is hold)


def failsafe_warnings(params: dict[str, float], setpoint_hz: float) -> list[str]:
    """Unsafe combinations of PX4's failsafe parameters for a companion-computer offboard
    flight. Missing parameters are reported too (they could not be read)."""
    out = []
    missing = [p for p in FAILSAFE_PARAMS if p not in params or not math.isfinite(params[p])]
    if missing:
        out.append(f"could not read {', '.join(missing)}: failsafe behaviour unknown")
    loss = params.get("COM_OF_LOSS_T", math.nan)
    if math.isfinite(loss):
        if loss <= 0.0:
            out.append("COM_OF_LOSS_T <= 0: offboard loss is never detected")
        elif loss > 5.0:
            out.append(f"COM_OF_LOSS_T {loss:g} s: a dead controller goes unnoticed that long")
        elif 1.0 / setpoint_hz * 3 > loss:
            out.append(f"COM_OF_LOSS_T {loss:g} s is under 3 setpoint periods at {setpoint_hz:g} Hz")
    rcl = params.get("COM_RCL_EXCEPT", math.nan)
    if math.isfinite(rcl) and not (int(rcl) & RCL_EXCEPT_OFFBOARD):
        out.append(f"COM_RCL_EXCEPT {int(rcl)} lacks bit 2 (value 4, offboard): without RC the "
                   "RC-loss failsafe pulls the vehicle out of OFFBOARD")
    obl = params.get("COM_OBL_RC_ACT", math.nan)
    if math.isfinite(obl) and int(obl) == 6:
        out.append("COM_OBL_RC_ACT 6 = terminate: offboard loss cuts the motors in flight")
    if math.isfinite(obl) and int(obl) == 7:
        out.append("COM_OBL_RC_ACT 7 = disarm: offboard loss drops the vehicle")
    dll = params.get("NAV_DLL_ACT", math.nan)
    if math.isfinite(dll) and int(dll) == 0:
        out.append("NAV_DLL_ACT 0: ground-link loss triggers nothing (only offboard loss acts)")
    gf = params.get("GF_ACTION", math.nan)
    if math.isfinite(gf) and int(gf) == 0:
        out.append("GF_ACTION 0: geofence breaches are ignored")
    bat = params.get("COM_LOW_BAT_ACT", math.nan)
    if math.isfinite(bat) and int(bat) == 0:
        out.append("COM_LOW_BAT_ACT 0: low battery only warns, the vehicle keeps flying")
    return out


def param_id_str(param_id) -> str:
    """PARAM_VALUE.param_id arrives as str or bytes padded with NULs."""
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).split("\x00", 1)[0]
