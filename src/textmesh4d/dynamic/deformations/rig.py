"""``deformation="rig"`` (Var-B of the ablation): rigid handles blended by skinning weights.

Per frame and handle a rotation (6D, ``lr_rotations``) and a translation
(``lr_translations``) held by :class:`~textmesh4d.dynamic.rig.RigDeformation`. Terms: the
smoothness of the displacements V_i − V_s along the window's chain (frames of the chain
outside the window are evaluated without gradient); no G-SR.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from textmesh4d.dynamic.deformations.base import (
    Deformation,
    canonical_vertices,
    chain_rows,
    frame_views,
    gather,
)
from textmesh4d.dynamic.rig import RigDeformation
from textmesh4d.dynamic.windows import Window
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import offset_smoothness_loss

if TYPE_CHECKING:
    from textmesh4d.dynamic.stage import DynamicStageConfig


class HandleRigDeformation(Deformation):
    """Per-frame handle motions of a skinned rig (module docstring)."""

    name = "rig"

    def __init__(
        self, mesh: Mesh, config: DynamicStageConfig, static_offsets: Tensor | None = None
    ) -> None:
        self.config = config
        self.canonical = canonical_vertices(mesh.vertices, mesh.faces, static_offsets)
        self.rig = RigDeformation(
            self.canonical,
            mesh.faces,
            config.num_frames,
            config.rig_handles,
            falloff=config.rig_falloff,
            max_influences=config.rig_influences,
        )
        """The rig; its (L,K,·) parameters hold the current values of every frame."""
        self.rotations = frame_views(self.rig.rotations)
        self.translations = frame_views(self.rig.translations)

    @property
    def num_frames(self) -> int:
        return self.rig.num_frames

    def frames(self, indices: Tensor | None = None) -> Tensor:
        idx = self.frame_indices(indices)
        return self.rig.frames_of(gather(self.rotations, idx), gather(self.translations, idx))

    def param_groups(self) -> list[dict]:
        cfg = self.config
        return [
            {"params": self.rotations, "lr": cfg.lr_rotations, "name": "rotations"},
            {"params": self.translations, "lr": cfg.lr_translations, "name": "translations"},
        ]

    def smoothness(self, window: Window, frames: Tensor) -> Tensor:
        moved = frames - self.canonical
        if bool(window.in_window.all()) and torch.equal(window.chain, window.frames):
            chain = moved
        else:
            outside = window.chain[~window.in_window]
            extra = None
            if outside.numel():
                with torch.no_grad():
                    extra = self.frames(outside) - self.canonical
            chain = chain_rows(window, moved, extra)
        return offset_smoothness_loss(chain, count=window.pairs_total)

    def state_dict(self) -> dict:
        return {"rig": self.rig.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.rig.load_state_dict(state["rig"])
