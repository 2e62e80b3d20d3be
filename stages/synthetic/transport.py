"""An exact-transport test scene: pixels with known reflectance functions (paper §3, §7).

Every pixel ``p`` of an ``(H, W)`` "city image" has a transport function on the
``(h, 2h)`` lat-long grid, ``T_p = albedo_p (RGB) x t_p``, so its value under a map
``L`` is exactly ``B_p = albedo_p * sum_{r,c} t_p[r, c] L[r, c]`` (B = T L, eq. 1-2).
``t_p`` sums to at most 1 and already includes each pixel's solid angle: a white
map of radiance 1 gives ``B_p <= albedo_p``. Relit truth is exact for any new map.

Kinds (``KIND_NAMES``), laid out as rectangular "buildings" whose functions vary
smoothly from pixel to pixel:

- ``diffuse_shadow``: ``max(n . w, 0) dOmega / pi`` for a horizontal facade normal,
  times a visibility cut by a jagged skyline (hard shadow edges); pixels lower on a
  facade see a higher skyline.
- ``glossy``: a normalised Phong lobe (exponent 150, ~8 degrees) around a reflection
  direction, plus 20 % of a diffuse term.
- ``mirror``: one map pixel (a single direction); the direction moves pixel by
  pixel across the block like a reflection in a window.
- ``refraction``: a small separable Gaussian lobe on the grid (sigma 1.2 map pixels),
  displaced to a target pixel that moves with magnification, minification or
  inversion across the block.
- ``subsurface``: a broad normalised lobe (sigma 40 degrees) around a direction.

Representation (what makes it exact and fast): ``diffuse_shadow``, ``glossy`` and
``subsurface`` pixels each use one of a few hundred dense *prototypes* (a 2-D grid of
parameter values per kind; pixels index it by their position in their block), so a
frame is one matrix product ``prototypes @ L``. ``mirror`` and ``refraction`` pixels
use a fixed *grid kernel* (a delta, a Gaussian) shifted to their own target pixel
(rows clipped, columns wrapping), so a frame is one correlation of ``L`` with the
kernel followed by a gather. Rendering accumulates prototypes in float32 BLAS
(relative error ~1e-6 against float64, values being non-negative sums). The
prototypes take ``240 h 2h`` float32 (126 MB for 512 x 256 maps); a render needs
about three float32 copies of a chunk of lights besides its output.

Natural test lights: the shipped CC0 maps (``stages/data/hdri``, Poly Haven) are in
this convention as read, without mirroring (see ``tests/test_transport.py``); turn
them with :func:`stages.latlong.rotate_azimuth`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from stages import latlong
from stages.errors import InputError, check_array

KIND_NAMES = ("diffuse_shadow", "glossy", "mirror", "refraction", "subsurface")
DIFFUSE, GLOSSY, MIRROR, REFRACTION, SUBSURFACE = range(len(KIND_NAMES))

# prototype grids of the dense kinds: (axis-a size, axis-b size)
_GRID = {DIFFUSE: (24, 6), GLOSSY: (24, 3), SUBSURFACE: (12, 2)}
_GLOSSY_ELEVATIONS_DEG = (8.0, 20.0, 35.0)
_SUBSURFACE_ELEVATIONS_DEG = (20.0, 60.0)
_SHADOW_STEP_DEG = 4.0
_PHONG_EXPONENT = 150.0
_GLOSSY_DIFFUSE_SHARE = 0.2
_SUBSURFACE_SIGMA_DEG = 40.0
_REFRACTION_SIGMA_PX = 1.2
_REFRACTION_RADIUS_PX = 3
_KIND_WEIGHTS = (0.4, 0.2, 0.15, 0.1, 0.15)


@dataclass(frozen=True)
class TransportScene:
    """A scene whose light transport is known exactly.

    Attributes
    ----------
    height, width : int
        Image size in pixels.
    map_height, map_width : int
        Lat-long size of the lights (map_width = 2 map_height).
    kind : (H, W) int8, index into ``KIND_NAMES``.
    albedo : (H, W, 3) float32, RGB factor of each pixel's function.
    source : (H, W) int64, what each pixel's function is: ``s < n_prototypes``: dense
        prototype s; else ``s = n_prototypes + g * h * 2h + r * 2h + c``: grid kernel g
        (0 mirror delta, 1 refraction Gaussian) centred on map pixel (r, c).
    prototypes : (n_prototypes, h, 2h) float32 dense transport functions.
    refraction_kernel : (2k+1,) float64, separable 1-D kernel; the refraction lobe is its
        outer product with itself (sums to 1). The mirror kernel is a single pixel.
    skyline_deg : (2h,) float64, elevation (degrees) of the skyline above each map column.
    """

    height: int
    width: int
    map_height: int
    map_width: int
    kind: np.ndarray
    albedo: np.ndarray
    source: np.ndarray
    prototypes: np.ndarray
    refraction_kernel: np.ndarray
    skyline_deg: np.ndarray

    @property
    def n_prototypes(self) -> int:
        """Number of dense prototype functions."""
        return int(self.prototypes.shape[0])

    def _check_lights(self, lights) -> tuple[np.ndarray, bool]:
        arr = check_array("lights", lights, finite=True)
        single = arr.ndim == 3
        if arr.ndim not in (3, 4) or arr.shape[-1] != 3:
            raise InputError(f"lights: expected (h, 2h, 3) or (N, h, 2h, 3), got shape {arr.shape}")
        if arr.shape[-3:-1] != (self.map_height, self.map_width):
            raise InputError(
                f"lights: the scene was built for {self.map_width}x{self.map_height} maps, "
                f"got {arr.shape[-2]}x{arr.shape[-3]}")
        return (arr[None] if single else arr), single

    def render(self, lights, *, chunk: int = 32) -> np.ndarray:
        """Exact images of the scene under lat-long lights.

        Parameters
        ----------
        lights : (h, 2h, 3) or (N, h, 2h, 3) float linear radiance, finite.
        chunk : int, frames per batch (bounds the temporary memory: ~3 maps per frame).

        Returns
        -------
        (H, W, 3) or (N, H, W, 3) float32.
        """
        stack, single = self._check_lights(lights)
        n = stack.shape[0]
        h, w = self.map_height, self.map_width
        out = np.empty((n, self.height * self.width, 3), dtype=np.float32)
        flat_proto = self.prototypes.reshape(self.n_prototypes, h * w)
        source = self.source.ravel()
        albedo = self.albedo.reshape(-1, 3)
        for f0 in range(0, n, chunk):
            block = stack[f0:f0 + chunk]
            m = block.shape[0]
            # pixel-major (h, w, m, 3): one map pixel's values under every frame are contiguous
            lt = np.ascontiguousarray(np.moveaxis(block, 0, 2), dtype=np.float32)
            dense = (flat_proto @ lt.reshape(h * w, m * 3)).reshape(-1, m, 3)
            refracted = np.empty_like(lt)
            _correlate_wrap(lt.reshape(h, w, m * 3), self.refraction_kernel,
                            refracted.reshape(h, w, m * 3))
            _gather(dense, lt.reshape(h * w, m, 3), refracted.reshape(h * w, m, 3),
                    source, albedo, out, f0)
        images = out.reshape(n, self.height, self.width, 3)
        return images[0] if single else images

    def transport_of(self, row: int, col: int) -> np.ndarray:
        """The exact dense transport function of one pixel.

        Returns
        -------
        (h, 2h, 3) float64 ``T`` with ``B[row, col] = sum(T * L, axis=(0, 1))``.
        """
        if not (0 <= row < self.height and 0 <= col < self.width):
            raise InputError(f"pixel ({row}, {col}): outside the {self.height}x{self.width} image")
        return self._unit_transport(int(self.source[row, col]))[..., None] * self.albedo[row, col]

    def _unit_transport(self, src: int) -> np.ndarray:
        if src < self.n_prototypes:
            return self.prototypes[src].astype(np.float64)
        h, w = self.map_height, self.map_width
        g, q = divmod(src - self.n_prototypes, h * w)
        r, c = divmod(q, w)
        kernel = np.ones(1) if g == 0 else self.refraction_kernel
        k = len(kernel) // 2
        t = np.zeros((h, w))
        for dr in range(-k, k + 1):
            if 0 <= r + dr < h:
                for dc in range(-k, k + 1):
                    t[r + dr, (c + dc) % w] += kernel[dr + k] * kernel[dc + k]
        return t


@numba.njit(cache=True, parallel=True)
def _correlate_wrap(lt, kernel, out):
    """``out[r, c] = sum G[dr, dc] lt[r + dr, c + dc]`` for separable G = kernel x kernel;
    rows outside the map are zero, columns wrap. lt, out: (h, w, v) with v values per pixel."""
    h, w, nv = lt.shape
    k = kernel.shape[0] // 2
    for r in numba.prange(h):
        tmp = np.zeros((w, nv))
        for dr in range(-k, k + 1):
            rr = r + dr
            if 0 <= rr < h:
                g = kernel[dr + k]
                for c in range(w):
                    for j in range(nv):
                        tmp[c, j] += g * lt[rr, c, j]
        for c in range(w):
            for j in range(nv):
                out[r, c, j] = 0.0
            for dc in range(-k, k + 1):
                g = kernel[dc + k]
                cc = (c + dc) % w
                for j in range(nv):
                    out[r, c, j] += g * tmp[cc, j]


@numba.njit(cache=True, parallel=True)
def _gather(dense, mirror, refraction, source, albedo, out, f0):
    """out[f0 + f, p] = albedo[p] * (value of p's source under frame f).

    dense (n_proto, m, 3); mirror, refraction (h w, m, 3); see TransportScene.source."""
    n_pix = source.shape[0]
    n_proto = dense.shape[0]
    hw = mirror.shape[0]
    m = dense.shape[1]
    for p in numba.prange(n_pix):
        s = source[p]
        if s < n_proto:
            values = dense[s]
        elif s < n_proto + hw:
            values = mirror[s - n_proto]
        else:
            values = refraction[s - n_proto - hw]
        for f in range(m):
            for k in range(3):
                out[f0 + f, p, k] = albedo[p, k] * values[f, k]


def _skyline(width: int, rng: np.random.Generator) -> np.ndarray:
    """Jagged skyline elevation (degrees) per map column: flat-topped blocks 3-25 deg."""
    skyline = np.empty(width)
    c = 0
    while c < width:
        run = int(rng.integers(max(1, width // 40), max(2, width // 10)))
        skyline[c:c + run] = rng.uniform(3.0, 25.0)
        c += run
    return skyline


def _unit(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """World vector for a map longitude (deg) and elevation (deg), latlong's convention."""
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])


