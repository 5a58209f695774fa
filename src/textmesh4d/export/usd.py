"""OpenUSD (.usd, .usdc, .usda) with usd-core: a mesh with time-sampled points.

Layout of the stages written here::

    /Root                 Xform, the stage's default prim; translate = the normalization
                          offset (double precision), so float32 points stay precise
    /Root/Mesh            UsdGeomMesh: faceVertexCounts (all 3), faceVertexIndices,
                          points at time codes 0 … L−1 (their default value is the
                          canonical mesh), extent per time code, subdivisionScheme "none",
                          primvars:st (TexCoord2f, faceVarying, indexed by the UV corners),
                          normals per time code ("vertex") and primvars:displayColor
                          ("vertex") when the sequence has them
    /Root/Looks/Material  UsdPreviewSurface ← UsdUVTexture (the PNG written beside the
                          file, ``<stem>_texture.png``) ← UsdPrimvarReader_float2 ("st")

Stage metadata: upAxis Y, metersPerUnit 1, timeCodesPerSecond = framesPerSecond = fps,
startTimeCode 0, endTimeCode L−1. A looping sequence has one more time code, L, with
frame 0's points again (players loop from L back to 0 without a hitch), endTimeCode L
and ``customLayerData`` ``textmesh4d = {loop = true}``; :func:`read_usd` drops that sample.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from textmesh4d.errors import ExportError
from textmesh4d.export.sequence import MeshSequence, texture_from_png, texture_to_png
from textmesh4d.fileio import atomic_path, check_writable, write_bytes
from textmesh4d.geometry.mesh import Mesh

_UNSAVED_BYTES = 32 * 2**20

USD_SUFFIXES = (".usd", ".usdc", ".usda")
"""File extensions written and read here (.usd is the binary crate format)."""


def texture_path(path: str | Path) -> Path:
    """The PNG a USD file at ``path`` reads its texture from: ``<stem>_texture.png`` beside it."""
    path = Path(path)
    return path.with_name(f"{path.stem}_texture.png")


def write_usd(sequence: MeshSequence, path: str | Path, *, force: bool = False) -> Path:
    """Write ``sequence`` as a USD stage at ``path`` (format by extension; atomic).

    A texture goes to :func:`texture_path` beside it. Raises OutputExistsError when either
    file exists and not ``force``; ExportError for an extension that is not USD.
    """
    from pxr import Usd, Vt

    path = Path(path)
    if path.suffix.lower() not in USD_SUFFIXES:
        raise ExportError(f"{path}: a USD file must end in {', '.join(USD_SUFFIXES)}")
    check_writable(path, force)
    mesh = sequence.mesh
    png = texture_path(path) if mesh.texture is not None else None
    if png is not None:
        check_writable(png, force)
        write_bytes(png, texture_to_png(mesh.texture))
    crate = path.suffix.lower() != ".usda"
    with atomic_path(path) as tmp:
        tmp.unlink()  # usd-core creates the layer file itself
        stage = Usd.Stage.CreateNew(str(tmp))
        points, extent, normals = _define_stage(stage, sequence, png)
        layer = stage.GetRootLayer()
        # A crate layer drops saved samples from memory (it reads them back from the file):
        # saving every few frames bounds the memory held to _UNSAVED_BYTES of samples.
        frame_bytes = sequence.num_vertices * 12 * (1 if normals is None else 2)
        per_save = max(1, _UNSAVED_BYTES // frame_bytes)
        for i in tqdm(
            range(sequence.num_keys),
            desc="USD frames",
            unit="frame",
            leave=False,
            disable=sequence.num_keys < 16,
        ):
            frame = sequence.key_frame(i)  # a loop's time code L shows frame 0 again
            p = sequence.frame_positions(frame).astype(np.float32)
            points.Set(Vt.Vec3fArray.FromNumpy(p), Usd.TimeCode(i))
            extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([p.min(0), p.max(0)])), Usd.TimeCode(i))
            if normals is not None:
                n = sequence.frame_normals(frame).astype(np.float32)
                normals.Set(Vt.Vec3fArray.FromNumpy(n), Usd.TimeCode(i))
            if crate and (i + 1) % per_save == 0 and not layer.Save():
                raise ExportError(f"{path}: usd-core could not write the stage")
        if not layer.Save():
            raise ExportError(f"{path}: usd-core could not write the stage")
    return path


def _define_stage(stage, sequence: MeshSequence, png: Path | None):
    """Everything but the per-frame samples; returns the points, extent and normals attributes."""
    from pxr import Gf, Sdf, UsdGeom, UsdShade, Vt

    mesh = sequence.mesh
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(sequence.fps)
    stage.SetFramesPerSecond(sequence.fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(sequence.num_keys - 1)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    offset = sequence.offset()
    if np.any(offset != 0):
        root.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*offset.tolist()))

    geom = UsdGeom.Mesh.Define(stage, "/Root/Mesh")
    faces = mesh.faces.detach().cpu().numpy().astype(np.int32)
    geom.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    geom.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    geom.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    geom.CreateDoubleSidedAttr(True)
    points = geom.CreatePointsAttr()
    extent = geom.CreateExtentAttr()
    canonical = sequence.canonical_positions().astype(np.float32)
    points.Set(Vt.Vec3fArray.FromNumpy(canonical))
    extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([canonical.min(0), canonical.max(0)])))
    normals = None
    if sequence.normals is not None:
        normals = geom.CreateNormalsAttr()
        geom.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    primvars = UsdGeom.PrimvarsAPI(geom)
    if mesh.has_uvs:
        st = primvars.CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
        )
        st.Set(Vt.Vec2fArray.FromNumpy(mesh.uvs.detach().cpu().float().numpy()))
        st.SetIndices(
            Vt.IntArray.FromNumpy(mesh.uv_faces.detach().cpu().numpy().astype(np.int32).reshape(-1))
        )
    if mesh.vertex_colors is not None:
        colors = mesh.vertex_colors.detach().cpu().float().clamp(0, 1).numpy()
        geom.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(colors))

    UsdGeom.Scope.Define(stage, "/Root/Looks")
    material = UsdShade.Material.Define(stage, "/Root/Looks/Material")
    surface = UsdShade.Shader.Define(stage, "/Root/Looks/Material/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    diffuse = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if png is not None and mesh.has_uvs:
        reader = UsdShade.Shader.Define(stage, "/Root/Looks/Material/StReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        texture = UsdShade.Shader.Define(stage, "/Root/Looks/Material/Texture")
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{png.name}"))
        texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        texture.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
        texture.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
        st_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
        diffuse.ConnectToSource(texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
    elif mesh.vertex_colors is not None:
        reader = UsdShade.Shader.Define(stage, "/Root/Looks/Material/ColorReader")
        reader.CreateIdAttr("UsdPrimvarReader_float3")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
        diffuse.ConnectToSource(reader.CreateOutput("result", Sdf.ValueTypeNames.Float3))
    else:
        diffuse.Set(Gf.Vec3f(0.8, 0.8, 0.8))
    material.CreateSurfaceOutput().ConnectToSource(
        surface.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    )
    UsdShade.MaterialBindingAPI.Apply(geom.GetPrim()).Bind(material)
    stage.SetMetadataByDictKey("customLayerData", "textmesh4d:fps", sequence.fps)
    if sequence.loop:
        stage.SetMetadataByDictKey("customLayerData", "textmesh4d:loop", True)
    return points, extent, normals


def read_usd(path: str | Path) -> MeshSequence:
    """Read the first UsdGeomMesh of a stage into a :class:`MeshSequence` in world units.

    Frames are the time samples of ``points`` (the default value alone when there are
    none), transformed to world space at each time; polygons are fanned into triangles;
    ``primvars:st`` is read when faceVarying or vertex; the texture is the file of the first
    ``UsdUVTexture`` of the bound material.
    """
    from pxr import Usd, UsdGeom, UsdShade

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as exc:  # pxr raises its own Tf.ErrorException
        raise ExportError(
            f"{path}: usd-core cannot open it ({str(exc).strip().splitlines()[-1]})"
        ) from None
    prim = next((p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)), None)
    if prim is None:
        raise ExportError(f"{path}: the stage has no UsdGeomMesh")
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        warnings.warn(f"{path}: the stage is Z-up; points are read as they are", stacklevel=2)
    geom = UsdGeom.Mesh(prim)
    counts = np.array(geom.GetFaceVertexCountsAttr().Get(), np.int64)
    corners = np.array(geom.GetFaceVertexIndicesAttr().Get(), np.int64)
    if len(counts) == 0 or counts.min() < 3 or counts.sum() != len(corners):
        raise ExportError(f"{path}: {prim.GetPath()} has malformed faceVertexCounts/Indices")
    fan = _fan_corners(counts)  # (F,3) positions in the corner list
    faces = corners[fan]

    points_attr = geom.GetPointsAttr()
    times = points_attr.GetTimeSamples() or [Usd.TimeCode.Default()]
    loop = bool(layer_data(stage, "loop", False))
    if loop and len(times) > 1:
        times = times[:-1]  # the repeated frame 0 that closes the loop
    xform = UsdGeom.Xformable(prim)

    def world(time) -> np.ndarray:
        p = np.array(points_attr.Get(time), np.float64)
        m = np.array(xform.ComputeLocalToWorldTransform(time), np.float64)  # row vectors
        return p @ m[:3, :3] + m[3, :3]

    canonical = (
        world(Usd.TimeCode.Default())
        if points_attr.Get(Usd.TimeCode.Default()) is not None
        else world(times[0])
    )
    frames = np.stack([world(t).astype(np.float32) for t in times])
    if frames.shape[1] != len(canonical) or faces.max() >= len(canonical):
        raise ExportError(f"{path}: point counts differ between time samples or faces")

    normals = None
    n_attr = geom.GetNormalsAttr()
    if n_attr.HasAuthoredValue() and geom.GetNormalsInterpolation() in ("vertex", "varying"):
        vals = [n_attr.Get(t) for t in times]
        if all(v is not None and len(v) == len(canonical) for v in vals):
            normals = torch.from_numpy(np.stack([np.array(v, np.float32) for v in vals]))

    uvs = uv_faces = None
    st = UsdGeom.PrimvarsAPI(geom).GetPrimvar("st")
    if st and st.HasValue():
        values = np.array(st.Get(), np.float32)
        indices = np.array(st.GetIndices(), np.int64) if st.IsIndexed() else None
        interp = st.GetInterpolation()
        if interp == UsdGeom.Tokens.faceVarying:
            per_corner = indices if indices is not None else np.arange(len(corners))
            uvs, uv_faces = values, per_corner[fan]
        elif interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
            per_point = indices if indices is not None else np.arange(len(canonical))
            uvs, uv_faces = values, per_point[faces]
        if uvs is not None:
            uvs, uv_faces = torch.from_numpy(uvs), torch.from_numpy(uv_faces)

    colors = None
    display = UsdGeom.PrimvarsAPI(geom).GetPrimvar("displayColor")
    if display and display.HasValue() and display.GetInterpolation() in ("vertex", "varying"):
        c = np.array(display.ComputeFlattened(), np.float32)
        if c.shape == (len(canonical), 3):
            colors = torch.from_numpy(c)

    texture = None
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if material:
        for shader_prim in Usd.PrimRange(material.GetPrim()):
            shader = UsdShade.Shader(shader_prim)
            if shader and shader.GetIdAttr().Get() == "UsdUVTexture":
                asset = shader.GetInput("file").Get() if shader.GetInput("file") else None
                file = asset.resolvedPath if asset is not None else ""
                if not file:
                    warnings.warn(f"{path}: texture {asset} not found", stacklevel=2)
                    break
                texture = texture_from_png(Path(file).read_bytes(), file)
                break

    fps = (
        stage.GetTimeCodesPerSecond()
        if stage.HasAuthoredTimeCodeRange() or len(times) > 1
        else 24.0
    )
    mesh = Mesh(
        torch.from_numpy(canonical.astype(np.float32)),
        torch.from_numpy(faces),
        uvs,
        uv_faces,
        texture,
        colors,
    )
    mesh.report.source = str(path)
    return MeshSequence(mesh, torch.from_numpy(frames), float(fps), normals, loop=loop)


def layer_data(stage, key: str, default=None):
    """``customLayerData["textmesh4d"][key]`` of a stage (written as ``"textmesh4d:<key>"``,
    which usd-core nests), or ``default``."""
    return stage.GetRootLayer().customLayerData.get("textmesh4d", {}).get(key, default)


def _fan_corners(counts: np.ndarray) -> np.ndarray:
    """(F,3) positions in the flat corner list of the triangles fanning each polygon."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    if np.all(counts == 3):
        return starts[:, None] + np.arange(3)
    tris = [
        (s, s + k, s + k + 1)
        for s, n in zip(starts.tolist(), counts.tolist())
        for k in range(1, n - 1)
    ]
    return np.array(tris, np.int64)
