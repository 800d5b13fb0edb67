"""Comma2k19 format constants: one place for every path and fact the readers rely on.

Every extensionless file is a `.npy` array; all `t` arrays and `global_pose/frame_times` share
the boot clock. A segment lives at `Chunk_N/<dongle>|<route>/<segment>/`; comma's unzip helper
for NTFS/exFAT (`utils/unzip_msft_fs.py`) writes the route folder as `<dongle>_<route>`.
"""

import re

HUB_REPO_ID = "commaai/comma2k19"
HUB_REPO_TYPE = "dataset"
CHUNK_FILE_RE = re.compile(r"^(?:raw_data/)?Chunk_(\d+)\.zip$", re.ASCII)
# re.ASCII: \d would also match other scripts' digits (int() reads "Chunk_٣" as 3).
CHUNK_DIR_RE = re.compile(r"^Chunk_(\d+)$", re.ASCII)
# A segment folder is named by its number in ASCII digits (str.isdigit also accepts "²").
SEGMENT_NAME_RE = re.compile(r"[0-9]+")
CHUNK_ZIP_NAME_RE = re.compile(r"^Chunk_(\d+)\.zip$", re.IGNORECASE | re.ASCII)
ROUTE_SEPARATOR = "|"
# A route folder as comma's NTFS/exFAT unzip helper names it: `|` replaced by `_`.
MSFT_ROUTE_RE = re.compile(r"^([0-9a-f]{16})_(\d{4}-\d\d-\d\d--\d\d-\d\d-\d\d)$", re.ASCII)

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

# Shapes and dtypes as in the official example segment (Example_1/...|2018-08-02--08-34-47/40):
# N, M, K are each log's own sample counts; every array is float64.
ARRAY_SHAPES = {
    FRAME_TIMES: ("frames",),
    SPEED_T: ("N",),
    SPEED_VALUE: ("N", 1),
    STEERING_T: ("M",),
    STEERING_VALUE: ("M",),
    RADAR_T: ("K",),
    RADAR_VALUE: ("K", 7),
}
ARRAY_DTYPE = "float64"

# Radar track list columns (processed_log/CAN/radar/value): one row per track per radar
# message, so several rows share a time; columns 3 and 4 are NaN in the real logs.
RADAR_FORWARD = 0
RADAR_LATERAL = 1
RADAR_REL_SPEED = 2
RADAR_ADDRESS = 5
RADAR_NEW_TRACK = 6
RADAR_COLUMNS = 7
# What RADAR_FORWARD measures: the raw track's forward distance from the car's front radar
# sensor, as the car logged it. openpilot's processed lead (radarState, which DCG's
# preprocessing read) is nominally radar-referenced too but fuses vision leads shifted by its
# RADAR_TO_CAMERA = 1.52 m, so the two may differ by about that much. The project applies no
# offset: lead_distance_m = RADAR_FORWARD + LEAD_DISTANCE_OFFSET_M, and the synthetic
# generator writes radar distances in the same convention.
RADAR_REFERENCE_POINT = "the front radar sensor (raw track forward distance as logged)"
LEAD_DISTANCE_OFFSET_M = 0.0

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
