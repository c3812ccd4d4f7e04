"""MAVLink numbers, PX4 and ArduCopter mode tables, and the decoders of both (checked in
``shared/notes/autopilots.md``). No I/O."""

from __future__ import annotations

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, MAV_TYPE_GIMBAL, MAV_TYPE_ADSB = 6, 18, 26, 27
NOT_A_VEHICLE_TYPES = {MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, MAV_TYPE_GIMBAL, MAV_TYPE_ADSB}
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_INVALID, MAV_AUTOPILOT_PX4 = 3, 8, 12
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MULTICOPTER_TYPES = {2, 3, 4, 13, 14, 15, 29}  # quad, coaxial, heli, hexa, octo, tri, dodeca

MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512

MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                    5: "IN_PROGRESS", 6: "CANCELLED"}
MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED, MAV_RESULT_IN_PROGRESS = 0, 3, 5

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
TYPE_MASK_POSITION_ONLY = 3576  # 0x0DF8: bits say *ignore*; velocity, acceleration, yaw, yaw rate ignored
MAV_LANDED_STATE_ON_GROUND = 1

MSG_SYS_STATUS, MSG_BATTERY_STATUS = 1, 147
MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT, MSG_GPS_GLOBAL_ORIGIN = 32, 33, 49
MSG_EKF_STATUS_REPORT, MSG_EXTENDED_SYS_STATE = 193, 245
# EKF_STATUS_REPORT: horizontal velocity, absolute horizontal position, absolute vertical position ...
EKF_NEEDED_FLAGS = 2 | 16 | 32
EKF_CONST_POS_MODE = 128  # ... and not "constant position mode" (no GPS yet)

# PX4 custom modes (main, sub); in the heartbeat main is bits 16-23, sub bits 24-31. OFFBOARD is 6.
PX4_MODE_NAMES = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "AUTO.READY", (4, 2): "AUTO.TAKEOFF",
    (4, 3): "AUTO.LOITER", (4, 4): "AUTO.MISSION", (4, 5): "AUTO.RTL", (4, 6): "AUTO.LAND", (5, 0): "ACRO",
    (6, 0): "OFFBOARD", (7, 0): "STABILIZED",
}
PX4_OFFBOARD = (6, 0)
PX4_ACTION_MODES = {"hold": (4, 3), "land": (4, 6), "rtl": (4, 5)}
# ArduCopter modes. Hold is BRAKE: it ignores the (absent) RC pilot, where LOITER would read the sticks.
ARDUCOPTER_MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                         7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 15: "AUTOTUNE", 16: "POSHOLD",
                         17: "BRAKE", 18: "THROW", 21: "SMART_RTL"}
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_ACTION_MODES = {"hold": 17, "land": 9, "rtl": 6}
MODE_STATE = {"AUTO.LOITER": "holding", "BRAKE": "holding", "LOITER": "holding", "POSHOLD": "holding",
               "AUTO.LAND": "landing", "LAND": "landing", "AUTO.RTL": "returning", "RTL": "returning",
               "SMART_RTL": "returning"}
ACTION_STATE = {"hold": "holding", "land": "landing", "rtl": "returning"}
ACTIONS = ("hold", "land", "rtl")
FLYING_STATES = ("takeoff", "flying", "at_goal")


def ekf_ready(flags: int) -> bool:
    return (flags & EKF_NEEDED_FLAGS) == EKF_NEEDED_FLAGS and not flags & EKF_CONST_POS_MODE


def mode_name(kind: str, custom_mode: int) -> str:
    if kind == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return PX4_MODE_NAMES.get((main, sub if main == 4 else 0), f"PX4 mode {main}/{sub}")
    return ARDUCOPTER_MODE_NAMES.get(custom_mode, f"copter mode {custom_mode}")
