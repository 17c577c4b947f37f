"""A built-in Donkey-car-style simulator: a closed two-lane track seen from a forward camera.

Rendering is a per-pixel ground-plane lookup: every camera pixel below the horizon is
mapped once to a point on the ground in the car's frame; per frame those points are moved
to the car's pose and read from a pre-drawn top-down texture of the world. That makes a
160x120 frame cost a few thousand array reads (thousands of frames/s on one core).
Lighting, palette and texture come from ``appearance_seed`` so distribution shift can be
produced on purpose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import gymnasium as gym
import numpy as np

from safepred.systems.base import System, resize_frame
from safepred.systems.donkey.tub import TubWriter

CAMERA_W, CAMERA_H = 160, 120


@dataclass(frozen=True)
class Track:
    """A closed centreline sampled every ``spacing`` metres, with left normals."""

    points: np.ndarray  # (n, 2)
    tangents: np.ndarray  # (n, 2)
    normals: np.ndarray  # (n, 2), pointing left of the driving direction
    spacing: float
    lane_width: float

    @property
    def right_lane(self) -> np.ndarray:
        """Centreline of the right lane (the lane the car must stay in)."""
        return self.points - self.normals * (self.lane_width / 2)


@lru_cache(maxsize=8)
def make_track(track_seed: int = 0, radius: float = 9.0, lane_width: float = 0.7) -> Track:
    """A smooth closed track: a circle with a few low-frequency radial bumps."""
    rng = np.random.default_rng(track_seed)
    t = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    r = radius * (
        1
        + 0.22 * np.sin(2 * t + rng.uniform(0, 2 * np.pi))
        + 0.10 * np.sin(3 * t + rng.uniform(0, 2 * np.pi))
    )
    dense = np.stack([r * np.cos(t), r * np.sin(t)], 1)
    seg = np.linalg.norm(np.diff(dense, axis=0, append=dense[:1]), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    spacing = 0.05
    s_new = np.arange(0, s[-1], spacing)
    closed = np.vstack([dense, dense[:1]])
    pts = np.stack([np.interp(s_new, s, closed[:, 0]), np.interp(s_new, s, closed[:, 1])], 1)
    tan = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    normals = np.stack([-tan[:, 1], tan[:, 0]], 1)
    return Track(pts, tan, normals, spacing, lane_width)


@lru_cache(maxsize=8)
def _world_geometry(track_seed: int, radius: float, lane_width: float, res: float):
    """Signed lateral offset and arc length of every cell of a top-down grid."""
    from scipy.spatial import cKDTree

    track = make_track(track_seed, radius, lane_width)
    half = np.abs(track.points).max() + 4.0
    n = int(2 * half / res)
    xs = -half + (np.arange(n) + 0.5) * res
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    cells = np.stack([gx.ravel(), gy.ravel()], 1)
    _, idx = cKDTree(track.points).query(cells, workers=1)
    offset = ((cells - track.points[idx]) * track.normals[idx]).sum(1).reshape(n, n)
    arclen = (idx * track.spacing).reshape(n, n)
    return half, offset.astype(np.float32), arclen.astype(np.float32)


@lru_cache(maxsize=16)
def world_texture(
    track_seed: int = 0,
    appearance_seed: int = 0,
    radius: float = 9.0,
    lane_width: float = 0.7,
    res: float = 0.03,
) -> tuple[float, float, np.ndarray]:
    """The top-down colour image of the world for one appearance (lighting, palette, noise)."""
    half, offset, arclen = _world_geometry(track_seed, radius, lane_width, res)
    rng = np.random.default_rng(10_000 + appearance_seed)
    shifted = appearance_seed != 0
    road = np.array([85, 85, 90]) if not shifted else rng.uniform(50, 140, 3)
    grass = np.array([60, 120, 50]) if not shifted else rng.uniform(30, 170, 3)
    line = np.array([235, 235, 235]) if not shifted else rng.uniform(190, 255, 3)
    centre = np.array([230, 200, 40]) if not shifted else rng.uniform(150, 255, 3)
    amp = 12.0 if not shifted else rng.uniform(4, 40)
    n = offset.shape[0]
    coarse = rng.normal(0, 1, (n // 8 + 1, n // 8 + 1))
    noise = np.kron(coarse, np.ones((8, 8)))[:n, :n] * 0.6 + rng.normal(0, 0.4, (n, n))
    a = np.abs(offset)
    img = np.empty((n, n, 3), np.float32)
    img[:] = grass
    on_road = a <= lane_width
    img[on_road] = road
    edge = (a > lane_width - 0.05) & (a <= lane_width)
    img[edge] = line
    dashed = (a < 0.025) & ((arclen % 0.6) < 0.35)
    img[dashed] = centre
    img += noise[..., None] * amp
    return half, res, np.clip(img, 0, 255).astype(np.uint8)


def _focal(hfov_deg: float) -> float:
    """The camera's focal length in its own pixels for a horizontal field of view."""
    return (CAMERA_W / 2) / math.tan(math.radians(hfov_deg) / 2)


