"""Reference guidance: rendered videos compared with target videos seen from the same cameras.

The targets are N views × L frames of RGB (and, when known, alpha coverage), each view
with its camera. They come from a known 4D mesh rendered with the project's renderer
(:meth:`ReferenceGuidance.from_sequence`) or from a folder of images with a cameras file
(:meth:`ReferenceGuidance.from_folder`, format below). The guidance proposes which of its
views to render (:meth:`~ReferenceGuidance.propose_cameras`) and scores the renders by

    loss = rgb_weight · c · Σ ℓ(rendered − target) + mask_weight · c · Σ (alpha − target_alpha)²

with ℓ = |·| (``l1``) or (·)² (``l2``) per element and ``c`` the reduction's factor:
``1/B`` for ``reduction="sum"`` (sums over each video, averaged over the B videos — the
scale of score distillation's surrogate loss, for which the stage's regularizer weights
are set) or ``1/n`` for ``"mean"`` (n the number of elements).

**Gradient noise.** With ``noise_sigma = σ > 0`` the gradient that reaches the rendered
RGB frames gets ``σ·c·ε`` added, ε a zero-mean Gaussian field of standard deviation 1 at
every pixel and channel, drawn anew for every image and step from the guidance's own
seeded generator. σ is therefore measured against the derivative of the per-element
loss: for ``l2`` that derivative is 2·residual, so σ = 0.2 is as strong as a residual of
0.1. ``noise`` picks ε's spatial structure (:mod:`textmesh4d.guidance.noise`): ``pixel``
(independent per pixel and channel, the default), ``latent`` (drawn on a 4-channel grid
at 1/8 of the render resolution, mixed to RGB by a fixed random 1×1 matrix and upsampled
bilinearly, like score distillation's gradient decoded from a latent) or
``low-frequency`` (the same at 1/32). It stands in for the noisy, spatially
inconsistent gradient of score distillation; the loss value itself is unchanged.

**Folder format** (what :meth:`from_folder` reads and :meth:`save` writes)::

    REFERENCE_DIR/
      cameras.json
      view00_frame0000.png  view00_frame0001.png  ...  view{v:02d}_frame{i:04d}.png

Views v = 0..N−1 in the order of ``cameras.json``, frames i = 0..L−1, every (v, i) present,
all images of one size. RGBA images give the alpha targets (the mask loss), composited
over ``background`` for the RGB target; RGB images give no mask. ``cameras.json`` is either
the layout of :meth:`Cameras.to_dict` (``resolution`` [H, W], ``intrinsics`` N×3×3 in
pixels, ``c2w`` N×4×4 camera-to-world, ``convention`` ``opengl`` or ``opencv``, optional
``near``/``far``) or orbit angles: ``{"resolution": [H, W], "views": [{"elevation": e,
"azimuth": a, "distance": d, "fov": f}, ...], "target": [x, y, z]}`` (degrees, the
orbit convention of :mod:`textmesh4d.render.camera`). When the images' size differs from
``resolution`` the intrinsics are scaled to the images.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from textmesh4d.config import param
from textmesh4d.errors import ReferenceDataError, RenderError
from textmesh4d.fileio import atomic_dir, write_json
from textmesh4d.guidance.base import CameraProposal, Guidance, GuidanceInput, GuidanceOutput
from textmesh4d.guidance.noise import NoiseKind, gradient_noise, mixing_matrix
from textmesh4d.render.camera import Cameras

CAMERAS_FILE = "cameras.json"
"""Name of the cameras file in a reference folder."""
_IMAGE_NAME = re.compile(r"^view(\d+)_frame(\d+)\.png$")


@dataclass
class ReferenceGuidanceConfig:
    """How reference frames are compared with renders."""

    loss: Literal["l1", "l2"] = "l2"
    """Photometric loss on RGB: absolute (l1) or squared (l2) difference, averaged."""
    reduction: Literal["sum", "mean"] = "sum"
    """How the per-element losses combine: ``sum`` over each video's elements, averaged over
    the B videos (the scale of score distillation's surrogate loss, which the stage's
    regularizer weights are set for), or ``mean`` over every element."""
    rgb_weight: float = param(1.0, ge=0)
    """Weight of the RGB term."""
    mask_weight: float = param(1.0, ge=0)
    """Weight of the mask term, the mean squared difference of rendered and target alpha
    (used only when both are known)."""
    noise_sigma: float = param(0.0, ge=0)
    """Scale σ of the Gaussian noise added to the gradient w.r.t. the rendered frames
    (module docstring); 0 turns it off."""
    noise: NoiseKind = "pixel"
    """Spatial structure of that noise, each with per-pixel std σ: ``pixel`` (independent
    per pixel and channel), ``latent`` (4-channel grid at 1/8 of the resolution, 1×1
    mixing, bilinear upsampling) or ``low-frequency`` (grid at 1/32)."""
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """RGB behind the object: RGBA targets are composited over it, and renders scored
    against these targets must use the same background."""
    seed: int = 0
    """Seed of the gradient noise and of the view draws when no generator is given."""


class _GradientNoise(torch.autograd.Function):
    """Identity forward; backward adds ``scale·ε`` to the gradient, ε of unit per-element std."""

    @staticmethod
    def forward(ctx, x: Tensor, scale: float, generator, kind: str, mixing) -> Tensor:
        ctx.scale, ctx.generator, ctx.kind, ctx.mixing = scale, generator, kind, mixing
        return x.clone()

    @staticmethod
    def backward(ctx, grad: Tensor):
        noise = gradient_noise(
            tuple(grad.shape), ctx.kind, ctx.generator, ctx.mixing,
            dtype=grad.dtype, device=grad.device,
        )  # fmt: skip
        return grad + ctx.scale * noise, None, None, None, None


def add_gradient_noise(
    x: Tensor,
    scale: float,
    generator: torch.Generator,
    kind: str = "pixel",
    mixing: Tensor | None = None,
) -> Tensor:
    """``x`` unchanged in value; its gradient gets ``scale·ε`` (``generator``'s draws).

    ε per :func:`textmesh4d.guidance.noise.gradient_noise`: ``pixel`` is N(0,1) per
    element; ``latent`` and ``low-frequency`` need ``x: (..., H, W, 3)`` and ``mixing``.
    """
    return _GradientNoise.apply(x, float(scale), generator, kind, mixing)


class ReferenceGuidance(Guidance):
    """Scores rendered videos against target videos of the same cameras (module docstring)."""

    modality = "video"

    def __init__(
        self,
        targets: Tensor,
        cameras: Cameras,
        alpha: Tensor | None = None,
        config: ReferenceGuidanceConfig | None = None,
    ) -> None:
        """``targets: (N,L,H,W,3)`` RGB in [0,1] seen from ``cameras`` (N); ``alpha: (N,L,H,W,1)`` or None."""
        self.config = config or ReferenceGuidanceConfig()
        if targets.ndim != 5 or targets.shape[-1] != 3:
            raise ReferenceDataError(f"targets must be (N,L,H,W,3), got {tuple(targets.shape)}")
        if len(cameras) != targets.shape[0]:
            raise ReferenceDataError(f"{targets.shape[0]} target views but {len(cameras)} cameras")
        if alpha is not None and alpha.shape != targets.shape[:-1] + (1,):
            raise ReferenceDataError(
                f"alpha must be (N,L,H,W,1) = {tuple(targets.shape[:-1]) + (1,)}, got {tuple(alpha.shape)}"
            )
        if not bool(torch.isfinite(targets).all()):
            raise ReferenceDataError("targets contain NaN or infinite values")
        self.targets = targets
        """(N,L,H,W,3) target RGB."""
        self.alpha = alpha
        """(N,L,H,W,1) target coverage, or None."""
        self.cameras = cameras
        """The N cameras of the targets."""
        self._generators: dict[str, torch.Generator] = {}

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_sequence(
        cls,
        frames: Tensor,
        faces: Tensor,
        cameras: Cameras,
        *,
        uvs: Tensor | None = None,
        uv_faces: Tensor | None = None,
        texture: Tensor | None = None,
        vertex_colors: Tensor | None = None,
        shading: str = "albedo",
        config: ReferenceGuidanceConfig | None = None,
    ) -> ReferenceGuidance:
        """Targets rendered from a known 4D mesh: ``frames (L,V,3)``, ``faces (F,3)``, N ``cameras``.

        Rendered with :func:`textmesh4d.render.render` over ``config.background``; the
        targets keep the renderer's alpha for the mask loss.
        """
        from textmesh4d.render import render

        config = config or ReferenceGuidanceConfig()
        n, length = len(cameras), frames.shape[0]
        rgb, alpha = [], []
        with torch.no_grad():
            for view in range(n):  # one view at a time bounds the memory to L images
                out = render(
                    frames,
                    faces,
                    cameras[view].repeat_interleave(length),
                    vertex_colors=vertex_colors,
                    uvs=uvs,
                    uv_faces=uv_faces,
                    texture=texture,
                    background=config.background,
                    shading=shading,
                )
                rgb.append(out.rgb)
                alpha.append(out.alpha)
        return cls(torch.stack(rgb), cameras, torch.stack(alpha), config)

    @classmethod
    def from_folder(
        cls, folder: str | Path, config: ReferenceGuidanceConfig | None = None
    ) -> ReferenceGuidance:
        """Targets and cameras read from a reference folder (format in the module docstring)."""
        from PIL import Image

        config = config or ReferenceGuidanceConfig()
        folder = Path(folder)
        if not folder.is_dir():
            raise ReferenceDataError(f"reference folder {folder} does not exist or is not a folder")
        cameras = read_cameras(folder / CAMERAS_FILE)
        found: dict[tuple[int, int], Path] = {}
        for path in folder.iterdir():
            match = _IMAGE_NAME.match(path.name)
            if match:
                found[(int(match.group(1)), int(match.group(2)))] = path
        if not found:
            raise ReferenceDataError(f"no images named view<v>_frame<i>.png in {folder}")
        num_views = len(cameras)
        length = 1 + max(i for _, i in found)
        extra = sorted(v for v, _ in found if v >= num_views)
        if extra:
            raise ReferenceDataError(
                f"image of view {extra[0]} but {CAMERAS_FILE} has only {num_views} cameras"
            )
        missing = [(v, i) for v in range(num_views) for i in range(length) if (v, i) not in found]
        if missing:
            v, i = missing[0]
            raise ReferenceDataError(
                f"{len(missing)} reference images missing, first view{v:02d}_frame{i:04d}.png"
            )
        rgb = np.empty((num_views, length), dtype=object)
        has_alpha, size = None, None
        for (v, i), path in found.items():
            try:
                with Image.open(path) as img:
                    img.load()
                    mode_alpha = img.mode in ("RGBA", "LA") or "transparency" in img.info
                    arr = (
                        np.asarray(img.convert("RGBA" if mode_alpha else "RGB"), dtype=np.float32)
                        / 255.0
                    )
            except OSError as exc:
                raise ReferenceDataError(f"cannot read {path.name}: {exc}") from None
            if size is None:
                size, has_alpha = arr.shape[:2], mode_alpha
            if arr.shape[:2] != size:
                raise ReferenceDataError(
                    f"{path.name} is {arr.shape[1]}x{arr.shape[0]}, others {size[1]}x{size[0]}"
                )
            if mode_alpha != has_alpha:
                raise ReferenceDataError(f"{path.name}: some images have alpha and some do not")
            rgb[v, i] = arr
        stack = torch.from_numpy(np.stack([np.stack(list(row)) for row in rgb]))  # (N,L,H,W,C)
        alpha = None
        if has_alpha:
            alpha = stack[..., 3:]
            bg = torch.tensor(config.background, dtype=stack.dtype)
            stack = stack[..., :3] * alpha + bg * (1.0 - alpha)
        if cameras.resolution != tuple(size):
            cameras = cameras.with_resolution(tuple(size))
        return cls(stack.contiguous(), cameras, alpha, config)

    def save(self, folder: str | Path, force: bool = False) -> Path:
        """Write the targets as a reference folder (RGBA PNGs when alpha is known) and cameras.json."""
        from PIL import Image

        with atomic_dir(folder, force=force) as tmp:
            rgb = self.targets
            if self.alpha is not None:
                # un-composite from the background so that from_folder gives back the same targets
                bg = torch.tensor(self.config.background, dtype=rgb.dtype, device=rgb.device)
                a = self.alpha
                color = torch.where(a > 0, (rgb - bg * (1 - a)) / a.clamp_min(1e-6), rgb).clamp(
                    0, 1
                )
                rgb = torch.cat([color, a], -1)
            data = (rgb.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()
            for v in range(data.shape[0]):
                for i in range(data.shape[1]):
                    Image.fromarray(data[v, i]).save(tmp / f"view{v:02d}_frame{i:04d}.png")
            write_json(tmp / CAMERAS_FILE, self.cameras.to_dict())
        return Path(folder)

    # ------------------------------------------------------------------ properties
    @property
    def num_views(self) -> int:
        return int(self.targets.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.targets.shape[1])

    @property
    def resolution(self) -> tuple[int, int]:
        return (int(self.targets.shape[2]), int(self.targets.shape[3]))

    # ------------------------------------------------------------------ Guidance
    def propose_cameras(
        self, step: int, batch: int, generator: torch.Generator | None = None
    ) -> CameraProposal:
        """``batch`` of the target views, drawn without replacement while ``batch ≤ N``."""
        gen = generator or self._generator(torch.device("cpu"))
        device = gen.device
        if batch <= self.num_views:
            ids = torch.randperm(self.num_views, generator=gen, device=device)[:batch]
        else:
            ids = torch.randint(self.num_views, (batch,), generator=gen, device=device)
        ids = ids.cpu()
        return CameraProposal(cameras=self.cameras[ids], view_ids=ids)

    def __call__(self, inputs: GuidanceInput) -> GuidanceOutput:
        frames = inputs.frames
        if frames.ndim != 5 or frames.shape[-1] != 3:
            raise ReferenceDataError(f"frames must be (B,L,H,W,3), got {tuple(frames.shape)}")
        b, length, h, w, _ = frames.shape
        view_ids = inputs.view_ids
        if view_ids is None:
            if b != self.num_views:
                raise ReferenceDataError(
                    f"{b} videos without view_ids for {self.num_views} reference views"
                )
            view_ids = torch.arange(b)
        frame_ids = torch.arange(length) if inputs.frame_ids is None else inputs.frame_ids
        view_ids, frame_ids = view_ids.long().cpu(), frame_ids.long().cpu()
        if int(frame_ids.max()) >= self.num_frames or int(view_ids.max()) >= self.num_views:
            raise ReferenceDataError(
                f"asked for view {int(view_ids.max())}, frame {int(frame_ids.max())} of "
                f"{self.num_views} views × {self.num_frames} frames"
            )
        # one gather of the B×W images: a window of a long reference copies only its frames
        pick = (view_ids[:, None], frame_ids[None, :])
        target = self._resized(self.targets[pick], (h, w)).to(frames)
        cfg = self.config
        # d loss / d (per-element loss): 1/B for "sum", 1/(number of elements) for "mean"
        norm = 1.0 / (b if cfg.reduction == "sum" else frames.numel())
        if cfg.noise_sigma > 0:
            # the fixed 1×1 latent-to-RGB mixing comes from the seed alone, not the generator
            mixing = None if cfg.noise == "pixel" else mixing_matrix(cfg.seed)
            frames = add_gradient_noise(
                frames, cfg.noise_sigma * norm, self._generator(frames.device), cfg.noise, mixing
            )
        diff = frames - target
        rgb = (diff.abs() if cfg.loss == "l1" else diff * diff).sum() * norm
        loss = cfg.rgb_weight * rgb
        logs = {"rgb": float(rgb.detach())}
        if self.alpha is not None and inputs.alpha is not None and cfg.mask_weight > 0:
            target_alpha = self._resized(self.alpha[pick], (h, w)).to(inputs.alpha)
            alpha_norm = 1.0 / (b if cfg.reduction == "sum" else inputs.alpha.numel())
            mask = ((inputs.alpha - target_alpha) ** 2).sum() * alpha_norm
            loss = loss + cfg.mask_weight * mask
            logs["mask"] = float(mask.detach())
        return GuidanceOutput(loss=loss, logs=logs)

    def describe(self) -> dict:
        return {
            **super().describe(),
            "views": self.num_views,
            "frames": self.num_frames,
            "resolution": list(self.resolution),
            "loss": self.config.loss,
            "noise_sigma": self.config.noise_sigma,
            "noise": self.config.noise,
        }

    # ------------------------------------------------------------------ helpers
    def _generator(self, device: torch.device) -> torch.Generator:
        """The guidance's own generator on ``device`` (seeded once per device)."""
        key = str(device)
        if key not in self._generators:
            self._generators[key] = torch.Generator(device=device).manual_seed(self.config.seed)
        return self._generators[key]

    @staticmethod
    def _resized(images: Tensor, size: tuple[int, int]) -> Tensor:
        """(B,L,H,W,C) images resized to ``size`` (area-averaged down, bilinear up)."""
        if tuple(images.shape[2:4]) == tuple(size):
            return images
        b, length, h, w, c = images.shape
        flat = images.reshape(b * length, h, w, c).permute(0, 3, 1, 2)
        mode = "area" if size[0] <= h and size[1] <= w else "bilinear"
        kwargs = {} if mode == "area" else {"align_corners": False}
        out = F.interpolate(flat, size=size, mode=mode, **kwargs)
        return out.permute(0, 2, 3, 1).reshape(b, length, size[0], size[1], c)


def read_cameras(path: str | Path) -> Cameras:
    """Cameras from a reference folder's cameras.json (either layout in the module docstring)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReferenceDataError(
            f"{path} is missing (the reference folder needs a {CAMERAS_FILE})"
        ) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ReferenceDataError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict) or "resolution" not in data:
        raise ReferenceDataError(f"{path.name} needs a 'resolution' [H, W] entry")
    try:
        resolution = (int(data["resolution"][0]), int(data["resolution"][1]))
        if "views" in data:
            views = data["views"]
            if not views:
                raise ReferenceDataError(f"{path.name} lists no views")
            return Cameras.orbit(
                torch.tensor([float(v["elevation"]) for v in views]),
                torch.tensor([float(v["azimuth"]) for v in views]),
                torch.tensor([float(v.get("distance", 2.0)) for v in views]),
                torch.tensor([float(v.get("fov", 40.0)) for v in views]),
                resolution,
                target=tuple(float(x) for x in data.get("target", (0.0, 0.0, 0.0))),
                near=float(data.get("near", 0.01)),
                far=float(data.get("far", 100.0)),
            )
        if "intrinsics" in data and "c2w" in data:
            return Cameras.from_dict(data)
    except ReferenceDataError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, RuntimeError, RenderError) as exc:
        raise ReferenceDataError(f"{path.name} is malformed: {exc}") from None
    raise ReferenceDataError(
        f"{path.name} needs either 'views' (orbit angles) or 'intrinsics' and 'c2w'"
    )
