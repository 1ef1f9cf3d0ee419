"""Built-in synthetic RGB-D scenes: ray-cast rooms and streets, the project's default data.

No download: every sample is rendered on the fly, deterministic in (seed, split, index).
Two scene families, each built from axis-aligned boxes and planes intersected with all the
camera rays at once (NumPy):

* `indoor`: a room (3-8 m x 3-10 m, 2.4-3.2 m high) with a tiled, planked or carpeted floor,
  plain or striped walls with a door, windows and a skirting board, and furniture assembled
  from boxes (tables and chairs on legs, beds, sofas, wardrobes, shelves) with catalogue
  sizes; camera 1.0-1.8 m high looking into the room.
* `outdoor`: a street (2-4 lanes with dashed markings, sidewalks) between rows of buildings
  (6-35 m high, windows on a 3-3.5 m storey grid), parked and driving cars, vans and trucks
  of real sizes, lamp posts and trees, sky; camera 1.4-2.4 m high, mostly along the street.

Textures live on the surfaces in metres (tiles, planks, stripes, windows, lane dashes,
multi-octave value noise) and are low-passed by the pixel footprint, so perspective and
texture scale agree with the metric depth. The pinhole camera has a horizontal FoV drawn in
`hfov_deg` (default 40-110 degrees), a principal point up to 5 % off centre, square pixels,
random height, pitch, yaw and a little roll. Depth is z-buffer depth in metres; 0 marks sky
and surfaces beyond `max_range` (80 m outdoors, like a lidar's reach).

`spheres=n` adds up to n balls resting on the floor or the road, placed under random pixels
of the lower half of the view where nothing blocks them (0, the default, renders the scenes
as before): a ball's image elongates by 1 / cos of its angle off the optical axis, a direct
field-of-view cue (docs/camera_learning.md section 11). Their radii are drawn in 0.12-0.4 m
indoors and 0.3-0.8 m outdoors; `sphere_radius=r` makes every ball r metres (or a (lo, hi)
range), so that a ball's image size and the row it rests on also show the view's scale and
camera height (section 20). The radius draw is made either way, so everything else in each
scene stays as with the default radii.

`cache=True` keeps every rendered sample in memory (about 100 KB at 96x128) and returns copies
of it: a finite dataset drawn for several epochs renders each scene once, the same samples as
without it (`configs/small.py`, docs/camera_learning.md section 19).

`SyntheticSequence` films one scene from a camera moving along a path (walking through the
room, driving along the street) with one fixed K: sequences for the shared-camera benchmark.
"""

from __future__ import annotations

import colorsys
import math
from typing import Any, NamedTuple

import numpy as np

from unidepth_jax import pixels

_STREAM = 0x517E
_SEQ_STREAM = 0x5E9C
_SPHERE_STREAM = 0x5B4E
_SPLITS = {"train": 0, "val": 1, "test": 2}
SCENES = ("indoor", "outdoor")

# Pattern codes of the materials.
_PLAIN, _TILES, _PLANKS, _STRIPES, _FACADE, _ASPHALT, _CAR, _FOLIAGE, _WALL = range(9)


class _Scene:
    """Boxes with materials plus an enclosing room or a ground plane."""

    def __init__(self) -> None:
        self.bmin: list[np.ndarray] = []
        self.bmax: list[np.ndarray] = []
        self.bmat: list[int] = []
        self.materials: list[dict[str, Any]] = []
        self.room: np.ndarray | None = None  # (3,) extent of the room box [0, room]
        self.room_mats: tuple[int, ...] = ()  # floor, ceiling, wall -x, +x, -z, +z
        self.ground_mat: int | None = None
        self.sky: dict[str, Any] | None = None
        self.light = np.array([0.3, 1.0, 0.2])
        self.ambient = 0.5
        self.fog = math.inf
        self.tyre = -1
        self.path: dict[str, Any] = {}  # start pose and travel direction (camera paths)
        self.spheres: list[tuple[np.ndarray, float, int]] = []  # (centre, radius, material)

    def material(self, pattern: int, c1, c2=None, period: float = 1.0, **extra: Any) -> int:
        """Register a material and return its id."""
        c1 = np.asarray(c1, np.float32)
        c2 = c1 * 0.7 if c2 is None else np.asarray(c2, np.float32)
        self.materials.append(dict(pattern=pattern, c1=c1, c2=c2, period=period, **extra))
        return len(self.materials) - 1

    def box(self, lo, hi, mat: int) -> None:
        """Add an axis-aligned box [lo, hi] (world metres, Y up)."""
        self.bmin.append(np.asarray(lo, np.float64))
        self.bmax.append(np.asarray(hi, np.float64))
        self.bmat.append(mat)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))


# The lattice hash's multipliers. All of its arithmetic is uint32, wrapping mod 2**32 as the
# mixing intends; per lattice axis the product is taken once and shared by neighbours, since
# (i + 1) * c = i * c + c (mod 2**32). The values equal the uint64-and-mask form it replaced
# bit for bit (tests/test_data_synthetic.py), in ~35 % less time per hash.
_HX, _HY, _HMIX = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0x5BD1E995)


def _lattice(i: np.ndarray) -> np.ndarray:
    """Integer-valued float coordinates -> their low 32 bits as uint32 (two's complement)."""
    return i.astype(np.int64).astype(np.uint32)


def _mix(hx: np.ndarray, hy: np.ndarray, seed: int) -> np.ndarray:
    """The hash of premultiplied lattice parts hx = x * _HX, hy = y * _HY, in [0, 1)."""
    h = hx ^ hy
    h ^= np.uint32((seed * 0x9E3779B1) & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= _HMIX
    h ^= h >> np.uint32(15)
    return h * (1.0 / 4294967296.0)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic hash of integer lattice points to [0, 1) (uint32 mixing)."""
    return _mix(_lattice(ix) * _HX, _lattice(iy) * _HY, seed)


def _value_noise(s: np.ndarray, t: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) with feature size `scale` metres."""
    x, y = s / scale, t / scale
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    hx0, hy0 = _lattice(ix) * _HX, _lattice(iy) * _HY
    hx1, hy1 = hx0 + _HX, hy0 + _HY
    a, b = _mix(hx0, hy0, seed), _mix(hx1, hy0, seed)
    c, d = _mix(hx0, hy1, seed), _mix(hx1, hy1, seed)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _fbm(s, t, scale: float, seed: int, footprint: np.ndarray, octaves: int = 3) -> np.ndarray:
    """Zero-mean multi-octave noise in about [-0.5, 0.5], octaves below 2 pixels faded out."""
    out = np.zeros_like(s)
    amp = 0.5
    for o in range(octaves):
        sc = scale / 2**o
        fade = np.clip(sc / (2.0 * footprint) - 1.0, 0.0, 1.0)
        out += amp * fade * (_value_noise(s, t, sc, seed + 7919 * o) - 0.5)
        amp *= 0.5
    return out


def _aa(size: float, footprint: np.ndarray) -> np.ndarray:
    """Visibility in [0, 1] of a pattern feature `size` metres wide at a pixel footprint."""
    return np.clip(size / (2.0 * footprint) - 0.5, 0.0, 1.0)


def _stripe(coord: np.ndarray, period: float, width: float, footprint: np.ndarray) -> np.ndarray:
    """Antialiased coverage in [0, 1] of lines `width` wide every `period` metres."""
    frac = np.mod(coord, period)
    inside = (frac < width).astype(np.float64)
    coverage = width / period
    vis = _aa(width, footprint)
    return vis * inside + (1.0 - vis) * coverage


class SyntheticScenes:
    """Grain random-access source of ray-cast RGB-D scenes (see the module docstring).

    Each item: `rgb` (h, w, 3) uint8, `depth` (h, w) float32 metres (0 = invalid), `K` (3, 3)
    float32, `eval_mask` (h, w) bool, `dataset` name, `scene`, `min_depth`, `max_depth`.
    """

    def __init__(
        self,
        scene: str = "indoor",
        split: str = "train",
        num_samples: int = 10000,
        seed: int = 0,
        image_size: tuple[int, int] = (240, 320),
        hfov_deg: tuple[float, float] = (40.0, 110.0),
        max_range: float | None = None,
        min_depth: float = 0.01,
        max_depth: float | None = None,
        name: str | None = None,
        oblique_deg: tuple[float, float] | None = None,
        spheres: int = 0,
        cache: bool = False,
        sphere_radius: float | tuple[float, float] | None = None,
    ) -> None:
        if scene not in SCENES + ("mixed",):
            raise ValueError(f"synthetic scene must be one of {SCENES + ('mixed',)}, not {scene!r}")
        if split not in _SPLITS:
            raise ValueError(f"synthetic split must be one of {tuple(_SPLITS)}, not {split!r}")
        self.scene = scene
        self.split = split
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.hfov_deg = tuple(float(x) for x in hfov_deg)
        self.oblique_deg = _check_oblique(oblique_deg)
        self.spheres = _check_spheres(spheres)
        self.sphere_radius = _check_sphere_radius(sphere_radius)
        default_range = 20.0 if scene == "indoor" else 80.0
        self.max_range = float(max_range if max_range is not None else default_range)
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth if max_depth is not None else self.max_range)
        self.name = name or f"synthetic_{scene}"
        # Filled per process: Grain workers each get their own (empty) copy.
        self._cache: dict[int, dict[str, Any]] | None = {} if _check_cache(cache) else None

    def __len__(self) -> int:
        return self.num_samples

    def __repr__(self) -> str:
        return (
            f"SyntheticScenes(scene={self.scene!r}, split={self.split!r}, "
            f"num_samples={self.num_samples}, seed={self.seed}, image_size={self.image_size})"
        )

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = int(index)
        if not 0 <= index < self.num_samples:
            raise IndexError(f"{self!r} has no sample {index}")
        if self._cache is None:
            return self._render_sample(index)
        sample = self._cache.get(index)
        if sample is None:
            sample = self._cache[index] = self._render_sample(index)
        # Copies, so that nothing downstream can change what a later epoch reads.
        return {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in sample.items()}

    def _render_sample(self, index: int) -> dict[str, Any]:
        rng = np.random.default_rng([_STREAM, self.seed, _SPLITS[self.split], index])
        kind = self.scene if self.scene != "mixed" else SCENES[int(rng.integers(2))]
        h, w = self.image_size
        K = _random_intrinsics(rng, h, w, self.hfov_deg)
        if kind == "indoor":
            scene, R, origin = _build_room(rng, oblique_deg=self.oblique_deg)
        else:
            scene, R, origin = _build_street(rng, oblique_deg=self.oblique_deg)
        if self.spheres:
            # Its own stream: the rest of the scene is drawn exactly as without balls.
            srng = np.random.default_rng([_SPHERE_STREAM, self.seed, _SPLITS[self.split], index])
            _add_spheres(scene, srng, K, R, origin, (h, w), self.spheres, self.sphere_radius)
        noise_seed = int(rng.integers(1 << 30))
        rgb, depth = _render(scene, K, R, origin, (h, w), self.max_range, noise_seed)
        rgb = rgb + rng.normal(0.0, 1.5 / 255.0, rgb.shape)
        rgb8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
        depth = depth.astype(np.float32)
        return dict(
            rgb=rgb8,
            depth=depth,
            K=K.astype(np.float32),
            eval_mask=(depth > 0) & (depth < self.max_depth),
            dataset=self.name,
            scene=kind,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
            path=f"synthetic://{self.name}/{self.split}/{index}",
        )


