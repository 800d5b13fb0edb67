"""Draw synthetic dash-camera frames with cv2 primitives and encode them as bare HEVC.

A pinhole camera looks along a flat road whose centre line bends with the steering angle
(constant curvature ahead). Fog, dusk and night are applied per drawn surface from its distance
(`Look.shade`), so the frame never needs a full-image blend and rendering stays cheap.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np

from pipeline.comma2k19 import layout

WIDTH = layout.VIDEO_WIDTH
HEIGHT = layout.VIDEO_HEIGHT
FOCAL_PX = 910.0
CAMERA_HEIGHT_M = 1.22
CENTER_COL = WIDTH / 2.0
HORIZON_ROW = 0.46 * HEIGHT
STEER_RATIO = 15.0
WHEELBASE_M = 2.7
LANE_WIDTH_M = 3.6
SHOULDER_M = 0.6
LINE_WIDTH_M = 0.2
DASH_LENGTH_M = 3.0
DASH_PERIOD_M = 12.0
POST_PERIOD_M = 25.0
CONE_PERIOD_M = 8.0
BARRIER_PERIOD_M = 48.0
Z_NEAR = 2.0
Z_FAR = 160.0
ROAD_BANDS = list(itertools.pairwise(np.geomspace(Z_NEAR, Z_FAR, 19).tolist()))
SHIFT = 3  # cv2 sub-pixel bits
SCALE = float(1 << SHIFT)
RAIN_STREAKS = 80
X265_OPTIONS = {"preset": "ultrafast", "x265-params": "log-level=error"}
STRIP_STEPS = np.linspace(0.0, 1.0, 4)

# BGR base colours of surfaces (before light and fog).
ASPHALT = (92, 92, 96)
GRASS = (60, 118, 72)
LANE_WHITE = (225, 225, 225)
LANE_YELLOW = (20, 190, 230)
POST = (235, 235, 235)
CONE_ORANGE = (20, 110, 250)
TAIL_LIGHT = (40, 40, 255)
SHADOW = (25, 25, 25)
REFLECTOR = (30, 160, 240)
WINDOW = (45, 40, 40)

SKY = {  # (top, horizon) per time of day
    "day": ((235, 190, 120), (245, 225, 200)),
    "dusk": ((120, 60, 75), (90, 150, 240)),
    "night": ((30, 15, 10), (60, 45, 40)),
}
LIGHT = {"day": 1.0, "dusk": 0.62, "night": 0.1}
FOG_COLOUR = {"day": (182, 182, 182), "dusk": (140, 140, 152), "night": (45, 45, 45)}
VISIBILITY_M = {"clear": 900.0, "rain": 140.0, "fog": 28.0}
VEIL = {"clear": 0.0, "rain": 0.08, "fog": 0.4}  # haze even right in front of the camera
RAIN_DIMMING = 0.8
HEADLIGHT_GAIN = 0.5
HEADLIGHT_REACH_M = 20.0


@dataclass(frozen=True)
class Vehicle:
    """One vehicle ahead: distance, lateral offset from the ego lane centre (left +), size."""

    distance_m: float
    lateral_m: float
    color: tuple[int, int, int]
    width_m: float = 1.8
    height_m: float = 1.45


@dataclass(frozen=True)
class FrameState:
    """What changes from frame to frame."""

    steering_deg: float
    travelled_m: float
    ego_offset_m: float = 0.0
    vehicles: tuple[Vehicle, ...] = ()
    rain_seed: int = 0


@dataclass(frozen=True)
class Look:
    """What stays fixed over a segment: light, weather and road layout."""

    time_of_day: str = "day"
    weather: str = "clear"
    lane_count: int = 2
    ego_lane: int = 0
    road_works: bool = False

    @property
    def fog(self) -> np.ndarray:
        return np.array(FOG_COLOUR[self.time_of_day], np.float64)

    def light(self, z: np.ndarray, headlit: bool) -> np.ndarray:
        """Illumination of a surface at distance z (night adds the ego headlights)."""
        base = LIGHT[self.time_of_day] * (RAIN_DIMMING if self.weather == "rain" else 1.0)
        if headlit and self.time_of_day != "day":
            base = base + HEADLIGHT_GAIN * np.exp(-((z / HEADLIGHT_REACH_M) ** 2))
        return np.minimum(base + 0.0 * z, 1.0)

    def fog_alpha(self, z: np.ndarray) -> np.ndarray:
        return 1.0 - (1.0 - VEIL[self.weather]) * np.exp(-z / VISIBILITY_M[self.weather])

    def shades(
        self,
        color: tuple[int, int, int],
        z: np.ndarray,
        *,
        headlit: bool = True,
        emissive: bool = False,
    ) -> list[tuple[int, int, int]]:
        """The colours a surface of base colour `color` shows at each distance in z."""
        z = np.asarray(z, np.float64).reshape(-1, 1)
        light = 1.0 if emissive else self.light(z, headlit)
        alpha = self.fog_alpha(z)
        out = np.asarray(color, np.float64) * light * (1.0 - alpha) + self.fog * alpha
        return [tuple(row) for row in np.clip(out, 0, 255).astype(int).tolist()]

    def shade(self, color: tuple[int, int, int], z: float, **flags: bool) -> tuple[int, int, int]:
        """The colour a surface of base colour `color` shows at distance z."""
        return self.shades(color, np.array([z]), **flags)[0]

    def lane_edges(self) -> tuple[float, float]:
        """Lateral position (left +) of the road's left and right edge lines."""
        left = (self.ego_lane + 0.5) * LANE_WIDTH_M
        return left, left - self.lane_count * LANE_WIDTH_M


