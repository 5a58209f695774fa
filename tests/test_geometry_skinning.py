"""Linear blend skinning: identity, one rigid handle, and the per-vertex formula."""

import pytest
import torch

from textmesh4d.errors import MeshError
from textmesh4d.geometry.jacobian_field import rotation_6d_to_matrix
from textmesh4d.geometry.skinning import linear_blend_skinning


def _rig(v=20, k=3, frames=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    rest = torch.randn(v, 3, generator=g, dtype=torch.float64)
    weights = torch.rand(v, k, generator=g, dtype=torch.float64)
    weights = weights / weights.sum(1, keepdim=True)
    rotations = rotation_6d_to_matrix(torch.randn(frames, k, 6, generator=g, dtype=torch.float64))
    translations = torch.randn(frames, k, 3, generator=g, dtype=torch.float64)
    return rest, weights, rotations, translations


def test_identity_transforms_give_the_rest_mesh():
    rest, weights, _, _ = _rig()
    eye = torch.eye(3, dtype=rest.dtype).expand(2, 3, 3, 3)
    out = linear_blend_skinning(rest, weights, eye, torch.zeros(2, 3, 3, dtype=rest.dtype))
    torch.testing.assert_close(out, rest.expand(2, -1, -1), rtol=0, atol=1e-15)


def test_one_handle_moves_the_mesh_rigidly():
    rest, _, rotations, translations = _rig(k=1)
    out = linear_blend_skinning(
        rest, torch.ones(len(rest), 1, dtype=rest.dtype), rotations, translations
    )
    expected = rest @ rotations[:, 0].transpose(-1, -2) + translations[:, :1]
    torch.testing.assert_close(out, expected)
    # pairwise distances kept
    torch.testing.assert_close(torch.cdist(out[1], out[1]), torch.cdist(rest, rest))


def test_matches_the_per_vertex_sum():
    rest, weights, rotations, translations = _rig()
    out = linear_blend_skinning(rest, weights, rotations, translations)
    for i in range(2):
        for v in (0, 7, 19):
            want = sum(
                weights[v, k] * (rotations[i, k] @ rest[v] + translations[i, k]) for k in range(3)
            )
            torch.testing.assert_close(out[i, v], want)


def test_shape_errors_are_mesh_errors():
    rest, weights, rotations, translations = _rig()
    with pytest.raises(MeshError, match="handles"):
        linear_blend_skinning(rest, weights, rotations[:, :2], translations)
    with pytest.raises(MeshError, match="weights"):
        linear_blend_skinning(rest, weights[:5], rotations, translations)
