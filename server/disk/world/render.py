"""The vectorised, anti-aliased renderer of the front camera view."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from disk_client.geometry import relative

from .camera import Camera, Palette, SkyParams
from .road import POST, PropSet, Road, smoothstep

# world-anchored grass texture: (kx, ky [rad/m], phase, amplitude)
_GRASS_WAVES = ((0.9, 0.3, 0.3, 0.5), (-0.4, 1.3, 1.7, 0.35), (2.1, -1.2, 4.0, 0.25), (0.15, 0.22, 2.2, 0.6))


class Renderer:
    """Renders the front camera view of a road scene as ``uint8 [H, W, 3]``.

    The per-pixel geometry (ground point in the ego frame, its footprint, its fog, the sky rays) is
    fixed for a camera and precomputed once; a frame then costs a handful of vectorised passes:
    ground pixels -> world -> road coordinates (:meth:`Road.project`) -> box-filtered coverage of
    road, shoulder and markings and a world-anchored texture; sky gradient and clouds; props drawn
    far to near as anti-aliased rectangles and ellipses."""

    def __init__(
        self,
        camera: Camera | None = None,
        palette: Palette | None = None,
        sky: SkyParams | None = None,
        fog_distance: float = 140.0,
        max_distance: float = 400.0,
        prop_distance: float = 160.0,
        antialias: float = 1.2,
        texture: float = 1.0,
    ) -> None:
        self.camera = camera or Camera()
        self.palette = palette or Palette()
        self.sky = sky or SkyParams()
        self.fog_distance = float(fog_distance)
        self.max_distance = float(max_distance)
        self.prop_distance = float(prop_distance)
        self.texture = float(texture)
        self._precompute(float(antialias))

    # -- fixed per-pixel geometry ----------------------------------------------------------------
    def _precompute(self, aa: float) -> None:
        cam = self.camera
        h, w = cam.image_size
        vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        hz = cam.horizon_row
        rows = np.arange(h, dtype=np.float64)
        self.sky_frac = np.clip(hz - (rows - 0.5), 0.0, 1.0)  # [H] fraction of each row above the horizon
        ground_rows = self.sky_frac < 1.0
        sky_rows = self.sky_frac > 0.0
        self._n_sky = int(np.nonzero(sky_rows)[0].max() + 1) if sky_rows.any() else 0
        self._g_row0 = int(np.nonzero(ground_rows)[0].min()) if ground_rows.any() else h

        # ground pixels: rows from the first (partly) ground row down
        gv = vv[self._g_row0 :]
        gu = uu[self._g_row0 :]
        # evaluate the straddling row below the horizon, not at its centre
        gv_eff = np.maximum(gv, hz + 0.25)
        md = self.max_distance
        p = cam.ground(gu, gv_eff, md)
        pl = cam.ground(gu - 0.5, gv_eff, md)
        pr = cam.ground(gu + 0.5, gv_eff, md)
        pu = cam.ground(gu, np.maximum(gv_eff - 0.5, hz + 0.02), md)
        pd = cam.ground(gu, gv_eff + 0.5, md)
        self._gx = p[..., 0].ravel()
        self._gy = p[..., 1].ravel()
        # the pixel's ground footprint as a parallelogram: the ego-frame ground displacement per
        # pixel step across (ju) and down (jv), widened by the anti-aliasing factor
        self._ju = (aa * (pr - pl)).reshape(-1, 2)
        self._jv = (aa * (pd - pu)).reshape(-1, 2)
        dist = np.hypot(p[..., 0] - cam.forward, p[..., 1]).ravel()
        self._fog = (1.0 - np.exp(-dist / self.fog_distance))[:, None]
        self._g_shape = gv.shape

        # sky rays: world-independent elevation, azimuth relative to the ego heading
        if self._n_sky:
            r = cam.rays(uu[: self._n_sky], np.minimum(vv[: self._n_sky], hz))
            self._sky_el = np.arctan2(r[..., 2], np.hypot(r[..., 0], r[..., 1]))
            self._col_az = np.arctan2(r[-1, :, 1], r[-1, :, 0])
            self._row_el = self._sky_el[:, w // 2]
            pal = self.palette
            top = max(float(self._sky_el.max()), 1e-3)
            t = np.clip(self._sky_el / top, 0.0, 1.0)[..., None] ** 0.6
            self._sky_base = (1 - t) * np.array(pal.sky_horizon) + t * np.array(pal.sky_zenith)

    # -- per frame -------------------------------------------------------------------------------
    def _sky(self, yaw_rad: float) -> np.ndarray:
        sky = self.sky
        if not sky.az:
            return self._sky_base
        # puffs are separable Gaussians in (azimuth, elevation); azimuth is taken per column and
        # elevation per row (exact up to the small pitch), so the density is one matrix product
        az = self._col_az + yaw_rad  # [W] world azimuths
        da = np.mod(az[None, :] - np.asarray(sky.az)[:, None] + np.pi, 2 * np.pi) - np.pi  # [n, W]
        ga = np.exp(-((da / np.asarray(sky.width)[:, None]) ** 2))
        de = (self._row_el[:, None] - np.asarray(sky.el)[None, :]) / np.asarray(sky.height)[None, :]
        ge = np.exp(-(de**2))  # [rows, n]
        dens = ge @ ga  # [rows, W]
        c = (sky.opacity * smoothstep(dens / 0.8) * smoothstep(self._sky_el / 0.04))[..., None]
        return self._sky_base * (1 - c) + np.array(self.palette.cloud) * c

    def _ground(self, ego_pose: np.ndarray, road: Road, s_hint: float) -> np.ndarray:
        pal = self.palette
        ex, ey, eyaw = float(ego_pose[0]), float(ego_pose[1]), math.radians(float(ego_pose[2]))
        ce, se = math.cos(eyaw), math.sin(eyaw)
        gx, gy = self._gx, self._gy
        wx = ex + ce * gx - se * gy
        wy = ey + se * gx + ce * gy
        s, lat, head = road.project(wx, wy, s_guess=s_hint + gx, iterations=3)
        # footprint extents along the road's axes (the road may run at an angle to the ego's)
        rel = head - eyaw
        cr, sr = np.cos(rel), np.sin(rel)
        ju, jv = self._ju, self._jv
        # the parallelogram projects onto an axis as a trapezoid; a box as wide as the mean of its
        # support and plateau (= the larger of the two edge projections) stands in for it
        lon_u, lon_v = np.abs(cr * ju[:, 0] + sr * ju[:, 1]), np.abs(cr * jv[:, 0] + sr * jv[:, 1])
        lat_u, lat_v = np.abs(-sr * ju[:, 0] + cr * ju[:, 1]), np.abs(-sr * jv[:, 0] + cr * jv[:, 1])
        f_lon = np.maximum(np.maximum(lon_u, lon_v), 1e-3)
        f_lat = np.maximum(np.maximum(lat_u, lat_v), 1e-3)
        f_max = np.maximum(f_lat, f_lon)

        def box(lo: float, hi: float) -> np.ndarray:
            inside = np.minimum(hi, lat + 0.5 * f_lat) - np.maximum(lo, lat - 0.5 * f_lat)
            return np.clip(inside, 0.0, None) / f_lat

        tex = self.texture
        # grass: world-anchored sinusoids, attenuated where the pixel footprint is coarser
        g = np.zeros_like(wx)
        for kx, ky, ph, amp in _GRASS_WAVES:
            k = math.hypot(kx, ky)
            g += amp * np.sin(kx * wx + ky * wy + ph) * np.exp(-0.5 * (k * 0.35 * f_max) ** 2)
        g = np.clip(0.5 + 0.5 * tex * g / 1.2, 0.0, 1.0)[:, None]
        grass = np.array(pal.grass) * (1 - g) + np.array(pal.grass_alt) * g
        # asphalt: faint patches along the road
        a = np.zeros_like(wx)
        for kl, kt, ph, amp in ((0.45, 0.0, 0.5, 0.6), (1.3, 0.9, 2.5, 0.4)):
            k = math.hypot(kl, kt)
            a += amp * np.sin(kl * s + kt * lat + ph) * np.exp(-0.5 * (k * 0.35 * f_max) ** 2)
        asphalt = np.array(pal.asphalt) * (1.0 + 0.06 * tex * a)[:, None]

        hw = road.half_width
        c_outer = box(-hw - road.shoulder_width, hw + road.shoulder_width)[:, None]
        c_road = box(-hw, hw)[:, None]
        col = grass * (1 - c_outer) + np.array(pal.shoulder) * (c_outer - c_road) + asphalt * c_road
        marking = np.array(pal.marking)
        for m in road.markings:
            cov = box(m.offset - 0.5 * m.width, m.offset + 0.5 * m.width)
            if m.dashed:
                period = m.dash + m.gap

                def prim(x: np.ndarray, m=m, period=period) -> np.ndarray:  # called in this iteration only
                    q = x - m.phase
                    return np.floor(q / period) * m.dash + np.minimum(np.mod(q, period), m.dash)

                cov = cov * (prim(s + 0.5 * f_lon) - prim(s - 0.5 * f_lon)) / f_lon
            if not np.any(cov > 0):
                continue
            cov = cov[:, None]
            col = col * (1 - cov) + marking * cov
        col = col * (1 - self._fog) + np.array(pal.fog) * self._fog
        return col

    def _objects(
        self,
        img: np.ndarray,
        ego_pose: np.ndarray,
        props: PropSet | None,
        s_ego: float,
        vehicles: np.ndarray | None = None,
    ) -> None:
        """Props and vehicles, drawn far to near (by the forward distance of their centres)."""
        cam = self.camera
        items: list[tuple[float, int, Any]] = []  # (depth key, 0 prop / 1 vehicle, data)
        if props is not None and len(props):
            idx = props.window(s_ego - 5.0, s_ego + self.prop_distance)
            if idx.size:
                world = np.stack((props.x[idx], props.y[idx], np.zeros(idx.size)), axis=-1)
                local = relative(ego_pose, world)  # [n, 3] ego-frame x, y
                keep = local[:, 0] > cam.forward + 1.5
                for i, loc in zip(idx[keep], local[keep]):
                    items.append((float(loc[0]), 0, (i, loc)))
        if vehicles is not None and len(vehicles):
            v = np.asarray(vehicles, dtype=np.float64)
            local = relative(ego_pose, v[:, :3])
            for row, loc in zip(v, local):
                reach = 0.5 * math.hypot(row[3], row[4])
                if loc[0] + reach < cam.forward + 0.2 or loc[0] - reach > self.prop_distance:
                    continue  # fully behind the camera or beyond the draw distance
                items.append((float(loc[0]), 1, (row, loc)))
        if not items:
            return
        items.sort(key=lambda it: -it[0])
        for _, kind, data in items:
            if kind == 0:
                self._draw_prop(img, props, data[0], data[1])  # type: ignore[arg-type]
            else:
                self._draw_vehicle(img, data[0], data[1])

    def _draw_vehicle(self, img: np.ndarray, row: np.ndarray, loc: np.ndarray) -> None:
        """A vehicle as a solid box: a soft ground shadow, back-face-culled faces (top lighter, sides
        darker than the body colour), a dark rear window and red tail lights; faces are clipped
        at a near plane in front of the camera and fogged by distance."""
        cam = self.camera
        pal = self.palette
        x, y, yaw = float(loc[0]), float(loc[1]), math.radians(float(loc[2]))
        length, width, height = float(row[3]), float(row[4]), float(row[5])
        body = np.asarray(row[6:9], dtype=np.float64) * pal.vehicle_light
        c, sn = math.cos(yaw), math.sin(yaw)
        fwd, left = np.array([c, sn, 0.0]), np.array([-sn, c, 0.0])
        centre = np.array([x, y, 0.0])
        up = np.array([0.0, 0.0, 1.0])

        def pt(a: float, b: float, z: float) -> np.ndarray:
            return centre + a * fwd + b * left + z * up

        dist = max(math.hypot(x - cam.forward, y), 0.1)
        fog = 1.0 - math.exp(-dist / self.fog_distance)
        fog_col = np.array(pal.fog)

        def fogged(col: np.ndarray) -> np.ndarray:
            return np.clip(col, 0.0, 1.0) * (1 - fog) + fog_col * fog

        hl, hw, h = 0.5 * length, 0.5 * width, height
        eye = cam.position
        # shadow
        sl, sw = hl + 0.25, hw + 0.2
        self._poly3d(
            img, [pt(sl, sw, 0), pt(sl, -sw, 0), pt(-sl, -sw, 0), pt(-sl, sw, 0)], fogged(np.array(pal.shadow)), 0.6
        )
        faces = [
            # (outward normal, point on face, corners, colour factor, kind)
            (-fwd, pt(-hl, 0, 0), [pt(-hl, hw, 0), pt(-hl, -hw, 0), pt(-hl, -hw, h), pt(-hl, hw, h)], 1.0, "rear"),
            (fwd, pt(hl, 0, 0), [pt(hl, hw, 0), pt(hl, hw, h), pt(hl, -hw, h), pt(hl, -hw, 0)], 0.9, "front"),
            (left, pt(0, hw, 0), [pt(-hl, hw, 0), pt(-hl, hw, h), pt(hl, hw, h), pt(hl, hw, 0)], 0.72, "side"),
            (-left, pt(0, -hw, 0), [pt(-hl, -hw, 0), pt(hl, -hw, 0), pt(hl, -hw, h), pt(-hl, -hw, h)], 0.72, "side"),
            (up, pt(0, 0, h), [pt(-hl, hw, h), pt(-hl, -hw, h), pt(hl, -hw, h), pt(hl, hw, h)], 1.18, "top"),
        ]
        glass = fogged(np.array(pal.glass))
        for normal, on, corners, k, kind in faces:
            if float(normal @ (eye - on)) <= 1e-6:
                continue  # back face
            self._poly3d(img, corners, fogged(body * k), 1.0)
            if kind == "rear":
                z0, z1, wi = 0.58 * h, 0.9 * h, 0.82 * hw
                self._poly3d(img, [pt(-hl, wi, z0), pt(-hl, -wi, z0), pt(-hl, -wi, z1), pt(-hl, wi, z1)], glass, 1.0)
                tl = fogged(np.array(pal.tail_light))
                for side in (1.0, -1.0):
                    a0, a1 = side * 0.92 * hw, side * 0.62 * hw
                    self._poly3d(
                        img,
                        [pt(-hl, a0, 0.4 * h), pt(-hl, a1, 0.4 * h), pt(-hl, a1, 0.52 * h), pt(-hl, a0, 0.52 * h)],
                        tl,
                        1.0,
                    )
            elif kind == "side":
                b = hw if float(normal @ left) > 0 else -hw
                z0, z1 = 0.58 * h, 0.9 * h
                self._poly3d(
                    img,
                    [pt(-0.75 * hl, b, z0), pt(0.55 * hl, b, z0), pt(0.55 * hl, b, z1), pt(-0.75 * hl, b, z1)],
                    glass,
                    1.0,
                )

    def _poly3d(self, img: np.ndarray, corners: Sequence[np.ndarray], color: np.ndarray, alpha: float) -> None:
        """Fill a planar convex polygon given by ego-frame corners: clipped against the plane 0.2 m
        in front of the camera, projected and filled with anti-aliased edges."""
        cam = self.camera
        pc = (np.asarray(corners, dtype=np.float64) - cam.position) @ cam.rotation.T
        near = 0.2
        if np.all(pc[:, 2] < near):
            return
        if np.any(pc[:, 2] < near):
            out = []
            n = len(pc)
            for j in range(n):
                a, b = pc[j], pc[(j + 1) % n]
                ina, inb = a[2] >= near, b[2] >= near
                if ina:
                    out.append(a)
                if ina != inb:
                    t = (near - a[2]) / (b[2] - a[2])
                    out.append(a + t * (b - a))
            if len(out) < 3:
                return
            pc = np.asarray(out)
        u = cam.cx + cam.fx * pc[:, 0] / pc[:, 2]
        v = cam.cy + cam.fy * pc[:, 1] / pc[:, 2]
        _fill_polygon(img, u, v, color, alpha)

    def _draw_prop(self, img: np.ndarray, props: PropSet, i: int, loc: np.ndarray) -> None:
        cam = self.camera
        pal = self.palette
        fog_col = np.array(pal.fog)
        h, w = cam.image_size
        x, y = loc[0], loc[1]
        top = props.height[i]
        pts = np.array([[x, y, 0.0], [x, y, top], [x, y, props.crown_z[i]]])
        uv, depth = cam.project(pts)
        if depth[0] <= 0.5:
            return
        scale = cam.fx / depth[0]
        half = 0.5 * props.width[i] * scale
        uc = uv[0, 0]
        reach = max(half, props.crown_r[i] * scale) + 1
        if uc + reach < -0.5 or uc - reach > w - 0.5:
            return
        fog = 1.0 - math.exp(-depth[0] / self.fog_distance)
        tint = props.tint[i]

        def fogged(c: Sequence[float], k: float = 1.0) -> np.ndarray:
            return (np.array(c) * k) * (1 - fog) + fog_col * fog

        if props.kind[i] == POST:
            v_base, v_top = uv[0, 1], uv[1, 1]
            band = v_top + 0.22 * (v_base - v_top)
            _fill_rect(img, uc - half, uc + half, v_top, band, fogged(pal.post_band))
            _fill_rect(img, uc - half, uc + half, band, v_base, fogged(pal.post))
        else:
            _fill_rect(img, uc - half, uc + half, uv[1, 1], uv[0, 1], fogged(pal.trunk, tint))
            r = props.crown_r[i] * scale
            _fill_ellipse(img, uv[2, 0], uv[2, 1], r, 1.25 * r, fogged(pal.foliage, tint))

    def render(
        self,
        ego_pose: np.ndarray,
        road: Road,
        props: PropSet | None = None,
        s_hint: float | None = None,
        vehicles: np.ndarray | None = None,
    ) -> np.ndarray:
        """The front view from world pose ``ego_pose`` (x, y, yaw [deg]) on ``road``.

        ``s_hint``: the ego's arc length on the road (found by search if not given).
        ``vehicles``: world-frame boxes ``[n, 9]`` (x, y, yaw [deg], length, width, height, r, g, b)
        as given by :meth:`Traffic.render_boxes`."""
        ego_pose = np.asarray(ego_pose, dtype=np.float64)
        if s_hint is None:
            s_hint = float(road.project(ego_pose[0:1], ego_pose[1:2])[0][0])
        h, w = self.camera.image_size
        img = np.zeros((h, w, 3), dtype=np.float64)
        img[self._g_row0 :] = self._ground(ego_pose, road, float(s_hint)).reshape(*self._g_shape, 3)
        if self._n_sky:
            # rows fully above the horizon have sky_frac 1; the straddling row blends both
            f = self.sky_frac[: self._n_sky, None, None]
            sky = self._sky(math.radians(float(ego_pose[2])))
            img[: self._n_sky] = sky * f + img[: self._n_sky] * (1.0 - f)
        if (props is not None and len(props)) or (vehicles is not None and len(vehicles)):
            self._objects(img, ego_pose, props, float(s_hint), vehicles)
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _coverage_1d(lo: float, hi: float, start: int, stop: int) -> np.ndarray:
    """Coverage of the pixels ``start..stop-1`` (each spanning ``[i - 0.5, i + 0.5]``) by ``[lo, hi]``."""
    c = np.arange(start, stop, dtype=np.float64)
    return np.clip(np.minimum(hi, c + 0.5) - np.maximum(lo, c - 0.5), 0.0, 1.0)


def _fill_rect(img: np.ndarray, u0: float, u1: float, v0: float, v1: float, color: np.ndarray) -> None:
    """Blend an axis-aligned rectangle with exact pixel coverage (sub-pixel widths fade)."""
    h, w = img.shape[:2]
    if u1 < u0:
        u0, u1 = u1, u0
    if v1 < v0:
        v0, v1 = v1, v0
    c0, c1 = max(int(math.floor(u0 + 0.5)), 0), min(int(math.floor(u1 + 0.5)) + 1, w)
    r0, r1 = max(int(math.floor(v0 + 0.5)), 0), min(int(math.floor(v1 + 0.5)) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    a = _coverage_1d(v0, v1, r0, r1)[:, None] * _coverage_1d(u0, u1, c0, c1)[None, :]
    a = a[..., None]
    region = img[r0:r1, c0:c1]
    region *= 1 - a
    region += a * color


def _fill_polygon(img: np.ndarray, u: np.ndarray, v: np.ndarray, color: np.ndarray, alpha: float = 1.0) -> None:
    """Blend a convex polygon (vertices ``u, v`` in order) with anti-aliased edges: the coverage
    of a pixel is its signed distance to the nearest edge plus one half, clipped to [0, 1]
    (polygons smaller than a pixel fade with their area)."""
    h, w = img.shape[:2]
    c0, c1 = max(int(math.floor(u.min())), 0), min(int(math.ceil(u.max())) + 1, w)
    r0, r1 = max(int(math.floor(v.min())), 0), min(int(math.ceil(v.max())) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    un, vn = np.roll(u, -1), np.roll(v, -1)
    area = 0.5 * float(np.sum(u * vn - un * v))
    if abs(area) < 1e-6:
        return
    sign = 1.0 if area > 0 else -1.0
    cols = np.arange(c0, c1, dtype=np.float64)[None, :]
    rows = np.arange(r0, r1, dtype=np.float64)[:, None]
    d = np.full((r1 - r0, c1 - c0), np.inf)
    for j in range(len(u)):
        eu, ev = un[j] - u[j], vn[j] - v[j]
        n = math.hypot(eu, ev)
        if n < 1e-9:
            continue
        # signed distance, positive inside (for a counter-clockwise polygon in (u, v))
        dist = sign * (eu * (rows - v[j]) - ev * (cols - u[j])) / n
        d = np.minimum(d, dist)
    a = np.clip(d + 0.5, 0.0, 1.0) * (alpha * min(1.0, abs(area)))
    if not np.any(a > 0):
        return
    a = a[..., None]
    region = img[r0:r1, c0:c1]
    region *= 1 - a
    region += a * color


def _fill_ellipse(img: np.ndarray, uc: float, vc: float, rx: float, ry: float, color: np.ndarray) -> None:
    """Blend an anti-aliased ellipse, slightly darker at the bottom (a hint of shading)."""
    h, w = img.shape[:2]
    rx, ry = max(rx, 1e-3), max(ry, 1e-3)
    c0, c1 = max(int(math.floor(uc - rx)), 0), min(int(math.ceil(uc + rx)) + 1, w)
    r0, r1 = max(int(math.floor(vc - ry)), 0), min(int(math.ceil(vc + ry)) + 1, h)
    if c0 >= c1 or r0 >= r1:
        return
    vv, uu = np.mgrid[r0:r1, c0:c1].astype(np.float64)
    du, dv = (uu - uc) / rx, (vv - vc) / ry
    q = np.sqrt(du * du + dv * dv)
    a = np.clip((1.0 - q) * min(rx, ry) + 0.5, 0.0, 1.0)
    a *= min(1.0, math.pi * rx * ry)  # sub-pixel crowns fade with their area
    shade = (1.0 - 0.18 * np.clip(dv, -1.0, 1.0))[..., None]
    a = a[..., None]
    region = img[r0:r1, c0:c1]
    region *= 1 - a
    region += a * (color * shade)
