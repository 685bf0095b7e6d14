"""The conventional pipeline's SDK-style distortion mesh (numpy), and the eye-buffer ray grid it samples.

LibOVR 0.4.x (Util_Render_Stereo.cpp DistortionMeshCreate) builds, per eye, a grid uniform in
render-target space, inverse-maps every grid point to the display (clamped to the eye's screen
rectangle) and stores at each vertex the display position, the three channels' tan-angles and the
edge-vignette shade. The warp pass draws it with one clamp-to-edge bilinear tap per channel
(tan -> eye-buffer UV) times the shade. The fragment stage interpolates linearly across each
triangle, the piecewise-linear approximation the direct raycaster avoids.

Conventions: display positions are framebuffer pixels (x right, y down, row 0 top); tan-angles are
y up (render.optics); eye-buffer UVs have u right and **v down** (v = 0 is texel row 0, the top row of
the eye image, i.e. the +up edge of the FOV). A texture whose texel row 0 holds that top row and a
target whose row 0 is the framebuffer's top row need no flips: NDC = (2 px / 1920 - 1, 2 py / 1080 - 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.optics import Hmd, eye_index

F64 = NDArray[np.float64]

# LibOVR 0.4.4 DistortionMeshCreate: "When does the fade-to-black edge start? Chosen heuristically."
# The shade falls linearly to 0 over this fraction of the blue channel's render-target NDC, and over
# half of it in screen (eye viewport) NDC.
FADE_OUT_BORDER_FRACTION = 0.075
WARP_EDGES = ("sdk", "clamp", "black")  # how the warp samples the eye buffer's edge (see warp_reference)


def edge_shade(screen_ndc: ArrayLike, uv_blue: ArrayLike) -> F64:
    """The SDK's vignette factor in [0, 1] from eye-viewport NDC [..., 2] and blue's eye-buffer UV [..., 2].

    min(2 / f (1 - max|screen NDC|), 1 / f (1 - max|blue RT NDC|)) clamped to [0, 1], f = 0.075 (blue
    spreads furthest, so its UV decides when the eye buffer runs out).
    """
    ndc_b = 2.0 * np.asarray(uv_blue, dtype=np.float64) - 1.0
    screen = np.asarray(screen_ndc, dtype=np.float64)
    f = FADE_OUT_BORDER_FRACTION
    fade_tex = (1.0 - np.abs(ndc_b).max(axis=-1)) / f
    fade_screen = (1.0 - np.abs(screen).max(axis=-1)) * 2.0 / f
    shade: F64 = np.clip(np.minimum(fade_tex, fade_screen), 0.0, 1.0)
    return shade


def screen_ndc(hmd: Hmd, px: ArrayLike, py: ArrayLike, eye: int | str) -> F64:
    """Framebuffer points -> the eye viewport's NDC [..., 2] in [-1, 1] (sign irrelevant to the vignette)."""
    vw, vh = hmd.viewport_size
    x0 = hmd.viewport_x0(eye)
    return np.stack([2.0 * (np.asarray(px) - x0) / vw - 1.0, 2.0 * np.asarray(py) / vh - 1.0], axis=-1)


@dataclass(frozen=True)
class DistortionMesh:
    """One eye's warp mesh: (n + 2 margin + 1)^2 vertices, 2 (n + 2 margin)^2 triangles."""

    n: int
    eye: int
    rt_size: tuple[int, int]  # eye buffer (width, height) at the requested density
    grid_uv: F64  # [V, 2] the render-target grid point each vertex came from
    pos_px: F64  # [V, 2] framebuffer pixels (clamped to the eye's viewport)
    tan: F64  # [V, 3 (R, G, B), 2] tan-angles (y up) of the display position
    uv: F64  # [V, 3, 2] eye-buffer UV per channel (v down); may leave [0, 1]: sample as black
    valid: NDArray[np.bool_]  # [V] the inverse converged and needed no clamping
    indices: NDArray[
        np.uint32
    ]  # [2 n^2, 3] uint32 triangle vertex indices (counter-clockwise in y-down pixels)
    shade: F64  # [V] the SDK edge vignette (edge_shade) at the vertex, in [0, 1]

    def vertex_array(self) -> NDArray[np.float32]:
        """Interleaved float32 [V, 8]: pos_px.xy, uv_r.xy, uv_g.xy, uv_b.xy (for one VBO)."""
        return np.concatenate([self.pos_px, self.uv.reshape(-1, 6)], axis=1).astype(np.float32)