class SyntheticSequence:
    """Frames of one synthetic room or street filmed by a camera moving along a path.

    Indoors the camera walks forward across the room (up to `travel` metres, default 2.5,
    stopping 0.4 m short of the walls; furniture keeps clear of the walk); outdoors it drives
    along the street (default 20 m; its lane is kept free of vehicles). Along the way the yaw
    pans by +-`pan_deg` (default 15 indoors, 5 outdoors) and the height bobs by 2 cm. K is
    fixed for the whole sequence (drawn like `SyntheticScenes`), the scene is static, and
    frame i is a pure function of (scene, seed, split, index, i). Each frame is a `SyntheticScenes`
    item plus `frame` (its number) and `pose` (4, 4) float64 camera-to-world (world Y up,
    camera x right, y down, z forward; metres).
    """

    def __init__(
        self,
        scene: str = "indoor",
        index: int = 0,
        num_frames: int = 24,
        seed: int = 0,
        split: str = "test",
        image_size: tuple[int, int] = (240, 320),
        hfov_deg: tuple[float, float] = (40.0, 110.0),
        travel: float | None = None,
        pan_deg: float | None = None,
        max_range: float | None = None,
        min_depth: float = 0.01,
        max_depth: float | None = None,
    ) -> None:
        if scene not in SCENES + ("mixed",):
            raise ValueError(f"synthetic scene must be one of {SCENES + ('mixed',)}, not {scene!r}")
        if split not in _SPLITS:
            raise ValueError(f"synthetic split must be one of {tuple(_SPLITS)}, not {split!r}")
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        self.seed, self.split, self.index = int(seed), split, int(index)
        self.num_frames = int(num_frames)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        # The requested scene is part of the seed: room i and street i get different cameras.
        code = (SCENES + ("mixed",)).index(scene)
        rng = np.random.default_rng([_SEQ_STREAM, self.seed, _SPLITS[split], self.index, code])
        self.kind = scene if scene != "mixed" else SCENES[int(rng.integers(2))]
        self._code = code
        h, w = self.image_size
        self.K = _random_intrinsics(rng, h, w, hfov_deg)
        indoor = self.kind == "indoor"
        travel = (2.5 if indoor else 20.0) if travel is None else float(travel)
        self.scene_, _, _ = (_build_room if indoor else _build_street)(rng, travel)
        self.noise_seed = int(rng.integers(1 << 30))
        self.pan = math.radians((15.0 if indoor else 5.0) if pan_deg is None else pan_deg)
        self.max_range = float(max_range if max_range is not None else (20.0 if indoor else 80.0))
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth if max_depth is not None else self.max_range)
        self.name = f"synthetic_{self.kind}_sequence_{self.index}"

    @property
    def travel(self) -> float:
        """Metres the camera moves from the first frame to the last."""
        return self.scene_.path["travel"]

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"SyntheticSequence({self.kind!r}, index={self.index}, num_frames={self.num_frames}, "
            f"seed={self.seed}, image_size={self.image_size}, travel={self.travel:.2f} m)"
        )

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) camera-to-world pose of frame i."""
        path = self.scene_.path
        s = i / (self.num_frames - 1) if self.num_frames > 1 else 0.0
        pos = path["start"] + path["travel"] * s * path["direction"]
        pos = pos + np.array([0.0, 0.02 * math.sin(4 * math.pi * s), 0.0])
        R = _camera_rotation(
            path["yaw"] + self.pan * math.sin(2 * math.pi * s), path["pitch"], path["roll"]
        )
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, pos
        return T

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if not 0 <= i < self.num_frames:
            raise IndexError(f"{self!r} has no frame {i}")
        T = self.pose(i)
        rgb, depth = _render(
            self.scene_, self.K, T[:3, :3], T[:3, 3], self.image_size, self.max_range,
            self.noise_seed,
        )  # fmt: skip
        rng = np.random.default_rng(
            [_SEQ_STREAM, self.seed, _SPLITS[self.split], self.index, self._code, i]
        )
        rgb = rgb + rng.normal(0.0, 1.5 / 255.0, rgb.shape)
        depth = depth.astype(np.float32)
        return dict(
            rgb=np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8),
            depth=depth,
            K=self.K.astype(np.float32),
            eval_mask=(depth > 0) & (depth < self.max_depth),
            dataset=self.name,
            scene=self.kind,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
            frame=i,
            pose=T,
            path=f"synthetic://{self.name}/{self.split}/{i}",
        )


def _check_oblique(oblique_deg) -> tuple[float, float] | None:
    """Validate `oblique_deg`: None, or (lo, hi) degrees with 0 <= lo <= hi < 90."""
    if oblique_deg is None:
        return None
    try:
        lo, hi = (float(x) for x in oblique_deg)
    except (TypeError, ValueError):
        lo = hi = math.nan  # not a pair of numbers: refused below
    if not 0.0 <= lo <= hi < 90.0:
        raise ValueError(f"oblique_deg must be (lo, hi) with 0 <= lo <= hi < 90, got {oblique_deg}")
    return lo, hi


def _check_spheres(spheres) -> int:
    """Validate `spheres`: a whole number of balls per scene, 0 <= n <= 32."""
    if isinstance(spheres, bool) or not isinstance(spheres, (int, np.integer)):
        raise ValueError(f"spheres must be a whole number of balls per scene, got {spheres!r}")
    if not 0 <= spheres <= 32:
        raise ValueError(f"spheres must be between 0 and 32, got {spheres}")
    return int(spheres)


def _check_cache(cache) -> bool:
    """Validate `cache`: True or False."""
    if not isinstance(cache, (bool, np.bool_)):
        raise ValueError(f"cache must be True or False, got {cache!r}")
    return bool(cache)


def _check_sphere_radius(radius) -> tuple[float, float] | None:
    """Validate `sphere_radius`: None, r metres, or (lo, hi) with 0.05 <= lo <= hi <= 2."""
    if radius is None:
        return None
    if isinstance(radius, bool):
        lo = hi = math.nan
    elif isinstance(radius, (int, float, np.integer, np.floating)):
        lo = hi = float(radius)
    else:
        try:
            lo, hi = (float(x) for x in radius)
        except (TypeError, ValueError):
            lo = hi = math.nan  # neither a number nor a pair: refused below
    if not 0.05 <= lo <= hi <= 2.0:
        raise ValueError(
            f"sphere_radius must be None, r metres or (lo, hi) with 0.05 <= lo <= hi <= 2, "
            f"got {radius!r}"
        )
    return lo, hi


# Default ball radii in metres, (lo, hi) by scene kind.
_SPHERE_RADIUS = {"indoor": (0.12, 0.4), "outdoor": (0.3, 0.8)}


def _add_spheres(
    sc: _Scene,
    rng,
    K,
    R,
    origin,
    shape: tuple[int, int],
    n: int,
    radius: tuple[float, float] | None = None,
) -> None:
    """Up to `n` balls resting on the floor or road, placed under pixels drawn across the view.

    `radius`: (lo, hi) metres each ball's radius is drawn in (default: by scene kind); lo ==
    hi gives balls of one size from the same random stream.

    A ball's image is an ellipse whose elongation is 1 / cos of its angle off the optical
    axis, so balls towards the image edges show the field of view directly.
    """
    h, w = shape
    indoor = sc.room is not None
    lo, hi = radius or _SPHERE_RADIUS["indoor" if indoor else "outdoor"]
    for _ in range(10 * n):
        if len(sc.spheres) >= n:
            break
        r = rng.uniform(lo, hi)  # drawn even for lo == hi: the stream stays as by default
        u, v = rng.uniform(0.0, w), rng.uniform(0.45 * h, h)
        ray = _rotate(np.array([[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]]), R)[0]
        if ray[1] > -1e-3 or origin[1] <= r + 0.05:
            continue
        t = (r - origin[1]) / ray[1]
        c = origin + ray * t  # the ray meets the ball centres' plane
        depth = (c - origin) @ R[:, 2]  # R[:, 2]: the optical axis in the world
        if not (1.5 if indoor else 4.0) + r <= depth <= (10.0 if indoor else 40.0):
            continue
        if indoor and not (r <= c[0] <= sc.room[0] - r and r <= c[2] <= sc.room[2] - r):
            continue
        if any(np.linalg.norm(c - c2) < r + r2 for c2, r2, _ in sc.spheres):
            continue
        if _ray_blocked(sc, origin, ray, t - r / np.linalg.norm(ray)):
            continue  # inside or behind furniture, a car or a kerb: it would not be seen
        hue = rng.uniform()
        mat = sc.material(
            _PLAIN, _hsv(hue, rng.uniform(0.5, 0.9), rng.uniform(0.6, 0.95)), period=0.1
        )
        sc.spheres.append((c, float(r), mat))


def _ray_blocked(sc: _Scene, origin: np.ndarray, ray: np.ndarray, t_max: float) -> bool:
    """Whether one ray meets any box before the ray parameter `t_max`."""
    if not sc.bmin:
        return False
    inv = 1.0 / np.where(np.abs(ray) < 1e-12, 1e-12, ray)
    ta = (np.asarray(sc.bmin) - origin) * inv
    tb = (np.asarray(sc.bmax) - origin) * inv
    near = np.minimum(ta, tb).max(1)
    far = np.maximum(ta, tb).min(1)
    return bool(((near <= far) & (far > 0) & (near < t_max)).any())


def _hit_spheres(sc: _Scene, origin, d, t_best, mat, normal) -> np.ndarray:
    """Ray-sphere tests; nearer hits overwrite `t_best`, `mat` and `normal` in place.

    Returns the mask of rays that hit a ball.
    """
    hit_any = np.zeros(d.shape[0], bool)
    a = np.einsum("ij,ij->i", d, d)
    for c, r, m in sc.spheres:
        oc = origin - c
        b = d @ oc
        disc = b * b - a * (oc @ oc - r * r)
        ok = disc > 0
        t = np.where(ok, (-b - np.sqrt(np.where(ok, disc, 0.0))) / a, np.inf)
        hit = ok & (t > 1e-6) & (t < t_best)
        if not hit.any():
            continue
        t_best[hit] = t[hit]
        mat[hit] = m
        normal[hit] = (origin + t[hit, None] * d[hit] - c) / r
        hit_any |= hit
    return hit_any


def _oblique_yaw(u: float, axis: float, oblique_deg: tuple[float, float]) -> float:
    """Yaw `axis` +- a magnitude in `oblique_deg`, from one uniform draw u in [-1, 1]."""
    lo, hi = oblique_deg
    return axis + math.copysign(math.radians(lo + abs(u) * (hi - lo)), u)


def _random_intrinsics(rng: np.random.Generator, h: int, w: int, hfov_deg) -> np.ndarray:
    hfov = math.radians(rng.uniform(*hfov_deg))
    f = w / 2.0 / math.tan(hfov / 2.0)
    cx = w * (0.5 + rng.uniform(-0.05, 0.05))
    cy = h * (0.5 + rng.uniform(-0.05, 0.05))
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], np.float64)


def _room_reach(p: np.ndarray, d: np.ndarray, room: np.ndarray, margin: float) -> float:
    """How far `p` can move along the horizontal unit `d` and stay `margin` inside the room."""
    reach = math.inf
    for k in (0, 2):
        if abs(d[k]) > 1e-9:
            wall = room[k] - margin if d[k] > 0 else margin
            reach = min(reach, (wall - p[k]) / d[k])
    return max(reach, 0.0)


def _camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation (columns: camera x right, y down, z forward), world Y up.

    Positive pitch looks down; yaw 0 looks along +Z.
    """
    cp, sp = math.cos(pitch), math.sin(pitch)
    cyw, syw = math.cos(yaw), math.sin(yaw)
    fwd = np.array([syw * cp, -sp, cyw * cp])
    right = np.array([cyw, 0.0, -syw])
    down = np.cross(right, fwd)
    cr, sr = math.cos(roll), math.sin(roll)
    right, down = cr * right + sr * down, -sr * right + cr * down
    return np.stack([right, down, fwd], axis=1)


