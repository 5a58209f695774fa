"""Perspective cameras in the OpenGL convention, batched.

World frame: right-handed, +Y up (as glTF). A camera looks down its own −Z axis with +Y
up and +X right; ``c2w`` is its camera-to-world matrix, columns [right, up, back, eye].

Images are stored row-major with row 0 at the **top**: pixel (row r, column c) has its
center at NDC ``x = 2(c + 0.5)/W − 1``, ``y = 1 − 2(r + 0.5)/H``.

Intrinsics follow the pinhole/OpenCV pixel convention — ``u = fx·x_cv/z_cv + cx``,
``v = fy·y_cv/z_cv + cy``, with the image spanning [0, W] × [0, H] and pixel centers at
half-integers — so cameras that come with reference images load as they are
(:meth:`Cameras.from_intrinsics_extrinsics`, ``convention="opencv"`` or ``"opengl"``).

Orbit cameras: elevation e and azimuth a (degrees) put the eye at
``target + d·(cos e·sin a, sin e, cos e·cos a)``: azimuth 0 looks at the front (+Z side)
of the object, azimuth 90 at its +X side, elevation 90 from straight above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from textmesh4d.errors import RenderError

_GL_FROM_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


def _as_batch(x: float | Sequence[float] | Tensor, batch: int, device, dtype) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if t.ndim == 0:
        t = t.expand(batch)
    return t.reshape(-1).expand(batch) if t.numel() == 1 else t.reshape(batch)


def look_at_c2w(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """Camera-to-world matrices (B,4,4) of cameras at ``eye`` (B,3) looking at ``target`` (B,3).

    ``up`` (B,3) or (3,) defaults to +Y; where the view direction is parallel to it (looking
    straight down or up) ∓Z is used instead, the limit of orbit cameras at azimuth 0.
    """
    eye, target = torch.broadcast_tensors(eye, target)
    forward = torch.nn.functional.normalize(target - eye, dim=-1)
    if up is None:
        up = torch.tensor([0.0, 1.0, 0.0], dtype=eye.dtype, device=eye.device)
    up = up.to(eye).expand_as(forward)
    right = torch.linalg.cross(forward, up, dim=-1)
    degenerate = right.norm(dim=-1, keepdim=True) < 1e-6
    if degenerate.any():
        # the limit of orbit cameras at azimuth 0: looking down, up is −Z; looking up, +Z
        alt = torch.zeros_like(forward)
        alt[..., 2] = torch.where(forward[..., 1] < 0, -1.0, 1.0).to(eye.dtype)
        right = torch.where(degenerate, torch.linalg.cross(forward, alt, dim=-1), right)
    right = torch.nn.functional.normalize(right, dim=-1)
    true_up = torch.linalg.cross(right, forward, dim=-1)
    c2w = torch.zeros(eye.shape[:-1] + (4, 4), dtype=eye.dtype, device=eye.device)
    c2w[..., :3, 0] = right
    c2w[..., :3, 1] = true_up
    c2w[..., :3, 2] = -forward
    c2w[..., :3, 3] = eye
    c2w[..., 3, 3] = 1.0
    return c2w


@dataclass
class Cameras:
    """A batch of B pinhole cameras sharing one image resolution.

    Build them with :meth:`orbit`, :meth:`look_at`, :meth:`sample_orbit` or
    :meth:`from_intrinsics_extrinsics`, rather than by hand.
    """

    c2w: Tensor
    """(B,4,4) camera-to-world matrices, OpenGL convention (camera looks down −Z)."""
    focal: Tensor
    """(B,2) focal lengths (fx, fy) in pixels."""
    principal: Tensor
    """(B,2) principal point (cx, cy) in pixels, image spanning [0, W] × [0, H]."""
    resolution: tuple[int, int]
    """Image size (H, W) in pixels."""
    near: float = 0.01
    """Near clipping distance (scene units): geometry closer than this is not drawn."""
    far: float = 100.0
    """Far clipping distance (scene units)."""

    def __post_init__(self) -> None:
        if self.c2w.ndim != 3 or self.c2w.shape[-2:] != (4, 4):
            raise RenderError(f"c2w must be (B,4,4), got {tuple(self.c2w.shape)}")
        b = self.c2w.shape[0]
        if self.focal.shape != (b, 2) or self.principal.shape != (b, 2):
            raise RenderError("focal and principal must be (B,2) with B matching c2w")
        h, w = self.resolution
        if int(h) <= 0 or int(w) <= 0:
            raise RenderError(f"resolution must be positive, got {self.resolution}")
        self.resolution = (int(h), int(w))
        if not 0 < self.near < self.far:
            raise RenderError(f"need 0 < near < far, got near={self.near}, far={self.far}")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def look_at(
        cls,
        eye: Tensor,
        target: Tensor | Sequence[float] = (0.0, 0.0, 0.0),
        *,
        fov_deg: float | Tensor = 40.0,
        resolution: tuple[int, int] = (256, 256),
        up: Tensor | None = None,
        near: float = 0.01,
        far: float = 100.0,
    ) -> Cameras:
        """Cameras at ``eye`` (B,3) looking at ``target`` with vertical field of view ``fov_deg``."""
        eye = torch.as_tensor(eye, dtype=torch.float32) if not isinstance(eye, Tensor) else eye
        eye = eye.reshape(-1, 3)
        dtype = eye.dtype if eye.is_floating_point() else torch.float32
        eye = eye.to(dtype)
        target = torch.as_tensor(target, dtype=dtype, device=eye.device).expand_as(eye)
        c2w = look_at_c2w(eye, target, up)
        return cls._with_fov(c2w, fov_deg, resolution, near, far)

    @classmethod
    def orbit(
        cls,
        elevation_deg: Tensor | float,
        azimuth_deg: Tensor | float,
        distance: Tensor | float = 2.0,
        fov_deg: Tensor | float = 40.0,
        resolution: tuple[int, int] = (256, 256),
        *,
        target: Sequence[float] | Tensor = (0.0, 0.0, 0.0),
        near: float = 0.01,
        far: float = 100.0,
    ) -> Cameras:
        """Cameras on a sphere around ``target``, looking at it (see the module docstring)."""
        ref = next(
            (x for x in (elevation_deg, azimuth_deg, distance) if isinstance(x, Tensor)), None
        )
        device = ref.device if ref is not None else torch.device("cpu")
        dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float32
        e = torch.as_tensor(elevation_deg, dtype=dtype, device=device).reshape(-1)
        a = torch.as_tensor(azimuth_deg, dtype=dtype, device=device).reshape(-1)
        d = torch.as_tensor(distance, dtype=dtype, device=device).reshape(-1)
        b = max(e.numel(), a.numel(), d.numel())
        e, a, d = (x.expand(b) if x.numel() == 1 else x for x in (e, a, d))
        if not (e.numel() == a.numel() == d.numel() == b):
            raise RenderError(
                "elevation, azimuth and distance must have one value or B values each"
            )
        er, ar = torch.deg2rad(e), torch.deg2rad(a)
        direction = torch.stack(
            [torch.cos(er) * torch.sin(ar), torch.sin(er), torch.cos(er) * torch.cos(ar)], -1
        )
        tgt = torch.as_tensor(target, dtype=dtype, device=device).expand(b, 3)
        c2w = look_at_c2w(tgt + d[:, None] * direction, tgt)
        return cls._with_fov(c2w, fov_deg, resolution, near, far)

    @classmethod
    def sample_orbit(
        cls,
        batch: int,
        *,
        elevation_range: tuple[float, float] = (0.0, 30.0),
        azimuth_range: tuple[float, float] = (-180.0, 180.0),
        distance_range: tuple[float, float] = (2.0, 2.5),
        fov_range: tuple[float, float] = (40.0, 40.0),
        resolution: tuple[int, int] = (256, 256),
        target: Sequence[float] = (0.0, 0.0, 0.0),
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        near: float = 0.01,
        far: float = 100.0,
    ) -> Cameras:
        """B orbit cameras drawn uniformly from the given ranges (degrees, scene units)."""

        def draw(lo: float, hi: float) -> Tensor:
            u = torch.rand(
                batch, generator=generator, device=generator.device if generator else "cpu"
            )
            return (lo + (hi - lo) * u).to(device or "cpu")

        return cls.orbit(
            draw(*elevation_range),
            draw(*azimuth_range),
            draw(*distance_range),
            draw(*fov_range),
            resolution,
            target=target,
            near=near,
            far=far,
        )

    @classmethod
    def from_intrinsics_extrinsics(
        cls,
        intrinsics: Tensor,
        extrinsics: Tensor,
        resolution: tuple[int, int],
        *,
        convention: str = "opengl",
        near: float = 0.01,
        far: float = 100.0,
    ) -> Cameras:
        """Cameras from pixel intrinsics K (B,3,3) and world-to-camera extrinsics (B,4,4).

        ``convention`` names the camera axes of ``extrinsics``: ``"opengl"`` (looks down −Z,
        +Y up) or ``"opencv"`` (looks down +Z, +Y down, as COLMAP and OpenCV).
        """
        intrinsics = torch.as_tensor(intrinsics).reshape(-1, 3, 3)
        w2c = torch.as_tensor(extrinsics, dtype=intrinsics.dtype).reshape(-1, 4, 4)
        if intrinsics.shape[0] != w2c.shape[0]:
            raise RenderError("intrinsics and extrinsics must have the same batch size")
        c2w = torch.linalg.inv(w2c.double()).to(w2c.dtype)
        if convention == "opencv":
            c2w = c2w @ _GL_FROM_CV.to(c2w)
        elif convention != "opengl":
            raise RenderError(f"unknown camera convention {convention!r} (opengl or opencv)")
        focal = torch.stack([intrinsics[:, 0, 0], intrinsics[:, 1, 1]], -1)
        principal = torch.stack([intrinsics[:, 0, 2], intrinsics[:, 1, 2]], -1)
        return cls(c2w, focal, principal, tuple(resolution), near, far)

    @classmethod
    def _with_fov(cls, c2w: Tensor, fov_deg, resolution, near: float, far: float) -> Cameras:
        b = c2w.shape[0]
        h, w = resolution
        fov = _as_batch(fov_deg, b, c2w.device, c2w.dtype)
        fy = (h / 2.0) / torch.tan(torch.deg2rad(fov) / 2.0)
        focal = torch.stack([fy, fy], -1)
        principal = (
            torch.tensor([w / 2.0, h / 2.0], dtype=c2w.dtype, device=c2w.device)
            .expand(b, 2)
            .clone()
        )
        return cls(c2w, focal, principal, (h, w), near, far)

    @classmethod
    def cat(cls, cameras: Sequence[Cameras]) -> Cameras:
        """Concatenate camera batches with the same resolution and clip range."""
        first = cameras[0]
        if any(c.resolution != first.resolution for c in cameras):
            raise RenderError("cannot concatenate cameras of different resolutions")
        return cls(
            torch.cat([c.c2w for c in cameras]),
            torch.cat([c.focal for c in cameras]),
            torch.cat([c.principal for c in cameras]),
            first.resolution,
            first.near,
            first.far,
        )

    # ----------------------------------------------------------------- properties
    def __len__(self) -> int:
        return self.c2w.shape[0]

    def __getitem__(self, index) -> Cameras:
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        return Cameras(
            self.c2w[index],
            self.focal[index],
            self.principal[index],
            self.resolution,
            self.near,
            self.far,
        )

    @property
    def device(self) -> torch.device:
        return self.c2w.device

    @property
    def dtype(self) -> torch.dtype:
        return self.c2w.dtype

    @property
    def height(self) -> int:
        return self.resolution[0]

    @property
    def width(self) -> int:
        return self.resolution[1]

    def to(self, device=None, dtype=None) -> Cameras:
        """A copy on ``device`` and/or with floating ``dtype``."""
        conv = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return Cameras(
            conv(self.c2w),
            conv(self.focal),
            conv(self.principal),
            self.resolution,
            self.near,
            self.far,
        )

    def repeat_interleave(self, repeats: int) -> Cameras:
        """Each camera repeated ``repeats`` times in a row (B·repeats cameras)."""
        r = lambda t: t.repeat_interleave(repeats, dim=0)  # noqa: E731
        return Cameras(
            r(self.c2w), r(self.focal), r(self.principal), self.resolution, self.near, self.far
        )

    def with_resolution(self, resolution: tuple[int, int]) -> Cameras:
        """The same cameras rendering at another resolution (intrinsics scaled)."""
        h, w = resolution
        scale = torch.tensor(
            [w / self.width, h / self.height], dtype=self.dtype, device=self.device
        )
        return Cameras(
            self.c2w, self.focal * scale, self.principal * scale, (h, w), self.near, self.far
        )

    @property
    def eye(self) -> Tensor:
        """(B,3) camera positions in world space."""
        return self.c2w[:, :3, 3]

    @property
    def fov_y_deg(self) -> Tensor:
        """(B,) vertical field of view in degrees."""
        return torch.rad2deg(2.0 * torch.atan((self.height / 2.0) / self.focal[:, 1]))

    @property
    def distance(self) -> Tensor:
        """(B,) distance of each eye from the world origin."""
        return self.eye.norm(dim=-1)

    @property
    def elevation_deg(self) -> Tensor:
        """(B,) elevation of each eye seen from the origin, degrees (90 = above)."""
        e = self.eye
        return torch.rad2deg(torch.asin((e[:, 1] / e.norm(dim=-1).clamp_min(1e-12)).clamp(-1, 1)))

    @property
    def azimuth_deg(self) -> Tensor:
        """(B,) azimuth of each eye seen from the origin, degrees in (−180, 180]; 0 = front (+Z)."""
        e = self.eye
        return torch.rad2deg(torch.atan2(e[:, 0], e[:, 2]))

    # ----------------------------------------------------------------- matrices
    def world_to_camera(self) -> Tensor:
        """(B,4,4) extrinsics: world → camera (OpenGL axes)."""
        r = self.c2w[:, :3, :3]
        t = self.c2w[:, :3, 3:]
        w2c = torch.zeros_like(self.c2w)
        w2c[:, :3, :3] = r.transpose(1, 2)
        w2c[:, :3, 3:] = -r.transpose(1, 2) @ t
        w2c[:, 3, 3] = 1.0
        return w2c

    def extrinsics(self, convention: str = "opengl") -> Tensor:
        """(B,4,4) world-to-camera matrices in the ``opengl`` or ``opencv`` axes."""
        w2c = self.world_to_camera()
        if convention == "opencv":
            return _GL_FROM_CV.to(w2c) @ w2c
        if convention != "opengl":
            raise RenderError(f"unknown camera convention {convention!r} (opengl or opencv)")
        return w2c

    def intrinsics(self) -> Tensor:
        """(B,3,3) pixel intrinsics K = [[fx,0,cx],[0,fy,cy],[0,0,1]]."""
        k = torch.zeros(len(self), 3, 3, dtype=self.dtype, device=self.device)
        k[:, 0, 0], k[:, 1, 1] = self.focal[:, 0], self.focal[:, 1]
        k[:, 0, 2], k[:, 1, 2] = self.principal[:, 0], self.principal[:, 1]
        k[:, 2, 2] = 1.0
        return k

    def projection(self) -> Tensor:
        """(B,4,4) OpenGL projection: camera space → clip space (NDC y up, z in [−1, 1])."""
        h, w = self.resolution
        n, f = self.near, self.far
        p = torch.zeros(len(self), 4, 4, dtype=self.dtype, device=self.device)
        p[:, 0, 0] = 2.0 * self.focal[:, 0] / w
        p[:, 0, 2] = 1.0 - 2.0 * self.principal[:, 0] / w
        p[:, 1, 1] = 2.0 * self.focal[:, 1] / h
        p[:, 1, 2] = 2.0 * self.principal[:, 1] / h - 1.0
        p[:, 2, 2] = -(f + n) / (f - n)
        p[:, 2, 3] = -2.0 * f * n / (f - n)
        p[:, 3, 2] = -1.0
        return p

    def full_projection(self) -> Tensor:
        """(B,4,4) world → clip space (projection @ world_to_camera)."""
        return self.projection() @ self.world_to_camera()

    def transform_points(self, points: Tensor) -> Tensor:
        """Clip-space coordinates (B,N,4) of world points (N,3) or (B,N,3)."""
        if points.ndim == 2:
            points = points.unsqueeze(0).expand(len(self), -1, -1)
        homo = torch.cat([points, torch.ones_like(points[..., :1])], -1)
        return homo @ self.full_projection().transpose(1, 2).to(points.dtype)

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Pixel coordinates (B,N,2) as (u right, v down) and view depth (B,N) of world points."""
        if points.ndim == 2:
            points = points.unsqueeze(0).expand(len(self), -1, -1)
        w2c = self.world_to_camera().to(points.dtype)
        cam = points @ w2c[:, :3, :3].transpose(1, 2) + w2c[:, None, :3, 3]
        depth = -cam[..., 2]
        safe = depth.where(depth.abs() > 1e-12, torch.full_like(depth, 1e-12))
        u = self.focal[:, None, 0] * cam[..., 0] / safe + self.principal[:, None, 0]
        v = -self.focal[:, None, 1] * cam[..., 1] / safe + self.principal[:, None, 1]
        return torch.stack([u, v], -1), depth

    # ----------------------------------------------------------------- files
    def to_dict(self) -> dict:
        """JSON-ready: resolution, near, far, and per camera K and c2w (OpenGL) as lists."""
        return {
            "resolution": list(self.resolution),
            "near": self.near,
            "far": self.far,
            "convention": "opengl",
            "intrinsics": self.intrinsics().tolist(),
            "c2w": self.c2w.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> Cameras:
        """Inverse of :meth:`to_dict`; ``c2w`` may be in the ``opencv`` convention if named."""
        k = torch.tensor(data["intrinsics"], dtype=torch.float32)
        c2w = torch.tensor(data["c2w"], dtype=torch.float32).reshape(-1, 4, 4)
        w2c = torch.linalg.inv(c2w.double()).float()
        return cls.from_intrinsics_extrinsics(
            k,
            w2c,
            tuple(data["resolution"]),
            convention=data.get("convention", "opengl"),
            near=float(data.get("near", 0.01)),
            far=float(data.get("far", 100.0)),
        )


def fov_to_focal(fov_deg: float, size: int) -> float:
    """Focal length in pixels of a field of view ``fov_deg`` across ``size`` pixels."""
    return (size / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
