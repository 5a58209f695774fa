"""The Guidance interface: anything that scores rendered images or videos.

A stage renders frames, hands them to the guidance it holds, and back-propagates the
returned loss; it does not know whether the guidance is score distillation from a
diffusion model or a comparison with reference frames. Images are videos of one frame
(L = 1).

A guidance may also propose the cameras to render from (reference guidance knows the
views its targets were taken from); score distillation proposes none, and the stage
samples orbit cameras itself.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import torch
from torch import Tensor

from textmesh4d.render.camera import Cameras


@dataclass
class GuidanceInput:
    """What a stage hands a guidance at one optimization step."""

    frames: Tensor
    """Rendered RGB in [0, 1], (B, L, H, W, 3): B videos of L frames (L = 1: images)."""
    cameras: Cameras
    """The B cameras the videos were rendered from (one camera per video)."""
    step: int
    """The current optimization step, 0-based (drives timestep and other schedules)."""
    max_steps: int
    """The stage's total number of steps (schedules are fractions of it)."""
    alpha: Tensor | None = None
    """Coverage in [0, 1], (B, L, H, W, 1), when the renderer produced it."""
    view_ids: Tensor | None = None
    """(B,) long: which of the cameras from :meth:`Guidance.propose_cameras` each video uses."""
    frame_ids: Tensor | None = None
    """(L,) long: which frames of the sequence the L rendered frames are (default 0..L-1)."""

    @property
    def progress(self) -> float:
        """step / max_steps in [0, 1]."""
        return min(max(self.step / max(self.max_steps, 1), 0.0), 1.0)


@dataclass
class GuidanceOutput:
    """A scalar loss whose gradient w.r.t. the frames is the guidance signal."""

    loss: Tensor
    """Scalar; ``loss.backward()`` sends the guidance gradient into the frames."""
    logs: dict[str, float] = field(default_factory=dict)
    """Values to log (e.g. the timestep used, the gradient norm)."""


@dataclass
class CameraProposal:
    """Cameras a guidance wants the stage to render from at this step."""

    cameras: Cameras
    """B cameras."""
    view_ids: Tensor
    """(B,) long: index of each camera in the guidance's own set of views."""


class Guidance(abc.ABC):
    """Base class of every guidance. Subclasses implement :meth:`__call__`."""

    #: "image" guidances score L = 1 renders; "video" ones need L > 1 frames.
    modality: str = "image"
    #: True when the guidance's model weights are random (tiny test priors): runs say so.
    uses_random_weights: bool = False
    #: Frames of the clips a video model was trained on (the dynamic stage's default
    #: window); None for guidances without one (images, reference videos of any length).
    native_frames: int | None = None

    def propose_cameras(
        self, step: int, batch: int, generator: torch.Generator | None = None
    ) -> CameraProposal | None:
        """Cameras to render from at ``step``, or None to let the stage sample its own."""
        return None

    @abc.abstractmethod
    def __call__(self, inputs: GuidanceInput) -> GuidanceOutput:
        """Score ``inputs.frames``; return a loss differentiable w.r.t. them."""

    def parameters(self) -> list[Tensor]:
        """Trainable parameters the guidance owns (e.g. VSD's LoRA); none by default."""
        return []

    def describe(self) -> dict:
        """A JSON-ready description for a run's metrics (model ids, random weights or not)."""
        return {"guidance": type(self).__name__, "random_weights": self.uses_random_weights}
