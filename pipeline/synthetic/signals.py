"""The true signals of a synthetic route: smooth random steering, speed, lead and traffic.

Every signal is a function of route time, so consecutive segments of one route continue each
other; a route's seed alone fixes them."""

from __future__ import annotations

import numpy as np

MAX_STEERING_DEG = 30.0


SPEED_MPS = (15.0, 33.0)


LEAD_DISTANCE_M = (8.0, 80.0)


LEAD_GAP_EVERY_S = 90.0


LEAD_GAP_S = (3.0, 12.0)


CLUTTER_EVERY_M = 55.0


RADAR_RANGE_M = (2.0, 150.0)


TRAFFIC_VEHICLES = {"light": 1, "medium": 2, "heavy": 4}


CAR_COLOURS = ((40, 40, 170), (160, 160, 160), (150, 80, 30), (30, 30, 30), (210, 210, 215))


class Smooth:
    """A smooth random process in [-1, 1]: a normalised sum of slow sinusoids."""

    def __init__(self, rng: np.random.Generator, periods_s: tuple[float, float], n: int = 3):
        weights = rng.uniform(0.3, 1.0, n)
        self.amplitudes = weights / weights.sum()
        self.omegas = 2 * np.pi / rng.uniform(*periods_s, n)
        self.phases = rng.uniform(0, 2 * np.pi, n)

    def _arg(self, t: np.ndarray) -> np.ndarray:
        return np.multiply.outer(np.asarray(t, np.float64), self.omegas) + self.phases

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.sin(self._arg(t)) @ self.amplitudes

    def rate(self, t: np.ndarray) -> np.ndarray:
        return np.cos(self._arg(t)) @ (self.amplitudes * self.omegas)

    def integral(self, t: np.ndarray) -> np.ndarray:
        return -np.cos(self._arg(t)) @ (self.amplitudes / self.omegas)


def _scaled(lo_hi: tuple[float, float]) -> tuple[float, float]:
    """Mid point and half range of an interval."""
    return (lo_hi[0] + lo_hi[1]) / 2, (lo_hi[1] - lo_hi[0]) / 2


class RouteSignals:
    """The true signals of one route as functions of route time (seconds)."""

    def __init__(self, route_seed: int, horizon_s: float) -> None:
        rng = np.random.default_rng([route_seed, 1])
        self._steer = Smooth(rng, (6.0, 40.0))
        self._speed = Smooth(rng, (25.0, 120.0))
        self._lead = Smooth(rng, (25.0, 90.0))
        self._lead_lateral = Smooth(rng, (5.0, 20.0))
        self._ego = Smooth(rng, (4.0, 15.0))
        self._traffic = [Smooth(rng, (15.0, 60.0)) for _ in range(max(TRAFFIC_VEHICLES.values()))]
        self._traffic_lateral = [Smooth(rng, (4.0, 12.0)) for _ in self._traffic]
        self.colour_offset = int(rng.integers(len(CAR_COLOURS)))
        self.gaps = self._draw_gaps(np.random.default_rng([route_seed, 2]), horizon_s)
        self._route_seed = route_seed

    @staticmethod
    def _draw_gaps(rng: np.random.Generator, horizon_s: float) -> np.ndarray:
        """Intervals without a lead, drawn sequentially so a longer horizon keeps the prefix."""
        gaps, t = [], rng.exponential(LEAD_GAP_EVERY_S)
        while t < horizon_s:
            length = rng.uniform(*LEAD_GAP_S)
            gaps.append((t, t + length))
            t += length + rng.exponential(LEAD_GAP_EVERY_S)
        return np.array(gaps, np.float64).reshape(-1, 2)

    def steering_deg(self, t: np.ndarray) -> np.ndarray:
        return MAX_STEERING_DEG * np.clip(1.25 * self._steer(t), -1.0, 1.0)

    def speed_mps(self, t: np.ndarray) -> np.ndarray:
        mid, half = _scaled(SPEED_MPS)
        return mid + half * self._speed(t)

    def travelled_m(self, t: np.ndarray) -> np.ndarray:
        mid, half = _scaled(SPEED_MPS)
        return mid * np.asarray(t) + half * self._speed.integral(t)

    def lead_distance_m(self, t: np.ndarray) -> np.ndarray:
        mid, half = _scaled(LEAD_DISTANCE_M)
        return mid + half * self._lead(t)

    def lead_rate_mps(self, t: np.ndarray) -> np.ndarray:
        return _scaled(LEAD_DISTANCE_M)[1] * self._lead.rate(t)

    def lead_present(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t)[..., None]
        return ~np.any((t >= self.gaps[:, 0]) & (t < self.gaps[:, 1]), axis=-1)

    def lead_instance(self, t: np.ndarray) -> np.ndarray:
        """Which lead it is: a new vehicle (and radar track) appears after every gap."""
        return np.searchsorted(self.gaps[:, 1], np.asarray(t), side="right")

    def lead_lateral_m(self, t: np.ndarray) -> np.ndarray:
        return 0.35 * self._lead_lateral(t)

    def ego_offset_m(self, t: np.ndarray) -> np.ndarray:
        return 0.25 * self._ego(t)

    def traffic_distance_m(self, slot: int, t: np.ndarray) -> np.ndarray:
        lo = 12.0 + 25.0 * slot
        return lo + 14.0 * (1.0 + self._traffic[slot](t))

    def traffic_rate_mps(self, slot: int, t: np.ndarray) -> np.ndarray:
        return 14.0 * self._traffic[slot].rate(t)

    def traffic_wiggle_m(self, slot: int, t: np.ndarray) -> np.ndarray:
        return 0.3 * self._traffic_lateral[slot](t)

    def clutter(self, max_travel_m: float) -> np.ndarray:
        """Road-fixed objects beside the road as rows (position along the road m, lateral m)."""
        rng = np.random.default_rng([self._route_seed, 3])
        rows, s = [], 0.0
        while s < max_travel_m + RADAR_RANGE_M[1]:
            s += rng.exponential(CLUTTER_EVERY_M)
            rows.append((s, rng.choice((-1.0, 1.0)) * rng.uniform(4.0, 12.0)))
        return np.array(rows, np.float64).reshape(-1, 2)
