"""Previews: MP4/GIF frames and the contact sheet equal direct renders from the documented cameras."""

from __future__ import annotations

import math

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from PIL import Image

from textmesh4d.errors import OutputExistsError
from textmesh4d.export import MeshSequence, PreviewConfig, write_all
from textmesh4d.export.preview import contact_sheet
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.primitives import grid_uv
from textmesh4d.render import Cameras, render

CFG = PreviewConfig(resolution=48, sheet_frames=3, sheet_views=2)


def waving_plane(frames: int = 4) -> MeshSequence:
    v, f, uvs, uv_faces = grid_uv(6, 4)
    r, c = torch.meshgrid(torch.arange(16), torch.arange(16), indexing="ij")
    tex = (((r // 4) + (c // 4)) % 2).float()[..., None].repeat(1, 1, 3) * 0.8 + 0.1
    out = [
        torch.stack([v[:, 0], v[:, 1], 0.3 * torch.sin(2 * v[:, 0] + 2 * math.pi * i / frames)], 1)
        for i in range(frames)
    ]
    return MeshSequence(Mesh(v, f, uvs, uv_faces, tex), torch.stack(out), fps=10.0)


def expected(seq: MeshSequence, frame: int, azimuth: float) -> np.ndarray:
    """(H,W,3) uint8: the frame rendered from the camera the previews document: an orbit
    camera at the preview elevation around the center of all frames' bounding box, at the
    distance where their bounding sphere fits the field of view, times the margin."""
    lo, hi = seq.frames.amin((0, 1)), seq.frames.amax((0, 1))
    center = (lo + hi) / 2
    radius = float((seq.frames - center).norm(dim=-1).max())
    distance = CFG.margin * radius / math.sin(math.radians(CFG.fov_deg) / 2)
    cam = Cameras.orbit(
        CFG.elevation_deg, azimuth, distance, CFG.fov_deg, (CFG.resolution,) * 2, target=center,
        near=distance - 2 * radius, far=distance + 2 * radius,
    )  # fmt: skip
    m = seq.mesh
    out = render(
        seq.frames[frame : frame + 1],
        m.faces,
        cam,
        uvs=m.uvs,
        uv_faces=m.uv_faces,
        texture=m.texture,
        background=(1.0, 1.0, 1.0),
        shading="lambert",
    )
    return (out.rgb[0].clamp(0, 1) * 255).round().to(torch.uint8).numpy()


def test_contact_sheet_tiles_are_the_documented_views():
    seq = waving_plane(frames=5)
    sheet = contact_sheet(seq, CFG)
    n = CFG.resolution
    assert sheet.shape == (3 * n, 2 * n, 3)
    for row, frame in enumerate([0, 2, 4]):  # evenly spaced, first and last included
        for col, azimuth in enumerate([0.0, 180.0]):
            tile = sheet[row * n : (row + 1) * n, col * n : (col + 1) * n]
            np.testing.assert_array_equal(tile, expected(seq, frame, azimuth))
    # the bounding sphere fits: nothing but background on the border
    assert (sheet[[0, -1]] == 255).all() and (sheet[:, [0, -1]] == 255).all()


def test_mp4_and_gif_play_the_orbit(tmp_path):
    seq = waving_plane(frames=4)
    paths = write_all(seq, tmp_path, formats=("mp4", "gif"), preview=CFG)
    want = [expected(seq, i, 360.0 * i / 4) for i in range(4)]
    reader = imageio.get_reader(paths["mp4"], format="FFMPEG")
    assert reader.get_meta_data()["fps"] == pytest.approx(10.0)
    video = [frame for frame in reader]
    reader.close()
    assert len(video) == 4 and video[0].shape == (48, 48, 3)
    for got, ref in zip(video, want):  # lossy H.264: close on average
        assert np.abs(got.astype(float) - ref).mean() < 6.0
    assert (
        np.abs(video[0].astype(float) - want[1]).mean()
        > 2 * np.abs(video[0].astype(float) - want[0]).mean()
    )
    with Image.open(paths["gif"]) as gif:
        assert gif.n_frames == 4 and gif.info["duration"] == 100 and gif.info["loop"] == 0
        for i, ref in enumerate(want):
            gif.seek(i)
            assert np.abs(np.asarray(gif.convert("RGB"), float) - ref).mean() < 3.0
    with pytest.raises(OutputExistsError):
        write_all(seq, tmp_path, formats=("gif",), preview=CFG)
