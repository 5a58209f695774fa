"""CUDA against the CPU on the same inputs: renderer images and gradients, Poisson solutions
and gradients, the regularizers, the Jacobian field, one tiny dynamic step and one tiny
static step (NeuS and refinement). Every comparison is within 1e-4 of the CPU tensor's
largest magnitude. Marker ``gpu``: the module is skipped when torch sees no CUDA device.

CUDA runs in full fp32 here (TF32 off), since TF32 convolutions and products are only
accurate to about 1e-3.
"""

from __future__ import annotations

import pytest
import torch

from textmesh4d.geometry import PoissonSolver
from textmesh4d.geometry import primitives as prim
from textmesh4d.geometry.jacobian_field import JacobianDeformationField
from textmesh4d.geometry.mesh import Mesh
from textmesh4d.geometry.regularizers import ArapRegularizer, dof_loss, gsr_loss, smoothness_loss
from textmesh4d.geometry.sampling import sample_surface
from textmesh4d.render import Cameras, nvdiffrast_backend, render

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(
        not torch.cuda.is_available(),
        reason="needs a CUDA device (torch.cuda.is_available() is False)",
    ),
]

DEVICE = "cuda"
"""The device compared with the CPU."""
RTOL = 1e-4
"""Largest |CUDA − CPU| allowed, relative to the CPU tensor's largest magnitude."""


@pytest.fixture(autouse=True)
def _full_fp32():
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def assert_matches(cuda: torch.Tensor, cpu: torch.Tensor, name: str = "", rtol: float = RTOL):
    """``cuda`` lives on a CUDA device and equals ``cpu`` within ``rtol`` of max |cpu|."""
    assert cuda.device.type == torch.device(DEVICE).type, f"{name}: on {cuda.device}, not {DEVICE}"
    ref = cpu.detach().double()
    got = cuda.detach().cpu().double()
    assert got.shape == ref.shape, f"{name}: shape {tuple(got.shape)} != {tuple(ref.shape)}"
    scale = max(float(ref.abs().max()), 1e-12)
    err = float((got - ref).abs().max())
    assert err <= rtol * scale, f"{name}: max |cuda - cpu| = {err:.3g}, {err / scale:.3g} relative"


def _views(batch: int, res: int, dtype=torch.float64) -> Cameras:
    return Cameras.orbit(
        torch.linspace(-10.0, 35.0, batch), torch.linspace(0.0, 250.0, batch), 2.3, 45.0, (res, res)
    ).to(dtype=dtype)


