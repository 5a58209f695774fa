"""A rig as a skinned glTF 2.0 binary (.glb): joints, inverse bind matrices, a TRS animation.

Layout of the files written here (glTF 2.0 specification, "Skins" and "Animations"):

- node 0 ``mesh``: the skinned mesh (skin 0), at the scene's root with no transform of its
  own (the spec and three.js agree on skinning only then). Its ``POSITION`` is the rest
  mesh in world units (the normalization offset added in double precision, then stored
  as float32), ``TEXCOORD_0``, ``COLOR_0`` and ``_CANONICAL_INDEX`` as in
  :mod:`~textmesh4d.export.gltf` (seams split, welded back on reading), ``JOINTS_0`` /
  ``WEIGHTS_0`` (and ``_1`` above 4 influences): each vertex's bones, largest weight
  first, weights summing to 1;
- node 1 ``root``: the root joint (identity, no weights) and parent of every bone;
  nodes 2… ``bone_00`` …: one joint per bone, translated to the bone's bind point (the
  weighted mean of the vertices it moves) in the bind pose;
- skin 0: joints ``[root, bone_00, …]``, ``skeleton`` = root, inverse bind matrices
  (identity for the root, the inverse of each bone's bind translation);
- one animation: for every joint a LINEAR ``translation`` and ``rotation`` channel with
  keyframe i at time i / fps, so that at keyframe i bone b moves rest vertex p to
  ``R[i,b] p + t[i,b]`` (in the rig's units, offset included): playback passes exactly
  through every decomposed frame;
- the texture as the PBR base color, written by the morph-target exporter's code.

``mesh.extras.textmesh4d`` records the fps and the rig's error (``rig.json`` has it all).
A loop ends with its frame 0's joint transforms again at time L / fps; several clips share
the skeleton and skin (one rig solved over all their frames) and have one animation each,
named after the clip, as in the morph-target GLB.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from textmesh4d.errors import ExportError
from textmesh4d.export.clips import DEFAULT_CLIP, MeshClips, unique_clip_names
from textmesh4d.export.gltf_core import (
    CANONICAL_INDEX,
    _Builder,
    _Glb,
    _local_matrix,
    add_material,
    add_surface,
    clip_extras,
    clip_meta,
    split_seams,
    write_document,
)
from textmesh4d.export.rig import Rig
from textmesh4d.export.sequence import MeshSequence
from textmesh4d.fileio import check_writable
from textmesh4d.geometry.skinning import linear_blend_skinning

_UBYTE, _USHORT = 5121, 5123


def rotation_quaternions(rotations: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) of (..., 3, 3) rotations, w >= 0 where possible.

    Along the first axis (frames) each quaternion is flipped to the hemisphere of the
    previous one, so that interpolating between keyframes takes the short way.
    """
    r = np.asarray(rotations, np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    trace = m00 + m11 + m22
    # the largest of the four |components| is computed from the diagonal, the rest from it
    cand = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + trace], -1)
    big = np.argmax(cand, -1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, big[..., None], -1)[..., 0], 1e-300)) * 2
    x_big = np.stack(
        [0.25 * s, (r[..., 0, 1] + r[..., 1, 0]) / s, (r[..., 0, 2] + r[..., 2, 0]) / s,
         (r[..., 2, 1] - r[..., 1, 2]) / s], -1)  # fmt: skip
    y_big = np.stack(
        [(r[..., 0, 1] + r[..., 1, 0]) / s, 0.25 * s, (r[..., 1, 2] + r[..., 2, 1]) / s,
         (r[..., 0, 2] - r[..., 2, 0]) / s], -1)  # fmt: skip
    z_big = np.stack(
        [(r[..., 0, 2] + r[..., 2, 0]) / s, (r[..., 1, 2] + r[..., 2, 1]) / s, 0.25 * s,
         (r[..., 1, 0] - r[..., 0, 1]) / s], -1)  # fmt: skip
    w_big = np.stack(
        [(r[..., 2, 1] - r[..., 1, 2]) / s, (r[..., 0, 2] - r[..., 2, 0]) / s,
         (r[..., 1, 0] - r[..., 0, 1]) / s, 0.25 * s], -1)  # fmt: skip
    choice = big[..., None]
    q = np.where(
        choice == 0, x_big, np.where(choice == 1, y_big, np.where(choice == 2, z_big, w_big))
    )
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., 3:] < 0, -q, q)
    if q.ndim >= 2:
        for i in range(1, q.shape[0]):  # keyframe to keyframe: the short way round
            flip = (q[i] * q[i - 1]).sum(-1) < 0
            q[i][flip] *= -1
    return q