def _camera_rays(height: float, pitch_deg: float, hfov_deg: float, yaw_deg: float = 0.0,
                 roll_deg: float = 0.0):
    """Ground-plane coordinates (forward, left) of each pixel below the horizon, for a
    camera pitched down by ``pitch_deg``, turned left by ``yaw_deg`` and rolled by
    ``roll_deg`` (the picture turns clockwise by that much) on the car."""
    f = _focal(hfov_deg)
    u = np.arange(CAMERA_W) + 0.5 - CAMERA_W / 2
    v = np.arange(CAMERA_H) + 0.5 - CAMERA_H / 2
    uu, vv = np.meshgrid(u, v)
    if roll_deg:  # the pixel's direction in the unrolled camera
        r = math.radians(roll_deg)
        uu, vv = uu * math.cos(r) + vv * math.sin(r), -uu * math.sin(r) + vv * math.cos(r)
    pitch = math.radians(pitch_deg)
    # camera ray (right, down, forward) -> car frame (forward, left, up)
    fwd = f * math.cos(pitch) - vv * math.sin(pitch)
    up = -f * math.sin(pitch) - vv * math.cos(pitch)
    left = -uu
    hit = up < -1e-6
    t = np.where(hit, height / np.where(hit, -up, 1), 0)
    dist = np.where(hit, t * fwd, 0)
    hit &= dist < 25.0
    gf, gl = (t * fwd)[hit], (t * left)[hit]
    if yaw_deg:
        y = math.radians(yaw_deg)
        gf, gl = gf * math.cos(y) - gl * math.sin(y), gf * math.sin(y) + gl * math.cos(y)
    return hit, gf, gl, vv


def moved_camera(family: str, amount: float, hfov_deg: float = 100.0,
                 pitch_deg: float = 18.0) -> dict[str, float]:
    """The camera keyword arguments of a ``DonkeySim`` whose camera moved on the car as
    the geometric family ``family`` (``adaptation.corruptions``) moves the view by
    ``amount``: ``shift`` (a share of the width: the camera turned so that the picture's
    centre moves sideways by that much), ``roll`` (degrees), ``pitch`` (a share of the
    height: the centre moves down by that much) or ``zoom`` (a magnification: a narrower
    field of view). Drawn by the simulator, the moved view has what the camera sees at its
    borders, not a repeated border."""
    f = _focal(hfov_deg)
    if family == "shift":
        return {"camera_yaw_deg": math.degrees(math.atan(amount * CAMERA_W / f))}
    if family == "roll":
        return {"camera_roll_deg": float(amount)}
    if family == "pitch":
        return {"camera_pitch_deg": pitch_deg - math.degrees(math.atan(amount * CAMERA_H / f))}
    if family == "zoom":
        half = math.atan(math.tan(math.radians(hfov_deg) / 2) / amount)
        return {"camera_hfov_deg": math.degrees(2 * half)}
    raise ValueError(f"no camera move for family {family!r}; use shift, roll, pitch or zoom")


