"""The synthetic courtyard used for sunlit's ground-truth fixtures.

Pure numpy: geometry (boxes, ground, window panels with UVs), procedural
albedo textures and an analytic clear sky (CIE standard clear sky, Perez
form). ``render_fixture.py`` hands these to Mitsuba 3.

References
----------
CIE S 011/E:2003, Spatial distribution of daylight - CIE standard general sky.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Part:
    """One shape: triangles with UVs and a material."""

    name: str
    vertices: np.ndarray          # (V, 3) float64, world ENU
    faces: np.ndarray             # (F, 3) int64
    uv: np.ndarray                # (V, 2) float64
    material: str                 # key into the texture table, or "window"
    diffuse: bool = True


def quad(name: str, corner: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, *,
         uv_scale_m: float, material: str, diffuse: bool = True, subdiv: int = 1) -> Part:
    """A planar quad ``corner + s*edge_u + t*edge_v``, normal ``edge_u x edge_v``."""
    s = np.linspace(0.0, 1.0, subdiv + 1)
    ss, tt = np.meshgrid(s, s, indexing="ij")
    v = corner + ss.reshape(-1, 1) * edge_u + tt.reshape(-1, 1) * edge_v
    uv = np.stack([ss.ravel() * np.linalg.norm(edge_u), tt.ravel() * np.linalg.norm(edge_v)], 1) / uv_scale_m
    faces = []
    n = subdiv + 1
    for i in range(subdiv):
        for j in range(subdiv):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [[a, b, c], [a, c, d]]
    return Part(name, v, np.asarray(faces, dtype=np.int64), uv, material, diffuse)


def box(name: str, lo, hi, *, wall: str, roof: str, uv_scale_m: float = 2.0) -> list[Part]:
    """The four walls and the roof of an axis-aligned box (no floor), normals outwards."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dx, dy, dz = hi - lo
    ex, ey, ez = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
    x0, y0, z0 = lo
    return [
        quad(f"{name}_south", lo, ex, ez, uv_scale_m=uv_scale_m, material=wall),                       # normal -y
        quad(f"{name}_north", np.array([hi[0], hi[1], z0]), -ex, ez, uv_scale_m=uv_scale_m, material=wall),
        quad(f"{name}_west", np.array([x0, hi[1], z0]), -ey, ez, uv_scale_m=uv_scale_m, material=wall),
        quad(f"{name}_east", np.array([hi[0], y0, z0]), ey, ez, uv_scale_m=uv_scale_m, material=wall),
        quad(f"{name}_roof", np.array([x0, y0, hi[2]]), ex, ey, uv_scale_m=uv_scale_m, material=roof),
    ]


def courtyard() -> list[Part]:
    """Ground, two buildings, a low wall, a pillar and two non-diffuse windows."""
    parts = [quad("ground", np.array([-100.0, -100.0, 0.0]), np.array([200.0, 0, 0]),
                  np.array([0, 200.0, 0]), uv_scale_m=4.0, material="paving", subdiv=16)]
    parts += box("house_a", [-9.0, 5.0, 0.0], [-3.0, 11.0, 7.0], wall="brick", roof="roof")
    parts += box("house_b", [4.0, -3.0, 0.0], [10.0, 4.0, 5.0], wall="plaster", roof="roof")
    parts += box("wall_c", [-8.0, -6.0, 0.0], [-3.0, -5.6, 1.8], wall="concrete", roof="concrete")
    # a pillar whose late-afternoon shadow falls across house B's west facade
    parts += box("pillar", [0.8, 0.8, 0.0], [1.3, 1.3, 5.0], wall="concrete", roof="concrete", uv_scale_m=1.0)
    # windows: thin panels 2 cm in front of the walls, not Lambertian
    parts.append(quad("window_b", np.array([3.98, 0.0, 1.5]), np.array([0, -1.6, 0]),
                      np.array([0, 0, 1.7]), uv_scale_m=1.0, material="window", diffuse=False))
    parts.append(quad("window_a", np.array([-7.0, 4.98, 2.0]), np.array([2.0, 0, 0]),
                      np.array([0, 0, 2.0]), uv_scale_m=1.0, material="window", diffuse=False))
    return parts


