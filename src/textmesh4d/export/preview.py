"""Previews of a 4D mesh rendered with the project's rasterizer: MP4, GIF, contact sheet.

The videos follow an orbiting camera (``turns`` full turns over the clip, starting at the
front, azimuth 0); the contact sheet is a grid of frames (rows, evenly spaced in time)
× views (columns, evenly spaced in azimuth). Cameras frame the bounding sphere of all
frames, so nothing leaves the picture while the mesh moves.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from textmesh4d.config import param
from textmesh4d.errors import ExportError
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.fileio import atomic_path, check_writable, write_bytes
from textmesh4d.render import Cameras, render


@dataclass
class PreviewConfig:
    """How previews are rendered."""

    resolution: int = param(256, ge=16, le=4096)
    """Image height and width in pixels (multiples of 16 suit the MP4 encoder)."""
    elevation_deg: float = param(15.0, ge=-89.0, le=89.0)
    """Camera elevation above the horizontal plane through the mesh's center."""
    fov_deg: float = param(40.0, gt=1.0, lt=179.0)
    """Vertical field of view."""
    margin: float = param(1.1, ge=1.0)
    """Camera distance as a multiple of the one at which the bounding sphere just fits."""
    turns: float = 1.0
    """Full camera turns around the mesh over the video (0: a fixed camera)."""
    sheet_frames: int = param(6, ge=1)
    """Rows of the contact sheet: frames evenly spaced from the first to the last."""
    sheet_views: int = param(4, ge=1)
    """Columns of the contact sheet: views evenly spaced in azimuth."""
    background: float = param(1.0, ge=0.0, le=1.0)
    """Gray level behind the mesh (1 = white)."""
    batch: int = param(8, ge=1)
    """Images rendered per rasterizer call (memory against speed)."""
    quality: int = param(8, ge=1, le=10)
    """MP4 quality on imageio-ffmpeg's scale (10 best)."""
    progress: bool = True
    """Show a progress bar while rendering long previews."""


def _framing(sequence: MeshSequence) -> tuple[torch.Tensor, float]:
    """Center (3,) and radius of a sphere holding every frame, in the sequence's units."""
    frames = sequence.frames.detach()
    lo = frames.amin(dim=(0, 1))
    hi = frames.amax(dim=(0, 1))
    center = (lo + hi) / 2
    radius = max(float(max(((f - center).norm(dim=-1).max() for f in frames), default=0.0)), 1e-6)
    return center, radius


def _cameras(sequence: MeshSequence, azimuths: Sequence[float], cfg: PreviewConfig) -> Cameras:
    center, radius = _framing(sequence)
    half = math.radians(cfg.fov_deg) / 2
    distance = cfg.margin * radius / math.sin(half)
    device, dtype = sequence.frames.device, sequence.frames.dtype
    return Cameras.orbit(
        torch.full((len(azimuths),), cfg.elevation_deg, device=device, dtype=dtype),
        torch.as_tensor(list(azimuths), device=device, dtype=dtype),
        distance,
        cfg.fov_deg,
        (cfg.resolution, cfg.resolution),
        target=center.to(dtype),
        near=max(distance - 2 * radius, distance * 1e-3),
        far=distance + 2 * radius,
    )


