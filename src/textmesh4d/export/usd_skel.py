"""A rig as an OpenUSD skeletal animation (UsdSkel): Skeleton, SkelAnimation, skin bindings.

Layout of the stages written here (the mesh and material are the ones
:mod:`~textmesh4d.export.usd` writes, on a ``SkelRoot`` instead of an ``Xform``)::

    /Root                     SkelRoot, default prim; translate = the normalization offset
    /Root/Mesh                UsdGeomMesh: the rest mesh as ``points`` (no time samples),
                              extent of all frames, st, material; SkelBindingAPI:
                              skel:skeleton → /Root/Skeleton, primvars:skel:jointIndices and
                              jointWeights (vertex, elementSize K, largest weight first,
                              summing to 1), skel:geomBindTransform = identity
    /Root/Skeleton            Skeleton: joints ``root``, ``root/bone_00`` …; bindTransforms
                              (root: identity, bone: translate to its bind point) and
                              restTransforms the same; skel:animationSource → Animation
    /Root/Skeleton/Animation  SkelAnimation: translations, rotations (time code i = frame
                              i), scales 1, so that at time i bone b moves rest point p to
                              ``R[i,b] p + t[i,b]``
    /Root/Looks/Material      as in usd.py

Stage metadata as in usd.py (Y up, timeCodesPerSecond = fps, time codes 0 … L−1, and L
again at frame 0 for a loop). Several clips: one SkelAnimation per clip,
``/Root/Skeleton/<clip>`` (its own time codes 0 …; ``textmesh4d:fps`` and
``textmesh4d:loop`` attributes), the first bound as the animation source, and
``customLayerData`` ``textmesh4d = {clips = "walk,jump"}`` lists them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from textmesh4d.errors import ExportError
from textmesh4d.export.clips import DEFAULT_CLIP, MeshClips
from textmesh4d.export.gltf_skin import check_rig, rotation_quaternions
from textmesh4d.export.rig import Rig
from textmesh4d.export.sequence import MeshSequence, texture_to_png
from textmesh4d.export.usd import USD_SUFFIXES, _define_stage, layer_data, texture_path
from textmesh4d.fileio import atomic_path, check_writable, write_bytes


def joint_names(num_bones: int) -> list[str]:
    """The Skeleton's joint paths: ``root`` then ``root/bone_00`` …"""
    return ["root"] + [f"root/bone_{j:02d}" for j in range(num_bones)]


def write_usd_skel(
    animation: MeshSequence | MeshClips, rig: Rig, path: str | Path, *, force: bool = False
) -> Path:
    """Write ``rig`` (solved from ``animation``) as a UsdSkel stage at ``path`` (atomic).

    Format by extension (.usd crate, .usda text, .usdc); a texture goes to
    ``<stem>_texture.png`` beside it. Several clips share the Skeleton and the skin; each
    is a SkelAnimation ``/Root/Skeleton/<clip>`` (time codes 0 … of its own), the first
    bound as the skeleton's animation source. A loop's time code L repeats frame 0.
    Raises OutputExistsError when either file exists and not ``force``.
    """
    from pxr import Gf, Sdf, Usd, UsdSkel, Vt

    path = Path(path)
    if path.suffix.lower() not in USD_SUFFIXES:
        raise ExportError(f"{path}: a USD file must end in {', '.join(USD_SUFFIXES)}")
    clips = MeshClips.of(animation)
    check_rig(clips, rig)
    check_writable(path, force)
    first, mesh = clips.first, clips.mesh
    png = texture_path(path) if mesh.texture is not None else None
    if png is not None:
        check_writable(png, force)
    # the mesh's points are the rig's rest pose; skinning (not samples) moves them
    still = MeshSequence(mesh, first.frames, first.fps, loop=first.loop)  # time range
    if png is not None:
        write_bytes(png, texture_to_png(mesh.texture))
    num_bones = rig.num_bones
    names = joint_names(num_bones)
    centers = rig.bind_positions()
    rot = rig.rotations.numpy()
    trans = np.einsum("lbij,bj->lbi", rot, centers) + rig.translations.numpy()
    bone_idx, weights = rig.influences(rig.max_influences)

    with atomic_path(path) as tmp:
        tmp.unlink()  # usd-core creates the layer file itself
        stage = Usd.Stage.CreateNew(str(tmp))
        _, extent, _ = _define_stage(stage, still, png)
        UsdSkel.Root.Define(stage, "/Root")  # the Xform becomes the skeleton's root
        lo, hi = rig.frames.numpy().reshape(-1, 3).min(0), rig.frames.numpy().reshape(-1, 3).max(0)
        extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32)))

        skeleton = UsdSkel.Skeleton.Define(stage, "/Root/Skeleton")
        skeleton.CreateJointsAttr(Vt.TokenArray(names))
        binds = [Gf.Matrix4d(1.0)] + [
            Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*c.tolist())) for c in centers
        ]
        skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray(binds))
        skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray(binds))

        prims = []
        for name, keys in clips.key_frames().items():
            prim = "/Root/Skeleton/" + ("Animation" if clips.single else name)
            anim = UsdSkel.Animation.Define(stage, prim)
            anim.CreateJointsAttr(Vt.TokenArray(names))
            translations = anim.CreateTranslationsAttr()
            rotations = anim.CreateRotationsAttr()
            anim.CreateScalesAttr().Set(
                Vt.Vec3hArray.FromNumpy(np.ones((num_bones + 1, 3), np.float16))
            )
            quats = rotation_quaternions(rot[keys])  # (x, y, z, w), the short way per clip
            for k, i in enumerate(keys):
                t = np.concatenate([np.zeros((1, 3)), trans[i]]).astype(np.float32)
                q = np.concatenate([[[0.0, 0.0, 0.0, 1.0]], quats[k]])
                translations.Set(Vt.Vec3fArray.FromNumpy(t), Usd.TimeCode(k))
                rotations.Set(
                    Vt.QuatfArray(
                        [Gf.Quatf(float(w), float(x), float(y), float(z)) for x, y, z, w in q]
                    ),
                    Usd.TimeCode(k),
                )
            if not clips.single:
                seq = clips[name]
                anim.GetPrim().CreateAttribute("textmesh4d:fps", Sdf.ValueTypeNames.Double).Set(
                    seq.fps
                )
                anim.GetPrim().CreateAttribute("textmesh4d:loop", Sdf.ValueTypeNames.Bool).Set(
                    seq.loop
                )
            prims.append(anim.GetPrim().GetPath())
        UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets(
            prims[:1]
        )
        if not clips.single:
            stage.SetMetadataByDictKey("customLayerData", "textmesh4d:clips", ",".join(clips))

        geom = stage.GetPrimAtPath("/Root/Mesh")
        binding = UsdSkel.BindingAPI.Apply(geom)
        binding.CreateSkeletonRel().SetTargets([skeleton.GetPrim().GetPath()])
        k = bone_idx.shape[1]
        joint = np.where(weights > 0, bone_idx + 1, 0).astype(np.int32)
        binding.CreateJointIndicesPrimvar(False, k).Set(Vt.IntArray.FromNumpy(joint.reshape(-1)))
        binding.CreateJointWeightsPrimvar(False, k).Set(
            Vt.FloatArray.FromNumpy(weights.astype(np.float32).reshape(-1))
        )
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
        geom.CreateAttribute("textmesh4d:rigRmse", Sdf.ValueTypeNames.Double).Set(rig.error.rmse)
        if not stage.GetRootLayer().Save():
            raise ExportError(f"{path}: usd-core could not write the stage")
    return path