def plaza() -> list[Part]:
    """Another site than the courtyard (for fixtures the code was not developed on): a long hall, a tower,
    a kiosk in the open, a low bench wall, two columns and two windows, on the same 200 m ground."""
    parts = [quad("ground", np.array([-100.0, -100.0, 0.0]), np.array([200.0, 0, 0]),
                  np.array([0, 200.0, 0]), uv_scale_m=3.0, material="paving", subdiv=16)]
    parts += box("hall", [-12.0, 8.0, 0.0], [6.0, 16.0, 0.0 + 9.0], wall="brick", roof="roof", uv_scale_m=2.5)
    parts += box("tower", [8.0, 2.0, 0.0], [12.0, 6.0, 14.0], wall="plaster", roof="roof")
    parts += box("kiosk", [-4.0, -1.0, 0.0], [-1.5, 1.5, 3.0], wall="concrete", roof="roof", uv_scale_m=1.5)
    parts += box("bench", [-10.0, -4.0, 0.0], [-9.6, 2.0, 1.2], wall="concrete", roof="concrete", uv_scale_m=1.0)
    parts += box("column_w", [2.75, -2.25, 0.0], [3.25, -1.75, 4.0], wall="concrete", roof="concrete",
                 uv_scale_m=1.0)
    parts += box("column_e", [5.75, -2.25, 0.0], [6.25, -1.75, 4.0], wall="concrete", roof="concrete",
                 uv_scale_m=1.0)
    parts.append(quad("window_hall", np.array([-6.0, 7.98, 2.0]), np.array([3.0, 0, 0]),
                      np.array([0, 0, 2.5]), uv_scale_m=1.0, material="window", diffuse=False))
    parts.append(quad("window_tower", np.array([7.98, 5.0, 4.0]), np.array([0, -2.0, 0]),
                      np.array([0, 0, 3.0]), uv_scale_m=1.0, material="window", diffuse=False))
    return parts


def _periodic_noise(n: int, scale_px: float, rng: np.random.Generator) -> np.ndarray:
    """Tileable smooth noise, zero mean, unit std, (n, n)."""
    f = np.fft.fftfreq(n)
    k = np.hypot(*np.meshgrid(f, f, indexing="ij"))
    spectrum = np.exp(-(k * scale_px) ** 2) * (rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n)))
    out = np.real(np.fft.ifft2(spectrum))
    return (out - out.mean()) / out.std()


