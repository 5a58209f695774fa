"""The script Blender runs for :mod:`textmesh4d.export.blender` (never imported by the project).

It runs inside Blender's own interpreter (``blender -b --factory-startup --python THIS --
JOBS REPORT``, or ``python THIS JOBS REPORT`` where that Python imports ``bpy``) and imports
nothing from textmesh4d. JOBS is a JSON file ``{"jobs": [...]}``; each job starts from an
empty scene:

- ``{"op": "export", "src": GLB, "format": "fbx"|"abc", "out": PATH, "fps": F|null}``:
  import the GLB with Blender's glTF importer, write it with Blender's FBX exporter (the mesh
  with its UVs and embedded texture; shape-key animation, or the armature with one take per
  action) or its Alembic exporter (the evaluated vertices of every frame, UVs; one file per
  animation: OUT itself for one, ``OUT_STEM_<name>.abc`` for several);
- ``{"op": "version"}``: Blender's version only;
- ``{"op": "sample", "src": PATH, "fps": F|null, "out": NPZ}``: import a .glb, .usd*, .fbx
  or .abc with Blender's importer and write the evaluated world-space vertices of every
  frame of every animation (Y up, as glTF and USD have it) to NPZ, one (L,V,3) array per
  animation, with the triangles' vertices ``loops`` (F,3) and their corners' ``uv`` (3F,2).

REPORT gets ``{"blender": VERSION, "results": [...]}``, or ``{"error": ONE_LINE}``.
"""

from __future__ import annotations

import json
import os
import re
import struct
import sys
import tempfile
import traceback

import bpy
import numpy as np


class JobError(Exception):
    """A job that cannot be done; its message is the report's one line."""


