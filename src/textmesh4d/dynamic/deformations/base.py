"""The interface of the dynamic stage's deformations: frames of given indices, parameters, state.

A deformation maps its per-frame parameters to vertex positions of any frames the stage
asks for (:meth:`Deformation.frames`), names the Adam parameter groups with their learning
rates (:meth:`Deformation.param_groups`), evaluates the temporal smoothness over a chain
of frames (:meth:`Deformation.smoothness`) and the terms only it has (G-SR for Jacobians,
:meth:`Deformation.extra_terms`), and saves and restores its parameters.

**Per-frame parameters.** Every per-frame parameter tensor (L, ...) of a deformation is
held with ``requires_grad=False`` and handed to Adam as L leaf *views*, one per frame
(:func:`frame_views`); the stage stacks the views of a window's frames. A frame outside
the window gets no gradient (``grad`` stays None), and Adam skips a parameter without a
gradient: its value, its moments and its step count stay exactly as they were (a
zero-but-present gradient would still move it through the stale first moment, and decay
its moments). Each frame thus runs its own Adam, whose bias correction counts the steps
that frame took part in. Adam's arithmetic is elementwise, so when every window holds
all L frames the updates equal those of one (L, ...) tensor bit for bit. The views share
the storage of the (L, ...) tensor, which therefore always holds the current values.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor

from textmesh4d.dynamic.windows import Window
from textmesh4d.errors import ConfigError


@dataclass
class LossTerm:
    """One term of the stage's loss: ``weight · value`` enters the total."""

    name: str
    """Its name in :attr:`~textmesh4d.dynamic.stage.DynamicResult.history`
    (one of :data:`~textmesh4d.dynamic.stage.LOSS_TERMS`)."""
    value: Tensor
    """The unweighted scalar."""
    weight: float
    """Its weight (1 for the guidance, λ1..λ4 for the regularizers)."""


def frame_views(values: Tensor) -> list[Tensor]:
    """``values (L, ...)``, switched to ``requires_grad=False``, as L leaf views that require grad.

    In-place updates of a view (Adam's) write into ``values``; see the module docstring.
    """
    values.requires_grad_(False)
    return [values[i].requires_grad_(True) for i in range(values.shape[0])]


def gather(views: list[Tensor], indices: Tensor, with_grad: Tensor | None = None) -> Tensor:
    """The views of ``indices (C,)`` stacked to (C, ...); entries where ``with_grad`` is False detached."""
    rows = indices.tolist()
    if with_grad is None:
        return torch.stack([views[i] for i in rows])
    keep = with_grad.tolist()
    return torch.stack([views[i] if k else views[i].detach() for i, k in zip(rows, keep)])


class Deformation(abc.ABC):
    """Per-frame parameters that move a canonical mesh (module docstring)."""

    name: str = ""
    """The value of ``DynamicStageConfig.deformation`` that builds it."""

    canonical: Tensor
    """(V,3) the canonical vertices V_s the frames deform (constant)."""

    @property
    @abc.abstractmethod
    def num_frames(self) -> int:
        """L, the frames it holds parameters for."""

    @abc.abstractmethod
    def frames(self, indices: Tensor | None = None) -> Tensor:
        """Vertices (W,V,3) of frames ``indices (W,)`` (all L when None), differentiable."""

    def frame_indices(self, indices: Tensor | None) -> Tensor:
        """``indices``, or all L frames' (L,) when None (what :meth:`frames` takes)."""
        return torch.arange(self.num_frames) if indices is None else indices

    @abc.abstractmethod
    def param_groups(self) -> list[dict]:
        """Adam groups ``{"params": [per-frame views...], "lr": ..., "name": ...}``."""

    @abc.abstractmethod
    def smoothness(self, window: Window, frames: Tensor) -> Tensor:
        """Temporal smoothness over ``window.chain``; ``frames (W,V,3)`` are the window's.

        Frames of the chain outside the window enter as constants.
        """

    def extra_terms(self, window: Window, frames: Tensor) -> list[LossTerm]:
        """Terms only this deformation has (G-SR for Jacobians), before the smoothness."""
        return []

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """Its parameters (and buffers), for :meth:`load_state_dict`."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned (in place: the views stay valid)."""


def chain_rows(window: Window, inside: Tensor, outside: Tensor | None) -> Tensor:
    """Per-frame values (C, ...) along ``window.chain``.

    ``inside (W, ...)`` holds the window's frames (in ``window.frames`` order), ``outside
    (K, ...)`` the chain's other entries in chain order (K = 0: None).
    """
    rows, k = [], 0
    for pos in window.position.tolist():
        if pos >= 0:
            rows.append(inside[pos])
        else:
            rows.append(outside[k])
            k += 1
    return torch.stack(rows)


def canonical_vertices(vertices: Tensor, faces: Tensor, static_offsets: Tensor | None) -> Tensor:
    """V_s (V,3): ``vertices``, or the Poisson solution of J^s = I + ΔJ_s when given."""
    if static_offsets is None:
        return vertices.detach().clone()
    from textmesh4d.geometry.poisson import PoissonSolver

    eye = torch.eye(3, dtype=vertices.dtype, device=vertices.device)
    solver = PoissonSolver(vertices, faces)
    return solver.solve(eye + static_offsets.to(vertices)).detach()


def per_frame_optimizer_state(state: dict, optimizer: torch.optim.Optimizer) -> dict:
    """``state`` (an Adam state dict) in the parameter layout of ``optimizer``.

    A state saved before the parameters were handed to Adam per frame holds one (L, ...)
    tensor per group; its moments are split into the L per-frame entries, each with the
    group's step count. A state of the same layout is returned unchanged.
    """
    old_groups, new_groups = state["param_groups"], optimizer.param_groups
    if [len(g["params"]) for g in old_groups] == [len(g["params"]) for g in new_groups]:
        return state
    if len(old_groups) != len(new_groups):
        raise ConfigError("the checkpoint's optimizer state does not fit this dynamic stage")
    out_state: dict = {}
    out_groups: list[dict] = []
    next_id = 0
    for old, new in zip(old_groups, new_groups):
        ids = list(range(next_id, next_id + len(new["params"])))
        next_id += len(ids)
        out_groups.append({k: v for k, v in old.items() if k != "params"} | {"params": ids})
        if len(old["params"]) == len(ids):
            out_state |= {
                i: state["state"][o] for o, i in zip(old["params"], ids) if o in state["state"]
            }
        elif len(old["params"]) == 1:
            whole = state["state"].get(old["params"][0])
            for k, i in enumerate(ids if whole else []):
                out_state[i] = {
                    name: (v[k].clone() if v.ndim else v.clone()) if torch.is_tensor(v) else v
                    for name, v in whole.items()
                }
        else:
            raise ConfigError("the checkpoint's optimizer state does not fit this dynamic stage")
    return {"state": out_state, "param_groups": out_groups}