def textures(seed: int = 7, size: int = 256) -> dict[str, np.ndarray]:
    """Linear albedo textures, (size, size, 3) float32 in (0, 1), tileable."""
    rng = np.random.default_rng(seed)
    out = {}
    u, v = np.meshgrid(np.arange(size), np.arange(size), indexing="xy")
    # paving: stones of 32 px with lighter joints and per-stone tone, mild grain
    stone = (u // 64) * 7 + (v // 64) * 13
    tone = (np.sin(stone * 12.9898) * 43758.5453) % 1.0
    joint = ((u % 64) < 3) | ((v % 64) < 3)
    base = np.array([0.34, 0.31, 0.27]) * (0.85 + 0.3 * tone)[..., None]
    base = base * (1.0 + 0.06 * _periodic_noise(size, 3.0, rng))[..., None]
    base[joint] = [0.45, 0.44, 0.42]
    out["paving"] = base
    # brick: running bond, 64x32 px bricks, mortar lines
    row = v // 32
    shift = (row % 2) * 32
    bu = (u + shift) % 64
    mortar = ((v % 32) < 3) | (bu < 3)
    btone = (np.sin(((u + shift) // 64 * 3 + row * 17) * 78.233) * 43758.5453) % 1.0
    brick = np.array([0.42, 0.20, 0.13]) * (0.85 + 0.3 * btone)[..., None]
    brick = brick * (1.0 + 0.05 * _periodic_noise(size, 2.0, rng))[..., None]
    brick[mortar] = [0.55, 0.53, 0.50]
    out["brick"] = brick
    out["plaster"] = np.array([0.66, 0.58, 0.44]) * (1.0 + 0.08 * _periodic_noise(size, 12.0, rng))[..., None]
    out["concrete"] = np.array([0.48, 0.48, 0.46]) * (1.0 + 0.07 * _periodic_noise(size, 6.0, rng))[..., None]
    out["roof"] = np.array([0.16, 0.15, 0.15]) * (1.0 + 0.1 * _periodic_noise(size, 4.0, rng))[..., None]
    return {k: np.clip(v, 0.02, 0.95).astype(np.float32) for k, v in out.items()}


# ---------------------------------------------------------------- sky


@dataclass
class Sky:
    """CIE standard clear sky (type 12) with a colour gradient.

    ``zenith`` is the zenith radiance per channel; below the horizon the map
    holds a constant distant-ground radiance ``ground``.
    """

    zenith: np.ndarray = field(default_factory=lambda: np.array([0.055, 0.075, 0.115]))
    horizon_tint: np.ndarray = field(default_factory=lambda: np.array([1.35, 1.2, 0.95]))
    ground: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.19, 0.17]))
    a: float = -1.0
    b: float = -0.32
    c: float = 10.0
    d: float = -3.0
    e: float = 0.45

    def _gradation(self, cos_zenith):
        return 1.0 + self.a * np.exp(self.b / np.maximum(cos_zenith, 1e-3))

    def _indicatrix(self, gamma):
        return 1.0 + self.c * (np.exp(self.d * gamma) - np.exp(self.d * np.pi / 2)) + self.e * np.cos(gamma) ** 2

    def radiance(self, directions: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
        """Sky radiance (..., 3) for unit world directions (..., 3)."""
        dz = directions[..., 2]
        cos_gamma = np.clip(directions @ sun_dir, -1.0, 1.0)
        gamma = np.arccos(cos_gamma)
        zs = np.arccos(np.clip(sun_dir[2], -1, 1))
        norm = self._gradation(1.0) * self._indicatrix(zs)
        rel = self._gradation(np.maximum(dz, 1e-3)) * self._indicatrix(gamma) / norm
        # whiter towards the horizon and around the sun
        w = np.clip(1.0 - dz, 0.0, 1.0) ** 3
        glow = np.exp(-3.0 * gamma)[..., None]
        tint = (1.0 - w)[..., None] + w[..., None] * self.horizon_tint
        tint = tint * (1.0 - 0.5 * glow) + 0.5 * glow * np.array([1.6, 1.45, 1.2])
        out = self.zenith * rel[..., None] * tint
        return np.where((dz > 0)[..., None], out, self.ground).astype(np.float32)


# ---------------------------------------------------------------- the virtual object


def _lathe(profile: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """A surface of revolution about +z from a (z, r) profile, bottom to top; r = 0 ends close it.

    Vertices are shared around the seam and along the profile, so the surface
    is smooth (``Mesh.vertex_normals``).
    """
    phi = 2.0 * np.pi * np.arange(segments) / segments
    verts, rings = [], []
    for z, r in profile:
        if r <= 0.0:
            rings.append([len(verts)])
            verts.append([0.0, 0.0, z])
        else:
            rings.append(list(range(len(verts), len(verts) + segments)))
            verts += [[r * np.cos(p), r * np.sin(p), z] for p in phi]
    faces = []
    for lower, upper in zip(rings[:-1], rings[1:]):
        for j in range(segments):
            j1 = (j + 1) % segments
            if len(lower) == 1:
                faces.append([lower[0], upper[j], upper[j1]])
            elif len(upper) == 1:
                faces.append([lower[j], lower[j1], upper[0]])
            else:
                faces += [[lower[j], lower[j1], upper[j1]], [lower[j], upper[j1], upper[j]]]
    return np.asarray(verts, float), np.asarray(faces, np.int64)


def statue(segments: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A statue-like object: a 0.9 m square plinth and a turned figure, 2.3 m tall, base at z = 0.

    The plinth's faces have their own vertices (sharp edges); the figure is one
    smooth surface of revolution closed at its foot and its crown.
    """
    parts = box("plinth", [-0.45, -0.45, 0.0], [0.45, 0.45, 0.5], wall="stone", roof="stone", uv_scale_m=1.0)
    verts, faces, off = [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + off)
        off += len(p.vertices)
    head = [(2.02 + 0.2 * np.sin(a), 0.2 * np.cos(a)) for a in np.linspace(-np.pi / 2 + 0.35, np.pi / 2, 10)]
    profile = np.array([(0.5, 0.0), (0.5, 0.34), (0.58, 0.34), (0.66, 0.27), (0.8, 0.18), (0.95, 0.15),
                        (1.15, 0.19), (1.35, 0.26), (1.5, 0.27), (1.62, 0.24), (1.72, 0.17), (1.8, 0.1)]
                       + head[1:] + [(2.22, 0.0)])
    profile[-2] = (2.215, 0.03)
    lv, lf = _lathe(profile, segments)
    verts.append(lv)
    faces.append(lf + off)
    return np.concatenate(verts), np.concatenate(faces)