def distortion_mesh(
    hmd: Hmd, eye: int | str, n: int = 64, density: float = 1.0, margin: int = 0
) -> DistortionMesh:
    """The SDK-style warp mesh for one eye: n x n quads uniform in render-target UV.

    ``margin`` adds that many rings of quads beyond the eye buffer (UV outside [0, 1]): the SDK's mesh
    ends at the buffer's edge, and its straight edges between boundary vertices leave a few pixels of
    the FOV rectangle uncovered (124 on the DK2); with a margin ring the FOV mask decides instead.
    """
    if not (isinstance(n, int) and 1 <= n <= 1024):
        raise ValueError(f"mesh size n must be an integer in 1..1024, got {n!r}")
    if not (isinstance(margin, int) and 0 <= margin <= n):
        raise ValueError(f"mesh margin must be an integer in 0..n, got {margin!r}")
    e = eye_index(eye)
    rt = hmd.render_target_size(density, e)
    f = hmd.eye_fov(e)
    s = np.linspace(-margin / n, 1.0 + margin / n, n + 2 * margin + 1)
    u, v = np.meshgrid(s, s)  # row-major: vertex index = j * (n + 1) + i, j down
    grid_uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    tan_g = np.stack(
        [
            -f["left"] + grid_uv[:, 0] * (f["left"] + f["right"]),
            f["up"] - grid_uv[:, 1] * (f["up"] + f["down"]),
        ],
        axis=-1,
    )
    inv = hmd.inverse(tan_g, e, "g")
    x0 = hmd.viewport_x0(e)
    vw, vh = hmd.viewport_size
    px = np.where(inv.ok[:, None], inv.px, np.nan)
    # A grid point with no display point (not expected inside the FOV) is pushed to the viewport edge
    # along its direction, so the mesh stays watertight; `valid` records it.
    cx, cy = hmd.lens_centre_px(e)
    far = np.stack([cx + tan_g[:, 0] * 1e4, cy - tan_g[:, 1] * 1e4], axis=-1)
    px = np.where(inv.ok[:, None], px, far)
    clamped = np.stack([np.clip(px[:, 0], x0, x0 + vw), np.clip(px[:, 1], 0.0, vh)], axis=-1)
    valid = inv.ok & np.all(np.abs(clamped - px) <= 1e-6, axis=-1)  # float noise at the edge midpoints
    tan = hmd.forward(clamped[:, 0], clamped[:, 1], e)
    uv = hmd.tan_to_rt_uv(tan, e)
    shade = edge_shade(screen_ndc(hmd, clamped[:, 0], clamped[:, 1], e), uv[:, 2])
    side = n + 2 * margin + 1
    idx = np.arange(side * side, dtype=np.uint32).reshape(side, side)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return DistortionMesh(n, e, rt, grid_uv, clamped, tan, uv, valid, tris.astype(np.uint32), shade)


def rt_texel_tan(hmd: Hmd, eye: int | str, density: float = 1.0) -> F64:
    """Tan-angles (y up) of the eye buffer's texel centres [H, W, 2]: the rays the conventional mode traces.

    Texel (i, j) (j = row, 0 at the top) looks along tan = (-L + (i + 0.5)/W (L + R), U - (j + 0.5)/H (U + D)),
    the SDK's symmetric-in-UV projection of the DefaultEyeFov onto the rounded render-target size.
    """
    e = eye_index(eye)
    w, h = hmd.render_target_size(density, e)
    f = hmd.eye_fov(e)
    tx = -f["left"] + (np.arange(w) + 0.5) / w * (f["left"] + f["right"])
    ty = f["up"] - (np.arange(h) + 0.5) / h * (f["up"] + f["down"])
    gx, gy = np.meshgrid(tx, ty)
    return np.stack([gx, gy], axis=-1)


def warp_reference(hmd: Hmd, eye: int | str, eye_image: ArrayLike, edge: str = "sdk") -> F64:
    """CPU reference of the warp: [1080, 960, 3] float image for one eye from an eye buffer [H, W, 3].

    Exact per-pixel UVs (what the mesh approximates), one bilinear tap per channel. ``edge``: "clamp"
    (clamp-to-edge taps, what the SDK's sampler does), "sdk" (clamp-to-edge times the SDK's edge vignette,
    evaluated per pixel where the mesh interpolates it per vertex) or "black" (0 outside [0, 1]^2).
    Pixels whose green tan lies outside the DefaultEyeFov rectangle are 0 in every mode (the SDK draws
    nothing there). For tests of the GL warp; slow-ish (numpy), not for frames.
    """
    if edge not in WARP_EDGES:
        raise ValueError(f"edge must be one of {WARP_EDGES}, got {edge!r}")
    e = eye_index(eye)
    img = np.asarray(eye_image, dtype=np.float64)
    h, w = img.shape[:2]
    tan = hmd.forward_eye(e)
    uv = hmd.tan_to_rt_uv(tan, e)  # [1080, 960, 3, 2]
    shown = hmd.inside_fov(tan[..., 1, :], e)
    out = np.zeros((*uv.shape[:2], 3))
    for c in range(3):
        u, v = uv[..., c, 0], uv[..., c, 1]
        inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
        x = np.clip(u * w - 0.5, 0, w - 1)
        y = np.clip(v * h - 0.5, 0, h - 1)
        xi, yi = (
            np.minimum(np.floor(x).astype(int), max(w - 2, 0)),
            np.minimum(np.floor(y).astype(int), max(h - 2, 0)),
        )
        fx, fy = x - xi, y - yi
        x1, y1 = np.minimum(xi + 1, w - 1), np.minimum(yi + 1, h - 1)
        ch = img[..., c]
        val = (
            ch[yi, xi] * (1 - fx) * (1 - fy)
            + ch[yi, x1] * fx * (1 - fy)
            + ch[y1, xi] * (1 - fx) * fy
            + ch[y1, x1] * fx * fy
        )
        out[..., c] = np.where(inside | (edge != "black"), val, 0.0)
    if edge == "sdk":
        px, py = hmd.pixel_centres(e)
        out *= edge_shade(screen_ndc(hmd, px, py, e), uv[..., 2, :])[..., None]
    return np.where(shown[..., None], out, 0.0)
