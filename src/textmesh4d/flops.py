"""FLOPs and bytes of a run, counted: per phase step, per component, and the floor on a GPU.

The priors' networks are built at full size on the ``meta`` device from the shipped configs
(:func:`~textmesh4d.guidance.random_weights.model_factories`, no memory, no weights) and run
under ``torch.utils.flop_counter.FlopCounterMode``, which counts the matrix products,
convolutions and attention of every aten call (2 FLOPs per multiply-add, the usual
convention; elementwise operations are not counted). The NeuS fields are counted the same
way on a small batch of real points on the CPU, per sample, and multiplied by the samples
a step evaluates (the measured counts in :data:`NEUS_SAMPLES`). What the counter cannot see
— the compiled rasterizer (custom autograd Functions over numba kernels), the sparse
Cholesky solves of the Poisson step (cholespy) and the elementwise regularizers — gets an
analytic count, marked ``analytic`` in every table.

:func:`phase_counts` gives one :class:`PhaseCount` per phase of a preset (NeuS at its low
and high render resolution, refinement, dynamic); :func:`floor_seconds` divides a count by a
card's dense fp16/bf16 tensor peak (:data:`GPUS`, spec-sheet figures).
"""

from __future__ import annotations

import enum
import weakref
from dataclasses import dataclass, field
from functools import lru_cache

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

TFLOP = 1e12


# ----------------------------------------------------------------------- the cards
@dataclass(frozen=True)
class GpuPeak:
    """A card's dense fp16/bf16 tensor-core peak (fp32 accumulate, no sparsity) and memory."""

    name: str
    """The card."""
    tflops: float
    """Dense fp16/bf16 tensor peak in TFLOP/s (half the spec sheet's "with sparsity" figure)."""
    memory_gib: float
    """Device memory in GiB (the spec sheet's GB, as GiB the driver reports about the same)."""
    source: str
    """Where the figures come from."""
    key: str = ""
    """The word of ``torch.cuda.get_device_name`` that names the card (A5000, 4090, ...)."""


GPUS: tuple[GpuPeak, ...] = (
    # 222.2 TFLOPS "Tensor Performance" is with sparsity; GA102 pro cards run fp16 with fp32
    # accumulate at full rate: 64 SMs × 1.695 GHz × 1024 FLOP/clk = 111.1 dense
    GpuPeak(
        "RTX A5000", 111.1, 24, "NVIDIA RTX A5000 datasheet (222.2 TFLOPS sparse tensor)", "A5000"
    ),
    # GeForce Ada: fp16/bf16 with fp32 accumulate is half the fp16-accumulate rate
    GpuPeak(
        "RTX 4090",
        165.2,
        24,
        "NVIDIA Ada GPU Architecture whitepaper, appendix A (FP32 accumulate)",
        "4090",
    ),
    GpuPeak(
        "A100 SXM 80GB", 312.0, 80, "NVIDIA A100 Tensor Core GPU datasheet (BF16/FP16)", "A100"
    ),
    # (the PCIe H100 is 756 dense: a PCIe card's utilization reads low by that ratio)
    GpuPeak(
        "H100 SXM", 989.4, 80, "NVIDIA H100 Tensor Core GPU datasheet (1,979 TFLOPS sparse)", "H100"
    ),
    GpuPeak(
        "H200 SXM",
        989.4,
        141,
        "NVIDIA H200 Tensor Core GPU datasheet (1,979 TFLOPS sparse)",
        "H200",
    ),
)
"""The cards the floor is given for."""
PLAUSIBLE_UTILIZATION = 0.40
"""A utilization well-tuned diffusion training reaches on these cards; the second floor."""


def gpu_peak(device_name: str) -> GpuPeak | None:
    """The entry of :data:`GPUS` that ``device_name`` (torch.cuda.get_device_name) names."""
    words = device_name.upper().replace("-", " ").split()
    return next((gpu for gpu in GPUS if gpu.key in words), None)


def floor_seconds(flops: float, gpu: GpuPeak, utilization: float = 1.0) -> float:
    """Seconds ``flops`` take on ``gpu`` at ``utilization`` of its dense tensor peak."""
    return flops / (gpu.tflops * TFLOP * utilization)


# ----------------------------------------------------------------------- the counts
class Method(enum.Enum):
    """How a component's FLOPs were obtained."""

    COUNTED = "counted"
    """FlopCounterMode over the real modules (meta device, or the CPU for NeuS)."""
    ANALYTIC = "analytic"
    """A formula from the sizes (code the counter cannot see); see the component's note."""


@dataclass(frozen=True)
class ComponentCount:
    """FLOPs of one component in one step."""

    name: str
    """What runs (e.g. "SD UNet, batch 8, 64×64")."""
    flops: float
    """FLOPs per step."""
    method: Method = Method.COUNTED
    """Counted or analytic."""
    note: str = ""
    """How it was counted, when not obvious."""


@dataclass(frozen=True)
class PhaseCount:
    """One phase of a run: its steps and what one step costs."""

    phase: str
    """Phase name: neus-64, neus-256, refine, dynamic."""
    steps: int
    """Steps of the phase in the run."""
    components: tuple[ComponentCount, ...]
    """FLOPs of one step, by component."""
    weight_bytes: int
    """Bytes of the priors' weights the phase holds (at the run's weight dtype)."""
    activation_bytes: int
    """Peak bytes of live activations of the largest single call of a step (meta device:
    attention matrices materialized as the math kernel does, so an upper bound where flash
    or memory-efficient attention runs), plus one NeuS chunk in the NeuS phases."""
    notes: tuple[str, ...] = field(default_factory=tuple)
    """Anything else a reader needs."""

    @property
    def step_flops(self) -> float:
        return sum(c.flops for c in self.components)

    @property
    def total_flops(self) -> float:
        return self.step_flops * self.steps