def _render(
    sequence: MeshSequence, frame_ids: Sequence[int], cameras: Cameras, cfg: PreviewConfig
) -> np.ndarray:
    """(B,H,W,3) uint8 images of frames ``frame_ids`` seen by ``cameras`` (one each)."""
    mesh = sequence.mesh
    device = sequence.frames.device
    on = lambda t: None if t is None else t.to(device)  # noqa: E731
    with torch.no_grad():
        out = render(
            sequence.frames[list(frame_ids)],
            mesh.faces.to(device),
            cameras,
            uvs=on(mesh.uvs),
            uv_faces=on(mesh.uv_faces),
            texture=on(mesh.texture),
            vertex_colors=on(mesh.vertex_colors),
            background=(cfg.background,) * 3,
            shading="lambert",
        )
    return (out.rgb.float().clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()


def orbit_frames(
    sequence: MeshSequence, config: PreviewConfig | None = None
) -> Iterator[np.ndarray]:
    """Each frame of the sequence as an (H,W,3) uint8 image from the orbiting camera."""
    cfg = config or PreviewConfig()
    length = sequence.num_frames
    azimuths = [360.0 * cfg.turns * i / length for i in range(length)]
    cameras = _cameras(sequence, azimuths, cfg)
    for start in tqdm(
        range(0, length, cfg.batch),
        desc="preview",
        unit="batch",
        leave=False,
        disable=not cfg.progress or length <= cfg.batch,
    ):
        ids = list(range(start, min(start + cfg.batch, length)))
        yield from _render(sequence, ids, cameras[ids[0] : ids[-1] + 1], cfg)


def write_videos(
    sequence: MeshSequence,
    paths: Sequence[str | Path],
    *,
    config: PreviewConfig | None = None,
    force: bool = False,
) -> list[Path]:
    """Write the orbit preview to each of ``paths`` (.mp4 or .gif) from one rendering pass."""
    import imageio.v2 as imageio
    from PIL import Image

    paths = [Path(p) for p in paths]
    for path in paths:
        if path.suffix.lower() not in (".mp4", ".gif"):
            raise ExportError(f"{path}: a preview video must end in .mp4 or .gif")
        check_writable(path, force)
    gif_frames: dict[Path, list] = {p: [] for p in paths if p.suffix.lower() == ".gif"}
    with contextlib.ExitStack() as stack:
        temps = {p: stack.enter_context(atomic_path(p)) for p in paths}
        writers = [
            stack.enter_context(
                imageio.get_writer(
                    temps[p], format="FFMPEG", fps=sequence.fps, codec="libx264", pixelformat="yuv420p",
                    quality=(config or PreviewConfig()).quality, macro_block_size=16, ffmpeg_log_level="error",
                )
            )
            for p in paths
            if p not in gif_frames
        ]  # fmt: skip
        for image in orbit_frames(sequence, config):
            for writer in writers:
                writer.append_data(image)
            for frames in gif_frames.values():
                frames.append(
                    Image.fromarray(image).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
                )
        for path, frames in gif_frames.items():
            # GIF delays are in whole centiseconds
            delay = max(2, round(100.0 / sequence.fps)) * 10
            frames[0].save(
                temps[path],
                format="GIF",
                save_all=True,
                append_images=frames[1:],
                duration=delay,
                loop=0,
            )
        for writer in writers:
            writer.close()
    return paths


def contact_sheet(sequence: MeshSequence, config: PreviewConfig | None = None) -> np.ndarray:
    """(rows·H, cols·W, 3) uint8 grid: frames evenly spaced in time × views around the mesh."""
    cfg = config or PreviewConfig()
    length = sequence.num_frames
    rows = sorted({round(x) for x in np.linspace(0, length - 1, min(cfg.sheet_frames, length))})
    azimuths = [360.0 * k / cfg.sheet_views for k in range(cfg.sheet_views)]
    cameras = _cameras(sequence, azimuths, cfg)
    lines = []
    for i in rows:
        views = [
            _render(sequence, [i] * len(part), cameras[part[0] : part[-1] + 1], cfg)
            for part in np.array_split(
                np.arange(cfg.sheet_views), math.ceil(cfg.sheet_views / cfg.batch)
            )
        ]
        lines.append(np.concatenate([v for batch in views for v in batch], axis=1))
    return np.concatenate(lines, axis=0)


def write_contact_sheet(
    sequence: MeshSequence,
    path: str | Path,
    *,
    config: PreviewConfig | None = None,
    force: bool = False,
) -> Path:
    """Write :func:`contact_sheet` as a PNG at ``path`` (atomic)."""
    from PIL import Image

    path = check_writable(path, force)
    buf = io.BytesIO()
    Image.fromarray(contact_sheet(sequence, config)).save(buf, format="PNG")
    return write_bytes(path, buf.getvalue())