def background(look: Look) -> np.ndarray:
    """Sky gradient above the horizon and fogged grass below it, one image per segment."""
    rows = np.arange(HEIGHT, dtype=np.float64) + 0.5
    column = np.empty((HEIGHT, 3), np.float64)
    sky = rows < HORIZON_ROW
    top, horizon = (np.array(c, np.float64) for c in SKY[look.time_of_day])
    frac = (rows[sky] / HORIZON_ROW)[:, None]
    sky_rgb = top * (1 - frac) + horizon * frac
    if look.weather == "rain":
        sky_rgb = sky_rgb * 0.4 + look.fog * 0.6
    elif look.weather == "fog":
        sky_rgb = np.broadcast_to(look.fog, sky_rgb.shape)
    column[sky] = sky_rgb
    z = FOCAL_PX * CAMERA_HEIGHT_M / np.maximum(rows[~sky] - HORIZON_ROW, 0.5)
    alpha = look.fog_alpha(z)[:, None]
    grass = np.array(GRASS, np.float64) * look.light(z, headlit=False)[:, None]
    column[~sky] = grass * (1 - alpha) + look.fog * alpha
    image = np.clip(column, 0, 255).astype(np.uint8)[:, None, :]
    return np.ascontiguousarray(np.broadcast_to(image, (HEIGHT, WIDTH, 3)))