def count_flops(fn, *args, **kwargs) -> tuple[float, object]:
    """(FLOPs, result) of ``fn(*args, **kwargs)`` under FlopCounterMode."""
    with FlopCounterMode(display=False) as counter:
        out = fn(*args, **kwargs)
    return float(counter.get_total_flops()), out


class LiveBytes(TorchDispatchMode):
    """Peak bytes of the tensors alive at once among those created inside the mode.

    Each non-view output of an aten call is counted from its creation until it is freed
    (a tensor saved for the backward stays alive with the graph), so on the meta device
    this is the activation memory of the call, without allocator slack or workspace.
    """

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0

    def _release(self, nbytes: int) -> None:
        self.live -= nbytes

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor) and not t._is_view():
                nbytes = t.numel() * t.element_size()
                self.live += nbytes
                self.peak = max(self.peak, self.live)
                weakref.finalize(t, self._release, nbytes)
        return out


# ----------------------------------------------------------------------- the priors' networks
@lru_cache(maxsize=4)
def meta_modules(kind_value: str, dtype_name: str = "float16") -> dict:
    """The full-size UNet and VAE of a prior kind ("sd", "mvdream", "video") on the meta device,
    frozen, at ``dtype_name`` (MVDream's self-attention over its 4 views set)."""
    from textmesh4d.guidance.mvdream import set_multiview_attention
    from textmesh4d.guidance.random_weights import model_factories
    from textmesh4d.guidance.tiny import TinyKind

    kind = TinyKind(kind_value)
    build = model_factories(kind)
    dtype = getattr(torch, dtype_name)
    from diffusers.utils import logging as diffusers_logging

    with torch.device("meta"):
        unet, vae = build["unet"](), build["vae"]()
    level = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()  # .to(dtype) warns even with nothing to keep fp32
    try:
        for module in (unet, vae):
            module.to(dtype=dtype).eval().requires_grad_(False)
    finally:
        diffusers_logging.set_verbosity(level)
    if kind is TinyKind.MVDREAM:
        set_multiview_attention(unet, 4)
    return {"unet": unet, "vae": vae}


def parameter_bytes(module: torch.nn.Module) -> int:
    """Bytes of ``module``'s parameters at their dtype."""
    return sum(p.numel() * p.element_size() for p in module.parameters())


def unet_call(
    unet: torch.nn.Module,
    latent_shape: tuple[int, ...],
    *,
    context_dim: int | None = None,
) -> tuple[float, int]:
    """(FLOPs, peak live activation bytes) of one no-gradient UNet call on ``latent_shape``
    ((B,C,h,w), or (B,C,L,h,w) for a 3D UNet), text context of 77 tokens, and the camera
    input of its size where the UNet projects one (MVDream's)."""
    p = next(unet.parameters())
    dim = context_dim or int(unet.config.cross_attention_dim)
    x = torch.zeros(latent_shape, device=p.device, dtype=p.dtype)
    t = torch.zeros(latent_shape[0], device=p.device, dtype=torch.long)
    ctx = torch.zeros(latent_shape[0], 77, dim, device=p.device, dtype=p.dtype)
    kwargs = {"encoder_hidden_states": ctx}
    camera_dim = unet.config.get("projection_class_embeddings_input_dim")
    if camera_dim:
        kwargs["class_labels"] = torch.zeros(
            latent_shape[0], camera_dim, device=p.device, dtype=p.dtype
        )
    memory = LiveBytes()
    with torch.no_grad(), memory:
        flops, _ = count_flops(unet, x, t, **kwargs)
    return flops, memory.peak


@dataclass(frozen=True)
class EncodeCount:
    """FLOPs of one image through the VAE encoder with gradient to the image."""

    forward: float
    """One encoder forward."""
    backward: float
    """Its backward to the input (the weights are frozen)."""
    activation_bytes: int
    """Peak live bytes of the forward + backward (what one checkpointed chunk holds)."""


def vae_encode(vae: torch.nn.Module, height: int, width: int) -> EncodeCount:
    """:class:`EncodeCount` of one ``height``×``width`` image."""
    p = next(vae.parameters())
    image = torch.zeros(1, 3, height, width, device=p.device, dtype=p.dtype, requires_grad=True)
    memory = LiveBytes()
    with memory:
        forward, dist = count_flops(lambda x: vae.encode(x).latent_dist, image)
        out = dist.mean + dist.std
        backward, _ = count_flops(out.sum().backward)
    return EncodeCount(forward, backward, memory.peak)


def encode_components(
    name: str, enc: EncodeCount, images: int, checkpoint: bool, with_grad: int | None = None
) -> list[ComponentCount]:
    """The encode of ``images`` images: forward, the checkpoint's recomputation, backward;
    only ``with_grad`` of them differentiated (the others: forward only)."""
    grad = images if with_grad is None else min(with_grad, images)
    out = [ComponentCount(f"{name} VAE encode ×{images}", enc.forward * images)]
    if checkpoint and grad:
        out.append(ComponentCount(f"{name} VAE recompute (checkpoint) ×{grad}", enc.forward * grad))
    if grad:
        out.append(ComponentCount(f"{name} VAE backward ×{grad}", enc.backward * grad))
    return out
