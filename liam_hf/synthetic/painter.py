"""A tiny flat-shaded painter for the synthetic mini-ALFRED.

Renders the egocentric view of an agent in a box-shaped room full of axis-aligned boxes
(furniture, objects) with the conventions of AI2-THOR / ALFRED: y is up, rotation 0 faces +z and
90 faces +x (RotateRight adds 90), a positive horizon looks down, 60 degree field of view, square
300 x 300 frames, camera 1.55 m above the floor. Only numpy and PIL: faces are projected with numpy,
clipped against the near plane (on plain floats: a few points each) and filled with PIL, far to near
(painter's algorithm), which is exact for the non-intersecting convex boxes the generator makes and costs
a few milliseconds a frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageDraw

from liam_hf.data.maps import CAMERA_HEIGHT, HFOV

NEAR = 0.05

Color = tuple[int, int, int]

# Face order: +x, -x, +y, -y, +z, -z. Shading by face normal gives a 3D cue with flat colours.
FACES = ("+x", "-x", "+y", "-y", "+z", "-z")
_SHADE = {"+x": 0.78, "-x": 0.72, "+y": 1.0, "-y": 0.5, "+z": 0.88, "-z": 0.84}
# Corner indices (corner k has bits x=k&1, y=(k>>1)&1, z=(k>>2)&1) of each face.
_FACE_CORNERS = {
    "+x": (1, 3, 7, 5),
    "-x": (0, 4, 6, 2),
    "+y": (2, 6, 7, 3),
    "-y": (0, 1, 5, 4),
    "+z": (4, 5, 7, 6),
    "-z": (0, 2, 3, 1),
}


@dataclass
class Box:
    """An axis-aligned box [x0, x1] x [y0, y1] x [z0, z1] (metres) with a colour and per-face overrides."""

    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float
    color: Color
    face_colors: dict[str, Color] = field(default_factory=dict)
    shade: bool = True

    def corners(self) -> np.ndarray:
        """The 8 corners, (8, 3): corner k has x = x1 if k & 1, y = y1 if k & 2, z = z1 if k & 4."""
        x0, x1, y0, y1, z0, z1 = self.x0, self.x1, self.y0, self.y1, self.z0, self.z1
        return np.array(
            [[x0, y0, z0], [x1, y0, z0], [x0, y1, z0], [x1, y1, z0],
             [x0, y0, z1], [x1, y0, z1], [x0, y1, z1], [x1, y1, z1]],
            dtype=np.float64,
        )  # fmt: skip

    def center(self) -> tuple[float, float, float]:
        """The centre point of the box."""
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2, (self.z0 + self.z1) / 2)


@dataclass
class Group:
    """Boxes drawn together in order (a piece of furniture, then what stands on or in it)."""

    key: tuple[float, float]  # (x, z) used to sort groups far to near
    boxes: list[Box]
    items: list[Box] = field(default_factory=list)  # small things on / in it, sorted far to near when drawn


@dataclass
class Camera:
    """Pose of the camera: position of the agent on the floor, rotation (deg), horizon (deg, + = down)."""

    x: float
    z: float
    rotation: float
    horizon: float
    size: int = 300

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The camera's eye and its right, up and forward unit vectors in world coordinates."""
        r = math.radians(self.rotation)
        h = math.radians(self.horizon)
        flat = np.array([math.sin(r), 0.0, math.cos(r)])
        right = np.array([math.cos(r), 0.0, -math.sin(r)])
        fwd = math.cos(h) * flat + np.array([0.0, -math.sin(h), 0.0])
        up = math.sin(h) * flat + np.array([0.0, math.cos(h), 0.0])
        eye = np.array([self.x, CAMERA_HEIGHT, self.z])
        return eye, right, up, fwd

    @property
    def focal(self) -> float:
        """The focal length in pixels for the field of view."""
        return (self.size / 2) / math.tan(math.radians(HFOV / 2))  # square frames: HFOV = VFOV

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera coordinates (N, 3): right, up, forward."""
        eye, right, up, fwd = self.basis()
        d = points - eye
        return np.stack([d @ right, d @ up, d @ fwd], axis=1)

    def project(self, cam: np.ndarray) -> np.ndarray:
        """Camera coordinates (N, 3) with forward > 0 -> pixel coordinates (N, 2)."""
        half = self.size / 2
        u = half + self.focal * cam[:, 0] / cam[:, 2]
        v = half - self.focal * cam[:, 1] / cam[:, 2]
        return np.stack([u, v], axis=1)


def _clip_near(poly: list[list[float]]) -> list[list[float]]:
    """Sutherland-Hodgman clip of a camera-space polygon (n points of 3 floats) against forward >= NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])])
    return out