# ----------------------------------------------------------------------------------------
# Indoor rooms.
# ----------------------------------------------------------------------------------------


def _furniture(sc: _Scene, rng, kind: str, x: float, z: float, yaw90: bool, mat: int) -> list:
    """Add one piece of furniture at floor position (x, z); returns its footprint box."""
    sizes = {
        "table": ((0.8, 1.8), (0.70, 0.78), (0.6, 1.0)),
        "desk": ((1.0, 1.6), (0.72, 0.76), (0.5, 0.8)),
        "chair": ((0.40, 0.50), (0.80, 1.00), (0.40, 0.50)),
        "bed": ((1.4, 2.0), (0.40, 0.60), (1.9, 2.1)),
        "sofa": ((1.6, 2.4), (0.75, 0.95), (0.8, 1.0)),
        "wardrobe": ((0.8, 1.6), (1.6, 2.2), (0.45, 0.65)),
        "shelf": ((0.6, 1.2), (1.2, 2.0), (0.25, 0.40)),
        "cabinet": ((0.4, 1.2), (0.45, 0.9), (0.35, 0.5)),
    }[kind]
    sx, sy, sz = (rng.uniform(*r) for r in sizes)
    if yaw90:
        sx, sz = sz, sx
    x0, z0 = x - sx / 2, z - sz / 2
    x1, z1 = x + sx / 2, z + sz / 2
    if kind in ("table", "desk"):
        top = 0.04
        sc.box((x0, sy - top, z0), (x1, sy, z1), mat)
        leg = 0.05
        for lx in (x0 + 0.03, x1 - 0.03 - leg):
            for lz in (z0 + 0.03, z1 - 0.03 - leg):
                sc.box((lx, 0.0, lz), (lx + leg, sy - top, lz + leg), mat)
    elif kind == "chair":
        seat = 0.45
        sc.box((x0, seat - 0.05, z0), (x1, seat, z1), mat)
        leg = 0.04
        for lx in (x0, x1 - leg):
            for lz in (z0, z1 - leg):
                sc.box((lx, 0.0, lz), (lx + leg, seat - 0.05, lz + leg), mat)
        if yaw90:
            sc.box((x1 - 0.05, seat, z0), (x1, sy, z1), mat)
        else:
            sc.box((x0, seat, z1 - 0.05), (x1, sy, z1), mat)
    elif kind == "bed":
        sc.box((x0, 0.0, z0), (x1, sy, z1), mat)
        head = (x0, 0.0, z0), (x1, sy + 0.5, z0 + 0.08)
        if yaw90:
            head = (x0, 0.0, z0), (x0 + 0.08, sy + 0.5, z1)
        sc.box(*head, mat)
    elif kind == "sofa":
        seat = 0.42
        sc.box((x0, 0.0, z0), (x1, seat, z1), mat)
        if yaw90:
            sc.box((x0, seat, z0), (x0 + 0.2, sy, z1), mat)
            sc.box((x0, seat, z0), (x1, seat + 0.2, z0 + 0.18), mat)
            sc.box((x0, seat, z1 - 0.18), (x1, seat + 0.2, z1), mat)
        else:
            sc.box((x0, seat, z1 - 0.2), (x1, sy, z1), mat)
            sc.box((x0, seat, z0), (x0 + 0.18, seat + 0.2, z1), mat)
            sc.box((x1 - 0.18, seat, z0), (x1, seat + 0.2, z1), mat)
    else:
        sc.box((x0, 0.0, z0), (x1, sy, z1), mat)
    return [x0, z0, x1, z1]


