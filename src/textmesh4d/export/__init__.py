"""Exports of 4D meshes: animated glTF (.glb), USD, OBJ sequences, rigs, previews, a viewer.

Public API::

    from textmesh4d.export import MeshSequence, write_all, read_sequence
    seq = MeshSequence(mesh, frames, fps=24.0)        # frames (L,V,3) in the mesh's units
    paths = write_all(seq, "out/", force=False)        # {"glb": out/animation.glb, ...}
    back = read_sequence(paths["glb"])                 # user units, seams welded back
    clips = MeshClips({"walk": seq, "jump": seq2})     # named clips of one mesh
    write_all(clips, "out/")                           # one GLB, an animation per clip
    convert_sequence("frames_obj/", "animation.glb")   # any readable format → any format
    rig = rig_sequence(seq, RigConfig(bones=16))       # bones + skin weights (Dem Bones)
    write_skinned_glb(seq, rig, "rig.glb"); write_usd_skel(seq, rig, "rig.usda")
    blender_export("animation.glb", "animation.fbx")  # FBX / Alembic by Blender (its own venv)
    with serve("out/") as server: print(server.url)    # the browser viewer
"""

from __future__ import annotations

from textmesh4d.lazy import lazy_exports

_EXPORTS = {
    "MeshSequence": "sequence",
    "MeshClips": "clips",
    "read_glb_clips": "gltf",
    "read_clips": "convert",
    "rig_clips": "rig",
    "write_glb": "gltf",
    "read_glb": "gltf",
    "write_usd": "usd",
    "read_usd": "usd",
    "write_obj_sequence": "obj_sequence",
    "read_obj_sequence": "obj_sequence",
    "PreviewConfig": "preview",
    "write_videos": "preview",
    "write_contact_sheet": "preview",
    "contact_sheet": "preview",
    "FORMATS": "convert",
    "read_sequence": "convert",
    "write_sequence": "convert",
    "write_all": "convert",
    "convert_sequence": "convert",
    "RigConfig": "rig",
    "rig_sequence": "rig",
    "write_skinned_glb": "gltf_skin",
    "read_skinned_glb": "gltf_skin",
    "write_usd_skel": "usd_skel",
    "read_usd_skel": "usd_skel",
    "find_blender": "blender",
    "blender_export": "blender",
    "ViewerServer": "viewer_server",
    "serve": "viewer_server",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