def joint_tracks(rig: Rig, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bind points (B,3) and keyframe translations (L,B,3) of the bones.

    With a bone's joint at bind point c (world units, ``c = c_rig + offset``) and the
    inverse bind matrix translate(−c), a joint with rotation R and translation
    ``R c_rig + t + offset`` moves world rest vertex ``p + offset`` to
    ``R p + t + offset``: the rig's bone transform, in world units.
    """
    centers = rig.bind_positions()
    rot = rig.rotations.numpy()
    trans = np.einsum("lbij,bj->lbi", rot, centers) + rig.translations.numpy() + offset
    return centers + offset, trans


def check_rig(clips: MeshClips, rig: Rig) -> None:
    """ExportError unless ``rig`` was solved from the frames of all of ``clips``."""
    if rig.rest.shape[0] != clips.first.num_vertices:
        raise ExportError(
            f"the rig has {rig.rest.shape[0]} vertices, the sequence {clips.first.num_vertices}"
        )
    if rig.num_frames != clips.num_frames:
        raise ExportError(
            f"the rig has {rig.num_frames} frames, the clips {clips.num_frames} "
            "(a rig of several clips is solved from all their frames together)"
        )


def write_skinned_glb(
    animation: MeshSequence | MeshClips, rig: Rig, path: str | Path, *, force: bool = False
) -> Path:
    """Write ``rig`` (solved from ``animation``) as a skinned, animated GLB at ``path`` (atomic).

    ``animation`` (a sequence or a set of clips) gives the mesh (faces, UVs, texture,
    colors), the fps and the offset; the rig's rest and frames must be in its
    :meth:`MeshSequence.frame_positions` units (:func:`~textmesh4d.export.rig.rig_sequence`,
    :func:`~textmesh4d.export.rig.rig_clips`: every clip's frames, in order). One skeleton
    and one skin; one glTF animation per clip, named after it. Raises OutputExistsError
    when ``path`` exists and not ``force``.
    """
    path = check_writable(path, force)
    if path.suffix.lower() != ".glb":
        raise ExportError(f"{path}: a skinned glTF binary must end in .glb")
    clips = MeshClips.of(animation)
    check_rig(clips, rig)
    first, mesh = clips.first, clips.mesh
    offset = first.offset()
    split = split_seams(mesh)
    canon = split.canonical
    num_bones = rig.num_bones
    joints_count = num_bones + 1
    sets = -(-min(rig.max_influences, 8) // 4)
    bone_idx, weights = rig.influences(4 * sets)

    b = _Builder()
    base = (rig.rest.numpy() + offset)[canon].astype(np.float32)
    attributes = {"POSITION": b.array(base, "VEC3", bounds=True)}
    indices = add_surface(b, attributes, mesh, split)
    component, dtype = (_UBYTE, np.uint8) if joints_count <= 256 else (_USHORT, np.uint16)
    weights32 = _float32_weights(weights)
    for s in range(sets):
        cols = slice(4 * s, 4 * s + 4)
        w = weights[canon, cols]
        joint = np.where(w > 0, bone_idx[canon, cols] + 1, 0).astype(dtype)
        attributes[f"JOINTS_{s}"] = b.array(joint, "VEC4", component)
        attributes[f"WEIGHTS_{s}"] = b.array(weights32[canon, cols], "VEC4")

    centers, trans = joint_tracks(rig, offset)
    rot = rig.rotations.numpy()
    ibm = np.tile(np.eye(4), (joints_count, 1, 1))
    ibm[1:, :3, 3] = -centers

    ibm_acc = b.array(
        ibm.transpose(0, 2, 1).reshape(-1, 16).astype(np.float32), "MAT4", target=None
    )
    animations = []
    for name, keys in clips.key_frames().items():
        seq = clips[name]
        time_acc = b.array(seq.key_times().astype(np.float32), "SCALAR", target=None, bounds=True)
        quats = rotation_quaternions(rot[keys])  # per clip: the short way between its keys
        length = len(keys)
        tracks = [(1, np.zeros((length, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (length, 1)))]
        tracks += [(2 + j, trans[keys, j], quats[:, j]) for j in range(num_bones)]
        samplers, channels = _joint_channels(b, time_acc, tracks)
        entry = {"name": name, "samplers": samplers, "channels": channels}
        if not clips.single:
            entry["extras"] = {"textmesh4d": clip_extras(seq)}
        animations.append(entry)

    nodes = [
        {"name": "mesh", "mesh": 0, "skin": 0},
        {"name": "root", "children": list(range(2, 2 + num_bones))},
    ]
    nodes += [
        {"name": f"bone_{j:02d}", "translation": [float(x) for x in centers[j]]}
        for j in range(num_bones)
    ]
    primitive = {"attributes": attributes, "indices": indices, "mode": 4, "material": 0}
    ours = clip_extras(first) if clips.single else {"fps": first.fps, "clips": clips.names}
    ours["rig"] = {"bones": num_bones, "rmse": rig.error.rmse, "max": rig.error.max}
    doc: dict = {
        "asset": {"version": "2.0", "generator": "textmesh4d"},
        "scene": 0,
        "scenes": [{"nodes": [0, 1]}],
        "nodes": nodes,
        "meshes": [{"name": "mesh", "primitives": [primitive], "extras": {"textmesh4d": ours}}],
        "skins": [
            {
                "name": "rig",
                "inverseBindMatrices": ibm_acc,
                "skeleton": 1,
                "joints": list(range(1, 2 + num_bones)),
            }
        ],
        "animations": animations,
    }
    add_material(doc, b, mesh)
    return write_document(path, doc, b)


def _joint_channels(b: _Builder, time_acc: int, tracks: list) -> tuple[list, list]:
    """The samplers and channels of one animation: a LINEAR ``translation`` (K,3) and
    ``rotation`` (K,4) track per (node, translations, rotations) of ``tracks``."""
    samplers, channels = [], []
    for node, translation, rotation in tracks:
        for values, kind, path_name in ((translation, "VEC3", "translation"),
                                        (rotation, "VEC4", "rotation")):  # fmt: skip
            out = b.array(values.astype(np.float32), kind, target=None)
            samplers.append({"input": time_acc, "output": out, "interpolation": "LINEAR"})
            channels.append(
                {"sampler": len(samplers) - 1, "target": {"node": node, "path": path_name}}
            )
    return samplers, channels


def _float32_weights(weights: np.ndarray) -> np.ndarray:
    """(V,K) float32 weights whose float32 sum is 1 (the largest absorbs the rounding)."""
    w = weights.astype(np.float32)
    rest = w[:, 1:].sum(1, dtype=np.float32)
    w[:, 0] = np.float32(1.0) - rest
    return w


# ----------------------------------------------------------------------------- reading


def read_skinned_glb(path: str | Path, animation: int = 0) -> dict[str, np.ndarray | float]:
    """The skin of a GLB's first skinned mesh, evaluated at every keyframe of animation
    ``animation`` (the first by default; a loop's repeated last key dropped).

    Returns a dict of numpy arrays: ``rest`` (V,3) welded rest vertices (through
    ``_CANONICAL_INDEX`` when present), ``faces`` (F,3), ``weights`` (V,J) dense over the
    skin's joints, and per keyframe ``rotations`` (L,J,3,3) and ``translations`` (L,J,3)
    of each joint's skinning matrix (joint world matrix · inverse bind matrix), so that
    ``linear_blend_skinning(rest, weights, rotations, translations)`` gives the skinned
    frames; ``times`` (L,), ``fps``, ``loop`` and ``name`` (the animation's).
    """
    return _skin_at(_Glb(Path(path)), animation)


def _skin_at(glb: _Glb, animation: int) -> dict[str, np.ndarray | float]:
    """:func:`read_skinned_glb` of the parsed file ``glb``."""
    path, doc = glb.path, glb.doc
    try:
        node_index = next(i for i, n in enumerate(doc.get("nodes", [])) if "skin" in n)
    except StopIteration:
        raise ExportError(f"{path}: no skinned mesh in the file") from None
    node = doc["nodes"][node_index]
    skin = doc["skins"][node["skin"]]
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    attrs = prim["attributes"]
    base = glb.accessor(attrs["POSITION"]).astype(np.float64)
    count = len(base)
    canon = (
        np.rint(glb.accessor(attrs[CANONICAL_INDEX]).reshape(-1)).astype(np.int64)
        if CANONICAL_INDEX in attrs
        else np.arange(count)
    )
    first = np.full(int(canon.max()) + 1, -1, np.int64)
    first[canon[::-1]] = np.arange(count)[::-1]
    joints = skin["joints"]
    dense = np.zeros((count, len(joints)))
    s = 0
    while f"JOINTS_{s}" in attrs:
        j = glb.accessor(attrs[f"JOINTS_{s}"]).astype(np.int64)
        w = glb.accessor(attrs[f"WEIGHTS_{s}"]).astype(np.float64)
        for c in range(j.shape[1]):
            np.add.at(dense, (np.arange(count), j[:, c]), w[:, c])
        s += 1
    ibm = (
        glb.accessor(skin["inverseBindMatrices"])
        .astype(np.float64)
        .reshape(-1, 4, 4)
        .transpose(0, 2, 1)
        if "inverseBindMatrices" in skin
        else np.tile(np.eye(4), (len(joints), 1, 1))
    )
    anims = doc.get("animations") or [{}]
    anim = anims[animation]
    tracks: dict[tuple[int, str], np.ndarray] = {}
    times = None
    for ch in anim.get("channels", []):
        sampler = anim["samplers"][ch["sampler"]]
        t = glb.accessor(sampler["input"]).reshape(-1).astype(np.float64)
        times = t if times is None else times
        tracks[(ch["target"]["node"], ch["target"]["path"])] = glb.accessor(
            sampler["output"]
        ).astype(np.float64)
    times = np.zeros(1) if times is None else times
    fps, loop = clip_meta(doc, animation, times) if doc.get("animations") else (24.0, False)
    keys = len(times) - 1 if loop and len(times) > 1 else len(times)
    nodes = doc["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}

    def world(index: int, k: int) -> np.ndarray:
        m = np.eye(4)
        while index is not None:
            n = dict(nodes[index])
            for key in ("translation", "rotation", "scale"):
                if (index, key) in tracks:
                    n[key] = tracks[(index, key)][k].tolist()
            m = _local_matrix(n) @ m
            index = parent.get(index)
        return m

    mats = np.array([[world(j, k) @ ibm[i] for i, j in enumerate(joints)] for k in range(keys)])
    indices = glb.accessor(prim["indices"]).reshape(-1).astype(np.int64)
    return {
        "rest": base[first],
        "faces": canon[indices].reshape(-1, 3),
        "weights": dense[first],
        "rotations": mats[..., :3, :3],
        "translations": mats[..., :3, 3],
        "times": times[:keys],
        "fps": fps,
        "loop": loop,
        "name": anim.get("name") or DEFAULT_CLIP,
    }


def skinned_clips(
    path: Path, rest: MeshSequence, every: bool = True
) -> list[tuple[str, MeshSequence]] | None:
    """``rest`` (the one-frame reading of the GLB at ``path``) with the frames its skin gives
    at each keyframe of each animation (the first only unless ``every``), named after the
    animations; None when the file has no animated skin."""
    glb = _Glb(Path(path))
    anims = glb.doc.get("animations") or []
    if not any("skin" in n for n in glb.doc.get("nodes", [])) or not anims:
        return None
    out = []
    for index in range(len(anims) if every else 1):
        skin = _skin_at(glb, index)
        if len(skin["rest"]) != rest.num_vertices:
            raise ExportError(f"{path}: the skinned mesh is not the file's first mesh")
        frames = linear_blend_skinning(
            *(torch.from_numpy(skin[k]) for k in ("rest", "weights", "rotations", "translations"))
        )
        out.append(
            (skin["name"], MeshSequence(rest.mesh, frames.float(), skin["fps"], loop=skin["loop"]))
        )
    return unique_clip_names(out)