def _build_room(
    rng: np.random.Generator, travel: float = 0.0, oblique_deg: tuple[float, float] | None = None
) -> tuple[_Scene, np.ndarray, np.ndarray]:
    """A furnished room, its camera-to-world rotation and camera position.

    `travel` > 0 plans a walk forward (sequences) that the furniture keeps clear of;
    `oblique_deg` turns the camera that far off the walls (see `_room_camera`). The steps
    draw from `rng` in this order, which fixes every rendered sample.
    """
    sc = _Scene()
    room = np.array([rng.uniform(3.0, 8.0), rng.uniform(2.4, 3.2), rng.uniform(3.0, 10.0)])
    sc.room = room
    sc.room_mats = _room_materials(sc, rng)
    R, cam, end = _room_camera(sc, rng, room, travel, oblique_deg)
    _furnish_room(sc, rng, room, cam, end)
    sc.light = np.array([rng.uniform(-0.5, 0.5), 1.0, rng.uniform(-0.5, 0.5)])
    sc.ambient = rng.uniform(0.45, 0.6)
    return sc, R, cam


def _room_materials(sc: _Scene, rng: np.random.Generator) -> tuple[int, ...]:
    """Floor, ceiling and four wall materials (the order of `_Scene.room_mats`)."""
    hue = rng.uniform()
    floor = _floor_material(sc, rng)
    ceiling = sc.material(_PLAIN, _hsv(hue, 0.03, rng.uniform(0.85, 0.97)), period=1.0)
    walls = [_wall_material(sc, rng, hue) for _ in range(4)]
    return (floor, ceiling, *walls)


def _floor_material(sc: _Scene, rng: np.random.Generator) -> int:
    """Tiles, planks or a plain (carpet-like) floor."""
    floor_kind = int(rng.integers(3))
    if floor_kind == 0:
        return sc.material(
            _TILES,
            _hsv(rng.uniform(0.05, 0.15), rng.uniform(0.0, 0.25), rng.uniform(0.55, 0.9)),
            _hsv(0.1, 0.05, rng.uniform(0.3, 0.5)),
            period=rng.uniform(0.3, 0.6),
        )
    if floor_kind == 1:
        return sc.material(
            _PLANKS,
            _hsv(rng.uniform(0.05, 0.11), rng.uniform(0.4, 0.7), rng.uniform(0.35, 0.7)),
            period=rng.uniform(0.1, 0.2),
            length=rng.uniform(1.0, 2.0),
        )
    return sc.material(
        _PLAIN,
        _hsv(rng.uniform(), rng.uniform(0.1, 0.5), rng.uniform(0.3, 0.7)),
        period=rng.uniform(0.05, 0.2),
    )


def _wall_material(sc: _Scene, rng: np.random.Generator, hue: float) -> int:
    """A plain or striped wall near the room's `hue`, with windows, a door and a picture."""
    c1 = _hsv(hue + rng.uniform(-0.05, 0.05), rng.uniform(0.03, 0.3), rng.uniform(0.65, 0.95))
    openings = []
    for _ in range(int(rng.integers(0, 3))):
        ww, wh = rng.uniform(0.8, 1.6), rng.uniform(0.9, 1.4)
        openings.append(("window", rng.uniform(0.0, 1.0), 0.9, ww, wh))
    if rng.uniform() < 0.5:
        openings.append(("door", rng.uniform(0.0, 1.0), 0.0, 0.9, 2.1))
    if rng.uniform() < 0.5:
        openings.append(("picture", rng.uniform(0.0, 1.0), 1.3, 0.6, 0.5))
    stripes = rng.uniform() < 0.35
    return sc.material(
        _WALL,
        c1,
        np.asarray(c1) * rng.uniform(0.75, 0.9),
        period=rng.uniform(0.08, 0.3) if stripes else 0.0,
        openings=openings,
        door_colour=_hsv(rng.uniform(0.05, 0.1), 0.5, rng.uniform(0.3, 0.6)),
        picture_colour=_hsv(rng.uniform(), 0.6, 0.6),
    )