def usd_skel_clips(path: str | Path) -> list[str]:
    """The clip names of a UsdSkel stage written by :func:`write_usd_skel` (one clip:
    ``["animation"]``)."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    names = layer_data(stage, "clips")
    return names.split(",") if names else [DEFAULT_CLIP]


def read_usd_skel(path: str | Path, clip: str | None = None) -> np.ndarray:
    """(L,V,3) float64 world positions of the first skinned mesh at each time code of an
    animation, as usd-core's UsdSkel skins them (``UsdSkel.Cache`` →
    ``ComputeSkinnedPoints``): the bound one, or the SkelAnimation named ``clip`` (bound
    in the session layer, the file unchanged). A loop's repeated last time code is dropped."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(path))
    root = next((p for p in stage.Traverse() if p.IsA(UsdSkel.Root)), None)
    if root is None:
        raise ExportError(f"{path}: the stage has no SkelRoot")
    mesh = next(p for p in Usd.PrimRange(root) if p.IsA(UsdGeom.Mesh))
    skeleton = UsdSkel.BindingAPI(mesh).GetInheritedSkeleton()
    source = UsdSkel.BindingAPI(skeleton.GetPrim()).GetAnimationSourceRel()
    if clip is not None:
        found = [
            p
            for p in Usd.PrimRange(skeleton.GetPrim())
            if p.IsA(UsdSkel.Animation) and p.GetName() in (clip, "Animation")
        ]
        if not found:
            raise ExportError(f"{path}: no SkelAnimation {clip!r}")
        with Usd.EditContext(stage, stage.GetSessionLayer()):
            source.SetTargets([found[0].GetPath()])
    anim = stage.GetPrimAtPath(source.GetTargets()[0])
    times = [int(t) for t in UsdSkel.Animation(anim).GetTranslationsAttr().GetTimeSamples()]
    if not times:  # an animation of default values only: the stage's time range
        times = list(range(int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode()) + 1))
    loop_attr = anim.GetAttribute("textmesh4d:loop")
    loop = bool(loop_attr.Get()) if loop_attr else bool(layer_data(stage, "loop", False))
    if loop and len(times) > 1:
        times = times[:-1]
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(root), Usd.PrimDefaultPredicate)
    skinning = cache.GetSkinningQuery(mesh)
    skel_query = cache.GetSkelQuery(skeleton)
    points_attr = UsdGeom.Mesh(mesh).GetPointsAttr()
    out = []
    for t in times:
        time = Usd.TimeCode(t)
        xforms = skel_query.ComputeSkinningTransforms(time)
        points = points_attr.Get(time)
        if not skinning.ComputeSkinnedPoints(xforms, points, time):
            raise ExportError(f"{path}: UsdSkel could not skin {mesh.GetPath()} at time {t}")
        # skinned points are in skeleton space; the skeleton's world transform places them
        skel_world = np.array(
            UsdGeom.Xformable(skeleton.GetPrim()).ComputeLocalToWorldTransform(time)
        )
        p = np.array(points, np.float64)
        out.append(p @ skel_world[:3, :3] + skel_world[3, :3])
    return np.stack(out)