class DonkeySim(System):
    """A 1/10-scale car on a two-lane track; safe iff its centre is in the right lane.

    Args:
        image_size: side of the square observation given to controllers (the camera itself
            is 160x120, like donkeycar's).
        track_seed: the track's shape.
        appearance_seed: lighting, palette and texture (0 is the default look; any other
            value is a shifted domain).
        randomize_appearance: draw a fresh appearance per episode from ``reset``'s seed.
        dt: control period (donkeycar drives at 20 Hz).
        max_speed: top speed in m/s at full throttle.
        crash_offset: leaving the road by this many metres ends the episode.
        camera_height, camera_pitch_deg, camera_hfov_deg, camera_yaw_deg,
            camera_roll_deg: the camera's mount and lens (``moved_camera``: a mount that
            moved).
    """

    name = "donkey"
    state_names = ("x", "y", "yaw", "speed", "cte", "steer")
    action_dim = 2
    # leaving the road (beyond the left lane too) ends the episode: always a failure
    termination_implies_failure = True
    # collected as donkeycar Tub v2 (the interchange format), then decoded; real tubs too
    records_tubs = True
    redraws = True
    randomizes = True
    ground_camera = True
    camera_aspect = CAMERA_W / CAMERA_H  # the 160 x 120 camera read as a square frame

    def write_tub(self, path, camera: list[np.ndarray], actions: np.ndarray,
                  states: np.ndarray, meta: dict) -> None:
        """Record a simulated drive as a Tub v2: the camera frames, the actions as
        ``user/angle`` and ``user/throttle``, and the pose (``pos/cte``, ``pos/pos_x``,
        ``pos/pos_y``, ``pos/speed``) as donkeycar's simulator records it."""
        inputs = ["cam/image_array", "user/angle", "user/throttle", "user/mode", "pos/cte",
                  "pos/pos_x", "pos/pos_y", "pos/speed"]
        types = ["image_array", "float", "float", "str", "float", "float", "float", "float"]
        with TubWriter(path, inputs, types, {"simulator": "safepred.donkey", **meta}) as tub:
            for img, a, s in zip(camera, actions, states, strict=True):
                tub.write({"cam/image_array": img, "user/angle": a[0], "user/throttle": a[1],
                           "user/mode": "local", "pos/cte": s[4], "pos/pos_x": s[0],
                           "pos/pos_y": s[1], "pos/speed": s[3]})

    @classmethod
    def tub_label(cls, system_kwargs: dict) -> tuple[str, float | None]:
        """Safe iff the cross-track error lies within half the lane (``lane_width``)."""
        return "pos/cte", float(system_kwargs.get("lane_width", 0.7)) / 2

    @property
    def fps(self) -> float:
        """One step per control period."""
        return 1.0 / self.dt

    def __init__(
        self,
        image_size: int = 64,
        track_seed: int = 0,
        appearance_seed: int = 0,
        randomize_appearance: bool = False,
        dt: float = 0.05,
        max_speed: float = 2.5,
        crash_offset: float = 1.0,
        lane_width: float = 0.7,
        radius: float = 9.0,
        camera_height: float = 0.25,
        camera_pitch_deg: float = 18.0,
        camera_hfov_deg: float = 100.0,
        camera_yaw_deg: float = 0.0,
        camera_roll_deg: float = 0.0,
    ) -> None:
        super().__init__(image_size)
        self.action_space = gym.spaces.Box(
            np.array([-1.0, 0.0], np.float32), np.array([1.0, 1.0], np.float32)
        )
        self.track = make_track(track_seed, radius, lane_width)
        self.track_seed, self.radius, self.lane_width = track_seed, radius, lane_width
        self.appearance_seed = appearance_seed
        self.randomize_appearance = randomize_appearance
        self.dt, self.max_speed, self.crash_offset = dt, max_speed, crash_offset
        self.wheelbase, self.max_steer = 0.26, math.radians(28)
        self._hit, self._gf, self._gl, vv = _camera_rays(
            camera_height, camera_pitch_deg, camera_hfov_deg, camera_yaw_deg, camera_roll_deg
        )
        sky_t = np.clip((vv[~self._hit] + CAMERA_H / 2) / CAMERA_H, 0, 1)[:, None]
        self._sky_t = sky_t
        self._set_appearance(appearance_seed)
        self._pose = np.zeros(4)  # x, y, yaw, speed
        self._steer = 0.0
        self._idx = 0

    def _set_appearance(self, seed: int) -> None:
        self._half, self._res, self._tex = world_texture(
            self.track_seed, seed, self.radius, self.lane_width
        )
        rng = np.random.default_rng(20_000 + seed)
        top = np.array([150, 190, 235]) if seed == 0 else rng.uniform(60, 255, 3)
        bottom = np.array([215, 225, 235]) if seed == 0 else rng.uniform(60, 255, 3)
        self._sky = (top + (bottom - top) * self._sky_t).astype(np.uint8)
        self._brightness = 1.0 if seed == 0 else float(rng.uniform(0.6, 1.4))
        self.current_appearance = seed

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        if self.randomize_appearance:
            self._set_appearance(int(rng.integers(1, 2**31 - 1)))
        n = len(self.track.points)
        self._idx = int(rng.integers(n))
        start = self.track.right_lane[self._idx]
        lateral = rng.uniform(-0.12, 0.12)
        heading = math.atan2(self.track.tangents[self._idx, 1], self.track.tangents[self._idx, 0])
        heading += rng.uniform(-0.15, 0.15)
        pos = start + self.track.normals[self._idx] * lateral
        self._pose = np.array([pos[0], pos[1], heading, rng.uniform(0.5, 1.0)])
        self._steer = 0.0
        return self._observe(), self.info()

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), self.action_space.low,
                    self.action_space.high)
        x, y, yaw, v = self._pose
        self._steer += (a[0] * self.max_steer - self._steer) * 0.5  # servo lag
        accel = 3.0 * a[1] - 3.0 * v / self.max_speed
        v = max(0.0, v + accel * self.dt)
        x += v * math.cos(yaw) * self.dt
        y += v * math.sin(yaw) * self.dt
        yaw += v / self.wheelbase * math.tan(self._steer) * self.dt
        self._pose = np.array([x, y, yaw, v])
        self._nearest()
        info = self.info()
        offset = info["state"][4] - self.lane_width / 2
        terminated = abs(offset) > self.lane_width + self.crash_offset
        return self._observe(), float(v * self.dt), bool(terminated), False, info

    def _nearest(self) -> int:
        n = len(self.track.points)
        window = (self._idx + np.arange(-40, 80)) % n
        d = ((self.track.points[window] - self._pose[:2]) ** 2).sum(1)
        if d.min() > 1.0:  # lost (e.g. after a crash): search the whole track
            window = np.arange(n)
            d = ((self.track.points - self._pose[:2]) ** 2).sum(1)
        self._idx = int(window[np.argmin(d)])
        return self._idx

    def cte(self) -> float:
        """Cross-track error from the right lane's centre (positive: towards the left lane)."""
        i = self._idx
        offset = float((self._pose[:2] - self.track.points[i]) @ self.track.normals[i])
        return offset + self.lane_width / 2

    def state(self) -> np.ndarray:
        x, y, yaw, v = self._pose
        return np.array([x, y, yaw, v, self.cte(), self._steer], dtype=np.float32)

    def is_safe(self, state: np.ndarray) -> bool:
        return abs(float(state[4])) <= self.lane_width / 2

    def camera_frame(self) -> np.ndarray:
        """The 160x120 RGB frame of the car's camera."""
        x, y, yaw, _ = self._pose
        c, s = math.cos(yaw), math.sin(yaw)
        wx = x + self._gf * c - self._gl * s
        wy = y + self._gf * s + self._gl * c
        n = self._tex.shape[0]
        ix = np.clip(((wx + self._half) / self._res).astype(np.int32), 0, n - 1)
        iy = np.clip(((wy + self._half) / self._res).astype(np.int32), 0, n - 1)
        frame = np.empty((CAMERA_H, CAMERA_W, 3), np.uint8)
        frame[self._hit] = self._tex[iy, ix]
        frame[~self._hit] = self._sky
        if self._brightness != 1.0:
            frame = np.clip(frame * self._brightness, 0, 255).astype(np.uint8)
        return frame

    def _observe(self) -> np.ndarray:
        self.last_camera_frame = self.camera_frame()
        return resize_frame(self.last_camera_frame, self.image_size)

    def appearance_views(self, frames: np.ndarray, states: np.ndarray,
                         state_names: list[str], appearance: int,
                         steps: np.ndarray) -> np.ndarray:
        """The camera's frames at ``steps`` of a recorded drive, drawn again under
        ``appearance`` at the model's image size (``redrawn_camera``)."""
        out = np.empty((len(steps), self.image_size, self.image_size, 3), np.uint8)
        for j, frame in enumerate(self.redrawn_camera(states, state_names, appearance, steps)):
            out[j] = resize_frame(frame, self.image_size)
        return out

    def redrawn_camera(self, states: np.ndarray, state_names: list[str], appearance: int,
                       steps: np.ndarray) -> np.ndarray:
        """The camera's full frames (len(steps), 120, 160, 3) at ``steps`` of a recorded
        drive, drawn again under ``appearance``. The pose is the recorded position (``x``/
        ``y``, or a tub's ``pos/pos_x``/``pos/pos_y``) and the recorded ``yaw`` where there
        is one, else the direction of travel (a tub records no yaw; the car moves along its
        heading, so the step to the next position gives it exactly; a standing car keeps
        the last one)."""
        names = list(state_names)
        try:
            cx, cy = ((names.index("x"), names.index("y")) if "x" in names else
                      (names.index("pos/pos_x"), names.index("pos/pos_y")))
        except ValueError:
            raise ValueError(f"re-rendering a drive needs the car's position among its "
                             f"states (x, y or pos/pos_x, pos/pos_y), got {names}") from None
        xy = np.asarray(states, np.float64)[:, [cx, cy]]
        if "yaw" in names:
            yaw = np.asarray(states, np.float64)[:, names.index("yaw")]
        else:
            yaw = self._headings(xy)
        self._set_appearance(int(appearance))
        out = np.empty((len(steps), CAMERA_H, CAMERA_W, 3), np.uint8)
        for j, t in enumerate(steps):
            self._pose = np.array([xy[t, 0], xy[t, 1], yaw[t], 0.0])
            out[j] = self.camera_frame()
        return out

    def _headings(self, xy: np.ndarray) -> np.ndarray:
        """The heading at each recorded position: the direction of the next step (the
        last step's for the last position; the track's where the car never moves)."""
        d = np.diff(xy, axis=0)
        moving = np.hypot(d[:, 0], d[:, 1]) > 1e-6
        if not moving.any():
            i = int(np.argmin(((self.track.points - xy[0]) ** 2).sum(1)))
            return np.full(len(xy), math.atan2(self.track.tangents[i, 1],
                                               self.track.tangents[i, 0]))
        yaw = np.arctan2(d[:, 1], d[:, 0])
        # a standing car keeps the heading it had (the first moving one before it starts)
        last = np.maximum.accumulate(np.where(moving, np.arange(len(d)), -1))
        yaw = yaw[np.where(last >= 0, last, np.argmax(moving))]
        return np.append(yaw, yaw[-1])

    def expert_action(self) -> np.ndarray:
        """Pure pursuit on the right lane's centreline, slowing in curves."""
        x, y, yaw, v = self._pose
        lookahead = 0.6 + 0.4 * v
        n = len(self.track.points)
        j = (self._idx + int(lookahead / self.track.spacing)) % n
        d = self.track.right_lane[j] - np.array([x, y])
        local_y = -math.sin(yaw) * d[0] + math.cos(yaw) * d[1]
        ld2 = max(float(d @ d), 1e-6)
        steer = math.atan(2 * self.wheelbase * local_y / ld2)
        k = (self._idx + int(1.5 / self.track.spacing)) % n
        turn = abs(float(np.cross(self.track.tangents[self._idx], self.track.tangents[k])))
        target = 2.0 * (1 - 0.6 * min(turn * 2, 1))
        throttle = np.clip(target / self.max_speed + 0.8 * (target - v), 0, 1)
        return np.array([np.clip(steer / self.max_steer, -1, 1), throttle], np.float32)