def _prototypes(map_height: int, skyline_deg: np.ndarray) -> tuple[np.ndarray, dict[int, int]]:
    """Dense prototypes of the diffuse, glossy and subsurface kinds, and each kind's first index."""
    dirs = latlong.directions(map_height)
    omega = latlong.solid_angles(map_height)[:, None]
    elevation = np.rad2deg(np.arcsin(np.clip(dirs[..., 1], -1, 1)))
    above_ground = elevation > 0
    start = {}
    offset = 0
    for k in (DIFFUSE, GLOSSY, SUBSURFACE):
        start[k] = offset
        offset += _GRID[k][0] * _GRID[k][1]
    protos = np.empty((offset,) + dirs.shape[:2], dtype=np.float32)

    def diffuse(normal):
        return np.maximum(dirs @ normal, 0.0) * omega / np.pi

    n_az, n_shadow = _GRID[DIFFUSE]
    for i in range(n_az):
        lambert = diffuse(_unit(360.0 * i / n_az, 0.0))
        for j in range(n_shadow):
            blocked = above_ground & (elevation < skyline_deg[None, :] + _SHADOW_STEP_DEG * j)
            protos[start[DIFFUSE] + i * n_shadow + j] = np.where(blocked, 0.0, lambert)
    n_az, n_el = _GRID[GLOSSY]
    for i in range(n_az):
        lambert = diffuse(_unit(360.0 * i / n_az, 0.0))
        for j in range(n_el):
            cos_a = dirs @ _unit(360.0 * i / n_az, _GLOSSY_ELEVATIONS_DEG[j])
            lobe = np.maximum(cos_a, 0.0) ** _PHONG_EXPONENT * omega
            protos[start[GLOSSY] + i * n_el + j] = ((1 - _GLOSSY_DIFFUSE_SHARE) * lobe / lobe.sum()
                                                    + _GLOSSY_DIFFUSE_SHARE * lambert)
    n_az, n_el = _GRID[SUBSURFACE]
    sigma = np.deg2rad(_SUBSURFACE_SIGMA_DEG)
    for i in range(n_az):
        for j in range(n_el):
            cos_a = np.clip(dirs @ _unit(360.0 * i / n_az, _SUBSURFACE_ELEVATIONS_DEG[j]), -1, 1)
            lobe = np.exp(-0.5 * (np.arccos(cos_a) / sigma) ** 2) * omega
            protos[start[SUBSURFACE] + i * n_el + j] = lobe / lobe.sum()
    return protos, start