def _room_camera(
    sc: _Scene,
    rng: np.random.Generator,
    room: np.ndarray,
    travel: float,
    oblique_deg: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rotation, start, end of the walk) of the room's camera; records `sc.path`.

    Placed before the furniture, so that the furniture can keep clear of it: standing within
    1.5 m of a wall (or, sometimes, anywhere), looking across the room rather than at a wall
    close by. By default the yaw is the direction to the room's centre +-35 degrees; with
    `oblique_deg` = (lo, hi) it is the wall axis nearest that direction turned by lo..hi
    degrees towards the centre, so that both horizontal wall directions converge in view (two-point
    perspective, whose vanishing points lie f * tan(yaw) apart: a field-of-view cue).
    """
    if rng.uniform() < 0.75:
        side = int(rng.integers(4))
        near = rng.uniform(0.4, 1.5)
        along = rng.uniform(0.4, (room[0] if side < 2 else room[2]) - 0.4)
        x, z = [
            (along, near),
            (along, room[2] - near),
            (near, along),
            (room[0] - near, along),
        ][side]
        x, z = min(max(x, 0.4), room[0] - 0.4), min(max(z, 0.4), room[2] - 0.4)
    else:
        x, z = rng.uniform(0.4, room[0] - 0.4), rng.uniform(0.4, room[2] - 0.4)
    cam = np.array([x, rng.uniform(1.0, 1.8), z])
    centre = np.array([room[0] / 2, room[2] / 2])
    to_centre = centre - cam[[0, 2]]
    yaw = math.atan2(to_centre[0], to_centre[1])
    if oblique_deg is None:
        yaw += math.radians(rng.uniform(-35, 35))
    else:
        # Turned towards the side with more room (the centre's side of the axis), so that
        # the view crosses the room to a far corner rather than into the wall beside it.
        axis = round(yaw / (math.pi / 2)) * math.pi / 2
        u = abs(rng.uniform(-1.0, 1.0))
        yaw = _oblique_yaw(u if yaw >= axis else -u, axis, oblique_deg)
    pitch, roll = math.radians(rng.uniform(-5.0, 25.0)), math.radians(rng.uniform(-3, 3))
    R = _camera_rotation(yaw, pitch, roll)
    # A camera path (sequences): walk forward, stopping 0.4 m short of the walls.
    # travel = 0 leaves the single-image scenes unchanged.
    ahead = np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    if travel > 0:
        travel = min(travel, _room_reach(cam, ahead, room, 0.4))
    end = cam + travel * ahead
    sc.path = dict(start=cam, direction=ahead, travel=float(travel), yaw=yaw, pitch=pitch)
    sc.path["roll"] = roll
    return R, cam, end


_FURNITURE_KINDS = [
    "table",
    "desk",
    "chair",
    "chair",
    "bed",
    "sofa",
    "wardrobe",
    "shelf",
    "cabinet",
]


def _furnish_room(
    sc: _Scene, rng: np.random.Generator, room: np.ndarray, cam: np.ndarray, end: np.ndarray
) -> None:
    """3-9 pieces of furniture, none overlapping another or the camera's walk cam -> end.

    Each piece gets up to 10 tries at a spot; a piece that finds none is left out.
    """
    lo, hi = np.minimum(cam, end)[[0, 2]] - 0.45, np.maximum(cam, end)[[0, 2]] + 0.45
    placed = [[lo[0], lo[1], hi[0], hi[1]]]
    for _ in range(int(rng.integers(3, 10))):
        kind = _FURNITURE_KINDS[int(rng.integers(len(_FURNITURE_KINDS)))]
        mat = _furniture_material(sc, rng)
        for _ in range(10):
            x, z, yaw90 = _furniture_spot(rng, kind, room)
            n_before = len(sc.bmin)
            fp = _furniture(sc, rng, kind, x, z, yaw90, mat)
            clear = all(
                fp[2] <= q[0] or q[2] <= fp[0] or fp[3] <= q[1] or q[3] <= fp[1] for q in placed
            )
            inside = fp[0] >= 0 and fp[1] >= 0 and fp[2] <= room[0] and fp[3] <= room[2]
            if clear and inside:
                placed.append(fp)
                break
            del sc.bmin[n_before:], sc.bmax[n_before:], sc.bmat[n_before:]


def _furniture_material(sc: _Scene, rng: np.random.Generator) -> int:
    """Mostly wood-coloured, sometimes any colour."""
    return sc.material(
        _PLAIN,
        _hsv(rng.uniform(0.03, 0.12), rng.uniform(0.3, 0.7), rng.uniform(0.25, 0.75))
        if rng.uniform() < 0.6
        else _hsv(rng.uniform(), rng.uniform(0.2, 0.7), rng.uniform(0.3, 0.9)),
        period=rng.uniform(0.1, 0.4),
    )


def _furniture_spot(
    rng: np.random.Generator, kind: str, room: np.ndarray
) -> tuple[float, float, bool]:
    """(x, z, turned by 90 degrees) of one try: large pieces against a wall, the rest free."""
    yaw90 = bool(rng.integers(2))
    if kind in ("wardrobe", "shelf", "bed", "sofa", "cabinet", "desk"):
        side = int(rng.integers(4))
        along = rng.uniform(0.8, (room[0] if side < 2 else room[2]) - 0.8)
        off = 0.45 if kind != "bed" else 1.05
        yaw90 = side >= 2 if kind != "bed" else side < 2
        x, z = [
            (along, off),
            (along, room[2] - off),
            (off, along),
            (room[0] - off, along),
        ][side]
    else:
        x, z = rng.uniform(0.6, room[0] - 0.6), rng.uniform(0.6, room[2] - 0.6)
    return x, z, yaw90


# ----------------------------------------------------------------------------------------
# Outdoor streets.
# ----------------------------------------------------------------------------------------


def _vehicle(sc: _Scene, rng, x: float, z: float) -> float:
    """Add a car, van or truck centred at (x, z) along the street; returns its length."""
    kind = rng.choice(3, p=[0.75, 0.18, 0.07])
    length, width, height = [
        (rng.uniform(3.8, 5.0), rng.uniform(1.6, 1.9), rng.uniform(1.4, 1.7)),
        (rng.uniform(4.8, 6.0), rng.uniform(1.9, 2.1), rng.uniform(1.9, 2.5)),
        (rng.uniform(7.0, 12.0), rng.uniform(2.4, 2.55), rng.uniform(3.0, 3.8)),
    ][kind]
    colour = (
        _hsv(rng.uniform(), rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.8))
        if rng.uniform() < 0.4
        else _hsv(0.6, 0.05, rng.choice([0.1, 0.5, 0.75, 0.92]))
    )
    body = sc.material(_CAR, colour, (0.08, 0.09, 0.1), height=height, kind=int(kind))
    tyre = sc.tyre
    x0, x1 = x - width / 2, x + width / 2
    z0, z1 = z - length / 2, z + length / 2
    clearance = 0.25
    if kind == 0:
        belt = clearance + 0.55 * (height - clearance)
        sc.box((x0, clearance, z0), (x1, belt, z1), body)
        sc.box((x0 + 0.1, belt, z0 + 0.25 * length), (x1 - 0.1, height, z1 - 0.2 * length), body)
    elif kind == 1:
        sc.box((x0, clearance, z0), (x1, height, z1), body)
    else:
        cab = 2.2
        sc.box((x0, clearance, z1 - cab), (x1, 0.8 * height, z1), body)
        cargo = sc.material(_PLAIN, _hsv(rng.uniform(), 0.1, rng.uniform(0.6, 0.95)), period=1.0)
        sc.box((x0, clearance + 0.3, z0), (x1, height, z1 - cab - 0.2), cargo)
    for wz in (z0 + 0.7, z1 - 0.7 - 0.6):
        sc.box((x0 + 0.02, 0.0, wz), (x1 - 0.02, 0.6, wz + 0.6), tyre)
    return length


def _build_street(
    rng: np.random.Generator, travel: float = 0.0, oblique_deg: tuple[float, float] | None = None
) -> tuple[_Scene, np.ndarray, np.ndarray]:
    """A street with buildings, street furniture and traffic, its camera rotation and position.

    `travel` > 0 keeps the camera's lane clear of vehicles for a drive (sequences). The yaw
    is +-20 degrees off the street, or with `oblique_deg` = (lo, hi) lo..hi degrees either way
    (the facades then converge to a second vanishing point). The steps draw from `rng` in
    this order, which fixes every rendered sample.
    """
    sc = _Scene()
    lanes = int(rng.integers(2, 5))
    lane_w = rng.uniform(3.0, 3.6)
    half = lanes * lane_w / 2
    walk = rng.uniform(2.0, 4.0)
    sc.ground_mat = _road_material(sc, rng, half, lane_w, lanes, walk)
    _add_kerbs(sc, half)
    _add_building_rows(sc, rng, half, walk)
    _add_street_furniture(sc, rng, half)
    cam_x, cam_h = _street_camera_position(rng, half, walk)
    cam = np.array([cam_x, cam_h, 0.0])
    sc.tyre = sc.material(_PLAIN, (0.05, 0.05, 0.05), period=0.2)
    _add_traffic(sc, rng, half, lane_w, lanes, cam_x, travel)
    _street_light_and_sky(sc, rng)
    if oblique_deg is None:
        yaw = math.radians(rng.uniform(-20.0, 20.0))
    else:
        yaw = _oblique_yaw(rng.uniform(-1.0, 1.0), 0.0, oblique_deg)
    pitch, roll = math.radians(rng.uniform(-5.0, 10.0)), math.radians(rng.uniform(-2, 2))
    R = _camera_rotation(yaw, pitch, roll)
    # Sequences drive along the street (+Z); the camera's lane is kept clear of vehicles.
    ahead = np.array([0.0, 0.0, 1.0])
    sc.path = dict(start=cam, direction=ahead, travel=float(travel), yaw=yaw, pitch=pitch)
    sc.path["roll"] = roll
    return sc, R, cam


def _road_material(
    sc: _Scene, rng: np.random.Generator, half: float, lane_w: float, lanes: int, walk: float
) -> int:
    """The ground: asphalt with lane markings between sidewalks of width `walk`."""
    return sc.material(
        _ASPHALT,
        _hsv(0.6, 0.05, rng.uniform(0.18, 0.32)),
        (0.9, 0.9, 0.85),
        period=3.0,
        half=half,
        lane_w=lane_w,
        lanes=lanes,
        walk=walk,
        walk_colour=_hsv(0.1, rng.uniform(0.0, 0.15), rng.uniform(0.45, 0.7)),
        tile=rng.uniform(0.4, 0.6),
    )


def _add_kerbs(sc: _Scene, half: float) -> None:
    """A 15 cm kerb along each side of the road."""
    kerb = sc.material(_PLAIN, _hsv(0.1, 0.05, 0.6), period=0.5)
    for sgn in (-1, 1):
        xk = sgn * half
        sc.box(
            (min(xk, xk + sgn * 0.15), 0.0, -30.0), (max(xk, xk + sgn * 0.15), 0.15, 300.0), kerb
        )


def _add_building_rows(sc: _Scene, rng: np.random.Generator, half: float, walk: float) -> None:
    """A row of facades behind each sidewalk, with the odd gap for an alley or side street."""
    for sgn in (-1, 1):
        z = -30.0
        while z < 300.0:
            length = rng.uniform(8.0, 30.0)
            if rng.uniform() < 0.1:
                z += rng.uniform(6.0, 15.0)  # alley or side street
                continue
            height = rng.uniform(6.0, 35.0)
            setback = rng.uniform(0.0, 2.0)
            face = sgn * (half + walk + setback)
            back = face + sgn * 15.0
            hue = rng.choice([0.03, 0.07, 0.1, 0.12, 0.6]) + rng.uniform(-0.02, 0.02)
            mat = sc.material(
                _FACADE,
                _hsv(hue, rng.uniform(0.05, 0.45), rng.uniform(0.45, 0.9)),
                _hsv(0.6, rng.uniform(0.1, 0.3), rng.uniform(0.12, 0.3)),
                period=rng.uniform(2.5, 4.0),
                storey=rng.uniform(3.0, 3.5),
                win_w=rng.uniform(0.9, 1.6),
                win_h=rng.uniform(1.2, 1.8),
            )
            sc.box((min(face, back), 0.0, z), (max(face, back), height, z + length), mat)
            z += length


def _add_street_furniture(sc: _Scene, rng: np.random.Generator, half: float) -> None:
    """Lamp posts and trees along the sidewalks, the first 120 m."""
    pole = sc.material(_PLAIN, _hsv(0.6, 0.1, rng.uniform(0.2, 0.5)), period=1.0)
    spacing = rng.uniform(15.0, 30.0)
    for sgn in (-1, 1):
        x = sgn * (half + 0.6)
        z = rng.uniform(0.0, spacing)
        while z < 120.0:
            if rng.uniform() < 0.5:
                sc.box((x - 0.08, 0.0, z - 0.08), (x + 0.08, rng.uniform(5.0, 8.0), z + 0.08), pole)
            else:
                trunk = sc.material(_PLAIN, _hsv(0.08, 0.5, 0.25), period=0.3)
                leaves = sc.material(
                    _FOLIAGE,
                    _hsv(rng.uniform(0.22, 0.33), rng.uniform(0.4, 0.7), rng.uniform(0.25, 0.5)),
                    period=0.4,
                )
                th, cr = rng.uniform(2.0, 3.5), rng.uniform(1.0, 2.0)
                sc.box((x - 0.12, 0.0, z - 0.12), (x + 0.12, th, z + 0.12), trunk)
                sc.box((x - cr, th, z - cr), (x + cr, th + rng.uniform(2.0, 4.0), z + cr), leaves)
            z += spacing * rng.uniform(0.7, 1.3)


def _street_camera_position(
    rng: np.random.Generator, half: float, walk: float
) -> tuple[float, float]:
    """(x, height) of the camera: in a driving lane, or sometimes on a sidewalk."""
    if rng.uniform() < 0.85:
        cam_x = rng.uniform(-half + 1.2, half - 1.2)
        cam_h = rng.uniform(1.4, 2.4)
    else:
        cam_x = rng.choice([-1, 1]) * (half + walk * rng.uniform(0.3, 0.7))
        cam_h = rng.uniform(1.5, 1.8)
    return cam_x, cam_h


def _add_traffic(
    sc: _Scene,
    rng: np.random.Generator,
    half: float,
    lane_w: float,
    lanes: int,
    cam_x: float,
    travel: float,
) -> None:
    """Vehicles parked along the kerbs and driving in the lanes, never on the camera."""
    for lane_x in [-half + 1.1, half - 1.1] + [-half + lane_w * (i + 0.5) for i in range(lanes)]:
        z = rng.uniform(3.0, 15.0)
        parked = abs(abs(lane_x) - (half - 1.1)) < 1e-9
        while z < 120.0:
            if rng.uniform() < (0.7 if parked else 0.3) and not (
                abs(lane_x - cam_x) < 2.0 and z < 6.0 + travel
            ):
                length = _vehicle(sc, rng, lane_x + rng.uniform(-0.2, 0.2), z)
            else:
                length = 5.0
            z += length + rng.uniform(1.0, 6.0 if parked else 25.0)


def _street_light_and_sky(sc: _Scene, rng: np.random.Generator) -> None:
    """Sun direction, ambient light, fog distance and sky colours."""
    sun_elev = math.radians(rng.uniform(20.0, 65.0))
    sun_az = rng.uniform(0.0, 2 * math.pi)
    sc.light = np.array(
        [
            math.cos(sun_elev) * math.sin(sun_az),
            math.sin(sun_elev),
            math.cos(sun_elev) * math.cos(sun_az),
        ]
    )
    sc.ambient = rng.uniform(0.4, 0.55)
    sc.fog = rng.uniform(150.0, 500.0)
    sc.sky = dict(
        horizon=np.array(_hsv(0.58, rng.uniform(0.05, 0.2), rng.uniform(0.8, 0.95))),
        zenith=np.array(_hsv(0.6, rng.uniform(0.3, 0.6), rng.uniform(0.6, 0.9))),
        clouds=rng.uniform(0.0, 0.6),
    )


# ----------------------------------------------------------------------------------------
# Ray casting and shading.
# ----------------------------------------------------------------------------------------


def _rotate(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """`v @ M.T` for (..., 3) vectors, written out: BLAS threads cost more than they save."""
    return v[..., 0:1] * M[:, 0] + v[..., 1:2] * M[:, 1] + v[..., 2:3] * M[:, 2]


def _render(
    sc: _Scene,
    K: np.ndarray,
    R: np.ndarray,
    origin: np.ndarray,
    shape: tuple[int, int],
    max_range: float,
    noise_seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """RGB (h, w, 3) float in [0, 1] and z-buffer depth (h, w) of the scene (0 = invalid)."""
    h, w = shape
    d = _world_rays(K, R, shape)
    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t_best, mat, axis = _hit_room_and_ground(sc, origin, d, inv)
    box_id = _hit_boxes(sc, K, R, origin, shape, inv, t_best, mat, axis)
    normal = np.zeros((d.shape[0], 3))
    normal[np.arange(d.shape[0]), axis] = -np.sign(d[np.arange(d.shape[0]), axis])
    if sc.spheres:
        ball = _hit_spheres(sc, origin, d, t_best, mat, normal)
        box_id[ball] = -1
        axis[ball] = np.argmax(np.abs(normal[ball]), axis=1)  # texture coordinates' axis
    finite = np.isfinite(t_best) & (mat >= 0)
    t = np.where(finite, t_best, 0.0)
    p = origin + t[:, None] * d
    dist = t * np.linalg.norm(d, axis=1)
    rgb = _albedo(sc, K, d, p, dist, normal, mat, axis, box_id, finite, noise_seed)
    rgb = rgb * _lighting(sc, normal, p)[:, None]
    if sc.sky is not None:
        rgb = _fog_and_sky(sc, rgb, d, dist, finite, noise_seed)
    depth = np.where(finite & (t <= max_range), t, 0.0)
    return np.clip(rgb, 0.0, 1.0).reshape(h, w, 3), depth.reshape(h, w)


def _world_rays(K: np.ndarray, R: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h * w, 3) world ray directions with unit camera z: a hit's ray parameter is its depth."""
    h, w = shape
    slope_x, slope_y = pixels.ray_slopes(K, shape)
    dcam = np.empty((h, w, 3))
    dcam[..., 0] = slope_x[None, :]
    dcam[..., 1] = slope_y[:, None]
    dcam[..., 2] = 1.0
    return _rotate(dcam.reshape(-1, 3), R)


