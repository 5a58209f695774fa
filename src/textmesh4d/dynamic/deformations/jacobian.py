"""``deformation="jacobian"`` (the method): per-face Jacobians, Poisson, a rigid motion per frame.

Frame i is V_i = R_i(Poisson(V_s, F, J^s + ΔJ_i)) + t_i
(:class:`~textmesh4d.geometry.jacobian_field.JacobianDeformationField`, which holds the
parameters); a window's frames take one Poisson solve of W right-hand sides. Terms: G-SR
over the window's Jacobians, and the smoothness of Jacobians, rotations and translations
along the window's chain.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from textmesh4d.dynamic.deformations.base import Deformation, LossTerm, frame_views, gather
from textmesh4d.dynamic.windows import Window
from textmesh4d.geometry.jacobian_field import JacobianDeformationField
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import gsr_loss, smoothness_loss

if TYPE_CHECKING:
    from textmesh4d.dynamic.stage import DynamicStageConfig


class JacobianDeformation(Deformation):
    """Per-frame Jacobian offsets ΔJ_i, 6D rotations r_i and translations t_i (module docstring)."""

    name = "jacobian"

    def __init__(
        self, mesh: Mesh, config: DynamicStageConfig, static_offsets: Tensor | None = None
    ) -> None:
        self.config = config
        self.field = JacobianDeformationField(mesh.vertices, mesh.faces, config.num_frames)
        """The field; its (L, ...) parameters hold the current values of every frame."""
        self.field.to(mesh.vertices.device)
        if static_offsets is not None:
            with torch.no_grad():
                self.field.static_offsets.copy_(static_offsets.to(self.field.static_offsets))
        self.field.static_offsets.requires_grad_(False)
        self.offsets = frame_views(self.field.frame_offsets)
        self.rotations = frame_views(self.field.rotations)
        self.translations = frame_views(self.field.translations)
        with torch.no_grad():
            self.canonical = self.field.static_vertices().detach()

    @property
    def num_frames(self) -> int:
        return self.field.num_frames

    def jacobians(self, indices: Tensor, with_grad: Tensor | None = None) -> Tensor:
        """Ĵ_i = J^s + ΔJ_i (W,F,3,3) of frames ``indices``."""
        return self.field.static_jacobians()[None] + gather(self.offsets, indices, with_grad)

    def frames(self, indices: Tensor | None = None) -> Tensor:
        idx = self.frame_indices(indices)
        gathered = (gather(p, idx) for p in (self.offsets, self.rotations, self.translations))
        return self.field.frames_of(*gathered)

    def param_groups(self) -> list[dict]:
        cfg = self.config
        return [
            {"params": self.offsets, "lr": cfg.lr_jacobians, "name": "jacobians"},
            {"params": self.rotations, "lr": cfg.lr_rotations, "name": "rotations"},
            {"params": self.translations, "lr": cfg.lr_translations, "name": "translations"},
        ]

    def extra_terms(self, window: Window, frames: Tensor) -> list[LossTerm]:
        cfg = self.config
        if not cfg.use_gsr:
            return []
        gsr = gsr_loss(self.jacobians(window.frames), self.field.static_jacobians())
        return [LossTerm("gsr", gsr, cfg.lambda_gsr)]

    def smoothness(self, window: Window, frames: Tensor) -> Tensor:
        chain, grad = window.chain, window.in_window
        return smoothness_loss(
            self.jacobians(chain, grad),
            gather(self.translations, chain, grad),
            gather(self.rotations, chain, grad),
            count=window.pairs_total,
        )

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            self.field.load_state_dict(state["field"])