def _blocks(height: int, width: int, n_blocks: int,
            rng: np.random.Generator) -> list[tuple[int, int, int, int]]:
    """Split the image into rectangles (row0, row1, col0, col1), largest first, at 30-70 %."""
    blocks = [(0, height, 0, width)]
    while len(blocks) < n_blocks:
        blocks.sort(key=lambda b: (b[1] - b[0]) * (b[3] - b[2]))
        r0, r1, c0, c1 = blocks.pop()
        if r1 - r0 < 2 and c1 - c0 < 2:
            blocks.append((r0, r1, c0, c1))
            break
        if c1 - c0 >= r1 - r0:
            cut = c0 + max(1, min(c1 - c0 - 1, int(round((c1 - c0) * rng.uniform(0.3, 0.7)))))
            blocks += [(r0, r1, c0, cut), (r0, r1, cut, c1)]
        else:
            cut = r0 + max(1, min(r1 - r0 - 1, int(round((r1 - r0) * rng.uniform(0.3, 0.7)))))
            blocks += [(r0, cut, c0, c1), (cut, r1, c0, c1)]
    return blocks


def _smooth_field(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """Low-frequency positive variation (H, W) around 1 (a few cosine waves)."""
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    field = np.ones((height, width))
    for _ in range(4):
        fx, fy = rng.uniform(0.5, 4.0, 2)
        field += 0.06 * np.cos(2 * np.pi * (fx * x + fy * y) + rng.uniform(0, 2 * np.pi))
    return field


def _prototype_sources(k: int, u: np.ndarray, v: np.ndarray, first: int,
                       rng: np.random.Generator) -> np.ndarray:
    """Prototype index of each pixel of a dense-kind block from its position (u, v) in [0, 1)."""
    n_a, n_b = _GRID[k]
    a = (rng.integers(n_a) + (u * rng.uniform(0.0, 3.0)).astype(int)) % n_a
    if k == DIFFUSE:  # lower pixels of a facade see a higher skyline
        b = np.minimum((v * n_b).astype(int), n_b - 1)
    else:
        b = np.minimum((rng.uniform(0, n_b) + v * rng.uniform(0, 1.5)).astype(int), n_b - 1)
    return first + a * n_b + b


def _target_pixels(k: int, u: np.ndarray, v: np.ndarray, map_height: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Flat map pixel each pixel of a mirror/refraction block looks at: an affine map of
    (u, v) around a random sky direction, like a reflection in a window or through a lens."""
    map_width = 2 * map_height
    row_c = rng.uniform(0.1, 0.45) * map_height
    col_c = rng.uniform(0, map_width)
    span = rng.uniform(0.02, 0.15) * map_width * rng.choice([-1, 1], 2)
    if k == REFRACTION:  # magnify, minify or invert the background across the block
        span = span * rng.uniform(0.3, 3.0)
    rows = np.clip(np.round(row_c + span[0] * (v - 0.5)), 0, map_height - 1).astype(np.int64)
    cols = np.mod(np.round(col_c + span[1] * (u - 0.5)), map_width).astype(np.int64)
    return rows * map_width + cols


def _base_albedo(k: int, rng: np.random.Generator) -> np.ndarray:
    """An RGB albedo plausible for the kind (neutral mirrors, greenish glass, warm subsurface)."""
    if k == MIRROR:
        return rng.uniform(0.7, 0.95) * np.ones(3)
    low, high, tint = {DIFFUSE: (0.15, 0.7, (1.0, 1.0, 1.0)), GLOSSY: (0.3, 0.8, (1.0, 1.0, 1.0)),
                       REFRACTION: (0.5, 0.9, (0.85, 1.0, 0.9)), SUBSURFACE: (0.3, 0.8, (1.0, 0.8, 0.6))}[k]
    return rng.uniform(low, high, 3) * np.asarray(tint)


def _kind_probabilities(kind_weights) -> np.ndarray:
    """``kind_weights`` checked (one non-negative weight per kind, some positive) and normalised."""
    w = np.asarray(kind_weights, dtype=np.float64)
    if w.shape != (len(KIND_NAMES),) or not np.all(np.isfinite(w)) or (w < 0).any() or w.sum() <= 0:
        raise InputError(f"kind_weights: expected {len(KIND_NAMES)} non-negative weights (for "
                         f"{', '.join(KIND_NAMES)}), not all zero, got {kind_weights!r}")
    return w / w.sum()


def make_scene(height: int, width: int, map_height: int, *, seed: int,
               n_blocks: int | None = None,
               kind_weights: tuple[float, ...] = _KIND_WEIGHTS) -> TransportScene:
    """Build a seeded exact-transport scene.

    Parameters
    ----------
    height, width : int, image size (>= 4 each).
    map_height : int, lat-long height h of the lights (width 2h), >= 8.
    seed : int
    n_blocks : int, optional, number of rectangular "buildings" (default grows with the
        image: 6 + H W / 20000, every kind present at least once).
    kind_weights : (5,) non-negative float, the probabilities (normalised) of each kind
        of :data:`KIND_NAMES` for the blocks beyond the first five (which hold one block
        of every kind). A zero keeps a kind to its one block (e.g. the mirror and
        refraction kinds, which see single sky texels: the hard part of the scene).

    Returns
    -------
    TransportScene
    """
    for name, value, low in (("height", height, 4), ("width", width, 4), ("map_height", map_height, 8)):
        if int(value) != value or value < low:
            raise InputError(f"{name}: expected an integer >= {low}, got {value!r}")
    height, width, map_height = int(height), int(width), int(map_height)
    weights = _kind_probabilities(kind_weights)
    map_width = 2 * map_height
    rng = np.random.default_rng(seed)
    skyline = _skyline(map_width, rng)
    prototypes, start = _prototypes(map_height, skyline)
    hw = map_height * map_width

    n_blocks = n_blocks or 6 + height * width // 20000
    blocks = _blocks(height, width, max(n_blocks, len(KIND_NAMES)), rng)
    extra = rng.choice(len(KIND_NAMES), len(blocks) - len(KIND_NAMES), p=weights)
    kinds = np.concatenate([rng.permutation(len(KIND_NAMES)), extra])
    rng.shuffle(blocks)

    kind = np.empty((height, width), dtype=np.int8)
    source = np.empty((height, width), dtype=np.int64)
    albedo = np.empty((height, width, 3))
    variation = _smooth_field(height, width, rng)
    for (r0, r1, c0, c1), k in zip(blocks, kinds):
        v, u = np.mgrid[0:r1 - r0, 0:c1 - c0]
        u = (u + 0.5) / (c1 - c0)
        v = (v + 0.5) / (r1 - r0)
        kind[r0:r1, c0:c1] = k
        if k in _GRID:
            source[r0:r1, c0:c1] = _prototype_sources(k, u, v, start[k], rng)
        else:
            grid = 0 if k == MIRROR else 1
            source[r0:r1, c0:c1] = len(prototypes) + grid * hw + _target_pixels(k, u, v, map_height, rng)
        albedo[r0:r1, c0:c1] = _base_albedo(k, rng) * variation[r0:r1, c0:c1, None]

    x = np.arange(-_REFRACTION_RADIUS_PX, _REFRACTION_RADIUS_PX + 1)
    gauss = np.exp(-0.5 * (x / _REFRACTION_SIGMA_PX) ** 2)
    return TransportScene(height=height, width=width, map_height=map_height, map_width=map_width,
                          kind=kind, albedo=albedo.astype(np.float32), source=source,
                          prototypes=prototypes, refraction_kernel=gauss / gauss.sum(),
                          skyline_deg=skyline)