def _hit_room_and_ground(
    sc: _Scene, origin: np.ndarray, d: np.ndarray, inv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ray parameter, material, normal axis) of each ray's hit on the room or ground plane."""
    n = d.shape[0]
    t_best = np.full(n, np.inf)
    mat = np.full(n, -1, np.int64)
    axis = np.zeros(n, np.int64)
    if sc.room is not None:
        t1 = (0.0 - origin) * inv
        t2 = (sc.room - origin) * inv
        tmax = np.maximum(t1, t2)
        axis = np.argmin(tmax, axis=1)
        t_best = tmax[np.arange(n), axis]
        positive = d[np.arange(n), axis] > 0
        # Room materials: floor, ceiling, then walls -x, +x, -z, +z.
        face = np.where(
            axis == 1,
            np.where(positive, 1, 0),
            np.where(axis == 0, np.where(positive, 3, 2), np.where(positive, 5, 4)),
        )
        mat = np.asarray(sc.room_mats)[face]
    if sc.ground_mat is not None:
        down = d[:, 1] < -1e-9
        tg = np.where(down, -origin[1] / np.where(down, d[:, 1], -1.0), np.inf)
        hit = tg < t_best
        t_best = np.where(hit, tg, t_best)
        mat = np.where(hit, sc.ground_mat, mat)
        axis = np.where(hit, 1, axis)
    return t_best, mat, axis


