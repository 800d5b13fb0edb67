"""Comma2k19 format constants: one place for every path and fact the readers rely on.

Every extensionless file is a `.npy` array; all `t` arrays and `global_pose/frame_times` share
the boot clock. A segment lives at `Chunk_N/<dongle>|<route>/<segment>/`.
"""

import re

HUB_REPO_ID = "commaai/comma2k19"
HUB_REPO_TYPE = "dataset"
CHUNK_FILE_RE = re.compile(r"^(?:raw_data/)?Chunk_(\d+)\.zip$")
CHUNK_DIR_RE = re.compile(r"^Chunk_(\d+)$")
# A segment folder is named by its number in ASCII digits (str.isdigit also accepts "²").
SEGMENT_NAME_RE = re.compile(r"[0-9]+")

VIDEO = "video.hevc"
FRAME_TIMES = "global_pose/frame_times"
SPEED_T = "processed_log/CAN/speed/t"
SPEED_VALUE = "processed_log/CAN/speed/value"
STEERING_T = "processed_log/CAN/steering_angle/t"
STEERING_VALUE = "processed_log/CAN/steering_angle/value"
RADAR_T = "processed_log/CAN/radar/t"
RADAR_VALUE = "processed_log/CAN/radar/value"
REQUIRED_ARRAYS = (
    FRAME_TIMES,
    SPEED_T,
    SPEED_VALUE,
    STEERING_T,
    STEERING_VALUE,
    RADAR_T,
    RADAR_VALUE,
)
# Written by the synthetic generator only: the rendered scene's attributes per source frame.
SCENE_FILE = "scene.json"

# Radar track list columns (processed_log/CAN/radar/value).
RADAR_FORWARD = 0
RADAR_LATERAL = 1
RADAR_REL_SPEED = 2
RADAR_ADDRESS = 5
RADAR_NEW_TRACK = 6
RADAR_COLUMNS = 7

VIDEO_FPS = 20.0
VIDEO_WIDTH = 1164
VIDEO_HEIGHT = 874
FRAMES_PER_SEGMENT = 1200

# Scene attributes recorded by the synthetic source, with their allowed values.
SCENE_VALUES = {
    "time_of_day": ("day", "dusk", "night"),
    "weather": ("clear", "rain", "fog"),
    "lead_vehicle": ("none", "near", "far"),
    "curve": ("straight", "left", "right"),
    "traffic": ("light", "medium", "heavy"),
}
SCENE_INT_FIELDS = ("lane_count",)
SCENE_BOOL_FIELDS = ("road_works",)
