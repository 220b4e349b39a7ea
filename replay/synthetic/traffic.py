"""Traffic on the two crossing roads: cars on lanes, moving linearly in time, never overlapping.

Road geometry lives here too (one place for every width and offset), in the intersection frame L:
origin at the crossing centre on the ground, x along road A (the road the vehicle drives), y along
road B, z up. Right-hand traffic: on road A the +x lanes are at y < 0, on road B the +y lanes at x > 0.
Road A is green (moving traffic), road B red (queues at the stop lines, a few cars leaving).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

LANE_W_M = 3.5
ROAD_A_HALF_M = 9.8            # 2 lanes each way + a parking strip each side
ROAD_B_HALF_M = 7.0            # 2 lanes each way
SIDEWALK_M = 4.0
LANES_M = (1.75, 5.25)         # lane centres, |lateral offset|
PARKING_M = 8.45               # parking strip centre on road A
STOP_LINE_GAP_M = 5.0          # stop line this far outside the crossing road's edge (crosswalk before it)

# DAIR-V2X car superclass (docs/architecture.md#the-dair-v2x-c-folder): type -> (probability, (l, w, h) ranges in m)
KINDS = {
    "Car": (0.75, ((4.2, 4.9), (1.75, 1.9), (1.40, 1.60))),
    "Van": (0.12, ((4.8, 5.4), (1.90, 2.05), (1.90, 2.20))),
    "Truck": (0.07, ((7.5, 10.0), (2.30, 2.50), (2.80, 3.40))),
    "Bus": (0.06, ((10.5, 12.0), (2.45, 2.55), (3.00, 3.30))),
}
# body colours, BGR: mostly white / silver / black / grey as in real traffic
COLOURS = ((235, 235, 235), (200, 200, 196), (30, 30, 32), (110, 110, 112), (40, 40, 170), (150, 80, 30),
           (90, 50, 20), (160, 190, 210), (60, 110, 60), (60, 170, 220))
_COLOUR_P = np.array([6, 5, 5, 4, 1.5, 1.5, 1, 1, 0.5, 0.5])


@dataclass(frozen=True)
class Car:
    kind: str                       # "Car" | "Van" | "Truck" | "Bus"
    size: tuple[float, float, float]  # (l, w, h) m
    road: str                       # "A" (along x) or "B" (along y)
    lateral_m: float                # across-road position: L-frame y on road A, x on road B
    heading: int                    # +1 / -1 along the road axis
    s0_m: float                     # along-road position of the centre at t = 0
    speed_mps: float                # along the road axis (0 = parked / stopped)
    yaw_jitter_rad: float           # small body yaw off the lane direction (motion stays on the lane)
    colour: tuple[int, int, int]    # body BGR
    ego: bool = False

    def along(self, t_s: float) -> float:
        return self.s0_m + self.heading * self.speed_mps * t_s

    def box_L(self, t_s: float) -> np.ndarray:
        """(7,) box (x, y, z, l, w, h, yaw) in L at time t (emiff_core/geometry/boxes.py layout)."""
        s, (l, w, h) = self.along(t_s), self.size
        if self.road == "A":
            x, y, yaw = s, self.lateral_m, 0.0 if self.heading > 0 else np.pi
        else:
            x, y, yaw = self.lateral_m, s, np.pi / 2 * self.heading
        return np.array([x, y, h / 2, l, w, h, yaw + self.yaw_jitter_rad])

    def velocity_L(self) -> np.ndarray:
        """(3,) m/s in L."""
        v = self.heading * self.speed_mps
        return np.array([v, 0.0, 0.0]) if self.road == "A" else np.array([0.0, v, 0.0])


def _random_car(rng: np.random.Generator, kinds: tuple[str, ...] = tuple(KINDS)) -> tuple[str, tuple, tuple]:
    p = np.array([KINDS[k][0] for k in kinds])
    kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    size = tuple(float(rng.uniform(lo, hi)) for lo, hi in KINDS[kind][1])
    colour = COLOURS[int(rng.choice(len(COLOURS), p=_COLOUR_P / _COLOUR_P.sum()))]
    if kind in ("Truck", "Bus") and rng.random() < 0.6:
        colour = COLOURS[int(rng.integers(0, 2))]  # white / silver bodies dominate for big vehicles
    return kind, size, colour


def _fits(cars: list[Car], new: Car, t_span: tuple[float, float], gap_m: float) -> bool:
    """Along-road interval test against cars of the same lane at both ends of the time span.

    Motion is linear, so the gap between two cars is linear in t: checking both ends covers the span.
    """
    for c in cars:
        need = (c.size[0] + new.size[0]) / 2 + gap_m + (4.0 if c.ego or new.ego else 0.0)
        if any(abs(c.along(t) - new.along(t)) < need for t in t_span) or \
                (c.along(t_span[0]) - new.along(t_span[0])) * (c.along(t_span[1]) - new.along(t_span[1])) <= 0:
            return False
    return True


def _fill_lane(rng, lane: list[Car], road: str, lateral: float, heading: int, s_range: tuple[float, float],
               speed: float, gap_mean_m: float, t_span, parked: bool = False) -> None:
    """Walk the lane from s_range[0] to s_range[1] and drop cars with random gaps."""
    s = s_range[0] + rng.uniform(0, gap_mean_m)
    while s < s_range[1]:
        kind, size, colour = _random_car(rng, ("Car", "Van") if parked else tuple(KINDS))
        v = 0.0 if parked else float(np.clip(speed + rng.uniform(-2, 2), 0, 15))
        car = Car(kind, size, road, lateral + float(rng.uniform(-0.2, 0.2)), heading, s + size[0] / 2, v,
                  float(rng.uniform(-0.025, 0.025)), colour)
        if not _fits(lane, car, t_span, 1.5) and v > 0:
            # platoon: take the speed of the nearest car, which keeps the t = 0 gap for the whole span
            near = min(lane, key=lambda c: abs(c.along(0) - car.s0_m), default=None)
            if near is not None:
                car = replace(car, speed_mps=near.speed_mps)
        if _fits(lane, car, t_span, 1.5):
            lane.append(car)
        s += size[0] + 1.5 + rng.exponential(gap_mean_m)


def _queue(rng, lane: list[Car], lateral: float, heading: int, stop_s: float, n: int) -> None:
    """Cars stopped behind a red light: the first at the stop line, the rest bumper to bumper."""
    s = stop_s
    for _ in range(n):
        kind, size, colour = _random_car(rng)
        lane.append(Car(kind, size, "B", lateral + float(rng.uniform(-0.2, 0.2)), heading,
                        s - heading * size[0] / 2, 0.0, float(rng.uniform(-0.025, 0.025)), colour))
        s -= heading * (size[0] + rng.uniform(1.5, 3.5))


def make_traffic(rng: np.random.Generator, ego: Car, t_span: tuple[float, float], density: float) -> list[Car]:
    """All cars of one scene (ego included, first). Cars on road A span the vehicle's 100 m and more."""
    gap = 20.0 / density
    x_lo, x_hi = ego.along(t_span[0]) - 45.0, ego.along(t_span[1]) + 140.0
    lanes: list[list[Car]] = []
    for heading in (+1, -1):
        base_speed = float(rng.uniform(5, 13))
        for lat in LANES_M:
            lane = [ego] if ego.lateral_m * -heading > 0 and abs(abs(ego.lateral_m) - lat) < 1 else []
            _fill_lane(rng, lane, "A", -heading * lat, heading, (x_lo, x_hi), base_speed, gap, t_span)
            lanes.append(lane)
        if rng.random() < 0.8:  # parked cars along the kerb
            park: list[Car] = []
            _fill_lane(rng, park, "A", -heading * PARKING_M, heading, (x_lo, x_hi), 0.0, gap * 1.5, t_span, True)
            lanes.append(park)
    stop = ROAD_A_HALF_M + STOP_LINE_GAP_M
    for heading in (+1, -1):
        for lat in LANES_M:
            queue: list[Car] = []
            _queue(rng, queue, heading * lat, heading, -heading * stop, int(rng.integers(0, 4 * density + 1)))
            lanes.append(queue)
            leaving: list[Car] = []  # cars that crossed before the light turned, moving away
            _fill_lane(rng, leaving, "B", heading * lat, heading, (stop, 70.0) if heading > 0 else (-70.0, -stop),
                       float(rng.uniform(4, 11)), gap * 2, t_span)
            lanes.append([c for c in leaving if abs(c.along(t_span[0])) - c.size[0] / 2 > stop])
    cars = [c for lane in lanes for c in lane if not c.ego]
    return [ego] + cars