def _shaded(color: Color, factor: float) -> Color:
    return (int(color[0] * factor), int(color[1] * factor), int(color[2] * factor))


def visible_faces(box: Box, eye: np.ndarray) -> list[str]:
    """Faces of a box that face the eye (back-face culling)."""
    faces = []
    if eye[0] > box.x1:
        faces.append("+x")
    elif eye[0] < box.x0:
        faces.append("-x")
    if eye[1] > box.y1:
        faces.append("+y")
    elif eye[1] < box.y0:
        faces.append("-y")
    if eye[2] > box.z1:
        faces.append("+z")
    elif eye[2] < box.z0:
        faces.append("-z")
    return faces


class Painter:
    """Draws polygons given in world coordinates onto one frame (camera basis computed once)."""

    def __init__(self, camera: Camera, background: Color) -> None:
        self.camera = camera
        eye, right, up, fwd = camera.basis()
        self.eye = eye
        self.rot = np.stack([right, up, fwd], axis=1)  # world delta @ rot -> camera coordinates
        self.half = camera.size / 2
        self.focal = camera.focal
        self.image = Image.new("RGB", (camera.size, camera.size), background)
        self.draw = ImageDraw.Draw(self.image)
        self._core = self.draw.draw  # PIL's C drawing object: ImageDraw.polygon(xy, fill=c) is its
        self._inks: dict[Color, int] = {}  # draw_polygon(xy, draw_ink(c), 1); the ink is looked up once

    def to_camera(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera coordinates (N, 3) and pixel coordinates (N, 2) (garbage where behind the camera)."""
        cam = (world - self.eye) @ self.rot
        z = np.maximum(cam[:, 2], NEAR)
        px = np.empty((len(cam), 2))
        px[:, 0] = self.half + self.focal * cam[:, 0] / z
        px[:, 1] = self.half - self.focal * cam[:, 1] / z
        return cam, px

    def polygon_cam(self, cam: np.ndarray, px: np.ndarray, color: Color) -> None:
        """Fill a polygon given by its camera and pixel coordinates (clipped at the near plane).

        In plain Python floats: the same IEEE operations, in the same order, as numpy's on these few points.
        """
        depths = cam[:, 2].tolist()
        front = [d >= NEAR for d in depths]
        if not any(front):
            return
        if all(front):
            self._draw(px.ravel().tolist(), color)
            return
        clipped = _clip_near(cam.tolist())
        if len(clipped) < 3:
            return
        half, focal = self.half, self.focal
        flat = []
        for x, y, z in clipped:
            flat += [half + focal * x / z, half - focal * y / z]
        self._draw(flat, color)

    def _draw(self, flat: list[float], color: Color) -> None:
        """Fill the polygon u0, v0, u1, v1, ... unless it lies off the frame (coordinates capped at 1e5)."""
        s = self.camera.size
        us, vs = flat[0::2], flat[1::2]
        if max(us) < 0 or max(vs) < 0 or min(us) >= s or min(vs) >= s:
            return
        if max(abs(x) for x in flat) > 1e5:
            flat = [min(max(x, -1e5), 1e5) for x in flat]
        self._fill(flat, color)

    def _fill(self, flat: list[float], color: Color) -> None:
        """Fill the polygon u0, v0, u1, v1, ... (pixels) with a colour, as ``ImageDraw.polygon`` does."""
        ink = self._inks.get(color)
        if ink is None:
            ink = self._inks[color] = self._core.draw_ink(color)
        self._core.draw_polygon(flat, ink, 1)

    def _quad(self, z: list[float], px: list[list[float]], idx: Sequence[int], cam: np.ndarray,
              pxa: np.ndarray, color: Color) -> None:  # fmt: skip
        """``polygon_cam`` of the corners ``idx`` of a shape whose depths ``z`` and pixels ``px`` are lists.

        Corners all in front are filled from the lists, others go through ``polygon_cam`` (clipped).
        """
        if not (z[idx[0]] >= NEAR and z[idx[1]] >= NEAR and z[idx[2]] >= NEAR and z[idx[3]] >= NEAR):
            self.polygon_cam(cam[list(idx)], pxa[list(idx)], color)
            return
        a, b, c, d = px[idx[0]], px[idx[1]], px[idx[2]], px[idx[3]]
        self._draw([a[0], a[1], b[0], b[1], c[0], c[1], d[0], d[1]], color)

    def polygon(self, world: np.ndarray, color: Color) -> None:
        """Fill the polygon whose corners are the world points `world` (N, 3)."""
        cam, px = self.to_camera(world)
        self.polygon_cam(cam, px, color)

    def box(self, box: Box) -> None:
        """Draw the faces of `box` that face the camera."""
        faces = visible_faces(box, self.eye)
        if not faces:
            return
        cam, px = self.to_camera(box.corners())
        z = cam[:, 2].tolist()
        if max(z) < NEAR:
            return
        pxl = px.tolist()
        for face in faces:
            color = box.face_colors.get(face, box.color)
            if box.shade:
                color = _shaded(color, _SHADE[face])
            self._quad(z, pxl, _FACE_CORNERS[face], cam, px, color)

    def tiles(self, corners: np.ndarray, tiles: list[tuple[tuple[int, int, int, int], Color]]) -> None:
        """Many quads sharing one corner array (the floor checker): one transform for all of them."""
        cam, px = self.to_camera(corners)
        idx = np.array([t[0] for t in tiles])
        front = cam[idx, 2] >= NEAR  # (n, 4)
        lo, hi = px[idx].min(axis=1), px[idx].max(axis=1)
        s = self.camera.size
        on_screen = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < s) & (lo[:, 1] < s)
        keep = front.any(axis=1) & (on_screen | ~front.all(axis=1))
        z, pxl = cam[:, 2].tolist(), px.tolist()
        for k in np.flatnonzero(keep).tolist():
            self._quad(z, pxl, tiles[k][0], cam, px, tiles[k][1])


def projected_bbox(camera: Camera, box: Box) -> list[int] | None:
    """Pixel bounding box [x1, y1, x2, y2] of a box in the frame (clipped to it), None when not in view."""
    cam = camera.to_camera(box.corners())
    if (cam[:, 2] < NEAR).all():
        return None
    cam = cam[cam[:, 2] >= NEAR]
    px = camera.project(cam)
    s = camera.size
    x1, y1 = np.floor(px.min(axis=0))
    x2, y2 = np.ceil(px.max(axis=0))
    if x2 < 0 or y2 < 0 or x1 >= s or y1 >= s:
        return None
    return [int(max(0, x1)), int(max(0, y1)), int(min(s - 1, x2)), int(min(s - 1, y2))]


def render_frame(
    camera: Camera,
    floor_tiles: tuple[np.ndarray, list[tuple[tuple[int, int, int, int], Color]]],
    walls: list[tuple[np.ndarray, Color]],
    groups: list[Group],
    overlay: list[tuple[tuple[int, int, int, int], Color]] = (),
    background: Color = (205, 205, 212),
) -> Image.Image:
    """Render one frame.

    Floor (corners, quads of corner indices), walls (never overlap from inside a convex room), groups far to
    near, then 2D overlay rectangles (the held object).
    """
    painter = Painter(camera, background)
    painter.tiles(*floor_tiles)
    for poly, color in walls:
        painter.polygon(poly, color)
    ex, ez = camera.x, camera.z
    order = sorted(groups, key=lambda g: -((g.key[0] - ex) ** 2 + (g.key[1] - ez) ** 2))
    for group in order:
        for box in group.boxes:
            painter.box(box)
        if group.items:
            items = sorted(
                group.items,
                key=lambda b: -(((b.x0 + b.x1) / 2 - ex) ** 2 + ((b.z0 + b.z1) / 2 - ez) ** 2),
            )
            for box in items:
                painter.box(box)
    for rect, color in overlay:
        painter.draw.rectangle(rect, fill=color)
    return painter.image