def fresh_scene(fps: float) -> bpy.types.Scene:
    """An empty scene at ``fps`` (importers turn seconds into frames at the scene's rate)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    set_rate(scene, fps)
    return scene


def set_rate(scene, fps: float) -> None:
    # Blender's rate is fps / fps_base with an integer fps: 23.976 = 24 / 1.001
    whole = max(1, round(fps))
    scene.render.fps = whole
    scene.render.fps_base = whole / fps


def glb_json(path: str) -> dict:
    """The JSON chunk of a binary glTF file."""
    with open(path, "rb") as f:
        head = f.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            raise JobError(f"{path}: not a binary glTF file")
        length, kind = struct.unpack("<II", head[12:20])
        return json.loads(f.read(length)) if kind == 0x4E4F534A else {}


def glb_fps(path: str) -> float | None:
    """The rate a textmesh4d GLB records in ``mesh.extras.textmesh4d.fps``, or None."""
    for mesh in glb_json(path).get("meshes", []):
        fps = mesh.get("extras", {}).get("textmesh4d", {}).get("fps")
        if fps:
            return float(fps)
    return None


def import_file(path: str) -> None:
    ext = os.path.splitext(path)[1].lower()
    if not os.path.exists(path):
        raise JobError(f"{path}: no such file")
    if ext in (".glb", ".gltf"):
        bpy.ops.import_scene.gltf(filepath=path)
    elif ext in (".usd", ".usda", ".usdc"):
        bpy.ops.wm.usd_import(filepath=path, set_frame_range=True)
    elif ext == ".fbx":
        bpy.ops.import_scene.fbx(filepath=path)
    elif ext == ".abc":
        bpy.ops.wm.alembic_import(filepath=path, set_frame_range=True)
    else:
        raise JobError(f"{path}: Blender is asked to read {ext or 'this'} files")


def the_mesh(src: str) -> bpy.types.Object:
    """The one imported mesh (the glTF importer's bone shapes aside); JobError for several."""
    shapes = {
        bone.custom_shape.name
        for o in bpy.context.scene.objects
        if o.type == "ARMATURE"
        for bone in o.pose.bones
        if bone.custom_shape is not None
    }
    objects = bpy.context.scene.objects
    found = [o for o in objects if o.type == "MESH" and o.name not in shapes]
    if not found:
        raise JobError("the file holds no mesh")
    if len(found) > 1:
        raise JobError(f"{src}: {len(found)} meshes; one is expected")
    return found[0]


def animated_id(obj: bpy.types.Object):
    """What holds ``obj``'s animation: its armature, its shape keys, or None (a cache)."""
    if obj.parent is not None and obj.parent.type == "ARMATURE":
        return obj.parent
    if obj.data.shape_keys is not None and obj.data.shape_keys.animation_data is not None:
        return obj.data.shape_keys
    return None


def is_armature(holder) -> bool:
    """Whether :func:`animated_id`'s ``holder`` is an armature (an Object; shape keys are not)."""
    return holder is not None and holder.__class__.__name__ == "Object"


def clips(holder, order: list[str] | None = None) -> list[tuple[str, bpy.types.Action | None]]:
    """(name, action) of every animation of ``holder``: its NLA tracks' actions, or the
    active action, in the order of the names ``order`` (a GLB's animations) where given;
    the scene's range alone (name "") when the motion is a cache."""
    found = _clips(holder)
    if order:
        rank = {name: i for i, name in enumerate(order)}
        found.sort(key=lambda clip: rank.get(clip[0], len(rank)))
    return found


def _clips(holder) -> list[tuple[str, bpy.types.Action | None]]:
    if holder is None:
        return [("", None)]
    data = holder.animation_data
    found = []
    if data is not None:
        for track in data.nla_tracks:
            for strip in track.strips:
                if strip.action is not None and strip.action not in [a for _, a in found]:
                    found.append((track.name, strip.action))
        if not found and data.action is not None:
            # FBX's importer plays one take and keeps the others as actions named like it,
            # "<object>|<take>"
            prefix = data.action.name.rpartition("|")[0]
            takes = [a for a in bpy.data.actions if prefix and a.name.rpartition("|")[0] == prefix]
            found = [(a.name.rpartition("|")[2], a) for a in takes or [data.action]]
    if not found:
        raise JobError("the file's mesh has no animation")
    return found


def play(holder, action, scene) -> tuple[int, int]:
    """Make ``action`` the only one playing on ``holder``; returns its frame range."""
    if action is None:
        return scene.frame_start, scene.frame_end
    data = holder.animation_data
    for track in data.nla_tracks:
        track.mute = True
    data.action = action
    if getattr(action, "slots", None) and data.action_slot is None:
        data.action_slot = action.slots[0]
    start, end = action.frame_range
    return int(round(start)), int(round(end))


def world_vertices(obj, depsgraph) -> np.ndarray:
    """(V,3) float64 evaluated world-space vertices of ``obj``, Y up."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    evaluated.to_mesh_clear()
    m = np.array(evaluated.matrix_world, np.float64)
    world = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    # Blender is Z up; glTF and USD are Y up: (x, y, z)_blender = (x, -z, y)_glTF
    return np.stack([world[:, 0], world[:, 2], -world[:, 1]], 1)


def sample(job: dict) -> dict:
    src = job["src"]
    # the rate a file states is Blender's after import; "fps" is the one for files that do not
    glb = src.lower().endswith(".glb")
    scene = fresh_scene((glb and glb_fps(src)) or job.get("fps") or 24.0)
    import_file(src)
    obj = the_mesh(src)
    holder = animated_id(obj)
    arrays, report = {}, []
    order = [a.get("name", "") for a in glb_json(src).get("animations", [])] if glb else None
    for name, action in clips(holder, order):
        start, end = play(holder, action, scene)
        frames = []
        for frame in range(start, end + 1):
            scene.frame_set(frame)
            frames.append(world_vertices(obj, bpy.context.evaluated_depsgraph_get()))
        key = f"clip{len(arrays)}"
        arrays[key] = np.stack(frames)
        report.append(
            {
                "name": name,
                "action": action.name if action is not None else None,
                "key": key,
                "frames": len(frames),
                "start": start,
            }
        )
    data = obj.data
    loops = np.empty(len(data.loops), np.int32)
    data.loops.foreach_get("vertex_index", loops)
    arrays["loops"] = loops.reshape(-1, 3) if len(loops) == 3 * len(data.polygons) else loops
    if data.uv_layers.active is not None:
        uv = np.empty(len(data.loops) * 2, np.float32)
        data.uv_layers.active.data.foreach_get("uv", uv)
        arrays["uv"] = uv.reshape(-1, 2)
    np.savez(job["out"], **arrays)
    fps_now = scene.render.fps / scene.render.fps_base
    uv = [layer.name for layer in obj.data.uv_layers]
    images = [list(i.size) for i in bpy.data.images if i.packed_file is not None or i.filepath]
    kind = "armature" if is_armature(holder) else None
    kind = kind or ("shape keys" if holder is not None else "cache")
    return {
        "clips": report,
        "fps": fps_now,
        "uv_layers": uv,
        "images": images,
        "motion": kind,
        "vertices": len(obj.data.vertices),
        "color_attributes": [a.name for a in obj.data.color_attributes],
        "vertex_groups": len(obj.vertex_groups),
        "weighted_groups": len(
            {g.group for v in obj.data.vertices for g in v.groups if g.weight > 0}
        ),
    }


def save_images(folder: str) -> None:
    """Write packed images to ``folder`` so that the FBX exporter can embed them."""
    for image in bpy.data.images:
        if image.packed_file is None and not image.filepath:
            continue
        path = os.path.join(folder, f"{len(os.listdir(folder))}.png")
        image.filepath_raw = path
        image.file_format = "PNG"
        image.save()


def texture_to_base_color(obj) -> None:
    """Link each material's image straight to the Principled BSDF's base color: the glTF
    importer multiplies it by the vertex colors, and FBX's material finds no texture then."""
    for material in obj.data.materials:
        if material is None or material.node_tree is None:
            continue
        nodes = material.node_tree.nodes
        images = [n for n in nodes if n.type == "TEX_IMAGE" and n.image is not None]
        shaders = [n for n in nodes if n.type == "BSDF_PRINCIPLED"]
        if images and shaders:
            material.node_tree.links.new(
                images[0].outputs["Color"], shaders[0].inputs["Base Color"]
            )


def shape_key_takes(obj, key, animations, scene) -> None:
    """Set the scene up so that the FBX exporter writes one take per shape-key clip.

    The exporter makes a take of each NLA strip of an object, baking the whole scene over
    the strip's frames (shape keys included), and knows no shape-key actions. So the clips
    play one after another on the shape keys' NLA (each strip moved to its own frames,
    nothing outside them), and the mesh object gets one strip per clip over those frames,
    named after the clip (an action keying the object's own location, which stays put).
    """
    data = key.animation_data
    data.action = None
    obj.animation_data_create()
    start = 0
    for name, action in animations:
        first, last = (int(round(f)) for f in action.frame_range)
        track, strip = next((t, s) for t in data.nla_tracks for s in t.strips if s.action == action)
        track.mute = False
        strip.extrapolation = "NOTHING"
        strip.frame_start_ui = start  # moves the strip, keeping its length
        marker = bpy.data.actions.new(f"{name}_take")
        obj.animation_data.action = marker
        for frame in (start, start + last - first):
            obj.keyframe_insert("location", frame=frame)
        obj.animation_data.action = None
        track = obj.animation_data.nla_tracks.new()
        track.name = name
        track.strips.new(name, start, marker)
        start += last - first + 2  # a frame between clips
    scene.frame_start, scene.frame_end = 0, start - 2


def export(job: dict) -> dict:
    src, out, fmt = job["src"], job["out"], job["format"]
    scene = fresh_scene(glb_fps(src) or 24.0)
    import_file(src)
    fps = job.get("fps") or scene.render.fps / scene.render.fps_base
    set_rate(scene, fps)  # the frames stay, their rate is the output's
    obj = the_mesh(src)
    holder = animated_id(obj)
    animations = clips(holder, [a.get("name", "") for a in glb_json(src).get("animations", [])])
    # only the character: not the importer's bone shapes
    for other in bpy.context.scene.objects:
        other.select_set(other == obj or other == holder)
    if holder is None:
        scene.frame_start = scene.frame_end = 0  # a still mesh
    written = []
    if fmt == "fbx":
        armature = is_armature(holder)
        takes = not armature and holder is not None and len(animations) > 1
        if takes:
            shape_key_takes(obj, holder, animations, scene)
        else:
            start, end = play(holder, animations[0][1], scene)
            scene.frame_start, scene.frame_end = start, end
            scene.name = animations[0][0]  # the take of the scene's timeline is named after it
        texture_to_base_color(obj)
        with tempfile.TemporaryDirectory() as tmp:
            save_images(tmp)
            bpy.ops.export_scene.fbx(
                filepath=out,
                use_selection=True,
                path_mode="COPY",
                embed_textures=True,
                add_leaf_bones=False,
                bake_anim=True,
                bake_anim_use_all_actions=armature,
                bake_anim_use_nla_strips=takes,
                bake_anim_force_startend_keying=True,
                bake_anim_simplify_factor=0.0,
                use_armature_deform_only=True,
            )
        written.append(out)
    elif fmt == "abc":
        stem, ext = os.path.splitext(out)
        for name, action in animations:
            safe = re.sub(r"[^\w.-]+", "_", name)  # a clip's name as a file name
            path = out if len(animations) == 1 else f"{stem}_{safe}{ext}"
            start, end = play(holder, action, scene)
            bpy.ops.wm.alembic_export(
                filepath=path,
                start=start,
                end=end,
                selected=True,
                uvs=True,
                normals=True,
                face_sets=False,
                evaluation_mode="RENDER",
            )
            written.append(path)
    else:
        raise JobError(f"unknown format {fmt!r}")
    return {"written": written, "clips": [n for n, _ in animations], "fps": fps}


def main(argv: list[str]) -> int:
    args = argv[argv.index("--") + 1 :] if "--" in argv else argv[1:]
    jobs_path, report_path = args[0], args[1]
    try:
        with open(jobs_path) as f:
            jobs = json.load(f)["jobs"]
        ops = {"export": export, "sample": sample, "version": lambda job: {}}
        results = []
        for job in jobs:
            if job.get("op") not in ops:
                raise JobError(f"unknown job {job.get('op')!r}")
            results.append(ops[job["op"]](job))
        report = {"blender": bpy.app.version_string, "results": results}
    except JobError as exc:
        report = {"error": str(exc)}
    except Exception as exc:  # noqa: BLE001  (the parent shows one line; the rest goes to stderr)
        traceback.print_exc()
        last = str(exc).strip().splitlines()
        report = {"error": f"Blender: {type(exc).__name__}: {last[-1] if last else ''}"}
    with open(report_path, "w") as f:
        json.dump(report, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