class Renderer:
    """Draws frames of one segment's look into a reused buffer."""

    def __init__(self, look: Look) -> None:
        self.look = look
        self.background = background(look)
        self.frame = np.empty_like(self.background)
        self.left, self.right = look.lane_edges()
        bands = np.array(ROAD_BANDS)
        self.band_z0, self.band_z1 = bands[:, 0], bands[:, 1]
        middle = np.sqrt(self.band_z0 * self.band_z1)
        self.road_colours = look.shades(ASPHALT, middle)
        self.yellow_colours = look.shades(LANE_YELLOW, middle)
        self.white_colours = look.shades(LANE_WHITE, middle)

    def project(self, z: np.ndarray, y: np.ndarray, state: FrameState) -> np.ndarray:
        """Screen points (cv2 fixed point) of road points at distance z, lateral y (left +)."""
        curvature = np.radians(state.steering_deg) / (STEER_RATIO * WHEELBASE_M)
        lateral = y + 0.5 * curvature * z * z - state.ego_offset_m
        u = CENTER_COL - FOCAL_PX * lateral / z
        v = HORIZON_ROW + FOCAL_PX * CAMERA_HEIGHT_M / z
        return np.round(np.stack([u, v], axis=-1) * SCALE).astype(np.int32)

    def strips(
        self, z0: np.ndarray, z1: np.ndarray, y0: np.ndarray, y1: np.ndarray, state: FrameState
    ) -> np.ndarray:
        """Polygons (n, 8, 2) of road patches between distances z0..z1 and laterals y0..y1."""
        z0, z1, y0, y1 = (np.asarray(a, np.float64).reshape(-1, 1) for a in (z0, z1, y0, y1))
        z = z0 * (z1 / z0) ** STRIP_STEPS
        y0, y1 = np.broadcast_to(y0, z.shape), np.broadcast_to(y1, z.shape)
        return np.concatenate(
            [self.project(z, y0, state), self.project(z[:, ::-1], y1, state)], axis=1
        )

    def _fill(self, polygons: np.ndarray, colours: list[tuple[int, int, int]]) -> None:
        for polygon, colour in zip(polygons, colours, strict=True):
            cv2.fillPoly(self.frame, [polygon], colour, cv2.LINE_8, SHIFT)

    def _upright(self, z: np.ndarray, y: np.ndarray, height_m: float, state: FrameState):
        """Screen base points (n, 2), top rows and pixels per metre of upright objects."""
        base = self.project(z, y, state) / SCALE
        px_per_m = FOCAL_PX / z
        return base, base[:, 1] - height_m * px_per_m, px_per_m

    def draw(self, state: FrameState) -> np.ndarray:
        """The frame for one state (BGR, HEIGHT x WIDTH); the buffer is reused between calls."""
        np.copyto(self.frame, self.background)
        z0, z1 = self.band_z0, self.band_z1
        road = self.strips(z0, z1, self.left + SHOULDER_M, self.right - SHOULDER_M, state)
        self._fill(road, self.road_colours)
        self._draw_posts(state)
        half = LINE_WIDTH_M / 2
        self._fill(
            self.strips(z0, z1, self.left + half, self.left - half, state), self.yellow_colours
        )
        self._fill(
            self.strips(z0, z1, self.right + half, self.right - half, state), self.white_colours
        )
        self._draw_dashes(state)
        if self.look.road_works:
            self._draw_road_works(state)
        for vehicle in sorted(state.vehicles, key=lambda v: -v.distance_m):
            self._draw_vehicle(vehicle, state)
        if self.look.weather == "rain":
            self._draw_rain(state.rain_seed)
        return self.frame

    @staticmethod
    def _world_positions(travelled: float, period: float, z_max: float) -> np.ndarray:
        """Distances ahead of road-fixed objects spaced `period` apart (they move with speed)."""
        first = np.ceil((travelled + Z_NEAR) / period)
        last = np.floor((travelled + z_max) / period)
        return np.arange(first, last + 1) * period - travelled

    def _draw_dashes(self, state: FrameState) -> None:
        if self.look.lane_count < 2:
            return
        starts = self._world_positions(state.travelled_m - DASH_LENGTH_M, DASH_PERIOD_M, Z_FAR)
        z0 = np.maximum(starts, Z_NEAR)
        z1 = starts + DASH_LENGTH_M
        lanes = self.left - LANE_WIDTH_M * np.arange(1, self.look.lane_count)
        y = np.repeat(lanes, len(z0))
        z0, z1 = np.tile(z0, len(lanes)), np.tile(z1, len(lanes))
        half = LINE_WIDTH_M / 2
        self._fill(self.strips(z0, z1, y + half, y - half, state), self.look.shades(LANE_WHITE, z0))

    def _draw_posts(self, state: FrameState) -> None:
        z = self._world_positions(state.travelled_m, POST_PERIOD_M, 100.0)[::-1]
        colours = self.look.shades(POST, z)
        reflectors = self.look.shades(REFLECTOR, z, emissive=True)
        for y in (self.left + SHOULDER_M + 0.8, self.right - SHOULDER_M - 0.8):
            base, top, ppm = self._upright(z, np.full_like(z, y), 1.0, state)
            for (u, v), t, p, c, r in zip(base, top, ppm, colours, reflectors, strict=True):
                cv2.line(self.frame, (int(u), int(v)), (int(u), int(t)), c, max(1, int(0.12 * p)))
                cv2.circle(self.frame, (int(u), int(t)), max(1, int(0.06 * p)), r, -1)

    def _draw_road_works(self, state: FrameState) -> None:
        z = self._world_positions(state.travelled_m, CONE_PERIOD_M, 110.0)[::-1]
        base, top, ppm = self._upright(z, np.full_like(z, self.right + 0.4), 0.75, state)
        half = 0.2 * ppm
        cones = np.stack(
            [
                base - np.stack([half, 0 * half], 1),
                base + np.stack([half, 0 * half], 1),
                np.stack([base[:, 0], top], 1),
            ],
            axis=1,
        )
        self._fill(np.round(cones * SCALE).astype(np.int32), self.look.shades(CONE_ORANGE, z))
        band = base[:, 1] - 0.45 * (base[:, 1] - top)
        for u, b, h, p, c in zip(
            base[:, 0], band, half, ppm, self.look.shades(LANE_WHITE, z), strict=True
        ):
            cv2.line(
                self.frame,
                (int(u - 0.45 * h), int(b)),
                (int(u + 0.45 * h), int(b)),
                c,
                max(1, int(0.08 * p)),
            )
        z = self._world_positions(state.travelled_m, BARRIER_PERIOD_M, 110.0)[::-1]
        base, top, ppm = self._upright(z, np.full_like(z, self.right - 1.2), 0.9, state)
        oranges, whites = self.look.shades(CONE_ORANGE, z), self.look.shades(LANE_WHITE, z)
        for (u, v), t, p, orange, white in zip(base, top, ppm, oranges, whites, strict=True):
            x0, x1, y0, y1 = int(u - p), int(u + p), int(t), int(v)
            cv2.rectangle(self.frame, (x0, y0), (x1, y1), orange, -1)
            stripe = max(2, int(0.4 * p))
            for x in range(x0 + stripe // 2, x1, 2 * stripe):
                cv2.rectangle(self.frame, (x, y0), (min(x + stripe // 2, x1), y1), white, -1)

    def _draw_vehicle(self, vehicle: Vehicle, state: FrameState) -> None:
        z = vehicle.distance_m
        if z < Z_NEAR + 1.0:
            return
        base, top, ppm = self._upright(
            np.array([z]), np.array([vehicle.lateral_m]), vehicle.height_m, state
        )
        (u, v), top, ppm = base[0], top[0], ppm[0]
        half = 0.5 * vehicle.width_m * ppm
        x0, x1, y0, y1 = int(u - half), int(u + half), int(top), int(v)
        height = y1 - y0
        frame, shade = self.frame, self.look.shade
        cv2.rectangle(
            frame, (x0 - 2, y1 - max(1, height // 12)), (x1 + 2, y1), shade(SHADOW, z), -1
        )
        cv2.rectangle(frame, (x0, y0), (x1, y1 - height // 12), shade(vehicle.color, z), -1)
        inset = max(1, int(0.12 * (x1 - x0)))
        window_bottom = y0 + int(0.38 * height)
        cv2.rectangle(
            frame,
            (x0 + inset, y0 + max(1, height // 10)),
            (x1 - inset, window_bottom),
            shade(WINDOW, z),
            -1,
        )
        light_top, light_bottom = y0 + int(0.5 * height), y0 + int(0.64 * height)
        lamp = shade(TAIL_LIGHT, z, emissive=self.look.time_of_day != "day")
        width = max(1, int(0.18 * (x1 - x0)))
        cv2.rectangle(frame, (x0 + 1, light_top), (x0 + width, light_bottom), lamp, -1)
        cv2.rectangle(frame, (x1 - width, light_top), (x1 - 1, light_bottom), lamp, -1)
        if self.look.time_of_day == "night":
            glow = max(2, int(0.15 * ppm))
            centre = (light_top + light_bottom) // 2
            for x in (x0 + width // 2, x1 - width // 2):
                cv2.circle(frame, (x, centre), glow, lamp, -1, cv2.LINE_AA)

    def _draw_rain(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        start = rng.uniform((0, 0), (WIDTH, HEIGHT), size=(RAIN_STREAKS, 2))
        length = rng.uniform(18, 45, size=(RAIN_STREAKS, 1))
        end = start + length * np.array([0.25, 1.0])
        lines = np.stack([start, end], axis=1).astype(np.int32)
        colour = (200, 200, 200) if self.look.time_of_day == "day" else (120, 120, 125)
        cv2.polylines(self.frame, list(lines), False, colour, 1)


def encode_video(path: Path, frames: Iterable[np.ndarray]) -> int:
    """Encode BGR frames as a bare HEVC stream (20 fps, yuv420p); returns the frame count.

    The stream takes the first frame's size (the renderer's 1164x874; tests write small ones).
    """
    count = 0
    with av.open(str(path), "w", format="hevc") as container:
        stream = container.add_stream("libx265", rate=int(layout.VIDEO_FPS), options=X265_OPTIONS)
        stream.pix_fmt = "yuv420p"
        for bgr in frames:
            if count == 0:
                stream.height, stream.width = bgr.shape[:2]
            frame = av.VideoFrame.from_ndarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420), "yuv420p")
            frame.pts = count
            container.mux(stream.encode(frame))
            count += 1
        container.mux(stream.encode(None))
    return count