def _hit_boxes(
    sc: _Scene,
    K: np.ndarray,
    R: np.ndarray,
    origin: np.ndarray,
    shape: tuple[int, int],
    inv: np.ndarray,
    t_best: np.ndarray,
    mat: np.ndarray,
    axis: np.ndarray,
) -> np.ndarray:
    """Slab-test every box; nearer hits overwrite `t_best`, `mat`, `axis` in place.

    Returns each ray's box index (-1: none). Per box, only the pixels inside the screen
    rectangle of its projected corners are tested: small boxes (legs, cars far away) then
    cost almost nothing.
    """
    h, w = shape
    n = inv.shape[0]
    box_id = np.full(n, -1, np.int64)
    grid = np.arange(n).reshape(h, w)
    rects = _screen_rects(sc, K, R, origin, shape) if sc.bmin else np.zeros((0, 4), np.int64)
    inv_x, inv_y, inv_z = (np.ascontiguousarray(inv[:, k]) for k in range(3))
    for b, (lo, hi, m) in enumerate(zip(sc.bmin, sc.bmax, sc.bmat)):
        i0, i1, j0, j1 = rects[b]
        if i0 >= i1 or j0 >= j1:
            continue
        idx = grid[i0:i1, j0:j1].reshape(-1)
        near, far, hit_axis = None, None, None
        for k, inv_k in enumerate((inv_x, inv_y, inv_z)):
            ik = inv_k[idx]
            ta = (lo[k] - origin[k]) * ik
            tb = (hi[k] - origin[k]) * ik
            lo_k, hi_k = np.minimum(ta, tb), np.maximum(ta, tb)
            if near is None:
                near, far, hit_axis = lo_k, hi_k, np.zeros(idx.size, np.int64)
            else:
                hit_axis = np.where(lo_k > near, k, hit_axis)
                near, far = np.maximum(near, lo_k), np.minimum(far, hi_k)
        hit = (near <= far) & (near > 1e-6) & (near < t_best[idx])
        if not hit.any():
            continue
        idx = idx[hit]
        t_best[idx] = near[hit]
        mat[idx] = m
        axis[idx] = hit_axis[hit]
        box_id[idx] = b
    return box_id


def _albedo(
    sc: _Scene,
    K: np.ndarray,
    d: np.ndarray,
    p: np.ndarray,
    dist: np.ndarray,
    normal: np.ndarray,
    mat: np.ndarray,
    axis: np.ndarray,
    box_id: np.ndarray,
    finite: np.ndarray,
    noise_seed: int,
) -> np.ndarray:
    """(n, 3) surface colour of every ray's hit (0 where none), textures low-passed by the
    pixel footprint on the surface."""
    n = d.shape[0]
    cos_i = np.abs(np.einsum("ij,ij->i", normal, d)) / np.linalg.norm(d, axis=1)
    footprint = dist / K[0, 0] / np.maximum(cos_i, 0.25) + 1e-4
    # Texture coordinates, relative to the box for boxes: s along the face, t up on vertical
    # faces and across on horizontal ones.
    bmin = np.asarray(sc.bmin) if sc.bmin else np.zeros((1, 3))
    local = np.where((box_id >= 0)[:, None], p - bmin[np.maximum(box_id, 0)], p)
    s_co = np.where(axis == 0, local[:, 2], local[:, 0])
    t_co = np.where(axis == 1, local[:, 2], local[:, 1])
    # One noise field for the whole image; the material id shifts it so materials differ.
    grain = _fbm(s_co + 17.3 * mat, t_co, 0.6, noise_seed, footprint)
    rgb = np.zeros((n, 3))
    for mid in np.unique(mat[finite]):
        sel = np.nonzero(finite & (mat == mid))[0]
        rgb[sel] = _shade(
            sc,
            int(mid),
            p[sel],
            local[sel],
            s_co[sel],
            t_co[sel],
            axis[sel],
            grain[sel, None],
            footprint[sel],
            noise_seed,
        )
    return rgb


