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

Stage metadata as in usd.py (Y up, timeCodesPerSecond = fps, time codes 0 … L−1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from textmesh4d.errors import ExportError
from textmesh4d.export.gltf_skin import rotation_quaternions
from textmesh4d.export.rig import Rig
from textmesh4d.export.sequence import MeshSequence, texture_to_png
from textmesh4d.export.usd import USD_SUFFIXES, _define_stage, texture_path
from textmesh4d.fileio import atomic_path, check_writable, write_bytes


def joint_names(num_bones: int) -> list[str]:
    """The Skeleton's joint paths: ``root`` then ``root/bone_00`` …"""
    return ["root"] + [f"root/bone_{j:02d}" for j in range(num_bones)]


def write_usd_skel(
    sequence: MeshSequence, rig: Rig, path: str | Path, *, force: bool = False
) -> Path:
    """Write ``rig`` (solved from ``sequence``) as a UsdSkel stage at ``path`` (atomic).

    Format by extension (.usd crate, .usda text, .usdc); a texture goes to
    ``<stem>_texture.png`` beside it. Raises OutputExistsError when either file exists
    and not ``force``.
    """
    from pxr import Gf, Sdf, Usd, UsdSkel, Vt

    path = Path(path)
    if path.suffix.lower() not in USD_SUFFIXES:
        raise ExportError(f"{path}: a USD file must end in {', '.join(USD_SUFFIXES)}")
    if rig.rest.shape[0] != sequence.num_vertices:
        raise ExportError(
            f"the rig has {rig.rest.shape[0]} vertices, the sequence {sequence.num_vertices}"
        )
    check_writable(path, force)
    mesh = sequence.mesh
    png = texture_path(path) if mesh.texture is not None else None
    if png is not None:
        check_writable(png, force)
    # the mesh's points are the rig's rest pose; skinning (not samples) moves them
    still = MeshSequence(mesh, sequence.frames, sequence.fps)  # time range; no normals
    if png is not None:
        write_bytes(png, texture_to_png(mesh.texture))
    num_bones, length = rig.num_bones, rig.num_frames
    names = joint_names(num_bones)
    centers = rig.bind_positions()
    rot = rig.rotations.numpy()
    trans = np.einsum("lbij,bj->lbi", rot, centers) + rig.translations.numpy()
    quats = rotation_quaternions(rot)  # (x, y, z, w)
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

        anim = UsdSkel.Animation.Define(stage, "/Root/Skeleton/Animation")
        anim.CreateJointsAttr(Vt.TokenArray(names))
        translations = anim.CreateTranslationsAttr()
        rotations = anim.CreateRotationsAttr()
        anim.CreateScalesAttr().Set(
            Vt.Vec3hArray.FromNumpy(np.ones((num_bones + 1, 3), np.float16))
        )
        for i in range(length):
            t = np.concatenate([np.zeros((1, 3)), trans[i]]).astype(np.float32)
            q = np.concatenate([[[0.0, 0.0, 0.0, 1.0]], quats[i]])
            translations.Set(Vt.Vec3fArray.FromNumpy(t), Usd.TimeCode(i))
            rotations.Set(
                Vt.QuatfArray(
                    [Gf.Quatf(float(w), float(x), float(y), float(z)) for x, y, z, w in q]
                ),
                Usd.TimeCode(i),
            )
        UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets(
            [anim.GetPrim().GetPath()]
        )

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


def read_usd_skel(path: str | Path) -> np.ndarray:
    """(L,V,3) float64 world positions of the first skinned mesh at each time code, as
    usd-core's UsdSkel skins them (``UsdSkel.Cache`` → ``ComputeSkinnedPoints``)."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(path))
    root = next((p for p in stage.Traverse() if p.IsA(UsdSkel.Root)), None)
    if root is None:
        raise ExportError(f"{path}: the stage has no SkelRoot")
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(root), Usd.PrimDefaultPredicate)
    mesh = next(p for p in Usd.PrimRange(root) if p.IsA(UsdGeom.Mesh))
    skinning = cache.GetSkinningQuery(mesh)
    skeleton = UsdSkel.BindingAPI(mesh).GetInheritedSkeleton()
    skel_query = cache.GetSkelQuery(skeleton)
    points_attr = UsdGeom.Mesh(mesh).GetPointsAttr()
    times = range(int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode()) + 1)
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