def _jittered_sphere(dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    v, f = prim.icosphere(3, 0.7)
    g = torch.Generator().manual_seed(3)
    return (v + 0.02 * torch.randn(v.shape, generator=g)).to(dtype), f


# --------------------------------------------------------------------------- renderer
@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("case", ["colors-lambert", "texture-albedo"])
def test_renderer_images_and_gradients_on_cuda_equal_the_cpu(case, backend):
    if backend == "auto" and nvdiffrast_backend.installed():
        pytest.skip("nvdiffrast's own coverage rule; tests/test_render_renderer.py compares it")
    v, f = _jittered_sphere()
    cams = _views(3, 48)
    g = torch.Generator().manual_seed(4)
    colors = torch.rand(v.shape, generator=g, dtype=v.dtype)
    uvs = torch.rand(len(v), 2, generator=g, dtype=v.dtype)
    texture = torch.rand(16, 16, 3, generator=g, dtype=v.dtype)
    weights = torch.rand(3, 48, 48, 4, generator=g, dtype=v.dtype)

    def run(device):
        verts = v.to(device).requires_grad_(True)
        extra = {"background": torch.tensor([0.2, 0.5, 0.9], dtype=v.dtype, device=device)}
        if case == "colors-lambert":
            leaf = colors.to(device).requires_grad_(True)
            extra |= {"vertex_colors": leaf, "shading": "lambert"}
        else:
            leaf = texture.to(device).requires_grad_(True)
            extra |= {"uvs": uvs.to(device), "texture": leaf}
        out = render(verts, f.to(device), cams.to(device), backend=backend, **extra)
        image = torch.cat([out.rgb, out.alpha], -1)
        (image * weights.to(device)).sum().backward()
        return out, image, verts.grad, leaf.grad

    ref, ref_image, ref_dv, ref_dleaf = run("cpu")
    got, image, dv, dleaf = run(DEVICE)
    assert torch.equal(got.face_id.cpu(), ref.face_id), "visible faces differ"
    assert_matches(image, ref_image, "rgb+alpha")
    assert_matches(got.depth, ref.depth, "depth")
    assert_matches(got.normal, ref.normal, "normal")
    assert_matches(dv, ref_dv, "d/dvertices")
    assert_matches(dleaf, ref_dleaf, "d/dcolors or d/dtexture")


def test_renderer_float32_views_of_a_batch_on_cuda_equal_the_cpu():
    v, f = _jittered_sphere(torch.float32)
    cams = _views(4, 64, torch.float32)
    colors = torch.rand(v.shape, generator=torch.Generator().manual_seed(5))
    # without antialiasing a pixel's color depends on its own face only, so pixels whose
    # float32 edge test flips (a face edge through the pixel center) can be left out
    ref = render(v, f, cams, vertex_colors=colors, antialias=False)
    got = render(
        v.to(DEVICE),
        f.to(DEVICE),
        cams.to(DEVICE),
        vertex_colors=colors.to(DEVICE),
        antialias=False,
    )
    agree = got.face_id.cpu() == ref.face_id
    assert agree.float().mean() > 0.999
    inside = agree[..., None].expand_as(ref.rgb)
    assert_matches(got.rgb, torch.where(inside, ref.rgb, got.rgb.cpu()), "rgb where faces agree")


# --------------------------------------------------------------------------- Poisson
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_poisson_solution_and_gradient_on_cuda_equal_the_cpu(dtype):
    v, f = prim.torus(24, 12)
    g = torch.Generator().manual_seed(6)
    jac = (torch.eye(3) + 0.3 * torch.randn(5, len(f), 3, 3, generator=g)).to(dtype)
    weights = torch.randn(5, len(v), 3, generator=g, dtype=dtype)
    cpu, gpu = PoissonSolver(v.to(dtype), f), PoissonSolver(v.to(dtype).to(DEVICE), f.to(DEVICE))
    assert gpu.backend == "cholespy"
    j_cpu, j_gpu = jac.clone().requires_grad_(), jac.to(DEVICE).requires_grad_()
    out_cpu, out_gpu = cpu.solve(j_cpu), gpu.solve(j_gpu)
    assert out_gpu.dtype == dtype
    assert_matches(out_gpu, out_cpu, "vertices")
    (out_cpu * weights).sum().backward()
    (out_gpu * weights.to(DEVICE)).sum().backward()
    assert_matches(j_gpu.grad, j_cpu.grad, "d/dJ")
    # the rest mesh's own Jacobians solve back to it on the device
    assert_matches(gpu.solve(gpu.jacobians(v.to(dtype).to(DEVICE))), v.to(dtype), "round trip")


# --------------------------------------------------------------------------- regularizers
def test_regularizers_and_the_jacobian_field_on_cuda_equal_the_cpu():
    v, f = _jittered_sphere()
    frames_n = 4
    g = torch.Generator().manual_seed(7)
    offsets = 0.1 * torch.randn(frames_n, len(f), 3, 3, generator=g, dtype=v.dtype)
    rotations = 0.1 * torch.randn(frames_n, 6, generator=g, dtype=v.dtype)
    translations = 0.1 * torch.randn(frames_n, 3, generator=g, dtype=v.dtype)

    def run(device):
        field = JacobianDeformationField(v.to(device), f.to(device), frames_n)
        with torch.no_grad():
            field.frame_offsets.copy_(offsets)
            field.rotations.add_(rotations.to(device))
            field.translations.copy_(translations)
        canonical, frames = field()
        jac = field.frame_jacobians()
        samples = sample_surface(
            canonical.detach(), field.faces, 300, torch.Generator().manual_seed(8)
        )
        terms = {
            "gsr": gsr_loss(jac, field.static_jacobians()),
            "smooth": smoothness_loss(jac, field.translations, field.rotations),
            "arap": ArapRegularizer(canonical.detach(), field.faces)(frames),
            "dof": dof_loss(frames, canonical.detach(), field.faces, *samples),
        }
        sum(terms.values()).backward()
        grads = {n: p.grad for n, p in field.named_parameters() if p.grad is not None}
        return frames, terms, grads, samples

    frames_cpu, terms_cpu, grads_cpu, samples_cpu = run("cpu")
    frames_gpu, terms_gpu, grads_gpu, samples_gpu = run(DEVICE)
    assert_matches(frames_gpu, frames_cpu, "frames")
    for name, value in terms_cpu.items():
        assert_matches(terms_gpu[name], value, name)
    assert (
        set(grads_gpu)
        == set(grads_cpu)
        == {"static_offsets", "frame_offsets", "rotations", "translations"}
    )
    for name, grad in grads_cpu.items():
        assert_matches(grads_gpu[name], grad, f"d/d{name}")
    # a CPU generator draws the same surface samples for CUDA vertices
    assert torch.equal(samples_gpu[0].cpu(), samples_cpu[0])
    assert_matches(samples_gpu[1], samples_cpu[1], "barycentric")


# --------------------------------------------------------------------------- stages
def _tiny_guidance(kind: str, device: str):
    from textmesh4d.guidance.presets import get_preset
    from textmesh4d.guidance.registry import build_guidance

    preset = get_preset("cpu-tiny")
    config = {"video": preset.video, "3d": preset.mvdream, "2d": preset.sds}[kind]
    config.seed = 0
    return build_guidance(config, "a corgi running", device=device)


def test_a_tiny_dynamic_step_on_cuda_equals_the_cpu():
    from textmesh4d.dynamic.stage import DynamicStage, DynamicStageConfig

    v, f = _jittered_sphere()
    colors = torch.rand(v.shape, generator=torch.Generator().manual_seed(9), dtype=v.dtype)
    cfg = DynamicStageConfig(
        num_frames=4, resolution=32, steps=2, views_per_step=1, dof_samples=256
    )

    def run(device):
        mesh = Mesh(v.to(device), f.to(device), vertex_colors=colors.to(device))
        stage = DynamicStage(mesh, _tiny_guidance("video", device), cfg)
        record = stage.step(0)
        grads = {n: p.grad for n, p in stage.field.named_parameters() if p.grad is not None}
        return stage, record, grads

    cpu, rec_cpu, grads_cpu = run("cpu")
    gpu, rec_gpu, grads_gpu = run(DEVICE)
    assert rec_gpu["skipped"] == rec_cpu["skipped"] == 0.0
    for key, value in rec_cpu.items():
        assert abs(rec_gpu[key] - value) <= RTOL * max(abs(value), 1e-12), key
    assert set(grads_gpu) == set(grads_cpu)
    for name, grad in grads_cpu.items():
        assert_matches(grads_gpu[name], grad, f"d/d{name}")
    # the same cameras were drawn: the generators are in the same state
    assert torch.equal(gpu.generator.get_state(), cpu.generator.get_state())


def _tiny_static(device: str):
    from textmesh4d.pipeline import cpu_tiny_config
    from textmesh4d.static.stage import StaticStage

    cfg = cpu_tiny_config().static
    return StaticStage(
        cfg,
        _tiny_guidance("3d", device),
        _tiny_guidance("2d", device),
        device=device,
        progress=False,
    )


def _grads(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.grad for n, p in module.named_parameters() if p.grad is not None}


def test_a_tiny_static_neus_step_on_cuda_equals_the_cpu():
    cpu, gpu = _tiny_static("cpu"), _tiny_static(DEVICE)
    logs_cpu, logs_gpu = cpu.neus_step(), gpu.neus_step()
    for key, value in logs_cpu.items():
        assert abs(logs_gpu[key] - value) <= RTOL * max(abs(value), 1e-12), key
    grads_cpu, grads_gpu = _grads(cpu.neus), _grads(gpu.neus)
    assert grads_cpu and set(grads_gpu) == set(grads_cpu)
    for name, grad in grads_cpu.items():
        assert_matches(grads_gpu[name], grad, f"d/d{name}")


def test_a_tiny_static_refine_step_on_cuda_equals_the_cpu():
    cpu, gpu = _tiny_static("cpu"), _tiny_static(DEVICE)
    cpu.extract()  # the same marching-cubes mesh and samples for both
    assert cpu.refiner is not None and cpu.dof_samples is not None
    gpu._make_refiner(cpu.refiner.rest_vertices.to(DEVICE), cpu.refiner.faces.to(DEVICE))
    gpu.dof_samples = tuple(t.to(DEVICE) for t in cpu.dof_samples)
    gpu.extraction = cpu.extraction
    gpu.generator.set_state(cpu.generator.get_state())
    logs_cpu, logs_gpu = cpu.refine_step(), gpu.refine_step()
    for key, value in logs_cpu.items():
        assert abs(logs_gpu[key] - value) <= RTOL * max(abs(value), 1e-12), key
    assert_matches(gpu.refiner.offsets.grad, cpu.refiner.offsets.grad, "d/dΔJ_s")
    grads_cpu, grads_gpu = _grads(cpu.neus.color_network), _grads(gpu.neus.color_network)
    for name, grad in grads_cpu.items():
        assert_matches(grads_gpu[name], grad, f"d/dcolor.{name}")