def _lighting(sc: _Scene, normal: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(n,) brightness: ambient + Lambert from `sc.light`, plus a ceiling lamp indoors."""
    light = sc.light / np.linalg.norm(sc.light)
    lambert = np.clip(
        normal[:, 0] * light[0] + normal[:, 1] * light[1] + normal[:, 2] * light[2], 0.0, 1.0
    )
    # Faces that see no light still differ by orientation, as with a sky dome.
    shade = sc.ambient + (1.0 - sc.ambient) * lambert + 0.06 * normal[:, 1] + 0.03 * normal[:, 0]
    if sc.room is not None:
        # Soft fall-off from a ceiling light.
        lamp = np.array([sc.room[0] / 2, sc.room[1] - 0.1, sc.room[2] / 2])
        r2 = ((p - lamp) ** 2).sum(axis=1)
        shade = shade * (0.75 + 0.35 / (1.0 + r2 / 9.0))
    return shade


def _fog_and_sky(
    sc: _Scene,
    rgb: np.ndarray,
    d: np.ndarray,
    dist: np.ndarray,
    finite: np.ndarray,
    noise_seed: int,
) -> np.ndarray:
    """Outdoor `rgb` with distance fog, and a cloudy sky gradient where the rays hit nothing."""
    fog = 1.0 - np.exp(-dist / sc.fog)
    rgb = rgb * (1 - fog[:, None]) + sc.sky["horizon"][None] * fog[:, None]
    elev = np.clip(d[:, 1] / np.linalg.norm(d, axis=1), 0.0, 1.0)
    sky = sc.sky["horizon"][None] * (1 - elev[:, None]) + sc.sky["zenith"][None] * elev[:, None]
    az = np.arctan2(d[:, 0], d[:, 2])
    cloud = _value_noise(az * 8.0, elev * 12.0, 1.0, noise_seed + 5)
    cloud = np.clip((cloud - 0.5) * 3.0, 0.0, 1.0) * sc.sky["clouds"]
    sky = sky * (1 - cloud[:, None]) + 0.95 * cloud[:, None]
    return np.where(finite[:, None], rgb, sky)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)


def _screen_rects(sc: _Scene, K, R, origin, shape: tuple[int, int]) -> np.ndarray:
    """(M, 4) pixel rectangles (i0, i1, j0, j1) that each box can cover; empty if off screen."""
    h, w = shape
    lo, hi = np.asarray(sc.bmin), np.asarray(sc.bmax)
    corners = lo[:, None] + (hi - lo)[:, None] * _CORNERS[None]  # (M, 8, 3)
    cam = _rotate(corners - origin, R.T)  # world -> camera frame
    z = cam[..., 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = K[0, 0] * cam[..., 0] / zs + K[0, 2]
    v = K[1, 1] * cam[..., 1] / zs + K[1, 2]
    rects = np.stack(
        [
            np.floor(v.min(1)) - 1,
            np.ceil(v.max(1)) + 1,
            np.floor(u.min(1)) - 1,
            np.ceil(u.max(1)) + 1,
        ],
        axis=1,
    )
    rects = np.clip(rects, 0, [h, h, w, w]).astype(np.int64)
    # A box straddling the camera plane may cover anything; one behind it covers nothing.
    partly = front.any(1) & ~front.all(1)
    rects[partly] = (0, h, 0, w)
    rects[~front.any(1)] = (0, 0, 0, 0)
    return rects


class _Hits(NamedTuple):
    """Hit points of one material: world `p` (k, 3), `local` (p relative to the hit box), the
    face's texture coordinates (s, t), normal `axis`, the shared noise `grain` (k, 1) and the
    pixel `footprint` on the surface, all metres."""

    p: np.ndarray
    local: np.ndarray
    s: np.ndarray
    t: np.ndarray
    axis: np.ndarray
    grain: np.ndarray
    footprint: np.ndarray


def _shade(sc: _Scene, mid: int, p, local, s, t, axis, grain, footprint, seed: int) -> np.ndarray:
    """Albedo (k, 3) of material `mid` at hit points `p` (k, 3) on faces with normal `axis`.

    `local` is `p` relative to the hit box, (s, t) the face's texture coordinates, `grain`
    (k, 1) a shared noise field and `footprint` the pixel size on the surface, all metres.
    """
    m = sc.materials[mid]
    shader = _SHADERS.get(m["pattern"])
    if shader is None:  # pragma: no cover - every registered pattern has a shader
        raise ValueError(f"unknown pattern {m['pattern']}")
    hits = _Hits(p, local, s, t, axis, grain, footprint)
    return np.clip(shader(sc, m, mid, hits, seed), 0.0, 1.0)


def _shade_plain(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Base colour with two scales of noise."""
    c1, period = m["c1"][None], m["period"]
    s, t, grain, footprint = hits.s, hits.t, hits.grain, hits.footprint
    return c1 * (
        1.0 + 0.25 * grain + 0.25 * _fbm(s, t, period, seed + 31 * mid, footprint)[:, None]
    )


def _shade_tiles(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Square tiles of side `period`, each tinted a little, with grout lines."""
    c1, c2, period = m["c1"][None], m["c2"][None], m["period"]
    s, t, grain, footprint = hits.s, hits.t, hits.grain, hits.footprint
    grout = np.maximum(_stripe(s, period, 0.012, footprint), _stripe(t, period, 0.012, footprint))[
        :, None
    ]
    tint = (_hash(np.floor(s / period), np.floor(t / period), seed + mid) - 0.5)[:, None]
    tint = tint * _aa(period, footprint)[:, None]
    return (c1 * (1 + 0.15 * tint + 0.15 * grain)) * (1 - grout) + c2 * grout


def _shade_planks(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Planks `period` wide and `length` long in staggered rows, with seams and wood streaks."""
    c1, period = m["c1"][None], m["period"]
    s, t, footprint = hits.s, hits.t, hits.footprint
    row = np.floor(s / period)
    offset = _hash(row, row * 0 + 3, seed + mid) * m["length"]
    col = np.floor((t + offset) / m["length"])
    tint = (_hash(row, col, seed + mid) - 0.5)[:, None] * _aa(period, footprint)[:, None]
    seam = _stripe(s, period, 0.006, footprint)[:, None]
    streak = _fbm(s * 8.0, t * 0.5, 0.3, seed + 3 * mid, footprint)[:, None]
    return c1 * (1 + 0.35 * tint + 0.2 * streak) * (1 - 0.5 * seam)


def _shade_wall(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Plain or striped wall with a skirting board and its windows, door and picture."""
    c1, c2, period = m["c1"][None], m["c2"][None], m["period"]
    s, t, axis, grain, footprint = hits.s, hits.t, hits.axis, hits.grain, hits.footprint
    out = c1 * (1.0 + 0.08 * grain)
    if period > 0:
        band = _stripe(s, period, period / 2, footprint)[:, None]
        out = out * (1 - band) + c2 * band
    # Skirting board.
    skirt = (t < 0.1)[:, None]
    out = np.where(skirt, c1 * 0.6, out)
    along = s
    span = np.where(axis == 0, sc.room[2], sc.room[0]) if sc.room is not None else 5.0
    for kind, frac, y0, ww, hh in m["openings"]:
        x0 = frac * (span - ww)
        inside = ((along >= x0) & (along <= x0 + ww) & (t >= y0) & (t <= y0 + hh))[:, None]
        frame = (
            (along < x0 + 0.06) | (along > x0 + ww - 0.06) | (t < y0 + 0.06) | (t > y0 + hh - 0.06)
        )[:, None]
        if kind == "window":
            glass = np.array([[0.85, 0.9, 0.98]]) * (1.0 + 0.1 * grain)
            fill = np.where(frame, np.array([[0.92, 0.92, 0.9]]), glass)
        elif kind == "door":
            fill = np.where(frame, np.asarray(m["door_colour"])[None] * 0.7, m["door_colour"])
        else:
            fill = np.where(
                frame, np.array([[0.2, 0.15, 0.1]]), np.asarray(m["picture_colour"])[None]
            )
        out = np.where(inside, fill, out)
    return out


def _shade_facade(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Building front: window grid on the upper storeys, shop windows below, dark roof."""
    c1, c2, period = m["c1"][None], m["c2"][None], m["period"]
    s, t, axis, grain, footprint = hits.s, hits.t, hits.axis, hits.grain, hits.footprint
    storey, ww, wh, sp = m["storey"], m["win_w"], m["win_h"], period
    on_side = axis != 1
    in_row = np.mod(t, storey)
    win = (
        on_side
        & (t > storey * 0.6)
        & (in_row > 0.9)
        & (in_row < 0.9 + wh)
        & (np.mod(s, sp) > (sp - ww) / 2)
        & (np.mod(s, sp) < (sp + ww) / 2)
    )
    shop = on_side & (t > 0.3) & (t < storey * 0.6) & (np.mod(s, 3 * sp) < 2.2 * sp)
    glass_var = _hash(np.floor(s / sp), np.floor(t / storey), seed + mid)[:, None]
    glass = c2 * (0.7 + 0.6 * glass_var)
    vis = _aa(min(ww, wh), footprint)[:, None]
    coverage = ww * wh / (sp * storey)
    wall = c1 * (1 + 0.2 * grain)
    mixed = wall * (1 - coverage) + glass * coverage
    out = np.where((win | shop)[:, None], glass, wall) * vis + mixed * (1 - vis)
    return np.where((axis == 1)[:, None], c1 * 0.5, out)


def _shade_asphalt(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Road with dashed lane lines and solid edge lines; tiled sidewalks beside it."""
    c1, c2 = m["c1"][None], m["c2"][None]
    p, grain, footprint = hits.p, hits.grain, hits.footprint
    x = p[:, 0]
    z = p[:, 2]
    road = np.abs(x) < m["half"]
    out = c1 * (1.0 + 0.4 * _fbm(x, z, 0.5, seed + mid, footprint, octaves=4)[:, None])
    # Dashed lane lines (3 m dash, 6 m gap) and solid edge lines.
    line = np.zeros_like(x)
    for i in range(1, m["lanes"]):
        lx = -m["half"] + i * m["lane_w"]
        dash = _stripe(z, 9.0, 3.0, footprint)
        line = np.maximum(line, _stripe(x - lx + 0.06, 1e6, 0.12, footprint) * dash)
    for edge in (-m["half"] + 0.3, m["half"] - 0.42):
        line = np.maximum(line, _stripe(x - edge, 1e6, 0.12, footprint))
    out = out * (1 - line[:, None]) + c2 * line[:, None]
    tile = m["tile"]
    joints = np.maximum(_stripe(x, tile, 0.01, footprint), _stripe(z, tile, 0.01, footprint))
    walk = np.asarray(m["walk_colour"])[None] * (1 + 0.15 * grain) * (1 - 0.4 * joints[:, None])
    return np.where(road[:, None], out, walk)


def _shade_car(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Body colour with a dark window band (lower on trucks)."""
    c1, c2 = m["c1"][None], m["c2"][None]
    local, axis, grain = hits.local, hits.axis, hits.grain
    rel = local[:, 1] / m["height"]
    band = ((rel > 0.62) & (rel < 0.95) & (axis != 1))[:, None]
    if m["kind"] == 2:
        band = ((rel > 0.5) & (rel < 0.75) & (axis != 1))[:, None]
    return np.where(band, c2, c1 * (1.0 + 0.1 * grain))


def _shade_foliage(sc: _Scene, m: dict, mid: int, hits: _Hits, seed: int) -> np.ndarray:
    """Strong noise, so tree crowns read as leaves rather than boxes."""
    c1, period = m["c1"][None], m["period"]
    p, s, t, footprint = hits.p, hits.s, hits.t, hits.footprint
    leaves = _fbm(s + p[:, 1], t + p[:, 0], period, seed + mid, footprint, octaves=3)
    return c1 * (1.0 + 1.2 * leaves[:, None])


_SHADERS = {
    _PLAIN: _shade_plain,
    _TILES: _shade_tiles,
    _PLANKS: _shade_planks,
    _WALL: _shade_wall,
    _FACADE: _shade_facade,
    _ASPHALT: _shade_asphalt,
    _CAR: _shade_car,
    _FOLIAGE: _shade_foliage,
}
